"""Jλ, Jμ, M_γ and mass matrices: structure, patch test, independent element matrices."""

import numpy as np
import pytest

import rheojax as rj
from rheojax.fe._assembly import assemble, element_matrices
from rheojax.sim import lame_factors


def rigid_modes(nodes):
    x = nodes - nodes.mean(0)
    tx = np.zeros_like(x)
    tx[:, 0] = 1
    ty = np.zeros_like(x)
    ty[:, 1] = 1
    rot = np.c_[-x[:, 1], x[:, 0]]
    return np.stack([tx.ravel(), ty.ravel(), rot.ravel()], axis=1)


MESHES = {
    "rectangle": lambda: rj.mesh.rectangle(0.03, 0.015, 6, 3, diagonal="alternate"),
    "disk": lambda: rj.mesh.disk(0.02, 4),
    "polygon": lambda: rj.mesh.polygon([(0, 0), (1, 0), (1, 1), (0.5, 0.4), (0, 1)], 0.2),
}


@pytest.mark.parametrize("name", MESHES)
def test_symmetric_psd_rigid_null_space(name):
    mesh = MESHES[name]()
    asm = assemble(mesh, thickness=0.03)
    gl, gm = lame_factors(0.3)
    Jl, Jm = asm.dense(asm.Jl), asm.dense(asm.Jm)
    K = gl * Jl + gm * Jm
    for A in (Jl, Jm, K):
        assert np.allclose(A, A.T, atol=1e-14 * np.abs(A).max())
        assert np.linalg.eigvalsh(A).min() > -1e-10 * np.abs(A).max()
    R = rigid_modes(mesh.nodes)
    for A in (Jl, Jm, K):
        assert np.abs(A @ R).max() < 1e-10 * np.abs(A).max()
    for A in (Jm, K):  # exactly the 3 rigid modes, nothing else
        ev = np.linalg.eigvalsh(A)
        assert np.sum(ev < 1e-9 * ev.max()) == 3


def test_patch_uniform_strain_reproduced_exactly():
    """Impose an affine displacement on the boundary of an unstructured mesh: the
    interior solution of K u = 0 is that affine field (uniform strain) exactly."""
    mesh = rj.mesh.polygon([(0, 0), (1, 0), (1.2, 0.8), (0.3, 1.1), (-0.2, 0.5)], 0.15)
    asm = assemble(mesh)
    K = asm.dense(asm.stiffness(*lame_factors(0.27)))
    Fgrad = np.array([[1e-3, 4e-4], [-2e-4, -7e-4]])
    u_exact = (mesh.nodes @ Fgrad.T + np.array([1e-4, -3e-4])).ravel()
    b = mesh.boundary_nodes()
    c = np.r_[2 * b, 2 * b + 1]
    f = np.setdiff1d(np.arange(asm.n_dof), c)
    assert len(f) > 20  # a real interior
    u = u_exact.copy()
    u[f] = np.linalg.solve(K[np.ix_(f, f)], -K[np.ix_(f, c)] @ u_exact[c])
    assert np.abs(u - u_exact).max() < 1e-12 * np.abs(u_exact).max() * 1e3


def test_element_matrices_match_textbook_cst():
    """Jλ^e, Jμ^e from the textbook constant-strain triangle (b_i = y_j - y_k,
    c_i = x_k - x_j), and the energy of random displacements from an affine fit."""
    rng = np.random.default_rng(1)
    nodes = np.array([[0.0, 0.0], [0.013, 0.002], [0.004, 0.011]]) + rng.normal(0, 1e-3, (3, 2))
    mesh = rj.Mesh.oriented(nodes, [[0, 1, 2]])
    h = 0.025
    Jl, Jm, Mc, Ml = element_matrices(mesh, thickness=h, density=1000.0)
    (x1, y1), (x2, y2), (x3, y3) = mesh.nodes[mesh.elements[0]]
    A = 0.5 * ((x2 - x1) * (y3 - y1) - (x3 - x1) * (y2 - y1))
    b = np.array([y2 - y3, y3 - y1, y1 - y2])
    c = np.array([x3 - x2, x1 - x3, x2 - x1])
    B = np.zeros((3, 6))
    B[0, 0::2], B[1, 1::2], B[2, 0::2], B[2, 1::2] = b, c, c, b
    B /= 2 * A
    m = np.array([1.0, 1.0, 0.0])
    assert np.allclose(Jl[0], h * A * B.T @ np.outer(m, m) @ B, rtol=1e-12, atol=0)
    assert np.allclose(Jm[0], h * A * B.T @ np.diag([2.0, 2.0, 1.0]) @ B, rtol=1e-12, atol=0)
    # energy of a random nodal displacement, from the affine interpolant's gradient
    X = np.c_[mesh.nodes[mesh.elements[0]], np.ones(3)]
    for _ in range(3):
        ue = rng.normal(size=6)
        coef = np.linalg.solve(X, ue.reshape(3, 2))  # rows: d/dx, d/dy, const
        grad = coef[:2].T  # grad[i, j] = du_i/dx_j
        eps = 0.5 * (grad + grad.T)
        assert np.isclose(ue @ Jl[0] @ ue, h * A * np.trace(eps) ** 2, rtol=1e-10)
        assert np.isclose(ue @ Jm[0] @ ue, h * A * 2 * np.sum(eps * eps), rtol=1e-10)
    # mass: consistent rows sum to the lumped mass; total = rho h A per direction
    assert np.allclose(Mc[0].sum(axis=1), Ml[0])
    assert np.isclose(Ml[0].sum(), 2 * 1000.0 * h * A)


def test_global_mass_totals_and_spd():
    mesh = rj.mesh.disk(0.02, 4)
    asm = assemble(mesh, thickness=0.01, density=1200.0)
    total = 1200.0 * 0.01 * mesh.volumes.sum()
    ones_x = np.zeros(asm.n_dof)
    ones_x[0::2] = 1
    assert np.isclose(asm.mass_lumped[0::2].sum(), total)
    Mc = asm.dense(asm.mass_consistent)
    assert np.isclose(ones_x @ Mc @ ones_x, total)
    assert np.linalg.eigvalsh(Mc).min() > 0


def test_plane_stress_factor():
    gl_strain, gm = lame_factors(0.3, "strain")
    gl_stress, gm2 = lame_factors(0.3, "stress")
    assert gm == gm2 == pytest.approx(1 / 2.6)
    assert gl_strain == pytest.approx(0.3 / (1.3 * 0.4))
    assert gl_stress == pytest.approx(0.3 / (1 - 0.09))
    with pytest.raises(ValueError, match="plane"):
        lame_factors(0.3, "membrane")


def test_matvec_matches_dense():
    import jax.numpy as jnp

    mesh = rj.mesh.rectangle(1.0, 0.5, 5, 3)
    asm = assemble(mesh)
    K = asm.stiffness(0.4, 0.35)
    x = np.random.default_rng(0).normal(size=(asm.n_dof, 3))
    assert np.allclose(asm.matvec(jnp.asarray(K), jnp.asarray(x)), asm.dense(K) @ x, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("make", [lambda: rj.mesh.disk(1.0, 4), lambda: rj.mesh.box(1.0, 0.7, 0.5, 3, 2, 2)])
def test_row_form_matvec_matches_dense(make):
    """The ELLPACK row form used inside the time loop gives the same product, padding
    included (rows of different length), for vectors and stacks of vectors."""
    import jax.numpy as jnp

    asm = assemble(make())
    counts = np.bincount(asm.rows, minlength=asm.n_dof)
    assert counts.min() < counts.max() == asm.ell_cols.shape[1]  # padding is exercised
    K = jnp.asarray(asm.stiffness(0.4, 0.35))
    A = asm.dense(K)
    rng = np.random.default_rng(1)
    for shape in ((asm.n_dof,), (asm.n_dof, 3)):
        x = rng.normal(size=shape)
        y = asm.ell_matvec(asm.ell(K), jnp.asarray(x))
        assert np.allclose(y, A @ x, rtol=1e-12, atol=1e-12 * np.abs(A).max())
