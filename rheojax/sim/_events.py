r"""Event-driven simulation with contact: the active set changes only at events.

Between events the set of active contacts is fixed and the vector fields are affine,
so :class:`rheojax.solvers.LinearESDIRK` applies unchanged. A ``jax.lax.scan`` over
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
(:mod:`rheojax.frames`): its operators and its state are rotated at the segment's
start, and its state back at its end; the carry, the saved outputs and the event
functions are always in global coordinates.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ..fe._assembly import scatter_dofs
from ..fe._frames import rotate_dofs
from ._contact import (
    ContactSetup,
    ContactTargets,
    PairState,
    has_coulomb,
    instrument_totals,
    pair_force,
    pair_geometry,
)
from ._dynamics import Outputs, SegmentTerm, State
from ._finite import FiniteState
from ._modes import ConstraintView, Dynamic, Operators
from ._monitor import RunMonitor
from ._result import Result, build_result
from ._scenario import Scenario

__all__ = ["StepBisection", "EventCarry", "EventLoop", "simulate_events"]

# 3D Coulomb friction: a slide keeps its direction until its velocity leaves a cone of
# this half-angle (degrees) about it; the friction force's direction errs by less
TURN_DEG = 1.0
# ... once it is faster than ~TURN_FLOOR / (1 - cos TURN_DEG) velocity units (quasi-static,
# dynamic; see EventLoop.pair_values)
TURN_FLOOR = (1e-6, 1e-4)
# ... and turns at most this often at one instant (see EventLoop.flip)
REAIMS = 10
# A segment stores its states at no more than this many save times: one that would pass
# more ends after them (a boundary where nothing changes), and the next goes on. Every
# segment's solve fills a buffer of this many states, and its outputs are computed for
# as many rows: with all save times, a run of 171 events spent a third of its time there.
SAVE_WINDOW = 32


class StepBisection(optx.Bisection):
    """Bisection of the step in which the event function crossed zero (falling, so
    ``flip=True``: positive at the step's start). Unlike Newton -- which cycles on
    the kinks of the minimum over pairs, seen when a falling body lands and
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
        (:meth:`rheojax.contact.ContactTargets.damper`): 3D Coulomb contacts in the
        dynamic mode, where a light sliding node turns its velocity faster than
        events could follow. (In 2D the direction can only reverse; quasi-static
        velocities follow the equilibrium.)"""
        return self.has_coulomb and self.ops.asm.dim == 3 and isinstance(self.scenario.mode, Dynamic)

    def turn_scale(self) -> tuple[float, float]:
        """The velocity unit of the turn criteria and their margin in it (TURN_FLOOR):
        s_u / T quasi-static, ψ s_u dynamic (see :meth:`pair_values`)."""
        dyn = isinstance(self.scenario.mode, Dynamic)
        v_ref = self.scenario.sv if dyn else self.ops.su / self.scenario.end_time
        return v_ref, TURN_FLOOR[1] if dyn else TURN_FLOOR[0]

    def slide_floor(self) -> float:
        """The speed (m/s) below which a slide's direction is not followed (see
        :meth:`pair_values`), and the least speed of the damper's ζ = μ f_n / |w|."""
        v_ref, floor = self.turn_scale()
        return floor * v_ref

    def pair_values(
        self, term: SegmentTerm, frames, pairs: PairState, t, y: State | FiniteState
    ) -> tuple[Float[Array, " P"], dict | None]:
        """Per pair: scaled gap + ε_g (inactive) or compressive force + ε_λ (active),
        and for Coulomb pairs (None without any) the cone margin of a sticking pair,
        (μ f_n - |λ_t| + ε_λ) / s_F (λ_t: the tangential force), the sliding velocity of
        a sliding one along its direction, ŝ·w / s_v + 1e-9 (w: the node's velocity
        relative to the instrument, in the face's plane), in 3D its turn (see below),
        with what :meth:`flip` needs."""
        su = self.ops.su
        st = self.setup
        sc = self.scenario
        d = self.ops.asm.dim
        ni = self.n_instruments
        out = self.global_outputs(term, frames, t, y)
        ref = _segment_ref(term)
        gap, _ = self.geometry(out.u, t, ref)
        fp = pair_force(st, sc.instruments, pairs, out.lam, d)
        base = jnp.where(pairs.active > 0.5, (fp + self.eps_f) / self.fscale, (gap - pairs.gap0 + st.eps_g) / su)
        if not self.has_coulomb:
            return base, None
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
        n_out = n / jnp.linalg.norm(n, axis=1, keepdims=True)
        proj = jnp.eye(d)[None] - n_out[:, :, None] * n_out[:, None, :]  # onto the face's tangent plane
        lam_node = out.lam.reshape(-1, d)[st.pair_nodes(ni)]
        lt = jnp.einsum("pij,pj->pi", proj, lam_node)  # tangential force on the body (P, d)
        w = jnp.einsum("pij,pj->pi", proj, vrel)  # sliding velocity relative to the instrument
        lt_norm = _norm(lt)
        w_norm = _norm(w)
        along = jnp.sum(pairs.sdir * w, axis=1)
        on = coul & (pairs.active > 0.5)
        stick = on & (pairs.slip == 0)
        sliding = on & (pairs.slip == 1)
        cone = (mu * fp - lt_norm + self.eps_f) / self.fscale
        vel = along / self.scenario.sv + 1e-9
        # in 3D a slide keeps its direction between events: a new segment where the
        # velocity leaves a cone of TURN_DEG about it, with a margin (TURN_FLOOR) in a
        # velocity unit: a slide slower than ~margin / (1 - cos TURN_DEG) keeps its
        # direction, so that a node whose direction wanders does not end a segment
        # each degree. Quasi-static: s_u / T; dynamic: ψ s_u, for the elastic
        # vibrations make slow slides wobble (a corner of a resting block)
        cos_turn = np.cos(np.deg2rad(TURN_DEG))
        v_ref, floor = self.turn_scale()
        veer = veer_w = None
        if d == 3 and TURN_DEG > 0:
            veer = (along - cos_turn * w_norm) / v_ref + floor
            # a slide whose velocity was off its direction where that was set (aimed):
            # where the velocity turns from its own direction at that instant
            veer_w = (jnp.sum(pairs.wdir * w, axis=1) - cos_turn * w_norm) / v_ref + floor
        # with the damper, also where the force it adds across ŝ leaves that cone:
        # ζ |w_⊥| > tan(TURN_DEG) μ f_n (ζ frozen when ŝ was set; a new segment
        # sets both afresh)
        aim = None
        if self.damped and TURN_DEG > 0:
            w_perp = _norm(w - along[:, None] * pairs.sdir)
            aim = (np.tan(np.deg2rad(TURN_DEG)) * mu * fp - pairs.sdamp * w_perp + self.eps_f) / self.fscale
        info = dict(
            stick=stick,
            sliding=sliding,
            cone=cone,
            vel=vel,
            veer=veer,
            veer_w=veer_w,
            aim=aim,
            lt=lt,
            lt_norm=lt_norm,
            w=w,
            w_norm=w_norm,
            along=along,
            fn=fp,
            mu=mu,
        )
        return base, info

    @staticmethod
    def combined(values: tuple, pairs: PairState) -> Float[Array, " P"]:
        """Per pair, the smallest of its :meth:`pair_values`."""
        base, info = values
        if info is None:
            return base
        slide = jnp.minimum(base, info["vel"])
        if info["veer"] is not None:
            slide = jnp.minimum(slide, jnp.where(pairs.aimed < 0.5, info["veer"], info["veer_w"]))
        if info["aim"] is not None:
            slide = jnp.minimum(slide, info["aim"])
        return jnp.where(info["stick"], jnp.minimum(base, info["cone"]), jnp.where(info["sliding"], slide, base))

    def event_values(
        self, term: SegmentTerm, frames, pairs: PairState, t, y: State | FiniteState
    ) -> Float[Array, " P"]:
        """Per pair, the smallest of its :meth:`pair_values`; the segment ends where
        the smallest over the pairs reaches zero."""
        return self.combined(self.pair_values(term, frames, pairs, t, y), pairs)

    def flip(
        self, pairs: PairState, t, y: State | FiniteState, term: SegmentTerm, frames, start: tuple, past
    ) -> PairState:
        """Activate the pairs that reached a face, release those that pull; a sticking
        Coulomb pair that left the cone slides (against its stick force, so the
        friction force is continuous), a sliding one whose velocity reversed sticks.

        A pair flips where its value is at the threshold (≤ 1e-7) *and* fell during the
        segment (``start``: :meth:`pair_values` at its start): a pair that was loaded
        just now (force and cone margin rising from ε_λ) is not released because some
        other pair's event came early. ``past``: the segment did not run because some
        pairs were past their thresholds at its start; those flip."""
        st = self.setup
        d = self.ops.asm.dim
        ni = self.n_instruments
        base, info = self.pair_values(term, frames, pairs, t, y)
        base0, info0 = start

        def crossed(v, v0):
            return jnp.where(past, v <= 0.0, (v <= 1e-7) & (v < v0))

        hit = crossed(base, base0)
        u = term.displacement(t, y)
        if frames is not None:
            u = rotate_dofs(u, frames, inverse=True)
        ref = _segment_ref(term)
        gap, face = self.geometry(u, t, ref)
        activate = hit & (pairs.active < 0.5)
        release = hit & (pairs.active > 0.5)
        slip = pairs.slip
        restick = jnp.zeros_like(activate)
        if info is not None:
            assert info0 is not None
            left = crossed(info["cone"], info0["cone"])
            to_slip = info["stick"] & left & (info["lt_norm"] > info["mu"] * info["fn"]) & ~release
            reversed_ = crossed(info["vel"], info0["vel"])
            restick = info["sliding"] & reversed_ & (info["along"] < 0) & ~release
            # A slide that reverses the moment it begins moves against its friction
            # force: it slides the way it moves instead (Coulomb's law, the friction
            # force jumping by up to 2 μ f_n; e.g. a tangential force of ~0 whose sign
            # is noise). If that reverses at once too, no Coulomb state is consistent
            # (the cone is left, yet either slide runs against its friction: a normal
            # force that vanishes under a large μ), and the pair is held as a sticking
            # contact (slip = 2, no cone) until the next event that is not such a flip.
            fresh = restick & past & (jnp.abs(t - pairs.onset) <= 1e-9 * (1.0 + jnp.abs(t)))
            turn = fresh & (pairs.turned < 0.5)
            hold = fresh & (pairs.turned > 0.5)
            unhold = ~past & (slip == 2)
            # 3D: a slide whose velocity left the cone about its direction takes the
            # velocity's direction (a turn of more than 90°: the reversal above)
            # A slide's velocity may jump with its direction (quasi-static slides, whose
            # velocity follows the equilibrium of the friction forces), so that a
            # direction set at an instant is off the velocity at once. A slide that
            # turned or reversed (e.g. at a kink of the instrument's path, where the forcing
            # dominates and the iteration s <- w(s) converges in a few) turns again at
            # the same instant, up to REAIMS times; a slide that begins keeps the
            # direction of its stick force (many nodes that start sliding together need
            # not converge). Then the direction is kept ("aimed"), and the slide turns
            # next where its velocity turns from its own direction at that instant
            # (wdir).
            reorient = jnp.zeros_like(turn)
            disarm = jnp.zeros_like(turn)
            wdir = pairs.wdir
            now = past & (jnp.abs(t - pairs.onset) <= 1e-9 * (1.0 + jnp.abs(t)))
            if info["veer"] is not None:
                aimed0 = pairs.aimed > 0.5
                veered = jnp.where(
                    aimed0, crossed(info["veer_w"], info0["veer_w"]), crossed(info["veer"], info0["veer"])
                )
                if info["aim"] is not None:
                    veered = veered | crossed(info["aim"], info0["aim"])
                want = info["sliding"] & veered & (info["along"] > 0) & ~restick & ~release
                again = now & (pairs.reaims >= REAIMS)
                reorient = want & ~again
                disarm = want & again
            unit = lambda v, nv: v / jnp.where(nv > 0, nv, 1.0)[:, None]  # noqa: E731
            sdir = jnp.where(to_slip[:, None], -unit(info["lt"], info["lt_norm"]), pairs.sdir)
            sdir = jnp.where((turn | reorient)[:, None], unit(info["w"], info["w_norm"]), sdir)
            sdamp = pairs.sdamp
            if self.damped:  # ζ = μ f_n / |w| where the direction is set (|w| at least the floor)
                zeta = info["mu"] * jnp.maximum(info["fn"], 0.0) / jnp.maximum(info["w_norm"], self.slide_floor())
                sdamp = jnp.where(to_slip | turn | reorient, zeta, sdamp)
            slip = jnp.where(to_slip, 1.0, slip)
            slip = jnp.where(hold, 2.0, jnp.where((restick & ~fresh) | unhold, 0.0, slip))
            onset = jnp.where(to_slip | turn | reorient, t, pairs.onset)
            aimed = jnp.where(to_slip | turn | restick | reorient, 0.0, jnp.where(disarm, 1.0, pairs.aimed))
            wdir = jnp.where(disarm[:, None], unit(info["w"], info["w_norm"]), wdir)
            # (a slide that begins keeps the direction of its stick force at this
            # instant; one that turned at its onset may turn again)
            reaims = jnp.where(reorient, jnp.where(now, pairs.reaims + 1.0, 1.0), pairs.reaims)
            reaims = jnp.where(to_slip, float(REAIMS), jnp.where(turn, 0.0, reaims))
            turned = jnp.where(turn, 1.0, jnp.where(to_slip, 0.0, pairs.turned))
            restick = restick & ~turn
        else:
            onset, turned, sdir, sdamp = pairs.onset, pairs.turned, pairs.sdir, pairs.sdamp
            aimed, wdir, reaims = pairs.aimed, pairs.wdir, pairs.reaims
        slip = jnp.where(activate | release, 0.0, slip)
        # sticking: remember where the node met the instrument (or stopped sliding on
        # it), relative to the instrument's offset, in every direction (the tangential
        # ones are used)
        ud = u.reshape(-1, d)[st.pair_nodes(ni)]
        inst_idx = st.pair_instrument(ni)
        tb = pairs.tbase
        fc = jnp.where(activate, face, pairs.face)
        for i, ins in enumerate(self.scenario.instruments):
            off, _ = ins.offset(t, ref)
            tb = jnp.where(((activate | restick) & (inst_idx == i))[:, None], ud - off[None, :], tb)
        act = jnp.where(activate, 1.0, jnp.where(release, 0.0, pairs.active))
        aimed = jnp.where(activate | release, 0.0, aimed)
        # a pair released while penetrating (the node lags its constraint by the
        # integration error) would be past its activation threshold at once, and be
        # activated and released again at the same instant without end
        gap0 = jnp.where(release, jnp.minimum(gap, 0.0), jnp.where(activate, 0.0, pairs.gap0))
        return PairState(act, fc, tb, slip, sdir, onset, turned, sdamp, aimed, wdir, reaims, gap0)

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
            had=instrument_totals(st, pairs0.active, ni) > 0,
            t_switch=jnp.asarray(jnp.nan),
            t_lost=jnp.full(ni, jnp.nan),
            steps=jnp.asarray(0),
            rejected=jnp.asarray(0),
            n_events=jnp.asarray(0),
            maxed=jnp.asarray(False),
            h=jnp.asarray(jnp.nan),
        )

    def segment(self, c: EventCarry) -> EventCarry:
        """Integrate from ``c.t`` to the next event or static boundary, record the
        save times passed, flip the pairs and update κ."""
        sc = self.scenario
        st = self.setup
        mode, opts = sc.mode, sc.options
        ni = self.n_instruments
        T = sc.end_time
        bounds = jnp.asarray(st.bounds)
        ts_all = self.save_times
        t_prev = c.t
        t0 = self.start_time(c.t)
        pairs, kappa = c.pairs, c.kappa
        term, frames = self.term(pairs, kappa, t0)
        y = mode.start_segment(term, _rotate_state(c.y, frames), t0)
        j = jnp.clip(jnp.searchsorted(bounds, t0, side="right", method="compare_all"), 1, len(st.bounds) - 1)
        # the save times this segment may record: the window of SAVE_WINDOW from the
        # first not yet recorded (at or after t_prev); the segment ends before the next
        m = min(SAVE_WINDOW, len(ts_all))
        i0 = jnp.searchsorted(ts_all, t_prev, side="left", method="compare_all")
        ts_pad = jnp.concatenate([ts_all, jnp.full(m + 1, jnp.inf)])
        win = jax.lax.dynamic_slice(ts_pad, (i0,), (m,))
        t_win = ts_pad[i0 + m]
        windowed = t_win < bounds[j]
        t1 = jnp.minimum(bounds[j], t_win)
        P = self.n_pairs
        # the forcing is one linear piece on the segment (its kinks are bounds), and the
        # segment's targets take it everywhere (ContactTargets.ref), its end included
        # (the left limit; the next segment takes the right one): nothing jumps within
        cond = lambda t, y, args, **kw: jnp.min(self.event_values(term, frames, pairs, t, y)) if P else 1.0  # noqa: E731
        ev = diffrax.Event(cond, root_finder=StepBisection(rtol=0.0, atol=1e-10 * T, flip=True), direction=False)
        # no kink lies inside a contact segment (they are bounds): no jump_ts to clip at
        ctrl = mode.step_controller(opts.rtol, opts.atol, np.zeros(0), self.ops.error_norm(sc.mesh.size))
        # The window's save times are passed (clipped to the segment), but only those
        # the segment reaches are kept: the solve stores the state there, and the
        # outputs (contact forces, strain diagnostics) are computed afterwards for the
        # kept ones only.
        save_ts = jnp.clip(win, t0, t1)
        saveat = diffrax.SaveAt(
            subs=[diffrax.SubSaveAt(ts=save_ts, fn=lambda t, y, args: y), diffrax.SubSaveAt(t1=True)],
            controller_state=True,
        )
        # the step the controller proposed before the event, at most the constraint
        # stabilisation's time constant 1/ψ (a slide that begins, a released node: the
        # motion near the node changes on that scale)
        dt_first = mode.dt0(t0, t1, after_event=True, carried=jnp.minimum(c.h, 1.0 / opts.psi))

        def integrate():
            sol = diffrax.diffeqsolve(
                term,
                term.solver(),
                t0,
                t1,
                dt_first,
                y,
                saveat=saveat,
                stepsize_controller=ctrl,
                max_steps=opts.max_steps,
                adjoint=self.adjoint,
                event=ev if P else None,
                throw=self.throw,
                progress_meter=diffrax.NoProgressMeter() if self.monitor is None else self.monitor.meter(t0, t1),
            )
            assert sol.ys is not None and sol.ts is not None
            out, y_end = sol.ys
            fired = jnp.asarray(sol.event_mask) if P else jnp.asarray(False)
            y_end = jax.tree_util.tree_map(lambda a: a[-1], y_end)
            stats = (jnp.asarray(sol.stats["num_steps"]), jnp.asarray(sol.stats["num_rejected_steps"]))
            h_next = mode.proposal(sol.controller_state)
            return out, y_end, sol.ts[1][-1], fired, stats, sol.result == diffrax.RESULTS.max_steps_reached, h_next

        if P:
            # a pair already past its threshold where the segment starts (a value that
            # jumped: a QS force or velocity at a kink of the forcing, the springs'
            # jump at a release) would never cross zero and would hide every later
            # event: flip it now, in a segment of zero length
            start = self.pair_values(term, frames, pairs, t0, y)
            past = jnp.any(self.combined(start, pairs) <= 0.0)
            out_shape = jax.eval_shape(integrate)[0]

            def skip():
                out0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)
                zero = jnp.asarray(0, dtype=jnp.result_type(int))
                return out0, y, t0, jnp.asarray(True), (zero, zero), jnp.asarray(False), c.h

            out, y_end, t_end, fired, (n_steps, n_rej), maxed, h_next = jax.lax.cond(past, skip, integrate)
            new_pairs = jax.lax.cond(
                fired, lambda: self.flip(pairs, t_end, y_end, term, frames, start, past), lambda: pairs
            )
        else:
            past = jnp.asarray(False)
            out, y_end, t_end, fired, (n_steps, n_rej), maxed, h_next = integrate()
            new_pairs = pairs
        last = t_end >= T * (1 - 1e-14)
        keep = (win >= t_prev) & ((win < t_end) | (last & (win <= t_end))) & ~past
        out = self.kept_outputs(term, frames, pairs, save_ts, out, keep, c.acc)
        rows = i0 + jnp.arange(m)  # rows past the last save time are dropped

        def record(a, o):
            k = keep.reshape((-1,) + (1,) * (a.ndim - 1))
            return a.at[rows].set(jnp.where(k, o, a[jnp.minimum(rows, len(ts_all) - 1)]), mode="drop")

        acc = jax.tree_util.tree_map(record, c.acc, out)
        y_end = _rotate_state(y_end, frames, inverse=True)
        # κ: static schedule at boundaries, contact loss at events
        nxt = jnp.searchsorted(bounds, t_end, side="right", method="compare_all") - 1
        nxt = jnp.clip(nxt, 0, len(st.seg_kappa) - 1)
        kap = jnp.minimum(kappa, jnp.asarray(st.seg_kappa)[nxt])
        count = instrument_totals(st, new_pairs.active, ni)
        lost = c.had & (count == 0) & (instrument_totals(st, pairs.active, ni) > 0)
        t_lost = jnp.where(lost, t_end, c.t_lost)
        t_sw = c.t_switch
        if st.loss_instrument >= 0:
            if st.loss_onset:
                # a node in contact with the instrument let go (the active set shrinks),
                # after the instrument had touched the body
                released = ((pairs.active > 0.5) & (new_pairs.active < 0.5)).astype(float)
                separated = c.had & (instrument_totals(st, released, ni) > 0)
            else:
                separated = lost
            sw = separated[st.loss_instrument] & (kap > 0) & (t_end >= st.loss_after)
            t_sw = jnp.where(sw, t_end, t_sw)
            kap = jnp.where(sw, -1.0, kap)
        t_sw = jnp.where((kap < kappa) & jnp.isnan(t_sw), t_end, t_sw)
        return EventCarry(
            t=jnp.where(past, t_prev, t_end),  # a skipped segment: save times from t_prev on stay to record
            y=y_end,
            pairs=new_pairs,
            kappa=kap,
            done=last,
            acc=acc,
            had=c.had | (count > 0),
            t_switch=t_sw,
            t_lost=t_lost,
            steps=c.steps + n_steps,
            rejected=c.rejected + n_rej,
            n_events=c.n_events + fired.astype(int),
            maxed=c.maxed | maxed,
            # start the next segment afresh (with the mode's small first step) at a kink
            # of the forcing (a static bound) and where a contact began (an impact: the
            # CSM transient); carry the step across the other events
            h=jnp.where((~fired & ~windowed) | jnp.any(new_pairs.active > pairs.active), jnp.nan, h_next),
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


def _norm(v: Float[Array, "P d"]) -> Float[Array, " P"]:
    """Row norms with a finite derivative at zero (sqrt's is infinite there, and zero
    tangential forces and velocities are common: every pair not in Coulomb contact)."""
    s = jnp.sum(v**2, axis=1)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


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
