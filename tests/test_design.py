"""Experiment design: the FE route's predicted standard errors scale with the noise,
grow where a test is too short for a branch, agree with a noisy fit's own standard
errors, and choose_protocol picks the first test that meets the target."""

import warnings

import numpy as np
import pytest

import rheojax as rj
from rheojax.estimate import Design, choose_protocol, fit_fe, predicted_errors, synthetic_experiment

MESH = rj.mesh.rectangle(0.03, 0.015, 6, 3)
BODY = rj.Body(thickness=0.03)
TRUTH = rj.Material(0.3, [3e4, 1e4], [3e5, 2e4], [1e5, 5e3])  # relaxation 10 s and 2 s while pushed


def _test(hold, end, force_noise=0.0, marker_noise=0.0, seed=0):
    prot = rj.push_hold_release(2e-4, 5.0, hold, end)  # 1 mm: small strain
    sc = rj.flat_compression(MESH, prot, body=BODY, switch=rj.Switch("time"), rtol=1e-9)
    t_r = 5.0 + hold
    frames = np.r_[0.0, 5.0, t_r - 0.1, np.linspace(t_r + 1, end, 6)]
    return synthetic_experiment(
        TRUTH,
        sc,
        frame_times=frames,
        force_times=np.linspace(0, end, 121),
        force_noise=force_noise,
        marker_noise=marker_noise,
        seed=seed,
    )


@pytest.fixture(scope="module")
def long_test():
    return _test(30.0, 80.0)


def test_predicted_errors_scale_with_the_noise(long_test):
    """The covariance is quadratic in the noise: doubling both noise levels doubles
    every standard error (exactly, for the same Jacobian)."""
    a = predicted_errors(TRUTH, long_test, force_noise=0.002, marker_noise=2e-7, label="long")
    b = predicted_errors(TRUTH, long_test, force_noise=0.004, marker_noise=4e-7, label="long")
    assert a.names == ("poisson", "E1", "E2", "eta_force1", "eta_force2", "eta_deformation1", "eta_deformation2")
    assert np.allclose(b.rel_se, 2.0 * a.rel_se, rtol=1e-9)
    assert np.allclose(a.value[:3], [0.3, 3e4, 1e4])
    assert np.all(a.rel_se > 0) and np.isfinite(a.cond)
    # more force noise alone: no parameter better determined, and the force-set ones worse
    c = predicted_errors(TRUTH, long_test, force_noise=0.02, marker_noise=2e-7)
    assert np.all(c.rel_se >= a.rel_se * (1 - 1e-9))
    assert c.rel_se[3] > 2 * a.rel_se[3]
    with pytest.raises(ValueError, match="noise"):
        predicted_errors(TRUTH, long_test, force_noise=0.0, marker_noise=0.0)


def test_choose_protocol_takes_the_first_test_that_meets_the_target():
    def d(label, rel):
        return Design(label, ("a", "b"), np.ones(2), np.asarray(rel, float), 1.0, 1.0)

    designs = [d("short", [0.5, 0.01]), d("medium", [0.08, 0.02]), d("long", [0.01, 0.01])]
    assert choose_protocol(designs, target=0.1) == 1
    assert choose_protocol(designs, target=0.05) == 2
    assert choose_protocol(designs[:1] + designs[1:2], target=0.001) == 1  # none meets it: the best worst case
    assert designs[0].worst == ("a", 0.5)
    with pytest.raises(ValueError):
        choose_protocol([])


@pytest.mark.slow  # ~3 min: a noisy FE fit (its Jacobian compiles) and the prediction
def test_predicted_errors_agree_with_a_noisy_fits_standard_errors(long_test):
    """The prediction at the truth and the standard errors a fit reports from its own
    residuals (noise estimated per data group) describe the same estimator: they agree
    to the sampling error of the noise estimates (121 force samples, 135 marker values)."""
    noisy = _test(30.0, 80.0, force_noise=0.002, marker_noise=2e-7, seed=5)
    pred = predicted_errors(TRUTH, long_test, force_noise=0.002, marker_noise=2e-7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_fe(noisy, init=TRUTH)
    rel_fit = np.asarray(fit.se) / np.abs(pred.value)
    ratio = rel_fit / pred.rel_se
    assert np.all((ratio > 0.75) & (ratio < 1.33)), dict(zip(pred.names, ratio.round(3)))
