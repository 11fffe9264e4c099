r"""Assembly of the mesh-only matrices Jλ, Jμ and the mass matrices.

For a linear simplex with strain-displacement matrix B (Voigt, engineering shear),
measure V (area or volume) and thickness h (2D; 1 in 3D):

.. math::

    J_λ^e = h V B^T m m^T B, \qquad J_μ^e = h V B^T D_μ B,

with m = [1, 1, 0] and D_μ = diag(2, 2, 1) in 2D, m = [1, 1, 1, 0, 0, 0] and
D_μ = diag(2, 2, 2, 1, 1, 1) in 3D. The unit-modulus stiffness is
M_γ = γλ Jλ + γμ Jμ. Everything here depends on the mesh alone and is computed once,
with numpy, vectorised over elements (no Python loop per element); the global
matrices are stored as one coalesced COO pattern (rows sorted) shared by Jλ, Jμ and
the consistent mass, plus the scatter map from element entries to that pattern.
Global degrees of freedom are numbered ``node * d + component``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..mesh._mesh import Mesh

__all__ = ["Assembly", "assemble", "coo_matvec", "element_gradients", "strain_matrices", "element_matrices"]


def element_gradients(nodes: np.ndarray, elements: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of the linear shape functions, (m, d+1, d), and element measures (m,)."""
    x = nodes[elements]  # (m, k, d)
    E = x[:, 1:, :] - x[:, :1, :]  # rows: edge vectors
    d = nodes.shape[1]
    vol = np.linalg.det(E) / (2.0 if d == 2 else 6.0)
    Einv = np.linalg.inv(E)  # x - x0 = E^T xi  =>  grad xi = E^{-T}: rows of inv(E)^T
    G_rest = np.transpose(Einv, (0, 2, 1))
    G0 = -G_rest.sum(axis=1, keepdims=True)
    return np.concatenate([G0, G_rest], axis=1), vol


def strain_matrices(G: np.ndarray) -> np.ndarray:
    """Voigt strain-displacement matrices B, (m, 3, 6) in 2D or (m, 6, 12) in 3D."""
    m, k, d = G.shape
    if d == 2:
        B = np.zeros((m, 3, 2 * k))
        B[:, 0, 0::2] = G[:, :, 0]
        B[:, 1, 1::2] = G[:, :, 1]
        B[:, 2, 0::2] = G[:, :, 1]
        B[:, 2, 1::2] = G[:, :, 0]
        return B
    B = np.zeros((m, 6, 3 * k))
    gx, gy, gz = G[:, :, 0], G[:, :, 1], G[:, :, 2]
    B[:, 0, 0::3] = gx
    B[:, 1, 1::3] = gy
    B[:, 2, 2::3] = gz
    B[:, 3, 1::3] = gz
    B[:, 3, 2::3] = gy
    B[:, 4, 0::3] = gz
    B[:, 4, 2::3] = gx
    B[:, 5, 0::3] = gy
    B[:, 5, 1::3] = gx
    return B


def element_matrices(mesh: Mesh, thickness: float = 1.0, density: float = 1.0):
    """Element Jλ^e, Jμ^e, consistent mass M^e (each (m, kd, kd)) and lumped mass (m, kd)."""
    G, vol = element_gradients(mesh.nodes, mesh.elements)
    d = mesh.dim
    k = d + 1
    h = thickness if d == 2 else 1.0
    B = strain_matrices(G)
    w = h * vol
    mvec = np.r_[np.ones(d), np.zeros(B.shape[1] - d)]
    Dmu = np.r_[2.0 * np.ones(d), np.ones(B.shape[1] - d)]
    mB = np.einsum("v,mvi->mi", mvec, B)
    Jl = w[:, None, None] * mB[:, :, None] * mB[:, None, :]
    Jm = w[:, None, None] * np.einsum("mvi,v,mvj->mij", B, Dmu, B)
    Mn = (np.ones((k, k)) + np.eye(k)) / (k * (k + 1))  # ∫ N_a N_b / V
    Mc = density * w[:, None, None] * np.kron(Mn, np.eye(d))[None]
    Ml = np.repeat((density * w / k)[:, None], k * d, axis=1)
    return Jl, Jm, Mc, Ml


class Assembly(eqx.Module):
    """Global Jλ, Jμ and mass matrices of a mesh on one sparse (COO) pattern.

    Attributes:
        rows, cols: coalesced pattern (sorted by row), shape (nnz,).
        Jl, Jm: values of Jλ and Jμ on the pattern (m: the stiffness of a body of unit
            modulus is γλ·Jl + γμ·Jm, in N/m per Pa).
        mass_lumped: diagonal mass per dof (kg).
        mass_consistent: consistent mass on the pattern (kg).
        ell_slot, ell_cols: the same pattern row by row, padded to the widest row
            (ELLPACK): slot ``nnz`` is padding. A product in this form is a gather
            and a row sum, no scatter: cheaper on CPU inside the time loop.
        n_dof, dim: sizes (static).
    """

    rows: Int[np.ndarray, " nnz"]
    cols: Int[np.ndarray, " nnz"]
    Jl: Float[np.ndarray, " nnz"]
    Jm: Float[np.ndarray, " nnz"]
    mass_consistent: Float[np.ndarray, " nnz"]
    mass_lumped: Float[np.ndarray, " ndof"]
    diag_index: Int[np.ndarray, " ndof"]
    ell_slot: Int[np.ndarray, "ndof w"]
    ell_cols: Int[np.ndarray, "ndof w"]
    n_dof: int = eqx.field(static=True)
    dim: int = eqx.field(static=True)

    def matvec(self, values: Float[Array, " nnz"], x: Float[Array, "ndof ..."]) -> Float[Array, "ndof ..."]:
        """y = A x for A given by ``values`` on this pattern (x may have trailing dims)."""
        return coo_matvec(self.rows, self.cols, self.n_dof, values, x, sorted_rows=True)

    def ell(self, values: Float[Array, " nnz"]) -> Float[Array, "ndof w"]:
        """``values`` rearranged row by row (ELLPACK; padding is zero). Do this once,
        outside a loop, and use :meth:`ell_matvec` inside it."""
        padded = jnp.concatenate([jnp.asarray(values), jnp.zeros((1,), jnp.asarray(values).dtype)])
        return padded[self.ell_slot]

    def ell_matvec(self, vals_ell: Float[Array, "ndof w"], x: Float[Array, "ndof ..."]) -> Float[Array, "ndof ..."]:
        """y = A x with A in the row form of :meth:`ell` (same result as :meth:`matvec`).

        The sum over a row's w slots is written out term by term: XLA fuses the w
        gathers, products and additions into one loop on CPU, where the
        gather-then-reduce ``jnp.sum(vals * x[cols], axis=1)`` materialises the gathered
        (ndof, w) array first."""
        trail = (1,) * (x.ndim - 1)
        y = None
        for j in range(vals_ell.shape[1]):
            term = vals_ell[:, j].reshape((-1,) + trail) * x[self.ell_cols[:, j]]
            y = term if y is None else y + term
        assert y is not None  # a pattern has at least one entry per row
        return y

    def stiffness(self, gl, gm) -> Float[Array, " nnz"]:
        """Values of M_γ = γλ Jλ + γμ Jμ."""
        return gl * jnp.asarray(self.Jl) + gm * jnp.asarray(self.Jm)

    def dense(self, values) -> np.ndarray:
        """Dense matrix (for tests and small problems)."""
        A = np.zeros((self.n_dof, self.n_dof))
        np.add.at(A, (self.rows, self.cols), np.asarray(values))
        return A


def coo_matvec(
    rows: Int[np.ndarray | Array, " nnz"],
    cols: Int[np.ndarray | Array, " nnz"],
    n: int,
    values: Float[Array, " nnz"],
    x: Float[Array, "n ..."],
    *,
    sorted_rows: bool = False,
) -> Float[Array, "n ..."]:
    """y = A x for A with ``values`` at (rows, cols) (x may have trailing dims)."""
    vals = values.reshape(values.shape + (1,) * (x.ndim - 1))
    return jax.ops.segment_sum(vals * x[cols], rows, num_segments=n, indices_are_sorted=sorted_rows)


def scatter_dofs(n: int, idx, vals: Float[Array, "k ..."]) -> Float[Array, "n ..."]:
    """A length-``n`` array (trailing dims as ``vals``) holding ``vals`` at ``idx``, zero elsewhere."""
    return jnp.zeros((n,) + vals.shape[1:], vals.dtype).at[idx].set(vals)


def assemble(mesh: Mesh, thickness: float = 1.0, density: float = 1.0, nodal_volume: bool = False) -> Assembly:
    """Assemble Jλ, Jμ and both mass matrices of ``mesh`` (vectorised, numpy).

    ``nodal_volume``: Jλ and Jμ of the averaged nodal volume (:mod:`rheojax.fe._volumetric`,
    B̄ = B with θ replaced by its nodal average), on the wider two-ring pattern."""
    if mesh.dim == 2 and not thickness > 0:
        raise ValueError(f"thickness must be > 0, got {thickness}")
    if not density > 0:
        raise ValueError(f"density must be > 0, got {density}")
    Jl, Jm, Mc, Ml = element_matrices(mesh, thickness, density)
    d = mesh.dim
    n_dof = mesh.n_nodes * d
    edofs = (mesh.elements[:, :, None] * d + np.arange(d)[None, None, :]).reshape(len(mesh.elements), -1)
    r = np.broadcast_to(edofs[:, :, None], Jl.shape).ravel()
    c = np.broadcast_to(edofs[:, None, :], Jl.shape).ravel()
    if nodal_volume:
        Jl_g, Jm_g = _nodal_volume_matrices(mesh, thickness, edofs, n_dof)
        extra = _two_ring_pattern(mesh, edofs, n_dof)
        r2, c2 = extra.row.astype(np.int64), extra.col.astype(np.int64)
    else:
        r2 = c2 = np.zeros(0, dtype=np.int64)
    key = np.r_[r.astype(np.int64) * n_dof + c, r2 * n_dof + c2]
    ukey, inv = np.unique(key, return_inverse=True)
    rows, cols = ukey // n_dof, ukey % n_dof
    nnz = len(ukey)
    inv_el = inv.ravel()[: r.size]

    def scatter(v):
        return np.bincount(inv_el, weights=v.ravel(), minlength=nnz)

    def on_pattern(A):
        A = A.tocoo()
        return np.bincount(np.searchsorted(ukey, A.row.astype(np.int64) * n_dof + A.col), weights=A.data, minlength=nnz)

    lumped = np.bincount(edofs.ravel(), weights=Ml.ravel(), minlength=n_dof)
    diag_index = np.searchsorted(ukey, np.arange(n_dof) * n_dof + np.arange(n_dof))
    counts = np.bincount(rows, minlength=n_dof)
    k_in_row = np.arange(nnz) - np.r_[0, np.cumsum(counts)[:-1]][rows]
    ell_slot = np.full((n_dof, counts.max()), nnz, dtype=np.int64)
    ell_cols = np.zeros((n_dof, counts.max()), dtype=np.int64)
    ell_slot[rows, k_in_row] = np.arange(nnz)
    ell_cols[rows, k_in_row] = cols
    return Assembly(
        rows=rows,
        cols=cols,
        Jl=on_pattern(Jl_g) if nodal_volume else scatter(Jl),
        Jm=on_pattern(Jm_g) if nodal_volume else scatter(Jm),
        mass_consistent=scatter(Mc),
        mass_lumped=lumped,
        diag_index=diag_index,
        ell_slot=ell_slot,
        ell_cols=ell_cols,
        n_dof=n_dof,
        dim=d,
    )


def _two_ring_pattern(mesh: Mesh, edofs: np.ndarray, n_dof: int):
    """The structural pattern of the averaged-nodal-volume matrices: dofs i, j couple
    when both lie on elements that share a node with one element. (Computed on ones:
    at small strain some of these entries cancel exactly on regular meshes, at finite
    strain they do not.)"""
    import scipy.sparse as sp

    m, k = mesh.elements.shape
    inc = sp.csr_matrix((np.ones(m * k), (np.repeat(np.arange(m), k), mesh.elements.ravel())), shape=(m, mesh.n_nodes))
    near = (inc @ inc.T).astype(bool).astype(float)  # elements sharing a node
    rows = np.repeat(np.arange(m), edofs.shape[1])
    dofs = sp.csr_matrix((np.ones(edofs.size), (rows, edofs.ravel())), shape=(m, n_dof))
    patch = (near @ dofs).astype(bool).astype(float)  # the dofs each element's J̄ depends on
    return (patch.T @ patch).tocoo()


def _nodal_volume_matrices(mesh: Mesh, thickness: float, edofs: np.ndarray, n_dof: int):
    """Global Jλ = Σ_e w_e b̄_e b̄_eᵀ and Jμ = Σ_e w_e B̄_eᵀ D_μ B̄_e (scipy sparse)."""
    import scipy.sparse as sp

    from ._volumetric import averaged_strain_matrices, averaging_matrix

    G, vol = element_gradients(mesh.nodes, mesh.elements)
    d = mesh.dim
    w = (thickness if d == 2 else 1.0) * vol
    B = strain_matrices(G)
    nv = B.shape[1]
    P = averaging_matrix(mesh.elements, w, mesh.n_nodes)
    Bbar = averaged_strain_matrices(B, edofs, P, n_dof, d)
    mvec = np.r_[np.ones(d), np.zeros(nv - d)]
    Dmu = np.r_[2.0 * np.ones(d), np.ones(nv - d)]
    m = len(w)
    div = sp.kron(sp.identity(m), sp.csr_matrix(mvec[None, :]), format="csr") @ Bbar  # θ̄_e rows
    Jl = (div.T @ sp.diags(w) @ div).tocsr()
    Jm = (Bbar.T @ sp.diags(np.repeat(w, nv) * np.tile(Dmu, m)) @ Bbar).tocsr()
    return Jl, Jm
