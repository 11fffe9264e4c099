"""Finite-strain benchmark (issue: large deformation). Prints one JSON line.

Flat clay 30 x 15 mm (30 mm deep), push 6 mm (40 %) at 1 mm/s, hold 5 s, release,
recover to 20 s, time switch at the release, on a 44 x 22 mesh (1,035 nodes); finite
against small kinematics in the same process, both modes: forward wall time after JIT
(median of ``--repeats`` runs of the public ``simulate`` under ``jax.jit``), compile
time, accepted/rejected steps, wall time per step. The FE-route gradient: reverse-mode
gradient of a least-squares force loss with respect to the eight material parameters,
quasi-static finite kinematics, against its forward run. The semicircle example with
finite kinematics (dynamic, 477 nodes). Newton iterations and factorisations of the
equilibrium solves (quasi-static) are counted in a separate, untimed run with a host
callback.

``--split``: where the quasi-static time goes instead -- both kinematics with the
default save times, 15 and 3 (the outputs at the save times against the integration:
at finite strain every save time is an equilibrium solve of its own), with the Newton
counts of each finite run.

Usage: python benchmarks/bench_finite.py [--nx 44] [--repeats 3] [--skip-semicircle]
       [--skip-gradient] [--skip-forward] [--linear auto|banded|sparse] [--split]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from _timing import compile_and_time, single_threaded

single_threaded()

ROOT = Path(__file__).resolve().parents[1]


def _scenario(nx, mode, kin, linear="auto", **kw):
    import rheojax as rj

    mesh = rj.mesh.rectangle(0.03, 0.015, nx, nx // 2)
    prot = rj.push_hold_release(1e-3, 6.0, 5.0, 20.0)
    return rj.flat_compression(
        mesh,
        prot,
        body=rj.Body(thickness=0.03, kinematics=kin),
        mode=rj.QuasiStatic() if mode == "quasi-static" else rj.Dynamic(),
        linear=linear,
        **kw,
    )


def _newton_counts(mat, sc):
    """Newton iterations and factorisations of every equilibrium solve of one
    quasi-static run (the solves inside the integrator and those of the outputs)."""
    import jax
    import numpy as np

    import rheojax as rj
    from rheojax.sim import _finite as fin

    rows = []
    inner = fin.solve_equilibrium

    def counting(p, guess, *, problem, start=None):
        out = inner(p, guess, problem=problem, start=start)
        before = 0 if start is None else start.factorisations

        def note(it, after, before):
            rows.append((int(np.max(it)), int(np.max(after)) - int(np.max(before))))

        jax.debug.callback(note, out[3], out[1].factorisations, before)
        return out

    fin.solve_equilibrium = counting
    try:
        jax.block_until_ready(rj.simulate(mat, sc.replace(rtol=sc.options.rtol * (1 + 1e-12))).force)
    finally:
        fin.solve_equilibrium = inner
    c = np.asarray(rows)
    return {
        "solves": len(c),
        "mean_iterations": round(float(c[:, 0].mean()), 3),
        "max_iterations": int(c[:, 0].max()),
        "factorisations": int(c[:, 1].sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nx", type=int, default=44)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-semicircle", action="store_true")
    ap.add_argument("--skip-gradient", action="store_true")
    ap.add_argument("--skip-forward", action="store_true", help="only the gradient and the semicircle")
    ap.add_argument("--linear", default="auto", choices=("auto", "banded", "sparse"))
    ap.add_argument("--split", action="store_true")
    a = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import rheojax as rj
    from rheojax.estimate import material_to_theta, theta_to_material

    mat = rj.Material.preset("clay")
    out: dict = {"bench": "finite", "nx": a.nx, "linear": a.linear}
    if a.split:
        out["split"] = _split(a, mat)
        print(json.dumps(out))
        return
    for mode in () if a.skip_forward else ("quasi-static", "dynamic"):
        row = {}
        for kin in ("small", "finite"):
            sc = _scenario(a.nx, mode, kin, a.linear)
            r = compile_and_time(lambda m, sc=sc: rj.simulate(m, sc), mat, a.repeats)
            res = r["out"]
            steps = int(res.num_steps)
            print(json.dumps({"case": [mode, kin], "median_s": r["median_s"]}), file=sys.stderr, flush=True)
            row[kin] = {
                "median_s": r["median_s"],
                "all_s": r["all_s"],
                "compile_s": r["compile_s"],
                "steps": steps,
                "rejected": int(res.num_rejected),
                "ms_per_step": round(1e3 * r["median_s"] / max(steps + int(res.num_rejected), 1), 3),
                "peak_force_N": round(float(jnp.max(res.force)), 4),
                "peak_strain": round(float(jnp.max(res.peak_strain)), 4),
                "smallest_J": round(float(jnp.min(res.min_jacobian)), 4),
                "nodes": sc.mesh.n_nodes,
                "linear": res.linear,
            }
            if kin == "finite" and mode == "quasi-static":
                row[kin]["newton"] = _newton_counts(mat, sc)
        row["finite_over_small"] = round(row["finite"]["median_s"] / row["small"]["median_s"], 2)
        out[mode] = row
        print(json.dumps({"partial": mode, **row}), file=sys.stderr, flush=True)
    # FE-route gradient (quasi-static, finite) vs its forward run
    if a.skip_gradient:
        print(json.dumps(out))
        return
    sc = _scenario(a.nx, "quasi-static", "finite", a.linear)
    target = jax.block_until_ready(rj.simulate(mat, sc).force) * 1.05
    theta0 = material_to_theta(mat, False)

    def loss(theta):
        return jnp.sum((rj.simulate(theta_to_material(theta, mat.n_branches, False, 0.0), sc).force - target) ** 2)

    fwd = compile_and_time(loss, theta0, a.repeats)
    grad = compile_and_time(jax.grad(loss), theta0, a.repeats)
    out["gradient"] = {
        "forward_s": fwd["median_s"],
        "gradient_s": grad["median_s"],
        "ratio": round(grad["median_s"] / fwd["median_s"], 2),
        "compile_s": grad["compile_s"],
    }
    if not a.skip_semicircle:
        from rheojax.io import load_scenario

        sf = load_scenario(ROOT / "examples" / "semicircle_square.toml")  # finite strain
        r = compile_and_time(lambda m: rj.simulate(m, sf.scenario), sf.material, a.repeats)
        res = r["out"]
        out["semicircle_finite_dynamic"] = {
            "median_s": r["median_s"],
            "all_s": r["all_s"],
            "compile_s": r["compile_s"],
            "steps": int(res.num_steps),
            "rejected": int(res.num_rejected),
            "events": int(res.n_events),
            "peak_force_N": round(float(jnp.max(res.force)), 4),
            "smallest_J": round(float(jnp.min(res.min_jacobian)), 4),
            "nodes": sf.scenario.mesh.n_nodes,
            "criterion": sf.scenario.switch.name,
        }
    print(json.dumps(out))
    sys.stdout.flush()


def _split(a, mat) -> dict:
    """Quasi-static wall time against the number of save times, both kinematics."""
    import rheojax as rj

    row: dict = {}
    for kin in ("small", "finite"):
        default = _scenario(a.nx, "quasi-static", kin, a.linear)
        for label, ts in (("default", None), ("15", 15), ("3", 3)):
            sc = default if ts is None else _scenario(a.nx, "quasi-static", kin, a.linear, ts=ts)
            r = compile_and_time(lambda m, sc=sc: rj.simulate(m, sc).force, mat, a.repeats)
            cell = {"save_times": len(sc.ts), "median_s": r["median_s"]}
            if kin == "finite":
                cell["newton"] = _newton_counts(mat, sc)
            row[f"{kin}_{label}"] = cell
            print(json.dumps({"case": [kin, label], **cell}), file=sys.stderr, flush=True)
    f, s = row["finite_default"], row["finite_3"]
    row["finite_ms_per_save_time"] = round(1e3 * (f["median_s"] - s["median_s"]) / (f["save_times"] - 3), 3)
    row["finite_over_small_default"] = round(f["median_s"] / row["small_default"]["median_s"], 2)
    row["finite_3_over_small_default"] = round(s["median_s"] / row["small_default"]["median_s"], 2)
    return row


if __name__ == "__main__":
    main()
