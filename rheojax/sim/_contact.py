r"""Rigid instruments and contact with them.

An :class:`Instrument` is a rigid convex polygon (or a half-plane) that translates
along a piecewise-linear trajectory (or stays fixed). Contact between the body's
boundary nodes and an instrument is a *constraint*, imposed with Lagrange multipliers
and the CSM exactly like the boundary constraints: while a node is in contact, its
displacement along the face normal follows the face,

.. math:: n·u = n·(p(t) - X)  \qquad (+\ t·u \text{ follows the instrument tangentially when sticking}),

and the multiplier is the contact force. A contact *activates* when a node reaches a
face (gap g < -ε_g, the stated penetration tolerance) and *releases* when its
multiplier would pull (compressive normal force < -ε_λ). Between such events the
active set is fixed and the dynamics stay affine; the events are located by diffrax's
event root finder (see :mod:`rheojax.simulate`).

In 3D the same holds with half-spaces and axis-aligned boxes (:func:`box_instrument`).

A *sticking* contact holds every component of the node (it moves with the instrument
from where it touched). A *Coulomb* contact (``friction = μ``) sticks while the
tangential force stays inside the cone, |λ_t| ≤ μ f_n, and slides otherwise: the
tangential dof is then free and carries the force -s μ f_n, s the sliding direction,
with f_n the (constrained) normal multiplier -- a row operation on the equations
(:class:`rheojax.fe._linalg.RowMix`), so each segment stays affine. Stick -> slip is an
event where the cone is left, slip -> stick one where the sliding velocity reverses.
In 3D a slide keeps its direction ŝ between events (so that the segment stays affine)
and a new segment starts, with ŝ along the velocity, where the velocity leaves a cone
of 1° about ŝ: the friction force's direction is right to within that angle (slow
slides keep their direction: see :mod:`rheojax.sim._events`).
A *frictionless* contact constrains the normal component only;
the constraint machinery is dof-wise, which is exact when the face normal is an axis
(±x, ±y or ±z). On a slanted face the node's dofs are rotated into a frame whose axis
is the face normal (:mod:`rheojax.fe._frames`) for as long as the contact lasts, so both
kinds work on faces of any orientation: convex polygons (:func:`polygon_instrument`)
and half-planes / half-spaces. (A node held by a boundary constraint keeps the global
frame: while that constraint is active, a slanted frictionless face does not act on
the node. Slanted frictionless faces need small-strain kinematics.)
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..fe._frames import face_frame
from ..fe._linalg import NodeCoupling, RowMix
from ..mesh._mesh import Mesh
from ._constraints import Constraint, target_vector
from ._instruments import Instrument, has_coulomb
from ._pairs import PairState, Slip
from ._protocol import displacement_scale

__all__ = [
    "ContactSetup",
    "contact_setup",
    "ContactTargets",
    "pair_geometry",
    "pair_force",
    "instrument_totals",
]


# ---------------------------------------------------------------------------------------
# The contact problem of a scenario: which dofs may be constrained, and by what
# ---------------------------------------------------------------------------------------


class ContactSetup(eqx.Module):
    """Static (numpy) description of the contact problem of a scenario.

    The *superset* S holds every dof that may be constrained at some time: those of the
    boundary constraints and all components of the candidate nodes (the nodes that may
    touch an instrument). A pair p = k·n_instruments + i is candidate node k against
    instrument i.
    """

    S: np.ndarray  # superset of dofs that may be constrained, sorted
    s_owner: np.ndarray  # static constraint of each (or -1)
    s_col: np.ndarray  # its column in τ_all(t) (0: zero target)
    s_window: np.ndarray  # (n_S, 2) activity window of the static constraint
    s_cand: np.ndarray  # candidate index of the node (or -1)
    s_comp: np.ndarray
    s_X: np.ndarray  # reference coordinate of the dof
    s_Xn: np.ndarray  # (n_S, dim) reference position of the dof's node
    cand_nodes: np.ndarray
    bounds: np.ndarray  # static segment boundaries (0 ... T; the forcing's kinks among them)
    seg_kappa: np.ndarray  # κ of each static segment (time switch)
    eps_g: float = eqx.field(static=True)
    max_events: int = eqx.field(static=True)
    loss_instrument: int = eqx.field(static=True)  # index of the contact-loss instrument, -1: none
    loss_after: float = eqx.field(static=True, default=0.0)  # losses before this time do not switch
    loss_onset: bool = eqx.field(static=True, default=False)  # switch at the first separation, not the last

    def pair_instrument(self, n_instruments: int) -> Int[Array, " P"]:
        """Instrument index of every pair."""
        return jnp.tile(jnp.arange(n_instruments), len(self.cand_nodes))

    def pair_nodes(self, n_instruments: int) -> Int[Array, " P"]:
        """Node index of every pair."""
        return jnp.repeat(jnp.asarray(self.cand_nodes), n_instruments)

    def static_active(self, t: Float[ArrayLike, ""]) -> Float[Array, " nS"]:
        """1.0 where the superset dof's boundary constraint is active at time t."""
        w = jnp.asarray(self.s_window)
        return ((w[:, 0] <= t) & (t < w[:, 1])).astype(float)


def contact_setup(
    mesh: Mesh,
    constraints: Sequence[Constraint],
    instruments: Sequence[Instrument],
    bounds: np.ndarray,
    seg_kappa: np.ndarray,
    *,
    contact_nodes: np.ndarray | None = None,
    penetration_tol: float | None = None,
    max_events: int | None = None,
    loss_instrument: int = -1,
    loss_after: float = 0.0,
    loss_onset: bool = False,
) -> ContactSetup:
    """The contact problem of a scenario.

    Args:
        bounds, seg_kappa: boundaries (0 ... T) of the static segments and κ on each.
        contact_nodes: nodes that may touch instruments (default: the boundary, less
            nodes fixed in every direction throughout).
        penetration_tol: contact activates at this penetration (m; default 1e-6 of the
            largest prescribed or instrument displacement, see
            :func:`rheojax.sim._protocol.displacement_scale`).
        max_events: bound on contact events (segments) per simulation.
        loss_instrument, loss_after: the instrument whose contact loss switches κ
            (-1: none), and the time before which losses do not switch.
        loss_onset: switch when the first node in contact with that instrument
            separates (criterion "separation-onset"), not when the last one does.
    """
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
    if penetration_tol is None:
        su = displacement_scale(mesh.size, [c.trajectory for c in constraints] + [i.trajectory for i in instruments])
        eps = 1e-6 * su
    else:
        eps = float(penetration_tol)
    n_pairs = len(cand) * len(instruments)
    n_segments = len(bounds) - 1
    # 3D Coulomb friction: a slide also ends where its velocity turns
    # (rheojax.sim._friction.TURN_DEG), many times while a block's vibrations die out
    # (tens of times per pair)
    turns = d == 3 and has_coulomb(instruments)
    per_pair, cap = (80, 5000) if turns else (4, 2000)
    bound = int(max_events) if max_events is not None else int(min(per_pair * n_pairs + 2 * n_segments + 8, cap))
    return ContactSetup(
        S,
        owner,
        col,
        window,
        s_cand,
        S % d,
        mesh.nodes[S // d, S % d] if len(S) else np.zeros(0),
        mesh.nodes[S // d] if len(S) else np.zeros((0, d)),
        cand,
        np.asarray(bounds, float),
        np.asarray(seg_kappa, float),
        eps,
        bound,
        int(loss_instrument),
        float(loss_after),
        bool(loss_onset),
    )


class ContactTargets(eqx.Module):
    """Targets d(t), d'(t) and activity of the superset dofs for one contact segment:
    boundary constraints where they are active, else the instrument a pair touches."""

    constraints: tuple[Constraint, ...]
    instruments: tuple[Instrument, ...]
    setup: ContactSetup
    pairs: PairState
    static_active: Float[Array, " nS"]
    # a time inside the segment: the paths are taken on its linear piece wherever no
    # other ref is given (the forcing's kinks bound the segments; None: the piece at t)
    ref: Float[Array, ""] | None = None

    @property
    def needs_frames(self) -> bool:
        """Whether some instrument's contacts rotate nodal frames (static)."""
        return any(ins.needs_frames for ins in self.instruments)

    def _node_static(self) -> Bool[Array, " nc"]:
        """Whether a boundary constraint is active on some dof of each candidate node."""
        st = self.setup
        has = jnp.asarray(st.s_cand) >= 0
        k = jnp.maximum(jnp.asarray(st.s_cand), 0)
        on = jax.ops.segment_max(self.static_active * has, k, num_segments=len(st.cand_nodes))
        return on > 0.5

    def frame_owner(self) -> Int[Array, " nc"]:
        """For each candidate node, the instrument whose slanted frictionless face it
        presses, and whose frame it takes (the lowest index wins; -1: none, global
        frame). A node under an active boundary constraint keeps the global frame."""
        ni = len(self.instruments)
        nc = len(self.setup.cand_nodes)
        owner = -jnp.ones(nc, dtype=jnp.int32)
        if not self.needs_frames:
            return owner
        free = ~self._node_static()
        for i in reversed(range(ni)):
            inst = self.instruments[i]
            if not inst.needs_frames:
                continue
            p = jnp.arange(nc) * ni + i
            face = self.pairs.face[p]
            slanted = ~jnp.asarray(inst.aligned)[face]
            owner = jnp.where(self.pairs.active[p] & slanted & free, i, owner)
        return owner

    def node_frames(self, n_nodes: int) -> Float[Array, "n dim dim"]:
        """The frame of every node (:mod:`rheojax.fe._frames`): the face frame of the
        slanted frictionless or Coulomb face a node presses (:meth:`frame_owner`),
        else the identity."""
        d = self.instruments[0].dim
        R = self.cand_frames()
        return jnp.broadcast_to(jnp.eye(d), (n_nodes, d, d)).at[jnp.asarray(self.setup.cand_nodes)].set(R)

    def cand_frames(self) -> Float[Array, "nc dim dim"]:
        """:meth:`node_frames` at the candidate nodes."""
        st = self.setup
        ni = len(self.instruments)
        d = self.instruments[0].dim
        nc = len(st.cand_nodes)
        owner = self.frame_owner()
        R = jnp.broadcast_to(jnp.eye(d), (nc, d, d))
        for i, inst in enumerate(self.instruments):
            if not inst.needs_frames:
                continue
            n = jnp.asarray(inst.faces_n)[self.pairs.face[jnp.arange(nc) * ni + i]]
            R = jnp.where((owner == i)[:, None, None], face_frame(n), R)
        return R

    @property
    def has_coulomb(self) -> bool:
        """Whether some instrument has Coulomb friction (static)."""
        return has_coulomb(self.instruments)

    def _acting(self, i: int, k: Int[Array, " nS"], fowner: Int[Array, " nS"]) -> Bool[Array, " nS"]:
        """Whether instrument i's pair with each superset dof's node is active and acts
        on it (a slanted face only through the node's frame; a node in another
        instrument's frame is left alone)."""
        st = self.setup
        inst = self.instruments[i]
        p = k * len(self.instruments) + i
        act = self.pairs.active[p] & (jnp.asarray(st.s_cand) >= 0)
        if inst.needs_frames:
            act = act & ((fowner == i) | jnp.asarray(inst.aligned)[self.pairs.face[p]])
        return act & ((fowner < 0) | (fowner == i))

    def _cand_frame_owner(self) -> Int[Array, " nS"]:
        st = self.setup
        k = jnp.maximum(jnp.asarray(st.s_cand), 0)
        return self.frame_owner()[k] if len(st.cand_nodes) else -jnp.ones(len(st.S), dtype=jnp.int32)

    def pair_dofs(self) -> tuple[Int[Array, " nS"], Int[Array, " nS"], Bool[Array, " nS"]]:
        """For each superset dof: the instrument whose active pair constrains it
        (-1: none), that pair's index, and whether it is the normal direction (in the
        node's frame: the frame's axis along the face normal)."""
        st = self.setup
        ni = len(self.instruments)
        k = jnp.maximum(jnp.asarray(st.s_cand), 0)
        comp = jnp.asarray(st.s_comp)
        fowner = self._cand_frame_owner()
        inst_pick = -jnp.ones(len(st.S), dtype=jnp.int32)
        pair_pick = jnp.zeros(len(st.S), dtype=jnp.int32)
        normal_pick = jnp.zeros(len(st.S), dtype=bool)
        for i in reversed(range(ni)):  # the lowest instrument index wins
            inst = self.instruments[i]
            p = k * ni + i
            act = self._acting(i, k, fowner)
            axis = inst.axis_j[self.pairs.face[p]]
            normal = axis == comp
            cons = act & (normal | inst.friction.holds_tangent(self.pairs.slip[p]))
            inst_pick = jnp.where(cons, i, inst_pick)
            pair_pick = jnp.where(cons, p, pair_pick)
            # a sticking node keeps where it touched in every direction (any face);
            # a frictionless or Coulomb one follows the face along its normal
            normal_pick = jnp.where(cons, normal & (not inst.friction.keeps_contact_point), normal_pick)
        return inst_pick, pair_pick, normal_pick

    def _sliding(
        self, i: int, k: Int[Array, " nS"], comp: Int[Array, " nS"], fowner: Int[Array, " nS"]
    ) -> tuple[Int[Array, " nS"], Int[Array, " nS"], Bool[Array, " nS"]]:
        """For Coulomb instrument i and each superset dof: its pair, the frame axis of
        that pair's face normal, and whether the dof is a tangential one sliding on i."""
        p = k * len(self.instruments) + i
        axis = self.instruments[i].axis_j[self.pairs.face[p]]
        return p, axis, self._acting(i, k, fowner) & (axis != comp) & (self.pairs.slip[p] == Slip.SLIDE)

    def _superset_dofs(self):
        """Per superset dof: its node's candidate index, its component, its node, the
        instrument whose frame the node is in (-1: global) and its axis (global)."""
        st = self.setup
        k = jnp.maximum(jnp.asarray(st.s_cand), 0)
        node = jnp.asarray(st.S) // self.instruments[0].dim
        return k, jnp.asarray(st.s_comp), node, self._cand_frame_owner(), self.dof_axes()

    def slide_dofs(self) -> tuple[Int[Array, " nS"], Float[Array, " nS"], Int[Array, " nS"]]:
        """The sliding Coulomb contacts, per superset dof: the instrument it slides on
        (-1: none), and the row operation that puts the friction force -μ f_n ŝ on a
        sliding node: its tangential row b (axis t_b) gains ``coef`` = μ σ (t_b·ŝ) times
        row ``src``, the node's normal dof a (f_n = σ λ_a; :class:`rheojax.fe._linalg.RowMix`)."""
        st = self.setup
        d = self.instruments[0].dim
        k, comp, node, fowner, axis_s = self._superset_dofs()
        inst_pick = -jnp.ones(len(st.S), dtype=jnp.int32)
        coef = jnp.zeros(len(st.S))
        src = jnp.asarray(st.S)
        for i in reversed(range(len(self.instruments))):
            inst = self.instruments[i]
            if not inst.coulomb:
                continue
            p, axis, sliding = self._sliding(i, k, comp, fowner)
            n = jnp.asarray(inst.faces_n)[self.pairs.face[p]]
            sigma = jnp.sign(jnp.take_along_axis(n, axis[:, None], axis=1)[:, 0])
            inst_pick = jnp.where(sliding, i, inst_pick)
            # the friction force -μ f_n ŝ along this tangential axis t: -μ σ λ_a (t·ŝ)
            along = jnp.sum(axis_s * self.pairs.sdir[p], axis=1)
            coef = jnp.where(sliding, inst.mu * sigma * along, coef)
            src = jnp.where(sliding, node * d + axis, src)
        on = inst_pick >= 0
        return inst_pick, jnp.where(on, coef, 0.0), jnp.where(on, src, jnp.asarray(st.S))

    def damper(self) -> NodeCoupling:
        """The linearised direction of the friction force on sliding nodes (3D).

        Coulomb's force on a node sliding at w (relative to the instrument, in the
        face's plane) is -μ f_n w/|w|; about the slide's direction ŝ it is
        -μ f_n ŝ - ζ (I - ŝŝᵀ) w to first order, with ζ = μ f_n / |w| frozen where ŝ
        was set (:attr:`PairState.sdamp`). The second term, a damper on the velocity
        across ŝ, lets the force follow a turning velocity within a segment, which
        keeps the segment affine. On the tangential dofs k, l of a node (frame axes
        t_k, s_k = t_k·ŝ): C_kk = ζ (1 - s_k²), C_kl = -ζ s_k s_l."""
        st = self.setup
        d = self.instruments[0].dim
        k, comp, node, fowner, axis_s = self._superset_dofs()
        S = jnp.asarray(st.S)
        diag = jnp.zeros(len(st.S))
        off = jnp.zeros(len(st.S))
        partner = S
        for i in reversed(range(len(self.instruments))):
            inst = self.instruments[i]
            if not inst.coulomb:
                continue
            p, axis, sliding = self._sliding(i, k, comp, fowner)
            other = jnp.clip(3 - axis - comp, 0, d - 1)  # the node's other tangential axis (d = 3)
            s_k = jnp.sum(axis_s * self.pairs.sdir[p], axis=1)
            axis_o = self.dof_axes_of(other)
            s_l = jnp.sum(axis_o * self.pairs.sdir[p], axis=1)
            z = self.pairs.sdamp[p]
            diag = jnp.where(sliding, z * (1.0 - s_k**2), diag)
            off = jnp.where(sliding, -z * s_k * s_l, off)
            partner = jnp.where(sliding, node * d + other, partner)
        return NodeCoupling(S, diag, off, partner)

    def dof_axes_of(self, comp: Int[Array, " nS"]) -> Float[Array, "nS dim"]:
        """Axis ``comp`` of each superset dof's node frame, in global coordinates."""
        if not self.needs_frames:
            return jnp.eye(self.instruments[0].dim)[comp]
        Rn = self.cand_frames()[jnp.maximum(jnp.asarray(self.setup.s_cand), 0)]  # (n_S, d, d)
        return jnp.take_along_axis(Rn, comp[:, None, None], axis=2)[:, :, 0]

    def dof_axes(self) -> Float[Array, "nS dim"]:
        """Each superset dof's axis in global coordinates: a column of its node's frame
        (:meth:`cand_frames`; the coordinate axis where no frame is needed)."""
        return self.dof_axes_of(jnp.asarray(self.setup.s_comp))

    def row_mix(self) -> tuple[RowMix, Float[Array, " nS"]]:
        """:meth:`slide_dofs` as the row operation on the superset dofs, and the
        superset dofs that slide (1.0)."""
        inst, coef, src = self.slide_dofs()
        return RowMix(jnp.asarray(self.setup.S), coef, src), (inst >= 0).astype(float)

    def active_mask(self) -> Float[Array, " nS"]:
        inst, _, _ = self.pair_dofs()
        return jnp.maximum(self.static_active, (inst >= 0).astype(float))

    def owner(self, n_con: int) -> Int[Array, " nS"]:
        """Constraint (0..n_con-1) or instrument (n_con + i) each superset dof reports to
        (a sliding Coulomb dof: its instrument)."""
        inst, _, _ = self.pair_dofs()
        if self.has_coulomb:
            slide_inst, _, _ = self.slide_dofs()
            inst = jnp.where(slide_inst >= 0, slide_inst, inst)
        static = jnp.maximum(jnp.asarray(self.setup.s_owner), 0)
        return jnp.where(self.static_active > 0.5, static, jnp.where(inst >= 0, n_con + inst, 0))

    def __call__(
        self, t: Float[ArrayLike, ""], ref: Float[ArrayLike, ""] | None = None
    ) -> tuple[Float[Array, " nS"], Float[Array, " nS"]]:
        """Targets (position, velocity) of the superset dofs, in the nodes' frames: a
        frictionless normal dof follows its face, σ n·u = σ (c + n·o(t) - n·X) with
        σ = the sign of n along the dof's axis (for an axis-aligned face simply
        u_a = σ c + o_a - X_a); a sticking dof stays where it touched, relative to the
        instrument's offset o(t). A sliding Coulomb dof is not constrained; its target
        velocity is its instrument's along its axis (for :meth:`damper`)."""
        st = self.setup
        ref = self.ref if ref is None else ref
        pos, vel = target_vector(self.constraints, range(len(self.constraints)), t, ref)
        d_s, v_s = pos[jnp.asarray(st.s_col)], vel[jnp.asarray(st.s_col)]
        inst, p, normal = self.pair_dofs()
        comp = jnp.asarray(st.s_comp)
        Xn = jnp.asarray(st.s_Xn)
        d_c = jnp.zeros(len(st.S))
        v_c = jnp.zeros(len(st.S))
        # a held tangential dof: its axis (in a node's frame, the frame's) of where it stuck
        axis_s = self.dof_axes()
        for i, ins in enumerate(self.instruments):
            off, doff = ins.offset(t, ref)
            f = self.pairs.face[p]
            n = jnp.asarray(ins.faces_n)[f]  # (n_S, dim)
            c = jnp.asarray(ins.faces_c)[f]
            sigma = jnp.sign(jnp.take_along_axis(n, comp[:, None], axis=1)[:, 0])
            d_norm = sigma * (c + n @ off - jnp.sum(n * Xn, axis=1))
            d_tan = jnp.sum(axis_s * (self.pairs.tbase[p] + off), axis=1)
            v_tan = axis_s @ doff
            sel = inst == i
            d_c = jnp.where(sel, jnp.where(normal, d_norm, d_tan), d_c)
            v_c = jnp.where(sel, jnp.where(normal, sigma * (n @ doff), v_tan), v_c)
        if self.has_coulomb:  # a sliding dof: the velocity of its instrument along its axis
            slide_inst, _, _ = self.slide_dofs()
            for i, ins in enumerate(self.instruments):
                if ins.coulomb:
                    _, doff = ins.offset(t, ref)
                    v_c = jnp.where(slide_inst == i, axis_s @ doff, v_c)
        use_static = self.static_active > 0.5
        return jnp.where(use_static, d_s, d_c), jnp.where(use_static, v_s, v_c)


def pair_geometry(
    setup: ContactSetup,
    instruments: Sequence[Instrument],
    nodes: Float[np.ndarray, "n dim"],
    u: Float[Array, " ndof"],
    t: Float[ArrayLike, ""],
    ref: Float[ArrayLike, ""] | None = None,
) -> tuple[Float[Array, " P"], Int[Array, " P"]]:
    """Gap and contacted face of every pair, for displacement u (n_dof,) of a body
    with reference ``nodes`` (n, dim); the instruments' paths on the piece holding
    ``ref`` (default t)."""
    d = nodes.shape[1]
    x = jnp.asarray(nodes[setup.cand_nodes]) + u.reshape(-1, d)[jnp.asarray(setup.cand_nodes)]
    gaps, faces = [], []
    for ins in instruments:
        g, f = ins.gap(x, t, ref)
        gaps.append(g)
        faces.append(f)
    return jnp.stack(gaps, axis=1).ravel(), jnp.stack(faces, axis=1).ravel()  # p = k * ni + i


def pair_force(
    setup: ContactSetup, instruments: Sequence[Instrument], pairs: PairState, lam: Float[Array, " ndof"], dim: int
) -> Float[Array, " P"]:
    """Compressive normal force of every pair, from the multipliers (n_dof,)."""
    ni = len(instruments)
    inst = setup.pair_instrument(ni)
    out = jnp.zeros(len(setup.cand_nodes) * ni)
    lam_node = lam.reshape(-1, dim)[setup.pair_nodes(ni)]  # (P, d)
    for i, ins in enumerate(instruments):
        n = jnp.asarray(ins.faces_n)[pairs.face]  # outward normal of the face touched
        f = jnp.sum(n * lam_node, axis=1)
        out = jnp.where(inst == i, f, out)
    return jnp.where(pairs.active, out, 0.0)


def instrument_totals(setup: ContactSetup, values: Float[Array, " P"], n_instruments: int) -> Float[Array, " ni"]:
    """Per-instrument sums of a per-pair quantity (forces, active counts)."""
    return jax.ops.segment_sum(values, setup.pair_instrument(n_instruments), num_segments=n_instruments)
