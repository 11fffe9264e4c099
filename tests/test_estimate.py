"""Estimation: analytic model vs FE, the four-step route, the FE route, uncertainty,
identifiability, and the four-step route's bias on switched data."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj
from rheojax.estimate import (
    FEResiduals,
    IdentifiabilityWarning,
    compare,
    data_warnings,
    estimate_analytic,
    format_table,
    four_step_estimator,
    four_step_warnings,
    material_to_theta,
    plot_comparison,
    synthetic_experiment,
)
from rheojax.estimate import _analytic as an
from rheojax.sweep import stack

MESH = rj.mesh.rectangle(0.03, 0.015, 12, 6)
BODY = rj.Body(thickness=0.03, density=1000.0)
# two Table I materials and two others (not tuned: relaxation times from 0.1 s to 600 s)
MATERIALS = {
    "clay": rj.Material.preset("clay"),
    "sweets": rj.Material.preset("sweets"),
    "stiff": rj.Material(0.42, [5e4, 2e5], [3e6, 2e5], [1e6, 5e4]),
    "soft": rj.Material(0.15, [1e5, 3e4], [8e5, 9e4], [2e5, 3e4]),
}


SC_12S = rj.flat_compression(MESH, rj.push_hold_release(1e-3, 5.0, 5.0, 12.0), body=BODY, ts=np.linspace(0, 12, 61))


def _experiment(mat, switch, T, frames, force_times, rtol=1e-10, **kw):
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, T)
    sc = rj.flat_compression(MESH, prot, body=BODY, switch=rj.Switch(switch), rtol=rtol)
    return synthetic_experiment(mat, sc, frame_times=frames, force_times=force_times, **kw)


@pytest.mark.parametrize("name", ["clay", "sweets"])
@pytest.mark.parametrize("nu", [0.1, 0.3, 0.45])
def test_analytic_force_equals_quasi_static_fe(name, nu):
    mat = MATERIALS[name].replace(poisson=nu)
    sc = SC_12S  # one scenario for every case: one compilation
    res = rj.simulate(mat, sc)
    geo = an.geometry_factor(sc, mat.poisson)
    ts = np.asarray(res.ts)
    sel = ts < 10.0
    F = an.plate_force(mat, geo, sc.constraint("plate").trajectory, ts[sel], 10.0, sc.switch_time)
    assert rel_err(res.force[sel], F) <= 1e-4


def test_geometry_factor_is_differentiable_in_poisson():
    sc = rj.flat_compression(MESH, rj.push_hold_release(1e-3, 1.0, 1.0, 3.0), body=BODY)
    G = lambda nu: an.geometry_factor(sc, nu).G
    h = 1e-6
    assert np.isclose(jax.grad(G)(0.3), (G(0.3 + h) - G(0.3 - h)) / (2 * h), rtol=1e-6)


@pytest.fixture(scope="module")
def unswitched():
    """Noise-free data without switching, record long enough for Eq. 7's u(∞)."""
    T = 60000.0
    ft = np.r_[np.linspace(0, 10, 201), np.geomspace(10.5, T, 20)]
    return {k: _experiment(m, "none", T, [0.0, 9.9, T], ft) for k, m in MATERIALS.items()}


def test_four_step_recovers_parameters_noise_free(unswitched):
    est, _ = four_step_estimator(unswitched["clay"])  # same setup for every data set
    for name, exp in unswitched.items():
        truth = MATERIALS[name]
        _, data = four_step_estimator(exp)
        res = est(data)
        assert abs(float(res.poisson) / float(truth.poisson) - 1) < 1e-3, name
        assert rel_err(res.E / truth.E, 1.0, ref=1.0) < 1e-3, name
        assert rel_err(res.eta_force / truth.force_set, 1.0, ref=1.0) < 1e-3, name
        assert abs(float(res.sum_c) / float(jnp.sum(truth.force_set)) - 1) < 1e-3, name
        assert float(res.losses[1]) < 1e-4 * float(np.max(exp.force))


def test_step2_holds_a_branch_the_record_does_not_resolve_at_its_rate_bound(unswitched):
    """A branch relaxing in 7.5e5 s seen through a 10 s push-hold: the cost hardly changes
    along its relaxation time, and step 2's Levenberg-Marquardt used to follow that valley
    until its step limit (tens of thousands of seconds after 200 steps). With the bound it
    stops near 1000 t_release, the resolved branch is recovered, the force is fitted, and
    the route says the slow branch is undetermined. A record whose branches it resolves
    gives the same fit with the bound as without it (a margin of 1e6: no bound)."""
    exp = unswitched["clay"]
    est, data = four_step_estimator(exp)
    clay = MATERIALS["clay"]
    truth = rj.Material(clay.poisson, [1e5, 3e4], [4e5, 1.5e10], [1e5, 0.5e10])  # τ = 5 s and 7.5e5 s
    sc = exp.scenario
    geo = an.geometry_factor(sc, truth.poisson)
    force = an.plate_force(truth, geo, sc.plate_trajectory(), data.t, 10.0, None)
    res = est(eqx.tree_at(lambda d: d.force, data, force))
    tau = np.asarray(res.eta_force / res.E)
    slow, fast = int(np.argmax(tau)), int(np.argmin(tau))
    assert 100 * 10.0 < tau[slow] <= 1000 * 10.0
    assert abs(tau[fast] / 5.0 - 1) < 1e-2 and abs(float(res.E[fast]) / 1e5 - 1) < 1e-2
    assert abs(float(res.E[slow]) / 3e4 - 1) < 1e-2  # over 10 s it acts as a spring
    assert float(res.losses[1]) < 1e-3 * float(jnp.max(force))
    assert bool(res.unresolved[slow]) and not bool(res.unresolved[fast])
    assert any(f"branch {slow + 1}'s relaxation time" in m for m in four_step_warnings(res))
    # inside the range: the bound changes nothing
    unbounded, _ = four_step_estimator(exp, rate_margin=1e6)
    a, b = est(data), unbounded(data)
    for x, y in ((a.E, b.E), (a.eta_force, b.eta_force), (a.eta_deformation, b.eta_deformation)):
        assert rel_err(x, y) <= 1e-9
    with pytest.raises(ValueError, match="rate_margin must be > 1"):
        four_step_estimator(exp, rate_margin=1.0)


@pytest.mark.slow  # fast tier: test_a_sweep_of_256_four_step_fits_... (sweep members = single fits)
def test_four_step_vmap_equals_loop(unswitched):
    est, _ = four_step_estimator(unswitched["clay"])
    datas = [four_step_estimator(e)[1] for e in unswitched.values()]
    batch = jax.vmap(est)(stack(datas))
    for k, d in enumerate(datas):
        one = est(d)
        assert np.allclose(batch.E[k], one.E, rtol=1e-9) and np.allclose(batch.sum_c[k], one.sum_c, rtol=1e-9)


def test_a_sweep_of_256_four_step_fits_finishes_in_chunks_and_equals_a_loop():
    """256 noise realisations of a small record: the chunked sweep finishes, every member
    is finite, and members equal their own fits (the default strategy on CPU maps the
    estimator over the members; the vmapped one is batch_map's default, tested there). (Batches of 128 and more hung in
    jaxlib 0.10's batched LAPACK kernels on a pool of several threads; the workers here
    run on one core each, see conftest.) The material's relaxation times (4 s, 0.45 s)
    lie inside the 10 s push and hold, so every fit is well determined; on a record that leaves a branch undetermined
    (clay's 300 s branch in 10 s), batched and single fits of the same noisy data differ
    by the rounding of the batched arithmetic times the condition number, as two loops
    over differently ordered sums would."""
    from rheojax.estimate import FourStepData
    from rheojax.sweep import sweep_four_step

    T = 20.0
    truth = rj.Material(0.33, [4e4, 1e5], [1.6e5, 4.5e4], [4e4, 5e3])
    exp = _experiment(truth, "none", T, [0.0, 9.9, T], np.linspace(0, T, 81))
    est, data = four_step_estimator(exp)
    rng = np.random.default_rng(7)
    scale = 0.002 * float(np.max(np.abs(data.force)))
    noisy = [data.force + scale * rng.normal(size=data.force.shape) for _ in range(256)]
    datas = [FourStepData(data.t, f, data.weight, data.u_held, data.u_rec) for f in noisy]
    out = sweep_four_step(est, stack(datas), chunk_size=64, progress=False)
    assert np.shape(out.E) == (256, 2)
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf)))
    for k in (0, 101, 255):  # the first and last chunks and one between
        one = est(datas[k])
        for a, b in [(out.E[k], one.E), (out.eta_force[k], one.eta_force), (out.sum_c[k], one.sum_c)]:
            assert np.allclose(a, b, rtol=1e-8), (k, a, b)


@pytest.fixture(scope="module")
def switched_clay():
    frames = [0.0, 9.9, 10.2, 10.5, 11.0, 12.0, 14.0, 17.0, 20.0]
    return _experiment(MATERIALS["clay"], "time", 20.0, frames, np.linspace(0, 20, 201))


def test_fe_route_recovers_every_parameter_and_shows_the_four_step_bias(switched_clay, tmp_path):
    """FE route on switched data (force + frames with a recovery track): every
    parameter within 1e-2. The four-step route, whose step 3 assumes no switch and a
    relaxed last frame, is biased on the same data, and compare reports it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        out = compare(switched_clay, truth=MATERIALS["clay"])
    fe, fs = out["routes"]["fe"], out["routes"]["analytic"]
    for k, e in fe["rel_err"].items():
        if k != "c_parallel":
            assert abs(e) < 1e-2, (k, e)
    # the paper's route gets the force set right and the deformation set wrong
    assert abs(fs["rel_err"]["E1"]) < 1e-3 and abs(fs["rel_err"]["poisson"]) < 1e-3
    assert abs(fs["rel_err"]["alpha1"]) > 0.1
    assert fe["shape_rms_m"] < 0.01 * fs["shape_rms_m"]
    table = format_table(out)
    assert "four-step" in table and "rel. err" in table
    plot_comparison(out, switched_clay, tmp_path / "cmp.png")
    assert (tmp_path / "cmp.png").stat().st_size > 10000


# FE gradients against differences in the fast tier: test_contact's switched-simulation
# gradient (reverse mode, dynamic), test_solver's; forward-mode Jacobians through every
# FE-route fit; at finite strain the extended tier's test_finite_gradients and the
# heterogeneous gradient
@pytest.mark.parametrize(
    "mode", [pytest.param(rj.QuasiStatic(), marks=pytest.mark.slow), pytest.param(rj.Dynamic(), marks=pytest.mark.slow)]
)
def test_fe_gradients_match_finite_differences(mode):
    from rheojax.sim._simulate import reverse_adjoint

    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    prot = rj.push_hold_release(1e-3, 2.0, 3.0, 8.0)
    sc = rj.flat_compression(mesh, prot, body=BODY, switch=rj.Switch("time"), rtol=1e-10)
    exp = synthetic_experiment(
        MATERIALS["clay"], sc, frame_times=[0.0, 4.9, 5.5, 6.5, 8.0], force_times=np.linspace(0, 8, 41)
    )
    theta = material_to_theta(MATERIALS["clay"], False) + 0.05  # away from the optimum
    # the reverse-mode adjoint simulate uses by default (quasi-static: a checkpoint per
    # step, 18 steps here; dynamic: diffrax's recomputing schedule)
    rev = FEResiduals(exp, mode=mode, rtol=1e-10, adjoint=reverse_adjoint(sc.replace(mode=mode)))
    fwd = FEResiduals(exp, mode=mode, rtol=1e-10)
    loss = lambda th, R=rev: 0.5 * jnp.sum(R(th) ** 2)
    g = np.asarray(jax.jit(jax.grad(loss))(theta))
    J = np.asarray(jax.jit(jax.jacfwd(lambda th: fwd(th)))(theta))
    r = np.asarray(jax.jit(lambda th: fwd(th))(theta))
    assert np.allclose(J.T @ r, g, rtol=1e-6, atol=1e-9 * np.abs(g).max())
    f = jax.jit(loss)
    h = 1e-5
    for i in range(len(theta)):
        e = jnp.zeros_like(theta).at[i].set(h)
        fd = (f(theta + e) - f(theta - e)) / (2 * h)
        assert abs(fd - g[i]) <= 1e-4 * np.abs(g).max(), (i, fd, g[i])


@pytest.mark.extended  # ~2 min: both routes fit noisy data
def test_uncertainty_covers_truth_with_one_percent_force_noise(capsys):
    """1 % force noise (markers 2 µm): the truth lies within ±3σ of both routes'
    estimates, on an experiment whose relaxation times (5 s, 0.5 s) the record resolves."""
    truth = rj.Material(0.33, [4e4, 1e5], [1.6e5, 4.5e4], [4e4, 5e3])
    frames = [0.0, 9.9, 10.2, 10.5, 11.0, 12.0, 14.0, 17.0, 20.0]
    exp = _experiment(
        truth, "time", 20.0, frames, np.linspace(0, 20, 401), rtol=1e-8, force_noise=0.01, marker_noise=2e-6, seed=3
    )
    fs, _ = estimate_analytic(exp)
    checks = [("poisson", fs.poisson, fs.se_poisson, truth.poisson)]
    checks += [(f"E{i}", fs.E[i], fs.se_E[i], truth.E[i]) for i in range(2)]
    checks += [(f"eta+{i}", fs.eta_force[i], fs.se_eta_force[i], truth.force_set[i]) for i in range(2)]
    for name, v, se, t in checks:
        assert abs(float(v) - float(t)) <= 3 * float(se), ("four-step", name, float(v), float(se), float(t))
    from rheojax.estimate import fit_fe

    fe = fit_fe(exp, verbose=True)
    phys = np.r_[fe.material.poisson, fe.material.E, fe.material.force_set, fe.material.deformation_set]
    true = np.r_[truth.poisson, truth.E, truth.force_set, truth.deformation_set]
    se = np.asarray(fe.se)
    assert np.all(np.abs(phys - true) <= 3 * se), (fe.names, phys, se, true)
    assert np.all(se > 0)
    assert fe.offset <= 1e-3, fe.offset  # converged: the result the inference rests on
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("Levenberg-Marquardt step")]
    assert len(lines) == fe.steps and lines[0] == lines[0].split(",")[0]  # one per step; the start alone


def test_identifiability_warnings():
    base = _experiment(MATERIALS["sweets"], "time", 20.0, [0.0, 9.9, 20.0], np.linspace(0, 20, 51), rtol=1e-6)
    msgs = data_warnings(base)
    assert any("only one recovered frame" in m and "one combination" in m for m in msgs)
    track = _experiment(
        MATERIALS["sweets"], "time", 20.0, [0.0, 9.9, 11.0, 14.0, 20.0], np.linspace(0, 20, 51), rtol=1e-6
    )
    assert data_warnings(track) == []


@pytest.mark.slow  # fast tier: every fit_fe computes it (the FE-route tests); the notebook shows it
def test_the_information_matrix_says_which_data_determine_which_parameter():
    track = _experiment(
        MATERIALS["sweets"], "time", 20.0, [0.0, 9.9, 11.0, 14.0, 20.0], np.linspace(0, 20, 51), rtol=1e-6
    )
    R = FEResiduals(track, rtol=1e-6)
    theta = material_to_theta(MATERIALS["sweets"], False)
    J = np.asarray(jax.jit(jax.jacfwd(lambda th: R(th)))(theta))
    from rheojax.estimate import param_names
    from rheojax.estimate._uncertainty import grouped_sandwich

    r = np.asarray(R(theta)) + 1e-6  # unit noise level per group
    _, _, _, info = grouped_sandwich(J, r, R.group_index(), len(R.groups), theta, lambda t: t)
    names = param_names(2, False)
    after = R.groups.index("markers after release")
    for k, n in enumerate(names):
        if n.startswith("eta_deformation"):
            assert info[k, after] > 0.99  # only the recovery sees the deformation set
    assert info[names.index("eta_force2"), R.groups.index("force")] > 0.5


def test_strain_statement_names_the_small_strain_limit_of_the_analytic_route():
    from rheojax.estimate import strain_statement

    small = strain_statement(0.05, "finite")
    large = strain_statement(0.4, "finite")
    assert "5.0%" in small and "small-strain model" in small and "bias" not in small
    assert "40.0%" in large and "bias" in large and 'kinematics = "finite"' not in large
    assert 'kinematics = "finite"' in strain_statement(0.4, "small")  # the FE route is biased too


@pytest.mark.slow
def test_finite_strain_fit_recovers_parameters_where_the_analytic_route_is_biased():
    """The shipped synthetic experiment at 40 % compression (finite kinematics, force noise
    0.2 % of the peak, markers 5 µm): the FE route with finite kinematics recovers γ, E_i
    and the fast branch's viscosities to a few percent and fits the data to the noise;
    the four-step route (a small-strain model) is far off. The slow branch (η₁, relaxation time ~300 s against a
    120 s record) is only loosely determined, and its standard error says so."""
    import json
    from pathlib import Path

    from rheojax.io import load_experiment

    root = Path(__file__).resolve().parents[1] / "examples" / "experiment_clay_finite"
    exp = load_experiment(root / "experiment.toml")
    truth = rj.Material.from_dict(json.loads((root / "truth.json").read_text()))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = compare(exp, truth=truth)
    fe, fs = res["routes"]["fe"], res["routes"]["analytic"]
    m, t = fe["material"], truth
    assert abs(float(m.poisson) / float(t.poisson) - 1) <= 0.01
    assert rel_err(np.asarray(m.E), np.asarray(t.E)) <= 0.05
    assert abs(float(m.force_set[1]) / float(t.force_set[1]) - 1) <= 0.05
    assert abs(float(m.deformation_set[1]) / float(t.deformation_set[1]) - 1) <= 0.05
    se = fe["params"]["standard_errors"]
    assert se["eta_force1"] > 0.2 * float(m.force_set[0])  # flagged as loosely determined
    noise = 0.002 * float(np.max(np.abs(exp.force)))
    assert fe["force_rms_N"] <= 1.5 * noise
    assert fs["force_rms_N"] > 20 * fe["force_rms_N"]
    assert abs(fs["rel_err"]["E1"]) > 0.5
    assert res["kinematics"] == "finite" and res["peak_strain"] > 0.3
    assert "small-strain model" in res["strain_statement"]


def test_sandwich_errors_give_an_undetermined_parameter_an_infinite_error():
    """Full rank: the sandwich equals σ² (JᵀJ)⁻¹ for equal noise variances. A parameter
    the data do not depend on (a zero column, as the deformation set of a single branch
    without c3: a free body's spring unloads at once on release) gets an infinite
    standard error, where flooring JᵀJ would have given it a tiny one."""
    from rheojax.estimate import sandwich_errors

    rng = np.random.default_rng(0)
    J = rng.normal(size=(40, 3))
    S = np.full(40, 0.01)
    cov, se = sandwich_errors(J, S, np.eye(3))
    assert np.allclose(cov, 0.01 * np.linalg.inv(J.T @ J), rtol=1e-10)
    assert np.allclose(se, np.sqrt(np.diag(cov)))
    J0 = np.c_[J, 1e-17 * rng.normal(size=40)]
    _, se0 = sandwich_errors(J0, S, np.eye(4))
    assert np.all(np.isfinite(se0[:3])) and np.isinf(se0[3])
    assert np.allclose(se0[:3], se, rtol=1e-8)
