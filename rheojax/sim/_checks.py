"""What ``simulate`` checks of a concrete result on the host: why a run failed (the
step or event budget, a finite-strain solve that could not go on), and whether its
results should be trusted as they are (the constraints followed, small strain stayed
small, no volumetric locking)."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ..fe._hyperelastic import jacobians
from ..fe._kinematics import Finite
from ..fe._volumetric import LOCKING_POISSON
from ._errors import (
    ConstraintWarning,
    EventLimitError,
    FiniteStrainError,
    LargeStrainWarning,
    LockingWarning,
    StepLimitError,
)
from ._material import Material
from ._result import Result
from ._scenario import Scenario

__all__ = ["CONSTRAINT_TOL", "SMALL_STRAIN_LIMIT", "constraint_residual", "raise_failure", "warn_untrusted"]


def raise_failure(res: Result, material: Material, scenario: Scenario, averaged: bool) -> None:
    """Raise the error that says why a run's results are not finite (none if they are)."""
    if np.all(np.isfinite(np.asarray(res.u))):
        return
    contact = scenario.schedule.contact
    if contact is not None and res.out_of_events is not None and bool(res.out_of_events):
        raise EventLimitError(_diagnose_event_limit(res, scenario, contact.max_events))
    if isinstance(scenario.body.kinematics, Finite) and (_stalled(res) or not _used_up_steps(res, scenario)):
        raise FiniteStrainError(_diagnose_failure(res, material, scenario))
    raise StepLimitError(_diagnose_step_limit(res, scenario))


STALL_FRACTION = 0.2
"""A failed run whose rejected steps are at least this fraction of its attempts had
stalled (it could not go on however small its steps); one with fewer simply ran out of
steps. Healthy runs reject a few per cent."""


def _stalled(res: Result) -> bool:
    rejected = int(res.num_rejected)
    return rejected >= STALL_FRACTION * (int(res.num_steps) + rejected)


def _used_up_steps(res: Result, scenario: Scenario) -> bool:
    """Whether the run took at least ``max_steps`` steps (a lower bound on what its
    failed solve took: the counts add up over its solves)."""
    return int(res.num_steps) + int(res.num_rejected) >= scenario.options.max_steps


def warn_untrusted(res: Result, material: Material, scenario: Scenario, averaged: bool) -> None:
    """Warn where a result should not be trusted as it is (concrete results only)."""
    _warn_large_strain(res)
    _warn_constraint_residual(res, scenario)
    _warn_locking(material, averaged)


CONSTRAINT_TOL = 1e-3  # of the largest prescribed displacement


def constraint_residual(result: Result, scenario: Scenario) -> float:
    """Largest |u - target| over the prescribed and fixed dofs while their constraints
    are active, at the save times, relative to the largest prescribed displacement."""
    u, ts = np.asarray(result.u), np.asarray(result.ts)
    worst = 0.0
    for c in scenario.constraints:
        on = (ts > c.start) & (ts < c.end)
        if not np.any(on):
            continue
        comps = list(c.components)
        got = u[on][:, np.asarray(c.nodes)][:, :, comps]
        target = 0.0 if c.trajectory is None else c.trajectory.position_np(ts[on]).reshape(-1, 1, len(comps))
        worst = max(worst, float(np.max(np.abs(got - target))))
    return worst / scenario.schedule.su


def _concrete_result(res: Result) -> bool:
    return not isinstance(res.u, jax.core.Tracer)  # pyright: ignore[reportAttributeAccessIssue]


def _warn_constraint_residual(res: Result, scenario: Scenario) -> None:
    if not _concrete_result(res) or not np.all(np.isfinite(np.asarray(res.u))):
        return
    r = constraint_residual(res, scenario)
    if r > CONSTRAINT_TOL:
        warnings.warn(
            f"the solution misses the prescribed displacements by up to {r:.2%} of the largest one "
            f"(tolerance {CONSTRAINT_TOL:.1%}): the constraint stabilisation (psi = {scenario.options.psi:g} /s) "
            "is too slow for this protocol, or the solver tolerance too loose; raise psi or tighten rtol",
            ConstraintWarning,
            stacklevel=4,
        )


def _warn_locking(material: Material, averaged: bool) -> None:
    nu = material.poisson
    if isinstance(nu, jax.core.Tracer) or averaged:  # pyright: ignore[reportAttributeAccessIssue]
        return
    if float(np.max(np.asarray(nu))) >= LOCKING_POISSON:
        warnings.warn(
            f"Poisson's ratio {float(np.max(np.asarray(nu))):.5g} on plain linear elements: nearly incompressible "
            "material locks them (forces too high by up to orders of magnitude, worse as nu -> 0.5). Use "
            'Body(volumetric="nodal") or "auto" (the default; [body] volumetric in files), the averaged '
            "nodal volume, which does not lock",
            LockingWarning,
            stacklevel=4,
        )


def _diagnose_event_limit(res: Result, scenario: Scenario, max_events: int) -> str:
    t_last = float(np.asarray(res.ts)[_last_reached(res)])
    return (
        f"the contact events ran out: max_events = {max_events} segments were used up; the last save time "
        f"reached is t = {t_last:.6g} s of {scenario.end_time:g} s. Raise [solver] max_events "
        "(Scenario.build(..., max_events=...)); many events come from nodes that chatter between states "
        "(contact, or Coulomb stick and slip, e.g. a sliding 3D contact whose direction keeps turning)"
    )


def _last_reached(res: Result) -> int:
    """The index of the last save time a run that failed (without throwing) reached."""
    u = np.asarray(res.u)
    ts = np.asarray(res.ts)
    ok = np.all(np.isfinite(u.reshape(len(ts), -1)), axis=1) & np.isfinite(ts)
    # a solve that stops early leaves its remaining save times non-finite (the later
    # segments then start from wherever it stopped): the first gap is where it ended
    bad = np.flatnonzero(~ok)
    return max(int(bad[0]) - 1, 0) if len(bad) else len(ts) - 1


def _diagnose_step_limit(res: Result, scenario: Scenario) -> str:
    """Which solve ran out of steps, and from when the results are missing."""
    t_last = float(np.asarray(res.ts)[_last_reached(res)])
    segs = scenario.schedule.segments
    k = next((i for i, sg in enumerate(segs) if sg.t0 <= t_last < sg.t1), len(segs) - 1)
    where = (
        f"segment {k + 1} of {len(segs)} (t = {segs[k].t0:g} to {segs[k].t1:g} s)"
        if not scenario.instruments
        else "a contact segment"
    )
    return (
        f"the solver ran out of steps: max_steps = {scenario.options.max_steps} (per solve) was used up in "
        f"{where}; the last save time reached is t = {t_last:.6g} s of {scenario.end_time:g} s. Raise "
        "[solver] max_steps (Scenario(max_steps=...)), or loosen rtol"
    )


def _diagnose_failure(res: Result, material: Material, scenario: Scenario) -> str:
    """Where a failed finite-strain run stopped: the last save time it reached, and the
    element with the smallest J there."""
    k = _last_reached(res)
    u, ts = np.asarray(res.u), np.asarray(res.ts)
    el = scenario.discretisation.resolve(material.poisson).elements
    assert el is not None
    J = np.asarray(jacobians(el, jnp.asarray(u[k].ravel())))
    e = int(np.argmin(J))
    nodes = scenario.mesh.elements[e].tolist()
    worst = f"element {e} (nodes {nodes}) has the smallest J = det F = {J[e]:.3g}"
    kin = scenario.body.kinematics
    assert isinstance(kin, Finite)
    if not _used_up_steps(res, scenario) and k + 1 < len(ts):
        # no solve ran out of steps, so the integration reached its end: what failed is
        # an equilibrium solved afterwards for the outputs at a save time
        return (
            f"the finite-strain integration reached t = {scenario.end_time:g} s ({int(res.num_steps)} steps), "
            f"but the equilibrium for the outputs at the save time t = {ts[k + 1]:.6g} s could not be solved "
            f"(Newton did not converge within max_newton = {kin.max_newton} iterations from its start, or it "
            f"inverted an element), nor at the save times after it that are missing. At t = {ts[k]:.6g} s, the "
            f"last one solved, {worst}. Save at more times (each solve starts from the ones before it), or raise "
            "rj.Finite(max_newton=...)."
        )
    return (
        f"the finite-strain solve stopped after t = {ts[k]:.6g} s (the last save time it reached): "
        f"steps were rejected until max_steps ({scenario.options.max_steps}; {int(res.num_rejected)} of "
        f"{int(res.num_steps) + int(res.num_rejected)} steps were rejected) because the equilibrium "
        f"or an implicit stage could not be solved without inverting an element. At t = {ts[k]:.6g} s "
        f"{worst}. Causes: a prescribed "
        "motion that squashes the body through itself, an instrument that pushes past the floor, or a "
        "mesh too coarse for the strain there (refine it)."
    )


SMALL_STRAIN_LIMIT = 0.1


def _warn_large_strain(res: Result) -> None:
    """Small kinematics: warn when the run's own strain exceeds ``SMALL_STRAIN_LIMIT``
    (only where the result is concrete, i.e. not under jit/grad/vmap)."""
    if res.kinematics != "small" or res.peak_strain is None or isinstance(res.peak_strain, jax.core.Tracer):  # pyright: ignore[reportAttributeAccessIssue]
        return
    peak = float(np.nanmax(np.asarray(res.peak_strain)))
    if peak > SMALL_STRAIN_LIMIT:
        warnings.warn(
            f"this small-strain run reached a principal strain of {peak:.2f} (smallest element J "
            f"{float(np.nanmin(np.asarray(res.min_jacobian))):.2f}): beyond ~{SMALL_STRAIN_LIMIT:.0%} the "
            'linearised model is not trustworthy; consider Body(kinematics="finite")',
            LargeStrainWarning,
            stacklevel=4,
        )
