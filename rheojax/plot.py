"""Plots (matplotlib, object API: no global backend or state is touched).

:func:`plot_result` draws the instrument force over time and deformed-mesh snapshots;
:func:`plot_force` draws force curves (simulation, data, fits) on one axis.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def figure(*args, **kw):
    from matplotlib.figure import Figure

    return Figure(*args, **kw)


def save_figure(fig, path):
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig


def nearest_index(ts: np.ndarray, t: float) -> int:
    return int(np.argmin(np.abs(ts - t)))


def draw_mesh(ax, nodes, elements, u=None, *, color="C0", ref=True, lw=0.5, scale=1.0, label=None):
    """Draw a 2D mesh (deformed by ``u`` times ``scale`` if given) on ``ax``."""
    from matplotlib.tri import Triangulation

    if ref and u is not None:
        ax.triplot(Triangulation(nodes[:, 0], nodes[:, 1], elements), color="0.8", lw=lw)
    x = nodes if u is None else nodes + scale * u
    ax.triplot(Triangulation(x[:, 0], x[:, 1], elements), color=color, lw=lw, label=label)
    ax.set_aspect("equal")


def draw_instruments(ax, result, t: float | np.ndarray, lim=None):
    """Outlines of the result's instruments at time t (half-planes as a line)."""
    ref = getattr(result, "instruments_ref", None)
    if ref is None:
        return
    from matplotlib.patches import Polygon

    for k, ins in enumerate(ref.obj):
        poly = ins.outline(t)
        if poly is not None:
            ax.add_patch(Polygon(poly, closed=True, fc=f"C{k + 1}", ec="k", alpha=0.35, lw=0.8))
        else:
            n, c = (
                np.asarray(ins.faces_n[0]),
                float(ins.faces_c[0]) + float(np.asarray(ins.faces_n[0]) @ ins.offset_np(np.asarray(t))),
            )
            xs = np.asarray(ax.get_xlim() if lim is None else lim[0])
            if abs(n[1]) > 0.5:
                ax.plot(xs, (c - n[0] * xs) / n[1], color=f"C{k + 1}", lw=2)
            else:
                ys = np.asarray(ax.get_ylim() if lim is None else lim[1])
                ax.plot((c - n[1] * ys) / n[0], ys, color=f"C{k + 1}", lw=2)


def deformed_limits(result, pad=0.15):
    x = np.asarray(result.mesh.nodes)[None] + np.asarray(result.u)
    lo, hi = x.min(axis=(0, 1)), x.max(axis=(0, 1))
    span = hi - lo
    return (lo[0] - pad * span[0], hi[0] + pad * span[0]), (lo[1] - pad * span[1], hi[1] + pad * span[1])


def draw_snapshot(ax, result, i: int, lim, *, ref: bool = True, time_format: str = ".3g") -> None:
    """The deformed mesh of a 2D result at save time ``i``, with the instruments, on
    common axis limits ``lim`` (see :func:`deformed_limits`); ``ref``: the reference
    mesh too."""
    mesh = result.mesh
    ts = np.asarray(result.ts)
    draw_mesh(ax, mesh.nodes, mesh.elements, np.asarray(result.u)[i], ref=ref)
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    draw_instruments(ax, result, ts[i], lim)
    ax.set_title(f"t = {ts[i]:{time_format}} s")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_result(result, path=None, *, times: Sequence[float] | None = None, title: str | None = None):
    """Force curve (left) and deformed-mesh snapshots at ``times`` (default: start, end
    of push, before release, end)."""
    ts = np.asarray(result.ts)
    force = np.asarray(result.force)
    u = np.asarray(result.u)
    mesh = result.mesh
    if times is None:
        times = [ts[0], ts[int(np.argmax(force))] if np.any(force) else ts[len(ts) // 2], ts[-1]]
    times = list(times)
    n = len(times)
    fig = figure(figsize=(5 + 3.2 * min(n, 4), 3.6))
    gs = fig.add_gridspec(1, 1 + min(n, 4), width_ratios=[1.6] + [1] * min(n, 4))
    ax = fig.add_subplot(gs[0, 0])
    iref = getattr(result, "instruments_ref", None)
    if iref is not None and result.instrument_forces is not None:
        for k, ins in enumerate(iref.obj):
            ax.plot(ts, np.asarray(result.instrument_forces)[:, k], lw=1.5, color=f"C{k + 1}", label=ins.name)
        ax.legend()
    else:
        ax.plot(ts, force, color="C3", lw=1.5)
    ax.set_xlabel("time (s)")
    unit = getattr(result, "force_unit", "N")
    ax.set_ylabel(f"instrument force ({'N per m of depth' if unit == 'N/m' else unit}, compression > 0)")
    ax.grid(alpha=0.3)
    for t in times:
        ax.axvline(t, color="0.6", lw=0.6, ls=":")
    ax.set_title(title or f"{result.mode} simulation, {getattr(result, 'kinematics', 'small')} strain")
    if result.peak_strain is not None:
        ax.text(
            0.98,
            0.97,
            f"peak strain {float(np.max(result.peak_strain)):.3g}\nsmallest J {float(np.min(result.min_jacobian)):.3g}",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=8,
            bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9),
        )
    if mesh.dim == 3:
        for k, t in enumerate(times[:4]):
            a = fig.add_subplot(gs[0, 1 + k], projection="3d")
            i = nearest_index(ts, t)
            draw_surface(a, mesh, u[i])
            a.set_title(f"t = {ts[i]:.3g} s")
    if mesh.dim == 2:
        lim = deformed_limits(result)
        for k, t in enumerate(times[:4]):
            draw_snapshot(fig.add_subplot(gs[0, 1 + k]), result, nearest_index(ts, t), lim)
    return save_figure(fig, path)


def animate(result, path, *, fps: int = 20, max_frames: int = 160):
    """GIF (or MP4, by extension) of the deformed mesh with the instruments."""
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter

    ts = np.asarray(result.ts)
    idx = np.unique(np.linspace(0, len(ts) - 1, min(max_frames, len(ts))).astype(int))
    fig = figure(figsize=(5, 4))
    ax = fig.add_subplot(1, 1, 1)
    lim = deformed_limits(result)

    def frame(k):
        ax.clear()
        draw_snapshot(ax, result, int(idx[k]), lim, ref=False, time_format=".2f")
        return []

    anim = FuncAnimation(fig, frame, frames=len(idx), blit=False)
    writer = FFMpegWriter(fps=fps) if str(path).endswith(".mp4") else PillowWriter(fps=fps)
    anim.save(str(path), writer=writer, dpi=80)
    return path


def draw_surface(ax, mesh, u, *, cmap="viridis"):
    """The deformed boundary of a 3D mesh, coloured by |u| (matplotlib 3D)."""
    from matplotlib import colormaps
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    faces = mesh.boundary_facets()
    x = mesh.nodes + u
    mag = np.linalg.norm(u, axis=1)[faces].mean(axis=1)
    colors = colormaps[cmap](mag / max(mag.max(), 1e-300))
    ax.add_collection3d(Poly3DCollection(x[faces], facecolors=colors, edgecolors="k", linewidths=0.1))
    lo, hi = mesh.nodes.min(0), mesh.nodes.max(0)
    span = float(np.max(hi - lo))
    c = 0.5 * (lo + hi)
    for setter, ci in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), c):
        setter(ci - 0.6 * span, ci + 0.6 * span)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])


def plot_force(curves: dict, path=None, *, title=None, ylabel="force (N)", xlabel="time (s)", ax=None):
    """Several force curves: ``{label: (x, f)}`` against time (or, with ``xlabel``,
    e.g. the plate's travel); labels starting with "data" are drawn as points. With
    ``ax`` (a matplotlib Axes, e.g. a notebook's subplot) they are drawn there and the
    Axes is returned; otherwise a new figure, saved to ``path`` if given."""
    fig = None
    if ax is None:
        fig = figure(figsize=(6.4, 4))
        ax = fig.add_subplot(1, 1, 1)
    for k, (label, (t, f)) in enumerate(curves.items()):
        if label.startswith("data"):
            ax.plot(t, f, ".", ms=3, color="0.3", label=label)
        else:
            ax.plot(t, f, lw=1.5, color=f"C{k}", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    return ax if fig is None else save_figure(fig, path)


def plot_snapshots(result, times: Sequence[float], path=None):
    """Deformed mesh (and instrument outlines) at the save times nearest ``times``,
    side by side on common axes (2D results; ``None`` for 3D or no times)."""
    mesh = result.mesh
    if mesh.dim != 2 or not len(times):
        return None
    ts = np.asarray(result.ts)
    n = len(times)
    fig = figure(figsize=(3.2 * n, 3))
    lim = deformed_limits(result)
    for k, t in enumerate(times):
        draw_snapshot(fig.add_subplot(1, n, k + 1), result, nearest_index(ts, t), lim)
    return save_figure(fig, path)


def plot_design(designs: Sequence, path=None, *, target: float | None = None, chosen: int | None = None):
    """Predicted relative standard errors of every parameter for several planned tests
    (:class:`rheojax.estimate.Design`), one group of bars per parameter, log scale."""
    fig = figure(figsize=(7.5, 4))
    ax = fig.add_subplot(1, 1, 1)
    names = designs[0].names
    x = np.arange(len(names))
    w = 0.8 / len(designs)
    for k, d in enumerate(designs):
        label = d.label + (" (chosen)" if k == chosen else "")
        ax.bar(x + (k - (len(designs) - 1) / 2) * w, 100 * np.asarray(d.rel_se), w, label=label, color=f"C{k}")
    if target is not None:
        ax.axhline(100 * target, color="k", ls="--", lw=1, label=f"target ± {100 * target:g} %")
    ax.set_yscale("log")
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylabel("predicted standard error (% of value)")
    ax.set_title("which test determines which parameter (Fisher information)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
