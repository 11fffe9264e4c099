"""Scale benchmark: time and memory against the mesh size, per linear-solver backend.
Prints one JSON line.

Flat clay sample (2D rectangle 30 x 15 mm, 3D box 30 x 30 x 15 mm), bottom fixed, top
following the plate (stick): push 20 % of the height in 1 s, hold 1 s, release, recover
to 4 s (time switch at the release), quasi-static, 9 save times; every mesh sees the
same strain history. For each case (own process, so the peak RSS is
the case's): the backend "auto" chose (or the one asked for) and why, the compile
time, the forward wall time after JIT (median), steps, peak RSS, and, with --grad, one
reverse-mode gradient of a force misfit. Then, per (dimension, kinematics, backend),
the fitted exponent p of time ∝ n_nodes^p.

Usage: python benchmarks/bench_scale.py [--dims 2,3] [--sizes2 24,48,96] [--sizes3 6,10,16]
       [--kinematics small,finite] [--linear auto|banded|sparse|iterative|banded,sparse,...] [--grad]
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


def build(dim: int, n: int, kinematics: str, linear: str):
    import rheojax as rj

    if dim == 2:
        mesh = rj.mesh.rectangle(0.03, 0.015, n, max(n // 2, 1))
        body = rj.Body(thickness=0.03, kinematics=kinematics)
        height = 0.015
    else:
        mesh = rj.mesh.box(0.03, 0.03, 0.015, n, n, max(n // 2, 1))
        body = rj.Body(kinematics=kinematics)
        height = 0.015
    prot = rj.push_hold_release(0.2 * height, 1.0, 1.0, 4.0)
    return mesh, rj.flat_compression(mesh, prot, body=body, ts=9, linear=linear)


def run_case(dim: int, n: int, kinematics: str, linear: str, repeats: int, grad: bool) -> dict:
    import warnings

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import rheojax as rj

    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    mesh, sc = build(dim, n, kinematics, linear)
    disc = sc.discretisation
    out = {
        "dim": dim,
        "n": n,
        "kinematics": kinematics,
        "asked": linear,
        "nodes": mesh.n_nodes,
        "dofs": disc.asm.n_dof,
        "linear": disc.layout.name,
        "why": disc.linear_reason,
        "memory_estimate_MB": round(sc.memory_estimate()["total"] / 2**20, 1),
        "build_s": round(time.perf_counter() - t0, 2),
    }
    mat = rj.Material.preset("clay")
    tm = compile_and_time(lambda m: rj.simulate(m, sc), mat, repeats)
    res = tm["out"]
    out.update(
        compile_s=tm["compile_s"],
        forward_s_median=tm["median_s"],
        forward_s_all=tm["all_s"],
        steps=int(res.num_steps),
        peak_force_N=float(res.force.max()),
    )
    eager = rj.simulate(mat, sc)  # outside jit: Result.stats has the host pools' Krylov counts
    out.update({k: v for k, v in eager.stats.items() if k.startswith(("krylov", "multigrid"))})
    if grad:
        target = res.force * 1.01

        def loss(m):
            return jnp.sum((rj.simulate(m, sc).force - target) ** 2)

        tg = compile_and_time(jax.grad(loss), mat, repeats)
        out.update(grad_compile_s=tg["compile_s"], grad_s_median=tg["median_s"])
    out["peak_rss_MB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def exponent(cases: list[dict], key: str = "forward_s_median") -> float | None:
    import numpy as np

    pts = [(c["nodes"], c[key]) for c in cases if key in c and c[key] > 0]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return round(float(np.polyfit(x, y, 1)[0]), 3)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dims", default="2,3")
    ap.add_argument("--sizes2", default="24,48,96")
    ap.add_argument("--sizes3", default="6,10,16")
    ap.add_argument("--kinematics", default="small,finite")
    ap.add_argument("--linear", default="auto")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--grad", action="store_true")
    ap.add_argument("--timeout", type=float, default=1800.0)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case:
        dim, n, kin, lin = a.case.split(":")
        print(json.dumps(run_case(int(dim), int(n), kin, lin, a.repeats, a.grad)))
        return
    cases, fits = [], {}
    for dim in map(int, a.dims.split(",")):
        sizes = a.sizes2 if dim == 2 else a.sizes3
        for kin in a.kinematics.split(","):
            for lin in a.linear.split(","):
                group = []
                for n in map(int, sizes.split(",")):
                    cmd = [sys.executable, __file__, "--case", f"{dim}:{n}:{kin}:{lin}", "--repeats", str(a.repeats)]
                    try:
                        p = subprocess.run(
                            cmd + (["--grad"] if a.grad else []), capture_output=True, text=True, timeout=a.timeout
                        )
                    except subprocess.TimeoutExpired:
                        group.append({"dim": dim, "n": n, "kinematics": kin, "asked": lin, "error": "timeout"})
                        continue
                    if p.returncode != 0:
                        group.append({"dim": dim, "n": n, "kinematics": kin, "asked": lin, "error": p.stderr[-1500:]})
                    else:
                        group.append(json.loads(p.stdout.strip().splitlines()[-1]))
                    print(json.dumps(group[-1]), file=sys.stderr, flush=True)
                cases += group
                fits[f"{dim}d-{kin}-{lin}"] = exponent(group)
    print(json.dumps({"benchmark": "scale_flat_clay_quasi_static", "cases": cases, "time_exponent": fits}))


if __name__ == "__main__":
    main()
