"""The contact state of every pair (candidate node, instrument), changed only at events.

A pair p = k·n_instruments + i is candidate node k against instrument i. Between events
the state is constant, so each contact segment's vector field is affine; the event loop
(:mod:`rheojax.sim._events`) carries it from segment to segment.
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = ["Slip", "PairState"]


class Slip(enum.IntEnum):
    """The tangential state of a Coulomb pair in contact (stored as an integer array)."""

    STICK = 0
    """Inside the friction cone: the node moves with the instrument tangentially."""
    SLIDE = 1
    """On the cone: the tangential dofs are free and carry the friction force."""
    HELD = 2
    """Sticking without the cone: no Coulomb state is consistent at this instant (a slide
    would move against its own friction force either way), so the pair sticks until
    the next event that is not such a flip (:func:`rheojax.sim._friction.coulomb_flip`)."""


class PairState(eqx.Module):
    """Contact state of every pair.

    Attributes:
        active: the node is in contact with the instrument.
        face: the instrument face it touches.
        tbase: where a sticking node met the instrument (or stopped sliding on it),
            relative to the instrument's offset, (P, dim).
        slip: :class:`Slip` of a Coulomb pair.
        sdir: the sliding direction (unit, tangent to the face, global), (P, dim).
        onset: when the pair's current slide began.
        turned: that slide's direction was reversed at its onset.
        sdamp: dynamic 3D slides: the damping ζ = μ f_n / |w| (N s/m) of the linearised
            friction direction, set with ``sdir`` (0: none).
        aimed: 3D slides: the velocity was still off the direction set again and again
            at one instant; the slide then keeps its direction until the velocity turns
            from its own direction at that instant, ``wdir`` (unit, global).
        reaims: how often the direction was set again at the instant ``onset``.
        gap0: an inactive pair released while penetrating (by the constraint's
            integration error, which may exceed ε_g): the gap then (m, ≤ 0), from which
            its activation is measured, so that it is not activated again at the same
            instant; 0 otherwise.
    """

    active: Bool[Array, " P"]
    face: Int[Array, " P"]
    tbase: Float[Array, "P dim"]
    slip: Int[Array, " P"]
    sdir: Float[Array, "P dim"]
    onset: Float[Array, " P"]
    turned: Bool[Array, " P"]
    sdamp: Float[Array, " P"]
    aimed: Bool[Array, " P"]
    wdir: Float[Array, "P dim"]
    reaims: Int[Array, " P"]
    gap0: Float[Array, " P"]

    @classmethod
    def start(cls, active: Bool[ArrayLike, " P"], face: Int[ArrayLike, " P"], dim: int) -> PairState:
        """Pairs in contact where ``active`` (sticking or frictionless), touching
        ``face``, with no slide and no history."""
        a = jnp.asarray(active, dtype=bool)
        P = a.shape[0]
        z, zv, no = jnp.zeros(P), jnp.zeros((P, dim)), jnp.zeros(P, dtype=bool)
        n0 = jnp.zeros(P, dtype=int)
        return cls(a, jnp.asarray(face), zv, n0 + Slip.STICK, zv, jnp.full(P, -jnp.inf), no, z, no, zv, n0, z)
