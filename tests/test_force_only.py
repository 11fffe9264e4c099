"""Records without marker frames (a texture analyser's or a load cell's force-time
file): what each route estimates from the force alone, and what it says it cannot."""

import warnings

import numpy as np
import pytest

import rheojax as rj
from rheojax.estimate import IdentifiabilityWarning, estimate_analytic, fit_fe, synthetic_experiment
from rheojax.io import Experiment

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
