"""Free, fixed and bounded parameters of the FE route (lmfit-like ``params=``), their
command-line flags, and the fitted material's round trip through its file."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rheojax as rj
from rheojax.estimate import (
    IdentifiabilityWarning,
    Param,
    ParameterSpec,
    estimate_analytic,
    fit_fe,
    material_to_theta,
    param_names,
    parse_assignment,
    parse_bound,
    parse_params,
    synthetic_experiment,
)
from rheojax.io import DataError

NAMES = param_names(2, False)
TRUTH = rj.Material(0.3, [3e4, 1e4], [3e5, 2e4], [1e5, 5e3])


def test_bounded_coordinates_hold_their_bounds_and_invert():
    theta0 = material_to_theta(TRUTH, False)
    spec = ParameterSpec.build(
        NAMES,
        theta0,
        {
            "poisson": {"min": 0.2, "max": 0.45},
            "E1": {"min": 1e4},
            "E2": {"max": 5e4},
            "eta_force1": {"value": 2e5, "vary": False},
        },
    )
    assert spec.free_names == tuple(n for n in NAMES if n != "eta_force1")
    assert spec.fixed_names == ("eta_force1",)
    # the start is the material's, inverted exactly
    assert np.allclose(spec.theta(spec.phi(spec.theta_fixed)), spec.theta_fixed, rtol=0, atol=1e-12)
    assert float(spec.theta_fixed[NAMES.index("eta_force1")]) == pytest.approx(np.log(2e5), rel=1e-15)
    bounded = np.isin(spec.free_names, ["poisson", "E1", "E2"])
    for big in (-60.0, -5.0, 0.0, 5.0, 60.0):
        m = rj.estimate.theta_to_material(spec.theta(jnp.where(bounded, big, 0.0)), 2, False, 0.0)
        assert 0.2 * (1 - 1e-12) <= float(m.poisson) <= 0.45 * (1 + 1e-12)  # to the transforms' rounding
        assert float(m.E[0]) >= 1e4 * (1 - 1e-12) and float(m.E[1]) <= 5e4 * (1 + 1e-12)
        assert float(m.force_set[0]) == pytest.approx(2e5, rel=1e-12)  # fixed
    # smooth: the map's derivative is finite and positive everywhere (no kink at a bound)
    d = jax.jacfwd(spec.theta)(jnp.zeros(len(spec.free)))
    assert np.all(np.isfinite(d)) and np.all(np.diag(np.asarray(d)[list(spec.free)]) > 0)
    # a start from the material outside a bound is moved inside it
    inside = ParameterSpec.build(NAMES, theta0, {"E1": {"min": 5e4}})
    assert float(jnp.exp(inside.theta_fixed[1])) > 5e4
    assert inside.near_bounds(inside.theta_fixed, gap=0.005) == [] and inside.at_bounds() == []
    assert inside.near_bounds(inside.theta_fixed, gap=0.05) == [("E1", -1)]
    # holding a parameter at its bound: exactly there, no longer free, said so
    held = spec.hold(spec.theta_fixed, ["E2"])
    assert "E2" not in held.free_names and held.held == ("E2",) and held.fixed_names == ("eta_force1",)
    assert float(jnp.exp(held.theta(jnp.zeros(len(held.free)))[2])) == pytest.approx(5e4, rel=1e-14)
    assert held.at_bounds() == ["E2 is at its upper bound 50000 (held there; no standard error)"]
    assert held.describe("E2") == {"vary": True, "min": None, "max": 5e4, "at_bound": True, "undetermined": False}


def test_specifications_are_checked():
    with pytest.raises(ValueError, match="unknown parameter 'nu'.*poisson, E1"):
        parse_params({"nu": 0.4}, NAMES)
    with pytest.raises(ValueError, match="unknown key"):
        parse_params({"E1": {"init": 3.0}}, NAMES)
    with pytest.raises(ValueError, match="min must be < max"):
        Param(min=2.0, max=1.0)
    with pytest.raises(ValueError, match="outside its bounds"):
        ParameterSpec.build(NAMES, material_to_theta(TRUTH, False), {"E1": {"value": 1.0, "min": 10.0}})
    with pytest.raises(ValueError, match="Poisson's ratio is fitted within"):
        ParameterSpec.build(NAMES, material_to_theta(TRUTH, False), {"poisson": {"value": 0.5}})
    with pytest.raises(ValueError, match="nothing to fit"):
        ParameterSpec.build(NAMES, material_to_theta(TRUTH, False), {n: {"vary": False} for n in NAMES})
    assert parse_params({"E1": 4.0}, NAMES)["E1"] == Param(value=4.0)
    # a plain name applies to each group's copy; a group's own entry wins
    grouped = parse_params({"E1": {"min": 1.0}, "E1[1]": {"min": 2.0}}, param_names(2, False, 2))
    assert grouped["E1[0]"].min == 1.0 and grouped["E1[1]"].min == 2.0
    assert parse_assignment("poisson=0.49") == ("poisson", 0.49)
    assert parse_bound("E1=1e3:1e6") == ("E1", 1e3, 1e6) and parse_bound("E1=:5") == ("E1", None, 5.0)
    for bad in ("poisson", "E1=abc"):
        with pytest.raises(ValueError):
            parse_assignment(bad)
    for bad in ("E1=1e3", "E1=:", "E1=a:b"):
        with pytest.raises(ValueError):
            parse_bound(bad)


MESH = rj.mesh.rectangle(0.03, 0.015, 6, 3)
START = rj.Material(0.25, [2.5e4, 1.3e4], [4e5, 1.5e4], [0.8e5, 6e3])


@pytest.fixture(scope="module")
def experiment():
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 40.0)
    sc = rj.flat_compression(MESH, prot, body=rj.Body(thickness=0.03), switch=rj.Switch("time"), rtol=1e-9)
    frames = np.r_[0.0, 5.0, 9.9, np.linspace(11.0, 40.0, 6)]
    return synthetic_experiment(TRUTH, sc, frame_times=frames, force_times=np.linspace(0, 40, 121))


def _phys(m):
    return np.r_[m.poisson, m.E, m.force_set, m.deformation_set]


def test_a_fixed_poisson_ratio_stays_and_the_others_recover(experiment):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        fit = fit_fe(experiment, init=START, params={"poisson": {"value": 0.3, "vary": False}})
    assert float(fit.material.poisson) == pytest.approx(0.3, rel=1e-14)  # held, not moved
    assert fit.names == tuple(NAMES[1:]) and fit.fixed == ("poisson",)
    assert np.shape(fit.se) == (len(NAMES) - 1,) and np.shape(fit.cov) == (len(NAMES) - 1,) * 2
    assert np.max(np.abs(_phys(fit.material) / _phys(TRUTH) - 1)) < 1e-5
    d = fit.to_dict()
    assert d["parameters"]["poisson"] == {
        "value": pytest.approx(0.3),
        "stderr": None,
        "vary": False,
        "min": None,
        "max": None,
        "at_bound": False,
        "undetermined": False,
    }
    assert d["parameters"]["E1"]["stderr"] == d["standard_errors"]["E1"] and "poisson" not in d["standard_errors"]
    report = fit.report()
    assert [ln.split()[0] for ln in report.splitlines() if ln.startswith("    ") and "(fixed)" in ln] == ["poisson"]
    e1 = next(ln for ln in report.splitlines() if ln.split()[:1] == ["E1"])
    assert f"+/- {d['standard_errors']['E1']:.4g}" in e1 and "<pre>" in fit._repr_html_()


def test_a_bound_holds_and_is_reported(experiment):
    """The unbounded optimum (the truth, E1 = 3e4) lies beyond the bound: the fit ends
    on the bound, with the rest at their optimum given it (no iteration limit hit)."""
    with pytest.warns(IdentifiabilityWarning, match="E1 is at its upper bound 25000") as rec:
        fit = fit_fe(experiment, init=START, params={"E1": {"max": 2.5e4}})
    assert not any("without converging" in str(w.message) for w in rec)
    assert float(fit.material.E[0]) == pytest.approx(2.5e4, rel=1e-12)
    assert "E1" not in fit.names and fit.to_dict()["parameters"]["E1"]["at_bound"]
    assert fit.to_dict()["parameters"]["E1"]["stderr"] is None
    assert "(at bound)" in next(ln for ln in fit.report().splitlines() if ln.split()[:1] == ["E1"])
    assert fit.offset <= 1e-3  # the others converged, given E1 on its bound
    # and the loss still falls beyond the bound (why the optimum is on it)
    R = rj.estimate.FEResiduals(experiment)
    theta = material_to_theta(fit.material, False)
    e1 = jnp.zeros_like(theta).at[1].set(1.0)  # d/d log E1
    slope = jax.jit(lambda th: jax.jvp(lambda t: jnp.sum(R(t) ** 2), (th,), (e1,))[1])(theta)
    assert float(slope) < 0


def test_material_files_round_trip(tmp_path):
    m = rj.Material(0.31, [3.3e4, 1.1e4], [3.1e5, 2.2e4], [1.2e5, 4e3], 12.5)
    (tmp_path / "m.json").write_text(json.dumps(m.to_dict()))
    assert rj.Material.from_file(tmp_path / "m.json").to_dict() == m.to_dict()
    fit_json = {**m.to_dict(), "parameters": {}, "standard_errors": {"E1": 1.0}, "route": "fe"}
    (tmp_path / "params.json").write_text(json.dumps(fit_json))
    assert rj.Material.from_file(tmp_path / "params.json").to_dict() == m.to_dict()
    lines = ["[material]"] + [f"{k} = {v!r}" for k, v in m.to_dict().items()]
    (tmp_path / "m.toml").write_text("\n".join(lines) + "\n")
    assert rj.Material.from_file(tmp_path / "m.toml").to_dict() == m.to_dict()
    (tmp_path / "p.toml").write_text('[material]\npreset = "clay"\nc3 = 4.0\n')
    assert rj.Material.from_file(tmp_path / "p.toml").to_dict() == rj.Material.preset("clay", c_parallel=4.0).to_dict()
    (tmp_path / "bad.toml").write_text("[material\n")
    with pytest.raises(rj.MaterialError, match="not valid TOML"):
        rj.Material.from_file(tmp_path / "bad.toml")
    with pytest.raises(rj.MaterialError, match="does not exist"):
        rj.Material.from_file(tmp_path / "none.json")
    (tmp_path / "odd.json").write_text(json.dumps({"poisson": 0.3, "E1": 1.0, "c1": 2.0, "nu": 1}))
    with pytest.raises(rj.MaterialError, match="unknown material key 'nu'"):
        rj.Material.from_file(tmp_path / "odd.json")


def _analytic(experiment, params=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        return estimate_analytic(experiment, params=params)[0]


def _four_step_values(r):
    return np.r_[r.poisson, r.E, r.eta_force, r.eta_deformation]


def test_the_analytic_route_holds_bounds_and_fixed_values_in_every_step(experiment):
    """Each step's bound holds where the step's unbounded optimum lies beyond it (step
    1: ν = 0.3 < 0.31; step 2: E1 = 3e4 > 2.5e4; step 4: η⁻1 ≈ 3.9e5 > 9e4, the route's
    bias on switched data), the deformation set keeps step 3's sum, and the bounded fit
    is the fit with the bounded parameters fixed where it ended (the others at their
    optimum given them)."""
    free = _analytic(experiment)
    assert float(free.poisson) < 0.31 and float(free.E[0]) > 2.5e4 and float(free.eta_deformation[0]) > 9e4
    bounds = {"poisson": {"min": 0.31, "max": 0.4}, "E1": {"max": 2.5e4}, "eta_deformation1": {"max": 9e4}}
    b = _analytic(experiment, bounds)
    assert 0.31 <= float(b.poisson) < 0.3101 and 2.49e4 < float(b.E[0]) <= 2.5e4
    assert 8.9e4 < float(b.eta_deformation[0]) <= 9e4
    assert float(jnp.sum(b.eta_deformation) + b.c3) == pytest.approx(float(b.sum_c), rel=1e-12)
    assert float(b.losses[1]) > float(free.losses[1])  # the bound costs fit
    fixed = {
        "poisson": {"value": float(b.poisson), "vary": False},
        "E1": {"value": float(b.E[0]), "vary": False},
        "eta_deformation1": {"max": 9e4},
    }
    f = _analytic(experiment, fixed)
    assert float(f.poisson) == float(b.poisson) and float(f.E[0]) == float(b.E[0])  # held exactly
    assert np.max(np.abs(_four_step_values(f) / _four_step_values(b) - 1)) < 1e-6
    d = f.to_dict()
    assert d["fixed"] == ["poisson", "E1"] and d["standard_errors"]["E1"] is None
    assert d["standard_errors"]["poisson"] is None and d["standard_errors"]["E2"] > 0
    assert d["not_estimated"] == ["poisson"]
    # bounds that are not active change nothing (the unbounded path is the same code)
    loose = {"poisson": {"min": 0.1}, "E1": {"min": 1.0, "max": 1e9}, "eta_deformation1": {"min": 1.0}}
    lo = _analytic(experiment, loose)
    assert np.max(np.abs(_four_step_values(lo) / _four_step_values(free) - 1)) < 1e-8


def test_the_analytic_route_refuses_bounds_that_cannot_hold(experiment):
    with pytest.raises(DataError, match=r"bounds on eta_deformation_i cannot hold .* = sum_c - c_parallel = \d+ Pa s"):
        _analytic(experiment, {"eta_deformation1": {"min": 1e7}})
    with pytest.raises(ValueError, match="poisson=0.3 and params fix poisson at 0.29"):
        estimate_analytic(experiment, poisson=0.3, params={"poisson": {"value": 0.29, "vary": False}})
    with pytest.raises(ValueError, match="free at least one of E1, E2, eta_force1, eta_force2"):
        estimate_analytic(experiment, params={n: {"value": 1e4, "vary": False} for n in NAMES[1:5]})
    with pytest.raises(ValueError, match=r"params\['E1'\] is fixed without a value"):
        estimate_analytic(experiment, params={"E1": {"vary": False}})
