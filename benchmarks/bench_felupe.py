"""Peer benchmark: rheojax against felupe on an elastic finite-strain push. Prints one
JSON line.

The problem: a tetrahedral box (30 x 30 x 15 mm, ``rheojax.mesh.box``), bottom fixed,
top held sideways and pushed down by 35 % of the height in 5 equal increments; the
compressible neo-Hookean energy ψ = μ/2 (tr C - 3 - 2 ln J) + λ/2 (ln J)² on both sides
(felupe's ``NeoHookeCompressible``; rheojax's finite kinematics with two branches whose
viscosities, 1e15 Pa·s, make them springs over the push). Both get the same mesh. The
plate force at every increment is compared (relative difference), and each code's wall
time for the whole push is taken warm (rheojax: ``rheojax.simulate`` after its first,
compiling call; felupe: its ``Job`` on a fresh field), one core, the two codes' runs
alternating ``--repeats`` times so that both see the same load on a noisy machine: the
medians of each and the median of the ratios of the pairs. rheojax's equilibrium solves,
Newton iterations and factorisations are counted in a separate run, felupe's Newton
iterations per increment.

felupe is an optional peer (``pip install felupe``): without it the line says so.

Usage: python benchmarks/bench_felupe.py [--sizes 8,12] [--linear auto|banded|sparse]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
from _timing import compile_and_time, single_threaded

single_threaded()

WIDTH, HEIGHT = 0.03, 0.015
E, NU = 1e5, 0.3
STRAIN, INCREMENTS = 0.35, 5


def lame(E: float, nu: float) -> tuple[float, float]:
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def rheojax_case(n: int, linear: str) -> tuple[dict, Callable[[], float]]:
    """The rheojax side of size n, and its compiled run (no arguments)."""
    import warnings

    import jax

    jax.config.update("jax_enable_x64", True)
    import rheojax as rj

    warnings.simplefilter("ignore")
    mesh = rj.mesh.box(WIDTH, WIDTH, HEIGHT, n, n, max(n // 2, 1))
    T = 1.0
    prot = rj.Protocol(rj.Trajectory([0.0, T], [0.0, -STRAIN * HEIGHT]), np.inf, T)
    body = rj.Body(kinematics="finite")
    sc = rj.flat_compression(mesh, prot, body=body, ts=np.linspace(0, T, INCREMENTS + 1), linear=linear)
    mat = rj.Material(NU, [E / 2, E / 2], [1e15, 1e15])
    tm = compile_and_time(lambda m: rj.simulate(m, sc), mat, 0)
    res = tm["out"]
    compiled = tm["compiled"]
    from bench_finite import _newton_counts

    def run():
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(mat))
        return time.perf_counter() - t0

    return {
        "nodes": mesh.n_nodes,
        "linear": sc.discretisation.layout.name,
        "compile_s": tm["compile_s"],
        "steps": int(res.num_steps),
        "equilibrium": _newton_counts(mat, sc),
        "force": np.abs(np.asarray(res.force)).tolist(),
        "mesh": (np.asarray(mesh.nodes), np.asarray(mesh.elements), np.asarray(mesh.node_set("top"))),
    }, run


def felupe_case(nodes, elements, top):
    """The same push in felupe: a run returns (seconds, forces, Newton iterations per
    increment)."""
    import felupe as fem

    mu, lam = lame(E, NU)
    bottom = np.isclose(nodes[:, 2], 0.0)
    is_top = np.zeros(len(nodes), bool)
    is_top[top] = True

    def run():
        mesh = fem.Mesh(nodes, elements, "tetra")
        region = fem.RegionTetra(mesh)
        field = fem.FieldContainer([fem.Field(region, dim=3)])
        bounds = {
            "bottom": fem.Boundary(field[0], mask=bottom),
            "top_xy": fem.Boundary(field[0], mask=is_top, skip=(0, 0, 1)),
            "move": fem.Boundary(field[0], mask=is_top, skip=(1, 1, 0)),
        }
        solid = fem.SolidBody(fem.NeoHookeCompressible(mu=mu, lmbda=lam), field)
        ramp = np.linspace(0.0, -STRAIN * HEIGHT, INCREMENTS + 1)[1:]
        forces, newton = [0.0], []

        def record(i, j, res):
            f = solid.assemble.vector(field).toarray().reshape(-1, 3)
            forces.append(abs(float(f[is_top, 2].sum())))
            newton.append(int(res.iterations))

        step = fem.Step(items=[solid], ramp={bounds["move"]: ramp}, boundaries=bounds)
        t0 = time.perf_counter()
        fem.Job(steps=[step], callback=record).evaluate(verbose=0, tol=1e-10)
        return time.perf_counter() - t0, forces, newton

    return run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="8,12")
    ap.add_argument("--linear", default="auto")
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    try:
        import felupe

        version = felupe.__version__
    except ImportError:
        version = None
    cases = []
    for n in (int(s) for s in a.sizes.split(",")):
        rj, rj_run = rheojax_case(n, a.linear)
        nodes, elements, top = rj.pop("mesh")
        case = {"n": n, "rheojax": rj}
        if version is None:
            rj["wall_s_median"] = round(statistics.median(rj_run() for _ in range(a.repeats)), 5)
        else:
            fe_run = felupe_case(nodes, elements, top)
            fe_run()  # felupe's first run imports and caches too
            pairs = [(rj_run(), fe_run()) for _ in range(a.repeats)]
            rj["wall_s_median"] = round(statistics.median(p[0] for p in pairs), 5)
            _, forces, newton = pairs[0][1]
            case["felupe"] = {
                "wall_s_median": round(statistics.median(p[1][0] for p in pairs), 5),
                "newton_per_increment": newton,
                "force": forces,
            }
            f_rj, f_fe = np.asarray(rj["force"]), np.asarray(forces)
            case["force_rel_diff"] = float(np.max(np.abs(f_rj - f_fe)) / np.max(np.abs(f_fe)))
            ratios = [p[0] / p[1][0] for p in pairs]
            case["rheojax_over_felupe"] = round(statistics.median(ratios), 2)
            case["ratio_range"] = [round(min(ratios), 2), round(max(ratios), 2)]
        cases.append(case)
    print(json.dumps({"bench": "felupe", "felupe": version or "not installed", "cases": cases}))


if __name__ == "__main__":
    main()
