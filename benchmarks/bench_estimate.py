"""Estimation benchmark (issue: parameter estimation). Prints one JSON line.

1. The full four-step analytic estimation after JIT on the example experiment
   (examples/experiment_clay, 91 nodes) -- median of repeated runs.
2. One FE-route gradient (reverse mode, loss = ½|r|² over force and marker residuals)
   on a flat sample of ~1,000 nodes in the quasi-static mode, against one forward
   evaluation of the same residuals, after JIT; also the forward-mode Jacobian the
   Levenberg-Marquardt route uses.
3. Throughput of vmap against a Python loop over the same work, in the same run:
   64 four-step fits (noise realisations of the example; the issue asks for 256, but a
   vmap of >= 128 of them hangs XLA's CPU runtime) and 64 FE simulations (quasi-static,
   random materials).

Usage: python benchmarks/bench_estimate.py [--repeats 7] [--n-fits 64] [--n-sims 64]
       [--parts 1,2,3a,3b]

XLA runs single-threaded for stable numbers unless XLA_FLAGS is set, on one core: a vmap
of >= 128 fits used to hang (0 % CPU): with jaxlib 0.10 a batched LAPACK kernel splits its
batch over XLA's CPU thread pool and blocks its own pool thread until the parts finish, so
as many concurrent kernels as pool threads deadlock it (README, "Batched sweeps on CPU").
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _timing import single_threaded

single_threaded()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import rheojax as rj  # noqa: E402
from rheojax.estimate import (  # noqa: E402
    FEResiduals,
    four_step_estimator,
    material_to_theta,
    synthetic_experiment,  # noqa: E402
)
from rheojax.io import load_experiment  # noqa: E402
from rheojax.sweep import stack  # noqa: E402

ROOT = Path(__file__).parents[1]


def timed(f, *a, repeats=7):
    jax.block_until_ready(f(*a))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), [round(t, 5) for t in ts]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--nx", type=int, default=44)
    ap.add_argument("--n-fits", type=int, default=64)
    ap.add_argument("--n-sims", type=int, default=64)
    ap.add_argument("--parts", default="1,2,3a,3b")
    a = ap.parse_args()
    parts = set(a.parts.split(","))
    out = {"benchmark": "estimation"}
    log = lambda *x: print(*x, file=__import__("sys").stderr, flush=True)

    # 1. four-step after JIT (the estimator is needed by 3a too)
    exp = load_experiment(ROOT / "examples/experiment_clay/experiment.toml")
    est, data = four_step_estimator(exp)
    t0 = time.perf_counter()
    jax.block_until_ready(est(data))
    out["four_step_compile_s"] = round(time.perf_counter() - t0, 2)
    if "1" in parts:
        med, all_ = timed(est, data, repeats=max(a.repeats, 15))
        out["four_step_s_median"], out["four_step_s_all"] = round(med, 5), all_
        out["four_step_target_s"] = 0.050
        log("four-step done", out)
    truth = rj.Material.preset("clay")
    if "2" in parts:
        fe_gradient(a, out, truth)
        log("FE gradient done", out)
    rng = np.random.default_rng(0)
    if "3a" in parts:
        # 3a. four-step fits (noise realisations): vmap vs loop
        scale = 0.002 * float(np.max(np.abs(data.force)))
        datas = [
            rj.estimate.FourStepData(
                data.t, data.force + scale * rng.normal(size=data.force.shape), data.weight, data.u_held, data.u_rec
            )
            for _ in range(a.n_fits)
        ]
        # one vmap of >= 128 fits was seen to hang XLA's CPU runtime (see
        # rheojax.sweep.sweep_four_step): 64 by default
        vest = jax.jit(jax.vmap(est))
        t_v, _ = timed(vest, stack(datas), repeats=3)
        t0 = time.perf_counter()
        for d in datas:
            jax.block_until_ready(est(d))
        t_l = time.perf_counter() - t0
        out["four_step_n"] = a.n_fits
        out["four_step_vmap_s"] = round(t_v, 3)
        out["four_step_loop_s"] = round(t_l, 3)
        out["four_step_vmap_speedup"] = round(t_l / t_v, 2)
        log("fits done", out)
    if "3b" in parts:
        # 3b. FE simulations: vmap vs loop (example mesh, quasi-static, random materials)
        sc_small = exp.scenario
        mats = []
        for _ in range(a.n_sims):
            f = np.exp(rng.normal(0, 0.3, size=5))
            mats.append(rj.Material(0.25 + 0.1 * rng.random(), truth.E * f[:2], truth.c * f[2:4], truth.alpha * f[4]))
        sim = jax.jit(lambda m: rj.simulate(m, sc_small).force)
        vsim = jax.jit(jax.vmap(lambda m: rj.simulate(m, sc_small).force))
        t_v, _ = timed(vsim, stack(mats), repeats=3)
        jax.block_until_ready(sim(mats[0]))
        t0 = time.perf_counter()
        for m in mats:
            jax.block_until_ready(sim(m))
        t_l = time.perf_counter() - t0
        out["fe_sims_n"] = a.n_sims
        out["fe_sims_nodes"] = sc_small.mesh.n_nodes
        out["fe_sims_vmap_s"] = round(t_v, 3)
        out["fe_sims_loop_s"] = round(t_l, 3)
        out["fe_sims_vmap_speedup"] = round(t_l / t_v, 2)
    print(json.dumps(out))


def fe_gradient(a, out, truth):
    """2. FE gradient vs forward, ~1000 nodes, quasi-static."""
    from rheojax.sim._simulate import reverse_adjoint

    mesh = rj.mesh.rectangle(0.03, 0.015, a.nx, a.nx // 2)
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03), switch=rj.Switch("time"))
    big = synthetic_experiment(truth, sc, force_times=np.linspace(0, 20, 201))
    theta = material_to_theta(truth, False) + 0.01
    R_rev = FEResiduals(big, adjoint=reverse_adjoint(sc))  # what simulate uses by default
    R_fwd = FEResiduals(big)
    fwd = jax.jit(lambda th: R_rev(th))
    grad = jax.jit(jax.grad(lambda th: 0.5 * jnp.sum(R_rev(th) ** 2)))
    jac = jax.jit(jax.jacfwd(lambda th: R_fwd(th)))
    t_f, _ = timed(fwd, theta, repeats=a.repeats)
    t_g, _ = timed(grad, theta, repeats=a.repeats)
    t_j, _ = timed(jac, theta, repeats=a.repeats)
    out["fe_nodes"] = mesh.n_nodes
    out["fe_forward_s"] = round(t_f, 5)
    out["fe_gradient_s"] = round(t_g, 5)
    out["fe_gradient_over_forward"] = round(t_g / t_f, 2)
    out["fe_gradient_target_ratio"] = 5.0
    out["fe_jacfwd_s"] = round(t_j, 5)
    out["fe_jacfwd_over_forward"] = round(t_j / t_f, 2)
    out["fe_n_params"] = int(theta.size)


if __name__ == "__main__":
    main()
