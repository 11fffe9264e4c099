"""The volumetric formulation: the averaged nodal volume removes the locking of P1
elements at ν → 1/2, agrees with the plain elements where nothing locks, and is the same
discretisation in both kinematics (B̄ is the linearisation of F̄)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj
from rheojax.fe import AutoVolumetric, ElementVolume, NodalVolume
from rheojax.fe import _hyperelastic as hy
from rheojax.sim import Discretisation


def _flat(nx, volumetric, kinematics="small", push=0.3):
    return rj.flat_compression(
        rj.mesh.rectangle(0.03, 0.015, nx, nx // 2),
        rj.push_hold_release(1e-3, push, 1.0, 2.0),
        plate="slip",
        body=rj.Body(thickness=0.03, volumetric=volumetric, kinematics=kinematics),
    )


def _peak(nu, sc):
    return float(jnp.max(rj.simulate(rj.Material.preset("clay", poisson=nu), sc).force))


def test_nodal_volume_does_not_lock_and_plain_p1_does():
    """ν = 0.499: the nodal formulation's plate force on 24 × 12 is within 2 % of its
    48 × 24 value; plain P1 is > 20 % off and far stiffer."""
    nodal = [_peak(0.499, _flat(n, "nodal")) for n in (24, 48)]
    plain = [_peak(0.499, _flat(n, "element")) for n in (24, 48)]
    assert abs(nodal[0] / nodal[1] - 1) <= 0.02
    assert plain[0] / plain[1] - 1 > 0.2
    assert plain[1] > 1.1 * nodal[1]  # even the fine plain mesh is stiffer


def test_formulations_agree_where_nothing_locks():
    """ν = 0.3: both formulations converge to the same force (within 0.5 % on 24 × 12)."""
    assert rel_err(_peak(0.3, _flat(24, "nodal")), _peak(0.3, _flat(24, "element"))) <= 5e-3


# fast tier: test_bad_inputs' test_nearly_incompressible_on_plain_elements_warns_and_auto_does_not_lock
@pytest.mark.slow
def test_auto_picks_by_poisson_ratio():
    """ "auto" (the default) is exactly the element model at ν = 0.3 and exactly the
    nodal one at ν = 0.499; the choice is a type after construction."""
    assert isinstance(rj.Body().volumetric, AutoVolumetric)
    assert isinstance(rj.Body(volumetric="nodal").volumetric, NodalVolume)
    with pytest.raises(rj.ScenarioError, match="volumetric"):
        rj.Body(volumetric="bar")
    for nu, other in ((0.3, "element"), (0.499, "nodal")):
        assert _peak(nu, _flat(6, "auto")) == _peak(nu, _flat(6, other))
    assert isinstance(AutoVolumetric().resolve(0.2), ElementVolume)


def test_auto_builds_the_averaged_variant_only_where_a_material_asks_for_it():
    """With "auto", a run at ν below the threshold neither builds nor uses the averaged
    nodal-volume discretisation (its assembly costs more than the run on large meshes);
    a run at ν above it builds it once and runs on it."""
    sc = _flat(6, "auto")
    deferred = sc.discretisation.nodal_ref.obj  # pyright: ignore[reportOptionalMemberAccess]
    rj.simulate(rj.Material.preset("clay", poisson=0.3), sc)
    assert deferred._value is None  # noqa: SLF001
    assert not sc.discretisation.resolve(0.3).averaged
    rj.simulate(rj.Material.preset("clay", poisson=0.499), sc)
    assert deferred._value is not None and deferred._value.averaged  # noqa: SLF001
    assert sc.discretisation.resolve(0.499) is deferred._value  # noqa: SLF001


def _discs(dim, kinematics):
    mesh = rj.mesh.rectangle(0.02, 0.01, 4, 2) if dim == 2 else rj.mesh.box(0.01, 0.01, 0.01, 2, 2, 1)
    return mesh, Discretisation.build(mesh, rj.Body(volumetric="nodal", kinematics=kinematics))


@pytest.mark.parametrize("dim", [2, 3])
def test_small_strain_nodal_stiffness_is_the_linearised_finite_one(dim):
    """The Hessian at u = 0 of the finite-strain energy with F̄ equals the small-strain
    stiffness E(γλ J̄λ + γμ J̄μ) of B̄ (one discretisation in both kinematics); rigid
    motions are stress free; a uniform dilation has the element value."""
    mesh, disc = _discs(dim, "finite")
    el, asm = disc.elements, disc.asm
    assert el.averaged
    gl, gm = rj.lame_factors(0.3)
    E = jnp.array([2e4, 5e4])
    xi = jnp.zeros((2, el.n_elements, hy.n_components(dim)))
    H = jax.hessian(lambda u: hy.energy(el, u, xi, E * gm, E * gl))(jnp.zeros(asm.n_dof))
    K = asm.dense(asm.stiffness(gl, gm)) * float(E.sum())
    assert rel_err(np.asarray(H), K) <= 1e-10
    plain = Discretisation.build(mesh, rj.Body(volumetric="element")).asm
    u = jnp.asarray((0.01 * mesh.nodes).ravel())
    assert float(u @ K @ u) == pytest.approx(float(u @ plain.dense(plain.stiffness(gl, gm)) @ u) * float(E.sum()))
    assert np.linalg.eigvalsh(K).min() >= -1e-9 * np.abs(K).max()


@pytest.mark.parametrize("dim", [2, pytest.param(3, marks=pytest.mark.slow)])  # 3D tangents: the next test
def test_coloured_tangent_equals_the_dense_hessian(dim):
    """The band tangent from coloured Hessian-vector products equals jax.hessian of the
    energy at a large deformation with viscous strains, branch weights included."""
    mesh, disc = _discs(dim, "finite")
    el, asm, lay = disc.elements, disc.asm, disc.layout
    rng = np.random.default_rng(1)
    u = jnp.asarray(0.05 * mesh.nodes.max() * rng.normal(size=asm.n_dof))
    xi = jnp.asarray(0.05 * rng.normal(size=(2, el.n_elements, hy.n_components(dim))))
    mu, lam, w = jnp.array([1e4, 3e4]), jnp.array([2e4, 1e5]), jnp.array([0.3, 0.9])
    assert float(jnp.min(hy.jacobians(el, u))) > 0.3
    D, L = hy.tangent_matrix(el, lay, u, xi, mu, lam, w)

    def W(x):
        return sum(w[i] * hy.energy(el, x, xi[i : i + 1], mu[i : i + 1], lam[i : i + 1]) for i in range(2))

    H = np.asarray(jax.hessian(W)(u))
    # the band as a dense matrix in dof order
    nb, b = lay.nb, lay.b
    full = np.zeros((nb * b, nb * b))
    for k in range(nb):
        full[k * b : (k + 1) * b, k * b : (k + 1) * b] = np.asarray(D[k])
        if k + 1 < nb:
            full[(k + 1) * b : (k + 2) * b, k * b : (k + 1) * b] = np.asarray(L[k])
            full[k * b : (k + 1) * b, (k + 1) * b : (k + 2) * b] = np.asarray(L[k]).T
    K = full[np.ix_(lay.pos, lay.pos)]
    assert rel_err(K, H) <= 1e-10
    assert np.abs(H).max() > 10.0  # a real tangent (N/m), not zeros


@pytest.mark.slow  # fast tier: test_formulations_agree_where_nothing_locks
def test_homogeneous_compression_is_unchanged_by_the_average():
    """A homogeneous deformation has J̄ = J: the nodal formulation gives the element
    formulation's finite-strain plate force (the neo-Hookean closed form) to 1e-10."""
    mesh = rj.mesh.rectangle(0.02, 0.01, 4, 2)
    X = mesh.nodes
    cons = [
        rj.fixed("symx", np.flatnonzero(X[:, 0] < 1e-12), (0,)),
        rj.fixed("symy", np.flatnonzero(X[:, 1] < 1e-12), (1,)),
        rj.prescribed(
            "plate", np.flatnonzero(X[:, 1] > 0.01 - 1e-12), rj.Trajectory([0.0, 1.0], [0.0, -0.004]), axis=1
        ),
    ]
    mat = rj.Material(0.3, E=[3e4, 7e4], c=[1e15, 1e15])
    out = []
    for vol in ("element", "nodal"):
        body = rj.Body(kinematics="finite", volumetric=vol)
        sc = rj.Scenario.build(mesh, cons, 1.0, body=body, force_on="plate", ts=np.linspace(0, 1, 3))
        out.append(np.asarray(rj.simulate(mat, sc).force))
    assert rel_err(out[1], out[0]) <= 1e-10
    assert abs(out[0][-1]) > 1.0
