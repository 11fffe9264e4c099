"""A small driver for optax optimisers on a scalar loss: history, early stopping, progress.

:func:`minimize` runs any optax ``GradientTransformation`` (``optax.adam(1e-2)``,
``optax.lbfgs()`` with its zoom line search, ...) on ``loss(theta) -> scalar``. Each
iteration is one jitted call (value, gradient, update), so the loop can record the
history, stop early and show a progress bar; the line search of ``optax.lbfgs``
evaluates the loss inside that call (``value_fn``), as optax intends.

Stopping: after ``steps`` iterations, or when the gradient's norm falls to ``gtol``, or
when the loss has improved by less than ``ftol`` (relative) for ``patience`` iterations
in a row. A non-finite loss or gradient stops the run with the last finite iterate.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

__all__ = ["Minimized", "minimize", "forward_gradient"]


class Minimized(eqx.Module):
    """What :func:`minimize` returns.

    Attributes:
        theta: the best iterate (lowest loss).
        loss: its loss.
        history: the loss at every iterate, starting with ``theta0``'s.
        grad_norm: the gradient's norm at every iterate.
        steps: iterations run.
        reason: why it stopped (``"gtol"``, ``"ftol"``, ``"steps"``, ``"non-finite"``).
        wall_s: seconds (compilation included).
    """

    theta: Float[Array, " p"]
    loss: float = eqx.field(static=True)
    history: np.ndarray
    grad_norm: np.ndarray
    steps: int = eqx.field(static=True)
    reason: str = eqx.field(static=True)
    wall_s: float = eqx.field(static=True)

    @property
    def converged(self) -> bool:
        return self.reason in ("gtol", "ftol")


def forward_gradient(loss: Callable[[Float[Array, " p"]], Float[Array, ""]]) -> Callable:
    """``loss`` whose reverse-mode derivative is computed in forward mode
    (``jax.jacfwd``: one tangent per parameter), for ``jax.grad`` and every optax line
    search alike: for a few parameters through a long simulation it compiles and runs
    faster than reverse mode, and needs only forward-mode derivatives of the loss."""

    @jax.custom_vjp
    def f(theta):
        return loss(theta)

    def fwd(theta):
        grad, value = jax.jacfwd(lambda x: (loss(x), loss(x)), has_aux=True)(theta)
        return value, grad

    def bwd(grad, ct):
        return (ct * grad,)

    f.defvjp(fwd, bwd)
    return f


def _keeps_value(state) -> bool:
    try:
        return optax.tree.get(state, "value") is not None
    except (KeyError, ValueError):
        return False


def minimize(
    loss: Callable[[Float[Array, " p"]], Float[Array, ""]],
    theta0: Float[Array, " p"],
    optimizer: optax.GradientTransformation,
    *,
    steps: int = 200,
    gtol: float = 1e-9,
    ftol: float = 1e-10,
    patience: int = 5,
    progress: bool | None = None,
    callback: Callable[[int, Float[Array, " p"], float], None] | None = None,
    forward_mode: bool = False,
) -> Minimized:
    """Minimise ``loss`` from ``theta0`` with an optax ``optimizer`` (see the module
    docstring for the stopping rules). ``callback(step, theta, loss)`` is called on the
    host after every iteration.

    ``forward_mode``: the gradient by forward mode (:func:`forward_gradient`) instead
    of reverse mode; for a loss of a few parameters through a long simulation it
    compiles and runs faster (the loss's simulations must then be differentiable in
    forward mode, e.g. with ``diffrax.ForwardMode()``)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    t_start = time.perf_counter()
    opt = optax.with_extra_args_support(optimizer)
    theta = jnp.asarray(theta0, float)
    state = opt.init(theta)
    if forward_mode:
        loss = forward_gradient(loss)
    if _keeps_value(state):  # a line search (optax.lbfgs): reuse the value it computed
        value_and_grad = optax.value_and_grad_from_state(loss)
    else:
        plain = jax.value_and_grad(loss)
        value_and_grad = lambda th, state: plain(th)  # noqa: E731

    @jax.jit
    def step(theta, state):
        value, grad = value_and_grad(theta, state=state)
        updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(theta, updates), state, value, jnp.linalg.norm(grad)

    if progress is None:
        progress = sys.stderr.isatty()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="fit", unit="step")
    history, gnorms = [], []
    best_theta, best = theta, np.inf
    reason, quiet, k = "steps", 0, 0
    for k in range(steps):
        new, state, value, gn = step(theta, state)
        value, gn = float(value), float(gn)  # the loss and gradient at `theta`
        if not (np.isfinite(value) and np.isfinite(gn)):
            reason = "non-finite"
            break
        history.append(value)
        gnorms.append(gn)
        if value < best:
            best_theta, best = theta, value
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{value:.4g}")
        if callback is not None:
            callback(k, theta, value)
        if gn <= gtol:
            reason = "gtol"
            break
        if len(history) > 1 and history[-2] - value <= ftol * abs(history[-2]):
            quiet += 1
            if quiet >= patience:
                reason = "ftol"
                break
        else:
            quiet = 0
        theta = new
    if bar is not None:
        bar.close()
    return Minimized(
        theta=best_theta,
        loss=float(best),
        history=np.asarray(history),
        grad_norm=np.asarray(gnorms),
        steps=len(history),
        reason=reason,
        wall_s=time.perf_counter() - t_start,
    )
