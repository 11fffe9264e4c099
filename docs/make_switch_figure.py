"""The paper's Figs. 6-7 experiment on the semicircle example: with the parameter switch
at the onset of separation and without it (t = 8.2, 9, 12, 16 s) and the two force
curves: docs/figures/semicircle_switch_vs_noswitch.png.

    python docs/make_switch_figure.py
"""

from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import rheojax as rj  # noqa: E402
from rheojax.io import load_scenario  # noqa: E402
from rheojax.plot import deformed_limits, draw_snapshot, figure, nearest_index, save_figure  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    runs = {}
    for label, name in (
        ("switch", "semicircle_square"),
        ("no switch", "semicircle_square_noswitch"),
    ):
        sf = load_scenario(ROOT / "examples" / f"{name}.toml")
        runs[label] = (sf.scenario, rj.simulate(sf.material, sf.scenario))
    times = (8.2, 9.0, 12.0, 16.0)
    fig = figure(figsize=(15, 4.6))
    gs = fig.add_gridspec(2, 5, width_ratios=[1.5, 1, 1, 1, 1])
    ax = fig.add_subplot(gs[:, 0])
    for label, (_, res) in runs.items():
        ax.plot(
            np.asarray(res.ts),
            np.asarray(res.force),
            lw=1.5,
            label=label + (" at separation onset" if label == "switch" else ""),
        )
        lost = float(res.contact_lost[0])
        ax.axvline(lost, color=ax.lines[-1].get_color(), lw=0.8, ls="--")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("instrument force (N)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("semicircle pressed by a square (sweets)\ndashed: contact lost")
    lim = deformed_limits(runs["no switch"][1])
    for row, (label, (_, res)) in enumerate(runs.items()):
        for k, t in enumerate(times):
            a = fig.add_subplot(gs[row, 1 + k])
            i = nearest_index(np.asarray(res.ts), t)
            draw_snapshot(a, res, i, lim)
            a.set_title(f"{label}, t = {float(res.ts[i]):.3g} s", fontsize=9)
    save_figure(fig, ROOT / "docs" / "figures" / "semicircle_switch_vs_noswitch.png")
    for label, (sc, res) in runs.items():
        top = int(np.argmax(sc.mesh.nodes[:, 1]))
        sw = float(res.switch_time)
        print(
            f"{label}: switch {'never' if np.isnan(sw) else f'{sw:.3f} s'}, contact lost "
            f"{float(res.contact_lost[0]):.3f} s, final top height {1e3 * float(res.positions()[-1, top, 1]):.2f} mm"
        )


if __name__ == "__main__":
    main()
