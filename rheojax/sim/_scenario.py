"""Scenarios: everything about a simulation except the material parameters.

A :class:`Scenario` is the static half of ``simulate(material, scenario)``, in four
parts, the way ``diffrax.diffeqsolve`` takes its solver, controller and saveat apart:

- :class:`Discretisation`: the mesh, its assembled matrices and band layout, the body
  (thickness, density, gravity, plane hypothesis) -- all the mesh work, done once in
  numpy;
- :class:`Schedule`: the constraints and instruments, the time segments (the
  constraint set and κ are constant on each), the save times, the κ switch;
- the mode (:class:`rheojax.modes.QuasiStatic`, :class:`rheojax.modes.Dynamic`);
- :class:`SolverOptions`: tolerances, the CSM frequency ψ, the step limit.

:meth:`Scenario.replace` rebuilds only the part a change touches: a new tolerance or
mode reuses the discretisation and the schedule; new save times or a new switch reuse
the discretisation.

Segments. The simulation is cut at every time where the constraint set changes
(a release) or κ switches (time criterion). On each segment the vector field is affine
with constant coefficients; the step-size controller is told the protocol's velocity
kinks inside it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .._resources import check_memory, check_mesh, estimate_bytes
from ..fe._assembly import Assembly, assemble
from ..fe._hyperelastic import Elements, elements
from ..fe._kinematics import AbstractKinematics, Finite, Small, kinematics_from_name
from ..fe._linalg import BandedLayout, banded_layout
from ..fe._volumetric import AbstractVolumetric, AutoVolumetric, ElementVolume, NodalVolume, volumetric_from_name
from ..mesh._mesh import Mesh
from ._constraints import Constraint, ConstraintSet, StaticTargets, constraint_set, fixed, prescribed
from ._contact import ContactSetup, Instrument, contact_setup
from ._modes import AbstractMode, ConstraintView, QuasiStatic
from ._protocol import Protocol, Trajectory, displacement_scale

__all__ = [
    "Body",
    "Switch",
    "Segment",
    "Discretisation",
    "Schedule",
    "SolverOptions",
    "Scenario",
    "flat_compression",
    "ScenarioError",
    "Ref",
]


class ScenarioError(ValueError):
    """A scenario is inconsistent or a scenario file has a bad key or value."""


@dataclass(frozen=True)
class Body:
    """Thickness (m, 2D), density (kg/m³), gravity (m/s², acting along -y; or a vector),
    the 2D hypothesis (``"strain"`` or ``"stress"``), the kinematics
    (:class:`rheojax.kinematics.Small`, the default, or :class:`rheojax.kinematics.Finite`;
    the strings ``"small"`` and ``"finite"`` are accepted) and the volumetric formulation
    (:mod:`rheojax.volumetric`: ``"element"``, ``"nodal"`` — locking-free — or
    ``"auto"``, the default: nodal for ν ≥ 0.45)."""

    thickness: float = 1.0
    density: float = 1000.0
    gravity: float | tuple[float, ...] = 0.0
    plane: str = "strain"
    kinematics: AbstractKinematics | str = Small()
    volumetric: AbstractVolumetric | str = AutoVolumetric()

    def __post_init__(self):
        try:
            object.__setattr__(self, "kinematics", kinematics_from_name(self.kinematics))
            object.__setattr__(self, "volumetric", volumetric_from_name(self.volumetric))
        except ValueError as e:
            raise ScenarioError(f"body.{e}") from None
        if isinstance(self.kinematics, Finite) and self.plane == "stress":
            raise ScenarioError(
                "finite kinematics is plane strain (F33 = 1) or 3D; plane stress at finite strain "
                "needs an out-of-plane stretch per element and is not offered"
            )
        if not self.thickness > 0:
            raise ScenarioError(f"body.thickness must be > 0, got {self.thickness}")
        if not self.density > 0:
            raise ScenarioError(f"body.density must be > 0, got {self.density}")
        if self.plane not in ("strain", "stress"):
            raise ScenarioError(f"body.plane must be 'strain' or 'stress', got {self.plane!r}")

    def gravity_vector(self, dim: int) -> np.ndarray:
        g = np.asarray(self.gravity, dtype=float)
        if g.ndim == 0:
            out = np.zeros(dim)
            out[1 if dim == 2 else 2] = -float(g)
            return out
        if g.shape != (dim,):
            raise ScenarioError(f"body.gravity must be a scalar or a {dim}-vector, got {self.gravity}")
        return g


CRITERIA = ("time", "contact-loss", "separation-onset", "none")
CONTACT_CRITERIA = ("contact-loss", "separation-onset")


@dataclass(frozen=True)
class Switch:
    """When κ switches from +1 (force set) to -1 (deformation set).

    criterion: ``"time"`` (at ``time``), ``"none"`` (never: force set throughout),
    ``"contact-loss"`` (when the named instrument lets go of the body: the last node in
    contact with it separates; for a prescribed plate, at its release) or
    ``"separation-onset"`` (when the body starts to separate from it: the first node in
    contact with it lets go, after contact was established; for a prescribed plate, at
    its release). ``after``: separations before this time do not switch -- in the
    dynamic mode an instrument that strikes a body can bounce off it for a moment (a
    real loss of contact, but not the release one means).
    """

    criterion: str = "time"
    time: float | None = None
    instrument: str | None = None
    after: float = 0.0

    def __post_init__(self):
        if self.criterion not in CRITERIA:
            raise ScenarioError(f"switch.criterion must be {' | '.join(CRITERIA)}, got {self.criterion!r}")
        if self.time is not None and not (np.isfinite(self.time) and self.time >= 0):
            raise ScenarioError(f"switch.time must be a finite time >= 0 s, got {self.time}")
        if not (np.isfinite(self.after) and self.after >= 0):
            raise ScenarioError(f"switch.after must be a finite time >= 0, got {self.after}")
        if self.after > 0 and self.criterion not in CONTACT_CRITERIA:
            raise ScenarioError(
                f"switch.after applies to criteria 'contact-loss' and 'separation-onset' only, not {self.criterion!r}"
            )

    @property
    def on_contact(self) -> bool:
        """Whether a contact event (not a time) switches κ."""
        return self.criterion in CONTACT_CRITERIA


class Segment(eqx.Module):
    t0: float = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    kappa: float = eqx.field(static=True)
    kinks: tuple[float, ...] = eqx.field(static=True)
    cset: ConstraintSet
    ts: np.ndarray  # save times in this segment
    groups: np.ndarray  # lifting group of each constrained dof (-1: provably zero)
    n_groups: int = eqx.field(static=True)

    @property
    def lift_key(self):
        return (self.cset.key, tuple(int(g) for g in self.groups))

    def view(self, constraints: tuple[Constraint, ...]) -> ConstraintView:
        """The segment's constraints as the vector fields see them (:mod:`rheojax.modes`)."""
        cs = self.cset
        member = self.groups >= 0
        rep = np.array([int(np.flatnonzero(self.groups == k)[0]) for k in range(self.n_groups)], dtype=np.int64)
        return ConstraintView(
            free=jnp.asarray(cs.free),
            cdofs=cs.cdofs,
            cactive=jnp.ones(cs.n_c),
            owner=jnp.asarray(cs.owner),
            n_owner=len(constraints),
            targets=StaticTargets(constraints, cs),
            lift_dofs=cs.cdofs[member],
            lift_cols=self.groups[member],
            n_lift=self.n_groups,
            rep=rep,
            lift_key=self.lift_key,
        )


def _lift_groups(cs: ConstraintSet, history: dict) -> tuple[np.ndarray, int]:
    """Group constrained dofs whose state is provably identical.

    A dof held by the same (constraint, component) in every segment since t = 0
    starts at zero and follows the same target ODE as the others of its group, so the
    group shares one state and one column of the lifting H; with a zero target (a
    fixed support, a sticking plate's tangential hold) that state is exactly zero and
    needs no column at all. Any other constrained dof gets a column of its own.
    """
    groups = -np.ones(cs.n_c, dtype=np.int64)
    keys: dict = {}
    for i, (dof, j, col) in enumerate(zip(cs.cdofs, cs.owner, cs.col)):
        key = (int(j), int(col))
        uniform = history.get(int(dof)) == key
        if uniform and col == 0:
            continue
        gkey = key if uniform else ("dof", int(dof))
        groups[i] = keys.setdefault(gkey, len(keys))
    return groups, len(keys)


class Ref:
    """Holds a Python object as a static pytree field, hashed and compared by identity
    (so a mesh rides along through jit/vmap without being traced or broadcast)."""

    __slots__ = ("obj",)

    def __init__(self, obj):
        self.obj = obj

    def __hash__(self):
        return id(self.obj)

    def __eq__(self, other):
        return isinstance(other, Ref) and other.obj is self.obj


class _Deferred:
    """A value built the first time it is asked for."""

    def __init__(self, build):
        self._build = build
        self._value = None

    def get(self):
        if self._value is None:
            self._value = self._build()
        return self._value


class Discretisation(eqx.Module):
    """The mesh work of a scenario: assembly and band layout of the body's mesh.

    Attributes:
        asm: Jλ, Jμ and mass matrices on one sparse pattern (:mod:`rheojax.assembly`).
        layout: block-banded layout of that pattern (:mod:`rheojax.linalg`).
        body: thickness, density, gravity, plane hypothesis, kinematics.
        elements: per-element data of the finite-strain laws and the strain
            diagnostics (:mod:`rheojax.hyperelastic`).
        nodal: with ``body.volumetric`` "auto", the same discretisation with the
            averaged nodal volume (chosen by :meth:`resolve` from ν; built the first
            time a material asks for it), else None.
        averaged: whether asm, layout and elements are those of the averaged nodal
            volume (static).
    """

    mesh_ref: Ref = eqx.field(static=True)
    asm: Assembly
    layout: BandedLayout
    body: Body = eqx.field(static=True)
    elements: Elements | None = None
    nodal_ref: Ref | None = eqx.field(static=True, default=None)  # Ref(_Deferred) of the variant
    averaged: bool = eqx.field(static=True, default=False)

    @property
    def nodal(self) -> Discretisation | None:
        return None if self.nodal_ref is None else self.nodal_ref.obj.get()

    @classmethod
    def build(cls, mesh: Mesh, body: Body = Body()) -> Discretisation:
        vol = body.volumetric
        averaged = isinstance(vol, NodalVolume)
        check_mesh(mesh.n_nodes, mesh.dim)
        asm = assemble(mesh, body.thickness, body.density, nodal_volume=averaged)
        layout = banded_layout(asm.rows, asm.cols, asm.n_dof, mesh.dim)
        finite = isinstance(body.kinematics, Finite)
        el = elements(mesh, body.thickness, asm, layout, averaged=averaged and finite)
        nodal = None
        if isinstance(vol, AutoVolumetric):  # both variants: ν picks one at simulate time
            alt = dataclasses.replace(body, volumetric=NodalVolume())
            nodal = Ref(_Deferred(lambda: cls.build(mesh, alt)))
        return cls(Ref(mesh), asm, layout, body, el, nodal, averaged)

    def resolve(self, poisson: Float[ArrayLike, "*batch"]) -> Discretisation:
        """The discretisation a material with Poisson's ratio ``poisson`` runs on: this
        one, or with ``"auto"`` the averaged nodal volume where ν ≥ the threshold
        (:class:`rheojax.volumetric.AutoVolumetric`; a traced ν takes this one)."""
        vol = self.body.volumetric
        if self.nodal is not None and isinstance(vol, AutoVolumetric):
            return self.select(isinstance(vol.resolve(poisson), NodalVolume))
        return self

    def select(self, averaged: bool) -> Discretisation:
        """This discretisation (``averaged`` as its own) or its averaged alternative."""
        if averaged == self.averaged:
            return self
        if averaged and self.nodal is not None:
            return self.nodal
        raise ValueError(f"this discretisation has no {'averaged' if averaged else 'element'} variant")

    @property
    def mesh(self) -> Mesh:
        return self.mesh_ref.obj

    @property
    def gravity(self) -> np.ndarray:
        return self.body.gravity_vector(self.asm.dim)

    def body_force(self) -> np.ndarray:
        """Weight of the lumped nodal masses, per dof (N)."""
        return self.asm.mass_lumped * np.tile(self.gravity, self.asm.n_dof // self.asm.dim)


class Schedule(eqx.Module):
    """What happens when: constraints, instruments, segments, save times, κ switch.

    Attributes:
        constraints: boundary constraints (fixed and prescribed node sets).
        instruments: rigid instruments (:mod:`rheojax.contact`); contact with them is
            event driven (:mod:`rheojax.events`).
        segments: time segments on which the constraint set and κ are constant.
        ts: save times (a release time appears in two segments: left and right limit).
        end_time: simulation end (s).
        switch: the κ switching criterion.
        force_on: name of the constraint or instrument whose force is ``Result.force``.
        contact: the contact problem (None without instruments).
        su: displacement unit of the state (m): the largest prescribed displacement,
            or 1e-3 of the body's size.
    """

    constraints: tuple[Constraint, ...]
    instruments: tuple[Instrument, ...]
    segments: tuple[Segment, ...]
    ts: np.ndarray
    end_time: float = eqx.field(static=True)
    switch: Switch = eqx.field(static=True)
    force_on: str | None = eqx.field(static=True)
    contact: ContactSetup | None
    su: float = eqx.field(static=True)
    protocol_ref: Ref = eqx.field(static=True)
    contact_nodes: np.ndarray | None = None
    penetration_tol: float | None = eqx.field(static=True, default=None)
    max_events: int | None = eqx.field(static=True, default=None)

    @classmethod
    def build(
        cls,
        mesh: Mesh,
        constraints: Sequence[Constraint],
        end_time: float,
        *,
        switch: Switch = Switch("none"),
        ts: Float[ArrayLike, " T"] | Sequence[float] | int = 201,
        force_on: str | None = None,
        protocol: Protocol | None = None,
        instruments: Sequence[Instrument] = (),
        contact_nodes: np.ndarray | None = None,
        penetration_tol: float | None = None,
        max_events: int | None = None,
    ) -> Schedule:
        """Check the constraints and instruments against the mesh, cut the time axis
        into segments and set up the contact problem (see :meth:`Scenario.build`)."""
        if not (np.isfinite(end_time) and end_time > 0):
            raise ScenarioError(f"end_time must be a finite number > 0, got {end_time}")
        try:
            constraints = tuple(c.for_dim(mesh.dim) for c in constraints)
        except ValueError as e:
            raise ScenarioError(str(e)) from None
        instruments = tuple(instruments)
        names = [c.name for c in constraints]
        inames = [i.name for i in instruments]
        if len(set(names + inames)) != len(names) + len(inames):
            raise ScenarioError(f"constraint and instrument names must be unique, got {names + inames}")
        moving = [c.name for c in constraints if c.moving] + [i.name for i in instruments if i.moving]
        if force_on is None:
            force_on = moving[0] if moving else (inames[0] if inames else None)
        elif force_on not in names + inames:
            raise ScenarioError(
                f"instrument {force_on!r} is neither a constraint nor an instrument (have {names + inames})"
            )
        for ins in instruments:
            if ins.dim != mesh.dim:
                raise ScenarioError(f"instrument {ins.name!r} is {ins.dim}D but the mesh is {mesh.dim}D")

        T = float(end_time)
        t_switch = _switch_time(switch, constraints, force_on, inames)
        if t_switch is not None and not 0.0 <= t_switch <= T:
            raise ScenarioError(f"switch.time = {t_switch:g} s lies outside the run [0, end_time = {T:g} s]")
        cuts = {0.0, T}
        for c in constraints:
            for t in (c.start, c.end):
                if 0 < t < T:
                    cuts.add(float(t))
        if t_switch is not None and 0 < t_switch < T:
            cuts.add(t_switch)
        cuts = sorted(cuts)

        if isinstance(ts, (int, np.integer)):
            if ts < 2:
                raise ScenarioError(f"need at least 2 save times, got {ts}")
            ts_arr = np.linspace(0.0, T, int(ts))
        else:
            ts_arr = np.asarray(ts, dtype=float)
            if ts_arr.ndim != 1 or len(ts_arr) < 1:
                raise ScenarioError("ts must be a 1D sequence of save times")
            if ts_arr.min() < 0 or ts_arr.max() > T:
                raise ScenarioError(f"save times must lie in [0, end_time={T}]")
        kinks_all = np.unique(
            np.concatenate([c.kinks() for c in constraints] + [i.kinks for i in instruments] + [np.zeros(0)])
        )
        ts_arr = np.unique(np.r_[ts_arr, cuts, kinks_all[(kinks_all > 0) & (kinks_all < T)]])

        segments, csets = [], {}
        for k, (t0, t1) in enumerate(zip(cuts[:-1], cuts[1:])):
            tm = 0.5 * (t0 + t1)
            active = tuple(j for j, c in enumerate(constraints) if c.start <= tm < c.end)
            if active not in csets:
                csets[active] = constraint_set(constraints, active, mesh.n_nodes, mesh.dim)
            cs = csets[active]
            kappa = -1.0 if (t_switch is not None and t_switch <= t0) else 1.0
            kinks = tuple(
                float(x)
                for x in kinks_all
                if t0 < x < t1
                and (any(x in constraints[j].kinks() for j in active) or any(x in i.kinks for i in instruments))
            )
            last = k == len(cuts) - 2
            next_active = (
                None
                if last
                else tuple(j for j, c in enumerate(constraints) if c.start <= 0.5 * (t1 + cuts[k + 2]) < c.end)
            )
            upper = ts_arr <= t1 if (last or next_active != active) else ts_arr < t1
            seg_ts = ts_arr[(ts_arr >= t0) & upper]
            if k == 0:
                history = {int(d): (int(j), int(c)) for d, j, c in zip(cs.cdofs, cs.owner, cs.col)}
            else:
                now = {int(d): (int(j), int(c)) for d, j, c in zip(cs.cdofs, cs.owner, cs.col)}
                history = {d: v for d, v in history.items() if now.get(d) == v}
            groups, n_groups = _lift_groups(cs, history)
            segments.append(Segment(t0, t1, kappa, kinks, cs, seg_ts, groups, n_groups))
        contact = None
        if instruments:
            loss_name = switch.instrument or force_on
            loss = inames.index(loss_name) if switch.on_contact and loss_name in inames else -1
            # contact segments also end at the kinks of the forcing, so that the values
            # that jump there (quasi-static velocities, slip velocities) are taken up
            # where the next segment starts, not located as events: an event at a jump
            # has no derivative, and the root's implicit one is spurious
            cuts_c = np.array([segments[0].t0] + [s.t1 for s in segments])
            bounds_c = np.unique(np.r_[cuts_c, kinks_all[(kinks_all > 0) & (kinks_all < T)]])
            mids = 0.5 * (bounds_c[:-1] + bounds_c[1:])
            kappa_c = np.array([segments[int(np.searchsorted(cuts_c, m) - 1)].kappa for m in mids])
            contact = contact_setup(
                mesh,
                constraints,
                instruments,
                bounds_c,
                kappa_c,
                contact_nodes=contact_nodes,
                penetration_tol=penetration_tol,
                max_events=max_events,
                loss_instrument=loss,
                loss_after=switch.after,
                loss_onset=switch.criterion == "separation-onset",
            )
        su = displacement_scale(mesh.size, [c.trajectory for c in constraints])
        return cls(
            constraints=constraints,
            instruments=instruments,
            segments=tuple(segments),
            ts=np.concatenate([s.ts for s in segments]),
            end_time=T,
            switch=switch,
            force_on=force_on,
            contact=contact,
            su=su,
            protocol_ref=Ref(protocol),
            contact_nodes=contact_nodes,
            penetration_tol=penetration_tol,
            max_events=max_events,
        )

    @property
    def protocol(self) -> Protocol | None:
        return self.protocol_ref.obj

    @property
    def switch_time(self) -> float | None:
        """The static switch time (None: never, or at a contact-loss event)."""
        return _switch_time(self.switch, self.constraints, self.force_on, [i.name for i in self.instruments])

    @property
    def kinks(self) -> np.ndarray:
        """Every velocity kink of the forcing inside a segment, sorted."""
        return np.unique(np.concatenate([np.asarray(seg.kinks) for seg in self.segments] + [np.zeros(0)]))

    def rebuild(self, mesh: Mesh, **kw) -> Schedule:
        """This schedule with some of its inputs changed."""
        args: dict[str, Any] = dict(
            switch=self.switch,
            ts=self.ts,
            force_on=self.force_on,
            protocol=self.protocol,
            instruments=self.instruments,
            contact_nodes=self.contact_nodes,
            penetration_tol=self.penetration_tol,
            max_events=self.max_events,
        )
        constraints = kw.pop("constraints", self.constraints)
        end_time = kw.pop("end_time", self.end_time)
        args.update(kw)
        return Schedule.build(mesh, constraints, end_time, **args)


class SolverOptions(eqx.Module):
    """Step-size tolerances, CSM frequency and step limit.

    Attributes:
        rtol, atol: step-size tolerances; the state is in units of the schedule's
            displacement scale ``su`` (and velocity scale ψ·su), so ``atol`` is
            relative to those.
        psi: CSM angular frequency ψ (1/s).
        max_steps: per segment.
    """

    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-6)
    psi: float = eqx.field(static=True, default=2000.0)
    max_steps: int = eqx.field(static=True, default=16384)

    def __check_init__(self):
        for name in ("rtol", "atol", "psi"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ScenarioError(f"{name} must be a finite number > 0, got {v}")
        if int(self.max_steps) < 16:
            raise ScenarioError(f"max_steps must be >= 16, got {self.max_steps}")


_OPTIONS = ("rtol", "atol", "psi", "max_steps")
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
        options = SolverOptions(float(rtol), float(rtol if atol is None else atol), float(psi), int(max_steps))
        check_mesh(mesh.n_nodes, mesh.dim)  # before the schedule's and the assembly's work
        sched = Schedule.build(mesh, constraints, end_time, **schedule)
        return cls(Discretisation.build(mesh, body), sched, mode, options)

    def replace(self, **kw) -> Scenario:
        """This scenario with some inputs changed, rebuilding only what they touch:
        ``mode`` and the solver options (rtol -- atol follows it unless given --, atol,
        psi, max_steps) reuse everything; schedule inputs (ts, switch, constraints,
        instruments, end_time, ...) reuse the discretisation; ``mesh`` or ``body``
        rebuild all."""
        unknown = set(kw) - set(_OPTIONS) - set(_SCHEDULE) - set(_DISCRETISATION) - {"mode"}
        if unknown:
            raise TypeError(f"Scenario.replace got unexpected keyword(s) {sorted(unknown)}")
        if "rtol" in kw and "atol" not in kw:
            kw["atol"] = kw["rtol"]
        opts = {k: kw.pop(k) for k in _OPTIONS if k in kw}
        options = dataclasses.replace(self.options, **opts) if opts else self.options
        mode = kw.pop("mode", self.mode)
        disc = self.discretisation
        if any(k in kw for k in _DISCRETISATION):
            disc = Discretisation.build(kw.pop("mesh", self.mesh), kw.pop("body", self.body))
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
        new = Discretisation(disc.mesh_ref, disc.asm, disc.layout, body, disc.elements, None, disc.averaged)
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
        """Bytes one simulation of this scenario needs (:func:`rheojax.resources.estimate_bytes`),
        on the discretisation it runs on (``averaged``: the averaged-nodal-volume one;
        None: the default)."""
        return estimate_bytes(*self._sizes(averaged), finite=isinstance(self.body.kinematics, Finite))

    def check_memory(self, averaged: bool | None = None) -> dict[str, int]:
        """:meth:`memory_estimate`, raising :class:`rheojax.resources.ResourceError` when
        it exceeds the available memory (:func:`rheojax.resources.check_memory`)."""
        return check_memory(*self._sizes(averaged), finite=isinstance(self.body.kinematics, Finite))

    def _sizes(self, averaged: bool | None) -> tuple[int, int, int, int]:
        disc = self.discretisation if averaged is None else self.discretisation.select(averaged)
        return disc.asm.n_dof, disc.layout.nb, disc.layout.b, len(self.ts)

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


def _switch_time(switch: Switch, constraints, force_on, instrument_names=()) -> float | None:
    """Static switch time (None: never, or decided by a contact-loss event)."""
    if switch.criterion == "none":
        return None
    if switch.on_contact and (switch.instrument or force_on) in instrument_names:
        return None  # an event during the run
    if switch.criterion == "time":
        if switch.time is not None:
            return float(switch.time)
        ends = [c.end for c in constraints if c.moving and np.isfinite(c.end)]
        if not ends:
            raise ScenarioError("switch.criterion = 'time' needs switch.time (there is no release to default to)")
        return float(min(ends))
    name = switch.instrument or force_on
    try:
        con = next(c for c in constraints if c.name == name)
    except StopIteration:
        have = [c.name for c in constraints] + list(instrument_names)
        raise ScenarioError(
            f"switch.instrument {name!r} is neither a constraint nor an instrument (have {have})"
        ) from None
    if not np.isfinite(con.end):
        raise ScenarioError(
            f"{switch.criterion} switching on prescribed constraint {name!r} needs a release (its end time)"
        )
    return float(con.end)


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
    plate: str = "stick",
    bottom: str = "bottom",
    top: str = "top",
    switch: Switch | None = None,
    **kw,
) -> Scenario:
    """A flat sample on the ground pushed from its whole top surface.

    The bottom node set is fixed in every direction; the top node set follows the plate
    in y (``protocol.trajectory``) until ``protocol.release_time`` and is held in x
    (``plate="stick"``) or free to slide (``plate="slip"``) while pushed.
    """
    if plate not in ("stick", "slip"):
        raise ScenarioError(f"protocol.plate must be stick | slip, got {plate!r}")
    d = mesh.dim
    up = 1 if d == 2 else 2
    hold = tuple(a for a in range(d) if a != up) if plate == "stick" else ()
    cons = [
        fixed("bottom", mesh.node_set(bottom), tuple(range(d))),
        prescribed(
            "plate", mesh.node_set(top), protocol.trajectory, axis=up, hold_axes=hold, end=protocol.release_time
        ),
    ]
    if switch is None:
        switch = Switch("time") if np.isfinite(protocol.release_time) else Switch("none")
    return Scenario.build(mesh, cons, protocol.end_time, switch=switch, protocol=protocol, force_on="plate", **kw)
