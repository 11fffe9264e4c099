r"""Finite-strain element laws on P1 simplices: neo-Hookean springs, viscous flow of
the Maxwell branches, the Newtonian dashpot, and their assembly.

Kinematics (total Lagrangian, one quadrature point per element): F = I + ∂u/∂X,
embedded in 3 x 3 (plane strain: F₃₃ = 1). Branch i has a viscous internal variable
C_v,i⁻¹ (the inverse viscous right Cauchy-Green tensor, I at rest), its elastic left
Cauchy-Green tensor is b_e = F C_v⁻¹ Fᵀ and its spring is compressible neo-Hookean,

.. math:: Ψ_i = \frac{μ_i}{2}(\operatorname{tr} b_e - 3 - 2\ln J_e) + \frac{λ_i}{2}(\ln J_e)^2,
          \qquad J_e = \det F \sqrt{\det C_v^{-1}},

with μ_i = E_i γμ, λ_i = E_i γλ (the small-strain model's Lamé factors). Its Kirchhoff
stress is τ_i = μ_i (b_e - I) + λ_i ln J_e I = E_i τ̂_i. The flow rule is the
small-strain dashpot law pushed forward (Reese & Govindjee 1998 with an isotropic
viscosity tensor η_i D(ν), D the unit-modulus elasticity tensor):

.. math:: -\tfrac12 \mathcal{L}_v b_e\, b_e^{-1} = r_i\, D^{-1} : \hat τ_i,
          \qquad r_i = E_i / η_i(κ),

i.e. d/dt C_v⁻¹ = -2 r_i F⁻¹ (D⁻¹:τ̂_i) b_e F⁻ᵀ. The state stores ξ_i = (I - C_v,i⁻¹)/2,
which is the viscous strain ε_v of the paper's model at small strain. The parallel
dashpot is τ₃ = c3 D : d, d = sym(Ḟ F⁻¹). Everything is objective (spatial tensors
transform with the rotation, C_v⁻¹ is a reference tensor), dissipates
E_i r_i τ̂_i : D⁻¹ : τ̂_i ≥ 0 per branch and c3 d : D : d ≥ 0 for the dashpot, and
linearises to the paper's model (``docs/finite.md`` has the derivation and tests).

Forces are gradients of the energies (``jax.grad``), tangents their element Hessians
(in closed form for the element formulation) scattered straight into the band layout of
:mod:`rheojax.fe._linalg`, so the pattern and the factorisation are those of the linear
model. The energies, the flow rule and the dashpot are written entry by entry with the
elements last (:mod:`rheojax.fe._tensor3`): XLA then fuses each law, and its
derivatives, into elementwise loops over the elements, and the plane-strain structure
of F and C_v⁻¹ is folded away while tracing. Where J ≤ 0 the logarithms use a
placeholder (1) so that no NaN reaches a value or a gradient; :func:`jacobians` tells
the callers, who reject such states.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..mesh._mesh import Mesh
from . import _tensor3 as t3
from ._assembly import Assembly, element_gradients
from ._linalg import Matrix
from ._linear import Layout

__all__ = [
    "per_element",
    "Elements",
    "elements",
    "n_components",
    "to_matrix",
    "to_components",
    "deformation_gradients",
    "jacobians",
    "peak_strain",
    "energy",
    "internal_force",
    "tangent_matrix",
    "flow",
    "dissipation_rate",
    "dashpot_force",
    "dashpot_matrix",
]

_SYM = {2: ((0, 0), (1, 1), (2, 2), (0, 1)), 3: ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))}


def n_components(dim: int) -> int:
    """Stored components of a symmetric internal variable: 4 in 2D (xx, yy, zz, xy;
    plane strain keeps the out-of-plane viscous flow), 6 in 3D."""
    return len(_SYM[dim])


def to_matrix(x: Float[Array, "... c"], dim: int) -> Float[Array, "... 3 3"]:
    """Symmetric 3 x 3 tensors from their stored components."""
    A = jnp.zeros(x.shape[:-1] + (3, 3), x.dtype)
    for k, (i, j) in enumerate(_SYM[dim]):
        A = A.at[..., i, j].set(x[..., k])
        if i != j:
            A = A.at[..., j, i].set(x[..., k])
    return A


def to_components(A: Float[Array, "... 3 3"], dim: int) -> Float[Array, "... c"]:
    """Stored components of symmetric 3 x 3 tensors (symmetrised)."""
    return _components_t(t3.of(A), dim, A[..., 0, 0])


class Elements(eqx.Module):
    """What the element laws need from a mesh (numpy, computed once).

    Attributes:
        G: reference gradients of the shape functions, (m, k, d).
        w: element measure times thickness (m² or m³ per unit depth), (m,).
        conn: element connectivity, (m, k).
        band_index: for each entry of each element matrix, its slot in the flat band
            storage of the layout (:meth:`rheojax.fe._linalg.BandedLayout.matrix_entries`),
            with the elements last: entry (r, c) of element e at (r·k·d + c)·m + e, as
            the element matrices are computed (:func:`_element_tangents`).
        node_volume: Σ w_e over the elements around each node, (n,) (averaged nodal
            volume only, else None; :mod:`rheojax.fe._volumetric`).
        seeds: with the averaged nodal volume, a colouring of the tangent's columns
            (no two columns of one colour share a row): one 0/1 seed vector per
            colour, (n_colours, ndof); ``entry_colour``, ``entry_row`` and
            ``entry_slot`` give, for each entry of the pattern, its colour, row and
            band slot. The tangent is then n_colours Hessian-vector products.

    (numpy when built; jax arrays where a solver carries them through its loop.)
        dim, n_dof: sizes (static); averaged: whether F̄ replaces F (static).
    """

    G: Float[np.ndarray | Array, "m k d"]
    w: Float[np.ndarray | Array, " m"]
    conn: Int[np.ndarray | Array, "m k"]
    band_index: Int[np.ndarray | Array, " e"]
    dim: int = eqx.field(static=True)
    n_dof: int = eqx.field(static=True)
    node_volume: Float[np.ndarray | Array, " n"] | None = None
    seeds: Float[np.ndarray | Array, "nc ndof"] | None = None
    entry_colour: Int[np.ndarray | Array, " nnz"] | None = None
    entry_row: Int[np.ndarray | Array, " nnz"] | None = None
    entry_slot: Int[np.ndarray | Array, " nnz"] | None = None
    averaged: bool = eqx.field(static=True, default=False)

    @property
    def n_elements(self) -> int:
        return int(self.w.shape[0])


def elements(mesh: Mesh, thickness: float, asm: Assembly, layout: Layout, averaged: bool = False) -> Elements:
    """:class:`Elements` of ``mesh`` on the assembly's pattern and band layout
    (``averaged``: F̄ of the averaged nodal volume; the pattern must be its two-ring one,
    :func:`rheojax.fe._assembly.assemble` with ``nodal_volume=True``)."""
    G, vol = element_gradients(mesh.nodes, mesh.elements)
    d = mesh.dim
    w = (thickness if d == 2 else 1.0) * vol
    edofs = (mesh.elements[:, :, None] * d + np.arange(d)[None, None, :]).reshape(len(mesh.elements), -1)
    r = np.broadcast_to(edofs[:, :, None], edofs.shape + (edofs.shape[1],)).ravel()
    c = np.broadcast_to(edofs[:, None, :], edofs.shape + (edofs.shape[1],)).ravel()
    ukey = asm.rows.astype(np.int64) * asm.n_dof + asm.cols
    p = np.searchsorted(ukey, r.astype(np.int64) * asm.n_dof + c)
    conn = np.asarray(mesh.elements)
    band_index = layout.scatter[p].reshape(len(conn), -1).T.ravel()  # the elements last
    if not averaged:
        return Elements(G=G, w=w, conn=conn, band_index=band_index, dim=d, n_dof=asm.n_dof)
    node_volume = np.bincount(mesh.elements.ravel(), weights=np.repeat(w, d + 1), minlength=mesh.n_nodes)
    colour = _distance2_colouring(asm.rows // d, asm.cols // d, mesh.n_nodes)
    nc = int(colour.max()) + 1
    dof_colour = (colour[:, None] * d + np.arange(d)[None, :]).ravel()  # colour of each dof (column)
    seeds = np.zeros((nc * d, asm.n_dof))
    seeds[dof_colour, np.arange(asm.n_dof)] = 1.0
    return Elements(
        G=G,
        w=w,
        conn=conn,
        band_index=band_index,
        dim=d,
        n_dof=asm.n_dof,
        node_volume=node_volume,
        seeds=seeds,
        entry_colour=dof_colour[asm.cols],
        entry_row=np.asarray(asm.rows),
        entry_slot=np.asarray(layout.scatter),
        averaged=True,
    )


def _distance2_colouring(rows: np.ndarray, cols: np.ndarray, n: int) -> np.ndarray:
    """Greedy colouring of the nodes such that two nodes that share a row of the
    (node-level) pattern differ in colour (Curtis, Powell & Reid's column grouping)."""
    import scipy.sparse as sp

    A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    A2 = sp.csr_matrix(A @ A)  # columns j, k conflict iff some row holds both
    colour = np.full(n, -1, dtype=np.int64)
    for j in range(n):
        nb = colour[A2.indices[A2.indptr[j] : A2.indptr[j + 1]]]
        used = np.zeros(len(nb) + 2, dtype=bool)
        used[nb[(nb >= 0) & (nb < len(used))]] = True
        colour[j] = int(np.argmin(used))
    return colour


# -- kinematics ------------------------------------------------------------------------


def _gradient_t(G, Ue) -> t3.Tensor3:
    """∂u/∂X of each element from its nodal values Ue (..., k, d), entry by entry with
    the elements last (in 2D the out-of-plane entries are structural zeros)."""
    d = G.shape[-1]
    H = jnp.einsum("...ai,...aj->ij...", Ue, G)  # (d, d, ...)
    return t3.tensor(lambda i, j: H[i, j] if i < d and j < d else 0.0)


def _gradient(G, Ue):
    """∂u/∂X of each element from its nodal values Ue (..., k, d), embedded in 3 x 3."""
    return t3.to_array(_gradient_t(G, Ue))


def _nodal(el: Elements, u: Float[Array, " ndof"]) -> Float[Array, "m k d"]:
    return u.reshape(-1, el.dim)[jnp.asarray(el.conn)]


def deformation_gradients(el: Elements, u: Float[Array, " ndof"]) -> Float[Array, "m 3 3"]:
    """F = I + ∂u/∂X per element (3 x 3; plane strain F₃₃ = 1)."""
    return jnp.eye(3) + _gradient(jnp.asarray(el.G), _nodal(el, u))


def _safe(J):
    """J where J > 0, else 1: keeps logarithms and inverses finite (and their
    gradients: the double-where pattern); callers reject states with J <= 0."""
    return jnp.where(J > 0, J, 1.0)


def _deformation_t(el: Elements, u: Float[Array, " ndof"]) -> t3.Tensor3:
    """F = I + ∂u/∂X per element, entry by entry (plane strain: F₃₃ = 1)."""
    return t3.shift(_gradient_t(jnp.asarray(el.G), _nodal(el, u)), 1.0)


def _averaged(el: Elements, F: t3.Tensor3) -> t3.Tensor3:
    """F̄ = (J̄/J)^{1/d} F with J̄ the averaged nodal volume (:mod:`rheojax.fe._volumetric`);
    F itself for the element formulation."""
    if not el.averaged:
        return F
    assert el.node_volume is not None
    J = _safe(t3.det(F))
    conn = jnp.asarray(el.conn)
    k = conn.shape[1]
    Jn = jax.ops.segment_sum(jnp.repeat(jnp.asarray(el.w) * J, k), conn.ravel(), num_segments=el.n_dof // el.dim)
    Jbar = jnp.mean((Jn / jnp.asarray(el.node_volume))[conn], axis=1)
    s = (Jbar / J) ** (1.0 / el.dim)
    d = el.dim
    return t3.tensor(lambda i, j: t3.mul(s, F[i][j]) if i < d and j < d else F[i][j])


def _modified_t(el: Elements, u: Float[Array, " ndof"]) -> t3.Tensor3:
    return _averaged(el, _deformation_t(el, u))


@eqx.filter_jit
def modified_gradients(el: Elements, u: Float[Array, " ndof"]) -> Float[Array, "m 3 3"]:
    """The deformation gradient every element law sees: F, or F̄ with the averaged
    nodal volume."""
    return t3.to_array(_modified_t(el, u))


@eqx.filter_jit
def jacobians(el: Elements, u: Float[Array, " ndof"]) -> Float[Array, " m"]:
    """J = det F per element (area or volume ratio)."""
    return jnp.asarray(t3.det(_deformation_t(el, u)))


def peak_strain(el: Elements, u: Float[Array, " ndof"], finite: bool) -> Float[Array, ""]:
    """Largest principal strain magnitude over the elements: Hencky (ln of the
    principal stretches) for finite kinematics, the linearised strain for small."""
    H = _gradient(jnp.asarray(el.G), _nodal(el, u))
    if finite:
        F = jnp.eye(3) + H
        lam2 = _sym_eigvals(jnp.swapaxes(F, -1, -2) @ F, el.dim)
        e = 0.5 * jnp.log(jnp.where(lam2 > 0, lam2, 1.0))
    else:
        e = _sym_eigvals(0.5 * (H + jnp.swapaxes(H, -1, -2)), el.dim)
    return jnp.max(jnp.abs(e))


def _sym_eigvals(A: Float[Array, "... 3 3"], dim: int) -> Float[Array, "... 3"]:
    """Eigenvalues of symmetric 3 x 3 matrices. In 2D (plane strain: A₁₃ = A₂₃ = 0)
    in closed form, m ± √(d² + b²) and A₃₃: LAPACK's batched eigvalsh costs ~0.4 µs a
    matrix plus its call, and this runs at every save time for every element (it was
    3/4 of a batched 91-node sweep). The root's derivative is taken as zero where
    d = b = 0 (repeated eigenvalues), like the subgradient of the spectral radius."""
    if dim == 3:
        return jnp.linalg.eigvalsh(A)
    m = 0.5 * (A[..., 0, 0] + A[..., 1, 1])
    d = 0.5 * (A[..., 0, 0] - A[..., 1, 1])
    b = 0.5 * (A[..., 0, 1] + A[..., 1, 0])
    s = d**2 + b**2
    pos = s > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)
    return jnp.stack([m - r, m + r, A[..., 2, 2]], axis=-1)


# -- springs -----------------------------------------------------------------------------


def _ln_je_t(F: t3.Tensor3, Cvi: t3.Tensor3):
    return jnp.log(_safe(t3.det(F))) + 0.5 * jnp.log(_safe(t3.det(Cvi)))


def _neo_hookean_t(F: t3.Tensor3, Cvi: t3.Tensor3, mu, lam):
    """Ψ per unit reference volume, entry by entry (:mod:`rheojax.fe._tensor3`)."""
    C = t3.matmul(t3.transpose(F), F)
    I1e = t3.ddot(Cvi, C)  # tr(C_v^-1 C) = tr b_e (both symmetric)
    lnJ = _ln_je_t(F, Cvi)
    return 0.5 * mu * (I1e - 3.0 - 2.0 * lnJ) + 0.5 * lam * lnJ**2


def _neo_hookean(F, Cvi, mu, lam):
    """Ψ per unit reference volume; F, Cvi (..., 3, 3)."""
    return _neo_hookean_t(t3.of(F), t3.of(Cvi), mu, lam)


def per_element(x: Float[ArrayLike, " N *em"]) -> Float[Array, "N _m"]:
    """A branch parameter, one per branch (N,) or per branch and element (N, m), as an
    array that broadcasts against (N, m): (N, 1) or (N, m)."""
    x = jnp.asarray(x)
    return x[:, None] if x.ndim == 1 else x


def _by_element(x: Float[ArrayLike, " *em"], m: int) -> Float[Array, " m"]:
    return jnp.broadcast_to(jnp.asarray(x), (m,))


def _branch_t(xi: Float[Array, "N m c"], dim: int) -> t3.Tensor3:
    """C_v⁻¹ = I - 2ξ of every branch and element, entry by entry ((N, m) each; in 2D
    the out-of-plane shears are structural zeros)."""
    at = {ij: k for k, ij in enumerate(_SYM[dim])}

    def entry(i, j):
        k = at.get((i, j), at.get((j, i)))
        if k is None:
            return 0.0
        return (1.0 if i == j else 0.0) - 2.0 * xi[..., k]

    return t3.tensor(entry)


def _components_t(A: t3.Tensor3, dim: int, like) -> Float[Array, "... c"]:
    """Stored components of a symmetric tensor given entry by entry (symmetrised;
    structural entries broadcast to ``like``'s shape)."""
    sym = [t3.mul(0.5, t3.add(A[i][j], A[j][i])) for i, j in _SYM[dim]]
    return jnp.stack([jnp.broadcast_to(jnp.asarray(c, like.dtype), like.shape) for c in sym], axis=-1)


@eqx.filter_jit
def energy(
    el: Elements,
    u: Float[Array, " ndof"],
    xi: Float[Array, "N m c"],
    mu: Float[Array, " N *em"],
    lam: Float[Array, " N *em"],
) -> Float[Array, ""]:
    """Stored energy Σ_e w_e Σ_i Ψ_i (J per unit depth in 2D). ``mu``, ``lam``: the
    branches' Lamé moduli, (N,) or per element (N, m) (a heterogeneous body)."""
    return _weighted_energy(el, u, xi, mu, lam, jnp.ones(jnp.shape(mu)[:1]))


def _weighted_energy(el: Elements, u, xi, mu, lam, weights):
    psi = _neo_hookean_t(_modified_t(el, u), _branch_t(xi, el.dim), per_element(mu), per_element(lam))
    return jnp.sum(jnp.asarray(el.w) * jnp.sum(per_element(weights) * psi, axis=0))


@eqx.filter_jit
def internal_force(
    el: Elements,
    u: Float[Array, " ndof"],
    xi: Float[Array, "N m c"],
    mu: Float[Array, " N *em"],
    lam: Float[Array, " N *em"],
) -> Float[Array, " ndof"]:
    """∂(stored energy)/∂u: the springs' nodal forces on the body's dofs (N)."""
    return jax.grad(energy, argnums=1)(el, u, xi, mu, lam)


def _band(layout: Layout, el: Elements, Ke):
    """Element matrices stored with the elements last, (kd·kd, m), summed into the
    layout's matrix form."""
    return layout.matrix_entries(Ke.ravel(), el.band_index)


@eqx.filter_jit
def tangent_matrix(
    el: Elements,
    layout: Layout,
    u: Float[Array, " ndof"],
    xi: Float[Array, "N m c"],
    mu: Float[Array, " N *em"],
    lam: Float[Array, " N *em"],
    weights: Float[ArrayLike, " N *em"] | None = None,
) -> Matrix:
    """The tangent stiffness Σ_i weights_i ∂²Ψ_i/∂u² (element Hessians in closed form,
    :func:`_element_tangents`; with the averaged nodal volume, whose F̄ couples an
    element to its nodes' neighbours, Hessian-vector products on the column colouring)
    in the layout's matrix form (:meth:`rheojax.fe._linalg.BandedLayout.matrix`)."""
    wts = jnp.ones(jnp.shape(mu)[:1]) if weights is None else jnp.asarray(weights)
    if el.averaged:
        assert el.seeds is not None and el.entry_colour is not None and el.entry_row is not None
        assert el.entry_slot is not None
        grad = jax.grad(_weighted_energy, argnums=1)

        def hvp(seed):
            return jax.jvp(lambda x: grad(el, x, xi, mu, lam, wts), (u,), (seed,))[1]

        HV = jax.vmap(hvp)(jnp.asarray(el.seeds))  # (n_colours, ndof)
        vals = HV[jnp.asarray(el.entry_colour), jnp.asarray(el.entry_row)]
        return layout.matrix_entries(vals, el.entry_slot)
    shape = (xi.shape[0], el.n_elements)
    mu_e, lam_e, w_e = (jnp.broadcast_to(per_element(x), shape) for x in (mu, lam, wts))  # (N, m)
    Ke = _element_tangents(
        jnp.asarray(el.G), jnp.asarray(el.w), _deformation_t(el, u), _branch_t(xi, el.dim), mu_e, lam_e, w_e
    )
    return _band(layout, el, Ke)


def _element_tangents(G, w, F: t3.Tensor3, Cvi: t3.Tensor3, mu, lam, weights) -> Float[Array, "kd_kd m"]:
    """Element Hessians w Σ_i weights_i ∂²Ψ_i/∂U_e² of the neo-Hookean branches in closed
    form, entry by entry with the elements last: (k·d·k·d, m), the entries in (node,
    component) x (node, component) order. With P = μ(F C_v⁻¹ - F⁻ᵀ) + λ ln Jₑ F⁻ᵀ,
    ∂P_iJ/∂F_kL = μ δ_ik C_v⁻¹_JL + (μ - λ ln Jₑ) F⁻¹_Jk F⁻¹_Li + λ F⁻¹_Ji F⁻¹_Lk; with the
    shape gradients G (∂F/∂U_e) and B = G F⁻¹ that is, per node pair (a, b),
    μ (G C_v⁻¹ Gᵀ)_ab δ_pq + (μ - λ ln Jₑ) B_aq B_bp + λ B_ap B_bq. An inverted element
    (J ≤ 0) keeps only the first term, as the energy's derivatives do where
    :func:`_safe` holds ln J at 0. G (m, k, d); F per element and Cvi per branch and
    element (:mod:`rheojax.fe._tensor3`); mu, lam, weights (N, m)."""
    _, k, d = G.shape
    pos = jnp.asarray(t3.det(F) > 0, G.dtype)
    g = [[G[:, a, j] for j in range(d)] for a in range(k)]
    B = _shape_by_inverse(G, F)
    cw = weights * w[None]
    # Σ_i cw_i μ_i C_v⁻¹ per element, then G (that) Gᵀ per node pair
    M = [[jnp.sum(cw * mu * Cvi[i][j], axis=0) for j in range(d)] for i in range(d)]
    GM = [[sum(g[a][i] * M[i][j] for i in range(d)) for j in range(d)] for a in range(k)]
    GCG = [[sum(GM[a][j] * g[b][j] for j in range(d)) for b in range(k)] for a in range(k)]
    c2 = pos * jnp.sum(cw * (mu - lam * _ln_je_t(F, Cvi)), axis=0)  # (m,)
    c3 = pos * jnp.sum(cw * lam, axis=0)
    return _node_pair_matrices(B, GCG, c2, c3)


def _shape_by_inverse(G, F: t3.Tensor3):
    """B = G F⁻¹ per element, entry by entry: B[a][q] (m,) for node a and component q
    (F⁻¹ with J held at 1 where J ≤ 0, as :func:`_safe`)."""
    _, k, d = G.shape
    Finv = t3.inverse(F, _safe(t3.det(F)))
    return [[sum(G[:, a, j] * Finv[j][q] for j in range(d)) for q in range(d)] for a in range(k)]


def _node_pair_matrices(B, S, c2, c3) -> Float[Array, "kd_kd m"]:
    """Symmetric element matrices of the form S_ab δ_pq + c2 B_aq B_bp + c3 B_ap B_bq
    (node pair (a, b), components (p, q)), entry by entry: (k·d·k·d, m) with the
    elements last; S symmetric in (a, b), given entry by entry; c2, c3 (m,)."""
    k, d = len(B), len(B[0])
    kd = k * d
    entry = {}
    for r in range(kd):
        a, p = divmod(r, d)
        for c in range(r + 1):  # each entry below the diagonal is the one above it
            b, q = divmod(c, d)
            entry[r, c] = entry[c, r] = (S[a][b] if p == q else 0.0) + c2 * B[a][q] * B[b][p] + c3 * B[a][p] * B[b][q]
    return jnp.stack([entry[r, c] for r in range(kd) for c in range(kd)])


# -- viscous flow ----------------------------------------------------------------------


def _flow_t(F: t3.Tensor3, Cvi: t3.Tensor3, gl, gm) -> tuple[t3.Tensor3, t3.Tensor3, t3.Tensor3]:
    """b_e, τ̂ = τ/E and A = D⁻¹:τ̂ of every branch, entry by entry; gl, gm scalars or
    per element (m,)."""
    b = t3.matmul(t3.matmul(F, Cvi), t3.transpose(F))
    tau = t3.shift(t3.scale(t3.shift(b, -1.0), gm), gl * _ln_je_t(F, Cvi))
    A = t3.scale(t3.shift(tau, -gl / (3.0 * gl + 2.0 * gm) * t3.trace(tau)), 1.0 / (2.0 * gm))
    return b, tau, A


def _flow_tensors(F, Cvi, gl, gm):
    """b_e, τ̂ = τ/E and A = D⁻¹:τ̂ of one branch (..., m, 3, 3); gl, gm scalars or
    per element (m,)."""
    return tuple(t3.to_array(T) for T in _flow_t(t3.of(F), t3.of(Cvi), gl, gm))


@eqx.filter_jit
def flow(
    el: Elements,
    u: Float[Array, " ndof"],
    xi: Float[Array, "N m c"],
    rates: Float[Array, " N *em"],
    gl: Float[ArrayLike, " *em"],
    gm: Float[ArrayLike, " *em"],
) -> Float[Array, "N m c"]:
    """dξ/dt of every branch: ξ̇ = r F⁻¹ (D⁻¹:τ̂) b_e F⁻ᵀ (ξ = (I - C_v⁻¹)/2; F̄ for F
    with the averaged nodal volume)."""
    F = _modified_t(el, u)
    Finv = t3.inverse(F, _safe(t3.det(F)))
    b, _, A = _flow_t(F, _branch_t(xi, el.dim), gl, gm)
    rate = t3.scale(t3.matmul(t3.matmul(Finv, t3.matmul(A, b)), t3.transpose(Finv)), per_element(rates))
    return _components_t(rate, el.dim, xi[..., 0])


def dissipation_rate(
    el: Elements,
    u: Float[Array, " ndof"],
    xi: Float[Array, "N m c"],
    E: Float[Array, " N *em"],
    rates: Float[Array, " N *em"],
    gl: Float[ArrayLike, " *em"],
    gm: Float[ArrayLike, " *em"],
) -> Float[Array, ""]:
    """Power dissipated by the branch dashpots, Σ_e w_e Σ_i E_i r_i τ̂_i : D⁻¹ : τ̂_i (W)."""
    _, tau, A = _flow_t(_modified_t(el, u), _branch_t(xi, el.dim), gl, gm)
    per = per_element(E * rates) * t3.ddot(tau, A)
    return jnp.sum(jnp.asarray(el.w) * jnp.sum(per, axis=0))


# -- the Newtonian dashpot ---------------------------------------------------------------


def _dashpot_potential(F: t3.Tensor3, Fdot: t3.Tensor3, c, gl, gm):
    """½ c d : D : d per unit reference volume, d = sym(Ḟ F⁻¹), entry by entry."""
    L = t3.matmul(Fdot, t3.inverse(F, _safe(t3.det(F))))
    d = t3.scale(t3.tensor(lambda i, j: t3.add(L[i][j], L[j][i])), 0.5)
    tr = t3.trace(d)
    return 0.5 * c * (gl * tr**2 + 2.0 * gm * t3.ddot(d, d))


def _dissipation_potential(el: Elements, u, v, c, gl, gm):
    F = _deformation_t(el, u)
    Fdot = _gradient_t(jnp.asarray(el.G), _nodal(el, v))
    return jnp.sum(jnp.asarray(el.w) * _dashpot_potential(F, Fdot, c, gl, gm))


@eqx.filter_jit
def dashpot_force(
    el: Elements,
    u: Float[Array, " ndof"],
    v: Float[Array, " ndof"],
    c: Float[ArrayLike, " *em"],
    gl: Float[ArrayLike, " *em"],
    gm: Float[ArrayLike, " *em"],
) -> Float[Array, " ndof"]:
    """Nodal force of a Newtonian dashpot of viscosity c (τ = c D:d); linear in v."""
    return jax.grad(_dissipation_potential, argnums=2)(el, u, v, c, gl, gm)


@eqx.filter_jit
def dashpot_matrix(
    el: Elements,
    layout: Layout,
    u: Float[Array, " ndof"],
    c: Float[ArrayLike, " *em"],
    gl: Float[ArrayLike, " *em"],
    gm: Float[ArrayLike, " *em"],
) -> Matrix:
    """∂(dashpot force)/∂v at displacement u, in band form: the Hessian of the
    dissipation potential ½ c d : D : d (d = sym(Ḟ F⁻¹) = sym(Σ_a v_a ⊗ B_a), B = G F⁻¹)
    in the element velocities, per node pair (a, b) and components (p, q)
    c w [γ_μ ((B Bᵀ)_ab δ_pq + B_aq B_bp) + γ_λ B_ap B_bq] (F, not F̄: the dashpot acts on
    the element's own rate of deformation)."""
    G, m = jnp.asarray(el.G), el.n_elements
    k = G.shape[1]
    B = _shape_by_inverse(G, _deformation_t(el, u))
    cw = jnp.asarray(el.w) * _by_element(c, m)
    cmu, clam = cw * _by_element(gm, m), cw * _by_element(gl, m)
    d = el.dim
    BB = [[cmu * sum(B[a][q] * B[b][q] for q in range(d)) for b in range(k)] for a in range(k)]
    return _band(layout, el, _node_pair_matrices(B, BB, cmu, clam))
