"""Scenarios: everything about a simulation except the material parameters.

A :class:`Scenario` is the static half of ``simulate(material, scenario)``, in four
parts, the way ``diffrax.diffeqsolve`` takes its solver, controller and saveat apart:

- :class:`rheojax.sim.Discretisation` (:mod:`rheojax.sim._discretisation`): the mesh,
  its assembled matrices and band layout, the body (:class:`rheojax.Body`) -- all the
  mesh work, done once in numpy;
- :class:`rheojax.sim.Schedule` (:mod:`rheojax.sim._schedule`): the constraints and
  instruments, the time segments (the constraint set and κ are constant on each), the
  save times, the κ switch (:class:`rheojax.Switch`);
- the mode (:class:`rheojax.QuasiStatic`, :class:`rheojax.Dynamic`);
- :class:`SolverOptions`: tolerances, the CSM frequency ψ, the step limit.

:meth:`Scenario.replace` rebuilds only the part a change touches: a new tolerance or
mode reuses the discretisation and the schedule; new save times or a new switch reuse
the discretisation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import numpy as np

from .._resources import check_memory, check_mesh, estimate_bytes
from ..fe._kinematics import Finite
from ..fe._linear import AutoLinear, LinearSolver, linear_from
from ..fe._volumetric import AutoVolumetric, ElementVolume
from ..mesh._mesh import Mesh
from ._body import Body
from ._constraints import Constraint, ConstraintSet, fixed, prescribed
from ._discretisation import Discretisation
from ._errors import ScenarioError
from ._friction import AbstractFriction, Coulomb, friction_from
from ._instruments import Instrument
from ._modes import AbstractMode, QuasiStatic
from ._protocol import Protocol, Trajectory
from ._schedule import Schedule
from ._switch import AtTime, Never, Switch

__all__ = ["SolverOptions", "Scenario", "flat_compression"]


class SolverOptions(eqx.Module):
    """Step-size tolerances, CSM frequency and step limit.

    Attributes:
        rtol, atol: step-size tolerances; the state is in units of the schedule's
            displacement scale ``su`` (and velocity scale ψ·su), so ``atol`` is
            relative to those.
        psi: CSM angular frequency ψ (1/s).
        max_steps: per segment.
        linear: the linear-solver backend (:class:`rheojax.AutoLinear` by default,
            :class:`rheojax.Banded`, :class:`rheojax.Sparse`); ``Result.stats`` says
            which one ran and why.
    """

    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-6)
    psi: float = eqx.field(static=True, default=2000.0)
    max_steps: int = eqx.field(static=True, default=16384)
    linear: LinearSolver = eqx.field(static=True, default=AutoLinear(), converter=linear_from)

    def __check_init__(self):
        for name in ("rtol", "atol", "psi"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ScenarioError(f"{name} must be a finite number > 0, got {v}")
        if int(self.max_steps) < 16:
            raise ScenarioError(f"max_steps must be >= 16, got {self.max_steps}")


_OPTIONS = ("rtol", "atol", "psi", "max_steps")  # "linear" is an option that rebuilds the discretisation
_SCHEDULE = (
    "constraints",
    "end_time",
    "switch",
    "ts",
    "force_on",
    "protocol",
    "instruments",
    "contact_nodes",
    "penetration_tol",
    "max_events",
)
_DISCRETISATION = ("mesh", "body")


class Scenario(eqx.Module):
    """Static description of one simulation (see the module docstring).

    Build with :func:`flat_compression`, :meth:`Scenario.build`, or from a TOML file
    with :func:`rheojax.io.load_scenario`.
    """

    discretisation: Discretisation
    schedule: Schedule
    mode: AbstractMode = eqx.field(static=True)
    options: SolverOptions = eqx.field(static=True)

    def __check_init__(self):
        if not isinstance(self.mode, AbstractMode):
            raise ScenarioError(
                f"mode must be rheojax.QuasiStatic() or rheojax.Dynamic(...), got {self.mode!r} "
                "(scenario files and the CLI take the names 'quasi-static' | 'dynamic')"
            )
        if self.mode.needs_support:
            _check_quasi_static_support(self.mesh, self.schedule)
        _check_psi(self.options.psi, self.schedule)
        coulomb = [i.name for i in self.schedule.instruments if i.coulomb]
        if coulomb and isinstance(self.body.kinematics, Finite):
            raise ScenarioError(
                f"instrument(s) {coulomb}: Coulomb friction is implemented for small strain only; use "
                'kinematics = "small", or friction = "stick" | "frictionless"'
            )
        slanted = [i.name for i in self.schedule.instruments if i.needs_frames]
        if slanted and isinstance(self.body.kinematics, Finite):
            raise ScenarioError(
                f"instrument(s) {slanted}: frictionless contact on slanted faces (rotated nodal frames) is "
                'implemented for small strain only; use kinematics = "small", axis-aligned faces, or '
                'friction = "stick"'
            )

    @classmethod
    def build(
        cls,
        mesh: Mesh,
        constraints: Sequence[Constraint],
        end_time: float,
        *,
        body: Body = Body(),
        mode: AbstractMode = QuasiStatic(),
        rtol: float = 1e-6,
        atol: float | None = None,
        psi: float = 2000.0,
        max_steps: int = 16384,
        linear: str | LinearSolver = "auto",
        **schedule: Any,
    ) -> Scenario:
        """Assemble and segment a scenario.

        Args:
            mesh: the body.
            constraints: fixed and prescribed node sets (their windows define releases).
            end_time: simulation end (s).
            body: thickness, density, gravity, plane strain/stress.
            mode: :class:`rheojax.QuasiStatic` () or :class:`rheojax.Dynamic` (mass, damping).
            rtol: relative step-size tolerance (:class:`SolverOptions`).
            atol: absolute tolerance in units of the state's scale (default: rtol).
            psi: CSM angular frequency ψ (1/s).
            max_steps: per segment.
            linear: the linear-solver backend: "auto" | "banded" | "sparse" | "iterative" (or a
                :class:`rheojax.LinearSolver`).
            **schedule: for :meth:`Schedule.build`: ``switch`` (κ criterion), ``ts``
                (save times, or their number, evenly spaced on [0, end_time]),
                ``force_on`` (the constraint or instrument whose force is
                ``Result.force``; default: the first moving one), ``protocol`` (kept
                for reference), ``instruments`` (rigid instruments), ``contact_nodes``
                (default: the boundary), ``penetration_tol`` (m), ``max_events``.
        """
        unknown = set(schedule) - set(_SCHEDULE)
        if unknown:
            raise TypeError(f"Scenario.build got unexpected keyword(s) {sorted(unknown)}")
        options = SolverOptions(
            float(rtol), float(rtol if atol is None else atol), float(psi), int(max_steps), linear_from(linear)
        )
        check_mesh(mesh.n_nodes, mesh.dim)  # before the schedule's and the assembly's work
        sched = Schedule.build(mesh, constraints, end_time, **schedule)
        return cls(Discretisation.build(mesh, body, options.linear), sched, mode, options)

    def replace(self, **kw) -> Scenario:
        """This scenario with some inputs changed, rebuilding only what they touch:
        ``mode`` and the solver options (rtol -- atol follows it unless given --, atol,
        psi, max_steps) reuse everything; schedule inputs (ts, switch, constraints,
        instruments, end_time, ...) reuse the discretisation; ``mesh`` or ``body``
        rebuild all."""
        unknown = set(kw) - set(_OPTIONS) - set(_SCHEDULE) - set(_DISCRETISATION) - {"mode", "linear"}
        if unknown:
            raise TypeError(f"Scenario.replace got unexpected keyword(s) {sorted(unknown)}")
        if "rtol" in kw and "atol" not in kw:
            kw["atol"] = kw["rtol"]
        opts = {k: kw.pop(k) for k in (*_OPTIONS, "linear") if k in kw}
        options = dataclasses.replace(self.options, **opts) if opts else self.options
        mode = kw.pop("mode", self.mode)
        disc = self.discretisation
        if any(k in kw for k in _DISCRETISATION) or options.linear != self.options.linear:
            disc = Discretisation.build(kw.pop("mesh", self.mesh), kw.pop("body", self.body), options.linear)
        schedule = self.schedule.rebuild(disc.mesh, **kw) if (kw or disc is not self.discretisation) else self.schedule
        return Scenario(disc, schedule, mode, options)

    def pin_volumetric(self, poisson: float) -> Scenario:
        """With ``volumetric="auto"``: this scenario with the formulation that Poisson's
        ratio ``poisson`` selects written into its body (for work where ν will be
        traced, e.g. a fit of ν: "auto" cannot read a traced ν). Otherwise itself."""
        vol = self.body.volumetric
        if not isinstance(vol, AutoVolumetric):
            return self
        disc = self.discretisation.resolve(poisson)
        body = dataclasses.replace(self.body, volumetric=disc.body.volumetric if disc.averaged else ElementVolume())
        new = Discretisation(
            disc.mesh_ref,
            disc.asm,
            disc.layout,
            body,
            disc.elements,
            None,
            disc.averaged,
            disc.linear,
            disc.linear_reason,
        )
        return Scenario(new, self.schedule, self.mode, self.options)

    # -- shortcuts ------------------------------------------------------------------
    @property
    def mesh(self) -> Mesh:
        return self.discretisation.mesh

    @property
    def body(self) -> Body:
        return self.discretisation.body

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        return self.schedule.constraints

    @property
    def instruments(self) -> tuple[Instrument, ...]:
        return self.schedule.instruments

    @property
    def ts(self) -> np.ndarray:
        return self.schedule.ts

    @property
    def end_time(self) -> float:
        return self.schedule.end_time

    @property
    def protocol(self) -> Protocol | None:
        return self.schedule.protocol

    @property
    def force_on(self) -> str | None:
        return self.schedule.force_on

    @property
    def switch(self) -> Switch:
        return self.schedule.switch

    @property
    def switch_time(self) -> float | None:
        return self.schedule.switch_time

    @property
    def sv(self) -> float:
        """Velocity unit of the state: ψ·su (m/s)."""
        return self.options.psi * self.schedule.su

    def memory_estimate(self, averaged: bool | None = None) -> dict[str, int]:
        """Bytes one simulation of this scenario needs (:func:`rheojax._resources.estimate_bytes`),
        on the discretisation it runs on (``averaged``: the averaged-nodal-volume one;
        None: the default)."""
        return estimate_bytes(**self._sizes(averaged))

    def check_memory(self, averaged: bool | None = None) -> dict[str, int]:
        """:meth:`memory_estimate`, raising :class:`rheojax._resources.ResourceError` when
        it exceeds the available memory (:func:`rheojax._resources.check_memory`)."""
        sizes = self._sizes(averaged)
        return check_memory(estimate_bytes(**sizes), sizes["n_dof"], sizes["n_save"])

    def _sizes(self, averaged: bool | None) -> dict:
        """The arguments of :func:`rheojax._resources.estimate_bytes` for this scenario."""
        disc = self.discretisation if averaged is None else self.discretisation.select(averaged)
        lay = disc.layout
        n_el, per = self.mesh.elements.shape
        return dict(
            n_dof=disc.asm.n_dof,
            matrix_bytes=lay.matrix_bytes,
            n_save=len(self.ts),
            finite=isinstance(self.body.kinematics, Finite),
            fixed_bytes=lay.host_bytes,
            element_entries=n_el * (per * self.mesh.dim) ** 2,
        )

    def plate_trajectory(self) -> Trajectory:
        """The trajectory of the prescribed constraint whose force is ``Result.force``
        (the plate of the analytic model and of the estimation routes)."""
        names = [c.name for c in self.constraints]
        if self.force_on is None or self.force_on not in names:
            raise ScenarioError("this needs a scenario with a moving plate (a prescribed constraint)")
        traj = self.constraints[names.index(self.force_on)].trajectory
        if traj is None:
            raise ScenarioError(f"constraint {self.force_on!r} is fixed, not a moving plate")
        return traj

    def constraint(self, name: str) -> Constraint:
        for c in self.constraints:
            if c.name == name:
                return c
        raise KeyError(f"no constraint {name!r}; have {[c.name for c in self.constraints]}")


PSI_TIMES = 100.0  # ψ · (shortest phase) at least: a lag of the constraints of <= 1 %


def _check_psi(psi: float, schedule: Schedule) -> None:
    """The constraints follow their targets with a lag of ~1/ψ (CSM): it must be far
    shorter than the protocol's shortest phase (between two velocity kinks of the
    targets), or the prescribed motion is not what the body gets."""
    T = schedule.end_time
    moving = [c.trajectory for c in schedule.constraints if c.moving and c.trajectory is not None]
    moves_at = lambda t: any(np.any(tr.velocity_np(np.asarray(t)) != 0) for tr in moving)  # noqa: E731
    # the phases: between the velocity kinks of the targets, from the start if they move at
    # once, to the end if they still move there (a constant offset has no lag to speak of)
    marks = list(schedule.kinks) + [i for ins in schedule.instruments for i in np.asarray(ins.kinks)]
    marks += [0.0] if moves_at(0.0) else []
    marks += [T] if moves_at(np.nextafter(T, 0.0)) else []
    marks = np.unique(np.asarray(marks, float))
    marks = marks[(marks >= 0) & (marks <= T)]
    if len(marks) < 2:
        return
    tau = float(np.min(np.diff(marks)))
    if psi * tau < PSI_TIMES:
        raise ScenarioError(
            f"psi = {psi:g} /s is too small for this protocol: the constraints lag their targets by "
            f"~1/psi = {1 / psi:.3g} s, against its shortest phase of {tau:.3g} s, so the prescribed motion "
            f"would not be followed. Use psi >= {PSI_TIMES / tau:.3g} /s (default 2000)"
        )


def _check_quasi_static_support(mesh: Mesh, schedule: Schedule) -> None:
    """The free-free stiffness block must be nonsingular: in every segment the
    constraints must remove the rigid-body modes of the body (contacts come and go, so
    they do not count)."""
    csets = {seg.cset.key: seg.cset for seg in schedule.segments}
    for cs in csets.values():
        if not _removes_rigid_modes(mesh, cs):
            names = [schedule.constraints[j].name for j in cs.active] or ["(none)"]
            extra = " (contact with instruments does not count: it comes and goes)" if schedule.instruments else ""
            raise ScenarioError(
                "quasi-static mode needs the constraints to hold the body in place at all "
                f"times, but with only {names} active it can move rigidly (no static "
                f"equilibrium){extra}. Add a fixed support, or use mode = 'dynamic'"
            )


def _removes_rigid_modes(mesh: Mesh, cs: ConstraintSet) -> bool:
    d = mesh.dim
    x = mesh.nodes - mesh.nodes.mean(0)
    modes = []
    for k in range(d):
        m = np.zeros_like(x)
        m[:, k] = 1
        modes.append(m.ravel())
    pairs = [(0, 1)] if d == 2 else [(0, 1), (1, 2), (0, 2)]
    for i, j in pairs:
        m = np.zeros_like(x)
        m[:, i], m[:, j] = -x[:, j], x[:, i]
        modes.append(m.ravel())
    R = np.stack(modes, axis=1)[cs.cdofs]
    return bool(R.size > 0 and np.linalg.matrix_rank(R, tol=1e-10 * np.abs(R).max()) == R.shape[1])


def flat_compression(
    mesh: Mesh,
    protocol: Protocol,
    *,
    plate: AbstractFriction | str = "stick",
    bottom: str = "bottom",
    top: str = "top",
    switch: Switch | None = None,
    **kw,
) -> Scenario:
    """A flat sample on the ground pushed from its whole top surface.

    The bottom node set is fixed in every direction; the top node set follows the plate
    in y (``protocol.trajectory``) until ``protocol.release_time``, held sideways
    (``plate="stick"``, :class:`rheojax.Stick`) or free to slide (``plate="slip"``,
    :class:`rheojax.Frictionless`) while pushed. (A plate with Coulomb friction is an
    instrument: :func:`rheojax.rectangle_instrument` with ``friction=μ``.)
    """
    law = _plate_friction(plate)
    d = mesh.dim
    up = 1 if d == 2 else 2
    hold = tuple(a for a in range(d) if a != up) if law.keeps_contact_point else ()
    cons = [
        fixed("bottom", mesh.node_set(bottom), tuple(range(d))),
        prescribed(
            "plate", mesh.node_set(top), protocol.trajectory, axis=up, hold_axes=hold, end=protocol.release_time
        ),
    ]
    if switch is None:
        switch = Switch(AtTime()) if np.isfinite(protocol.release_time) else Switch(Never())
    return Scenario.build(mesh, cons, protocol.end_time, switch=switch, protocol=protocol, force_on="plate", **kw)


PLATES = {"stick": "stick", "slip": "frictionless"}
"""A prescribed plate's friction by its name in scenario files."""


def _plate_friction(plate: AbstractFriction | str) -> AbstractFriction:
    try:
        law = friction_from(PLATES.get(plate, plate) if isinstance(plate, str) else plate)
    except ValueError:
        raise ScenarioError(f"protocol.plate must be stick | slip, got {plate!r}") from None
    if isinstance(law, Coulomb):
        raise ScenarioError(
            "a prescribed plate sticks or slips; for Coulomb friction push with an instrument "
            "(rectangle_instrument(..., friction=mu), or [[instrument]] in a scenario file)"
        )
    return law
