"""Both estimation routes on one experiment, side by side.

:func:`compare` runs the paper's four-step route and the FE route, simulates the data's
scenario with each route's parameters (with the experiment's switching), and reports
parameters, per-step losses, force and shape errors and wall times -- as a dict (JSON-
able), a text table and a figure. The four-step route's step 3 assumes no switch and a
fully relaxed last frame; on switched data or a short record that is a bias, and this
is where it shows.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from ..fe._kinematics import kinematics_from_name
from ..io._experiment import Experiment, right_limit_index
from ..sim._material import PARAM_NAMES, Material
from ..sim._modes import AbstractMode
from ..sim._simulate import simulate
from ._fe_fit import fit_fe, initial_guess
from ._fourstep import estimate_analytic
from ._spec import fixed_poisson

__all__ = ["compare", "evaluate", "format_table", "plot_comparison", "strain_statement"]


def evaluate(material: Material, experiment: Experiment) -> dict:
    """Simulate the experiment's scenario with ``material``: force RMS error (N) against
    the force record and shape RMS error (m) against every marker frame; also returns
    the simulated curves (for plots)."""
    mk = experiment.markers
    frames = mk.times if mk is not None else np.zeros(0)
    sc = experiment.scenario.replace(ts=np.unique(np.r_[experiment.t, frames]))
    res = jax.block_until_ready(simulate(material, sc))
    ts = np.asarray(res.ts)
    fi = right_limit_index(ts, experiment.t)
    F = np.asarray(res.force)[fi]
    out = {
        "force_rms_N": float(np.sqrt(np.mean((F - experiment.force) ** 2))),
        "t": experiment.t,
        "force": F,
        "peak_strain": float(np.nanmax(np.asarray(res.peak_strain))),
        "smallest_J": float(np.nanmin(np.asarray(res.min_jacobian))),
    }
    if mk is not None:
        ui = right_limit_index(ts, mk.times)
        u = np.asarray(experiment.interpolate(np.asarray(res.u)[ui]))
        out["shape_rms_m"] = float(np.sqrt(np.mean((u - mk.displacements) ** 2)))
        out["marker_disp"] = u
        last = mk.displacements[-1]
        out["residual_shape_err_m"] = float(np.sqrt(np.mean((u[-1] - last) ** 2)))
        out["frames"] = mk.times
    return out


def compare(
    experiment: Experiment,
    *,
    truth: Material | None = None,
    mode: AbstractMode | None = None,
    n_branches: int = 2,
    fit_c3: bool = False,
    verbose: bool = False,
    init: Material | None = None,
    params: Mapping[str, Any] | None = None,
    max_iterations: int = 60,
) -> dict:
    """Run both routes and evaluate them (see module docstring); ``init`` and
    ``max_iterations`` go to the FE route (:func:`rheojax.estimate.fit_fe`), ``params``
    (fixed and bounded parameters) to both."""
    t0 = time.perf_counter()
    nu = fixed_poisson(params)
    fs, wall_jit = estimate_analytic(experiment, n_branches=n_branches, fit_c3=fit_c3, params=params)
    t_analytic = time.perf_counter() - t0
    t0 = time.perf_counter()
    fe = fit_fe(
        experiment,
        init if init is not None else initial_guess(experiment, n_branches=n_branches, fit_c3=fit_c3, poisson=nu),
        mode=mode,
        n_branches=n_branches,
        fit_c3=fit_c3,
        verbose=verbose,
        params=params,
        max_iterations=max_iterations,
    )
    t_fe = time.perf_counter() - t0
    routes = {
        "analytic": {
            "params": fs.to_dict(),
            "material": fs.material,
            "wall_s": t_analytic,
            "wall_s_after_jit": wall_jit,
        },
        "fe": {"params": fe.to_dict(), "material": fe.material, "wall_s": t_fe, "steps": fe.steps, "fit": fe},
    }
    for r in routes.values():
        ev = evaluate(r["material"], experiment)
        r["eval"] = ev
        r["force_rms_N"] = ev["force_rms_N"]
        r["shape_rms_m"] = ev.get("shape_rms_m", float("nan"))
    out = {"routes": routes, "note": experiment.note}
    out["kinematics"] = kinematics_from_name(experiment.scenario.body.kinematics).name
    out["peak_strain"] = routes["fe"]["eval"]["peak_strain"]
    out["strain_statement"] = strain_statement(out["peak_strain"], out["kinematics"])
    if truth is not None:
        td = truth.to_dict()
        out["truth"] = td
        for r in routes.values():
            got = r["material"].to_dict()
            r["rel_err"] = {k: (got[k] - td[k]) / abs(td[k]) if td[k] != 0 else got[k] - td[k] for k in td}
    return out


def strain_statement(peak: float, kinematics: str) -> str:
    """What the comparison can claim at the experiment's peak strain: the analytic
    route (the paper's Eq. 5-7 force model and residual identity) is a small-strain
    model, whatever the kinematics of the FE route."""
    s = (
        f"peak principal strain of the experiment (FE route's simulation, {kinematics} kinematics): "
        f"{peak:.1%}. The analytic route (push/hold exponentials and the residual-deformation identity, "
        "Eq. 5-7) is a small-strain model"
    )
    if peak > 0.1:
        s += "; beyond ~10 % strain its parameters carry the bias of linearisation"
        if kinematics == "small":
            s += ', and so does this FE route: fit with [body] kinematics = "finite"'
    return s + "."


def format_table(result: dict) -> str:
    """A text table of parameters, errors and times."""
    ra, rf = result["routes"]["analytic"], result["routes"]["fe"]
    ma, mf = ra["material"].to_dict(), rf["material"].to_dict()
    truth = result.get("truth")
    keys = [k for k in PARAM_NAMES if k in ma]
    head = f"{'parameter':>10} " + (f"{'truth':>12} " if truth else "") + f"{'four-step':>12} {'FE route':>12}"
    lines = [head, "-" * len(head)]
    for k in keys:
        row = f"{k:>10} " + (f"{truth[k]:12.5g} " if truth else "") + f"{ma[k]:12.5g} {mf[k]:12.5g}"
        if truth:
            row += f"   rel. err {ra['rel_err'][k]:+.2e} / {rf['rel_err'][k]:+.2e}"
        lines.append(row)
    lines.append("-" * len(head))
    se = rf["params"].get("standard_errors", {})
    if se:
        lines.append("FE route, force set η⁺ = c + α and deformation set η⁻ = c - α (± standard error):")
        m = rf["material"]
        for i in range(m.n_branches):
            for tag, val in (("force", m.force_set[i]), ("deformation", m.deformation_set[i])):
                key = f"eta_{tag}{i + 1}"
                if key not in se:  # not a free parameter of the result
                    desc = rf["params"].get("parameters", {}).get(key, {})
                    status = (
                        "(fixed)"
                        if not desc.get("vary", True)
                        else "(at bound)"
                        if desc.get("at_bound")
                        else "<- not determined: the data do not depend on it here"
                    )
                    lines.append(f"  {key:>18} = {float(val):11.4g}   {status}")
                    continue
                s_ = se[key]
                flag = "   <- not determined by these data" if s_ > 0.5 * abs(float(val)) else ""
                lines.append(f"  {key:>18} = {float(val):11.4g} ± {s_:9.3g}{flag}")
        lines.append("-" * len(head))
    lines.append(
        f"{'force RMS':>10} " + (" " * 13 if truth else "") + f"{ra['force_rms_N']:12.4g} {rf['force_rms_N']:12.4g}  N"
    )
    lines.append(
        f"{'shape RMS':>10} " + (" " * 13 if truth else "") + f"{ra['shape_rms_m']:12.4g} {rf['shape_rms_m']:12.4g}  m"
    )
    lines.append(
        f"{'wall time':>10} "
        + (" " * 13 if truth else "")
        + f"{ra['wall_s']:12.3g} {rf['wall_s']:12.3g}  s (incl. compilation; "
        + f"four-step after JIT {ra['wall_s_after_jit'] * 1e3:.1f} ms)"
    )
    losses = ra["params"]["losses"]
    lines.append("four-step losses: " + ", ".join(f"{k} {v:.3g}" for k, v in losses.items()))
    if "strain_statement" in result:
        lines.append(result["strain_statement"])
    return "\n".join(lines)


def plot_comparison(result: dict, experiment: Experiment, path=None):
    """Force (data and both fits) and a marker displacement track over time."""
    from ..plot import figure, save_figure

    fig = figure(figsize=(11, 4))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(experiment.t, experiment.force, ".", ms=3, color="0.3", label="data")
    for k, (name, r) in enumerate(result["routes"].items()):
        ev = r["eval"]
        ax.plot(ev["t"], ev["force"], lw=1.5, color=f"C{k}", label=f"{name} (RMS {ev['force_rms_N']:.3g} N)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("plate force (N)")
    ax.grid(alpha=0.3)
    ax.legend()
    mk = experiment.markers
    if mk is not None:
        ax = fig.add_subplot(1, 2, 2)
        j = int(np.argmax(mk.positions[0, :, -1]))  # the highest marker
        ax.plot(mk.times, 1e3 * mk.displacements[:, j, -1], "o", color="0.3", label=f"data (marker {mk.ids[j]})")
        for k, (name, r) in enumerate(result["routes"].items()):
            ev = r["eval"]
            ax.plot(
                ev["frames"],
                1e3 * ev["marker_disp"][:, j, -1],
                "-",
                color=f"C{k}",
                label=f"{name} (shape RMS {1e6 * ev['shape_rms_m']:.3g} µm)",
            )
        ax.set_xlabel("time (s)")
        ax.set_ylabel("vertical displacement (mm)")
        ax.grid(alpha=0.3)
        ax.legend()
    return save_figure(fig, path)
