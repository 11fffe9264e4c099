"""``rheojax simulate SCENARIO.toml --out DIR``: run a scenario file, write the force,
the result arrays, a summary and plots."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from ._process import Interrupted, heartbeat, monitored, quiet_callback_logs, run_interruptibly


def cmd_simulate(args) -> int:
    from ..io import RunFolder

    loaded = _load(args)
    if loaded is None:
        return 2
    sf, sc, mat = loaded
    folder = RunFolder(args.out, " ".join(["rheojax", *sys.argv[1:]]), overwrite=args.overwrite)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    if folder.removed:
        say(f"removed {len(folder.removed)} file(s) of the previous run in {folder.path} (listed in its manifest)")
    if sc.mesh.dim == 3 and not _have_meshio():
        print(
            "note: meshio is not installed, so the ParaView (VTU) series is skipped; "
            "pip install 'rheojax-fe[mesh]' to write it",
            file=sys.stderr,
        )
    t0 = time.perf_counter()
    res, partial = _solve(mat, sc, monitored(args), say)
    if res is None:
        folder.finish(partial=True, stopped_at_s=0.0)
        print("interrupted before the first save time: nothing to write", file=sys.stderr)
        return 130
    summary = _summary(args, sc, mat, res, time.perf_counter() - t0, partial)
    _write(folder, args, sf, sc, res, summary)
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


def _have_meshio() -> bool:
    import importlib.util

    return importlib.util.find_spec("meshio") is not None


def _load(args):
    """(scenario file, scenario, material), or None where the file names no material."""
    from ..io import load_scenario
    from ..sim import Material
    from ..sim._modes import mode_from_name

    given = Material.from_file(args.material) if args.material else None  # a bad file fails before any work
    sf = heartbeat(
        lambda: load_scenario(args.scenario), f"building the mesh and matrices of {args.scenario}", args.quiet
    )
    sc = sf.scenario if not args.mode else sf.scenario.replace(mode=mode_from_name(args.mode))
    mat = given if given is not None else sf.material
    if mat is None:
        if not args.preset:
            print(f"error: {args.scenario} has no [material] section (pass --preset or --material)", file=sys.stderr)
            return None
        mat = Material.preset(args.preset)
    return sf, sc, mat


def _solve(mat, sc, watch, say) -> tuple[Any, bool]:
    """(result, partial): the whole run, or what it computed before a Ctrl-C or a
    SIGTERM (None: nothing)."""
    from ..sim import RunMonitor, simulate

    monitor = RunMonitor(sc.end_time, stream=watch.stream, refresh=watch.refresh) if watch.record else None
    say(
        f"{sc.mesh.n_nodes:,} nodes, {sc.mode.name}: compiling the simulation "
        + (
            "(not cached, so that an interrupted run keeps its results; --no-progress caches it) ..."
            if monitor
            else "(cached after the first run) ..."
        )
    )
    quiet_callback_logs()
    try:
        res = run_interruptibly(lambda: simulate(mat, sc, progress=monitor or False), monitor)
    except Interrupted:
        assert monitor is not None
        monitor.close()
        return _partial_result(monitor, sc), True
    if monitor is not None:
        monitor.close()
    return res, False


def _partial_result(monitor, sc):
    """A Result of the save times a stopped run passed (None: none)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ..sim._result import build_result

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


def _summary(args, sc, mat, res, wall: float, partial: bool) -> dict:
    """summary.json: the run's size, cost and headline results."""
    import numpy as np

    summary = {
        "scenario": str(args.scenario),
        "mode": sc.mode.name,
        "nodes": sc.mesh.n_nodes,
        "elements": sc.mesh.n_elements,
        "steps": int(res.num_steps),
        "rejected_steps": int(res.num_rejected),
        "wall_time_s_including_compile": round(wall, 3),
        ("peak_force_N" if res.force_unit == "N" else "peak_force_N_per_m"): float(np.max(res.force)),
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
    return summary


def _write(folder, args, sf, sc, res, summary: dict) -> None:
    """The run's files: force.csv, result.npz, instrument forces, plots, ParaView
    series (3D) and summary.json (which gains the series' name)."""
    import numpy as np

    from ..io import write_force_csv, write_result_npz, write_table_csv, write_vtu_series
    from ..plot import animate, plot_snapshots

    write_force_csv(folder.file("force.csv"), res.ts, res.force, unit=res.force_unit)
    write_result_npz(folder.file("result.npz"), res)
    if res.instrument_forces is not None:
        forces = np.asarray(res.instrument_forces)
        write_table_csv(
            folder.file("instrument_forces.csv"),
            res.ts,
            {i.name: forces[:, k] for k, i in enumerate(sc.instruments)},
            f"forces: {res.force_unit} (compression positive)",
            res.force_unit,
        )
    if not args.no_plots:
        t_end = float(np.asarray(res.ts)[-1])
        snaps = [t for t in sf.snapshots if t <= t_end]
        res.plot(folder.file("simulation.png"), times=snaps, title=Path(args.scenario).stem)
        if snaps and sc.mesh.dim == 2:
            plot_snapshots(res, snaps, folder.file("snapshots.png"))
        if sf.animation and sc.mesh.dim == 2:
            animate(res, folder.file(sf.animation))
    if sc.mesh.dim == 3 and _have_meshio():
        every = max(1, len(res.ts) // 100)
        summary["vtu"] = str(write_vtu_series(res, folder.file("vtu"), Path(args.scenario).stem, every=every))
    folder.file("summary.json").write_text(json.dumps(summary, indent=2))
