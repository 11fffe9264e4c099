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
    from .modes import mode_from_name
    from .plot import animate, plot_snapshots
    from .simulate import simulate

    sf = load_scenario(args.scenario)
    sc = sf.scenario
    if args.mode:
        sc = sc.replace(mode=mode_from_name(args.mode))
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
        "mode": sc.mode.name,
        "nodes": sc.mesh.n_nodes,
        "elements": sc.mesh.n_elements,
        "steps": int(res.num_steps),
        "rejected_steps": int(res.num_rejected),
        "wall_time_s_including_compile": round(wall, 3),
        "peak_force_N": float(np.max(res.force)),
        "kinematics": res.kinematics,
        "peak_strain": float(np.max(res.peak_strain)),
        "smallest_J": float(np.min(res.min_jacobian)),
        "material": mat.to_dict(),
    }
    if res.instrument_forces is not None:
        summary["events"] = int(res.n_events)
        summary["switch_time_s"] = None if np.isnan(float(res.switch_time)) else float(res.switch_time)
        summary["contact_lost_s"] = {
            i.name: (None if np.isnan(float(t)) else float(t))
            for i, t in zip(sc.instruments, np.asarray(res.contact_lost))
        }
        x = sc.mesh.nodes + np.asarray(res.u)[-1]
        top = int(np.argmax(sc.mesh.nodes[:, 1]))
        summary["final_top_height_m"] = float(x[top, 1])
        summary["final_top_displacement_m"] = float(np.asarray(res.u)[-1, top, 1])
        _instrument_csv(out / "instrument_forces.csv", res, sc)
    if not args.no_plots:
        res.plot(out / "simulation.png", times=sf.snapshots, title=Path(args.scenario).stem)
        plot_snapshots(res, sf.snapshots, out / "snapshots.png")
        if sf.animation and sc.mesh.dim == 2:
            animate(res, out / sf.animation)
    if sc.mesh.dim == 3:
        from .io import write_vtu_series

        pvd = write_vtu_series(res, out / "vtu", Path(args.scenario).stem, every=max(1, len(res.ts) // 100))
        summary["vtu"] = str(pvd)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if not args.quiet:
        print(json.dumps(summary, indent=2))
        print(f"wrote {out}/force.csv, result.npz" + ("" if args.no_plots else ", simulation.png, snapshots.png"))
    return 0


def _instrument_csv(path, res, sc):
    import numpy as np

    names = [i.name for i in sc.instruments]
    data = np.c_[np.asarray(res.ts), np.asarray(res.instrument_forces)]
    np.savetxt(path, data, delimiter=",", header="t," + ",".join(names), comments="")


def cmd_demo(args) -> int:
    """Flat clay sample: simulate (quasi-static and dynamic), compare with Eq. 5-6; then
    fit a synthetic experiment with both estimation routes."""
    import jax
    import numpy as np

    from . import analytic
    from .io import write_force_csv, write_result_npz
    from .material import Material
    from .mesh import rectangle
    from .modes import mode_from_name
    from .plot import plot_force
    from .protocol import push_hold_release
    from .scenario import Body, flat_compression
    from .simulate import simulate

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mat = Material.preset("clay")
    mesh = rectangle(0.03, 0.015, 12, 6)
    prot = push_hold_release(1e-3, 5.0, 5.0, 20.0)
    body = Body(thickness=0.03, density=1000.0)
    curves = {}
    for mode in ("quasi-static", "dynamic"):
        sc = flat_compression(mesh, prot, body=body, mode=mode_from_name(mode))
        t0 = time.perf_counter()
        res = jax.block_until_ready(simulate(mat, sc))
        print(f"{mode:>12}: {int(res.num_steps)} steps, {time.perf_counter() - t0:.2f} s (incl. compile)")
        tag = mode.replace("-", "_")
        write_force_csv(out / f"force_{tag}.csv", res.ts, res.force)
        write_result_npz(out / f"result_{tag}.npz", res)
        res.plot(out / f"simulation_{tag}.png", times=[0.0, 5.0, 10.0, 20.0], title=f"clay, {mode}")
        curves[f"FE {mode}"] = (np.asarray(res.ts), np.asarray(res.force))
    G = analytic.geometry_factor(sc, mat.poisson).G
    t = np.linspace(0, 10, 201)[:-1]
    curves["Eq. 5-6 (analytic)"] = (t, np.asarray(analytic.push_hold_force(mat, G, 1e-3, 5.0, t)))
    plot_force(curves, out / "force_vs_analytic.png", title="clay: FE vs the paper's analytic force")

    # a fit: synthetic experiment (known parameters, stated noise), both routes
    from .compare import compare, format_table, plot_comparison
    from .synthetic import synthetic_experiment

    print("fit: synthetic clay experiment (force noise 0.2 % of peak, markers 5 µm), both routes ...")
    prot = push_hold_release(1e-3, 5.0, 5.0, 120.0)
    sc = flat_compression(mesh, prot, body=body, rtol=1e-8)
    frames = np.r_[0.0, 9.9, 10.0 + np.geomspace(0.2, 110.0, 10)]
    ft = np.r_[np.linspace(0, 20, 501), np.linspace(20, 120, 51)[1:]]
    exp = synthetic_experiment(
        mat, sc.replace(rtol=1e-10), frame_times=frames, force_times=ft, force_noise=0.002, marker_noise=5e-6, seed=1
    )
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = compare(exp, truth=mat)
    table = format_table(res)
    print(table)
    for w in caught:
        print(f"warning: {w.message}")
    (out / "fit_comparison.txt").write_text(table + "\n")
    plot_comparison(res, exp, out / "fit_comparison.png")
    print(f"wrote plots and data to {out}/")
    return 0


def _jsonable(x):
    import numpy as np

    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if k not in ("material", "eval", "fit")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray,)) or hasattr(x, "shape"):
        return np.asarray(x).tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def cmd_fit(args) -> int:
    from .compare import compare, evaluate, format_table, plot_comparison
    from .estimate import estimate_analytic, fit_fe, initial_guess
    from .io import load_experiment
    from .material import Material
    from .modes import mode_from_name

    exp = load_experiment(args.experiment)
    mode = mode_from_name(args.mode) if args.mode else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    truth = Material.from_dict(json.loads(Path(args.truth).read_text())) if args.truth else None
    say = (lambda *a: None) if args.quiet else print
    say(
        f"experiment {args.experiment}: {len(exp.t)} force samples, "
        f"{0 if exp.markers is None else len(exp.markers.times)} marker frames; {exp.note}"
    )
    if args.route == "both":
        say("running both routes (the FE route compiles the simulation and its Jacobian first: ~1 min)...")
        res = compare(exp, truth=truth, mode=mode, n_branches=args.branches, fit_c3=args.fit_c3, verbose=not args.quiet)
        params = dict(res["routes"]["fe"]["params"])
        params["routes"] = {
            k: {**v["params"], "force_rms_N": v["force_rms_N"], "shape_rms_m": v["shape_rms_m"], "wall_s": v["wall_s"]}
            for k, v in res["routes"].items()
        }
        table = format_table(res)
        say(table)
        (out / "comparison.txt").write_text(table + "\n")
        (out / "comparison.json").write_text(json.dumps(_jsonable(res), indent=2))
        plot_comparison(res, exp, out / "fit.png")
    else:
        if args.route == "analytic":
            fs, wall = estimate_analytic(exp, n_branches=args.branches, fit_c3=args.fit_c3)
            params, mat = fs.to_dict(), fs.material
            params["wall_s_after_jit"] = wall
        else:
            say("FE route: compiling the simulation and its Jacobian (~1 min), then Levenberg-Marquardt...")
            fe = fit_fe(
                exp,
                initial_guess(exp, n_branches=args.branches, fit_c3=args.fit_c3),
                mode=mode,
                n_branches=args.branches,
                fit_c3=args.fit_c3,
                verbose=not args.quiet,
            )
            params, mat = fe.to_dict(), fe.material
            params["wall_s"] = fe.wall_s
        ev = evaluate(mat, exp)
        params["force_rms_N"], params["shape_rms_m"] = ev["force_rms_N"], ev.get("shape_rms_m")
        plot_comparison({"routes": {args.route: {"eval": ev}}}, exp, out / "fit.png")
        say(json.dumps(params, indent=2))
    params["route"] = args.route
    params["units"] = {"poisson": "1", "E": "Pa", "c, alpha, c3": "Pa s"}
    (out / "params.json").write_text(json.dumps(_jsonable(params), indent=2))
    say(f"wrote {out}/params.json and fit.png")
    return 0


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
    f = sub.add_parser("fit", help="estimate parameters from an experiment file, write params.json and plots")
    f.add_argument("experiment", help="experiment TOML file (a scenario file with [data], without [material])")
    f.add_argument("--route", choices=("analytic", "fe", "both"), default="both")
    f.add_argument("--out", required=True, help="output directory")
    f.add_argument("--mode", choices=("quasi-static", "dynamic"), help="simulation mode of the FE route")
    f.add_argument("--branches", type=int, default=2, help="number of Maxwell branches")
    f.add_argument("--fit-c3", action="store_true", help="also fit the parallel dashpot c3")
    f.add_argument("--truth", help="params.json with known parameters (synthetic data): report errors")
    f.add_argument("--quiet", action="store_true")
    f.set_defaults(func=cmd_fit)
    d = sub.add_parser("demo", help="the main demo: simulations of a clay sample and a fit, plots")
    d.add_argument("--out", default="demo_out", help="output directory")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    from .io import DataError
    from .mesh import MeshError
    from .scenario import ScenarioError

    args = build_parser().parse_args(argv)
    _enable_x64()
    try:
        return args.func(args)
    except (ScenarioError, MeshError, DataError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
