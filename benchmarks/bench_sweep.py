"""Sweep benchmark (issue: batched sweeps). Prints one JSON line.

Throughput of the public sweep API against a Python loop of the same jitted single
runs, in the same process (XLA single-threaded unless XLA_FLAGS is set):

* ``qs91``: 64 quasi-static simulations of the 91-node flat clay example, random
  materials -- ``sweep_simulate`` (Sequential, the CPU default; Lockstep; and
  PerMember = vmap) against a loop of ``jax.jit(simulate)``.
* ``qs1k``: the same on a ~1,000-node flat sample.
* ``dyn91``: 64 dynamic simulations, 91 nodes.
* ``fits``: four-step fits (noise realisations of the example experiment) with
  ``sweep_four_step`` (Sequential, the CPU default, and PerMember = vmap) against a
  loop of the jitted estimator.
* ``fits4k``: 4,096 fits in chunks of 256 with the progress bar (not in the default
  parts: minutes).

For each: the first call (compilation included), the median of repeated calls (the
compiled function is cached: no recompilation), the loop, the speedup, the step
counts (lockstep: the batch's; loop: the members' median and maximum) and the cost per
member.

With ``--host-devices N`` XLA gets N single-threaded CPU devices (one per core, no
pinning) and the sweeps shard each batch over them; the loop runs on one.

Usage: python benchmarks/bench_sweep.py [--n 64] [--repeats 3] [--parts qs91,qs1k,dyn91,fits,fits4k]
       [--n-fits 256] [--n-chunked 4096] [--chunk 256] [--host-devices 2]
       python benchmarks/bench_sweep.py --executor dask [--n 1024] [--n-fits 1024] [--workers 2]
       (a Dask LocalCluster against the one-core loop: benchmarks/_sweep_dask.py)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

from _timing import single_threaded, timed_calls


def _host_devices() -> int:
    # read before jax starts: --host-devices N gives XLA N CPU devices (one per core,
    # each single-threaded), over which the sweeps shard their batch; the loop runs
    # on one of them
    for i, a in enumerate(sys.argv):
        if a == "--host-devices" and i + 1 < len(sys.argv):
            return int(sys.argv[i + 1])
        if a.startswith("--host-devices="):
            return int(a.split("=", 1)[1])
    return 1


_DASK = "--executor" in sys.argv  # the sweeps on a Dask cluster: benchmarks/_sweep_dask.py
if _DASK and __name__ == "__main__":  # (the cluster's spawned workers import this file too)
    import argparse as _ap

    import _sweep_dask

    _p = _ap.ArgumentParser()
    _p.add_argument("--executor", choices=("dask",), required=True)
    _p.add_argument("--n", type=int, default=1024)
    _p.add_argument("--n-fits", type=int, default=1024)
    _p.add_argument("--repeats", type=int, default=3)
    _p.add_argument("--workers", type=int, default=2)
    _p.add_argument("--chunks-per-worker", type=int, default=4)
    _a = _p.parse_args()
    _sweep_dask.main(_a.n, _a.n_fits, _a.repeats, _a.workers, _a.chunks_per_worker)
    sys.exit(0)

if _DASK:
    pass  # a worker of the cluster: it sets itself up
elif _host_devices() > 1:
    os.environ.setdefault(
        "XLA_FLAGS",
        f"--xla_force_host_platform_device_count={_host_devices()} --xla_cpu_multi_thread_eigen=false",
    )
else:
    single_threaded()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import rheojax as rj  # noqa: E402
from rheojax.estimate import random_materials  # noqa: E402
from rheojax.io import load_experiment  # noqa: E402
from rheojax.sweep import (  # noqa: E402
    Lockstep,
    PerMember,
    Sequential,
    deadlock_risk,
    stack,
    sweep_four_step,
    sweep_simulate,
)

ROOT = Path(__file__).parents[1]


def log(*a):
    print(*a, file=sys.stderr, flush=True)


timed = timed_calls


def sims(name, sc, n, repeats, out):
    mats = random_materials(n)
    batch = stack(mats)
    one = jax.jit(lambda m: rj.simulate(m, sc, throw=False))
    r0 = jax.block_until_ready(one(mats[0]))  # compile the loop's function
    t0 = time.perf_counter()
    loop_steps = []
    for m in mats:
        loop_steps.append(int(jax.block_until_ready(one(m)).num_steps))
    t_loop = time.perf_counter() - t0
    del r0
    row = {"nodes": sc.mesh.n_nodes, "n": n, "loop_s": round(t_loop, 4)}
    row["loop_steps_median"], row["loop_steps_max"] = int(np.median(loop_steps)), int(max(loop_steps))
    for label, strat in (("sequential", Sequential()), ("lockstep", Lockstep()), ("vmap", PerMember())):
        if label != "sequential" and deadlock_risk() is not None:
            # seen: 64 vmapped 1,035-node runs on two host devices hung at 0 % CPU, both
            # XLA pool threads in lapack_dpotrf_ffi -> ParallelBatchMap (README)
            row[label] = _skipped()
            continue
        res, first, med = timed(
            lambda s=strat: sweep_simulate(batch, sc, outputs=_steps_and_force, strategy=s), repeats
        )
        row[f"{label}_first_s"] = round(first, 3)
        row[f"{label}_s"] = round(med, 4)
        row[f"{label}_speedup"] = round(t_loop / med, 2)
        row[f"{label}_ms_per_member"] = round(1e3 * med / n, 3)
        row[f"{label}_steps"] = int(np.max(np.asarray(res[0])))
    row["loop_ms_per_member"] = round(1e3 * t_loop / n, 3)
    out[name] = row
    log(name, row)


def _skipped():
    return {"skipped": "batched LAPACK kernels on a pool of several threads: " + str(deadlock_risk())}


def _steps_and_force(r):
    return r.num_steps, r.force


def _noisy_fits(n, seed=0):
    from rheojax.estimate import FourStepData, four_step_estimator

    exp = load_experiment(ROOT / "examples/experiment_clay/experiment.toml")
    est, data = four_step_estimator(exp)
    rng = np.random.default_rng(seed)
    scale = 0.002 * float(np.max(np.abs(data.force)))
    datas = [
        FourStepData(
            data.t, data.force + scale * rng.normal(size=data.force.shape), data.weight, data.u_held, data.u_rec
        )
        for _ in range(n)
    ]
    return est, datas


def fits(n, repeats, out, strategies=("Sequential", "PerMember")):
    est, datas = _noisy_fits(n)
    jax.block_until_ready(est(datas[0]))
    t0 = time.perf_counter()
    for d in datas:
        jax.block_until_ready(est(d))
    t_loop = time.perf_counter() - t0
    batch = stack(datas)
    res = {"n": n, "loop_s": round(t_loop, 3), "loop_ms_per_fit": round(1e3 * t_loop / n, 3)}
    for name in strategies:
        strat = {"Sequential": Sequential(), "PerMember": PerMember()}[name]
        if name == "PerMember" and deadlock_risk() is not None:
            res[name] = _skipped()
            continue
        _, first, med = timed(lambda strat=strat: sweep_four_step(est, batch, strategy=strat), repeats)
        res[name] = {
            "first_s": round(first, 2),
            "s": round(med, 3),
            "speedup": round(t_loop / med, 2),
            "ms_per_fit": round(1e3 * med / n, 3),
        }
        log("fits", name, res[name])
    out["fits"] = res
    log("fits", res)


def fits_chunked(n, chunk, out):
    """n fits in chunks of ``chunk`` with the progress bar (stderr), the default strategy."""
    est, datas = _noisy_fits(n, seed=1)
    batch = stack(datas)
    t0 = time.perf_counter()
    res = sweep_four_step(est, batch, chunk_size=chunk, progress=True)
    t = time.perf_counter() - t0
    finite = bool(all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(res)))
    out["fits_chunked"] = {
        "n": n,
        "chunk": chunk,
        "s": round(t, 2),
        "ms_per_fit": round(1e3 * t / n, 3),
        "all_finite": finite,
        "E1_median": float(np.median(np.asarray(res.E)[:, 0])),
    }
    log("fits_chunked", out["fits_chunked"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--n-fits", type=int, default=256)
    ap.add_argument("--n-chunked", type=int, default=4096)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--parts", default="qs91,qs1k,dyn91,fits")
    ap.add_argument(
        "--host-devices", type=int, default=1, help="CPU devices (one per core): the sweeps shard over them"
    )
    a = ap.parse_args()
    parts = set(a.parts.split(","))
    warnings.simplefilter("ignore")  # the random clays go past small strain; not the point here
    out: dict = {
        "benchmark": "sweep",
        "device": jax.devices()[0].platform,
        "devices": len(jax.devices()),
        "xla_flags": os.environ["XLA_FLAGS"],
    }
    exp = load_experiment(ROOT / "examples/experiment_clay/experiment.toml")
    sc91 = exp.scenario
    if "qs91" in parts:
        sims("qs91", sc91, a.n, a.repeats, out)
    if "qs1k" in parts:
        mesh = rj.mesh.rectangle(0.03, 0.015, 44, 22)
        sc = rj.flat_compression(mesh, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), body=rj.Body(thickness=0.03))
        sims("qs1k", sc, a.n, a.repeats, out)
    if "dyn91" in parts:
        sims("dyn91", sc91.replace(mode=rj.Dynamic()), a.n, a.repeats, out)
    if "fits" in parts:
        fits(a.n_fits, a.repeats, out)
    if "fits4k" in parts:
        fits_chunked(a.n_chunked, a.chunk, out)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
