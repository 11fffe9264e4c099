"""Command line: ``rheojax simulate SCENARIO.toml --out DIR``.

A thin layer over the Python API. The CLI (and only the CLI) turns on 64-bit floats
for its own process.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def cmd_simulate(args) -> int:
    import jax
    import numpy as np

    from .io import load_scenario, write_force_csv, write_result_npz
    from .material import Material
    from .simulate import simulate

    sf = load_scenario(args.scenario)
    sc = sf.scenario
    if args.mode:
        sc = sc.replace(mode=args.mode)
    mat = sf.material
    if mat is None:
        if not args.preset:
            print(f"error: {args.scenario} has no [material] section (pass --preset)", file=sys.stderr)
            return 2
        mat = Material.preset(args.preset)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = jax.jit(lambda m: simulate(m, sc, progress=not args.quiet))
    t0 = time.perf_counter()
    res = jax.block_until_ready(run(mat))
    wall = time.perf_counter() - t0
    write_force_csv(out / "force.csv", res.ts, res.force)
    write_result_npz(out / "result.npz", res)
    summary = {
        "scenario": str(args.scenario),
        "mode": sc.mode,
        "nodes": sc.mesh.n_nodes,
        "elements": sc.mesh.n_elements,
        "steps": int(res.num_steps),
        "rejected_steps": int(res.num_rejected),
        "wall_time_s_including_compile": round(wall, 3),
        "peak_force_N": float(np.max(res.force)),
        "material": mat.to_dict(),
    }
    if not args.no_plots:
        res.plot(out / "simulation.png", times=sf.snapshots, title=Path(args.scenario).stem)
        _snapshots(res, sf.snapshots, out / "snapshots.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if not args.quiet:
        print(json.dumps(summary, indent=2))
        print(f"wrote {out}/force.csv, result.npz" + ("" if args.no_plots else ", simulation.png, snapshots.png"))
    return 0


def _snapshots(res, times, path):
    import numpy as np

    from .plot import _figure, _nearest, draw_mesh

    mesh = res.mesh
    if mesh.dim != 2:
        return
    ts = np.asarray(res.ts)
    u = np.asarray(res.u)
    n = len(times)
    fig = _figure(figsize=(3.2 * n, 3))
    for k, t in enumerate(times):
        ax = fig.add_subplot(1, n, k + 1)
        i = _nearest(ts, t)
        draw_mesh(ax, mesh.nodes, mesh.elements, u[i])
        ax.set_title(f"t = {ts[i]:.3g} s")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.savefig(path, dpi=120, bbox_inches="tight")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rheojax", description="Finite elements for rheological objects (JAX).")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="run a scenario file, write force.csv, result.npz and plots")
    s.add_argument("scenario", help="scenario TOML file")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--mode", choices=("quasi-static", "dynamic"), help="override [solver] mode")
    s.add_argument("--preset", help="material preset if the file has no [material]")
    s.add_argument("--no-plots", action="store_true")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_simulate)
    return p


def main(argv=None) -> int:
    from .mesh import MeshError
    from .scenario import ScenarioError

    args = build_parser().parse_args(argv)
    _enable_x64()
    try:
        return args.func(args)
    except (ScenarioError, MeshError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
