"""3D benchmark (issue: tetrahedral meshes). Prints one JSON line.

Flat 3D clay sample 30 x 30 x 15 mm (box of Kuhn-split cubes), bottom fixed, top
following the plate (stick): push 5 mm at 1 mm/s, hold 5 s, release, recover to 20 s,
time switch at release, quasi-static. Meshes of ~1,000, ~3,600 and ~10,000 nodes. For
each (own process, so peak RSS is per case): forward wall time after JIT (median),
compile time, steps, banded-factor layout, XLA temporary memory, peak RSS, and one
reverse-mode gradient of a force misfit with respect to every material parameter
(wall time after JIT and its ratio to the forward time, measured in the same process).

Usage: python benchmarks/bench_3d.py [--sizes 12,18,26] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from _timing import compile_and_time, single_threaded

single_threaded()


def run_case(n: int, repeats: int, grad: bool) -> dict:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import rheojax as rj

    t0 = time.perf_counter()
    mesh = rj.mesh.box(0.03, 0.03, 0.015, n, n, max(n // 2, 1))
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    sc = rj.flat_compression(mesh, prot, mode=rj.QuasiStatic())
    build_s = time.perf_counter() - t0
    mat = rj.Material.preset("clay")
    out = {
        "nodes": mesh.n_nodes,
        "tets": int(mesh.elements.shape[0]),
        "dofs": sc.discretisation.asm.n_dof,
        "band_blocks": [sc.discretisation.layout.nb, sc.discretisation.layout.b],
        "build_s": round(build_s, 2),
    }
    tm = compile_and_time(lambda m: rj.simulate(m, sc), mat, repeats)
    res, med = tm["out"], tm["median_s"]
    out.update(
        compile_s=tm["compile_s"],
        forward_s_median=med,
        forward_s_all=tm["all_s"],
        xla_temp_MB=tm["xla_temp_MB"],
        steps=int(res.num_steps),
        rejected=int(res.num_rejected),
        peak_force_N=round(float(res.force.max()), 4),
    )
    if grad:
        target = res.force * 1.01

        def loss(m):
            return jnp.sum((rj.simulate(m, sc).force - target) ** 2)

        tg = compile_and_time(jax.grad(loss), mat, repeats)
        g, gmed = tg["out"], tg["median_s"]
        out.update(
            grad_compile_s=tg["compile_s"],
            grad_s_median=gmed,
            grad_s_all=tg["all_s"],
            grad_xla_temp_MB=tg["xla_temp_MB"],
            grad_over_forward=round(gmed / med, 2),
            grad_finite=bool(all(jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(g))),
        )
    out["peak_rss_MB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="12,18,26")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-grad", action="store_true")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case:
        print(json.dumps(run_case(int(a.case), a.repeats, not a.no_grad)))
        return
    results = []
    for n in map(int, a.sizes.split(",")):
        cmd = [sys.executable, __file__, "--case", str(n), "--repeats", str(a.repeats)]
        p = subprocess.run(cmd + (["--no-grad"] if a.no_grad else []), capture_output=True, text=True)
        if p.returncode != 0:
            results.append({"n": n, "error": p.stderr[-2000:]})
        else:
            results.append(json.loads(p.stdout.strip().splitlines()[-1]))
    print(json.dumps({"benchmark": "simulate_flat_clay_3d_quasi_static", "cases": results}))


if __name__ == "__main__":
    main()
