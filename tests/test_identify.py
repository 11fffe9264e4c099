"""Identification pipelines: the optax driver, the FE loss, joint fits of several
experiments sharing one material, and optax against Levenberg-Marquardt."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import rheojax as rj
from rheojax.estimate import fe_loss, fit_fe, forward_gradient, material_to_theta, minimize, synthetic_experiment

MESH = rj.mesh.rectangle(0.03, 0.015, 6, 3)
BODY = rj.Body(thickness=0.03)
TRUTH = rj.Material(0.3, [3e4, 1e4], [3e5, 2e4], [1e5, 5e3])  # relaxation 10 s and 2 s


def _experiment(push_time, noise=0.0, seed=0):
    T = push_time + 5.0 + 30.0
    prot = rj.push_hold_release(1e-3, push_time, 5.0, T)
    sc = rj.flat_compression(MESH, prot, body=BODY, switch=rj.Switch("time"), rtol=1e-9)
    t_r = push_time + 5.0
    frames = np.r_[0.0, push_time, t_r - 0.1, np.linspace(t_r + 1, T, 6)]
    ft = np.linspace(0, T, 121)
    return synthetic_experiment(TRUTH, sc, frame_times=frames, force_times=ft, force_noise=noise, seed=seed)


def _rel(m, truth=TRUTH):
    a = np.r_[m.poisson, m.E, m.force_set, m.deformation_set]
    b = np.r_[truth.poisson, truth.E, truth.force_set, truth.deformation_set]
    return np.abs(a / b - 1)


def test_minimize_finds_the_rosenbrock_minimum_and_stops_early():
    f = lambda x: (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2  # noqa: E731
    run = minimize(f, jnp.array([-1.2, 1.0]), optax.lbfgs(), steps=500, gtol=1e-10)
    assert run.converged and run.steps < 500
    assert np.allclose(run.theta, [1.0, 1.0], atol=1e-7)
    assert run.history[0] == pytest.approx(24.2)
    assert run.loss == pytest.approx(float(f(run.theta)))
    adam = minimize(f, jnp.array([-1.2, 1.0]), optax.adam(1e-2), steps=20)
    assert adam.reason == "steps" and adam.steps == 20 and len(adam.grad_norm) == 20
    bad = minimize(lambda x: jnp.log(x[0]) + x[0] ** 2, jnp.array([0.5]), optax.sgd(10.0), steps=50)
    assert bad.reason == "non-finite" and np.isfinite(bad.loss)  # the last finite iterate is kept


def test_forward_gradient_equals_the_reverse_one_and_drives_lbfgs():
    f = lambda x: (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2 + jnp.sin(x[2]) * x[0]  # noqa: E731
    x = jnp.array([-1.2, 1.0, 0.3])
    g = forward_gradient(f)
    assert np.allclose(jax.grad(g)(x), jax.grad(f)(x), rtol=1e-12)
    v, dg = jax.value_and_grad(g)(x)
    assert float(v) == pytest.approx(float(f(x)), rel=1e-15)
    run = minimize(f, jnp.array([-1.2, 1.0, 0.0]), optax.lbfgs(), steps=500, gtol=1e-10, forward_mode=True)
    ref = minimize(f, jnp.array([-1.2, 1.0, 0.0]), optax.lbfgs(), steps=500, gtol=1e-10)
    assert run.converged and np.allclose(run.theta, ref.theta, atol=1e-7)
    assert run.steps == ref.steps  # the same iterates: the gradients agree to rounding


@pytest.mark.slow  # ~2-8 min: reverse-mode compilation of the FE loss (and its line search)
def test_fe_loss_gradient_matches_finite_differences():
    exp = _experiment(5.0)
    loss = fe_loss(exp)
    theta = material_to_theta(TRUTH, False) + 0.05
    g = jax.jit(jax.grad(loss))(theta)
    f = jax.jit(loss)
    h = 1e-5
    for k in (0, 1, 5):
        e = jnp.zeros_like(theta).at[k].set(h)
        fd = (f(theta + e) - f(theta - e)) / (2 * h)
        assert float(g[k]) == pytest.approx(float(fd), rel=1e-5, abs=1e-9 * float(jnp.max(jnp.abs(g))))


@pytest.fixture(scope="module")
def two_speeds():
    return _experiment(5.0), _experiment(2.0)


# the four-step start is exact on noise-free data: start both routes away from it
START = rj.Material(0.25, [2.5e4, 1.3e4], [4e5, 1.5e4], [0.8e5, 6e3])


@pytest.mark.slow  # ~2-8 min: reverse-mode compilation of the FE loss (and its line search)
def test_optax_lbfgs_agrees_with_levenberg_marquardt(two_speeds):
    exp = two_speeds[0]
    lm = fit_fe(exp, init=START)
    lb = fit_fe(exp, init=START, optimizer=optax.lbfgs(), max_iterations=200)
    assert lb.history is not None and lb.history[-1] < 1e-10 * lb.history[0]
    assert np.max(_rel(lm.material)) < 1e-4
    assert np.max(_rel(lb.material)) < 1e-4


@pytest.mark.slow  # ~5 min on one worker; the extended tier's identification notebook runs a joint fit
def test_joint_fit_of_two_push_speeds_recovers_the_shared_material(two_speeds):
    fit = fit_fe(list(two_speeds), init=START, labels=["5 s push", "2 s push"])
    assert np.max(_rel(fit.material)) < 1e-4
    assert fit.groups[0] == "5 s push: force" and any(g.startswith("2 s push") for g in fit.groups)
    assert fit.information is not None and fit.information.shape[1] == len(fit.groups)


@pytest.mark.slow  # ~2-8 min: reverse-mode compilation of the FE loss (and its line search)
def test_joint_fit_with_noise_lies_within_three_standard_errors():
    exps = [_experiment(5.0, noise=0.002, seed=1), _experiment(2.0, noise=0.002, seed=2)]
    fit = fit_fe(exps)
    m = fit.material
    est = np.r_[m.poisson, m.E, m.force_set, m.deformation_set]
    truth = np.r_[TRUTH.poisson, TRUTH.E, TRUTH.force_set, TRUTH.deformation_set]
    z = np.abs(est - truth) / np.asarray(fit.se)
    assert np.all(z < 3), dict(zip(fit.names, z.round(2)))
    assert np.all(np.asarray(fit.se) > 0)
