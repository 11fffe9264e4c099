"""``rheojax sweep SWEEP.toml --out DIR [--workers N | --scheduler ADDRESS]``: one
scenario for a table of parameter sets, in chunks (on a Dask cluster where asked),
every finished chunk kept in ``DIR/store`` so that the same command run again
resumes; the results as a table (one row per member) and arrays."""

from __future__ import annotations

import csv
import functools
import json
import sys
import time
from typing import cast

from jaxtyping import Array, Float


def member_curves(result, top: int, axis: int) -> dict[str, Float[Array, " T"]]:
    """What a sweep keeps of each member: the force and the top node's displacement."""
    return {"force": result.force, "top": result.u[:, top, axis]}


def cmd_sweep(args) -> int:
    import numpy as np

    from ..io import RunFolder, load_sweep
    from ..sim import Material
    from ..sweep import stack, sweep_simulate

    if (args.workers is not None or args.scheduler is not None) and not _have_dask():
        print('error: --workers and --scheduler need Dask: pip install -e ".[distributed]"', file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print(f"error: --workers must be at least 1, got {args.workers}", file=sys.stderr)
        return 2
    sw = load_sweep(args.sweep)
    batch = cast(Material, stack(sw.materials))
    sc = sw.scenario_file.scenario
    folder = RunFolder(args.out, " ".join(["rheojax", *sys.argv[1:]]), overwrite=args.overwrite)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    axis = sc.mesh.dim - 1
    top = int(np.argmax(sc.mesh.nodes[:, axis]))
    outputs = functools.partial(member_curves, top=top, axis=axis)
    executor, where = _executor(args)
    store = folder.path / "store"  # not in the manifest: a rerun keeps it and resumes
    say(f"{len(sw.materials)} members of {sw.scenario_file.path}, {where}; finished chunks kept in {store}")
    t0 = time.perf_counter()
    try:
        out, ok = sweep_simulate(
            batch,
            sc,
            outputs=outputs,
            executor=executor,
            store=store,
            chunk_size=sw.chunk_size,
            progress=not args.quiet,
            with_status=True,
        )
    except KeyboardInterrupt:
        print(f"\ninterrupted: the finished chunks are in {store}; run the same command to resume", file=sys.stderr)
        return 130
    finally:
        if executor is not None:
            executor.close()
    wall = time.perf_counter() - t0
    force, disp, ok = np.asarray(out["force"]), np.asarray(out["top"]), np.asarray(ok)
    height0 = float(sc.mesh.nodes[top, axis])
    unit = sc.body.force_unit(sc.mesh.dim)
    peak_key = "peak_force_N" if unit == "N" else "peak_force_N_per_m"
    with open(folder.file("sweep.csv"), "w", newline="") as fh:
        fh.write(f"# {peak_key}: {unit}, final_top_height_m: m; status: ok | failed (non-finite or max_steps)\n")
        w = csv.writer(fh)
        w.writerow(["member", *sw.names, "status", peak_key, "final_top_height_m"])
        for k in range(len(ok)):
            w.writerow(
                [k, *(repr(float(v)) for v in sw.values[k])]
                + ["ok" if ok[k] else "failed", repr(float(np.max(force[k]))), repr(height0 + float(disp[k, -1]))]
            )
    np.savez_compressed(
        folder.file("sweep.npz"),
        t=np.asarray(sc.ts),
        force=force,
        top_displacement=disp,
        parameter_names=np.asarray(sw.names),
        parameters=sw.values,
        ok=ok,
    )
    summary = {
        "sweep": str(args.sweep),
        "members": len(ok),
        "failed": int(np.sum(~ok)),
        "wall_time_s": round(wall, 3),
        "where": where,
    }
    folder.file("summary.json").write_text(json.dumps(summary, indent=2))
    folder.finish()
    say(f"wrote {folder.path}/: " + ", ".join(folder.files) + f" ({wall:.1f} s)")
    return 0


def _executor(args):
    """(the executor, where the chunks run) from --workers / --scheduler."""
    if args.workers is None and args.scheduler is None:
        return None, "in this process"
    if args.scheduler is not None:
        from distributed import Client

        return Client(args.scheduler), f"on the Dask scheduler at {args.scheduler}"
    from ..sweep import local_cluster

    return local_cluster(args.workers), f"on a local Dask cluster of {args.workers} workers"


def _have_dask() -> bool:
    import importlib.util

    return importlib.util.find_spec("distributed") is not None
