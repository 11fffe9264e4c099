"""One segment's solve: the ``diffrax.diffeqsolve`` set-up that every driver shares --
static constraint sets (:mod:`rheojax.sim._simulate`), contact events
(:mod:`rheojax.sim._events`) and batches with one step sequence
(:mod:`rheojax.sweep._lockstep`).

A segment is integrated from t0 to t1 (or to an event that ends it earlier) and saves
``save_fn(t, y)`` at the save times it is given, plus the state at its end.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = ["SegmentSolve", "solve_segment"]


class SegmentSolve(eqx.Module):
    """What a segment's solve returns.

    Attributes:
        saved: ``save_fn`` at the save times (diffrax's fill where they were not reached).
        y1: the state where the solve ended.
        t1: where it ended (the segment's end, or an event's time).
        event: an event ended it.
        steps, rejected: accepted and rejected steps.
        maxed: it used up ``max_steps``.
        ok: it succeeded.
        controller_state: the step-size controller's final state (None unless asked for).
        solver_state: the solver's final state (None unless asked for).
    """

    saved: Any
    y1: Any
    t1: Float[Array, ""]
    event: Bool[Array, ""]
    steps: Int[Array, ""]
    rejected: Int[Array, ""]
    maxed: Bool[Array, ""]
    ok: Bool[Array, ""]
    controller_state: Any = None
    solver_state: Any = None


def solve_segment(
    term: diffrax.AbstractTerm,
    solver: diffrax.AbstractSolver,
    t0: float | Float[Array, ""],
    t1: float | Float[Array, ""],
    dt0: float | Float[Array, ""],
    y0: Any,
    *,
    save_ts: Float[ArrayLike, " T"],
    save_fn: Callable[[Any, Any], Any],
    controller: diffrax.AbstractStepSizeController,
    max_steps: int,
    adjoint: diffrax.AbstractAdjoint,
    throw: bool,
    meter: diffrax.AbstractProgressMeter | None = None,
    event: diffrax.Event | None = None,
    keep_controller_state: bool = False,
    keep_solver_state: bool = False,
) -> SegmentSolve:
    """Integrate one segment (see the module docstring)."""
    saveat = diffrax.SaveAt(
        subs=[
            diffrax.SubSaveAt(ts=jnp.asarray(save_ts), fn=lambda t, y, args: save_fn(t, y)),
            diffrax.SubSaveAt(t1=True),
        ],
        controller_state=keep_controller_state,
        solver_state=keep_solver_state,
    )
    sol = diffrax.diffeqsolve(
        term,
        solver,
        t0,
        t1,
        dt0,
        y0,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        event=event,
        throw=throw,
        progress_meter=diffrax.NoProgressMeter() if meter is None else meter,
    )
    assert sol.ys is not None and sol.ts is not None
    saved, y_end = sol.ys
    return SegmentSolve(
        saved=saved,
        y1=jax.tree_util.tree_map(lambda a: a[-1], y_end),
        t1=sol.ts[1][-1],
        event=jnp.asarray(sol.event_mask) if event is not None else jnp.asarray(False),
        steps=jnp.asarray(sol.stats["num_steps"]),
        rejected=jnp.asarray(sol.stats["num_rejected_steps"]),
        maxed=sol.result == diffrax.RESULTS.max_steps_reached,
        ok=sol.result == diffrax.RESULTS.successful,
        controller_state=sol.controller_state if keep_controller_state else None,
        solver_state=sol.solver_state if keep_solver_state else None,
    )
