"""The FE simulator against closed forms: Eq. 5-6, Eq. 7 (plain and switched), CSM
error dynamics, reactions, uniaxial compression, mesh refinement, dynamic vs
quasi-static."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj
from rheojax.estimate import _analytic as an

_CACHE = {}


def _scenario(mesh, protocol, body, **kw):
    """Memoised: tests that share a scenario object share its compiled simulation."""
    key = (id(mesh), id(protocol), id(body), tuple(sorted((k, repr(v)) for k, v in kw.items())))
    if key not in _CACHE:
        _CACHE[key] = rj.flat_compression(mesh, protocol, body=body, **kw)
    return _CACHE[key]


@pytest.mark.parametrize("name", ["clay", "sweets"])
def test_quasi_static_force_equals_eq_5_6(name, flat_mesh, body, protocol):
    mat = rj.Material.preset(name)
    sc = _scenario(flat_mesh, protocol, body)
    res = rj.simulate(mat, sc)
    G = an.geometry_factor(sc, mat.poisson).G
    ts = np.asarray(res.ts)
    sel = ts < protocol.release_time
    F_eq56 = an.push_hold_force(mat, G, protocol.speed, protocol.push_time, ts[sel])
    assert rel_err(res.force[sel], F_eq56) <= 1e-4
    assert rel_err(res.force[sel], F_eq56) <= 1e-5  # in fact much better
    after = ts > protocol.release_time
    assert np.all(np.asarray(res.force)[after] == 0.0)  # plate released


def test_quasi_static_with_parallel_dashpot_and_three_branches(flat_mesh, body, protocol):
    """c3 > 0 takes the dashpot form of the velocity (stiff at rate ΣE/c3: the
    implicit solver handles it); Eq. 5's c3 M_γ p term must appear exactly."""
    mat = rj.Material(0.33, [3e4, 8e4, 2e5], [1e7, 6e5, 4e4], [1e6, 1e5, 1e4], c3=3e3)
    sc = _scenario(flat_mesh, protocol, body, switch=rj.Switch("none"))
    res = rj.simulate(mat, sc)
    G = an.geometry_factor(sc, mat.poisson).G
    ts = np.asarray(res.ts)
    sel = (ts < 10.0) & (np.abs(ts - 5.0) > 0.05)  # the c3 term jumps at the end of the push
    F = an.push_hold_force(mat, G, 1e-3, 5.0, ts[sel])
    assert rel_err(res.force[sel], F) <= 1e-4


@pytest.mark.parametrize("name", ["clay", "sweets"])
def test_dynamic_force_equals_eq_5_6_after_transient(name, flat_mesh, body, protocol):
    mat = rj.Material.preset(name)
    sc = _scenario(flat_mesh, protocol, body, mode=rj.Dynamic())
    res = rj.simulate(mat, sc)
    G = an.geometry_factor(sc, mat.poisson).G
    ts = np.asarray(res.ts)
    sel = (ts > 0.1) & (ts < protocol.release_time)
    F = an.push_hold_force(mat, G, protocol.speed, protocol.push_time, ts[sel])
    assert rel_err(res.force[sel], F) <= 1e-2
    assert rel_err(res.force[sel], F) <= 1e-3  # the damping model leaves slow results alone


@pytest.mark.parametrize("name", ["clay", pytest.param("sweets", marks=pytest.mark.slow)])
@pytest.mark.parametrize("switch", ["none", "time"])
def test_residual_identity_eq_7(name, switch, flat_mesh, body):
    """Long-time residual shape: Eq. 7 without switching, the switched identity with
    it (analytic.residual_scale, derived in analytic's docstring)."""
    mat = rj.Material.preset(name)
    T = 60000.0 if switch == "none" else 5000.0  # >> every active relaxation time
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, T)
    sc = _scenario(flat_mesh, prot, body, switch=rj.Switch(switch), ts=[0.0, 5.0, 10.0, T])
    res = rj.simulate(mat, sc)
    geo = an.geometry_factor(sc, mat.poisson)
    rho = an.residual_scale(mat, sc.constraint("plate").trajectory, 10.0, sc.switch_time)
    u_inf = np.asarray(rho * geo.w).reshape(-1, 2)
    assert rel_err(res.u[-1], u_inf) <= 1e-3
    # the identity itself: M_γ u(∞) = ∫F dt / Σc on the dofs free after release
    if switch == "none":
        K = sc.discretisation.asm.dense(sc.discretisation.asm.stiffness(*mat.lame()))
        free = sc.schedule.segments[-1].cset.free.astype(bool)
        _, A = an.branch_amplitudes(mat, sc.constraint("plate").trajectory, [0.0], 10.0)
        integral = float(A @ mat.E) * np.asarray(geo.Mp)  # ∫F dt = (Σ E_i A_i) M_γ p̂
        lhs = (K @ np.asarray(res.u[-1]).ravel())[free]
        rhs = integral[free] / float(jnp.sum(mat.force_set) + mat.c3)
        assert rel_err(lhs, rhs) <= 1e-3


@pytest.mark.slow  # fast tier: test_contact.py's test of the same name (semicircle)
def test_switching_leaves_more_residual_deformation(flat_mesh, body):
    mat = rj.Material.preset("sweets")
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    top = flat_mesh.node_set("top")
    h = {}
    for sw in ("none", "time"):
        res = rj.simulate(mat, _scenario(flat_mesh, prot, body, switch=rj.Switch(sw)))
        h[sw] = -float(np.mean(np.asarray(res.u)[-1, top, 1]))
    assert h["time"] > 2 * h["none"] > 0


@pytest.mark.parametrize("mode", [rj.Dynamic(), rj.QuasiStatic()])
def test_csm_constraint_error_decay(mode, flat_mesh, body):
    """Start the plate 0.1 mm below the body: the constrained dofs' error obeys
    (1 + ψt) e^{-ψt} (dynamic, Eq. 3) or e^{-ψt} (first-order CSM, quasi-static)."""
    delta = 1e-4
    traj = rj.Trajectory([0.0, 1.0], [-delta, -delta])
    cons = [
        rj.fixed("bottom", flat_mesh.node_set("bottom")),
        rj.prescribed("plate", flat_mesh.node_set("top"), traj, axis=1, hold_axes=(0,)),
    ]
    ts = np.linspace(0, 5e-3, 26)
    sc = rj.Scenario.build(flat_mesh, cons, 0.01, body=body, mode=mode, ts=ts, rtol=1e-8)
    res = rj.simulate(rj.Material.preset("clay"), sc)
    psi = sc.options.psi
    t = np.asarray(res.ts)
    err = np.asarray(res.u)[:, flat_mesh.node_set("top"), 1] + delta
    expect = delta * ((1 + psi * t) if isinstance(mode, rj.Dynamic) else 1.0) * np.exp(-psi * t)
    assert np.abs(err - expect[:, None]).max() <= 1e-4 * delta


def test_reactions_balance_and_equal_internal_forces(flat_mesh, body, protocol):
    # elastic limit (huge viscosities): F_int = ΣE K u, so λ_c = ΣE (K u)_c exactly
    mat = rj.Material(0.3, [2e4, 5e4], [1e14, 1e14])
    sc = _scenario(flat_mesh, protocol, body, switch=rj.Switch("none"))
    res = rj.simulate(mat, sc)
    K = sc.discretisation.asm.dense(sc.discretisation.asm.stiffness(*mat.lame()))
    i = int(np.argmin(np.abs(np.asarray(res.ts) - 7.0)))
    Ku = 7e4 * K @ np.asarray(res.u[i]).ravel()
    c = sc.schedule.segments[0].cset.cdofs
    lam = np.asarray(res.lam[i]).ravel()
    assert rel_err(lam[c], Ku[c]) < 1e-6
    # Newton's third law: plate + floor reactions cancel (no body force)
    tot = np.asarray(res.reactions).sum(axis=1)
    assert np.abs(tot).max() < 1e-8 * np.abs(np.asarray(res.reactions)).max()
    # force reported = -Σ λ_y over the plate (compression positive)
    assert np.allclose(res.force, -np.asarray(res.reaction("plate"))[:, 1])


@pytest.mark.parametrize("plane", ["strain", "stress"])
def test_uniaxial_compression_closed_form(plane):
    """Frictionless top and bottom (bottom anchored at one node in x): uniform uniaxial
    stress, so the geometry factor is exactly W h / H / (1 - ν²) (plane strain) or
    W h / H (plane stress)."""
    W, H, h, nu = 0.03, 0.015, 0.02, 0.31
    mesh = rj.mesh.rectangle(W, H, 8, 4, diagonal="alternate")
    bottom = mesh.node_set("bottom")
    prot = rj.push_hold_release(1e-3, 2.0, 1.0)
    cons = [
        rj.fixed("floor", bottom, (1,)),
        rj.fixed("anchor", bottom[:1], (0,)),
        rj.prescribed("plate", mesh.node_set("top"), prot.trajectory, axis=1),
    ]
    sc = rj.Scenario.build(mesh, cons, 3.0, body=rj.Body(thickness=h, plane=plane))
    G = float(an.geometry_factor(sc, nu).G)
    expect = W * h / H / ((1 - nu**2) if plane == "strain" else 1.0)
    assert G == pytest.approx(expect, rel=1e-10)
    mat = rj.Material(nu, [3e4, 6e4], [2e5, 1e6])
    res = rj.simulate(mat, sc)
    F = an.push_hold_force(mat, expect, 1e-3, 2.0, res.ts)
    assert rel_err(res.force, F) < 1e-5


@pytest.mark.slow  # fast tier: test_uniaxial_compression_closed_form, test_quasi_static_force_equals_eq_5_6
def test_mesh_refinement_converges(body, protocol):
    mat = rj.Material.preset("clay")
    forces = []
    for n in (4, 8, 16):
        mesh = rj.mesh.rectangle(0.03, 0.015, 2 * n, n)
        sc = _scenario(mesh, protocol, body, ts=[0.0, 5.0, 10.0])
        forces.append(float(rj.simulate(mat, sc).force[1]))
    d = np.abs(np.diff(forces))
    assert np.all(d[1:] < 0.7 * d[:-1])  # successive corrections shrink
    assert d[-1] / forces[-1] < 0.01


@pytest.mark.slow  # fast tier: test_dynamic_force_equals_eq_5_6_after_transient
def test_dynamic_recovery_matches_quasi_static(flat_mesh, body, protocol):
    """With stiffness-proportional damping the release waves die within ~0.1 s and the
    recovery agrees with the massless limit; consistent mass agrees too."""
    mat = rj.Material.preset("clay")
    qs = rj.simulate(mat, _scenario(flat_mesh, protocol, body))
    t = np.asarray(qs.ts)
    late = t > protocol.release_time + 0.2
    for mass in ("lumped", "consistent"):
        dy = rj.simulate(mat, _scenario(flat_mesh, protocol, body, mode=rj.Dynamic(mass=mass)))
        assert rel_err(dy.u[late], qs.u[late], ref=5e-3) < 1e-3
        sel = (t > 0.1) & (t < protocol.release_time)
        assert rel_err(dy.force[sel], qs.force[sel]) < 1e-3


@pytest.mark.slow  # fast tier: test_properties' reactions-balance-the-weight test
def test_gravity_floor_reaction_equals_weight(body):
    mesh = rj.mesh.rectangle(0.03, 0.015, 8, 4)
    mat = rj.Material.preset("clay")
    cons = [rj.fixed("floor", mesh.node_set("bottom"))]
    g = 9.81
    weight = 1000.0 * 0.03 * 0.03 * 0.015 * g
    for mode in (rj.QuasiStatic(), rj.Dynamic(damping=1e-3)):
        sc = rj.Scenario.build(mesh, cons, 2.0, body=rj.Body(thickness=0.03, density=1000.0, gravity=g), mode=mode)
        res = rj.simulate(mat, sc)
        Ry = np.asarray(res.reaction("floor"))[-1, 1]
        assert Ry == pytest.approx(weight, rel=1e-6)
        assert float(np.min(np.asarray(res.u)[-1, :, 1])) < 0  # it sags


@pytest.mark.slow  # covered in the fast tier by test_sweep (vmap vs loop) and the FD gradient tests
def test_jit_grad_vmap_go_through(flat_mesh, body, protocol):
    sc = _scenario(flat_mesh, protocol, body, ts=[0.0, 2.0, 5.0, 10.0, 20.0], rtol=1e-10)
    base = rj.Material.preset("clay")

    def peak(e1):
        mat = rj.Material(base.poisson, jnp.stack([e1, base.E[1]]), base.c, base.alpha)
        return rj.simulate(mat, sc).force[2]

    e1 = float(base.E[0])
    g = jax.grad(peak)(e1)
    h = 1e-4 * e1
    fd = (peak(e1 + h) - peak(e1 - h)) / (2 * h)
    assert np.isclose(g, fd, rtol=1e-5)
    es = jnp.array([2e4, 3.7e4, 6e4])
    assert np.allclose(jax.jit(jax.vmap(peak))(es), [peak(e) for e in es], rtol=1e-10)


def test_a_result_as_a_table_and_a_dataframe_has_one_row_per_time(flat_mesh, body, protocol, monkeypatch):
    import pandas as pd  # in the test extra

    sc = _scenario(flat_mesh, protocol, body, switch=rj.Switch("time"))
    res = rj.simulate(rj.Material.preset("clay"), sc)
    ts = np.asarray(res.ts)
    k = int(np.flatnonzero(np.diff(ts) == 0)[0])  # the release, saved twice
    tab = res.table()
    assert np.array_equal(tab["t"], np.unique(ts)) and len(tab["t"]) == len(ts) - 1
    row = int(np.flatnonzero(tab["t"] == ts[k])[0])
    assert tab["force"][row] == float(res.force[k + 1])  # the right limit
    assert tab["kappa"][row] == -1.0 and tab["kappa"][row - 1] == 1.0
    names = [c.name for c in sc.constraints]
    plate = sc.force_on
    assert tab[f"reaction_{plate}_y"][row - 1] == float(res.reaction(plate)[k - 1, 1])
    assert {f"reaction_{n}_{a}" for n in names for a in "xy"} <= set(tab)
    df = res.to_dataframe()
    assert isinstance(df, pd.DataFrame) and df.index.is_unique and df.index.name == "t"
    assert np.array_equal(df["force"].to_numpy(), tab["force"]) and list(df.columns) == list(tab)[1:]
    assert df.attrs["units"]["force"] == "N" and df.attrs["units"]["t"] == "s"
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r"needs pandas, .*Result.table\(\)"):
        res.to_dataframe()
