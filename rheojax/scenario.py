"""Scenarios: everything about a simulation except the material parameters.

A :class:`Scenario` is the static half of ``simulate(material, scenario)``: the mesh,
its assembled matrices and band layout, the constraints, the time segments (the
constraint set and κ are constant on each), the body (thickness, density, gravity),
the mode and the solver options. Building one does all the mesh work (assembly,
reordering, scatter maps) once, in numpy; ``simulate`` then only touches parameters.

Segments. The simulation is cut at every time where the constraint set changes
(a release) or κ switches (time criterion). On each segment the vector field is affine
with constant coefficients; the step-size controller is told the protocol's velocity
kinks inside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import equinox as eqx
import numpy as np

from .assembly import Assembly, assemble
from .constraints import Constraint, ConstraintSet, constraint_set, fixed, prescribed
from .linalg import BandedLayout, banded_layout
from .mesh import Mesh
from .protocol import Protocol

__all__ = ["Body", "Switch", "Segment", "Scenario", "flat_compression", "ScenarioError", "Ref"]


class ScenarioError(ValueError):
    """A scenario is inconsistent or a scenario file has a bad key or value."""


@dataclass(frozen=True)
class Body:
    """Thickness (m, 2D), density (kg/m³), gravity (m/s², acting along -y; or a vector),
    and the 2D hypothesis (``"strain"`` or ``"stress"``)."""

    thickness: float = 1.0
    density: float = 1000.0
    gravity: float | tuple[float, ...] = 0.0
    plane: str = "strain"

    def __post_init__(self):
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


@dataclass(frozen=True)
class Switch:
    """When κ switches from +1 (force set) to -1 (deformation set).

    criterion: ``"time"`` (at ``time``), ``"none"`` (never: force set throughout) or
    ``"contact-loss"`` (when the named instrument lets go of the body; for a
    prescribed plate, at its release). ``after``: contact losses before this time do
    not switch -- in the dynamic mode an instrument that strikes a body can bounce off
    it for a moment (a real loss of contact, but not the release one means).
    """

    criterion: str = "time"
    time: float | None = None
    instrument: str | None = None
    after: float = 0.0

    def __post_init__(self):
        if self.criterion not in ("time", "none", "contact-loss"):
            raise ScenarioError(f"switch.criterion must be time | contact-loss | none, got {self.criterion!r}")
        if self.time is not None and not np.isfinite(self.time):
            raise ScenarioError(f"switch.time must be finite, got {self.time}")
        if not (np.isfinite(self.after) and self.after >= 0):
            raise ScenarioError(f"switch.after must be a finite time >= 0, got {self.after}")
        if self.after > 0 and self.criterion != "contact-loss":
            raise ScenarioError(f"switch.after applies to criterion 'contact-loss' only, not {self.criterion!r}")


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


def _lift_groups(cs: ConstraintSet, constraints, history: dict) -> tuple[np.ndarray, int]:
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


class Scenario(eqx.Module):
    """Static description of one simulation (see module docstring).

    Build with :func:`flat_compression`, :meth:`Scenario.build`, or from a TOML file
    with :func:`rheojax.io.load_scenario`.
    """

    mesh_ref: Ref = eqx.field(static=True)
    asm: Assembly
    layout: BandedLayout
    constraints: tuple[Constraint, ...]
    segments: tuple[Segment, ...]
    ts: np.ndarray
    body: Body = eqx.field(static=True)
    switch: Switch = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    mass: str = eqx.field(static=True)
    damping: float = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    psi: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    instrument: str | None = eqx.field(static=True)
    end_time: float = eqx.field(static=True)
    su: float = eqx.field(static=True)
    sv: float = eqx.field(static=True)
    protocol_ref: Ref = eqx.field(static=True)
    instruments: tuple = ()
    contact: "ContactSetup | None" = None

    @classmethod
    def build(
        cls,
        mesh: Mesh,
        constraints: Sequence[Constraint],
        end_time: float,
        *,
        body: Body = Body(),
        switch: Switch = Switch("none"),
        mode: str = "quasi-static",
        mass: str = "lumped",
        damping: float = 1e-4,
        rtol: float = 1e-6,
        atol: float | None = None,
        psi: float = 2000.0,
        max_steps: int = 16384,
        ts: Sequence[float] | int = 201,
        instrument: str | None = None,
        protocol: Protocol | None = None,
        instruments: Sequence = (),
        contact_nodes: np.ndarray | None = None,
        penetration_tol: float | None = None,
        max_events: int | None = None,
    ) -> Scenario:
        """Assemble and segment a scenario.

        Args:
            mesh: the body.
            constraints: fixed and prescribed node sets (their windows define releases).
            end_time: simulation end (s).
            body: thickness, density, gravity, plane strain/stress.
            switch: κ switching criterion.
            mode: ``"quasi-static"`` or ``"dynamic"``.
            mass: ``"lumped"`` or ``"consistent"`` (dynamic mode).
            damping: stiffness-proportional damping β_K (s) of the dynamic mode: an
                extra dashpot β_K·ΣE_i in parallel, which makes elastic waves die out
                (0 disables it).
            rtol, atol: step-size tolerances; the state is in units of the scenario's
                displacement scale ``su`` (and velocity scale ``sv``), so ``atol`` is
                relative to those (default: ``rtol``).
            psi: CSM angular frequency ψ (1/s).
            max_steps: per segment.
            ts: save times, or their number (evenly spaced on [0, end_time]).
            instrument: name of the constraint whose force is ``Result.force``
                (default: the first moving constraint).
            protocol: the protocol the constraints came from (kept for reference).
            instruments: rigid instruments (:mod:`rheojax.contact`); contact with them is
                event driven (see :mod:`rheojax.events`).
            contact_nodes: nodes that may touch instruments (default: the boundary).
            penetration_tol: contact activates at this penetration (m; default 1e-6 su).
            max_events: bound on contact events (segments) per simulation.
        """
        if mode not in ("quasi-static", "dynamic"):
            raise ScenarioError(f"solver.mode must be quasi-static | dynamic, got {mode!r}")
        if mass not in ("lumped", "consistent"):
            raise ScenarioError(f"mass must be lumped | consistent, got {mass!r}")
        for name, v in (("end_time", end_time), ("rtol", rtol), ("psi", psi)):
            if not (np.isfinite(v) and v > 0):
                raise ScenarioError(f"{name} must be a finite number > 0, got {v}")
        if atol is not None and not atol > 0:
            raise ScenarioError(f"atol must be > 0, got {atol}")
        if not damping >= 0:
            raise ScenarioError(f"damping must be >= 0, got {damping}")
        if int(max_steps) < 16:
            raise ScenarioError(f"max_steps must be >= 16, got {max_steps}")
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
        if instrument is None:
            instrument = moving[0] if moving else (inames[0] if inames else None)
        elif instrument not in names + inames:
            raise ScenarioError(f"instrument {instrument!r} is neither a constraint nor an instrument (have {names + inames})")
        for ins in instruments:
            if ins.dim != mesh.dim:
                raise ScenarioError(f"instrument {ins.name!r} is {ins.dim}D but the mesh is {mesh.dim}D")

        asm = assemble(mesh, body.thickness, body.density)
        layout = banded_layout(asm.rows, asm.cols, asm.n_dof, mesh.dim)

        T = float(end_time)
        t_switch = _switch_time(switch, constraints, instrument, T, inames)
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
        kinks_all = np.unique(np.concatenate([c.kinks() for c in constraints] + [i.kinks for i in instruments] + [np.zeros(0)]))
        ts_arr = np.unique(np.r_[ts_arr, cuts, kinks_all[(kinks_all > 0) & (kinks_all < T)]])

        segments, csets = [], {}
        for k, (t0, t1) in enumerate(zip(cuts[:-1], cuts[1:])):
            tm = 0.5 * (t0 + t1)
            active = tuple(j for j, c in enumerate(constraints) if c.start <= tm < c.end)
            if active not in csets:
                csets[active] = constraint_set(constraints, active, mesh.n_nodes, mesh.dim)
            cs = csets[active]
            kappa = -1.0 if (t_switch is not None and t_switch <= t0) else 1.0
            kinks = tuple(float(x) for x in kinks_all if t0 < x < t1 and (
                any(x in constraints[j].kinks() for j in active) or any(x in i.kinks for i in instruments)))
            last = k == len(cuts) - 2
            next_active = None if last else tuple(
                j for j, c in enumerate(constraints) if c.start <= 0.5 * (t1 + cuts[k + 2]) < c.end
            )
            upper = ts_arr <= t1 if (last or next_active != active) else ts_arr < t1
            seg_ts = ts_arr[(ts_arr >= t0) & upper]
            if k == 0:
                history = {int(d): (int(j), int(c)) for d, j, c in zip(cs.cdofs, cs.owner, cs.col)}
            else:
                now = {int(d): (int(j), int(c)) for d, j, c in zip(cs.cdofs, cs.owner, cs.col)}
                history = {d: v for d, v in history.items() if now.get(d) == v}
            groups, n_groups = _lift_groups(cs, constraints, history)
            segments.append(Segment(t0, t1, kappa, kinks, cs, seg_ts, groups, n_groups))
        if mode == "quasi-static":
            _check_quasi_static_support(mesh, csets.values(), constraints, bool(instruments))
        contact = None
        if instruments:
            from .events import contact_setup

            contact = contact_setup(mesh, constraints, instruments, segments, contact_nodes,
                                    penetration_tol, max_events, switch, instrument)

        su, sv = _scales(mesh, constraints, float(psi))
        return cls(
            mesh_ref=Ref(mesh),
            asm=asm,
            layout=layout,
            constraints=constraints,
            segments=tuple(segments),
            ts=np.concatenate([s.ts for s in segments]),
            body=body,
            switch=switch,
            mode=mode,
            mass=mass,
            damping=float(damping),
            rtol=float(rtol),
            atol=float(rtol if atol is None else atol),
            psi=float(psi),
            max_steps=int(max_steps),
            instrument=instrument,
            end_time=T,
            su=su,
            sv=sv,
            protocol_ref=Ref(protocol),
            instruments=instruments,
            contact=contact,
        )

    @property
    def protocol(self) -> Protocol | None:
        return self.protocol_ref.obj

    @property
    def mesh(self) -> Mesh:
        return self.mesh_ref.obj

    @property
    def switch_time(self) -> float | None:
        return _switch_time(self.switch, self.constraints, self.instrument, self.end_time,
                            [i.name for i in self.instruments])

    def constraint(self, name: str) -> Constraint:
        for c in self.constraints:
            if c.name == name:
                return c
        raise KeyError(f"no constraint {name!r}; have {[c.name for c in self.constraints]}")

    def replace(self, **kw) -> Scenario:
        """Rebuild with some options changed (mode, rtol, ts, switch, ...)."""
        args = dict(
            body=self.body, switch=self.switch, mode=self.mode, mass=self.mass,
            damping=self.damping, rtol=self.rtol, atol=self.atol, psi=self.psi,
            max_steps=self.max_steps, ts=self.ts, instrument=self.instrument, protocol=self.protocol,
            instruments=self.instruments,
        )
        mesh = kw.pop("mesh", self.mesh)
        constraints = kw.pop("constraints", self.constraints)
        end_time = kw.pop("end_time", self.end_time)
        if "rtol" in kw and "atol" not in kw:
            args["atol"] = None
        args.update(kw)
        return Scenario.build(mesh, constraints, end_time, **args)


def _switch_time(switch: Switch, constraints, instrument, T, instrument_names=()) -> float | None:
    """Static switch time (None: never, or decided by a contact-loss event)."""
    if switch.criterion == "none":
        return None
    if switch.criterion == "contact-loss" and (switch.instrument or instrument) in instrument_names:
        return None  # an event during the run
    if switch.criterion == "time":
        if switch.time is not None:
            return float(switch.time)
        ends = [c.end for c in constraints if c.moving and np.isfinite(c.end)]
        if not ends:
            raise ScenarioError("switch.criterion = 'time' needs switch.time (there is no release to default to)")
        return float(min(ends))
    name = switch.instrument or instrument
    try:
        con = next(c for c in constraints if c.name == name)
    except StopIteration:
        raise ScenarioError(f"switch.instrument {name!r} is not a constraint") from None
    if not np.isfinite(con.end):
        raise ScenarioError(
            f"contact-loss switching on prescribed constraint {name!r} needs a release (its end time)"
        )
    return float(con.end)


def _scales(mesh: Mesh, constraints, psi: float) -> tuple[float, float]:
    """State units: displacements in su (the largest prescribed displacement, or 1e-3 of
    the body's size), velocities in sv = ψ su, so that a velocity error of atol·sv
    moves the body by about atol·su over the CSM time 1/ψ."""
    amp = 0.0
    for c in constraints:
        if c.trajectory is not None:
            amp = max(amp, float(np.max(np.abs(c.trajectory.values))))
    su = max(amp, 1e-3 * mesh.size)
    return su, psi * su


def _check_quasi_static_support(mesh: Mesh, csets, constraints, with_contact: bool = False) -> None:
    """The free-free stiffness block must be nonsingular: in every segment the
    constraints must remove the rigid-body modes of the body (contacts come and go, so
    they do not count)."""
    for cs in csets:
        if not _removes_rigid_modes(mesh, cs):
            names = [constraints[j].name for j in cs.active] or ["(none)"]
            extra = " (contact with instruments does not count: it comes and goes)" if with_contact else ""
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
    return R.size > 0 and np.linalg.matrix_rank(R, tol=1e-10 * np.abs(R).max()) == R.shape[1]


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
        prescribed("plate", mesh.node_set(top), protocol.trajectory, axis=up, hold_axes=hold, end=protocol.release_time),
    ]
    if switch is None:
        switch = Switch("time") if np.isfinite(protocol.release_time) else Switch("none")
    return Scenario.build(mesh, cons, protocol.end_time, switch=switch, protocol=protocol, instrument="plate", **kw)
