r"""Event-driven simulation with contact: the active set changes only at events.

Between events the set of active contacts is fixed and the vector fields are affine,
so :class:`rheojax.solvers.LinearESDIRK` applies unchanged. A ``jax.lax.scan`` over
at most ``max_events`` segments runs one ``diffeqsolve`` per segment (compiled once)
with a ``diffrax.Event`` whose condition is

.. math:: \min\Big(\min_{p\ \text{inactive}} \frac{g_p + ε_g}{s_u},\;
                    \min_{p\ \text{active}} \frac{f_p + ε_λ}{s_F}\Big),

g_p the gap of contact pair p (node, instrument) and f_p its compressive normal force
(the multiplier along the face normal). The event is located by Newton's method on the
dense output; then every pair at its threshold flips (a reached node activates, a
pulling one releases), the contact-loss criterion may switch κ, and in the
quasi-static mode the springs re-equilibrate with the new free set. Segments also end
at the static boundaries (releases of prescribed constraints, a time switch).

The pair state (active, face, sticking offset) lives in the scan carry, so the event
times are differentiable (diffrax's event root finding) and so is the solution.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .dynamics import DynamicTerm, QuasiStaticTerm, _scatter, dynamic_bands
from .solvers import LinearESDIRK, QuantisedStepSize

__all__ = ["ContactSetup", "contact_setup", "simulate_events"]


class ContactSetup(eqx.Module):
    """Static (numpy) description of the contact problem of a scenario."""

    S: np.ndarray  # superset of dofs that may be constrained, sorted
    s_owner: np.ndarray  # static constraint of each (or -1)
    s_col: np.ndarray  # its column in τ_all(t) (0: zero target)
    s_window: np.ndarray  # (n_S, 2) activity window of the static constraint
    s_cand: np.ndarray  # candidate index of the node (or -1)
    s_comp: np.ndarray
    s_X: np.ndarray  # reference coordinate of the dof
    cand_nodes: np.ndarray
    bounds: np.ndarray  # static segment boundaries (0 ... T)
    seg_kappa: np.ndarray  # κ of each static segment (time switch)
    eps_g: float = eqx.field(static=True)
    max_events: int = eqx.field(static=True)
    loss_instrument: int = eqx.field(static=True)  # index of the contact-loss instrument, -1: none
    loss_after: float = eqx.field(static=True, default=0.0)  # losses before this time do not switch


def contact_setup(mesh, constraints, instruments, segments, contact_nodes, penetration_tol, max_events, switch,
                  primary) -> ContactSetup:
    d = mesh.dim
    always_fixed = set()
    for c in constraints:
        if c.trajectory is None and not np.isfinite(c.start) and not np.isfinite(c.end) and len(c.components) == d:
            always_fixed |= set(np.asarray(c.nodes).tolist())
    cand = mesh.boundary_nodes() if contact_nodes is None else np.asarray(contact_nodes)
    cand = np.array([n for n in cand if n not in always_fixed], dtype=np.int64)
    static_dofs = {}
    offset = 1
    for j, c in enumerate(constraints):
        for k, comp in enumerate(c.components):
            for n in np.asarray(c.nodes):
                static_dofs.setdefault(int(n) * d + comp, (j, offset + k if c.trajectory is not None else 0))
        if c.trajectory is not None:
            offset += len(c.components)
    S = np.unique(np.r_[np.array(list(static_dofs), dtype=np.int64), (cand[:, None] * d + np.arange(d)).ravel()])
    owner = np.array([static_dofs.get(int(s), (-1, 0))[0] for s in S], dtype=np.int64)
    col = np.array([static_dofs.get(int(s), (-1, 0))[1] for s in S], dtype=np.int64)
    window = np.array([[constraints[o].start, constraints[o].end] if o >= 0 else [np.inf, np.inf] for o in owner])
    cand_index = {int(n): k for k, n in enumerate(cand)}
    s_cand = np.array([cand_index.get(int(s) // d, -1) for s in S], dtype=np.int64)
    bounds = np.array([segments[0].t0] + [s.t1 for s in segments])
    kappa = np.array([s.kappa for s in segments])
    su = max(max((float(np.max(np.abs(c.trajectory.values))) for c in constraints if c.trajectory is not None), default=0.0),
             max((float(np.max(np.abs(i.trajectory.values))) for i in instruments if i.trajectory is not None), default=0.0),
             1e-3 * mesh.size)
    eps = 1e-6 * su if penetration_tol is None else float(penetration_tol)
    names = [i.name for i in instruments]
    loss = -1
    if switch.criterion == "contact-loss" and (switch.instrument or primary) in names:
        loss = names.index(switch.instrument or primary)
    n_pairs = len(cand) * len(instruments)
    bound = int(max_events) if max_events is not None else int(min(4 * n_pairs + 2 * len(segments) + 8, 2000))
    return ContactSetup(S, owner, col, window, s_cand, S % d, mesh.nodes[S // d, S % d] if len(S) else np.zeros(0),
                        cand, bounds, kappa, eps, bound, loss, float(switch.after))


class _StepBisection(optx.Bisection):
    """Bisection of the step in which the event function crossed zero (falling, so
    ``flip=True``: positive at the step's start). Unlike Newton -- which cycles on
    the kinks of the minimum over pairs, seen when a falling body lands and
    chatters -- it cannot fail: each iteration halves the bracket, ~30 cheap
    dense-output evaluations per event. It stops on the bracket width alone (the
    event function is a minimum over pairs with values of different units)."""

    def terminate(self, fn, y, args, options, state, tags):
        return jnp.abs(state.lower - state.upper) < self.atol + self.rtol * jnp.abs(y), optx.RESULTS.successful


def _tau(constraints, t, ref):
    """Targets of every static constraint: [0, traj_1(t), traj_2(t), ...]."""
    pos, vel = [jnp.zeros(1)], [jnp.zeros(1)]
    for c in constraints:
        if c.trajectory is not None:
            pos.append(jnp.ravel(c.trajectory.position(t, ref)))
            vel.append(jnp.ravel(c.trajectory.velocity(t, ref)))
    return jnp.concatenate(pos), jnp.concatenate(vel)


class PairState(eqx.Module):
    active: jax.Array  # (P,) float 0/1
    face: jax.Array  # (P,) int
    tbase: jax.Array  # (P, dim) where a sticking node met the instrument, relative to its offset


class EventTargets(eqx.Module):
    """Targets and activity of the superset dofs for one segment."""

    constraints: tuple
    instruments: tuple
    setup: ContactSetup
    pairs: PairState
    static_active: jax.Array  # (n_S,)

    def _pair_dof(self):
        """For each superset dof: the instrument whose active pair constrains it
        (-1: none), that pair's index, and whether it is the normal direction."""
        st = self.setup
        ni = len(self.instruments)
        k = jnp.maximum(jnp.asarray(st.s_cand), 0)
        has = jnp.asarray(st.s_cand) >= 0
        comp = jnp.asarray(st.s_comp)
        inst_pick = -jnp.ones(len(st.S), dtype=jnp.int32)
        pair_pick = jnp.zeros(len(st.S), dtype=jnp.int32)
        normal_pick = jnp.zeros(len(st.S), dtype=bool)
        for i in reversed(range(ni)):  # the lowest instrument index wins
            inst = self.instruments[i]
            p = k * ni + i
            act = (self.pairs.active[p] > 0.5) & has
            axis = inst.axis_j[self.pairs.face[p]]
            stick = inst.friction == "stick"
            normal = axis == comp
            cons = act & (normal | stick)
            inst_pick = jnp.where(cons, i, inst_pick)
            pair_pick = jnp.where(cons, p, pair_pick)
            # a sticking node keeps where it touched in every direction (any face);
            # a frictionless one follows the (axis-aligned) face along its normal
            normal_pick = jnp.where(cons, normal & (not stick), normal_pick)
        return inst_pick, pair_pick, normal_pick

    def active_mask(self):
        inst, _, _ = self._pair_dof()
        return jnp.maximum(self.static_active, (inst >= 0).astype(float))

    def owner(self, n_con):
        inst, _, _ = self._pair_dof()
        static = jnp.maximum(jnp.asarray(self.setup.s_owner), 0)
        return jnp.where(self.static_active > 0.5, static, jnp.where(inst >= 0, n_con + inst, 0))

    def __call__(self, t, ref=None):
        st = self.setup
        pos, vel = _tau(self.constraints, t, ref)
        d_s, v_s = pos[jnp.asarray(st.s_col)], vel[jnp.asarray(st.s_col)]
        inst, p, normal = self._pair_dof()
        comp = jnp.asarray(st.s_comp)
        d_c = jnp.zeros(len(st.S))
        v_c = jnp.zeros(len(st.S))
        for i, ins in enumerate(self.instruments):
            off, doff = ins.offset(t, ref)
            f = self.pairs.face[p]
            n = jnp.asarray(ins.faces_n)[f]  # (n_S, 2)
            c = jnp.asarray(ins.faces_c)[f]
            sigma = jnp.take_along_axis(n, comp[:, None], axis=1)[:, 0]
            d_norm = sigma * c + off[comp] - jnp.asarray(st.s_X)
            d_tan = self.pairs.tbase[p, comp] + off[comp]
            di = jnp.where(normal, d_norm, d_tan)
            sel = inst == i
            d_c = jnp.where(sel, di, d_c)
            v_c = jnp.where(sel, doff[comp], v_c)
        use_static = self.static_active > 0.5
        return jnp.where(use_static, d_s, d_c), jnp.where(use_static, v_s, v_c)


def _pair_geometry(scenario, u, t):
    """Gap (P,), contacted face (P,) of every pair, for displacement u (n_dof,)."""
    st = scenario.contact
    d = scenario.asm.dim
    x = jnp.asarray(scenario.mesh.nodes[st.cand_nodes]) + u.reshape(-1, d)[jnp.asarray(st.cand_nodes)]
    gaps, faces = [], []
    for ins in scenario.instruments:
        g, f = ins.gap(x, t)
        gaps.append(g)
        faces.append(f)
    return jnp.stack(gaps, axis=1).ravel(), jnp.stack(faces, axis=1).ravel()  # p = k * ni + i


def _pair_force(scenario, pairs, lam):
    """Compressive normal force of every pair (P,), from the multipliers (n_dof,)."""
    st = scenario.contact
    d = scenario.asm.dim
    ni = len(scenario.instruments)
    nodes = jnp.repeat(jnp.asarray(st.cand_nodes), ni)
    inst = jnp.tile(jnp.arange(ni), len(st.cand_nodes))
    out = jnp.zeros(len(nodes))
    lam_node = lam.reshape(-1, d)[nodes]  # (P, d)
    for i, ins in enumerate(scenario.instruments):
        n = jnp.asarray(ins.faces_n)[pairs.face]  # outward normal of the face touched
        f = jnp.sum(n * lam_node, axis=1)
        out = jnp.where(inst == i, f, out)
    return out * pairs.active


def simulate_events(material, scenario, K, f, y0, adjoint, throw):
    """The scan over contact segments (see the module docstring). Returns the merged
    outputs over ``scenario.ts``, step counts, switch time and contact-loss times."""
    from .simulate import _lifting_columns

    st = scenario.contact
    d = scenario.asm.dim
    n = scenario.asm.n_dof
    ni = len(scenario.instruments)
    n_con = len(scenario.constraints)
    P = len(st.cand_nodes) * ni
    ts_all = jnp.asarray(np.unique(scenario.ts))
    T = scenario.end_time
    bounds = jnp.asarray(st.bounds)
    su = scenario.su
    fscale = 1.0  # N
    eps_g, eps_f = st.eps_g, 1e-9
    kinks = np.unique(np.concatenate([np.asarray(seg.kinks) for seg in scenario.segments] + [np.zeros(0)]))
    qs = scenario.mode == "quasi-static"
    solver = LinearESDIRK()
    consistent = scenario.mass == "consistent"
    dyn_mass = jnp.asarray(scenario.asm.mass_consistent if consistent else scenario.asm.mass_lumped)
    K_ell = None if qs else scenario.asm.ell(K)
    K_band, M_band = (None, None) if qs else dynamic_bands(scenario.asm, scenario.layout, K, dyn_mass, consistent)

    def static_active_at(t):
        w = jnp.asarray(st.s_window)
        return ((w[:, 0] <= t) & (t < w[:, 1])).astype(float)

    def make_term(pairs, kappa, t_start):
        tm = t_start + 1e-12 * (1.0 + jnp.abs(t_start))
        targets = EventTargets(scenario.constraints, scenario.instruments, st, pairs, static_active_at(tm))
        cact = targets.active_mask()
        free = 1.0 - _scatter(n, jnp.asarray(st.S), cact)
        r = material.E / material.viscosity(kappa)
        common = dict(asm=scenario.asm, K=K, free=free, cdofs=st.S, cactive=cact, owner=targets.owner(n_con),
                      n_owner=n_con + ni, targets=targets, f=f, E=material.E, r=r, c3=material.c3,
                      psi=scenario.psi, su=su, sv=scenario.sv)
        if qs:
            H, g = _lifting_columns(scenario, K, f, free, cact)
            return QuasiStaticTerm(H=H, g=g, rep=np.arange(len(st.S)), **common)
        mfac = scenario.layout.factor(dyn_mass, free) if consistent else None
        c_v = material.c3 + scenario.damping * jnp.sum(material.E)
        return DynamicTerm(mass=dyn_mass, consistent=consistent, layout=scenario.layout, mass_factor=mfac, c_v=c_v,
                           K_ell=K_ell, K_band=K_band, M_band=M_band, **common)

    def outputs_fn(term, pairs):
        def fn(t, y, args):
            out = term.outputs(t, y, args)
            fp = _pair_force(scenario, pairs, out["lam"])
            out["inst_force"] = jax.ops.segment_sum(fp, jnp.tile(jnp.arange(ni), len(st.cand_nodes)), num_segments=ni)
            return out

        return fn

    def event_value(term, pairs, t, y):
        u = y["u"] * su
        gap, _ = _pair_geometry(scenario, u, t)
        out = term.outputs(t, y, None)
        fp = _pair_force(scenario, pairs, out["lam"])
        vals = jnp.where(pairs.active > 0.5, (fp + eps_f) / fscale, (gap + eps_g) / su)
        return vals

    def flip(pairs, t, y, term):
        vals = event_value(term, pairs, t, y)
        hit = vals <= 1e-7
        u = y["u"] * su
        gap, face = _pair_geometry(scenario, u, t)
        activate = hit & (pairs.active < 0.5)
        release = hit & (pairs.active > 0.5)
        # sticking: remember where the node met the instrument, relative to the
        # instrument's offset, in every direction (the tangential ones are used)
        ud = u.reshape(-1, d)[jnp.repeat(jnp.asarray(st.cand_nodes), ni)]
        inst_idx = jnp.tile(jnp.arange(ni), len(st.cand_nodes))
        tb = pairs.tbase
        fc = jnp.where(activate, face, pairs.face)
        for i, ins in enumerate(scenario.instruments):
            off, _ = ins.offset(t)
            tb = jnp.where((activate & (inst_idx == i))[:, None], ud - off[None, :], tb)
        act = jnp.where(activate, 1.0, jnp.where(release, 0.0, pairs.active))
        return PairState(act, fc, tb)

    def per_inst(active):
        return jax.ops.segment_sum(active, jnp.tile(jnp.arange(ni), len(st.cand_nodes)), num_segments=ni)

    # initial contacts: pairs touching at t = 0
    gap0, face0 = _pair_geometry(scenario, jnp.zeros(n), 0.0)
    pairs0 = PairState((gap0 <= eps_g).astype(float), face0, jnp.zeros((P, d)))
    kappa0 = jnp.asarray(float(st.seg_kappa[0]))
    shapes = jax.eval_shape(lambda: outputs_fn(make_term(pairs0, kappa0, 0.0), pairs0)(0.0, y0, None))
    acc0 = jax.tree_util.tree_map(lambda s: jnp.zeros((len(ts_all),) + s.shape, s.dtype), shapes)
    carry0 = dict(
        t=jnp.asarray(0.0), y=y0, pairs=pairs0, kappa=kappa0, done=jnp.asarray(False), acc=acc0,
        had=per_inst(pairs0.active) > 0, t_switch=jnp.asarray(jnp.nan), t_lost=jnp.full(ni, jnp.nan),
        steps=jnp.asarray(0), rejected=jnp.asarray(0), n_events=jnp.asarray(0),
    )

    def body(carry, _):
        def run(c):
            t0 = t_prev = c["t"]
            if len(kinks):
                # an event located on the last step before a kink ends at prevbefore(kink);
                # start after the kink, as diffrax does for jump_ts (else the clipped
                # first step has zero length)
                kk = jnp.asarray(kinks)
                k_near = kk[jnp.argmin(jnp.abs(kk - t0))]
                near = (k_near >= t0) & (k_near - t0 <= 1e-12 * (1.0 + jnp.abs(t0)))
                t0 = jnp.where(near, jnp.nextafter(jnp.nextafter(k_near, jnp.inf), jnp.inf), t0)
            pairs, kappa = c["pairs"], c["kappa"]
            term = make_term(pairs, kappa, t0)
            y = term.equilibrate(c["y"]) if qs else c["y"]
            j = jnp.clip(jnp.searchsorted(bounds, t0, side="right"), 1, len(st.bounds) - 1)
            t1 = bounds[j]
            cond = lambda t, y, args, **kw: jnp.min(event_value(term, pairs, t, y)) if P else 1.0
            ev = diffrax.Event(cond, root_finder=_StepBisection(rtol=0.0, atol=1e-10 * T, flip=True),
                               direction=False)
            ctrl = diffrax.PIDController(rtol=scenario.rtol, atol=scenario.atol)
            if not qs:
                ctrl = QuantisedStepSize(ctrl)
            if len(kinks):
                ctrl = diffrax.ClipStepSizeController(ctrl, jump_ts=jnp.asarray(kinks))
            save_ts = jnp.clip(ts_all, t0, t1)
            saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=save_ts, fn=outputs_fn(term, pairs)),
                                          diffrax.SubSaveAt(t1=True)])
            dt0 = 1e-5 * (t1 - t0) if qs else jnp.minimum(1e-5, 1e-3 * (t1 - t0))
            sol = diffrax.diffeqsolve(term, solver, t0, t1, dt0, y, saveat=saveat, stepsize_controller=ctrl,
                                      max_steps=scenario.max_steps, adjoint=adjoint, event=ev if P else None,
                                      throw=throw)
            out, y_end = sol.ys
            t_end = sol.ts[1][-1]
            y_end = jax.tree_util.tree_map(lambda a: a[-1], y_end)
            last = t_end >= T * (1 - 1e-14)
            keep = (ts_all >= t_prev) & ((ts_all < t_end) | (last & (ts_all <= t_end)))
            acc = jax.tree_util.tree_map(
                lambda a, o: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), o, a), c["acc"], out)
            fired = sol.event_mask if P else jnp.asarray(False)
            new_pairs = jax.lax.cond(fired, lambda: flip(pairs, t_end, y_end, term), lambda: pairs)
            # κ: static schedule at boundaries, contact loss at events
            nxt = jnp.clip(jnp.searchsorted(bounds, t_end, side="right") - 1, 0, len(st.seg_kappa) - 1)
            kap = jnp.minimum(kappa, jnp.asarray(st.seg_kappa)[nxt])
            count = per_inst(new_pairs.active)
            lost = c["had"] & (count == 0) & (per_inst(pairs.active) > 0)
            t_lost = jnp.where(lost, t_end, c["t_lost"])
            t_sw = c["t_switch"]
            if st.loss_instrument >= 0:
                sw = lost[st.loss_instrument] & (kap > 0) & (t_end >= st.loss_after)
                t_sw = jnp.where(sw, t_end, t_sw)
                kap = jnp.where(sw, -1.0, kap)
            t_sw = jnp.where((kap < kappa) & jnp.isnan(t_sw), t_end, t_sw)
            return dict(t=t_end, y=y_end, pairs=new_pairs, kappa=kap, done=last, acc=acc, had=c["had"] | (count > 0),
                        t_switch=t_sw, t_lost=t_lost, steps=c["steps"] + sol.stats["num_steps"],
                        rejected=c["rejected"] + sol.stats["num_rejected_steps"],
                        n_events=c["n_events"] + fired.astype(int))

        return jax.lax.cond(carry["done"], lambda c: c, run, carry), None

    final, _ = jax.lax.scan(body, carry0, None, length=st.max_events)
    final["acc"]["ts"] = ts_all
    return final
