"""``simulate(material, scenario) -> Result``: a pure function that jit, grad and vmap
go through.

Per segment (constant constraint set and κ) the mode (:mod:`rheojax.modes`) builds the
affine vector field (:mod:`rheojax.dynamics`), which is integrated with
``diffrax.diffeqsolve`` using the structure-exploiting
:class:`rheojax.solvers.LinearESDIRK` and the mode's step-size controller, told the
protocol's velocity kinks (``jump_ts``). With instruments the segments end at contact
events as well (:mod:`rheojax.events`). What depends on
the material but not on time is computed once per call: the stiffness values, the
band factorisation of the free block and, in the quasi-static mode, the lifting
H = -K_ff^{-1} K_fc of each constraint set.

Float64 is required (``jax.config.update("jax_enable_x64", True)`` before building
arrays): forces span 1e-3..1e3 N, viscosities 1e4..1e7 Pa·s and the analytic checks
hold to 1e-6; float32 cannot carry that.
"""

from __future__ import annotations

import functools
import warnings

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from ..fe._kinematics import Finite, kinematics_from_name
from ..fe._volumetric import LOCKING_POISSON
from ._events import simulate_events
from ._finite import check_finite_material
from ._material import Heterogeneous, Material
from ._modes import Operators, QuasiStatic
from ._monitor import RunMonitor
from ._result import Result, build_result
from ._scenario import Ref, Scenario

__all__ = [
    "simulate",
    "Result",
    "require_x64",
    "reverse_adjoint",
    "operators",
    "LargeStrainWarning",
    "FiniteStrainError",
    "SimulationError",
    "StepLimitError",
    "EventLimitError",
    "ConstraintWarning",
    "LockingWarning",
    "constraint_residual",
]


def require_x64() -> None:
    if not jax.config.read("jax_enable_x64"):
        raise RuntimeError(
            "rheojax needs 64-bit floats: run jax.config.update('jax_enable_x64', True) "
            "at the start of your program (before creating any arrays)"
        )


def reverse_adjoint(scenario: Scenario) -> diffrax.AbstractAdjoint:
    """The reverse-mode adjoint ``simulate`` uses by default (the mode's:
    :meth:`rheojax.modes.AbstractMode.adjoint`)."""
    return scenario.mode.adjoint()


def operators(material: Material, scenario: Scenario, averaged: bool | None = None) -> Operators:
    """What a simulation computes once from the material (stiffness, body force, scales).

    ``averaged``: run on the averaged-nodal-volume discretisation (a scenario whose
    body says ``volumetric="auto"`` holds both); None: as ``material.poisson`` says."""
    disc = scenario.discretisation
    disc = disc.resolve(material.poisson) if averaged is None else disc.select(averaged)
    gl, gm = material.lame(disc.body.plane)
    # per element (a heterogeneous body, finite strain): the finite-strain terms take
    # gl, gm per element, and the small-strain M_γ (unused by them) is the mean's
    K = disc.asm.stiffness(jnp.mean(gl), jnp.mean(gm))
    return Operators(
        asm=disc.asm,
        layout=disc.layout,
        K=K,
        f=jnp.asarray(disc.body_force()),
        material=material,
        psi=scenario.options.psi,
        su=scenario.schedule.su,
        sv=scenario.sv,
        gravity=bool(np.any(disc.gravity != 0)),
        el=disc.elements,
        gl=gl,
        gm=gm,
        kinematics=kinematics_from_name(disc.body.kinematics),
    )


def simulate(
    material: Material | Heterogeneous,
    scenario: Scenario,
    *,
    adjoint: diffrax.AbstractAdjoint | None = None,
    progress: bool | RunMonitor = False,
    throw: bool = True,
) -> Result:
    """Simulate ``scenario`` with ``material``.

    Args:
        material: the parameters (differentiable; batch with ``jax.vmap``), or a
            :class:`rheojax.Heterogeneous` body (one Material per element group;
            finite kinematics).
        scenario: everything else (mesh, constraints, protocol, mode, tolerances).
        adjoint: diffrax adjoint (default :func:`reverse_adjoint`: ``RecursiveCheckpointAdjoint``,
            the exact gradient of the discrete solve; ``diffrax.ForwardMode()`` for
            ``jax.jacfwd``).
        progress: show a status line on stderr (simulated time, steps, wall time; not
            under vmap); or a :class:`rheojax.monitor.RunMonitor` (the status line, the
            outputs so far, stop on request).
        throw: raise if a solve fails (e.g. max_steps reached); else NaN-free
            partial results with ``num_steps`` at the limit.

    Returns:
        :class:`Result`.
    """
    require_x64()
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a rheojax.Scenario, got {type(scenario).__name__}")
    if isinstance(material, Heterogeneous):
        material = _element_material(material, scenario)
    elif not isinstance(material, Material):
        raise TypeError(f"material must be a rheojax.Material or Heterogeneous, got {type(material).__name__}")
    elif material.E.ndim != 1:
        raise ValueError("simulate takes one parameter set; for a batch use jax.vmap or rheojax.sweep")
    if isinstance(scenario.body.kinematics, Finite) and isinstance(scenario.mode, QuasiStatic):
        check_finite_material(material.c3)
    adjoint = reverse_adjoint(scenario) if adjoint is None else adjoint
    scenario.check_memory(_averaged(material, scenario))
    meter = progress if isinstance(progress, RunMonitor) else None
    if meter is None and progress:
        meter = RunMonitor(scenario.end_time, record=False)  # equal across calls: no recompiling
    # A concrete call runs without diffrax's in-graph error (an equinox host callback,
    # which also keeps the computation out of JAX's persistent cache) and checks the
    # result here instead; under jit/grad/vmap the in-graph error stays.
    concrete = not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(material))  # pyright: ignore[reportAttributeAccessIssue]
    res = _simulate(
        material, Ref(scenario), adjoint, meter, bool(throw) and not concrete, _averaged(material, scenario)
    )
    if throw and concrete and not np.all(np.isfinite(np.asarray(res.u))):
        if isinstance(scenario.body.kinematics, Finite):
            raise FiniteStrainError(_diagnose_failure(res, material, scenario))
        contact = scenario.schedule.contact
        if contact is not None and res.out_of_events is not None and bool(res.out_of_events):
            raise EventLimitError(_diagnose_event_limit(res, scenario, contact.max_events))
        raise StepLimitError(_diagnose_step_limit(res, scenario))
    _warn_large_strain(res)
    _warn_constraint_residual(res, scenario)
    _warn_locking(material, scenario)
    return res


def _element_material(material: Heterogeneous, scenario: Scenario) -> Material:
    """The parameters per element (a Material with batch shape (m,)), checked against
    the scenario."""
    if material.materials.E.ndim != 2:
        raise ValueError("simulate takes one Heterogeneous body; for a batch use jax.vmap or rheojax.sweep")
    m = len(scenario.mesh.elements)
    if material.n_elements != m:
        raise ValueError(f"the Heterogeneous material has groups for {material.n_elements} elements; the mesh has {m}")
    if not isinstance(scenario.body.kinematics, Finite):
        raise ValueError(
            'a Heterogeneous body runs with finite kinematics (Body(kinematics="finite")): its branch states '
            "are per element there, while the small-strain model's nodal branch states assume one relaxation "
            "rate per branch for the whole body"
        )
    return material.per_element()


class ConstraintWarning(UserWarning):
    """The solution does not follow the prescribed displacements to the tolerance."""


class LockingWarning(UserWarning):
    """Nearly incompressible material on plain linear elements (volumetric locking)."""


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
            stacklevel=3,
        )


def _warn_locking(material: Material, scenario: Scenario) -> None:
    nu = material.poisson
    if isinstance(nu, jax.core.Tracer) or _averaged(material, scenario):  # pyright: ignore[reportAttributeAccessIssue]
        return
    if float(np.max(np.asarray(nu))) >= LOCKING_POISSON:
        warnings.warn(
            f"Poisson's ratio {float(np.max(np.asarray(nu))):.5g} on plain linear elements: nearly incompressible "
            "material locks them (forces too high by up to orders of magnitude, worse as nu -> 0.5). Use "
            'Body(volumetric="nodal") or "auto" (the default; [body] volumetric in files), the averaged '
            "nodal volume, which does not lock",
            LockingWarning,
            stacklevel=3,
        )


class SimulationError(RuntimeError):
    """A simulation could not reach its end time."""


class FiniteStrainError(SimulationError):
    """A finite-strain simulation could not continue: elements would invert or the
    equilibrium (Newton) did not converge, however small the steps."""


class StepLimitError(SimulationError):
    """A solve used up ``max_steps`` before the end of its segment."""


class EventLimitError(SimulationError):
    """A contact simulation used up its ``max_events`` segments before the end."""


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
    from ..fe._hyperelastic import jacobians

    k = _last_reached(res)
    u, ts = np.asarray(res.u), np.asarray(res.ts)
    el = scenario.discretisation.resolve(material.poisson).elements
    assert el is not None
    J = np.asarray(jacobians(el, jnp.asarray(u[k].ravel())))
    e = int(np.argmin(J))
    nodes = scenario.mesh.elements[e].tolist()
    return (
        f"the finite-strain solve stopped after t = {ts[k]:.6g} s (the last save time it reached): "
        f"steps were rejected until max_steps ({scenario.options.max_steps}) because the equilibrium "
        f"or an implicit stage could not be solved without inverting an element. At t = {ts[k]:.6g} s "
        f"element {e} (nodes {nodes}) has the smallest J = det F = {J[e]:.3g}. Causes: a prescribed "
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
            stacklevel=3,
        )


class LargeStrainWarning(UserWarning):
    """A small-strain simulation went beyond small strain."""


def _averaged(material: Material, scenario: Scenario) -> bool:
    # decided here, before the inner jit traces the material (a concrete ν can be read)
    return scenario.discretisation.resolve(material.poisson).averaged


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5))
def _simulate(
    material: Material, scenario_ref: Ref, adjoint, progress: RunMonitor | None, throw: bool, averaged: bool
) -> Result:
    # The scenario is static (hashed by identity): its index arrays stay numpy and its
    # matrices become compile-time constants; only the material is traced.
    scenario: Scenario = scenario_ref.obj
    ops = operators(material, scenario, averaged)
    if scenario.instruments:
        return simulate_events(ops, scenario, adjoint, throw, progress)
    return _simulate_segments(ops, scenario, adjoint, progress, throw)


def _saved(monitor: RunMonitor | None, t, ops: Operators, term, y):
    out = ops.diagnose(term.outputs(t, y, None))
    return out if monitor is None else monitor.saving(t, out)


def _simulate_segments(ops: Operators, scenario: Scenario, adjoint, progress: RunMonitor | None, throw: bool) -> Result:
    """One ``diffeqsolve`` per segment of the schedule (constraint sets known in advance)."""
    mode, opts, sched = scenario.mode, scenario.options, scenario.schedule
    y = mode.initial_state(ops)
    prepared = mode.prepare(ops)
    cache: dict = {}
    outs, kappas, steps, rejected = [], [], [], []
    monitor = progress
    for seg in sched.segments:
        meter = monitor.meter(seg.t0, seg.t1) if monitor is not None else diffrax.NoProgressMeter()
        term = mode.term(ops, prepared, seg.kappa, seg.view(sched.constraints), cache)
        y = mode.start_segment(term, y, seg.t0)
        ctrl = mode.step_controller(opts.rtol, opts.atol, np.asarray(seg.kinks), ops.error_norm(scenario.mesh.size))
        save_ts = seg.ts if len(seg.ts) else np.array([seg.t1])
        saveat = diffrax.SaveAt(
            subs=[
                diffrax.SubSaveAt(
                    ts=jnp.asarray(save_ts), fn=lambda t, yy, args, term=term: _saved(monitor, t, ops, term, yy)
                ),
                diffrax.SubSaveAt(t1=True),
            ]
        )
        sol = diffrax.diffeqsolve(
            term,
            term.solver(),
            seg.t0,
            seg.t1,
            mode.dt0(seg.t0, seg.t1),
            y,
            saveat=saveat,
            stepsize_controller=ctrl,
            max_steps=opts.max_steps,
            adjoint=adjoint,
            throw=throw,
            progress_meter=meter,
        )
        assert sol.ys is not None
        out, y_end = sol.ys
        y = jax.tree_util.tree_map(lambda a: a[-1], y_end)
        if len(seg.ts):
            outs.append(out)
            kappas.append(np.full(len(seg.ts), seg.kappa))
        steps.append(sol.stats["num_steps"])
        rejected.append(sol.stats["num_rejected_steps"])
    cat = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *outs)
    return build_result(
        scenario,
        jnp.asarray(sched.ts),
        cat,
        np.concatenate(kappas),
        jnp.sum(jnp.stack(steps)),
        jnp.sum(jnp.stack(rejected)),
    )
