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
from where it touched), so any face will do: convex polygons (:func:`polygon_instrument`)
and half-planes / half-spaces of any orientation. A *frictionless* contact constrains
the normal component only, which the dof-wise constraint machinery can impose when the
face is axis-aligned (normals ±x, ±y or ±z); frictionless slanted faces would need
rotated nodal frames and are refused with an error.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .protocol import Trajectory

__all__ = ["Instrument", "polygon_instrument", "square", "rectangle_instrument", "box_instrument", "halfplane",
           "halfspace"]


class Instrument(eqx.Module):
    """A rigid convex polygon (``vertices``, counter-clockwise, reference position), an
    axis-aligned box (3D), or a half-plane / half-space (``normal`` pointing out of the
    instrument, ``point`` on its surface), translated by ``trajectory`` (values
    (K, dim), metres; None: fixed).

    Attributes:
        name: label (forces are reported under it).
        friction: ``"frictionless"`` or ``"stick"``.
        faces_n: outward unit normals of the faces, (F, 2).
        faces_c: face offsets: a point x is on the outer side of face f if
            n_f · x > c_f, (F,).
    """

    name: str = eqx.field(static=True)
    friction: str = eqx.field(static=True)
    faces_n: np.ndarray
    faces_c: np.ndarray
    vertices: np.ndarray | None
    trajectory: Trajectory | None

    def __check_init__(self):
        if self.friction not in ("frictionless", "stick"):
            raise ValueError(f"instrument {self.name!r}: friction must be frictionless | stick, got {self.friction!r}")
        n = np.asarray(self.faces_n)
        aligned = np.isclose(np.abs(n).max(axis=1), 1.0) & np.isclose(np.abs(n).min(axis=1), 0.0)
        if self.friction == "frictionless" and not np.all(aligned):
            raise NotImplementedError(
                f"instrument {self.name!r}: frictionless contact needs axis-aligned faces (normals ±x, ±y or ±z); "
                "slanted faces would need rotated nodal frames, which are not implemented "
                '(friction = "stick" works with any face)'
            )
        d = n.shape[1]
        if self.trajectory is not None and np.asarray(self.trajectory.values).reshape(len(self.trajectory.times), -1).shape[1] != d:
            raise ValueError(f"instrument {self.name!r}: the trajectory needs (K, {d}) values (a displacement per axis)")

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
    def axis_j(self):
        """Constrained component of each face (traceable)."""
        return jnp.argmax(jnp.abs(jnp.asarray(self.faces_n)), axis=1)

    @property
    def moving(self) -> bool:
        return self.trajectory is not None and bool(np.any(self.trajectory.values != 0))

    def offset(self, t, ref=None):
        """Translation (dim,) and velocity (dim,) at time t."""
        if self.trajectory is None:
            z = jnp.zeros(self.dim)
            return z, z
        return jnp.ravel(self.trajectory.position(t, ref)), jnp.ravel(self.trajectory.velocity(t, ref))

    def offset_np(self, t) -> np.ndarray:
        if self.trajectory is None:
            return np.zeros(np.shape(t) + (self.dim,))
        return self.trajectory.position_np(t).reshape(np.shape(t) + (self.dim,))

    def face_distances(self, x, t, ref=None):
        """Signed distance of points x (..., dim) to every face's plane, (..., F)."""
        off, _ = self.offset(t, ref)
        n = jnp.asarray(self.faces_n)
        c = jnp.asarray(self.faces_c) + n @ off
        return jnp.einsum("...d,fd->...f", x, n) - c

    def gap(self, x, t, ref=None):
        """Signed distance from the instrument (positive outside; for a convex
        polygon: the largest face distance) and the index of that face."""
        d = self.face_distances(x, t, ref)
        return jnp.max(d, axis=-1), jnp.argmax(d, axis=-1)

    def outline(self, t: float) -> np.ndarray | None:
        """Polygon vertices at time t (for plots), None for a half-plane (and in 3D)."""
        if self.vertices is None or self.dim != 2:
            return None
        return np.asarray(self.vertices) + self.offset_np(np.asarray(float(t)))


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
    return Instrument(name, friction, n, c, v, trajectory)


def polygon_instrument(name: str, vertices: Sequence[Sequence[float]], *, trajectory: Trajectory | None = None,
                       friction: str = "frictionless") -> Instrument:
    """A rigid convex polygon (2D) with the given vertices (either orientation), at its
    reference position. Frictionless contact needs axis-aligned edges; sticking
    contact works with any convex polygon."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
        raise ValueError(f"instrument {name!r}: vertices must be at least three [x, y] points, got shape {v.shape}")
    return _polygon(name, v, trajectory, friction)


def rectangle_instrument(name: str, center: Sequence[float], width: float, height: float, *,
                         trajectory: Trajectory | None = None, friction: str = "frictionless") -> Instrument:
    """An axis-aligned rectangle centred at ``center``."""
    if not (width > 0 and height > 0):
        raise ValueError(f"instrument {name!r}: width and height must be > 0")
    cx, cy = center
    w, h = width / 2, height / 2
    return _polygon(name, [(cx - w, cy - h), (cx + w, cy - h), (cx + w, cy + h), (cx - w, cy + h)], trajectory, friction)


def square(name: str, center: Sequence[float], side: float, **kw) -> Instrument:
    """An axis-aligned square of the given side centred at ``center``."""
    return rectangle_instrument(name, center, side, side, **kw)


def box_instrument(name: str, center: Sequence[float], size: Sequence[float], *,
                   trajectory: Trajectory | None = None, friction: str = "frictionless") -> Instrument:
    """An axis-aligned box (3D) centred at ``center`` with edge lengths ``size`` (x, y, z)."""
    c, s = np.asarray(center, float), np.asarray(size, float)
    if c.shape != (3,) or s.shape != (3,):
        raise ValueError(f"instrument {name!r}: a box needs a 3D center and three edge lengths")
    if not np.all(s > 0):
        raise ValueError(f"instrument {name!r}: the box's edge lengths must be > 0, got {s.tolist()}")
    n = np.concatenate([np.eye(3), -np.eye(3)])
    off = np.einsum("fd,d->f", n, c) + np.r_[s, s] / 2
    return Instrument(name, friction, n, off, None, trajectory)


def halfplane(name: str, point: Sequence[float], normal: Sequence[float], *, trajectory: Trajectory | None = None,
              friction: str = "frictionless") -> Instrument:
    """The half-plane (2D) or half-space (3D) behind ``point`` with outward ``normal``
    (e.g. a floor: point (0, 0), normal (0, 1))."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    return Instrument(name, friction, n[None], np.array([float(n @ np.asarray(point, float))]), None, trajectory)


halfspace = halfplane
