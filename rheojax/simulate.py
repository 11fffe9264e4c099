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

from .events import simulate_events
from .finite import check_finite_material
from .kinematics import Finite, kinematics_from_name
from .material import Material
from .modes import Operators, QuasiStatic
from .result import Result, build_result
from .scenario import Ref, Scenario

__all__ = [
    "simulate",
    "Result",
    "require_x64",
    "reverse_adjoint",
    "operators",
    "LargeStrainWarning",
    "FiniteStrainError",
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
    return Operators(
        asm=disc.asm,
        layout=disc.layout,
        K=disc.asm.stiffness(gl, gm),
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
    material: Material,
    scenario: Scenario,
    *,
    adjoint: diffrax.AbstractAdjoint | None = None,
    progress: bool = False,
    throw: bool = True,
) -> Result:
    """Simulate ``scenario`` with ``material``.

    Args:
        material: the parameters (differentiable; batch with ``jax.vmap``).
        scenario: everything else (mesh, constraints, protocol, mode, tolerances).
        adjoint: diffrax adjoint (default :func:`reverse_adjoint`: ``RecursiveCheckpointAdjoint``,
            the exact gradient of the discrete solve; ``diffrax.ForwardMode()`` for
            ``jax.jacfwd``).
        progress: show a tqdm progress bar per segment (not under vmap).
        throw: raise if a solve fails (e.g. max_steps reached); else NaN-free
            partial results with ``num_steps`` at the limit.

    Returns:
        :class:`Result`.
    """
    require_x64()
    if not isinstance(material, Material):
        raise TypeError(f"material must be a rheojax.Material, got {type(material).__name__}")
    if material.E.ndim != 1:
        raise ValueError("simulate takes one parameter set; for a batch use jax.vmap or rheojax.sweep")
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a rheojax.Scenario, got {type(scenario).__name__}")
    if isinstance(scenario.body.kinematics, Finite) and isinstance(scenario.mode, QuasiStatic):
        check_finite_material(material.c3)
    adjoint = reverse_adjoint(scenario) if adjoint is None else adjoint
    try:
        res = _simulate(material, Ref(scenario), adjoint, bool(progress), bool(throw), _averaged(material, scenario))
    except Exception as e:  # noqa: BLE001 - diffrax's step-limit error surfaces as a runtime error
        if not (isinstance(scenario.body.kinematics, Finite) and "max" in str(e).lower()):
            raise
        raise FiniteStrainError(_diagnose_failure(material, scenario, adjoint)) from e
    _warn_large_strain(res)
    return res


class FiniteStrainError(RuntimeError):
    """A finite-strain simulation could not continue: elements would invert or the
    equilibrium (Newton) did not converge, however small the steps."""


def _diagnose_failure(material: Material, scenario: Scenario, adjoint) -> str:
    """Where a failed finite-strain run stopped: the last save time it reached, and the
    element with the smallest J there."""
    from .hyperelastic import jacobians

    res = _simulate(material, Ref(scenario), adjoint, False, False, _averaged(material, scenario))
    u = np.asarray(res.u)
    ts = np.asarray(res.ts)
    ok = np.flatnonzero(np.all(np.isfinite(u.reshape(len(ts), -1)), axis=1) & np.isfinite(ts))
    k = int(ok[-1]) if len(ok) else 0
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
def _simulate(material: Material, scenario_ref: Ref, adjoint, progress: bool, throw: bool, averaged: bool) -> Result:
    # The scenario is static (hashed by identity): its index arrays stay numpy and its
    # matrices become compile-time constants; only the material is traced.
    scenario: Scenario = scenario_ref.obj
    ops = operators(material, scenario, averaged)
    if scenario.instruments:
        return simulate_events(ops, scenario, adjoint, throw)
    return _simulate_segments(ops, scenario, adjoint, progress, throw)


def _simulate_segments(ops: Operators, scenario: Scenario, adjoint, progress: bool, throw: bool) -> Result:
    """One ``diffeqsolve`` per segment of the schedule (constraint sets known in advance)."""
    mode, opts, sched = scenario.mode, scenario.options, scenario.schedule
    y = mode.initial_state(ops)
    prepared = mode.prepare(ops)
    cache: dict = {}
    outs, kappas, steps, rejected = [], [], [], []
    meter = diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter()
    for seg in sched.segments:
        term = mode.term(ops, prepared, seg.kappa, seg.view(sched.constraints), cache)
        y = mode.start_segment(term, y, seg.t0)
        ctrl = mode.step_controller(opts.rtol, opts.atol, np.asarray(seg.kinks))
        save_ts = seg.ts if len(seg.ts) else np.array([seg.t1])
        saveat = diffrax.SaveAt(
            subs=[
                diffrax.SubSaveAt(
                    ts=jnp.asarray(save_ts), fn=lambda t, yy, args, term=term: ops.diagnose(term.outputs(t, yy, args))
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
