"""Piecewise-linear trajectories and the standard compression protocols.

A :class:`Trajectory` is a continuous piecewise-linear function of time given by knots
(t_k, d_k); it is constant before the first and after the last knot. Its velocity jumps
at the knots: :attr:`Trajectory.kinks` are handed to the step-size controller as
``jump_ts`` so that no step straddles one.

Position and velocity take an optional ``ref`` time that selects which linear piece to
use: solvers that evaluate slightly outside a step (Kvaerno5's third stage sits at
1.23 h) pass a time inside the step, so the piece of the step is extrapolated instead of
the next piece leaking in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

__all__ = ["Trajectory", "Protocol", "push_hold_release", "piecewise_linear", "displacement_scale"]


class Trajectory(eqx.Module):
    """Continuous piecewise-linear d(t) through knots; values (K,) or (K, m)."""

    times: np.ndarray
    values: np.ndarray
    _anchor_t: np.ndarray
    _anchor_v: np.ndarray
    _slope: np.ndarray

    def __init__(self, times, values):
        t = np.asarray(times, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
        if t.ndim != 1 or len(t) < 1:
            raise ValueError("trajectory times must be a non-empty 1D sequence")
        if v.shape[0] != len(t):
            raise ValueError(f"trajectory has {len(t)} times but {v.shape[0]} values")
        if not np.all(np.isfinite(t)) or not np.all(np.isfinite(v)):
            raise ValueError("trajectory times and values must be finite")
        if np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise ValueError(f"trajectory times must increase strictly (t[{k}]={t[k]}, t[{k + 1}]={t[k + 1]})")
        vv = v.reshape(len(t), -1)
        K = len(t)
        if K > 1:
            s = np.diff(vv, axis=0) / np.diff(t)[:, None]
        else:
            s = np.zeros((0, vv.shape[1]))
        zero = np.zeros((1, vv.shape[1]))
        self.times, self.values = t, v
        self._anchor_t = np.r_[t[:1], t[:-1], t[-1:]] if K > 1 else np.r_[t, t]
        self._anchor_v = np.r_[vv[:1], vv[:-1], vv[-1:]] if K > 1 else np.r_[vv, vv]
        self._slope = np.r_[zero, s, zero]

    @property
    def kinks(self) -> np.ndarray:
        """Knot times at which the velocity jumps."""
        if len(self.times) == 1:
            return np.zeros(0)
        s = self._slope
        jumps = np.any(np.abs(np.diff(s, axis=0)) > 0, axis=1)
        return self.times[jumps]

    def _piece(self, ref):
        # a few knots: compare with all of them (no while loop in the vector field; the
        # default "scan" method compiles to a loop kernel per call site)
        return jnp.searchsorted(jnp.asarray(self.times), ref, side="right", method="compare_all")

    def position(self, t: Float[ArrayLike, ...], ref: Float[ArrayLike, ...] | None = None) -> Float[Array, ...]:
        """d(t) on the piece containing ``ref`` (default: t); t a time or an array of
        times, shape ``t.shape + values.shape[1:]``."""
        t = jnp.asarray(t)
        j = self._piece(t if ref is None else ref)
        at, av, s = jnp.asarray(self._anchor_t), jnp.asarray(self._anchor_v), jnp.asarray(self._slope)
        out = av[j] + s[j] * (t - at[j])[..., None]
        return out.reshape(t.shape + self.values.shape[1:])

    def velocity(self, t: Float[ArrayLike, ...], ref: Float[ArrayLike, ...] | None = None) -> Float[Array, ...]:
        """d'(t), constant on each piece (the piece containing ``ref``, default t)."""
        t = jnp.asarray(t)
        j = self._piece(t if ref is None else ref)
        return jnp.asarray(self._slope)[j].reshape(t.shape + self.values.shape[1:])

    def position_np(self, t: Float[ArrayLike, ...]) -> Float[np.ndarray, ...]:
        """numpy evaluation on an array of times (for plots and checks)."""
        t = np.asarray(t, dtype=float)
        j = np.searchsorted(self.times, t, side="right")
        out = self._anchor_v[j] + self._slope[j] * (t - self._anchor_t[j])[..., None]
        return out.reshape(t.shape + self.values.shape[1:])

    def velocity_np(self, t: Float[ArrayLike, ...]) -> Float[np.ndarray, ...]:
        """numpy d'(t) on an array of times (right-continuous at the knots)."""
        t = np.asarray(t, dtype=float)
        j = np.searchsorted(self.times, t, side="right")
        return self._slope[j].reshape(t.shape + self.values.shape[1:])


def displacement_scale(size: float, trajectories: Sequence[Trajectory | None]) -> float:
    """The largest displacement of any of ``trajectories`` (None entries skipped), but
    at least 1e-3 of the body's ``size``: the unit of the solver state and of the
    contact tolerance."""
    amp = max((float(np.max(np.abs(tr.values))) for tr in trajectories if tr is not None), default=0.0)
    return max(amp, 1e-3 * size)


@dataclass(frozen=True)
class Protocol:
    """What the instrument does: its trajectory, when it lets go, and the end time.

    Attributes:
        trajectory: plate displacement d(t) along its axis (metres; negative = down).
        release_time: when the plate's constraint ends (inf: never).
        end_time: end of the simulation.
        push_time, hold_time, speed: set for push-hold(-release) protocols (used by the
            analytic model), else None.
    """

    trajectory: Trajectory
    release_time: float
    end_time: float
    push_time: float | None = None
    hold_time: float | None = None
    speed: float | None = None

    def __post_init__(self):
        if not self.end_time > 0:
            raise ValueError(f"end_time must be > 0, got {self.end_time}")
        if not self.release_time > 0:
            raise ValueError(f"release_time must be > 0, got {self.release_time}")

    @property
    def kinks(self) -> np.ndarray:
        k = self.trajectory.kinks
        return k[(k > 0) & (k < min(self.release_time, self.end_time))]


def push_hold_release(
    speed: float,
    push_time: float,
    hold_time: float,
    end_time: float | None = None,
    *,
    release: bool = True,
) -> Protocol:
    """Push at constant ``speed`` (m/s, downwards) for ``push_time``, hold for
    ``hold_time``, then release (the plate constraint ends) and let the body recover
    until ``end_time`` (default: release time, i.e. no recovery phase)."""
    for name, v in (("speed", speed), ("push_time", push_time)):
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v}")
    if not hold_time >= 0:
        raise ValueError(f"hold_time must be >= 0, got {hold_time}")
    t_rel = push_time + hold_time
    end_time = t_rel if end_time is None else end_time
    if end_time < push_time:
        raise ValueError(f"end_time ({end_time}) must be >= push_time ({push_time})")
    traj = Trajectory([0.0, push_time], [0.0, -speed * push_time])
    return Protocol(
        trajectory=traj,
        release_time=t_rel if release else float("inf"),
        end_time=float(end_time),
        push_time=float(push_time),
        hold_time=float(hold_time),
        speed=float(speed),
    )


def piecewise_linear(
    times: Float[ArrayLike, " K"] | Sequence[float],
    displacements: Float[ArrayLike, " K"] | Sequence[float],
    end_time: float,
    release_time: float = float("inf"),
) -> Protocol:
    """Any piecewise-linear plate trajectory (displacement in metres, negative = down)."""
    return Protocol(Trajectory(times, displacements), float(release_time), float(end_time))
