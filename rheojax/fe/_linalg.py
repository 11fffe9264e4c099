"""Sparse symmetric positive definite solves that jit, vmap and differentiate.

The stiffness and mass matrices of a mesh are banded once the nodes are renumbered by
reverse Cuthill--McKee. Cut the band into blocks of size b >= the half-bandwidth and
the matrix is *block tridiagonal*; its block LDLᵀ (Cholesky) factor is block
bidiagonal and costs O(n b^2) to compute and O(n b) to apply, with the sequential part
a ``lax.scan`` over n / b blocks of small dense operations. None of jax, lineax or
jax.experimental.sparse offers a sparse direct solver that runs on CPU inside
jit/vmap/grad without a host callback, so this module provides the one the method needs.

Constraints are imposed by masking: for a free-dof mask f (1 free, 0 constrained),
``A_masked = diag(f) A diag(f) + diag(1 - f)``. The band structure does not depend on
the constraint set, so one layout serves every constraint set and every parameter set.

All index work (ordering, scatter maps) is numpy, done once per mesh. Values are JAX
arrays; derivatives flow through the factorisation by ordinary autodiff.

Coulomb friction makes some systems nonsymmetric: the equation of a sliding node's
tangential dof is premultiplied by E = I + c e_b e_aᵀ (its row gains c times the row of
the node's normal dof, :class:`RowMix`). E is block diagonal in the band layout (a
node's dofs share a block), so E A keeps A's block-tridiagonal structure and is
factored by a block LU (:class:`BandedLU`: dense partially pivoted inverses of the
b x b Schur complements, no pivoting across blocks; for the small c of friction the
pivots stay those of the SPD matrix).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular
from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = [
    "Matrix",
    "BandedLayout",
    "BandedCholesky",
    "BandedLU",
    "RowMix",
    "NodeCoupling",
    "banded_layout",
    "combine",
    "free_columns",
]


AnyFactor = Any
"""A factorisation of either backend (:class:`BandedCholesky`, :class:`BandedLU`,
:class:`rheojax.fe._sparse.SparseFactor`): the backends share their interface, and a
layout accepts the factorisations it made."""

Matrix = tuple[Array, ...]
"""A matrix in a linear-solver layout's form: band blocks (D, L) here, ``(values,)`` on
the pattern in :mod:`rheojax.fe._sparse`."""


class BandedCholesky(eqx.Module):
    """Block LDLᵀ factor of an SPD block-tridiagonal matrix, stored for matmul-only solves.

    With A_{k,k} = D_k and A_{k+1,k} = L_k, the Schur complements
    S_k = D_k - L_{k-1} S_{k-1}^{-1} L_{k-1}ᵀ give A = (I + F) diag(S) (I + F)ᵀ, F
    block-subdiagonal with ``F[k] = L_k S_k^{-1}``. Stored: ``Sinv[k] = S_k^{-1}`` and
    ``F``: two b x b blocks per block row, and one matrix-vector product per block and
    sweep in :meth:`solve`. (The Schur complements come from a block Cholesky
    factorisation, so S_k is SPD by construction and no pivoting is needed.)
    """

    Sinv: Float[Array, "nb b b"]
    F: Float[Array, "nb1 b b"]

    def solve(self, rhs: Float[Array, "nb b ..."]) -> Float[Array, "nb b ..."]:
        """x = A^{-1} rhs in block layout; rhs may have trailing (batch of rhs) dims."""
        # (I + F) w = rhs, then (I + F)ᵀ x = diag(S)^{-1} w
        return _sweeps(self.Sinv, self.F, self.F, rhs, transposed=True)


def _mm(H, x):
    return jnp.tensordot(H, x, axes=1)


def _sweeps(Sinv, G, H, rhs, *, transposed: bool):
    """x = (I + H')^{-1} diag(Sinv) (I + G)^{-1} rhs for block-subdiagonal G and
    block-superdiagonal H' (``H[k]`` its block (k, k+1); with ``transposed``, ``H[k]ᵀ``):
    a forward and a backward sweep of one matrix-vector product per block."""
    if Sinv.shape[0] == 1:
        return jnp.einsum("kij,kj...->ki...", Sinv, rhs)

    def fwd(w, xs):  # w_k = rhs_k - G_k w_{k-1}
        bk, Gk = xs
        wk = bk - _mm(Gk, w)
        return wk, wk

    _, ws = jax.lax.scan(fwd, rhs[0], (rhs[1:], G))
    v = jnp.einsum("kij,kj...->ki...", Sinv, jnp.concatenate([rhs[:1], ws]))

    def bwd(x, xs):  # x_k = v_k - H_k x_{k+1}
        vk, Hk = xs
        xk = vk - _mm(Hk.T if transposed else Hk, x)
        return xk, xk

    _, xs = jax.lax.scan(bwd, v[-1], (v[:-1], H), reverse=True)
    return jnp.concatenate([xs, v[-1:]])


def factor_block_tridiagonal(D: Float[Array, "nb b b"], L: Float[Array, "nb1 b b"]) -> BandedCholesky:
    """LDLᵀ factor (:class:`BandedCholesky`) of the SPD block-tridiagonal matrix with
    diagonal blocks D and sub-diagonal blocks L (L[k] = A[k+1, k]).

    The sequential part is a block Cholesky factorisation (per block: two b x b
    products, a Cholesky, a triangular inverse); S^{-1} = C^{-T} C^{-1} and F follow
    in two batched products outside the loop."""
    b = D.shape[-1]
    eye = jnp.eye(b, dtype=D.dtype)
    G0 = solve_triangular(jnp.linalg.cholesky(D[0]), eye, lower=True)  # C_0^{-1}
    if D.shape[0] == 1:
        return BandedCholesky(jnp.einsum("ji,jl->il", G0, G0)[None], jnp.zeros((0, b, b), D.dtype))

    def step(G, xs):
        Dk, Lk = xs
        W = Lk @ G.T  # C_{k,k-1} = L_{k-1} C_{k-1}^{-T}
        Gk = solve_triangular(jnp.linalg.cholesky(Dk - W @ W.T), eye, lower=True)
        return Gk, Gk

    _, Gs = jax.lax.scan(step, G0, (D[1:], L))
    G = jnp.concatenate([G0[None], Gs])
    Sinv = jnp.einsum("kji,kjl->kil", G, G)
    F = jnp.einsum("kij,kjl->kil", L, Sinv[:-1])
    return BandedCholesky(Sinv, F)


def band_matvec(blocks: tuple[Float[Array, "_ b b"], ...], x: Float[Array, "nb b ..."]) -> Float[Array, "nb b ..."]:
    """y = A x in block layout for the block-tridiagonal A with ``blocks`` (D, L)
    (symmetric: the super-diagonal blocks are Lᵀ) or (D, L, U): diagonal blocks D_k,
    sub-diagonal L_k = A[k+1, k], super-diagonal U_k = A[k, k+1]."""
    D, L = blocks[0], blocks[1]
    y = jnp.einsum("kij,kj...->ki...", D, x)
    if D.shape[0] > 1:
        y = y.at[1:].add(jnp.einsum("kij,kj...->ki...", L, x[:-1]))
        if len(blocks) == 2:
            y = y.at[:-1].add(jnp.einsum("kji,kj...->ki...", L, x[1:]))
        else:
            y = y.at[:-1].add(jnp.einsum("kij,kj...->ki...", blocks[2], x[1:]))
    return y


def factor_blocks(blocks: tuple[Float[Array, "_ b b"], ...]) -> BandedCholesky | BandedLU:
    """The factor of the block-tridiagonal matrix with ``blocks`` (see
    :func:`band_matvec`): LDLᵀ for (D, L), SPD; block LU for (D, L, U)."""
    return factor_block_tridiagonal(*blocks) if len(blocks) == 2 else factor_block_tridiagonal_lu(*blocks)


@jax.custom_jvp
def band_solve(blocks: tuple[Float[Array, "_ b b"], ...], rhs: Float[Array, "nb b ..."]) -> Float[Array, "nb b ..."]:
    """A^{-1} rhs for the block-tridiagonal A with ``blocks`` (see :func:`band_matvec`),
    block layout.

    Differentiated implicitly -- dx = A^{-1}(d rhs - dA x) -- so that neither forward
    nor reverse mode differentiates through the factorisation's scan: reverse mode
    costs one more solve and outer products on the band.
    """
    return factor_blocks(blocks).solve(rhs)


@band_solve.defjvp
def _band_solve_jvp(primals, tangents):
    blocks, rhs = primals
    dblocks, drhs = tangents
    fac = factor_blocks(blocks)
    x = fac.solve(rhs)
    return x, fac.solve(drhs - band_matvec(dblocks, x))


class BandedLU(eqx.Module):
    """Block LU factor of a (nonsymmetric) block-tridiagonal matrix with diagonal
    blocks D_k, sub-diagonal L_k = A[k+1, k] and super-diagonal U_k = A[k, k+1].

    S_0 = D_0, S_k = D_k - L_{k-1} S_{k-1}^{-1} U_{k-1}; stored ``Sinv[k] = S_k^{-1}``,
    ``G[k] = L_k S_k^{-1}`` (forward sweep) and ``H[k] = S_k^{-1} U_k`` (backward
    sweep): like :class:`BandedCholesky`, one matrix-vector product per block and sweep.
    """

    Sinv: Float[Array, "nb b b"]
    G: Float[Array, "nb1 b b"]
    H: Float[Array, "nb1 b b"]

    def solve(self, rhs: Float[Array, "nb b ..."]) -> Float[Array, "nb b ..."]:
        """x = A^{-1} rhs in block layout; rhs may have trailing (batch of rhs) dims."""
        # (I + G) w = rhs, then x_k = S_k^{-1} w_k - H_k x_{k+1}
        return _sweeps(self.Sinv, self.G, self.H, rhs, transposed=False)


def factor_block_tridiagonal_lu(
    D: Float[Array, "nb b b"], L: Float[Array, "nb1 b b"], U: Float[Array, "nb1 b b"]
) -> BandedLU:
    """Block LU factor (:class:`BandedLU`) of the block-tridiagonal matrix with blocks
    D, L (sub-diagonal) and U (super-diagonal)."""
    S0inv = jnp.linalg.inv(D[0])
    if D.shape[0] == 1:
        return BandedLU(S0inv[None], jnp.zeros_like(L), jnp.zeros_like(U))

    def step(Sinv, xs):
        Dk, Lk, Uk = xs  # L_{k-1}, U_{k-1}
        Sk = jnp.linalg.inv(Dk - Lk @ Sinv @ Uk)
        return Sk, Sk

    _, Ss = jax.lax.scan(step, S0inv, (D[1:], L, U))
    Sinv = jnp.concatenate([S0inv[None], Ss])
    G = jnp.einsum("kij,kjl->kil", L, Sinv[:-1])
    H = jnp.einsum("kij,kjl->kil", Sinv[:-1], U)
    return BandedLU(Sinv, G, H)


class RowMix(eqx.Module):
    """The row operation E = I + Σ_k c_k e_{i_k} e_{s_k}ᵀ on a few rows: row
    ``dofs[k]`` gains ``coef[k]`` times row ``src[k]`` (``coef`` zero where nothing is
    mixed; ``src[k]`` a dof of the same node). Coulomb friction: the sliding dof's
    equation gains the normal one's. Applied on those rows only: a gather of the whole
    vector would make XLA compute a fused producer (a stiffness product) twice."""

    dofs: Int[Array, " k"]
    coef: Float[Array, " k"]
    src: Int[Array, " k"]

    def apply(self, x: Float[Array, "ndof ..."]) -> Float[Array, "ndof ..."]:
        """E x (x may have trailing dims)."""
        c = self.coef.reshape((-1,) + (1,) * (jnp.ndim(x) - 1))
        return x.at[self.dofs].add(c * x[self.src])

    def blocks(self, layout: BandedLayout) -> Float[Array, "nb b b"]:
        """E in the band layout: one b x b block per block row."""
        pos = jnp.asarray(layout.pos)
        pi, ps = pos[self.dofs], pos[self.src]
        eye = jnp.broadcast_to(jnp.eye(layout.b, dtype=self.coef.dtype), (layout.nb, layout.b, layout.b))
        return eye.at[pi // layout.b, pi % layout.b, ps % layout.b].add(self.coef)


class NodeCoupling(eqx.Module):
    """A matrix on a few dofs that couples each with at most one other dof of its
    node: C = Σ_k e_{i_k} (``diag[k]`` e_{i_k} + ``off[k]`` e_{p_k})ᵀ, i_k = ``dofs[k]``
    (distinct), p_k = ``partner[k]`` (``off`` zero where a dof is coupled to nothing).
    It lies in the diagonal blocks of the band layout. 3D Coulomb friction: the
    linearised change of a sliding node's friction direction (a damper on its two
    tangential dofs)."""

    dofs: Int[Array, " k"]
    diag: Float[Array, " k"]
    off: Float[Array, " k"]
    partner: Int[Array, " k"]

    def apply(self, x: Float[Array, "ndof ..."]) -> Float[Array, "ndof ..."]:
        """C x (x may have trailing dims)."""
        shape = (-1,) + (1,) * (jnp.ndim(x) - 1)
        rows = self.diag.reshape(shape) * x[self.dofs] + self.off.reshape(shape) * x[self.partner]
        return jnp.zeros_like(x).at[self.dofs].set(rows)

    def blocks(self, layout: BandedLayout) -> Float[Array, "nb b b"]:
        """C in the band layout: its diagonal blocks (the others are zero)."""
        pos = jnp.asarray(layout.pos)
        pi, pp = pos[self.dofs], pos[self.partner]
        out = jnp.zeros((layout.nb, layout.b, layout.b), self.diag.dtype)
        out = out.at[pi // layout.b, pi % layout.b, pi % layout.b].add(self.diag)
        return out.at[pi // layout.b, pi % layout.b, pp % layout.b].add(self.off)


class BandedLayout(eqx.Module):
    """Renumbering and block structure of a symmetric sparse pattern.

    Attributes:
        perm: padded dof index at each block position (``n_dof`` marks padding), (nb*b,).
        pos: block position of each dof, (n_dof,).
        scatter: for each pattern entry, its flat index in [D blocks | L blocks | dump].
        n_dof, nb, b: sizes (static).
    """

    perm: Int[np.ndarray, " npad"]
    pos: Int[np.ndarray, " ndof"]
    scatter: Int[np.ndarray, " nnz"]
    n_dof: int = eqx.field(static=True)
    nb: int = eqx.field(static=True)
    b: int = eqx.field(static=True)

    @property
    def n_pad(self) -> int:
        return self.nb * self.b

    @property
    def matrix_bytes(self) -> int:
        """Bytes of one matrix (or factorisation) in this form."""
        return 2 * self.nb * self.b * self.b * 8

    host_bytes = 0  # nothing is held outside JAX

    def to_blocks(self, x: Float[Array, "ndof ..."]) -> Float[Array, "nb b ..."]:
        """Dof vector (or dof x k matrix) -> block layout, padding with zeros."""
        x = jnp.asarray(x)
        pad = jnp.zeros((1,) + x.shape[1:], x.dtype)
        return jnp.concatenate([x, pad])[self.perm].reshape((self.nb, self.b) + x.shape[1:])

    def from_blocks(self, xb: Float[Array, "nb b ..."]) -> Float[Array, "ndof ..."]:
        return xb.reshape((self.n_pad,) + xb.shape[2:])[self.pos]

    def band(self, values: Float[Array, " nnz"]) -> tuple[Float[Array, "nb b b"], Float[Array, "nb1 b b"]]:
        """Diagonal and sub-diagonal blocks of the matrix with ``values`` on the pattern."""
        return self.band_scatter(values, self.scatter)

    def band_scatter(
        self, values: Float[Array, " e"], index: Int[ArrayLike, " e"]
    ) -> tuple[Float[Array, "nb b b"], Float[Array, "nb1 b b"]]:
        """:meth:`band` of a matrix given as entries ``values`` summed into the band
        slots ``index`` (``scatter`` composed with a map to the pattern; e.g. element
        matrices assembled straight into the band)."""
        nb, b = self.nb, self.b
        size = (2 * nb - 1) * b * b
        # a scatter-add: its transpose (reverse mode) is a cheap gather; the other way
        # round costs reverse mode a scatter per factorisation. Inside loops, keep
        # bands of constant matrices (factor_band).
        flat = jax.ops.segment_sum(jnp.asarray(values), jnp.asarray(index), num_segments=size + 1)[:size]
        D = flat[: nb * b * b].reshape(nb, b, b)
        L = flat[nb * b * b :].reshape(nb - 1, b, b)
        return D, L

    def factor(self, values: Float[Array, " nnz"], free: Float[Array, " ndof"]) -> BandedCholesky:
        """Factor the free-free block of the matrix (constrained and padded dofs become
        identity rows). ``free`` is 1.0 on free dofs and 0.0 on constrained ones."""
        return factor_block_tridiagonal(*self.masked_band(values, free))

    def factor_band(
        self, D: Float[Array, "nb b b"], L: Float[Array, "nb1 b b"], free: Float[Array, " ndof"]
    ) -> BandedCholesky:
        """:meth:`factor` for a matrix already in band form (:meth:`band`): inside a
        loop, keep the band of each constant matrix and combine bands, not values."""
        return factor_block_tridiagonal(*self._mask(D, L, free))

    def masked_band(
        self, values: Float[Array, " nnz"], free: Float[ArrayLike, " ndof"]
    ) -> tuple[Float[Array, "nb b b"], Float[Array, "nb1 b b"]]:
        return self._mask(*self.band(values), free)

    def _mask(self, D, L, free):
        fb = self.to_blocks(jnp.asarray(free, D.dtype))
        D = D * fb[:, :, None] * fb[:, None, :] + jax.vmap(jnp.diag)(1.0 - fb)
        L = L * fb[1:, :, None] * fb[:-1, None, :]
        return D, L

    def mixed_band(
        self, D: Float[Array, "nb b b"], L: Float[Array, "nb1 b b"], mix: RowMix, free: Float[ArrayLike, " ndof"]
    ) -> tuple[Float[Array, "nb b b"], Float[Array, "nb1 b b"], Float[Array, "nb1 b b"]]:
        """The blocks (D, L, U) of diag(f) E A diag(f) + diag(1 - f) for the symmetric
        A with band (D, L) and the row operation E (:class:`RowMix`), which mixes the
        rows before the constrained ones are masked out."""
        Eb = mix.blocks(self)
        D2 = jnp.einsum("kij,kjl->kil", Eb, D)
        L2 = jnp.einsum("kij,kjl->kil", Eb[1:], L)
        U2 = jnp.einsum("kij,klj->kil", Eb[:-1], L)
        fb = self.to_blocks(jnp.asarray(free, D.dtype))
        D2 = D2 * fb[:, :, None] * fb[:, None, :] + jax.vmap(jnp.diag)(1.0 - fb)
        L2 = L2 * fb[1:, :, None] * fb[:-1, None, :]
        U2 = U2 * fb[:-1, :, None] * fb[1:, None, :]
        return D2, L2, U2

    def factor_mixed(
        self, D: Float[Array, "nb b b"], L: Float[Array, "nb1 b b"], mix: RowMix, free: Float[ArrayLike, " ndof"]
    ) -> BandedLU:
        """LU factor of the free-free block of E A (A symmetric with band (D, L))."""
        return factor_block_tridiagonal_lu(*self.mixed_band(D, L, mix, free))

    def solve_values_mixed(
        self,
        values: Float[Array, " nnz"],
        mix: RowMix,
        rhs: Float[Array, "ndof ..."],
        free: Float[ArrayLike, " ndof"],
    ) -> Float[Array, "ndof ..."]:
        """x_f = (E A)_ff^{-1} rhs_f (rhs already premultiplied by E), differentiated
        implicitly (:func:`band_solve`)."""
        D, L, U = self.mixed_band(*self.band(values), mix, free)
        f = free_columns(free, rhs)
        return self.from_blocks(band_solve((D, L, U), self.to_blocks(rhs * f))) * f

    def solve_values(
        self, values: Float[Array, " nnz"], rhs: Float[Array, "ndof ..."], free: Float[ArrayLike, " ndof"]
    ) -> Float[Array, "ndof ..."]:
        """x_f = A_ff^{-1} rhs_f for A given by ``values``: factorise and solve in one
        call, differentiated implicitly (:func:`band_solve`)."""
        D, L = self.masked_band(values, free)
        f = free_columns(free, rhs)
        return self.from_blocks(band_solve((D, L), self.to_blocks(rhs * f))) * f

    def solve(
        self, fac: AnyFactor, rhs: Float[Array, "ndof ..."], free: Float[ArrayLike, " ndof"]
    ) -> Float[Array, "ndof ..."]:
        """x_f = A_ff^{-1} rhs_f, x_c = 0 (rhs in dof layout, trailing dims allowed;
        ``fac`` a :class:`BandedCholesky` or :class:`BandedLU` of this layout)."""
        f = free_columns(free, rhs)
        return self.from_blocks(fac.solve(self.to_blocks(rhs * f))) * f

    # The backend-neutral interface (shared with rheojax.fe._sparse.SparseLayout): a
    # matrix is a tuple of arrays, here its band blocks (D, L); linear combinations of
    # matrices on one layout are combinations of their arrays (:func:`combine`).

    name = "banded"

    def matrix(self, values: Float[Array, " nnz"]) -> tuple[Float[Array, "nb b b"], Float[Array, "nb1 b b"]]:
        """The matrix with ``values`` on the pattern, in this layout's form."""
        return self.band(values)

    def matrix_entries(
        self, values: Float[Array, " e"], index: Int[ArrayLike, " e"]
    ) -> tuple[Float[Array, "nb b b"], Float[Array, "nb1 b b"]]:
        """The matrix of entries ``values`` summed into the slots ``index``."""
        return self.band_scatter(values, index)

    def factor_matrix(self, M: tuple[Float[Array, "_ b b"], ...], free: Float[ArrayLike, " ndof"]) -> BandedCholesky:
        """Factor the free-free block of the symmetric positive definite matrix M."""
        return self.factor_band(M[0], M[1], jnp.asarray(free))

    def factor_matrix_mixed(
        self, M: tuple[Float[Array, "_ b b"], ...], mix: RowMix, free: Float[ArrayLike, " ndof"]
    ) -> BandedLU:
        """Factor the free-free block of E M (:class:`RowMix`; M symmetric)."""
        return self.factor_mixed(M[0], M[1], mix, free)

    def matvec(self, M: tuple[Float[Array, "_ b b"], ...], x: Float[Array, " ndof"]) -> Float[Array, " ndof"]:
        """M x."""
        return self.from_blocks(band_matvec(M, self.to_blocks(x)))

    def with_coupling(
        self, M: tuple[Float[Array, "_ b b"], ...], C: NodeCoupling, scale: Float[ArrayLike, ""]
    ) -> tuple[Float[Array, "_ b b"], ...]:
        """M + scale C for a :class:`NodeCoupling` C."""
        return (M[0] + scale * C.blocks(self),) + tuple(M[1:])

    def shifted(
        self, M: tuple[Float[Array, "_ b b"], ...], s: Float[ArrayLike, ""]
    ) -> tuple[Float[Array, "_ b b"], ...]:
        """M + s I."""
        return (M[0] + s * jnp.eye(self.b, dtype=M[0].dtype),) + tuple(M[1:])

    def mean_free_diagonal(
        self, M: tuple[Float[Array, "_ b b"], ...], free: Float[ArrayLike, " ndof"]
    ) -> Float[Array, ""]:
        """The mean |M_ii| over the free dofs."""
        fb = self.to_blocks(jnp.asarray(free, M[0].dtype))
        diag = jnp.diagonal(M[0], axis1=-2, axis2=-1)
        return jnp.sum(jnp.abs(diag) * fb) / jnp.maximum(jnp.sum(fb), 1.0)

    @staticmethod
    def factor_ok(fac: AnyFactor) -> Bool[Array, ""]:
        """Whether the factorisation succeeded (for :meth:`factor_matrix`: the matrix is
        positive definite)."""
        return jnp.all(jnp.isfinite(fac.Sinv))


def free_columns(free: Float[ArrayLike, " ndof"], rhs: Float[Array, "ndof ..."]) -> Float[Array, "ndof ..."]:
    """The free-dof mask shaped to multiply ``rhs`` (which may have trailing dims)."""
    return jnp.asarray(free).reshape((-1,) + (1,) * (jnp.ndim(rhs) - 1))


def combine(coefs, matrices) -> Matrix:
    """Σ_k coefs[k] · matrices[k] for matrices of one layout (tuples of arrays)."""
    out = []
    for arrays in zip(*matrices):
        total = coefs[0] * arrays[0]
        for c, a in zip(coefs[1:], arrays[1:]):
            total = total + c * a
        out.append(total)
    return tuple(out)


def banded_layout(rows: np.ndarray, cols: np.ndarray, n_dof: int, dim: int, min_block: int = 0) -> BandedLayout:
    """Reverse Cuthill--McKee node ordering and block-tridiagonal scatter map for the
    pattern (rows, cols) of a symmetric matrix on ``n_dof = n_nodes * dim`` dofs.

    ``min_block``: lower bound on the block size b (default: the half-bandwidth).
    Larger blocks mean fewer sequential block steps per factor/solve (each a loop
    iteration with fixed overhead) for more flops per step."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    n_nodes = n_dof // dim
    nr, nc = rows // dim, cols // dim
    graph = coo_matrix((np.ones(len(nr)), (nr, nc)), shape=(n_nodes, n_nodes)).tocsr()
    order = np.asarray(reverse_cuthill_mckee(graph, symmetric_mode=True))  # new -> old node
    node_pos = np.empty(n_nodes, dtype=np.int64)
    node_pos[order] = np.arange(n_nodes)
    pos = (node_pos[np.arange(n_dof) // dim] * dim + np.arange(n_dof) % dim).astype(np.int64)
    pr, pc = pos[rows], pos[cols]
    half_bw = int(np.max(np.abs(pr - pc))) if len(pr) else 0
    b = max(dim, int(np.ceil(max(half_bw, min_block, 1) / dim)) * dim)
    nb = int(np.ceil(n_dof / b))
    if nb == 1:
        b = n_dof
    perm = np.full(nb * b, n_dof, dtype=np.int64)
    perm[pos] = np.arange(n_dof)
    bi, bj = pr // b, pc // b
    ii, jj = pr % b, pc % b
    size = (2 * nb - 1) * b * b
    scatter = np.full(len(pr), size, dtype=np.int64)
    same = bi == bj
    scatter[same] = bi[same] * b * b + ii[same] * b + jj[same]
    sub = bi == bj + 1
    scatter[sub] = nb * b * b + bj[sub] * b * b + ii[sub] * b + jj[sub]
    assert np.all(np.abs(bi - bj) <= 1)
    return BandedLayout(perm=perm, pos=pos, scatter=scatter, n_dof=n_dof, nb=nb, b=b)
