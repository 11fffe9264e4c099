r"""A batch of simulations of one scenario advanced together, with one step sequence.

``jax.vmap`` of :func:`rheojax.simulate` gives every member its own adaptive step
sequence: the batched while loop runs until the slowest member is done, and every
``cond`` inside it (the solver's reuse of its factorisation when the step size has not
changed, a step's acceptance) becomes a select that computes both branches for all
members. Here the batch is one ODE instead: the state carries a leading batch axis,
the vector field and the resolvent are vmapped over the members, and the step-size
controller measures the error as the *largest* of the members' RMS errors. So

* the step sequence is shared: each accepted step is accurate enough for every member
  (each member is integrated at least as accurately as its own adaptive run would be),
* the step size, and with it every predicate of the solver, is one scalar: the
  factorisation is reused or recomputed for the whole batch, no branch is batched,
* the per-step overhead (the while loop, the controller, the saving) is paid once for
  the batch, and the arithmetic is vectorised over members.

A member whose state stops being finite (an invalid parameter set) is left out of the
error norm, so it cannot stall the batch; its outputs are NaN and
:attr:`BatchResult.ok` says which members failed.

Scope: scenarios without instruments (their segments are known in advance), small
strain. Contact events differ per member (a shared event time does not exist) and the
finite-strain Newton stages can fail per member; :func:`rheojax.sweep.sweep_simulate`
falls back to ``jax.vmap`` of :func:`rheojax.simulate` there.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, PyTree

from ..fe._kinematics import Finite
from ..sim._driver import solve_segment
from ..sim._dynamics import SegmentTerm
from ..sim._material import Material
from ..sim._modes import AbstractMode
from ..sim._result import Result, build_result
from ..sim._scenario import Scenario
from ..sim._simulate import operators, require_x64
from ..sim._solvers import AffineTerm, LinearESDIRK
from ..sim._static import Ref

__all__ = [
    "BatchResult",
    "BatchedTerm",
    "batch_discretisation",
    "batch_norm",
    "lockstep_core",
    "lockstep_supported",
    "simulate_lockstep",
]


def batch_norm(x: PyTree) -> Float[Array, ""]:
    """The largest of the members' RMS norms (leading axis: the members); members
    whose error is not finite are left out (they failed; see the module docstring)."""
    per = jax.vmap(optx.rms_norm)(x)
    return jnp.max(jnp.where(jnp.isfinite(per), per, 0.0))


class BatchedTerm(AffineTerm):
    """B segment terms as one affine term on a state with a leading batch axis.

    ``build(material, extras)`` makes one member's :class:`SegmentTerm`; ``extras`` holds
    what it costs to compute and depends on the material (the quasi-static lifting, the
    dynamic mode's bands), computed once per segment for all members, so that the
    vector field rebuilds only the cheap parts (stiffness values, rates).
    """

    materials: Material
    extras: PyTree
    build: Callable[[Material, PyTree], SegmentTerm] = eqx.field(static=True)

    def _map(self, fn: Callable, *batched: Any) -> Any:
        return jax.vmap(lambda m, e, *a: fn(self.build(m, e), *a))(self.materials, self.extras, *batched)

    def rhs(self, t, y, args, ref=None):
        return self._map(lambda term, yy: term.rhs(t, yy, args, ref=ref), y)

    def prepare(self, theta, ref, args):
        # θ = γh is shared by the batch: one scalar, so the solver's reuse of the
        # prepared resolvent is a genuine skip, not a select
        return self._map(lambda term: term.prepare(theta, ref, args))

    def resolve(self, prepared, x, args):
        return self._map(lambda term, p, xx: term.resolve(p, xx, args), prepared, x)

    def member_map(self, fn: Callable[[SegmentTerm, Any], Any], y: Any) -> Any:
        """``fn(term_i, y_i)`` for every member."""
        return self._map(fn, y)


class BatchResult(eqx.Module):
    """What :func:`simulate_lockstep` returns.

    Attributes:
        result: a :class:`rheojax.Result` whose arrays have a leading batch axis (the
            step counts are the batch's, shared by every member).
        ok: whether each member's run stayed finite.
    """

    result: Result
    ok: Bool[Array, " B"]


def lockstep_supported(scenario: Scenario) -> str | None:
    """None if :func:`simulate_lockstep` can run ``scenario``; else why not."""
    if scenario.instruments:
        return "the scenario has instruments (contact events differ per member)"
    if isinstance(scenario.body.kinematics, Finite):
        return "finite-strain kinematics (their Newton stages fail per member)"
    return None


def _keyed(view, k: int):
    # a key under which this segment's lifting is handed from the batch's precomputation
    # to the vector field (segments that already share one keep it)
    return view if view.lift_key is not None else dataclasses.replace(view, lift_key=("lockstep", k))


def simulate_lockstep(materials: Material, scenario: Scenario) -> BatchResult:
    """Simulate ``scenario`` for a batch of materials (leading axis) with one shared step
    sequence (see the module docstring). Jitted; the scenario is static (by identity)."""
    require_x64()
    why = lockstep_supported(scenario)
    if why is not None:
        raise ValueError(f"simulate_lockstep cannot run this scenario: {why}; use jax.vmap(rheojax.simulate)")
    if not isinstance(materials, Material) or materials.E.ndim != 2:
        raise ValueError("simulate_lockstep takes a batch of materials (rheojax.sweep.stack of Materials)")
    return lockstep_core(materials, Ref(scenario), batch_discretisation(materials, scenario))


def batch_discretisation(materials: Material, scenario: Scenario) -> bool:
    """Whether the batch runs on the averaged-nodal-volume discretisation (a body with
    ``volumetric="auto"`` decides by ν; a traced ν takes the element one, as
    :func:`rheojax.simulate` does). A concrete batch whose ν fall on both sides of the
    threshold is refused: its members would run on different discretisations."""
    disc = scenario.discretisation
    try:
        nus = [float(v) for v in np.ravel(np.asarray(materials.poisson))]
    except Exception:  # noqa: BLE001 - traced
        return disc.resolve(materials.poisson).averaged
    averaged = {disc.resolve(v).averaged for v in nus}
    if len(averaged) != 1:
        raise ValueError(
            "the batch's Poisson ratios fall on both sides of the scenario's volumetric switch "
            '(volumetric = "auto"): split the batch, or set the body\'s volumetric explicitly'
        )
    return averaged.pop()


@functools.partial(jax.jit, static_argnums=(1, 2))
def lockstep_core(materials: Material, scenario_ref: Ref, averaged: bool) -> BatchResult:
    """The jitted body of :func:`simulate_lockstep` (for callers that jit around it)."""
    scenario: Scenario = scenario_ref.obj
    mode: AbstractMode = scenario.mode
    opts, sched = scenario.options, scenario.schedule
    ops_of = lambda m: operators(m, scenario, averaged)  # noqa: E731
    y = jax.vmap(lambda m: mode.initial_state(ops_of(m)))(materials)
    outs, kappas, steps, rejected, solved = [], [], [], [], []
    for k, seg in enumerate(sched.segments):
        view = _keyed(seg.view(sched.constraints), k)
        kappa = seg.kappa

        keys: list = []  # the cache's keys (static), filled while tracing extras_of

        def extras_of(m, view=view, kappa=kappa, keys=keys):
            ops = ops_of(m)
            prepared = mode.prepare(ops)
            cache: dict = {}
            mode.term(ops, prepared, kappa, view, cache)
            keys[:] = list(cache)
            return prepared, list(cache.values())

        extras = jax.vmap(extras_of)(materials)

        def build(m, e, view=view, kappa=kappa, keys=keys):
            prepared, values = e
            return mode.term(ops_of(m), prepared, kappa, view, dict(zip(keys, values)))

        term = BatchedTerm(materials, extras, build)
        y = term.member_map(lambda tm, yy, t0=seg.t0: mode.start_segment(tm, yy, t0), y)

        def save(t, yy, term=term, ops_of=ops_of):
            return jax.vmap(lambda m, e, y1: ops_of(m).diagnose(term.build(m, e).outputs(t, y1, None)))(
                term.materials, term.extras, yy
            )

        sol = solve_segment(
            term,
            LinearESDIRK(),
            seg.t0,
            seg.t1,
            mode.dt0(seg.t0, seg.t1),
            y,
            save_ts=seg.ts if len(seg.ts) else np.array([seg.t1]),
            save_fn=save,
            controller=mode.step_controller(opts.rtol, opts.atol, np.asarray(seg.kinks), norm=batch_norm),
            max_steps=opts.max_steps,
            adjoint=mode.adjoint(),
            throw=False,
        )
        y = sol.y1
        if len(seg.ts):  # saved outputs are (T, B, ...): members first
            outs.append(jtu.tree_map(lambda a: jnp.swapaxes(a, 0, 1), sol.saved))
            kappas.append(np.full(len(seg.ts), seg.kappa))
        solved.append(sol.ok)
        steps.append(sol.steps)
        rejected.append(sol.rejected)
    cat = jtu.tree_map(lambda *a: jnp.concatenate(a, axis=1), *outs)
    n_steps = jnp.sum(jnp.stack(steps))
    n_rej = jnp.sum(jnp.stack(rejected))
    kappa = np.concatenate(kappas)
    res = eqx.filter_vmap(
        lambda o: build_result(scenario, jnp.asarray(sched.ts), o, kappa, n_steps, n_rej),
    )(cat)
    finite = jax.vmap(lambda u: jnp.all(jnp.isfinite(u)))(res.u)
    ok = finite & jnp.all(jnp.stack(solved))
    return BatchResult(result=res, ok=ok)
