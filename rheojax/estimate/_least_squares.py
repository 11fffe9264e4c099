r"""Levenberg–Marquardt that stops where more iterations no longer change the inference.

A least-squares fit to noisy data has converged when the step that is left is small
against the statistical uncertainty of the estimate, not when the parameters stop
moving in their last digits. The *relative offset* (Bates and Watts, "A relative offset
orthogonality convergence criterion for nonlinear least squares", Technometrics 23,
179–183, 1981; R's ``nls`` stops on it) measures exactly that: with the residuals r
(n of them) and their Jacobian J (p columns) at the current parameters,

.. math:: c = \frac{\lVert P_J\, r\rVert / \sqrt{p}}{\lVert (I - P_J)\, r\rVert / \sqrt{n - p}},

where P_J projects onto the columns of J. The numerator is what a Gauss–Newton step
would still remove from the residuals, the denominator the residuals' own scatter, so c
is the remaining step's length in units of the radius of the linearised confidence
region: to first order each parameter is then within c·√p standard errors of the
least-squares solution, however poorly it is determined (a flat, curved valley along
which the parameters crawl is where a test on their change never fires).

:class:`OffsetLevenbergMarquardt` is optimistix's Levenberg–Marquardt (its damped
Gauss–Newton step, λ = 1/the trust region's step size, and its classical trust region)
with this test added to optimistix's own (the Cauchy test on the change of the
parameters and the residuals, which still ends fits to noise-free data, where the
offset is undefined). Its descent materialises the Jacobian once per accepted point (p
forward-mode products), where optimistix's materialises it for every trial step: a
rejected step costs one evaluation of the residuals and a small dense solve, and the
test reuses the same matrix.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

__all__ = ["MaterialisedDampedNewton", "OffsetLevenbergMarquardt", "relative_offset"]


def relative_offset(jac: Float[Array, "n p"], residual: Float[Array, " n"]) -> Float[Array, ""]:
    """Bates and Watts' relative offset of ``residual`` from the column space of ``jac``
    (see the module docstring): +inf where it is undefined (no more residuals than
    parameters, residuals in the column space to rounding, non-finite input); columns
    that are zero or dependent count once (the rank is that of the singular values above
    1e-12 of the largest)."""
    n = jac.shape[0]
    U, s, _ = jnp.linalg.svd(jac, full_matrices=False)
    keep = s > 1e-12 * jnp.max(s)
    rank = jnp.sum(keep)
    along = jnp.where(keep, U.T @ residual, 0.0)
    tangential = jnp.sum(along**2)
    normal = jnp.maximum(jnp.sum(residual**2) - tangential, 0.0)
    dof = n - rank
    ok = (dof > 0) & (rank > 0) & (normal > 1e-28 * jnp.sum(residual**2)) & jnp.all(jnp.isfinite(jac))
    c = jnp.sqrt((tangential / jnp.maximum(rank, 1)) / jnp.where(ok, normal / jnp.maximum(dof, 1), 1.0))
    return jnp.where(ok & jnp.isfinite(c), c, jnp.inf)


class _DampedState(eqx.Module):
    jac: Float[Array, "n p"]
    residual: Float[Array, " n"]


class MaterialisedDampedNewton(optx.AbstractDescent):
    """optimistix's damped-Newton (Levenberg–Marquardt) step, min ‖J δ + r‖² + λ ‖δ‖²
    with λ = 1/step size, on the Jacobian materialised once per accepted point, for a
    flat parameter vector."""

    def init(self, y, f_info_struct) -> _DampedState:
        n, p = int(np.prod(f_info_struct.residual.shape)), int(np.prod(jnp.shape(y)))
        dtype = jnp.result_type(y)
        return _DampedState(jnp.zeros((n, p), dtype), jnp.zeros(n, dtype))

    def query(self, y, f_info, state: _DampedState) -> _DampedState:
        del y, state
        return _DampedState(f_info.jac.as_matrix(), jnp.ravel(f_info.residual))

    def step(self, step_size, state: _DampedState):
        p = state.jac.shape[1]
        a = jnp.concatenate([state.jac, jnp.sqrt(1.0 / step_size) * jnp.eye(p, dtype=state.jac.dtype)])
        b = jnp.concatenate([-state.residual, jnp.zeros(p, state.residual.dtype)])
        delta = jnp.linalg.lstsq(a, b)[0]
        ok = jnp.all(jnp.isfinite(delta))
        return jnp.where(ok, delta, 0.0), optx.RESULTS.where(
            ok, optx.RESULTS.successful, optx.RESULTS.nonlinear_divergence
        )


def _no_verbose(**kwargs) -> None:
    del kwargs


class OffsetLevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg–Marquardt that stops once the relative offset of the last accepted
    point is at most ``offset_tol``, or on optimistix's Cauchy test (``rtol``,
    ``atol``); see the module docstring. For a flat parameter vector.
    ``verbose``: optimistix's callable ``**{key: (label, value)} -> None``, called at
    every step inside the compiled loop (e.g. with ``jax.debug.print``)."""

    rtol: float
    atol: float
    norm: Callable
    descent: MaterialisedDampedNewton
    search: optx.ClassicalTrustRegion
    verbose: Callable[..., None]
    offset_tol: float

    def __init__(
        self,
        rtol: float,
        atol: float,
        offset_tol: float = 1e-3,
        *,
        norm: Callable = optx.max_norm,
        verbose: Callable[..., None] | None = None,
    ):
        if not offset_tol > 0:
            raise ValueError(f"offset_tol must be > 0, got {offset_tol}")
        self.rtol = rtol
        self.atol = atol
        self.norm = norm
        self.descent = MaterialisedDampedNewton()
        self.search = optx.ClassicalTrustRegion()
        self.verbose = _no_verbose if verbose is None else verbose
        self.offset_tol = offset_tol

    def terminate(self, fn, y, args, options, state, tags):
        cauchy, result = super().terminate(fn, y, args, options, state, tags)
        # the descent holds the residuals and Jacobian of the last accepted point (the
        # y returned); judged once, right after it was accepted
        fresh = (~state.first_step) & (state.num_steps_since_acceptance == 0)
        d = state.descent_state
        c = jax.lax.cond(fresh & ~cauchy, lambda: relative_offset(d.jac, d.residual), lambda: jnp.asarray(jnp.inf))
        return cauchy | (c <= self.offset_tol), result
