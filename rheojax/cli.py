"""Command line: ``rheojax simulate SCENARIO.toml --out DIR``.

A thin layer over the Python API. The CLI (and only the CLI) turns on 64-bit floats
for its own process.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def cache_dir() -> Path:
    """Where the CLI keeps JAX's persistent compilation cache: $RHEOJAX_CACHE_DIR, else
    $XDG_CACHE_HOME/rheojax/jax, else ~/.cache/rheojax/jax."""
    if os.environ.get("RHEOJAX_CACHE_DIR"):
        return Path(os.environ["RHEOJAX_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "rheojax" / "jax"


def _enable_cache(args) -> None:
    """JAX's persistent compilation cache, for the CLI's process (off: --no-cache)."""
    if getattr(args, "no_cache", False):
        return
    import jax

    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no cache rather than no run
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _monitored(args) -> bool:
    """Show the live status (and keep partial results on Ctrl-C) on a terminal, or on
    request; a run that shows it is not cached (JAX does not cache host callbacks)."""
    if args.quiet or args.no_progress:
        return False
    return bool(args.progress or sys.stderr.isatty())


def _heartbeat(fn, what: str, quiet: bool, first: float = 3.0, every: float = 10.0):
    """``fn()``, saying on stderr that ``what`` is still going on if it takes more
    than ``first`` seconds (mesh building and assembly of large meshes take minutes)."""
    import threading

    done = threading.Event()
    t0 = time.perf_counter()

    def beat():
        wait = first
        while not done.wait(wait):
            print(f"{what}: {time.perf_counter() - t0:.0f} s ...", file=sys.stderr, flush=True)
            wait = every

    th = threading.Thread(target=beat, daemon=True)
    if not quiet:
        th.start()
    try:
        return fn()
    finally:
        done.set()


class Interrupted(Exception):
    """The user stopped the run (Ctrl-C)."""


def _run_interruptibly(fn, monitor):
    """``fn()`` in a worker thread, so that Ctrl-C reaches Python at once: the monitor
    is asked to stop (the solve ends at its next step) and :class:`Interrupted` is
    raised. A second Ctrl-C quits at once."""
    import threading

    box: dict = {}

    def work():
        try:
            box["out"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            box["err"] = e

    th = threading.Thread(target=work, name="rheojax-solve", daemon=True)
    th.start()
    try:
        while th.is_alive():
            th.join(0.1)
    except KeyboardInterrupt:
        if monitor is None:
            raise
        monitor.request_stop()
        print(
            "\ninterrupted: stopping at the next step (Ctrl-C again quits at once, without output) ...",
            file=sys.stderr,
        )
        try:
            while th.is_alive():
                th.join(0.1)
        except KeyboardInterrupt:
            os._exit(130)
    if monitor is not None and monitor.stop_requested:
        raise Interrupted()
    if "err" in box:
        raise box["err"]
    return box["out"]


def _quiet_callback_logs():
    # a stop request aborts the solve from inside a host callback; JAX logs that as an
    # error with a traceback, which is what the user asked for here, not news
    import logging

    logging.getLogger("jax._src.debugging").setLevel(logging.CRITICAL)
    logging.getLogger("jax._src.callback").setLevel(logging.CRITICAL)


def _partial_result(monitor, sc):
    """A Result of the save times a stopped run passed (None: none)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .sim._result import build_result

    got = monitor.saved()
    if got is None:
        return None
    ts, out = got
    # the contact loop also evaluates (and discards) outputs at segment starts
    keep = np.isin(ts, np.asarray(sc.ts))
    if not np.any(keep):
        return None
    ts, out = ts[keep], jax.tree_util.tree_map(lambda a: a[keep], out)
    return build_result(sc, ts, out, np.full(len(ts), np.nan), jnp.asarray(monitor.steps), jnp.asarray(0))


def cmd_simulate(args) -> int:
    import numpy as np

    from .io import load_scenario, write_force_csv, write_result_npz
    from .io._runfolder import RunFolder
    from .plot import animate, plot_snapshots
    from .sim._material import Material
    from .sim._modes import mode_from_name
    from .sim._monitor import RunMonitor
    from .sim._simulate import simulate

    sf = _heartbeat(
        lambda: load_scenario(args.scenario), f"building the mesh and matrices of {args.scenario}", args.quiet
    )
    sc = sf.scenario
    if args.mode:
        sc = sc.replace(mode=mode_from_name(args.mode))
    mat = sf.material
    if mat is None:
        if not args.preset:
            print(f"error: {args.scenario} has no [material] section (pass --preset)", file=sys.stderr)
            return 2
        mat = Material.preset(args.preset)
    folder = RunFolder(args.out, " ".join(["rheojax", *sys.argv[1:]]), overwrite=args.overwrite)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    if folder.removed:
        say(f"removed {len(folder.removed)} file(s) of the previous run in {folder.path} (listed in its manifest)")
    monitor = RunMonitor(sc.end_time) if _monitored(args) else None
    say(
        f"{sc.mesh.n_nodes:,} nodes, {sc.mode.name}: compiling the simulation "
        + ("(not cached while the live status is shown) ..." if monitor else "(cached after the first run) ...")
    )
    _quiet_callback_logs()
    t0 = time.perf_counter()
    partial = False
    res: Any
    try:
        res = _run_interruptibly(lambda: simulate(mat, sc, progress=monitor or False), monitor)
    except Interrupted:
        assert monitor is not None
        monitor.close()
        res = _partial_result(monitor, sc)
        if res is None:
            folder.finish(partial=True, stopped_at_s=0.0)
            print("interrupted before the first save time: nothing to write", file=sys.stderr)
            return 130
        partial = True
    if monitor is not None:
        monitor.close()
    wall = time.perf_counter() - t0
    write_force_csv(folder.file("force.csv"), res.ts, res.force)
    write_result_npz(folder.file("result.npz"), res)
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
    if partial:
        summary["partial"] = True
        summary["stopped_at_s"] = float(np.asarray(res.ts)[-1])
    if res.instrument_forces is not None and not partial:
        summary["events"] = int(res.n_events)
        summary["switch_time_s"] = None if np.isnan(float(res.switch_time)) else float(res.switch_time)
        summary["contact_lost_s"] = {
            i.name: (None if np.isnan(float(t)) else float(t))
            for i, t in zip(sc.instruments, np.asarray(res.contact_lost))
        }
    if res.instrument_forces is not None:
        x = sc.mesh.nodes + np.asarray(res.u)[-1]
        top = int(np.argmax(sc.mesh.nodes[:, 1]))
        summary["final_top_height_m"] = float(x[top, 1])
        summary["final_top_displacement_m"] = float(np.asarray(res.u)[-1, top, 1])
        _instrument_csv(folder.file("instrument_forces.csv"), res, sc)
    if not args.no_plots:
        t_end = float(np.asarray(res.ts)[-1])
        snaps = [t for t in sf.snapshots if t <= t_end]
        res.plot(folder.file("simulation.png"), times=snaps, title=Path(args.scenario).stem)
        if snaps and sc.mesh.dim == 2:
            plot_snapshots(res, snaps, folder.file("snapshots.png"))
        if sf.animation and sc.mesh.dim == 2:
            animate(res, folder.file(sf.animation))
    if sc.mesh.dim == 3:
        from .io import write_vtu_series

        pvd = write_vtu_series(res, folder.file("vtu"), Path(args.scenario).stem, every=max(1, len(res.ts) // 100))
        summary["vtu"] = str(pvd)
    folder.file("summary.json").write_text(json.dumps(summary, indent=2))
    folder.finish(partial=partial, **({"stopped_at_s": summary["stopped_at_s"]} if partial else {}))
    if not args.quiet:
        print(json.dumps(summary, indent=2))
        print(f"wrote {folder.path}/: " + ", ".join(folder.files))
    if partial:
        print(
            f"interrupted at t = {summary['stopped_at_s']:.6g} s of {sc.end_time:g} s: wrote the results so far "
            f"(marked partial in summary.json and {folder.path}/manifest.json)",
            file=sys.stderr,
        )
        return 130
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

    from .estimate import geometry_factor, push_hold_force
    from .io import write_force_csv, write_result_npz
    from .io._runfolder import RunFolder
    from .mesh._mesh import rectangle
    from .plot import plot_force
    from .sim._material import Material
    from .sim._modes import mode_from_name
    from .sim._protocol import push_hold_release
    from .sim._scenario import Body, flat_compression
    from .sim._simulate import simulate

    folder = RunFolder(args.out, "rheojax demo", overwrite=args.overwrite)
    out = folder.path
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
        write_force_csv(folder.file(f"force_{tag}.csv"), res.ts, res.force)
        write_result_npz(folder.file(f"result_{tag}.npz"), res)
        res.plot(folder.file(f"simulation_{tag}.png"), times=[0.0, 5.0, 10.0, 20.0], title=f"clay, {mode}")
        curves[f"FE {mode}"] = (np.asarray(res.ts), np.asarray(res.force))
    G = geometry_factor(sc, mat.poisson).G
    t = np.linspace(0, 10, 201)[:-1]
    curves["Eq. 5-6 (analytic)"] = (t, np.asarray(push_hold_force(mat, G, 1e-3, 5.0, t)))
    plot_force(curves, folder.file("force_vs_analytic.png"), title="clay: FE vs the paper's analytic force")

    # a fit: first choose the test (the FE route's Fisher information at a clay prior,
    # with the noise the data will have), then fit a synthetic experiment of it
    from .estimate._compare import compare, format_table, plot_comparison
    from .estimate._design import choose_protocol, predicted_errors
    from .plot import plot_design

    force_noise, marker_noise = 0.002, 5e-6
    print(
        "designing the fit's test: which push-hold-recovery test determines every parameter? "
        "(FE route's Fisher information, clay prior, force noise 0.2 % of peak, markers 5 µm) ..."
    )
    coarse = rectangle(0.03, 0.015, 6, 3)  # the information hardly depends on the mesh
    designs = []
    for hold, end in DEMO_TESTS:
        test = _demo_test(mat, coarse, body, hold, end)
        label = f"hold {hold:g} s, record {end:g} s"
        designs.append(predicted_errors(mat, test, label=label, force_noise=force_noise, marker_noise=marker_noise))
        name, worst = designs[-1].worst
        print(f"  {label:>28}: least determined {name} ± {100 * worst:.3g} %")
    k = choose_protocol(designs, target=DEMO_TARGET)
    chosen = designs[k]
    lesson = "\n".join(d.table() for d in designs)
    folder.file("design.txt").write_text(lesson + "\n")
    plot_design(designs, folder.file("design.png"), target=DEMO_TARGET, chosen=k)
    print(f"chosen: {chosen.label} (every parameter within ± {100 * DEMO_TARGET:g} %)")
    short = designs[0]
    name, worst = short.worst
    print(
        f"lesson: the short test ({short.label}) cannot determine {name} (± {100 * worst:.3g} %): the slow "
        f"branch relaxes over minutes; see design.txt / design.png"
    )
    hold, end = DEMO_TESTS[k]
    print(f"fit: synthetic clay experiment of the chosen test ({chosen.label}), both routes ...")
    exp = _demo_test(mat, mesh, body, hold, end, force_noise=force_noise, marker_noise=marker_noise)
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = compare(exp, truth=mat)
    table = format_table(res)
    print(table)
    for w in caught:
        print(f"warning: {w.message}")
    (folder.file("fit_comparison.txt")).write_text(table + "\n")
    plot_comparison(res, exp, folder.file("fit_comparison.png"))
    folder.finish()
    print(f"wrote plots and data to {out}/")
    return 0


DEMO_TESTS = ((5.0, 20.0), (5.0, 120.0), (300.0, 900.0))
"""The demo's candidate tests (hold, record length in s; a 5 s push at 1 mm/s), shortest first."""
DEMO_TARGET = 0.1
"""The demo's test must determine every parameter to this relative standard error."""


def _demo_test(mat, mesh, body, hold: float, end: float, *, force_noise: float = 0.0, marker_noise: float = 0.0):
    """A synthetic push (5 s at 1 mm/s) - hold - recovery experiment of the demo: force
    samples dense while pushed, a held frame and a recovery track of camera frames."""
    import numpy as np

    from .estimate._synthetic import synthetic_experiment
    from .sim._protocol import push_hold_release
    from .sim._scenario import flat_compression

    t_r = 5.0 + hold
    prot = push_hold_release(1e-3, 5.0, hold, end)
    sc = flat_compression(mesh, prot, body=body)
    frames = np.r_[0.0, t_r - 0.1, t_r + np.geomspace(0.2, end - t_r, 10)]
    ft = np.unique(np.r_[np.linspace(0, t_r, 401), np.linspace(t_r, end, 101)])
    return synthetic_experiment(
        mat,
        sc.replace(rtol=1e-10),
        frame_times=frames,
        force_times=ft,
        force_noise=force_noise,
        marker_noise=marker_noise,
        seed=1,
    )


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


def cmd_fit(args) -> int:  # noqa: C901 - one command's steps in order
    from .estimate._compare import compare, evaluate, format_table, plot_comparison
    from .estimate._fe_route import estimate_analytic, fit_fe, initial_guess, param_names
    from .io import load_experiment
    from .io._runfolder import RunFolder
    from .sim._material import Material
    from .sim._modes import mode_from_name

    exp = _heartbeat(lambda: load_experiment(args.experiment), f"reading {args.experiment}", args.quiet)
    mode = mode_from_name(args.mode) if args.mode else None
    truth = _read_truth(args.truth) if args.truth else None
    n_fe = len(param_names(args.branches, args.fit_c3))
    if args.route in ("fe", "both"):
        exp.require_force("fe", n_fe)
    exp.require_force("analytic", 2 * args.branches + int(args.fit_c3))  # the analytic route starts the FE one
    folder = RunFolder(args.out, " ".join(["rheojax", *sys.argv[1:]]), overwrite=args.overwrite)
    out = folder.path
    say = (lambda *a: None) if args.quiet else print
    if folder.removed:
        say(f"removed {len(folder.removed)} file(s) of the previous run in {out} (listed in its manifest)")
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
        folder.file("comparison.txt").write_text(table + "\n")
        folder.file("comparison.json").write_text(json.dumps(_jsonable(res), indent=2))
        plot_comparison(res, exp, folder.file("fit.png"))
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
            assert isinstance(mat, Material)  # the CLI fits one material
            params["wall_s"] = fe.wall_s
        ev = evaluate(mat, exp)
        params["force_rms_N"], params["shape_rms_m"] = ev["force_rms_N"], ev.get("shape_rms_m")
        plot_comparison({"routes": {args.route: {"eval": ev}}}, exp, folder.file("fit.png"))
        say(json.dumps(params, indent=2))
    params["route"] = args.route
    params["units"] = {"poisson": "1", "E": "Pa", "c, alpha, c3": "Pa s"}
    folder.file("params.json").write_text(json.dumps(_jsonable(params), indent=2))
    problems = fit_problems(params, exp)
    if problems:
        params["problems"] = problems
        folder.file("params.json").write_text(json.dumps(_jsonable(params), indent=2))
    folder.finish(problems=problems)
    say(f"wrote {out}/params.json and fit.png")
    if problems:
        for p in problems:
            print(f"error: the fit is not trustworthy: {p}", file=sys.stderr)
        return 3
    return 0


def _read_truth(path: str):
    from .io import DataError
    from .io._files import read_text
    from .sim._material import Material, MaterialError

    p = Path(path)
    try:
        return Material.from_dict(json.loads(read_text(p, "--truth", DataError)))
    except json.JSONDecodeError as e:
        raise DataError(f"--truth {p} line {e.lineno}: not valid JSON ({e.msg})") from None
    except (KeyError, TypeError, MaterialError) as e:
        raise DataError(f"--truth {p}: not a material's parameters ({e})") from None


def fit_problems(params: dict, experiment) -> list[str]:
    """Why a finished fit cannot be trusted (empty: no reason found): a force residual
    no better than a constant's, or moduli and viscosities that are not physical for a
    body that carried the measured force."""
    import numpy as np

    out = []
    f = np.asarray(experiment.force)
    spread = float(np.sqrt(np.mean((f - f.mean()) ** 2)))
    routes = params.get("routes") or {params.get("route", "fit"): params}
    for name, r in routes.items():
        rms = r.get("force_rms_N")
        if rms is not None and np.isfinite(rms) and spread > 0 and rms >= 0.9 * spread:
            out.append(
                f"the {name} route's force residual ({rms:.3g} N RMS) is no better than a constant's "
                f"({spread:.3g} N): the model does not describe these data"
            )
        if rms is not None and not np.isfinite(rms):
            out.append(f"the {name} route's fitted force is not finite")
        E = [v for k, v in r.items() if k.startswith("E") and k[1:].isdigit()]
        if any(not (np.isfinite(e) and e > 1.0) for e in E):
            out.append(f"the {name} route's moduli {E} Pa are not physical for a solid (E ≤ 1 Pa)")
    return out


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("rheojax-fe")
    except PackageNotFoundError:
        ver = "unknown (not installed)"
    p = argparse.ArgumentParser(prog="rheojax", description="Finite elements for rheological objects (JAX).")
    p.add_argument("--version", action="version", version=f"rheojax {ver}")
    sub = p.add_subparsers(dest="command", required=True)

    def common(q, out_default=None):
        q.add_argument("--out", required=out_default is None, default=out_default, help="output folder")
        q.add_argument("--overwrite", action="store_true", help="write into a non-empty folder not written by rheojax")
        q.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")

    s = sub.add_parser("simulate", help="run a scenario file, write force.csv, result.npz and plots")
    s.add_argument("scenario", help="scenario TOML file")
    common(s)
    s.add_argument("--mode", choices=("quasi-static", "dynamic"), help="override [solver] mode")
    s.add_argument("--preset", help="material preset if the file has no [material]")
    s.add_argument("--no-plots", action="store_true")
    s.add_argument("--quiet", action="store_true")
    g = s.add_mutually_exclusive_group()
    g.add_argument(
        "--progress",
        action="store_true",
        help="live status, and partial results on Ctrl-C, also without a terminal (default: on a terminal)",
    )
    g.add_argument("--no-progress", action="store_true", help="no live status (the run is then cacheable)")
    s.set_defaults(func=cmd_simulate)
    f = sub.add_parser("fit", help="estimate parameters from an experiment file, write params.json and plots")
    f.add_argument("experiment", help="experiment TOML file (a scenario file with [data], without [material])")
    common(f)
    f.add_argument("--route", choices=("analytic", "fe", "both"), default="both")
    f.add_argument("--mode", choices=("quasi-static", "dynamic"), help="simulation mode of the FE route")
    f.add_argument("--branches", type=int, default=2, help="number of Maxwell branches")
    f.add_argument("--fit-c3", action="store_true", help="also fit the parallel dashpot c3")
    f.add_argument("--truth", help="params.json with known parameters (synthetic data): report errors")
    f.add_argument("--quiet", action="store_true")
    f.set_defaults(func=cmd_fit)
    d = sub.add_parser("demo", help="the main demo: simulations of a clay sample and a fit, plots")
    common(d, out_default="demo_out")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    # diffrax checks its inputs with equinox runtime errors, which are host callbacks, and
    # JAX does not cache computations holding callbacks: errors become NaNs instead
    # (equinox reads this on import), and rheojax checks the results on the host.
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    try:
        args = build_parser().parse_args(argv)
        return _main(args)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130


def _main(args) -> int:
    import warnings

    from ._resources import ResourceError
    from .io import DataError
    from .io._runfolder import OutputFolderError
    from .mesh._mesh import MeshError
    from .sim._material import MaterialError
    from .sim._scenario import ScenarioError
    from .sim._simulate import SimulationError

    warnings.formatwarning = lambda message, category, *a, **k: f"warning: {message}\n"
    _enable_x64()
    _enable_cache(args)
    try:
        return args.func(args)
    except (ScenarioError, MeshError, DataError, MaterialError, FileNotFoundError, OutputFolderError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (SimulationError, ResourceError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def entry() -> None:
    """The ``rheojax`` command: :func:`main`, then exit; a Ctrl-C while the process
    shuts down (JAX's exit handlers) is ignored, the work being done."""
    import signal

    code = main()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    entry()
