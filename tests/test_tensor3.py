"""The entry-wise 3 x 3 algebra of the finite-strain element laws
(:mod:`rheojax.fe._tensor3`): against numpy's dense algebra, with the plane-strain
structure folded away, and the element laws built on it against dense reference
formulas written here."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj
from rheojax.fe import _hyperelastic as hy
from rheojax.fe import _tensor3 as t3
from rheojax.sim._discretisation import Discretisation


def _dense(rng, plane: bool, shape=(5, 7)):
    A = rng.normal(size=shape + (3, 3)) + 2.0 * np.eye(3)
    if plane:
        A[..., 2, :2] = A[..., :2, 2] = 0.0
    return A


def _plane(A):
    """A plane tensor entry by entry: the out-of-plane shears as structural zeros."""
    return t3.tensor(lambda i, j: 0.0 if (i == 2) != (j == 2) else jnp.asarray(A[..., i, j]))


@pytest.mark.parametrize("plane", [False, True])
def test_the_entrywise_algebra_is_numpys(plane):
    rng = np.random.default_rng(3)
    A, B = _dense(rng, plane), _dense(rng, plane)
    wrap = _plane if plane else (lambda X: t3.of(jnp.asarray(X)))
    a, b = wrap(A), wrap(B)
    assert rel_err(t3.to_array(t3.matmul(a, b)), A @ B) <= 1e-14
    assert rel_err(t3.to_array(t3.transpose(a)), np.swapaxes(A, -1, -2)) <= 0
    assert rel_err(t3.det(a), np.linalg.det(A)) <= 1e-13
    assert rel_err(t3.to_array(t3.inverse(a, t3.det(a))), np.linalg.inv(A)) <= 1e-12
    assert rel_err(t3.trace(a), np.trace(A, axis1=-2, axis2=-1)) <= 1e-15
    assert rel_err(t3.ddot(a, b), np.sum(A * B, axis=(-2, -1))) <= 1e-14
    assert rel_err(t3.to_array(t3.shift(t3.scale(a, 2.0), -1.0)), 2.0 * A - np.eye(3)) <= 1e-15


def test_plane_structure_is_folded_while_tracing():
    """Products and inverses of plane tensors keep the out-of-plane shears as the number
    0, and products keep F₃₃ = 1 as the number 1: nothing is computed for them."""
    rng = np.random.default_rng(4)
    H = rng.normal(size=(6, 2, 2))
    F = t3.tensor(lambda i, j: jnp.asarray(H[:, i, j]) + (i == j) if i < 2 and j < 2 else float(i == j))
    C = t3.matmul(t3.transpose(F), F)
    P = t3.matmul(C, t3.inverse(F, t3.det(F)))
    for i, j in ((0, 2), (1, 2), (2, 0), (2, 1)):
        assert isinstance(P[i][j], float) and P[i][j] == 0.0
    assert isinstance(C[2][2], float) and C[2][2] == 1.0
    assert rel_err(t3.det(F), np.linalg.det(H + np.eye(2))) <= 1e-14


def _state(dim, averaged, seed=5):
    mesh = rj.mesh.rectangle(0.02, 0.01, 8, 4) if dim == 2 else rj.mesh.box(0.01, 0.01, 0.01, 3, 3, 3)
    body = rj.Body(thickness=0.03, kinematics="finite", volumetric="nodal" if averaged else "element")
    dis = Discretisation.build(mesh, body)
    rng = np.random.default_rng(seed)
    X = np.asarray(mesh.nodes)
    stretch = np.diag([0.1, -0.25, 0.05][:dim])
    u = jnp.asarray((X @ stretch + 2e-4 * rng.normal(size=X.shape)).ravel())
    xi = jnp.asarray(0.02 * rng.normal(size=(2, dis.elements.n_elements, hy.n_components(dim))))
    return dis.elements, u, xi, rng


def _dense_flow(F, Cvi, r, gl, gm):
    """dC_v⁻¹/dt / (-2) = r F⁻¹ (D⁻¹:τ̂) b_e F⁻ᵀ with dense arrays (the module docstring
    of rheojax.fe._hyperelastic)."""
    b = F @ Cvi @ np.swapaxes(F, -1, -2)
    lnJe = np.log(np.linalg.det(F)) + 0.5 * np.log(np.linalg.det(Cvi))
    tau = gm * (b - np.eye(3)) + gl * lnJe[..., None, None] * np.eye(3)
    A = (tau - gl / (3 * gl + 2 * gm) * np.trace(tau, axis1=-2, axis2=-1)[..., None, None] * np.eye(3)) / (2 * gm)
    Finv = np.linalg.inv(F)
    return r[:, None, None, None] * (Finv @ A @ b @ np.swapaxes(Finv, -1, -2))


@pytest.mark.parametrize(("dim", "averaged"), [(2, False), (2, True), (3, False)])
def test_element_laws_match_dense_formulas(dim, averaged):
    """The flow rule, the dissipation and the dashpot's force, computed entry by entry,
    equal the same formulas in dense numpy on a distorted mesh with viscous states."""
    el, u, xi, rng = _state(dim, averaged)
    gl, gm = rj.lame_factors(0.3)
    r, E = np.array([0.3, 2.0]), np.array([1e5, 3e5])
    F = np.asarray(hy.modified_gradients(el, u))  # F̄ with the averaged nodal volume
    Cvi = np.eye(3) - 2.0 * np.asarray(hy.to_matrix(xi, dim))
    rate = _dense_flow(F[None], Cvi, r, gl, gm)
    ref = np.asarray(hy.to_components(jnp.asarray(rate), dim))
    assert rel_err(hy.flow(el, u, xi, jnp.asarray(r), gl, gm), ref) <= 1e-12
    _, tau, A = hy._flow_tensors(jnp.asarray(F[None]), jnp.asarray(Cvi), gl, gm)  # noqa: SLF001
    dissip = np.sum(np.asarray(el.w) * np.sum((E * r)[:, None] * np.sum(tau * A, axis=(-2, -1)), axis=0))
    assert rel_err(hy.dissipation_rate(el, u, xi, jnp.asarray(E), jnp.asarray(r), gl, gm), dissip) <= 1e-12

    # the dashpot: ½ c d : D : d with d = sym(Ḟ F⁻¹) on the element F (not F̄)
    v = jnp.asarray(rng.normal(size=u.shape))
    c = 7.0

    def potential(v):
        Fe = hy.deformation_gradients(el, u)
        Fdot = hy.deformation_gradients(el, v) - jnp.eye(3)
        L = Fdot @ jnp.linalg.inv(Fe)
        d = 0.5 * (L + jnp.swapaxes(L, -1, -2))
        tr = jnp.trace(d, axis1=-2, axis2=-1)
        return jnp.sum(jnp.asarray(el.w) * 0.5 * c * (gl * tr**2 + 2 * gm * jnp.sum(d * d, axis=(-2, -1))))

    assert rel_err(hy.dashpot_force(el, u, v, c, gl, gm), jax.grad(potential)(v)) <= 1e-12
