"""Small vs finite kinematics on the semicircle example (t = 4, 8, 16 s) and the two
force curves: docs/figures/semicircle_small_vs_finite.png.

    python docs/make_finite_figure.py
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
    sf = load_scenario(ROOT / "examples" / "semicircle_square.toml")
    runs = {}
    for kin in ("small", "finite"):
        sc = sf.scenario.replace(body=rj.Body(thickness=0.03, density=1200.0, kinematics=kin))
        runs[kin] = rj.simulate(sf.material, sc)
    times = (4.0, 8.0, 16.0)
    fig = figure(figsize=(13, 6.4))
    gs = fig.add_gridspec(2, 4, width_ratios=[1.5, 1, 1, 1])
    ax = fig.add_subplot(gs[:, 0])
    for kin, res in runs.items():
        ax.plot(np.asarray(res.ts), np.asarray(res.force), lw=1.5, label=f"{kin} strain")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("instrument force (N)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("semicircle pressed by a square (sweets)")
    lim = deformed_limits(runs["small"])
    for row, (kin, res) in enumerate(runs.items()):
        for k, t in enumerate(times):
            a = fig.add_subplot(gs[row, 1 + k])
            i = nearest_index(np.asarray(res.ts), t)
            draw_snapshot(a, res, i, lim)
            a.set_title(f"{kin}, t = {float(res.ts[i]):.3g} s, min J {float(res.min_jacobian[i]):.2f}", fontsize=9)
    out = ROOT / "docs" / "figures" / "semicircle_small_vs_finite.png"
    save_figure(fig, out)
    for kin, res in runs.items():
        print(
            kin,
            "peak force",
            float(np.max(res.force)),
            "min J",
            float(np.min(res.min_jacobian)),
            "steps",
            int(res.num_steps),
            "final top",
            float(np.max(sf.scenario.mesh.nodes[:, 1] + np.asarray(res.u)[-1, :, 1])),
        )


if __name__ == "__main__":
    main()
