r"""Event-driven simulation with contact: the active set changes only at events.

Between events the set of active contacts is fixed and the vector fields are affine,
so :class:`rheojax.sim._solvers.LinearESDIRK` applies unchanged. A ``jax.lax.scan`` over
at most ``max_events`` segments runs one ``diffeqsolve`` per segment (compiled once)
with a ``diffrax.Event`` whose condition is

.. math:: \min\Big(\min_{p\ \text{inactive}} \frac{g_p + ε_g}{s_u},\;
                    \min_{p\ \text{active}} \frac{f_p + ε_λ}{s_F}\Big),

g_p the gap of contact pair p (node, instrument) and f_p its compressive normal force
(the multiplier along the face normal); for Coulomb friction also the cone margin
(μ f_p - |λ_t| + ε_λ)/s_F of a sticking pair and the sliding velocity of a sliding one.
The event is located by bisection on the step where it fired; then every pair at its
threshold whose value fell during the segment flips (a reached node activates, a
pulling one releases, a Coulomb pair starts or stops sliding), the contact-loss
criterion may switch κ, and in the quasi-static mode the springs re-equilibrate with
the new free set. A pair already past its threshold where a segment starts flips
there, in a segment of zero length. Segments also end at the static boundaries
(releases of prescribed constraints, a time switch, the kinks of the forcing) and after
``SAVE_WINDOW`` save times (the scan has room for those on top of ``max_events``). A
dynamic segment that follows an event starts with the step size its predecessor's
controller proposed (at most 1/ψ), except after an impact or at a static boundary.

The pair state (active, face, sticking offset) lives in the scan carry
(:class:`EventCarry`), so the event times are differentiable (diffrax's event root
finding) and so is the solution.

A segment in which nodes press slanted frictionless faces runs in nodal frames
(:mod:`rheojax.fe._frames`): its operators and its state are rotated at the segment's
start, and its state back at its end; the carry, the saved outputs and the event
functions are always in global coordinates.
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ..fe._assembly import scatter_dofs
from ..fe._frames import rotate_dofs
from ._contact import ContactSetup, ContactTargets, instrument_totals, pair_force, pair_geometry
from ._driver import SegmentSolve, solve_segment
from ._dynamics import Outputs, SegmentTerm, State
from ._finite import FiniteState
from ._friction import TURN_FLOOR, CoulombEvents, CoulombValues
from ._instruments import has_coulomb
from ._modes import ConstraintView, Dynamic, Operators
from ._monitor import RunMonitor
from ._pairs import PairState, Slip
from ._result import Result, build_result
from ._scenario import Scenario

__all__ = ["StepBisection", "EventCarry", "EventLoop", "simulate_events"]

# A segment stores its states at no more than this many save times: one that would pass
# more ends after them (a boundary where nothing changes), and the next goes on. Every
# segment's solve fills a buffer of this many states, and its outputs are computed for
# as many rows: with all save times, a run of 171 events spent a third of its time there.
SAVE_WINDOW = 32


class StepBisection(optx.Bisection):
    """Bisection of the step in which the event function crossed zero (falling, so
    ``flip=True``: positive at the step's start). Unlike Newton -- which can cycle on
    the kinks of the minimum over pairs, e.g. where a falling body lands and
    chatters -- it cannot fail: each iteration halves the bracket, ~30 cheap
    dense-output evaluations per event. It stops on the bracket width alone (the
    event function is a minimum over pairs with values of different units)."""

    def terminate(self, fn, y, args, options, state, tags):
        return jnp.abs(state.lower - state.upper) < self.atol + self.rtol * jnp.abs(y), optx.RESULTS.successful


class EventCarry(eqx.Module):
    """The scan carry: where the simulation is, and what it has recorded.

    Attributes:
        t, y: time and state at the end of the last segment.
        pairs: contact state of every pair.
        kappa: current κ.
        done: the end time has been reached.
        acc: outputs at every save time (filled in as segments pass them).
        had: whether each instrument has touched the body yet.
        t_switch: when κ switched (NaN: not yet); t_lost: last contact loss of each
            instrument (NaN: none).
        steps, rejected, n_events: counters.
        maxed: some segment's solve used up ``max_steps``.
        h: the step size the last segment's controller proposed, where the next
            segment starts with it (NaN: it starts with the mode's small first step).
    """

    t: Float[Array, ""]
    y: State | FiniteState
    pairs: PairState
    kappa: Float[Array, ""]
    done: Bool[Array, ""]
    acc: Outputs
    had: Bool[Array, " ni"]
    t_switch: Float[Array, ""]
    t_lost: Float[Array, " ni"]
    steps: Int[Array, ""]
    rejected: Int[Array, ""]
    n_events: Int[Array, ""]
    maxed: Bool[Array, ""]
    h: Float[Array, ""]  # the step the next segment may start with (NaN: a fresh start)


class SaveWindow(eqx.Module):
    """The save times one contact segment may record (see :meth:`EventLoop.window`).

    Attributes:
        ts: ``SAVE_WINDOW`` save times from the first not yet recorded (inf past the last).
        first: the index of ``ts[0]`` among all save times.
        end: where the segment ends at the latest: the next static bound, or the save
            time after the window.
        windowed: the segment ends after the window, not at a bound.
    """

    ts: Float[Array, " m"]
    first: Int[Array, ""]
    end: Float[Array, ""]
    windowed: Bool[Array, ""]


class PairValues(eqx.Module):
    """Per pair, the values whose zero ends a contact segment (see the module docstring).

    Attributes:
        base: the scaled gap + ε_g of an inactive pair, the compressive force + ε_λ of
            an active one.
        coulomb: the friction values (None without Coulomb instruments).
    """

    base: Float[Array, " P"]
    coulomb: CoulombValues | None

    def smallest(self, pairs: PairState) -> Float[Array, " P"]:
        """Per pair, the smallest of its values."""
        return self.base if self.coulomb is None else self.coulomb.smallest(self.base, pairs)


class EventLoop(eqx.Module):
    """One event-driven simulation: the per-simulation constants and the steps of the
    scan (see the module docstring)."""

    ops: Operators
    prepared: object  # the mode's per-simulation constants (AbstractMode.prepare)
    scenario: Scenario  # holds numpy and constant arrays: never traced
    adjoint: diffrax.AbstractAdjoint = eqx.field(static=True)
    throw: bool = eqx.field(static=True)
    monitor: RunMonitor | None = eqx.field(static=True, default=None)
    eps_f: float = eqx.field(static=True, default=1e-9)  # N: a contact releases below -eps_f
    fscale: float = eqx.field(static=True, default=1.0)  # N

    @property
    def setup(self) -> ContactSetup:
        st = self.scenario.schedule.contact
        assert st is not None  # the event loop runs scenarios with instruments only
        return st

    @property
    def n_instruments(self) -> int:
        return len(self.scenario.instruments)

    @property
    def n_pairs(self) -> int:
        return len(self.setup.cand_nodes) * self.n_instruments

    @property
    def save_times(self) -> Float[Array, " T"]:
        return jnp.asarray(np.unique(self.scenario.ts))

    # -- the segment's term ---------------------------------------------------------
    def view(self, pairs: PairState, t_start) -> ConstraintView:
        st = self.setup
        sc = self.scenario
        tm = t_start + 1e-12 * (1.0 + jnp.abs(t_start))
        targets = ContactTargets(sc.constraints, sc.instruments, st, pairs, st.static_active(tm), jnp.asarray(tm))
        cact = targets.active_mask()
        n_con = len(sc.constraints)
        mix, slide = targets.row_mix() if targets.has_coulomb else (None, None)
        damp = targets.damper() if self.damped else None
        return ConstraintView(
            free=1.0 - scatter_dofs(self.ops.asm.n_dof, jnp.asarray(st.S), cact),
            cdofs=st.S,
            cactive=cact,
            owner=targets.owner(n_con),
            n_owner=n_con + self.n_instruments,
            targets=targets,
            lift_dofs=st.S,
            lift_cols=np.arange(len(st.S)),
            lift_vals=cact,
            n_lift=len(st.S),
            rep=np.arange(len(st.S)),
            mix=mix,
            slide=slide,
            damp=damp,
        )

    def term(self, pairs: PairState, kappa, t_start) -> tuple[SegmentTerm, Float[Array, "n d d"] | None]:
        """The segment's term and the nodal frames it runs in (None: global
        coordinates; only where some instrument has slanted frictionless faces)."""
        # lift_key is None: contact segments share no lifting, nothing is cached
        view = self.view(pairs, t_start)
        ops, prepared, frames = self.ops, self.prepared, None
        if view.targets.needs_frames:
            frames = view.targets.node_frames(self.ops.asm.n_dof // self.ops.asm.dim)
            ops = self.ops.rotated(frames)
            prepared = self.scenario.mode.prepare(ops)
        return self.scenario.mode.term(ops, prepared, kappa, view, {}), frames

    # -- what is saved, and what ends a segment -------------------------------------
    def global_outputs(self, term: SegmentTerm, frames, t, y: State | FiniteState) -> Outputs:
        """The term's displacements, multipliers and reactions in global coordinates.
        A node in a frame reports its whole multiplier to the instrument whose face
        set the frame (its normal dof's owner)."""
        out = term.outputs(t, y, None)
        if frames is None:
            return out
        st = self.setup
        d = self.ops.asm.dim
        u = rotate_dofs(out.u, frames, inverse=True)
        lam = rotate_dofs(out.lam, frames, inverse=True)
        targets = term.targets
        assert isinstance(targets, ContactTargets)
        cand = jnp.asarray(st.s_cand)
        fowner = targets.frame_owner()[jnp.maximum(cand, 0)]
        framed = (cand >= 0) & (fowner >= 0)
        owner = jnp.where(framed, len(self.scenario.constraints) + fowner, jnp.asarray(term.owner))
        act = jnp.where(framed, 1.0, term.report)
        seg = owner * d + jnp.asarray(st.s_comp)
        reactions = jax.ops.segment_sum(lam[jnp.asarray(st.S)] * act, seg, num_segments=term.n_owner * d)
        return Outputs(u, lam, reactions.reshape(term.n_owner, d))

    def outputs(self, term: SegmentTerm, frames, pairs: PairState, t, y: State | FiniteState) -> Outputs:
        out = self.global_outputs(term, frames, t, y)
        fp = pair_force(self.setup, self.scenario.instruments, pairs, out.lam, self.ops.asm.dim)
        return self.ops.diagnose(
            Outputs(out.u, out.lam, out.reactions, instrument_totals(self.setup, fp, self.n_instruments))
        )

    def saved(self, term: SegmentTerm, frames, pairs: PairState, t, y: State | FiniteState) -> Outputs:
        out = self.outputs(term, frames, pairs, t, y)
        return out if self.monitor is None else self.monitor.saving(t, out)

    def kept_outputs(self, term: SegmentTerm, frames, pairs: PairState, ts, states, keep, like: Outputs) -> Outputs:
        """:meth:`saved` at the save times ``ts`` whose ``keep`` is set, from the states
        stored there (zeros shaped like ``like``'s rows elsewhere)."""
        zero = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape[1:], a.dtype), like)

        def one(args):
            t, y, k = args
            # the states of unreached times are diffrax's fill (inf): zeroed, so that a
            # batched cond (both branches run) and its derivative stay finite
            y = jax.tree_util.tree_map(lambda a: jnp.where(k, a, jnp.zeros_like(a)), y)
            return jax.lax.cond(k, lambda: self.saved(term, frames, pairs, t, y), lambda: zero)

        return jax.lax.map(one, (ts, states, keep))

    def geometry(self, u, t, ref=None):
        return pair_geometry(self.setup, self.scenario.instruments, self.scenario.mesh.nodes, u, t, ref)

    @property
    def has_coulomb(self) -> bool:
        return has_coulomb(self.scenario.instruments)

    @property
    def damped(self) -> bool:
        """Whether sliding nodes carry the damper of the linearised friction direction
        (:meth:`rheojax.sim._contact.ContactTargets.damper`): 3D Coulomb contacts in the
        dynamic mode, where a light sliding node turns its velocity faster than
        events could follow. (In 2D the direction can only reverse; quasi-static
        velocities follow the equilibrium.)"""
        return self.has_coulomb and self.ops.asm.dim == 3 and isinstance(self.scenario.mode, Dynamic)

    @property
    def coulomb_events(self) -> CoulombEvents:
        """The constants of the Coulomb events (:mod:`rheojax.sim._friction`): the turn
        criteria's velocity unit is s_u / T quasi-static and ψ s_u dynamic."""
        dyn = isinstance(self.scenario.mode, Dynamic)
        return CoulombEvents(
            eps_f=self.eps_f,
            fscale=self.fscale,
            sv=self.scenario.sv,
            v_ref=self.scenario.sv if dyn else self.ops.su / self.scenario.end_time,
            floor=TURN_FLOOR[1] if dyn else TURN_FLOOR[0],
            dim=self.ops.asm.dim,
            damped=self.damped,
        )

    def pair_values(self, term: SegmentTerm, frames, pairs: PairState, t, y: State | FiniteState) -> PairValues:
        """Per pair: scaled gap + ε_g (inactive) or compressive force + ε_λ (active),
        and for Coulomb pairs their friction values (:class:`CoulombValues`)."""
        st = self.setup
        sc = self.scenario
        d = self.ops.asm.dim
        ni = self.n_instruments
        out = self.global_outputs(term, frames, t, y)
        ref = _segment_ref(term)
        gap, _ = self.geometry(out.u, t, ref)
        fp = pair_force(st, sc.instruments, pairs, out.lam, d)
        base = jnp.where(pairs.active, (fp + self.eps_f) / self.fscale, (gap - pairs.gap0 + st.eps_g) / self.ops.su)
        if not self.has_coulomb:
            return PairValues(base, None)
        inst = st.pair_instrument(ni)
        n = jnp.zeros((self.n_pairs, d))
        mu = jnp.zeros(self.n_pairs)
        vrel = jnp.zeros((self.n_pairs, d))
        coul = jnp.zeros(self.n_pairs, dtype=bool)
        v = term.node_velocity(t, y)
        if frames is not None:
            v = rotate_dofs(v, frames, inverse=True)
        v_node = v.reshape(-1, d)[st.pair_nodes(ni)]
        for i, ins in enumerate(sc.instruments):
            sel = inst == i
            n = jnp.where(sel[:, None], jnp.asarray(ins.faces_n)[pairs.face], n)
            if ins.coulomb:
                _, doff = ins.offset(t, ref)
                mu = jnp.where(sel, ins.mu, mu)
                vrel = jnp.where(sel[:, None], v_node - doff[None, :], vrel)
                coul = coul | sel
        lam_node = out.lam.reshape(-1, d)[st.pair_nodes(ni)]
        return PairValues(base, self.coulomb_events.values(pairs, coul, mu, n, fp, lam_node, vrel))

    def event_values(
        self, term: SegmentTerm, frames, pairs: PairState, t, y: State | FiniteState
    ) -> Float[Array, " P"]:
        """Per pair, the smallest of its :meth:`pair_values`; the segment ends where
        the smallest over the pairs reaches zero."""
        return self.pair_values(term, frames, pairs, t, y).smallest(pairs)

    def flip(
        self, pairs: PairState, t, y: State | FiniteState, term: SegmentTerm, frames, start: PairValues, past
    ) -> PairState:
        """Activate the pairs that reached a face, release those that pull, and let the
        Coulomb pairs stick, slide or turn (:meth:`rheojax.sim._friction.CoulombEvents.flip`).

        A pair flips where its value is at the threshold (≤ 1e-7) *and* fell during the
        segment (``start``: :meth:`pair_values` at its start): a pair that was loaded
        just now (force and cone margin rising from ε_λ) is not released because some
        other pair's event came early. ``past``: the segment did not run because some
        pairs were past their thresholds at its start; those flip."""
        st = self.setup
        d = self.ops.asm.dim
        ni = self.n_instruments
        now = self.pair_values(term, frames, pairs, t, y)

        def crossed(v, v0):
            return jnp.where(past, v <= 0.0, (v <= 1e-7) & (v < v0))

        hit = crossed(now.base, start.base)
        u = term.displacement(t, y)
        if frames is not None:
            u = rotate_dofs(u, frames, inverse=True)
        ref = _segment_ref(term)
        gap, face = self.geometry(u, t, ref)
        activate = hit & ~pairs.active
        release = hit & pairs.active
        if now.coulomb is not None:
            assert start.coulomb is not None
            pairs, restick = self.coulomb_events.flip(pairs, now.coulomb, start.coulomb, crossed, release, past, t)
        else:
            restick = jnp.zeros_like(activate)
        # sticking: remember where the node met the instrument (or stopped sliding on
        # it), relative to the instrument's offset, in every direction (the tangential
        # ones are used)
        ud = u.reshape(-1, d)[st.pair_nodes(ni)]
        inst_idx = st.pair_instrument(ni)
        tb = pairs.tbase
        for i, ins in enumerate(self.scenario.instruments):
            off, _ = ins.offset(t, ref)
            tb = jnp.where(((activate | restick) & (inst_idx == i))[:, None], ud - off[None, :], tb)
        return eqx.tree_at(
            lambda p: (p.active, p.face, p.tbase, p.slip, p.aimed, p.gap0),
            pairs,
            (
                (pairs.active & ~release) | activate,
                jnp.where(activate, face, pairs.face),
                tb,
                jnp.where(activate | release, Slip.STICK, pairs.slip),
                jnp.where(activate | release, False, pairs.aimed),
                # a pair released while penetrating (the node lags its constraint by
                # the integration error) would be past its activation threshold at
                # once, and be activated and released again at the same instant
                # without end
                jnp.where(release, jnp.minimum(gap, 0.0), jnp.where(activate, 0.0, pairs.gap0)),
            ),
        )

    # -- the scan -------------------------------------------------------------------
    def start_time(self, t):
        """An event located on the last step before a kink ends at prevbefore(kink);
        start after the kink, as diffrax does for jump_ts (else the clipped first step
        has zero length)."""
        kinks = self.scenario.schedule.kinks
        if not len(kinks):
            return t
        kk = jnp.asarray(kinks)
        k_near = kk[jnp.argmin(jnp.abs(kk - t))]
        near = (k_near >= t) & (k_near - t <= 1e-12 * (1.0 + jnp.abs(t)))
        return jnp.where(near, jnp.nextafter(jnp.nextafter(k_near, jnp.inf), jnp.inf), t)

    def initial_carry(self) -> EventCarry:
        st = self.setup
        mode = self.scenario.mode
        n = self.ops.asm.n_dof
        ni = self.n_instruments
        y0 = mode.initial_state(self.ops)
        gap_init, face0 = self.geometry(jnp.zeros(n), 0.0)
        pairs0 = PairState.start(gap_init <= st.eps_g, face0, self.ops.asm.dim)
        kappa0 = jnp.asarray(float(st.seg_kappa[0]))
        shapes = jax.eval_shape(lambda: self.outputs(*self.term(pairs0, kappa0, 0.0), pairs0, 0.0, y0))
        acc0 = jax.tree_util.tree_map(lambda s: jnp.zeros((len(self.save_times),) + s.shape, s.dtype), shapes)
        return EventCarry(
            t=jnp.asarray(0.0),
            y=y0,
            pairs=pairs0,
            kappa=kappa0,
            done=jnp.asarray(False),
            acc=acc0,
            had=instrument_totals(st, pairs0.active.astype(float), ni) > 0,
            t_switch=jnp.asarray(jnp.nan),
            t_lost=jnp.full(ni, jnp.nan),
            steps=jnp.asarray(0),
            rejected=jnp.asarray(0),
            n_events=jnp.asarray(0),
            maxed=jnp.asarray(False),
            h=jnp.asarray(jnp.nan),
        )

    def window(self, t_prev, t0) -> SaveWindow:
        """The save times a segment starting at ``t0`` may record: the ``SAVE_WINDOW``
        from the first not yet recorded (at or after ``t_prev``); the segment ends
        before the next, or at the next static bound."""
        bounds = jnp.asarray(self.setup.bounds)
        ts_all = self.save_times
        j = jnp.clip(jnp.searchsorted(bounds, t0, side="right", method="compare_all"), 1, len(bounds) - 1)
        m = min(SAVE_WINDOW, len(ts_all))
        i0 = jnp.searchsorted(ts_all, t_prev, side="left", method="compare_all")
        ts_pad = jnp.concatenate([ts_all, jnp.full(m + 1, jnp.inf)])
        t_win = ts_pad[i0 + m]
        return SaveWindow(
            ts=jax.lax.dynamic_slice(ts_pad, (i0,), (m,)),
            first=i0,
            end=jnp.minimum(bounds[j], t_win),
            windowed=t_win < bounds[j],
        )

    def integrate(self, term: SegmentTerm, frames, pairs: PairState, t0, y, win: SaveWindow, h) -> SegmentSolve:
        """Solve the segment from ``t0`` to the window's end or the first event,
        storing the states at the window's save times (clipped to the segment); the
        first step is ``h``, the step the previous segment's controller proposed (at
        most the constraint stabilisation's time constant 1/ψ: a slide that begins, a
        released node: the motion near the node changes on that scale)."""
        sc = self.scenario
        mode, opts = sc.mode, sc.options
        t1 = win.end
        # the forcing is one linear piece on the segment (its kinks are bounds), and the
        # segment's targets take it everywhere (ContactTargets.ref), its end included
        # (the left limit; the next segment takes the right one): nothing jumps within
        cond = lambda t, y, args, **kw: jnp.min(self.event_values(term, frames, pairs, t, y))  # noqa: E731
        bisect = StepBisection(rtol=0.0, atol=1e-10 * sc.end_time, flip=True)
        sol = solve_segment(
            term,
            term.solver(),
            t0,
            t1,
            mode.dt0(t0, t1, after_event=True, carried=jnp.minimum(h, 1.0 / opts.psi)),
            y,
            save_ts=jnp.clip(win.ts, t0, t1),
            save_fn=lambda t, y: y,
            # no kink lies inside a contact segment (they are bounds): no jump_ts to clip at
            controller=mode.step_controller(opts.rtol, opts.atol, np.zeros(0), self.ops.error_norm(sc.mesh.size)),
            max_steps=opts.max_steps,
            adjoint=self.adjoint,
            throw=self.throw,
            meter=None if self.monitor is None else self.monitor.meter(t0, t1),
            event=diffrax.Event(cond, root_finder=bisect, direction=False) if self.n_pairs else None,
            keep_controller_state=True,
        )
        return dataclasses.replace(sol, controller_state=mode.proposal(sol.controller_state))

    def passage(self, c: EventCarry, term: SegmentTerm, frames, t0, y, win: SaveWindow):
        """(solve, new pairs, skipped): the segment's solve and the pairs' state after its
        event. A pair already past its threshold where the segment starts (a value that
        jumped: a QS force or velocity at a kink of the forcing, the springs' jump at a
        release) would never cross zero and would hide every later event: it flips at
        once, in a segment of zero length (``skipped``). The solve's
        ``controller_state`` is the step the next segment may start with."""
        pairs = c.pairs
        if not self.n_pairs:
            return self.integrate(term, frames, pairs, t0, y, win, c.h), pairs, jnp.asarray(False)
        start = self.pair_values(term, frames, pairs, t0, y)
        past = jnp.any(start.smallest(pairs) <= 0.0)
        shape = jax.eval_shape(lambda: self.integrate(term, frames, pairs, t0, y, win, c.h))

        def skip() -> SegmentSolve:
            zero = jnp.asarray(0, dtype=jnp.result_type(int))
            return SegmentSolve(
                saved=jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape.saved),
                y1=y,
                t1=jnp.asarray(t0, shape.t1.dtype),
                event=jnp.asarray(True),
                steps=zero,
                rejected=zero,
                maxed=jnp.asarray(False),
                ok=jnp.asarray(True),
                controller_state=c.h,
            )

        sol = jax.lax.cond(past, skip, lambda: self.integrate(term, frames, pairs, t0, y, win, c.h))
        new_pairs = jax.lax.cond(
            sol.event, lambda: self.flip(pairs, sol.t1, sol.y1, term, frames, start, past), lambda: pairs
        )
        return sol, new_pairs, past

    def record(
        self, acc: Outputs, term: SegmentTerm, frames, pairs, win: SaveWindow, sol: SegmentSolve, t_prev, t0, keep_mask
    ) -> Outputs:
        """``acc`` with the outputs at the window's save times the segment reached."""
        ts_all = self.save_times
        out = self.kept_outputs(term, frames, pairs, jnp.clip(win.ts, t0, win.end), sol.saved, keep_mask, acc)
        rows = win.first + jnp.arange(len(win.ts))  # rows past the last save time are dropped

        def put(a, o):
            k = keep_mask.reshape((-1,) + (1,) * (a.ndim - 1))
            return a.at[rows].set(jnp.where(k, o, a[jnp.minimum(rows, len(ts_all) - 1)]), mode="drop")

        return jax.tree_util.tree_map(put, acc, out)

    def switch(self, c: EventCarry, pairs: PairState, new_pairs: PairState, t_end):
        """(κ, switch time, contact-loss times): the static schedule's κ at bounds, a
        contact criterion's switch at events."""
        st = self.setup
        ni = self.n_instruments
        bounds = jnp.asarray(st.bounds)
        nxt = jnp.clip(
            jnp.searchsorted(bounds, t_end, side="right", method="compare_all") - 1, 0, len(st.seg_kappa) - 1
        )
        kap = jnp.minimum(c.kappa, jnp.asarray(st.seg_kappa)[nxt])
        count = instrument_totals(st, new_pairs.active.astype(float), ni)
        lost = c.had & (count == 0) & (instrument_totals(st, pairs.active.astype(float), ni) > 0)
        t_lost = jnp.where(lost, t_end, c.t_lost)
        t_sw = c.t_switch
        if st.loss_instrument >= 0:
            if st.loss_onset:
                # a node in contact with the instrument let go (the active set shrinks),
                # after the instrument had touched the body
                released = (pairs.active & ~new_pairs.active).astype(float)
                separated = c.had & (instrument_totals(st, released, ni) > 0)
            else:
                separated = lost
            sw = separated[st.loss_instrument] & (kap > 0) & (t_end >= st.loss_after)
            t_sw = jnp.where(sw, t_end, t_sw)
            kap = jnp.where(sw, -1.0, kap)
        t_sw = jnp.where((kap < c.kappa) & jnp.isnan(t_sw), t_end, t_sw)
        return kap, t_sw, t_lost

    def segment(self, c: EventCarry) -> EventCarry:
        """Integrate from ``c.t`` to the next event or static boundary, record the
        save times passed, flip the pairs and update κ."""
        sc = self.scenario
        t_prev = c.t
        t0 = self.start_time(c.t)
        pairs = c.pairs
        term, frames = self.term(pairs, c.kappa, t0)
        y = sc.mode.start_segment(term, _rotate_state(c.y, frames), t0)
        win = self.window(t_prev, t0)
        sol, new_pairs, past = self.passage(c, term, frames, t0, y, win)
        last = sol.t1 >= sc.end_time * (1 - 1e-14)
        # The window's save times are passed (clipped to the segment), but only those
        # the segment reaches are kept: the solve stores the state there, and the
        # outputs (contact forces, strain diagnostics) are computed afterwards for the
        # kept ones only.
        keep = (win.ts >= t_prev) & ((win.ts < sol.t1) | (last & (win.ts <= sol.t1))) & ~past
        acc = self.record(c.acc, term, frames, pairs, win, sol, t_prev, t0, keep)
        kap, t_sw, t_lost = self.switch(c, pairs, new_pairs, sol.t1)
        count = instrument_totals(self.setup, new_pairs.active.astype(float), self.n_instruments)
        return EventCarry(
            t=jnp.where(past, t_prev, sol.t1),  # a skipped segment: save times from t_prev on stay to record
            y=_rotate_state(sol.y1, frames, inverse=True),
            pairs=new_pairs,
            kappa=kap,
            done=last,
            acc=acc,
            had=c.had | (count > 0),
            t_switch=t_sw,
            t_lost=t_lost,
            steps=c.steps + sol.steps,
            rejected=c.rejected + sol.rejected,
            n_events=c.n_events + sol.event.astype(int),
            maxed=c.maxed | sol.maxed,
            # start the next segment afresh (with the mode's small first step) at a kink
            # of the forcing (a static bound) and where a contact began (an impact: the
            # CSM transient); carry the step across the other events
            h=jnp.where(
                (~sol.event & ~win.windowed) | jnp.any(new_pairs.active & ~pairs.active), jnp.nan, sol.controller_state
            ),
        )

    def run(self) -> EventCarry:
        def body(carry, _):
            return jax.lax.cond(carry.done, lambda c: c, lambda c: self.segment(c), carry), None

        # the events, and the segments that end after a window of save times
        n_windows = len(self.save_times) // SAVE_WINDOW + 1
        final, _ = jax.lax.scan(body, self.initial_carry(), None, length=self.setup.max_events + n_windows)
        return final


def _segment_ref(term: SegmentTerm) -> Float[Array, ""] | None:
    """A time inside the term's segment: the instruments' paths are taken on its piece."""
    targets = term.targets
    assert isinstance(targets, ContactTargets)  # the event loop's terms have contact targets
    return targets.ref


def _rotate_state(y: State | FiniteState, frames, *, inverse: bool = False) -> State | FiniteState:
    """A small-strain state (u, q, v: dof fields) into the nodal frames, or back."""
    if frames is None:
        return y
    assert isinstance(y, State)  # frames are refused with finite kinematics (Scenario)

    def rot(x):
        return rotate_dofs(x, frames, inverse=inverse)

    return State(q=jax.vmap(rot)(y.q), u=rot(y.u), v=None if y.v is None else rot(y.v))


def simulate_events(
    ops: Operators,
    scenario: Scenario,
    adjoint: diffrax.AbstractAdjoint,
    throw: bool,
    monitor: RunMonitor | None = None,
) -> Result:
    """The scan over contact segments (see the module docstring)."""
    loop = EventLoop(ops, scenario.mode.prepare(ops), scenario, adjoint, bool(throw), monitor)
    fin = loop.run()
    ts = loop.save_times
    # the event budget ran out before the end: the save times never reached are NaN (not
    # the zeros they were initialised with), so that simulate() reports it
    missing = ~fin.done & (ts >= fin.t)
    acc = jax.tree_util.tree_map(lambda a: jnp.where(missing.reshape((-1,) + (1,) * (a.ndim - 1)), jnp.nan, a), fin.acc)
    fin = eqx.tree_at(lambda c: c.acc, fin, acc)
    kappa = jnp.where(jnp.isnan(fin.t_switch) | (ts < fin.t_switch), 1.0, -1.0)
    return build_result(
        scenario,
        ts,
        fin.acc,
        kappa,
        fin.steps,
        fin.rejected,
        switch_time=fin.t_switch,
        contact_lost=fin.t_lost,
        n_events=fin.n_events,
        out_of_events=~fin.done & ~fin.maxed,
    )
