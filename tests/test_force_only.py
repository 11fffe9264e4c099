"""Records without marker frames (a texture analyser's or a load cell's force-time
file): what each route estimates from the force alone, and what it says it cannot."""

import warnings

import numpy as np
import pytest

import rheojax as rj
from rheojax.estimate import IdentifiabilityWarning, estimate_analytic, fit_fe, synthetic_experiment
from rheojax.io import DataError, Experiment, Markers, locate, recovery_from_travel

TRUTH = rj.Material(0.3, [3e4, 1e4], [1.5e5, 1e4], [5e4, 2e3])  # relaxation 5 s and 1 s
NOISE = 0.003  # of the peak force


@pytest.fixture(scope="module")
def force_only():
    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    prot = rj.push_hold_release(1e-3, 5.0, 10.0, 30.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03), switch=rj.Switch("time"), rtol=1e-9)
    e = synthetic_experiment(TRUTH, sc, frame_times=[0.0], force_times=np.linspace(0, 30, 181), force_noise=NOISE)
    return Experiment(e.scenario, e.t, e.force, None, None, None, "force only")


def _force_set(m):
    return np.r_[m.E, m.force_set]


def test_the_four_step_route_fits_the_force_set_and_says_the_rest_is_undetermined(force_only):
    with pytest.warns(IdentifiabilityWarning, match="does not determine the deformation set"):
        fs, _ = estimate_analytic(force_only, poisson=0.3)
    se = np.r_[fs.se_E, fs.se_eta_force]
    assert np.all(np.abs(_force_set(fs.material) - _force_set(TRUTH)) <= 3 * se), (fs.material, se)
    assert np.all(se < 0.2 * _force_set(TRUTH))  # the record determines them
    d = fs.to_dict()
    assert d["deformation_set"] is None and d["sum_c"] is None and d["standard_errors"]["poisson"] is None
    assert d["not_estimated"] == ["poisson", "eta_deformation1", "eta_deformation2"]
    # without a Poisson's ratio it assumes one, and says so
    with pytest.warns(IdentifiabilityWarning, match=r"does not determine Poisson's ratio .*assumed 0.3"):
        estimate_analytic(force_only)
    # or, where bounds rule that out, the middle of the bounds; a deformation set given
    # is reported as given
    spec = {"poisson": {"min": 0.45, "max": 0.49}, "eta_deformation1": {"value": 1e5, "vary": False}}
    with pytest.warns(IdentifiabilityWarning, match=r"assumed 0.47"):
        fb, _ = estimate_analytic(force_only, params=spec)
    assert float(fb.poisson) == pytest.approx(0.47, rel=1e-15) and float(fb.eta_deformation[0]) == 1e5
    # markers are not needed, a release is
    with pytest.raises(ValueError, match="poisson must lie in"):
        estimate_analytic(force_only, poisson=0.5)


def test_the_fe_route_fits_the_force_set_and_holds_what_a_force_cannot_give(force_only):
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always", IdentifiabilityWarning)
        fit = fit_fe(force_only, params={"poisson": {"value": 0.3, "vary": False}})
    said = [str(w.message) for w in rec]
    assert any("does not determine eta_deformation1, eta_deformation2: held" in s for s in said), said
    assert fit.names == ("E1", "E2", "eta_force1", "eta_force2")
    assert fit.fixed == ("poisson", "eta_deformation1", "eta_deformation2")
    se = np.asarray(fit.se)
    assert np.all(np.abs(_force_set(fit.material) - _force_set(TRUTH)) <= 3 * se), (fit.values, se)
    # the deformation set stays where it started: the four-step force set (no
    # dual-moduli effect)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        start, _ = estimate_analytic(force_only, poisson=0.3)
    assert np.allclose(fit.material.deformation_set, start.eta_force, rtol=1e-12)
    assert fit.to_dict()["parameters"]["eta_deformation1"]["stderr"] is None


TRAVEL_NOISE = 1e-6  # m: a texture analyser's resolution


@pytest.fixture(scope="module")
def with_recovery(force_only):
    """The force-only record plus the probe's travel after the release, where it
    followed the recovering top face (a creep-recovery end of the test), from the same
    simulation of the truth, with noise."""
    sc, t = force_only.scenario, np.asarray(force_only.t)
    res = rj.simulate(TRUTH, sc.replace(ts=t))
    u = np.asarray(res.u)[np.searchsorted(np.asarray(res.ts), t, side="right") - 1]  # right limits
    plate = np.abs(np.asarray(sc.plate_trajectory().position_np(t)).reshape(len(t), -1)[:, 0])
    exact = recovery_from_travel(sc, t, plate)
    face = np.asarray(exact.travel_of(u))
    noise = np.random.default_rng(7).normal(0.0, TRAVEL_NOISE, len(t))
    travel = -np.where(t > force_only.release_time, face + noise, plate)  # counted downwards, as many do
    rec = recovery_from_travel(sc, t, travel)
    exp = Experiment(sc, t, force_only.force, None, None, None, "recovery", displacement=travel, recovery=rec)
    return exp, u, face


def test_a_recovery_travel_is_the_least_compression_of_the_contact_face(with_recovery):
    exp, u, face = with_recovery
    rec, t = exp.recovery, np.asarray(exp.t)
    assert rec is not None and np.all(rec.times > exp.release_time)
    # compression positive whatever way the record counts, the noise only
    assert np.max(np.abs(rec.travel - face[t > exp.release_time])) < 6 * TRAVEL_NOISE
    top = np.flatnonzero(np.isclose(exp.scenario.mesh.nodes[:, 1], 0.015))
    assert sorted(rec.nodes.tolist()) == top.tolist() and np.allclose(rec.direction, [0.0, -1.0])
    assert np.allclose(face, np.min(-u[:, top, 1], axis=1), rtol=0, atol=1e-15)
    with pytest.raises(DataError, match="no travel samples after the release"):
        recovery_from_travel(exp.scenario, t[t <= 10.0], t[t <= 10.0])


def test_the_four_step_route_reads_the_recovered_shape_off_the_probe(with_recovery):
    """Step 3 from the probe's last travel equals step 3 from markers on the contact
    face at the same time (noise-free), and steps 3-4 then give a deformation set."""
    exp, u, face = with_recovery
    sc, t = exp.scenario, np.asarray(exp.t)
    exact = recovery_from_travel(sc, t, face)
    top = np.asarray(exact.nodes)
    pos = sc.mesh.nodes[top]
    k_held = int(np.flatnonzero(t < exp.release_time)[-1])
    mk = Markers(
        np.arange(len(top)), np.array([0.0, t[k_held], t[-1]]), pos + np.stack([0 * pos, u[k_held, top], u[-1, top]])
    )
    el, w = locate(sc.mesh, pos)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        by_markers, _ = estimate_analytic(Experiment(sc, t, exp.force, mk, el, w), poisson=0.3)
        by_probe, _ = estimate_analytic(Experiment(sc, t, exp.force, None, None, None, recovery=exact), poisson=0.3)
    assert not by_probe.force_only and np.isfinite(float(by_probe.sum_c))
    assert np.isclose(float(by_probe.rho), float(by_markers.rho), rtol=1e-9, atol=0)
    assert np.allclose(by_probe.eta_deformation, by_markers.eta_deformation, rtol=1e-8, atol=0)
    d = by_probe.to_dict()
    assert d["deformation_set"] is not None and d["not_estimated"] == ["poisson"]


def test_the_fe_route_fits_the_deformation_set_to_a_recovery_travel(with_recovery):
    exp, _, _ = with_recovery
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always", IdentifiabilityWarning)
        fit = fit_fe(exp, params={"poisson": {"value": 0.3, "vary": False}})
    said = [str(w.message) for w in rec]
    assert any("deformation set by the recovery travel" in s for s in said), said
    assert fit.fixed == ("poisson",) and "recovery travel" in fit.groups
    truth = np.r_[TRUTH.E, TRUTH.force_set, TRUTH.deformation_set]
    got = np.r_[fit.material.E, fit.material.force_set, fit.material.deformation_set]
    se = np.asarray(fit.se)
    assert np.all(np.abs(got - truth) <= 3 * se), (got, se)
    assert np.all(se[-2:] < 0.25 * TRUTH.deformation_set)  # the travel determines them
    assert fit.shape_rms < 3 * TRAVEL_NOISE


@pytest.mark.extended  # ~70 s: a second FE fit
def test_a_parameter_the_data_do_not_depend_on_is_held_and_the_rest_is_conditional(force_only):
    """A force record says nothing of a deformation viscosity: freed, it is reported
    not determined and held where it is, and the other parameters' values and standard
    errors are those of the fit that held it from the start (no infinite errors)."""
    fixed = {"poisson": {"value": 0.3, "vary": False}}
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always", IdentifiabilityWarning)
        free = fit_fe(force_only, params={**fixed, "eta_deformation1": {"vary": True}})
        held = fit_fe(force_only, params=fixed)
    said = [str(w.message) for w in rec]
    assert any(
        s.startswith("eta_deformation1 is not determined by these data") and "(not at all)" in s for s in said
    ), said
    assert free.spec.undetermined == ("eta_deformation1",) and free.names == held.names
    assert np.allclose(free.se, held.se, rtol=1e-8) and np.all(np.isfinite(np.asarray(free.se)))
    assert np.allclose(_force_set(free.material), _force_set(held.material), rtol=1e-8)
    p = free.to_dict()["parameters"]["eta_deformation1"]
    assert p["undetermined"] and p["vary"] and p["stderr"] is None
    assert "(not determined: the data do not depend on it here)" in free.report()
