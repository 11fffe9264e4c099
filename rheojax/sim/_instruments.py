r"""Rigid instruments: convex polygons (2D), axis-aligned boxes (3D) and half-planes /
half-spaces, translated along piecewise-linear trajectories, each with a friction law
(:mod:`rheojax.sim._friction`). Contact with them is :mod:`rheojax.sim._contact`."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..fe._frames import is_axis_aligned
from ._friction import AbstractFriction, Coulomb, friction_from
from ._protocol import Trajectory

__all__ = [
    "Instrument",
    "polygon_instrument",
    "square",
    "rectangle_instrument",
    "box_instrument",
    "halfplane",
    "halfspace",
    "has_coulomb",
]


class Instrument(eqx.Module):
    """A rigid convex polygon (``vertices``, counter-clockwise, reference position), an
    axis-aligned box (3D), or a half-plane / half-space (``normal`` pointing out of the
    instrument, ``point`` on its surface), translated by ``trajectory`` (values
    (K, dim), metres; None: fixed).

    Attributes:
        name: label (forces are reported under it).
        friction: the friction law (:mod:`rheojax.sim._friction`; the constructors take
            ``"frictionless"``, ``"stick"`` or a Coulomb coefficient μ).
        faces_n: outward unit normals of the faces, (F, 2).
        faces_c: face offsets: a point x is on the outer side of face f if
            n_f · x > c_f, (F,).
    """

    name: str = eqx.field(static=True)
    friction: AbstractFriction
    faces_n: np.ndarray
    faces_c: np.ndarray
    vertices: np.ndarray | None
    trajectory: Trajectory | None
    # whether each face normal is a coordinate axis (static: known where faces_n is traced)
    aligned: tuple[bool, ...] = eqx.field(static=True, default=())

    def __post_init__(self):
        if not self.aligned:
            self.aligned = tuple(bool(a) for a in is_axis_aligned(self.faces_n))

    def __check_init__(self):
        if not isinstance(self.friction, AbstractFriction):
            raise TypeError(f"instrument {self.name!r}: friction must be a friction law, got {self.friction!r}")
        d = np.asarray(self.faces_n).shape[1]
        if (
            self.trajectory is not None
            and np.asarray(self.trajectory.values).reshape(len(self.trajectory.times), -1).shape[1] != d
        ):
            raise ValueError(
                f"instrument {self.name!r}: the trajectory needs (K, {d}) values (a displacement per axis)"
            )

    @property
    def dim(self) -> int:
        return int(jnp.shape(self.faces_n)[1])  # a shape: fine under tracing too

    @property
    def kinks(self) -> np.ndarray:
        return np.zeros(0) if self.trajectory is None else self.trajectory.kinks

    @property
    def axis(self) -> np.ndarray:
        """Constrained component (0 = x, 1 = y) of each face."""
        return np.argmax(np.abs(np.asarray(self.faces_n)), axis=1)

    @property
    def axis_j(self) -> Int[Array, " F"]:
        """Constrained component of each face (traceable)."""
        return jnp.argmax(jnp.abs(jnp.asarray(self.faces_n)), axis=1)

    @property
    def coulomb(self) -> bool:
        """Coulomb friction (stick inside the cone, slide outside)."""
        return isinstance(self.friction, Coulomb)

    @property
    def mu(self) -> float:
        """The Coulomb friction coefficient (0 for the other laws)."""
        return self.friction.mu if isinstance(self.friction, Coulomb) else 0.0

    @property
    def needs_frames(self) -> bool:
        """Whether its contacts rotate the nodes they press (:mod:`rheojax.fe._frames`):
        a face whose normal is not an axis, under a law that constrains the normal
        direction alone."""
        return self.friction.normal_only and not all(self.aligned)

    @property
    def moving(self) -> bool:
        return self.trajectory is not None and bool(np.any(self.trajectory.values != 0))

    def offset(
        self, t: Float[ArrayLike, ""], ref: Float[ArrayLike, ""] | None = None
    ) -> tuple[Float[Array, " dim"], Float[Array, " dim"]]:
        """Translation (dim,) and velocity (dim,) at time t."""
        if self.trajectory is None:
            z = jnp.zeros(self.dim)
            return z, z
        return jnp.ravel(self.trajectory.position(t, ref)), jnp.ravel(self.trajectory.velocity(t, ref))

    def offset_np(self, t: Float[ArrayLike, ...]) -> Float[np.ndarray, "... dim"]:
        if self.trajectory is None:
            return np.zeros(np.shape(t) + (self.dim,))
        return self.trajectory.position_np(t).reshape(np.shape(t) + (self.dim,))

    def face_distances(
        self, x: Float[Array, "*n dim"], t: Float[ArrayLike, ""], ref: Float[ArrayLike, ""] | None = None
    ) -> Float[Array, "*n F"]:
        """Signed distance of points x (..., dim) to every face's plane, (..., F)."""
        off, _ = self.offset(t, ref)
        n = jnp.asarray(self.faces_n)
        c = jnp.asarray(self.faces_c) + n @ off
        return jnp.einsum("...d,fd->...f", x, n) - c

    def gap(
        self, x: Float[Array, "*n dim"], t: Float[ArrayLike, ""], ref: Float[ArrayLike, ""] | None = None
    ) -> tuple[Float[Array, "*n"], Int[Array, "*n"]]:
        """Signed distance from the instrument (positive outside; for a convex
        polygon: the largest face distance) and the index of that face."""
        d = self.face_distances(x, t, ref)
        return jnp.max(d, axis=-1), jnp.argmax(d, axis=-1)

    def outline(self, t: float | Float[ArrayLike, ""]) -> np.ndarray | None:
        """Polygon vertices at time t (for plots), None for a half-plane (and in 3D)."""
        if self.vertices is None or self.dim != 2:
            return None
        return np.asarray(self.vertices) + self.offset_np(np.asarray(t, dtype=float))


def _friction(name: str, friction: AbstractFriction | str | float) -> AbstractFriction:
    try:
        return friction_from(friction)
    except ValueError as e:
        raise ValueError(f"instrument {name!r}: {e}") from None


def _polygon(name, vertices, trajectory, friction) -> Instrument:
    v = np.asarray(vertices, dtype=float)
    area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    if area < 0:
        v = v[::-1]
    e = np.roll(v, -1, axis=0) - v
    if abs(area) <= 1e-12 * max(np.abs(v).max(), 1e-300) ** 2 or np.any(np.linalg.norm(e, axis=1) == 0):
        raise ValueError(f"instrument {name!r}: the polygon is degenerate (zero area or repeated vertices)")
    n = np.c_[e[:, 1], -e[:, 0]]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    c = np.einsum("fd,fd->f", n, v)
    # convexity: every vertex inside every face's half-plane
    if np.any(v @ n.T - c[None] > 1e-12 * np.abs(v).max()):
        raise ValueError(f"instrument {name!r}: the polygon must be convex")
    return Instrument(name, faces_n=n, faces_c=c, vertices=v, trajectory=trajectory, friction=_friction(name, friction))


def polygon_instrument(
    name: str,
    vertices: ArrayLike | Sequence[Sequence[float]],
    *,
    trajectory: Trajectory | None = None,
    friction: AbstractFriction | str | float = "frictionless",
) -> Instrument:
    """A rigid convex polygon (2D) with the given vertices (either orientation), at its
    reference position (frictionless or sticking, edges of any orientation)."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
        raise ValueError(f"instrument {name!r}: vertices must be at least three [x, y] points, got shape {v.shape}")
    return _polygon(name, v, trajectory, friction)


def rectangle_instrument(
    name: str,
    center: ArrayLike | Sequence[float],
    width: float,
    height: float,
    *,
    trajectory: Trajectory | None = None,
    friction: AbstractFriction | str | float = "frictionless",
) -> Instrument:
    """An axis-aligned rectangle centred at ``center``."""
    if not (width > 0 and height > 0):
        raise ValueError(f"instrument {name!r}: width and height must be > 0")
    cx, cy = (float(v) for v in np.asarray(center, dtype=float))
    w, h = width / 2, height / 2
    return _polygon(
        name, [(cx - w, cy - h), (cx + w, cy - h), (cx + w, cy + h), (cx - w, cy + h)], trajectory, friction
    )


def square(name: str, center: ArrayLike | Sequence[float], side: float, **kw) -> Instrument:
    """An axis-aligned square of the given side centred at ``center``."""
    return rectangle_instrument(name, center, side, side, **kw)


def box_instrument(
    name: str,
    center: ArrayLike | Sequence[float],
    size: ArrayLike | Sequence[float],
    *,
    trajectory: Trajectory | None = None,
    friction: AbstractFriction | str | float = "frictionless",
) -> Instrument:
    """An axis-aligned box (3D) centred at ``center`` with edge lengths ``size`` (x, y, z)."""
    c, s = np.asarray(center, float), np.asarray(size, float)
    if c.shape != (3,) or s.shape != (3,):
        raise ValueError(f"instrument {name!r}: a box needs a 3D center and three edge lengths")
    if not np.all(s > 0):
        raise ValueError(f"instrument {name!r}: the box's edge lengths must be > 0, got {s.tolist()}")
    n = np.concatenate([np.eye(3), -np.eye(3)])
    off = np.einsum("fd,d->f", n, c) + np.r_[s, s] / 2
    return Instrument(
        name, faces_n=n, faces_c=off, vertices=None, trajectory=trajectory, friction=_friction(name, friction)
    )


def halfplane(
    name: str,
    point: ArrayLike | Sequence[float],
    normal: ArrayLike | Sequence[float],
    *,
    trajectory: Trajectory | None = None,
    friction: AbstractFriction | str | float = "frictionless",
) -> Instrument:
    """The half-plane (2D) or half-space (3D) behind ``point`` with outward ``normal``
    (e.g. a floor: point (0, 0), normal (0, 1))."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    c = np.array([float(n @ np.asarray(point, float))])
    return Instrument(
        name, faces_n=n[None], faces_c=c, vertices=None, trajectory=trajectory, friction=_friction(name, friction)
    )


halfspace = halfplane


def has_coulomb(instruments: Sequence[Instrument]) -> bool:
    """Whether some instrument has Coulomb friction."""
    return any(ins.coulomb for ins in instruments)
