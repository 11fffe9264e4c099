"""LinearESDIRK against closed forms, and its quintic dense output."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from rheojax.sim._solvers import AffineTerm, LinearESDIRK


class DenseAffine(AffineTerm):
    """y' = J y + b + c t, with the resolvent by a dense solve (test double)."""

    J: jax.Array
    b: jax.Array
    c: jax.Array

    def rhs(self, t, y, args, ref=None):
        return self.J @ y + self.b + self.c * t

    def prepare(self, theta, ref, args):
        return theta

    def resolve(self, theta, x, args):
        return jnp.linalg.solve(jnp.eye(len(x)) - theta * self.J, x)


def exact(J, b, c, y0, t):
    """Closed form of y' = J y + b + c t via the augmented matrix exponential."""
    n = len(y0)
    A = np.zeros((n + 2, n + 2))
    A[:n, :n], A[:n, n], A[:n, n + 1], A[n, n + 1] = J, c, b, 1.0  # z = [y, t, 1]
    z0 = np.r_[y0, 0.0, 1.0]
    return np.stack([(scipy.linalg.expm(A * tt) @ z0)[:n] for tt in t])


@pytest.fixture
def problem():
    rng = np.random.default_rng(0)
    # stiff and oscillatory: eigenvalues from -1e4 to -0.1, with a lightly damped pair
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    D = np.zeros((6, 6))
    D[np.arange(4), np.arange(4)] = [-1e4, -300.0, -1.0, -0.1]
    D[4:, 4:] = [[-0.5, 20.0], [-20.0, -0.5]]
    J = Q @ D @ Q.T
    return J, rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)


def _run(term, solver, y0, ts, rtol):
    sol = diffrax.diffeqsolve(
        term,
        solver,
        0.0,
        float(ts[-1]),
        1e-4,
        jnp.asarray(y0),
        saveat=diffrax.SaveAt(ts=jnp.asarray(ts)),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol),
        max_steps=100000,
    )
    return np.asarray(sol.ys), int(sol.stats["num_steps"])


def solve(J, b, c, y0, ts, rtol):
    """LinearESDIRK on the affine term (its exact stages)."""
    return _run(DenseAffine(jnp.asarray(J), jnp.asarray(b), jnp.asarray(c)), LinearESDIRK(), y0, ts, rtol)


def kvaerno5(J, b, c, y0, ts, rtol):
    """diffrax's Kvaerno5 (Newton stages) on the same ODE."""
    return _run(diffrax.ODETerm(lambda t, y, a: jnp.asarray(J) @ y + b + c * t), diffrax.Kvaerno5(), y0, ts, rtol)


def test_matches_closed_form_and_converges(problem):
    """Same method as diffrax's Kvaerno5 (same steps), exact stage solves; the global
    error (16 periods of a lightly damped mode) shrinks ~100x per 100x in rtol."""
    J, b, c, y0 = problem
    ts = np.linspace(0, 5.0, 37)  # save points between steps: tests the dense output too
    ref = exact(J, b, c, y0, ts)
    errs = []
    for rtol in (1e-4, 1e-6, 1e-8):
        y, steps = solve(J, b, c, y0, ts, rtol)
        errs.append(np.abs(y - ref).max() / np.abs(ref).max())
        assert steps == kvaerno5(J, b, c, y0, ts, rtol)[1]
    assert errs[1] < 1e-4 and errs[2] < 1e-6
    assert errs[0] > 30 * errs[1] > 900 * errs[2]


def test_dense_output_beats_cubic_hermite(problem):
    """Saved values between steps are about as accurate as the steps themselves."""
    J, b, c, y0 = problem
    ts = np.linspace(0, 5.0, 201)
    ref = exact(J, b, c, y0, ts)
    y, _ = solve(J, b, c, y0, ts, 1e-7)
    err_ours = np.abs(y - ref).max() / np.abs(ref).max()
    err_kv = np.abs(kvaerno5(J, b, c, y0, ts, 1e-7)[0] - ref).max() / np.abs(ref).max()
    assert err_ours < 1e-5
    assert err_ours < err_kv


def test_gradient_through_solver_matches_finite_differences(problem):
    J, b, c, y0 = problem
    ts = np.array([0.5, 2.0])

    def loss(scale):
        term = DenseAffine(jnp.asarray(J) * scale, jnp.asarray(b), jnp.asarray(c))
        sol = diffrax.diffeqsolve(
            term,
            LinearESDIRK(),
            0.0,
            2.0,
            1e-4,
            jnp.asarray(y0),
            saveat=diffrax.SaveAt(ts=jnp.asarray(ts)),
            stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-10),
            max_steps=100000,
        )
        return jnp.sum(sol.ys**2)

    g = jax.grad(loss)(1.0)
    h = 1e-5
    fd = (loss(1.0 + h) - loss(1.0 - h)) / (2 * h)
    assert np.isclose(g, fd, rtol=1e-5)


def test_reuse_or_compute_matches_cond_in_value_and_both_derivative_modes():
    """The copy-free select behind the factorisation cache: same values, forward- and
    reverse-mode derivatives as ``lax.cond``, for either branch and under vmap."""
    from rheojax.sim._solvers import reuse_or_compute

    def heavy(a, x):
        return {"m": jnp.outer(x, x) * a, "s": jnp.sin(a) * x}

    def ours(a, x, skip):
        prev = {"m": jnp.eye(3) * a**2, "s": x * 3.0}
        out = reuse_or_compute(skip, prev, (a, x), fn=heavy)
        return jnp.sum(out["m"] ** 2) + jnp.sum(out["s"] ** 3)

    def ref(a, x, skip):
        prev = {"m": jnp.eye(3) * a**2, "s": x * 3.0}
        out = jax.lax.cond(skip, lambda: prev, lambda: heavy(a, x))
        return jnp.sum(out["m"] ** 2) + jnp.sum(out["s"] ** 3)

    a, x = 0.7, jnp.array([0.3, -1.2, 2.0])
    for skip in (True, False):
        s = jnp.asarray(skip)
        assert np.isclose(ours(a, x, s), ref(a, x, s), rtol=1e-14)
        g, gr = jax.grad(ours, argnums=(0, 1))(a, x, s), jax.grad(ref, argnums=(0, 1))(a, x, s)
        assert np.allclose(g[0], gr[0], rtol=1e-13) and np.allclose(g[1], gr[1], rtol=1e-13)
        jf = jax.jacfwd(ours, argnums=(0, 1))(a, x, s)
        assert np.allclose(jf[0], gr[0], rtol=1e-13) and np.allclose(jf[1], gr[1], rtol=1e-13)
    # prev independent of the differentiated input (its tangent is a symbolic zero)
    const = lambda a, skip: jnp.sum(  # noqa: E731
        reuse_or_compute(skip, {"m": jnp.eye(3), "s": x}, (a, x), fn=heavy)["s"] ** 2
    )
    for skip in (True, False):
        assert np.isclose(
            jax.grad(const)(a, jnp.asarray(skip)), 0.0 if skip else 2 * np.cos(a) * np.sin(a) * np.sum(x**2)
        )
        assert np.isclose(jax.jacfwd(const)(a, jnp.asarray(skip)), jax.grad(const)(a, jnp.asarray(skip)))
    skips = jnp.array([True, False, True])
    av = jnp.array([0.2, 0.7, 1.1])
    batched = jax.vmap(lambda a, s: ours(a, x, s))(av, skips)
    assert np.allclose(batched, [ref(ai, x, si) for ai, si in zip(av, skips)], rtol=1e-14)


def test_both_derivative_modes_through_quantised_steps(problem):
    """With QuantisedStepSize the solver reuses its prepared resolvent across steps
    (the copy-free select); reverse and forward mode still match finite differences."""
    from rheojax.sim._solvers import QuantisedStepSize

    J, b, c, y0 = problem
    prepared = []

    class Counting(DenseAffine):
        def prepare(self, theta, ref, args):
            jax.debug.callback(lambda th: prepared.append(float(th)), theta)
            return theta

    def loss(scale, adjoint=diffrax.RecursiveCheckpointAdjoint()):
        term = Counting(jnp.asarray(J) * scale, jnp.asarray(b), jnp.asarray(c))
        sol = diffrax.diffeqsolve(
            term,
            LinearESDIRK(),
            0.0,
            2.0,
            1e-4,
            jnp.asarray(y0),
            saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=QuantisedStepSize(diffrax.PIDController(rtol=1e-9, atol=1e-9)),
            max_steps=100000,
            adjoint=adjoint,
        )
        return jnp.sum(sol.ys**2), sol.stats["num_accepted_steps"]

    _, steps = jax.jit(loss)(1.0)
    assert 0 < len(prepared) < int(steps) / 2  # the cache is used
    f = lambda s: loss(s)[0]  # noqa: E731
    h = 1e-5
    fd = (f(1.0 + h) - f(1.0 - h)) / (2 * h)
    assert np.isclose(jax.grad(f)(1.0), fd, rtol=1e-5)
    assert np.isclose(jax.jacfwd(lambda s: loss(s, diffrax.ForwardMode())[0])(1.0), fd, rtol=1e-5)
