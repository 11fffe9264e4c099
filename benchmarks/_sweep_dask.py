"""``bench_sweep.py --executor dask``: the sweeps on a Dask LocalCluster of single-
threaded worker processes (one per core) against a loop of the jitted single run on one
core, in the same run. Prints one JSON line.

* ``sims``: N quasi-static simulations of the 91-node flat clay example (random
  materials), ``sweep_simulate(..., executor=client)`` against a loop of
  ``jax.jit(simulate)``.
* ``fits``: N four-step fits (noise realisations of the example experiment),
  ``sweep_four_step(..., executor=client)`` against a loop of the jitted estimator.

For each: the first call on the cluster (the workers compile), the median of repeated
calls (compiled once per worker), the speedup over the loop and over the same sweep
run in this process on one core, the efficiency (speedup /
workers) and the overhead per chunk: (workers x wall - loop) / chunks, the time a chunk
costs beyond its share of the work (scheduling, transfer, imbalance). From those, the
time of 10^6 four-step fits on 100 such workers, on paper.

* ``ceiling``: the machine's own limit, without Dask in the timed part: every worker
  runs the same jitted loop over its share of the simulations at the same time, timed
  inside the worker. ``ceiling_speedup`` = loop / the slowest worker's time: what two
  busy cores give when nothing is scheduled or transferred; ``slowdown_per_member`` =
  a busy worker's time per member over the lone loop's.

The cluster starts before this process touches JAX; then this process is pinned to one
core for the loop (the workers idle meanwhile).
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).parents[1]


def _small(sc):
    """The example at small strain: what this benchmark has always timed (the example
    itself runs finite strain)."""
    import dataclasses

    import rheojax as rj

    return sc.replace(body=dataclasses.replace(sc.body, kinematics=rj.Small()))


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def main(n: int, n_fits: int, repeats: int, workers: int, chunks_per_worker: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from rheojax.sweep import local_cluster

    t0 = time.perf_counter()
    client = local_cluster(workers)
    startup = time.perf_counter() - t0
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # the loop: one core
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from _timing import timed_calls

    import rheojax as rj
    from rheojax.estimate import FourStepData, four_step_estimator, random_materials
    from rheojax.io import load_experiment, load_scenario
    from rheojax.sweep import stack, sweep_four_step, sweep_simulate

    def peak(r):
        return r.force.max()

    out = {"bench": "sweep_dask", "workers": workers, "cluster_startup_s": round(startup, 2)}
    sc = _small(load_scenario(ROOT / "examples" / "clay_flat.toml").scenario)
    mats = random_materials(n)
    batch = stack(mats)
    one = jax.jit(lambda m: rj.simulate(m, sc, throw=False).force.max())
    jax.block_until_ready(one(mats[0]))
    t0 = time.perf_counter()
    loop = [float(one(m)) for m in mats]
    t_loop = time.perf_counter() - t0
    chunk = -(-n // (chunks_per_worker * workers))
    _, _, t_local = timed_calls(lambda: sweep_simulate(batch, sc, outputs=peak), repeats)
    out["sims_local_sweep_one_core_s"] = round(t_local, 3)
    out["sims"] = _cluster_part(
        lambda: sweep_simulate(batch, sc, outputs=peak, executor=client, chunk_size=chunk),
        t_loop,
        n,
        chunk,
        workers,
        repeats,
        np.asarray(loop),
    )
    log("sims", out["sims"])
    out["ceiling"] = _ceiling(client, n, workers, t_loop)
    log("ceiling", out["ceiling"])

    exp = load_experiment(ROOT / "examples" / "experiment_clay" / "experiment.toml")
    est, data = four_step_estimator(exp)
    rng = np.random.default_rng(0)
    scale = 0.002 * float(np.max(np.abs(data.force)))
    datas = [
        FourStepData(
            data.t, data.force + scale * rng.normal(size=data.force.shape), data.weight, data.u_held, data.u_rec
        )
        for _ in range(n_fits)
    ]
    jax.block_until_ready(est(datas[0]))
    t0 = time.perf_counter()
    loop_e = [float(jax.block_until_ready(est(d)).E[0]) for d in datas]
    t_loop = time.perf_counter() - t0
    fb = stack(datas)
    chunk = -(-n_fits // (chunks_per_worker * workers))
    _, _, t_local = timed_calls(lambda: sweep_four_step(est, fb).E[:, 0], repeats)
    out["fits_local_sweep_one_core_s"] = round(t_local, 3)
    out["fits"] = _cluster_part(
        lambda: sweep_four_step(est, fb, executor=client, chunk_size=chunk).E[:, 0],
        t_loop,
        n_fits,
        chunk,
        workers,
        repeats,
        np.asarray(loop_e),
    )
    log("fits", out["fits"])
    for part in ("sims", "fits"):  # the cluster against the same sweep in this process, on one core
        out[part]["speedup_vs_local_sweep"] = round(out[f"{part}_local_sweep_one_core_s"] / out[part]["cluster_s"], 2)
    f = out["fits"]
    per_fit = f["cluster_s"] * workers / n_fits  # worker-seconds per fit, overheads included
    out["paper_1e6_fits_on_100_workers_s"] = round(1e6 * per_fit / 100, 1)
    client.close()
    print(json.dumps(out))


def _loop_on_worker(n: int, lo: int, hi: int) -> float:
    # a worker's share [lo, hi) of the simulations, looped over the jitted single run
    # (compiled and warmed first); returns the loop's time
    import jax

    jax.config.update("jax_enable_x64", True)
    import rheojax as rj
    from rheojax.estimate import random_materials
    from rheojax.io import load_scenario

    sc = _small(load_scenario(ROOT / "examples" / "clay_flat.toml").scenario)
    mats = random_materials(n)[lo:hi]
    one = jax.jit(lambda m: rj.simulate(m, sc, throw=False).force.max())
    jax.block_until_ready(one(mats[0]))
    t0 = time.perf_counter()
    for m in mats:
        jax.block_until_ready(one(m))
    return time.perf_counter() - t0


def _ceiling(client, n, workers, t_loop):
    addrs = sorted(client.scheduler_info()["workers"])[:workers]
    share = -(-n // workers)
    futures = [
        client.submit(_loop_on_worker, n, k * share, min(n, (k + 1) * share), workers=[a], pure=False)
        for k, a in enumerate(addrs)
    ]
    times = client.gather(futures)
    return {
        "worker_loop_s": [round(t, 3) for t in times],
        "ceiling_speedup": round(t_loop / max(times), 2),
        "slowdown_per_member": round(float(sum(times) / n) / (t_loop / n), 3),
    }


def _cluster_part(run, t_loop, n, chunk, workers, repeats, loop_values):
    import numpy as np
    from _timing import timed_calls

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first, t_first, wall = timed_calls(run, repeats)
    first = np.asarray(first)
    chunks = -(-n // chunk)
    return {
        "n": n,
        "chunk_size": chunk,
        "chunks": chunks,
        "loop_s": round(t_loop, 3),
        "cluster_first_s": round(t_first, 3),
        "cluster_s": round(wall, 3),
        "speedup": round(t_loop / wall, 2),
        "efficiency": round(t_loop / wall / workers, 3),
        "overhead_ms_per_chunk": round(1e3 * (workers * wall - t_loop) / chunks, 2),
        "max_rel_diff_vs_loop": float(np.max(np.abs(first - loop_values) / np.maximum(np.abs(loop_values), 1e-300))),
    }
