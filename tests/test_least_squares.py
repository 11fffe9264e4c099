"""Levenberg-Marquardt with the relative-offset convergence test
(rheojax.estimate._least_squares): the offset against its closed form on a linear
model, and the fit it stops at against the least-squares solution."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from rheojax.estimate._least_squares import OffsetLevenbergMarquardt, relative_offset


def _linear(n=60, p=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, p))
    y = X @ np.arange(1.0, p + 1) + 0.1 * rng.standard_normal(n)
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    return X, y, beta


def test_the_offset_of_a_linear_model_is_its_closed_form():
    X, y, beta = _linear()
    n, p = X.shape
    r_hat = X @ beta - y
    assert float(relative_offset(jnp.asarray(X), jnp.asarray(r_hat))) < 1e-12
    # away from the solution the residual splits into X δ (in the column space) and
    # the solution's residual (orthogonal to it)
    delta = np.array([0.01, -0.02, 0.005])
    r = X @ (beta + delta) - y
    expected = (np.linalg.norm(X @ delta) / np.sqrt(p)) / (np.linalg.norm(r_hat) / np.sqrt(n - p))
    got = float(relative_offset(jnp.asarray(X), jnp.asarray(r)))
    assert got == pytest.approx(expected, rel=1e-10)
    # a repeated column adds no direction: the rank, not the column count, is p
    X2 = np.c_[X, X[:, :1]]
    got2 = float(relative_offset(jnp.asarray(X2), jnp.asarray(r)))
    assert got2 == pytest.approx(expected, rel=1e-8)


def test_the_offset_is_undefined_without_scatter():
    X, y, beta = _linear(n=3, p=3)
    assert np.isinf(float(relative_offset(jnp.asarray(X), jnp.asarray(X @ beta - y + 0.1))))
    X, _, beta = _linear()
    exact = X @ (beta + 0.1) - X @ beta  # a residual in the column space: no noise left
    assert np.isinf(float(relative_offset(jnp.asarray(X), jnp.asarray(exact))))
    assert np.isinf(float(relative_offset(jnp.zeros((10, 2)), jnp.ones(10))))


def _two_exponentials():
    rng = np.random.default_rng(3)
    t = jnp.linspace(0.0, 5.0, 200)

    def model(th):
        return th[0] * jnp.exp(-th[1] * t) + th[2] * jnp.exp(-th[3] * t)

    data = model(jnp.array([2.0, 1.3, 0.5, 0.2])) + 0.01 * rng.standard_normal(200)
    return lambda th, args: model(th) - data, jnp.array([1.0, 2.0, 1.0, 0.1])


def test_the_fit_stops_within_a_small_fraction_of_its_standard_errors():
    fn, th0 = _two_exponentials()
    tol = 1e-3
    sol = optx.least_squares(fn, OffsetLevenbergMarquardt(1e-13, 1e-15, offset_tol=tol), th0, max_steps=200)
    exact = optx.least_squares(fn, optx.LevenbergMarquardt(1e-13, 1e-15), th0, max_steps=500)
    # the offset test fired (the Cauchy one, this strict, needs more iterations)
    assert int(sol.stats["num_steps"]) < int(exact.stats["num_steps"])
    J = jax.jacfwd(lambda th: fn(th, None))(sol.value)
    assert float(relative_offset(J, fn(sol.value, None))) <= tol
    # the remaining distance to the least-squares solution, in standard errors
    Je = np.asarray(jax.jacfwd(lambda th: fn(th, None))(exact.value))
    r = np.asarray(fn(exact.value, None))
    s2 = r @ r / (len(r) - len(th0))
    se = np.sqrt(np.diag(np.linalg.inv(Je.T @ Je)) * s2)
    off = np.abs(np.asarray(sol.value) - np.asarray(exact.value)) / se
    # linearised, at most the offset times √p; allow for the curvature
    assert np.max(off) <= np.sqrt(len(th0)) * tol * 2, off
    assert np.max(off) > 0  # it did stop early: not at the solution itself


def test_offset_tol_must_be_positive():
    with pytest.raises(ValueError, match="offset_tol"):
        OffsetLevenbergMarquardt(1e-7, 1e-9, offset_tol=0.0)


def test_the_iterates_are_optimistix_levenberg_marquardt():
    # the same damping and trust region as optimistix's solver: the same iterates
    fn, th0 = _two_exponentials()
    for start in (th0, jnp.array([0.5, 5.0, 3.0, 0.02])):
        for k in (1, 3, 8, 15):
            kw = dict(max_steps=k, throw=False)
            ours = optx.least_squares(fn, OffsetLevenbergMarquardt(1e-12, 0.0, offset_tol=1e-300), start, **kw)
            ref = optx.least_squares(fn, optx.LevenbergMarquardt(1e-12, 0.0), start, **kw)
            np.testing.assert_allclose(np.asarray(ours.value), np.asarray(ref.value), rtol=1e-9)
