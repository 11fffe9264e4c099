"""Regression snapshot: run every example scenario (both modes, contact, 3D) and both
estimation routes on the synthetic experiment, and save or compare the arrays.

    python tools/regression.py save  OUT.npz     # on the reference commit
    python tools/regression.py check OUT.npz     # on the changed code: max relative difference

Used to show that a refactor leaves every result unchanged (to 1e-12). It goes
through the TOML reader and the public functions only, so it runs on old and new code.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import rheojax as rj  # noqa: E402
from rheojax.io import load_experiment, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = [
    "clay_flat",
    "sweets_flat",
    "clay_flat_dynamic",
    "semicircle_square",
    "semicircle_square_noswitch",
    "disk_two_instruments",
    "block_wedge_stick",
    "box_clay_3d",
]
FIELDS = ["ts", "u", "lam", "reactions", "force", "kappa", "instrument_forces", "switch_time", "contact_lost"]


def collect() -> dict[str, np.ndarray]:
    out = {}
    for name in EXAMPLES:
        sf = load_scenario(ROOT / "examples" / f"{name}.toml")
        res = rj.simulate(sf.material, sf.scenario)
        for f in FIELDS:
            v = getattr(res, f, None)
            if v is not None:
                out[f"{name}/{f}"] = np.asarray(v)
        out[f"{name}/steps"] = np.asarray([res.num_steps, res.num_rejected])
        print(name, "steps", int(res.num_steps), flush=True)
    exp = load_experiment(ROOT / "examples" / "experiment_clay" / "experiment.toml")
    from rheojax.estimate import estimate_analytic, fit_fe

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fs, _ = estimate_analytic(exp)
        for k in ("poisson", "E", "eta_force", "eta_deformation", "c3"):
            v = getattr(fs, k, None)
            if v is not None:
                out[f"four_step/{k}"] = np.asarray(v)
        fe = fit_fe(exp, max_iterations=5)
        out["fit_fe/theta"] = np.asarray(fe.theta)
        out["fit_fe/se"] = np.asarray(fe.se)
    return out


def main() -> int:
    cmd, path = sys.argv[1], sys.argv[2]
    data = collect()
    if cmd == "save":
        np.savez(path, **data)
        print(f"saved {len(data)} arrays to {path}")
        return 0
    ref = np.load(path)
    worst = 0.0
    bad = []
    for k in ref.files:
        if k not in data:
            bad.append(f"{k}: missing")
            continue
        a, b = ref[k], data[k]
        if a.shape != b.shape:
            bad.append(f"{k}: shape {a.shape} vs {b.shape}")
            continue
        both_nan = np.isnan(a) & np.isnan(b)
        scale = max(np.nanmax(np.abs(a)) if a.size and not np.all(np.isnan(a)) else 0.0, 1e-300)
        d = np.where(both_nan, 0.0, np.abs(a - b)) / scale
        rel = float(np.nanmax(d)) if d.size else 0.0
        if np.any(np.isnan(a) != np.isnan(b)):
            rel = np.inf
        worst = max(worst, rel)
        print(f"{k:45s} max |diff| / max |ref| = {rel:.2e}")
    print(f"worst {worst:.2e} over {len(ref.files)} arrays", *bad, sep="\n")
    return 0 if (worst <= 1e-12 and not bad) else 1


if __name__ == "__main__":
    raise SystemExit(main())
