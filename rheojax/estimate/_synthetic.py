"""Synthetic experiments: simulate a compression test with known parameters and record
it the way a lab would (force at sampled times, marker positions in camera frames),
with stated noise. Used by the tests, the example experiment and the notebook.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jaxtyping import ArrayLike, Float

from ..io._experiment import Experiment, Markers, locate, marker_values, right_limit_index
from ..sim._material import Heterogeneous, Material
from ..sim._scenario import Scenario
from ..sim._simulate import simulate

__all__ = ["default_markers", "default_frames", "synthetic_experiment", "random_materials"]


def default_markers(scenario: Scenario, nx: int = 5, ny: int = 3) -> np.ndarray:
    """A grid of material points inside the body (fractions 0.1..0.9 of its box)."""
    mesh = scenario.mesh
    lo, hi = mesh.nodes.min(0), mesh.nodes.max(0)
    fx, fy = np.linspace(0.1, 0.9, nx), np.linspace(0.15, 0.85, ny)
    X, Y = np.meshgrid(lo[0] + fx * (hi[0] - lo[0]), lo[1] + fy * (hi[1] - lo[1]))
    pts = np.c_[X.ravel(), Y.ravel()]
    keep = []
    for p in pts:
        try:
            locate(mesh, p[None])
            keep.append(p)
        except ValueError:
            pass
    return np.asarray(keep)


def default_frames(scenario: Scenario, n_track: int = 6) -> np.ndarray:
    """t = 0, a held frame just before release, and a recovery track to the end."""
    T = scenario.end_time
    prot = scenario.protocol
    t_r = prot.release_time if prot is not None and np.isfinite(prot.release_time) else None
    if t_r is None or t_r >= T:
        return np.array([0.0, T])
    held = t_r - min(0.1, 0.01 * t_r)
    track = t_r + (T - t_r) * np.geomspace(0.02, 1.0, n_track)
    return np.unique(np.r_[0.0, held, track])


def synthetic_experiment(
    material: Material | Heterogeneous,
    scenario: Scenario,
    *,
    markers: Float[ArrayLike, "M d"] | Sequence[Sequence[float]] | None = None,
    frame_times: Float[ArrayLike, " K"] | Sequence[float] | None = None,
    force_times: Float[ArrayLike, " n"] | Sequence[float] | None = None,
    force_noise: float = 0.0,
    marker_noise: float = 0.0,
    seed: int = 0,
    note: str | None = None,
) -> Experiment:
    """Simulate ``scenario`` with ``material`` and record force and markers.

    Args:
        markers: material points (M, 2) in the reference body (default: a 5 x 3 grid).
        frame_times: camera frames (default :func:`default_frames`); must include 0.
        force_times: force samples (default 401 evenly spaced on [0, end]).
        force_noise: Gaussian noise, standard deviation as a fraction of the peak force.
        marker_noise: Gaussian noise on marker positions, standard deviation in metres.
    """
    T = scenario.end_time
    markers = default_markers(scenario) if markers is None else np.asarray(markers, float)
    frames = default_frames(scenario) if frame_times is None else np.unique(np.asarray(frame_times, float))
    if frames[0] != 0.0:
        raise ValueError("frame_times must include t = 0 (the initial shape)")
    ft = np.linspace(0.0, T, 401) if force_times is None else np.asarray(force_times, float)
    sc = scenario.replace(ts=np.unique(np.r_[ft, frames]))
    res = jax.block_until_ready(simulate(material, sc))
    ts = np.asarray(res.ts)
    force = np.asarray(res.force)
    u = np.asarray(res.u)

    fi = right_limit_index(ts, ft)
    ui = right_limit_index(ts, frames)
    el, w = locate(scenario.mesh, markers, what="marker")
    disp = np.asarray(marker_values(scenario.mesh, el, w, u[ui]))
    rng = np.random.default_rng(seed)
    f = force[fi] + force_noise * np.max(np.abs(force)) * rng.normal(size=len(fi))
    pos = markers[None] + disp
    if marker_noise:
        pos = pos + marker_noise * rng.normal(size=pos.shape)
        pos[0] = markers  # the initial frame defines the material points
    mk = Markers(np.arange(len(markers)), frames, pos)
    if note is None:
        note = (
            f"synthetic: simulated ({scenario.mode.name}) with {material.to_dict()}, "
            f"force noise {force_noise:g} x peak, marker noise {marker_noise:g} m, seed {seed}"
        )
    return Experiment(scenario, ft, f, mk, el, w, note)


def random_materials(n: int, *, base: Material | None = None, spread: float = 0.3, seed: int = 0) -> list[Material]:
    """``n`` two-branch materials around ``base`` (default: the clay preset): moduli,
    viscosities and α scaled by independent log-normal factors (standard deviation
    ``spread``), Poisson's ratio uniform in [0.25, 0.35] -- for sweeps and their tests."""
    rng = np.random.default_rng(seed)
    base = Material.preset("clay") if base is None else base
    out = []
    for _ in range(n):
        f = np.exp(rng.normal(0, spread, size=5))
        nu = 0.25 + 0.1 * rng.random()
        out.append(Material(nu, base.E * f[:2], base.c * f[2:4], base.alpha * f[4], base.c3))
    return out
