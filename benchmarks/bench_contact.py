"""Contact benchmark (issue: contact with rigid instruments). Prints one JSON line.

The 16 s semicircle case of ``examples/semicircle_square*.toml`` (sweets, radius 40 mm,
477 nodes; a square instrument down 25 mm in 4 s, hold 4 s, back in 4 s, 4 s more),
switching at the onset of separation (the example), when contact is lost entirely, and
not at all, in both modes; and the example rotated by 30° ("rotated-30": body, square and
stroke turned, so the square's faces are slanted and its frictionless contact runs in
rotated nodal frames; it should reproduce the example's numbers, and its time over the
example's, ``frames_overhead``, is what the frames cost); and the example with Coulomb
friction μ = 0.3 on the square ("friction-0.3": the semicircle sticks, then slides
outwards under the square; ``friction_overhead`` is its time over the frictionless
example's, target ≤ 2). For each case (own process,
so peak RSS is per case): wall time after JIT (median of several runs), compile time,
accepted/rejected steps, number of contact events, time of contact loss, switch time,
peak instrument force and the final height change of the top point.

The scenario is read from the example TOML and only ``solver.mode`` / ``solver.rtol`` and
the kinematics (``--kinematics``, default small strain, what this benchmark has always
timed; the example itself runs finite strain) are overridden, so the benchmark measures
what ``rheojax simulate`` runs.

Usage: python benchmarks/bench_contact.py [--repeats 3] [--rtols 1e-5,1e-6]
       [--modes dynamic,quasi-static] [--variants separation-onset,rotated-30,friction-0.3]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tomllib
from pathlib import Path

from _timing import compile_and_time, single_threaded

single_threaded()

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
FILES = {
    "separation-onset": "semicircle_square.toml",  # the example's own criterion
    "contact-loss": "semicircle_square.toml",  # the same, switching when contact is lost entirely
    "noswitch": "semicircle_square_noswitch.toml",
    "rotated-30": "semicircle_square.toml",  # the example turned by 30 degrees: nodal frames
    "friction-0.3": "semicircle_square.toml",  # Coulomb friction (μ = 0.3) on the square
}


def rotated(sc, degrees: float):
    """The scenario with body, instruments and strokes turned by ``degrees`` about the
    origin (the bottom's support fixes every component, so it turns with the body)."""
    import numpy as np

    import rheojax as rj
    from rheojax.sim import polygon_instrument

    c, s = np.cos(np.deg2rad(degrees)), np.sin(np.deg2rad(degrees))
    R = np.array([[c, -s], [s, c]])
    mesh = rj.mesh.Mesh(sc.mesh.nodes @ R.T, sc.mesh.elements, sc.mesh.node_sets)
    insts = []
    for ins in sc.instruments:
        tr = ins.trajectory
        traj = None if tr is None else rj.Trajectory(tr.times, np.asarray(tr.values).reshape(len(tr.times), 2) @ R.T)
        insts.append(
            polygon_instrument(
                ins.name,
                np.asarray(ins.vertices) @ R.T,
                trajectory=traj,
                friction=ins.mu if ins.coulomb else ins.friction,
            )
        )
    return sc.replace(mesh=mesh, instruments=insts), R


def run_case(variant: str, mode: str, rtol: float, repeats: int, kinematics: str = "small") -> dict:
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import rheojax as rj
    from rheojax.io import parse_scenario

    path = EXAMPLES / FILES[variant]
    doc = tomllib.loads(path.read_text())
    doc["solver"]["mode"] = mode
    doc["solver"]["rtol"] = rtol
    doc["body"]["kinematics"] = kinematics
    if variant in ("separation-onset", "contact-loss"):
        doc["switch"]["criterion"] = variant
    if variant == "friction-0.3":
        doc["instrument"][0]["friction"] = 0.3
    sf = parse_scenario(doc, path.parent, f"{path.name}: ")
    sc, mat = sf.scenario, sf.material
    up = np.array([0.0, 1.0])
    if variant == "rotated-30":
        sc, R = rotated(sc, 30.0)
        up = R @ up
    out = {"variant": variant, "mode": mode, "rtol": rtol, "kinematics": kinematics, "nodes": sc.mesh.n_nodes}
    tm = compile_and_time(lambda m: rj.simulate(m, sc), mat, repeats)
    res = tm["out"]
    out.update(compile_s=tm["compile_s"], wall_s_median=tm["median_s"], wall_s_all=tm["all_s"])
    out["steps"] = int(res.num_steps)
    out["rejected"] = int(res.num_rejected)
    if res.n_events is not None:
        out["events"] = int(res.n_events)
    nan_none = lambda x: None if np.isnan(float(x)) else round(float(x), 6)  # noqa: E731
    if res.contact_lost is not None:
        out["contact_lost_s"] = nan_none(np.asarray(res.contact_lost).ravel()[0])
    if res.switch_time is not None:
        out["switch_time_s"] = nan_none(res.switch_time)
    F = np.asarray(res.instrument_forces)
    out["peak_force_N"] = round(float(F.max()), 4)
    top = int(np.argmax(sc.mesh.nodes @ up))
    out["top_dy_final_mm"] = round(float(np.asarray(res.u)[-1, top] @ up) * 1e3, 4)  # along the body's "up"
    out["peak_rss_MB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rtols", default="1e-5,1e-6")
    ap.add_argument("--modes", default="dynamic,quasi-static")
    ap.add_argument("--variants", default=",".join(FILES), help="comma-separated subset of " + ", ".join(FILES))
    ap.add_argument("--kinematics", default="small", choices=("small", "finite"))
    ap.add_argument("--case", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case:
        variant, mode, rtol = a.case.split(":")
        print(json.dumps(run_case(variant, mode, float(rtol), a.repeats, a.kinematics)))
        return
    results = []
    for mode in a.modes.split(","):
        for rtol in a.rtols.split(","):
            for variant in a.variants.split(","):
                p = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--case",
                        f"{variant}:{mode}:{rtol}",
                        "--repeats",
                        str(a.repeats),
                        "--kinematics",
                        a.kinematics,
                    ],
                    capture_output=True,
                    text=True,
                )
                if p.returncode != 0:
                    results.append({"variant": variant, "mode": mode, "rtol": rtol, "error": p.stderr[-2000:]})
                else:
                    results.append(json.loads(p.stdout.strip().splitlines()[-1]))
    overheads = {"rotated-30": "frames_overhead", "friction-0.3": "friction_overhead"}
    for r in results:
        if r.get("variant") in overheads and "wall_s_median" in r:
            base = next(
                (
                    b
                    for b in results
                    if b.get("variant") == "separation-onset" and b["mode"] == r["mode"] and b["rtol"] == r["rtol"]
                ),
                None,
            )
            if base is not None and "wall_s_median" in base:
                r[overheads[r["variant"]]] = round(r["wall_s_median"] / base["wall_s_median"], 3)
    print(
        json.dumps(
            {
                "benchmark": "contact_semicircle_16s",
                "targets": {"dynamic_500_nodes_s": 2.0, "friction_overhead": 2.0},
                "cases": results,
            }
        )
    )


if __name__ == "__main__":
    main()
