"""``simulate(material, scenario) -> Result``: a pure function that jit, grad and vmap
go through.

Per segment (constant constraint set and κ) the mode (:mod:`rheojax.sim._modes`)
builds the affine vector field (:mod:`rheojax.sim._dynamics`), which is integrated
(:func:`rheojax.sim._driver.solve_segment`) with the structure-exploiting
:class:`rheojax.sim._solvers.LinearESDIRK` and the mode's step-size controller, told
the protocol's velocity kinks (``jump_ts``). With instruments the segments end at
contact events as well (:mod:`rheojax.sim._events`). What depends on
the material but not on time is computed once per call: the stiffness values, the
band factorisation of the free block and, in the quasi-static mode, the lifting
H = -K_ff^{-1} K_fc of each constraint set.

Float64 is required (``jax.config.update("jax_enable_x64", True)`` before building
arrays): forces span 1e-3..1e3 N, viscosities 1e4..1e7 Pa·s and the analytic checks
hold to 1e-6; float32 cannot carry that.
"""

from __future__ import annotations

import dataclasses
import functools
import operator

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from ..fe._amg import AmgPool
from ..fe._iterative import IterativeLayout
from ..fe._kinematics import Finite, kinematics_from_name
from ._checks import raise_failure, warn_untrusted
from ._driver import solve_segment
from ._events import simulate_events
from ._finite import check_finite_material
from ._material import Heterogeneous, Material
from ._modes import Operators, QuasiStatic
from ._monitor import RunMonitor
from ._result import NewtonCounts, Result, build_result
from ._scenario import Scenario
from ._static import Ref

__all__ = ["simulate", "require_x64", "reverse_adjoint", "operators"]


def require_x64() -> None:
    if not jax.config.read("jax_enable_x64"):
        raise RuntimeError(
            "rheojax needs 64-bit floats: run jax.config.update('jax_enable_x64', True) "
            "at the start of your program (before creating any arrays)"
        )


def reverse_adjoint(scenario: Scenario) -> diffrax.AbstractAdjoint:
    """The reverse-mode adjoint ``simulate`` uses by default (the mode's:
    :meth:`rheojax.AbstractMode.adjoint`)."""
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
        progress: show a status line on stderr (simulated time, steps, wall time; a
            tqdm bar in Jupyter; not under vmap); or a :class:`rheojax.RunMonitor` (the status line, the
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
    averaged = _averaged(material, scenario)
    scenario.check_memory(averaged)
    meter = progress if isinstance(progress, RunMonitor) else None
    if meter is None and progress:
        meter = RunMonitor(scenario.end_time, record=False)  # equal across calls: no recompiling
    # A concrete call runs without diffrax's in-graph error (an equinox host callback,
    # which also keeps the computation out of JAX's persistent cache) and checks the
    # result here instead; under jit/grad/vmap the in-graph error stays.
    concrete = not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(material))  # pyright: ignore[reportAttributeAccessIssue]
    pool = _krylov_pool(scenario, averaged)
    before = None if pool is None else pool.counts
    res = _simulate(material, Ref(scenario), adjoint, meter, bool(throw) and not concrete, averaged)
    if concrete and pool is not None and before is not None:
        jax.block_until_ready(res)
        after = pool.counts
        res = dataclasses.replace(res, krylov=tuple(after[k] - before[k] for k in ("setups", "solves", "iterations")))
    if concrete:
        if throw:
            raise_failure(res, material, scenario, averaged)
        warn_untrusted(res, material, scenario, averaged)
    return res


def _krylov_pool(scenario: Scenario, averaged: bool) -> AmgPool | None:
    # the iterative backend's host pool of the discretisation this run uses, if any
    disc = scenario.discretisation
    layout = disc.select(averaged).layout
    return layout.pool if isinstance(layout, IterativeLayout) else None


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
    return _finished(monitor, t, ops, term.outputs(t, y, None))


def _finished(monitor: RunMonitor | None, t, ops: Operators, out):
    out = ops.diagnose(out)
    return out if monitor is None else monitor.saving(t, out)


def _simulate_segments(ops: Operators, scenario: Scenario, adjoint, progress: RunMonitor | None, throw: bool) -> Result:
    """One solve per segment of the schedule (constraint sets known in advance)."""
    mode, opts, sched = scenario.mode, scenario.options, scenario.schedule
    y = mode.initial_state(ops)
    prepared = mode.prepare(ops)
    cache: dict = {}
    outs, kappas, steps, rejected, counts = [], [], [], [], []
    for seg in sched.segments:
        term = mode.term(ops, prepared, seg.kappa, seg.view(sched.constraints), cache)
        # (the initial state of a term that starts itself is its first stage's Newton
        # start as it comes: one traced solve less; a release re-equilibrates first,
        # so that its stages and outputs start from the released equilibrium)
        if not (term.starts_itself and seg is sched.segments[0]):
            y = mode.start_segment(term, y, seg.t0)
        sol = solve_segment(
            term,
            term.solver(),
            seg.t0,
            seg.t1,
            mode.dt0(seg.t0, seg.t1),
            y,
            save_ts=seg.ts if len(seg.ts) else np.array([seg.t1]),
            save_fn=(lambda t, yy: yy)
            if term.saves_states
            else lambda t, yy, term=term: _saved(progress, t, ops, term, yy),
            controller=mode.step_controller(
                opts.rtol, opts.atol, np.asarray(seg.kinks), ops.error_norm(scenario.mesh.size)
            ),
            max_steps=opts.max_steps,
            adjoint=adjoint,
            throw=throw,
            meter=None if progress is None else progress.meter(seg.t0, seg.t1),
            keep_solver_state=term.saves_states,
        )
        y = sol.y1
        if term.saves_states:
            counts.append(_counts(sol.solver_state[1]))  # StartedTsit5's state: (f, start, known)
        if len(seg.ts):
            saved = sol.saved
            if term.saves_states:
                finish = lambda t, out: _finished(progress, t, ops, out)  # noqa: E731
                saved, warm = term.outputs_along(jnp.asarray(seg.ts), saved, finish)  # pyright: ignore[reportAttributeAccessIssue]
                counts.append(_counts(warm))
            outs.append(saved)
            kappas.append(np.full(len(seg.ts), seg.kappa))
        steps.append(sol.steps)
        rejected.append(sol.rejected)
    cat = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *outs)
    return build_result(
        scenario,
        jnp.asarray(sched.ts),
        cat,
        np.concatenate(kappas),
        jnp.sum(jnp.stack(steps)),
        jnp.sum(jnp.stack(rejected)),
        newton=functools.reduce(operator.add, counts) if counts else None,
    )


def _counts(warm) -> NewtonCounts:
    # the counts a quasi-static finite-strain start carries (rheojax.sim._finite.Warm)
    return NewtonCounts(warm.solves, warm.newton.iterations, warm.newton.factorisations)
