"""The sparse direct linear-solver backend: the matrix on its assembly pattern, factorised
by PARDISO on the host (:mod:`rheojax.fe._pardiso`) behind ``jax.pure_callback``.

It has the interface of :class:`rheojax.fe._linalg.BandedLayout` (a matrix is a tuple of
arrays, here ``(values,)`` on the pattern; factor the free-free block for a constraint
mask, solve, multiply), so the modes run on either. Its cost grows with the fill of a
nested-dissection ordering instead of the band: in 3D and on large 2D meshes it is
several times faster and needs far less memory.

Derivatives are exact: every solve is a ``lax.custom_linear_solve`` whose matrix-vector
product is the (differentiable) sparse product, so forward and reverse mode
differentiate through it implicitly (tangent solves with the same factorisation,
transposed solves with PARDISO's transposed solve), and ``jax.vmap`` runs the host
solves of a batch one by one.

Coulomb friction's row operation E (:class:`~rheojax.fe._linalg.RowMix`) mixes rows of
one node; the pattern couples whole nodes, so E A stays on the pattern, and is
factorised as nonsymmetric.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._assembly import coo_matvec
from ._linalg import AnyFactor, NodeCoupling, RowMix, free_columns
from ._pardiso import PardisoPool, require

__all__ = ["HostPool", "PatternLayout", "SparseLayout", "SparseFactor", "pattern_slots", "sparse_layout"]


class SparseFactor(eqx.Module):
    """A factorisation of the sparse backend: the values of the (masked) matrix it
    factorises, and whether that succeeded. The numeric factorisation itself lives in
    the layout's host pool, found again by these values."""

    values: Float[Array, " nnz"]
    ok: Bool[Array, ""]
    symmetric: bool = eqx.field(static=True)


class HostPool(Protocol):
    """What a pattern backend's host side does: factorise (or set up) a matrix given
    by its values on the pattern, solve with it, and say how much it may hold."""

    @property
    def bytes_estimate(self) -> int: ...

    def factor(self, values: np.ndarray, symmetric: bool) -> bool: ...

    def solve(self, values: np.ndarray, rhs: np.ndarray, symmetric: bool, transposed: bool = False) -> np.ndarray: ...


_L = TypeVar("_L", bound="PatternLayout")


class PatternLayout(eqx.Module):
    """A matrix on a sparse assembly pattern: what the sparse backends share (the
    direct one, :class:`SparseLayout`, and the iterative one,
    :class:`rheojax.fe._iterative.IterativeLayout`). They differ in their host
    :attr:`pool` (:class:`HostPool`), which factorises and solves; the rest (products,
    masks, the differentiable solve around the host call) is theirs in common.

    Attributes:
        rows, cols: the pattern, (nnz,), in assembly order.
        diag: the slot of each diagonal entry, (n_dof,).
        scatter: identity map of the pattern's slots (nnz marks discarded entries), the
            counterpart of :attr:`BandedLayout.scatter`.
        node_slot: for entry (i, j), the slot of (i's node, component c; j), (nnz, dim).
    """

    rows: Int[np.ndarray, " nnz"]
    cols: Int[np.ndarray, " nnz"]
    diag: Int[np.ndarray, " ndof"]
    scatter: Int[np.ndarray, " nnz"]
    node_slot: Int[np.ndarray, "nnz d"]
    n_dof: int = eqx.field(static=True)
    dim: int = eqx.field(static=True)
    pool: eqx.AbstractVar[HostPool]

    @classmethod
    def on_pattern(
        cls: type[_L], rows: np.ndarray, cols: np.ndarray, n_dof: int, dim: int, pool_of: Callable[..., HostPool]
    ) -> _L:
        """The layout of a node-blocked pattern (rows, cols) on ``n_dof = n_nodes * dim``
        dofs, its host pool ``pool_of(rows, cols)``."""
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        diag, node_slot = pattern_slots(rows, cols, n_dof, dim)
        return cls(
            rows=rows,
            cols=cols,
            diag=diag,
            scatter=np.arange(len(rows)),
            node_slot=node_slot,
            pool=pool_of(rows, cols),
            n_dof=n_dof,
            dim=dim,
        )

    @property
    def host_bytes(self) -> int:
        """Bytes the host pool may hold (all slots filled)."""
        return self.pool.bytes_estimate

    @property
    def matrix_bytes(self) -> int:
        """Bytes of one matrix on the pattern."""
        return len(self.rows) * 8

    # -- matrices ---------------------------------------------------------------------

    def matrix(self, values: Float[Array, " nnz"]) -> tuple[Float[Array, " nnz"]]:
        return (jnp.asarray(values),)

    def matrix_entries(self, values: Float[Array, " e"], index: Int[ArrayLike, " e"]) -> tuple[Float[Array, " nnz"]]:
        nnz = len(self.rows)
        return (jax.ops.segment_sum(jnp.asarray(values), jnp.asarray(index), num_segments=nnz + 1)[:nnz],)

    def _product(self, values, x):
        return coo_matvec(jnp.asarray(self.rows), jnp.asarray(self.cols), self.n_dof, values, x)

    def matvec(self, M: tuple[Float[Array, " nnz"], ...], x: Float[Array, " ndof"]) -> Float[Array, " ndof"]:
        return self._product(M[0], x)

    def with_coupling(
        self, M: tuple[Float[Array, " nnz"], ...], C: NodeCoupling, scale: Float[ArrayLike, ""]
    ) -> tuple[Float[Array, " nnz"]]:
        d = jnp.asarray(self.diag)[C.dofs]
        off = jnp.asarray(self.node_slot)[d, C.partner % self.dim]
        return (M[0].at[d].add(scale * C.diag).at[off].add(scale * C.off),)

    def shifted(self, M: tuple[Float[Array, " nnz"], ...], s: Float[ArrayLike, ""]) -> tuple[Float[Array, " nnz"]]:
        return (M[0].at[jnp.asarray(self.diag)].add(s),)

    def mean_free_diagonal(
        self, M: tuple[Float[Array, " nnz"], ...], free: Float[ArrayLike, " ndof"]
    ) -> Float[Array, ""]:
        f = jnp.asarray(free, M[0].dtype)
        return jnp.sum(jnp.abs(M[0][jnp.asarray(self.diag)]) * f) / jnp.maximum(jnp.sum(f), 1.0)

    def _mask(self, values, free):
        f = jnp.asarray(free, values.dtype)
        r, c = jnp.asarray(self.rows), jnp.asarray(self.cols)
        return values * f[r] * f[c] + jnp.where(r == c, 1.0 - f[r], 0.0)

    def _mixed(self, values, mix: RowMix):
        """The values of E A (row ``mix.dofs[k]`` gains ``mix.coef[k]`` times row
        ``mix.src[k]``, a dof of the same node)."""
        coef = jnp.zeros(self.n_dof, values.dtype).at[mix.dofs].add(mix.coef)
        comp = jnp.zeros(self.n_dof, jnp.asarray(mix.src).dtype).at[mix.dofs].set(mix.src % self.dim)
        r = jnp.asarray(self.rows)
        src_slot = jnp.take_along_axis(jnp.asarray(self.node_slot), comp[r][:, None], axis=1)[:, 0]
        return values + coef[r] * values[src_slot]

    # -- factorisations and solves ----------------------------------------------------

    def _host_factor(self, values: np.ndarray, symmetric: bool) -> bool:
        return self.pool.factor(values, symmetric)

    def _host_solve(self, values: np.ndarray, rhs: np.ndarray, symmetric: bool, transposed: bool) -> np.ndarray:
        return self.pool.solve(values, rhs, symmetric, transposed)

    def _factor(self, values, symmetric: bool) -> SparseFactor:
        def host(v):
            return np.asarray(self._host_factor(np.asarray(v), symmetric))

        ok = jax.pure_callback(host, jax.ShapeDtypeStruct((), jnp.bool_), values, vmap_method="sequential")
        return SparseFactor(values, ok, symmetric)

    def factor(self, values: Float[Array, " nnz"], free: Float[ArrayLike, " ndof"]) -> SparseFactor:
        return self.factor_matrix(self.matrix(values), free)

    def factor_matrix(self, M: tuple[Float[Array, " nnz"], ...], free: Float[ArrayLike, " ndof"]) -> SparseFactor:
        return self._factor(self._mask(M[0], free), True)

    def factor_matrix_mixed(
        self, M: tuple[Float[Array, " nnz"], ...], mix: RowMix, free: Float[ArrayLike, " ndof"]
    ) -> SparseFactor:
        return self._factor(self._mask(self._mixed(M[0], mix), free), False)

    @staticmethod
    def factor_ok(fac: AnyFactor) -> Bool[Array, ""]:
        return fac.ok

    def _solve(self, values, rhs, symmetric: bool):
        def host(v, b, transposed):
            return self._host_solve(np.asarray(v), np.asarray(b), symmetric, transposed).astype(b.dtype)

        def callback(v, b, transposed):
            out = jax.ShapeDtypeStruct(b.shape, b.dtype)
            return jax.pure_callback(lambda v, b: host(v, b, transposed), out, v, b, vmap_method="sequential")

        return jax.lax.custom_linear_solve(
            lambda x: self._product(values, x),
            rhs,
            solve=lambda _, b: callback(values, b, False),
            transpose_solve=lambda _, b: callback(values, b, True),
            symmetric=symmetric,
        )

    def solve(
        self, fac: AnyFactor, rhs: Float[Array, "ndof ..."], free: Float[ArrayLike, " ndof"]
    ) -> Float[Array, "ndof ..."]:
        """x_f = A_ff⁻¹ rhs_f, x_c = 0 (``fac`` a :class:`SparseFactor` of this layout)."""
        f = free_columns(free, rhs)
        return self._solve(fac.values, rhs * f, fac.symmetric) * f

    def solve_values(
        self, values: Float[Array, " nnz"], rhs: Float[Array, "ndof ..."], free: Float[ArrayLike, " ndof"]
    ) -> Float[Array, "ndof ..."]:
        f = free_columns(free, rhs)
        return self._solve(self._mask(jnp.asarray(values), free), rhs * f, True) * f

    def solve_values_mixed(
        self,
        values: Float[Array, " nnz"],
        mix: RowMix,
        rhs: Float[Array, "ndof ..."],
        free: Float[ArrayLike, " ndof"],
    ) -> Float[Array, "ndof ..."]:
        """x_f = (E A)_ff⁻¹ rhs_f (rhs already premultiplied by E)."""
        f = free_columns(free, rhs)
        return self._solve(self._mask(self._mixed(jnp.asarray(values), mix), free), rhs * f, False) * f


class SparseLayout(PatternLayout):
    """The sparse direct backend on a pattern (see the module docstring): its
    factorisations live in :attr:`pool`, MKL PARDISO on the host."""

    pool: PardisoPool = eqx.field(static=True)

    name = "sparse"


def pattern_slots(rows: np.ndarray, cols: np.ndarray, n_dof: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(diag, node_slot) of a node-blocked pattern (see :class:`PatternLayout`)."""
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    nnz = len(rows)
    key = rows * n_dof + cols
    order = np.argsort(key)
    sorted_keys = key[order]

    def slot_of(r, c):
        k = r * n_dof + c
        i = np.searchsorted(sorted_keys, k)
        if np.any(i >= nnz) or np.any(sorted_keys[np.minimum(i, nnz - 1)] != k):
            raise ValueError("the pattern does not couple whole nodes (or lacks a diagonal entry)")
        return order[i]

    diag = slot_of(np.arange(n_dof), np.arange(n_dof))
    node = rows // dim
    node_slot = np.stack([slot_of(node * dim + c, cols) for c in range(dim)], axis=1)
    return diag, node_slot


def sparse_layout(rows: np.ndarray, cols: np.ndarray, n_dof: int, dim: int) -> SparseLayout:
    """The sparse backend for the (node-blocked) pattern (rows, cols) on
    ``n_dof = n_nodes * dim`` dofs; raises ImportError where pypardiso is missing."""
    require()
    return SparseLayout.on_pattern(rows, cols, n_dof, dim, lambda r, c: PardisoPool(r, c, n_dof))
