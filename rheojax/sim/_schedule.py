"""What happens when: constraints, instruments, the time segments, the save times and the
κ switch of a scenario.

Segments. The simulation is cut at every time where the constraint set changes (a
release) or κ switches (time criterion). On each segment the vector field is affine with
constant coefficients; the step-size controller is told the protocol's velocity kinks
inside it. With instruments, the contact problem (:mod:`rheojax.sim._contact`) cuts its
segments at the kinks of the forcing as well, and at contact events.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from ..mesh._mesh import Mesh
from ._constraints import Constraint, ConstraintSet, StaticTargets, constraint_set
from ._contact import ContactSetup, contact_setup
from ._errors import ScenarioError
from ._instruments import Instrument
from ._modes import ConstraintView
from ._protocol import Protocol, displacement_scale
from ._static import Ref
from ._switch import Never, Switch

__all__ = ["Segment", "Schedule"]


class Segment(eqx.Module):
    """A time interval on which the constraint set and κ are constant.

    Attributes:
        t0, t1: its bounds (s).
        kappa: κ on it.
        kinks: the velocity kinks of the forcing inside it.
        cset: the active constraints.
        ts: the save times in it.
        groups: the lifting group of each constrained dof (-1: provably zero);
            n_groups: how many (see :func:`_lift_groups`).
    """

    t0: float = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    kappa: float = eqx.field(static=True)
    kinks: tuple[float, ...] = eqx.field(static=True)
    cset: ConstraintSet
    ts: np.ndarray
    groups: np.ndarray
    n_groups: int = eqx.field(static=True)

    @property
    def lift_key(self):
        return (self.cset.key, tuple(int(g) for g in self.groups))

    def view(self, constraints: tuple[Constraint, ...]) -> ConstraintView:
        """The segment's constraints as the vector fields see them (:mod:`rheojax.sim._modes`)."""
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
            kinks=tuple(float(k) for k in self.kinks),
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


class Schedule(eqx.Module):
    """What happens when: constraints, instruments, segments, save times, κ switch.

    Attributes:
        constraints: boundary constraints (fixed and prescribed node sets).
        instruments: rigid instruments (:mod:`rheojax.sim._instruments`); contact with
            them is event driven (:mod:`rheojax.sim._events`).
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
        switch: Switch = Switch(Never()),
        ts: Float[ArrayLike, " T"] | Sequence[float] | int = 201,
        force_on: str | None = None,
        protocol: Protocol | None = None,
        instruments: Sequence[Instrument] = (),
        contact_nodes: np.ndarray | None = None,
        penetration_tol: float | None = None,
        max_events: int | None = None,
    ) -> Schedule:
        """Check the constraints and instruments against the mesh, cut the time axis
        into segments and set up the contact problem (see :meth:`rheojax.Scenario.build`)."""
        if not (np.isfinite(end_time) and end_time > 0):
            raise ScenarioError(f"end_time must be a finite number > 0, got {end_time}")
        T = float(end_time)
        constraints, instruments, force_on = _checked_parts(mesh, constraints, instruments, force_on)
        inames = [i.name for i in instruments]
        t_switch = switch.static_time(constraints, force_on, inames)
        if t_switch is not None and not 0.0 <= t_switch <= T:
            raise ScenarioError(f"switch.time = {t_switch:g} s lies outside the run [0, end_time = {T:g} s]")
        cuts = _cuts(constraints, t_switch, T)
        kinks = np.unique(
            np.concatenate([c.kinks() for c in constraints] + [i.kinks for i in instruments] + [np.zeros(0)])
        )
        inner_kinks = kinks[(kinks > 0) & (kinks < T)]
        ts_all = np.unique(np.r_[_save_times(ts, T), cuts, inner_kinks])
        segments = _segments(mesh, constraints, instruments, cuts, t_switch, kinks, ts_all)
        contact = None
        if instruments:
            loss_name = switch.instrument or force_on
            contact = contact_setup(
                mesh,
                constraints,
                instruments,
                *_contact_bounds(segments, inner_kinks),
                contact_nodes=contact_nodes,
                penetration_tol=penetration_tol,
                max_events=max_events,
                loss_instrument=inames.index(loss_name) if switch.on_contact and loss_name in inames else -1,
                loss_after=switch.after,
                loss_onset=switch.rule.first_separation,
            )
        return cls(
            constraints=constraints,
            instruments=instruments,
            segments=tuple(segments),
            ts=np.concatenate([s.ts for s in segments]),
            end_time=T,
            switch=switch,
            force_on=force_on,
            contact=contact,
            su=displacement_scale(mesh.size, [c.trajectory for c in constraints]),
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
        return self.switch.static_time(self.constraints, self.force_on, [i.name for i in self.instruments])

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


def _checked_parts(
    mesh: Mesh, constraints: Sequence[Constraint], instruments: Sequence[Instrument], force_on: str | None
) -> tuple[tuple[Constraint, ...], tuple[Instrument, ...], str | None]:
    """The constraints (for the mesh's dimension) and instruments, checked against the
    mesh and each other, and the name whose force is ``Result.force`` (default: the
    first moving constraint or instrument)."""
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
    return constraints, instruments, force_on


def _cuts(constraints: Sequence[Constraint], t_switch: float | None, T: float) -> list[float]:
    """The segment bounds: 0, T, the constraints' starts and ends, a static switch."""
    cuts = {0.0, T}
    for c in constraints:
        for t in (c.start, c.end):
            if 0 < t < T:
                cuts.add(float(t))
    if t_switch is not None and 0 < t_switch < T:
        cuts.add(t_switch)
    return sorted(cuts)


def _save_times(ts: Float[ArrayLike, " T"] | Sequence[float] | int, T: float) -> np.ndarray:
    """The requested save times: a number of them evenly spaced on [0, T], or given."""
    if isinstance(ts, (int, np.integer)):
        if ts < 2:
            raise ScenarioError(f"need at least 2 save times, got {ts}")
        return np.linspace(0.0, T, int(ts))
    ts_arr = np.asarray(ts, dtype=float)
    if ts_arr.ndim != 1 or len(ts_arr) < 1:
        raise ScenarioError("ts must be a 1D sequence of save times")
    if ts_arr.min() < 0 or ts_arr.max() > T:
        raise ScenarioError(f"save times must lie in [0, end_time={T}]")
    return ts_arr


def _segments(
    mesh: Mesh,
    constraints: tuple[Constraint, ...],
    instruments: tuple[Instrument, ...],
    cuts: list[float],
    t_switch: float | None,
    kinks: np.ndarray,
    ts_all: np.ndarray,
) -> list[Segment]:
    """One :class:`Segment` per interval between cuts: its constraint set, κ, kinks,
    save times (a release time is the left limit of the segment that ends there and
    the right limit of the next) and lifting groups."""
    segments, csets = [], {}
    active_at = lambda t: tuple(j for j, c in enumerate(constraints) if c.start <= t < c.end)  # noqa: E731
    history: dict = {}
    for k, (t0, t1) in enumerate(zip(cuts[:-1], cuts[1:])):
        active = active_at(0.5 * (t0 + t1))
        if active not in csets:
            csets[active] = constraint_set(constraints, active, mesh.n_nodes, mesh.dim)
        cs = csets[active]
        kappa = -1.0 if (t_switch is not None and t_switch <= t0) else 1.0
        seg_kinks = tuple(
            float(x)
            for x in kinks
            if t0 < x < t1
            and (any(x in constraints[j].kinks() for j in active) or any(x in i.kinks for i in instruments))
        )
        last = k == len(cuts) - 2
        next_active = None if last else active_at(0.5 * (t1 + cuts[k + 2]))
        upper = ts_all <= t1 if (last or next_active != active) else ts_all < t1
        seg_ts = ts_all[(ts_all >= t0) & upper]
        now = {int(d): (int(j), int(c)) for d, j, c in zip(cs.cdofs, cs.owner, cs.col)}
        history = now if k == 0 else {d: v for d, v in history.items() if now.get(d) == v}
        groups, n_groups = _lift_groups(cs, history)
        segments.append(Segment(t0, t1, kappa, seg_kinks, cs, seg_ts, groups, n_groups))
    return segments


def _contact_bounds(segments: Sequence[Segment], inner_kinks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The contact problem's static segment bounds and κ on each: the schedule's
    segments, cut at the kinks of the forcing as well -- so that the values that jump
    there (quasi-static velocities, slip velocities) are taken up where the next
    segment starts, not located as events (an event at a jump has no derivative, and
    the root's implicit one is spurious)."""
    cuts = np.array([segments[0].t0] + [s.t1 for s in segments])
    bounds = np.unique(np.r_[cuts, inner_kinks])
    mids = 0.5 * (bounds[:-1] + bounds[1:])
    kappa = np.array([segments[int(np.searchsorted(cuts, m) - 1)].kappa for m in mids])
    return bounds, kappa
