r"""Friction between the body and an instrument: the laws as types, and the events of
Coulomb friction.

A face holds a node it touches along its normal (the node follows the face) and, by its
law, tangentially:

- :class:`Frictionless`: not at all;
- :class:`Stick`: in every direction, from where the node touched;
- :class:`Coulomb`: while the tangential force stays inside the cone |λ_t| ≤ μ f_n, and
  not beyond it, where the tangential dofs are free and carry the friction force
  -μ f_n ŝ (ŝ the sliding direction; a row operation on the equations,
  :class:`rheojax.fe._linalg.RowMix`, keeps each segment affine).

Coulomb events (values that end a contact segment where they reach zero, per pair):
the cone margin (μ f_n - |λ_t| + ε_λ)/s_F of a sticking pair, and of a sliding one its
velocity along its direction, ŝ·w/s_v + 1e-9 (w: the node's velocity relative to the
instrument, in the face's plane). In 3D a slide keeps its direction between events;
it ends where its velocity leaves a cone of ``TURN_DEG`` about ŝ, with a margin
(``TURN_FLOOR``) in a velocity unit, so that a node whose direction wanders slowly
does not end a segment each degree; with the dynamic mode's damper
(:meth:`rheojax.sim._contact.ContactTargets.damper`) also where the force it adds
across ŝ leaves that cone. :func:`coulomb_flip` says what a pair becomes at its event.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._pairs import PairState, Slip

__all__ = [
    "AbstractFriction",
    "Frictionless",
    "Stick",
    "Coulomb",
    "friction_from",
    "TURN_DEG",
    "TURN_FLOOR",
    "REAIMS",
    "CoulombValues",
    "CoulombEvents",
    "norms",
]

# 3D Coulomb friction: a slide keeps its direction until its velocity leaves a cone of
# this half-angle (degrees) about it; the friction force's direction errs by less
TURN_DEG = 1.0
# ... once it is faster than ~TURN_FLOOR / (1 - cos TURN_DEG) velocity units (quasi-static,
# dynamic; see CoulombEvents.values)
TURN_FLOOR = (1e-6, 1e-4)
# ... and turns at most this often at one instant (see coulomb_flip)
REAIMS = 10


class AbstractFriction(eqx.Module):
    """How a face holds a node it touches, tangentially (see the module docstring)."""

    name: ClassVar[str]
    # the node keeps where it touched in every direction (its normal dof too)
    keeps_contact_point: ClassVar[bool] = False
    # only the normal direction may be constrained: a slanted face needs the node's
    # dofs in a frame whose axis is the face normal (rheojax.fe._frames)
    normal_only: ClassVar[bool] = True

    @abc.abstractmethod
    def holds_tangent(self, slip: Int[Array, " n"]) -> Bool[Array, " n"] | bool:
        """Whether a node in contact with :class:`Slip` ``slip`` is held tangentially."""


class Frictionless(AbstractFriction):
    """No tangential force: the node slides freely along the face."""

    name: ClassVar[str] = "frictionless"

    def holds_tangent(self, slip: Int[Array, " n"]) -> bool:
        return False


class Stick(AbstractFriction):
    """No slip: the node moves with the instrument from where it touched."""

    name: ClassVar[str] = "stick"
    keeps_contact_point: ClassVar[bool] = True
    normal_only: ClassVar[bool] = False

    def holds_tangent(self, slip: Int[Array, " n"]) -> bool:
        return True


class Coulomb(AbstractFriction):
    """Coulomb friction with coefficient ``mu``: stick inside the cone, slide on it."""

    mu: float = eqx.field(static=True)
    name: ClassVar[str] = "coulomb"

    def __check_init__(self):
        if not (np.isfinite(self.mu) and self.mu >= 0):
            raise ValueError(f"the friction coefficient must be finite and >= 0, got {self.mu}")

    def holds_tangent(self, slip: Int[Array, " n"]) -> Bool[Array, " n"]:
        return slip != Slip.SLIDE


def friction_from(friction: AbstractFriction | str | float) -> AbstractFriction:
    """A friction law from its name (``"frictionless"``, ``"stick"``) or a Coulomb
    coefficient μ (a number ≥ 0; scenario files and the instrument constructors)."""
    if isinstance(friction, AbstractFriction):
        return friction
    if isinstance(friction, str) and friction in (Frictionless.name, Stick.name):
        return Frictionless() if friction == Frictionless.name else Stick()
    if isinstance(friction, (int, float, np.number)) and not isinstance(friction, bool):
        return Coulomb(float(friction))
    raise ValueError(f"friction must be frictionless | stick | a Coulomb coefficient (a number >= 0), got {friction!r}")


def norms(v: Float[Array, "P d"]) -> Float[Array, " P"]:
    """Row norms with a finite derivative at zero (sqrt's is infinite there, and zero
    tangential forces and velocities are common: every pair not in Coulomb contact)."""
    s = jnp.sum(v**2, axis=1)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def _unit(v: Float[Array, "P d"], nv: Float[Array, " P"]) -> Float[Array, "P d"]:
    return v / jnp.where(nv > 0, nv, 1.0)[:, None]


class CoulombValues(eqx.Module):
    """Per pair, the Coulomb event values at one instant, and what they are made of.

    Attributes:
        stick, sliding: the pair is in Coulomb contact and sticks / slides.
        cone: (μ f_n - |λ_t| + ε_λ)/s_F, the cone margin.
        vel: ŝ·w/s_v + 1e-9, a slide's velocity along its direction.
        veer: 3D, (ŝ·w - cos(TURN_DEG)|w|)/v_ref + floor: where the velocity leaves the
            cone about ŝ (None in 2D); veer_w: the same about ``PairState.wdir``.
        aim: with the damper, (tan(TURN_DEG) μ f_n - ζ|w_⊥| + ε_λ)/s_F (None without).
        lt, lt_norm: the tangential force on the body and its norm.
        w, w_norm: the sliding velocity relative to the instrument and its norm.
        along: ŝ·w.
        fn: the compressive normal force; mu: the pair's friction coefficient.
    """

    stick: Bool[Array, " P"]
    sliding: Bool[Array, " P"]
    cone: Float[Array, " P"]
    vel: Float[Array, " P"]
    veer: Float[Array, " P"] | None
    veer_w: Float[Array, " P"] | None
    aim: Float[Array, " P"] | None
    lt: Float[Array, "P d"]
    lt_norm: Float[Array, " P"]
    w: Float[Array, "P d"]
    w_norm: Float[Array, " P"]
    along: Float[Array, " P"]
    fn: Float[Array, " P"]
    mu: Float[Array, " P"]

    def smallest(self, base: Float[Array, " P"], pairs: PairState) -> Float[Array, " P"]:
        """Per pair, the smallest of its values and ``base`` (gap or normal force)."""
        slide = jnp.minimum(base, self.vel)
        if self.veer is not None:
            assert self.veer_w is not None
            slide = jnp.minimum(slide, jnp.where(pairs.aimed, self.veer_w, self.veer))
        if self.aim is not None:
            slide = jnp.minimum(slide, self.aim)
        return jnp.where(self.stick, jnp.minimum(base, self.cone), jnp.where(self.sliding, slide, base))


class CoulombEvents(eqx.Module):
    """The constants of the Coulomb events of one simulation.

    Attributes:
        eps_f, fscale: the force margin ε_λ and unit s_F (N).
        sv: the velocity unit of ``vel`` (m/s).
        v_ref, floor: the velocity unit of the turn criteria and their margin in it:
            s_u/T quasi-static, ψ s_u dynamic (elastic vibrations make slow slides
            wobble, e.g. a corner of a resting block).
        dim: 2 or 3.
        damped: sliding nodes carry the damper of the linearised friction direction.
    """

    eps_f: float = eqx.field(static=True)
    fscale: float = eqx.field(static=True)
    sv: float = eqx.field(static=True)
    v_ref: float = eqx.field(static=True)
    floor: float = eqx.field(static=True)
    dim: int = eqx.field(static=True)
    damped: bool = eqx.field(static=True)

    @property
    def slide_floor(self) -> float:
        """The speed (m/s) below which a slide's direction is not followed, and the
        least speed of the damper's ζ = μ f_n / |w|."""
        return self.floor * self.v_ref

    def values(
        self,
        pairs: PairState,
        coulomb: Bool[Array, " P"],
        mu: Float[Array, " P"],
        normal: Float[Array, "P d"],
        fn: Float[Array, " P"],
        lam_node: Float[Array, "P d"],
        vrel: Float[Array, "P d"],
    ) -> CoulombValues:
        """The values of every pair from its face's outward ``normal``, normal force
        ``fn``, the multipliers at its node and its node's velocity relative to the
        instrument (``coulomb``: the pair's instrument has Coulomb friction)."""
        d = self.dim
        n_out = normal / jnp.linalg.norm(normal, axis=1, keepdims=True)
        proj = jnp.eye(d)[None] - n_out[:, :, None] * n_out[:, None, :]  # onto the face's tangent plane
        lt = jnp.einsum("pij,pj->pi", proj, lam_node)  # tangential force on the body (P, d)
        w = jnp.einsum("pij,pj->pi", proj, vrel)  # sliding velocity relative to the instrument
        lt_norm, w_norm = norms(lt), norms(w)
        along = jnp.sum(pairs.sdir * w, axis=1)
        on = coulomb & pairs.active
        cone = (mu * fn - lt_norm + self.eps_f) / self.fscale
        vel = along / self.sv + 1e-9
        cos_turn = np.cos(np.deg2rad(TURN_DEG))
        veer = veer_w = aim = None
        if d == 3 and TURN_DEG > 0:
            veer = (along - cos_turn * w_norm) / self.v_ref + self.floor
            veer_w = (jnp.sum(pairs.wdir * w, axis=1) - cos_turn * w_norm) / self.v_ref + self.floor
        if self.damped and TURN_DEG > 0:
            w_perp = norms(w - along[:, None] * pairs.sdir)
            aim = (np.tan(np.deg2rad(TURN_DEG)) * mu * fn - pairs.sdamp * w_perp + self.eps_f) / self.fscale
        return CoulombValues(
            stick=on & (pairs.slip == Slip.STICK),
            sliding=on & (pairs.slip == Slip.SLIDE),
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
            fn=fn,
            mu=mu,
        )

    def flip(
        self,
        pairs: PairState,
        now: CoulombValues,
        start: CoulombValues,
        crossed,
        release: Bool[Array, " P"],
        past: Bool[Array, ""],
        t: Float[Array, ""],
    ) -> tuple[PairState, Bool[Array, " P"]]:
        """What the Coulomb pairs become at an event at ``t`` (``now``: their values
        there; ``start``: at the segment's start; ``crossed(v, v0)``: a value reached its
        threshold; ``release``: pairs that let go; ``past``: the segment did not run),
        and which pairs stick again (their contact point is to be set anew).

        A sticking pair that left the cone slides, against its stick force (so the
        friction force is continuous); a sliding one whose velocity reversed sticks
        (:func:`_reversals`); in 3D one whose velocity left the cone about its
        direction turns (:func:`_veers`)."""
        to_slip = now.stick & crossed(now.cone, start.cone) & (now.lt_norm > now.mu * now.fn) & ~release
        at_onset = past & (jnp.abs(t - pairs.onset) <= 1e-9 * (1.0 + jnp.abs(t)))
        restick, fresh, turn, hold = _reversals(pairs, now, start, crossed, release, at_onset)
        reorient, disarm = self._veers(pairs, now, start, crossed, release, restick, at_onset)
        sdir = jnp.where(to_slip[:, None], -_unit(now.lt, now.lt_norm), pairs.sdir)
        sdir = jnp.where((turn | reorient)[:, None], _unit(now.w, now.w_norm), sdir)
        sdamp = pairs.sdamp
        if self.damped:  # ζ = μ f_n / |w| where the direction is set (|w| at least the floor)
            zeta = now.mu * jnp.maximum(now.fn, 0.0) / jnp.maximum(now.w_norm, self.slide_floor)
            sdamp = jnp.where(to_slip | turn | reorient, zeta, sdamp)
        unhold = ~past & (pairs.slip == Slip.HELD)
        slip = jnp.where(to_slip, Slip.SLIDE, pairs.slip)
        slip = jnp.where(hold, Slip.HELD, jnp.where((restick & ~fresh) | unhold, Slip.STICK, slip))
        # a slide that begins keeps the direction of its stick force at this instant;
        # one that turned at its onset may turn again
        reaims = jnp.where(reorient, jnp.where(at_onset, pairs.reaims + 1, 1), pairs.reaims)
        new = eqx.tree_at(
            lambda p: (p.slip, p.sdir, p.onset, p.turned, p.sdamp, p.aimed, p.wdir, p.reaims),
            pairs,
            (
                slip,
                sdir,
                jnp.where(to_slip | turn | reorient, t, pairs.onset),
                jnp.where(turn, True, jnp.where(to_slip, False, pairs.turned)),
                sdamp,
                jnp.where(to_slip | turn | restick | reorient, False, jnp.where(disarm, True, pairs.aimed)),
                jnp.where(disarm[:, None], _unit(now.w, now.w_norm), pairs.wdir),
                jnp.where(to_slip, REAIMS, jnp.where(turn, 0, reaims)),
            ),
        )
        return new, restick & ~turn

    def _veers(self, pairs, now: CoulombValues, start: CoulombValues, crossed, release, restick, at_onset):
        """3D: (reorient, disarm) -- slides whose velocity left the cone about their
        direction take the velocity's direction (a turn of more than 90° is a reversal,
        :func:`_reversals`).

        A slide's velocity may jump with its direction (quasi-static slides, whose
        velocity follows the equilibrium of the friction forces), so that a direction
        set at an instant is off the velocity at once. A slide that turned or reversed
        (e.g. at a kink of the instrument's path, where the forcing dominates and the
        iteration s <- w(s) converges in a few) turns again at the same instant, up to
        ``REAIMS`` times; a slide that begins keeps the direction of its stick force
        (many nodes that start sliding together need not converge). Then the direction
        is kept (``disarm``: the pair is "aimed"), and the slide turns next where its
        velocity turns from its own direction at that instant (``wdir``)."""
        no = jnp.zeros_like(restick)
        if now.veer is None:
            return no, no
        assert now.veer_w is not None and start.veer is not None and start.veer_w is not None
        veered = jnp.where(pairs.aimed, crossed(now.veer_w, start.veer_w), crossed(now.veer, start.veer))
        if now.aim is not None:
            assert start.aim is not None
            veered = veered | crossed(now.aim, start.aim)
        want = now.sliding & veered & (now.along > 0) & ~restick & ~release
        again = at_onset & (pairs.reaims >= REAIMS)
        return want & ~again, want & again


def _reversals(pairs: PairState, now: CoulombValues, start: CoulombValues, crossed, release, at_onset):
    """(restick, fresh, turn, hold): slides whose velocity reversed, and what they do.

    A slide whose velocity reversed sticks (``restick``). One that reverses the moment
    it begins (``fresh``) moves against its friction force: it slides the way it moves
    instead (``turn``; Coulomb's law, the friction force jumping by up to 2 μ f_n, e.g.
    for a tangential force of ~0 whose sign is noise). If that reverses at once too, no
    Coulomb state is consistent (the cone is left, yet either slide runs against its
    friction: a normal force that vanishes under a large μ), and the pair is held as a
    sticking contact (``hold``, :attr:`Slip.HELD`, no cone) until the next event that
    is not such a flip."""
    restick = now.sliding & crossed(now.vel, start.vel) & (now.along < 0) & ~release
    fresh = restick & at_onset
    return restick, fresh, fresh & ~pairs.turned, fresh & pairs.turned
