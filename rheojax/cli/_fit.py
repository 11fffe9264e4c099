"""``rheojax fit EXPERIMENT.toml --out DIR``: estimate parameters by the analytic route,
the FE route or both, and say when a fit cannot be trusted."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ._process import heartbeat


def _jsonable(x):
    import numpy as np

    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if k not in ("material", "eval", "fit")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray,)) or hasattr(x, "shape"):
        return np.asarray(x).tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def cmd_fit(args) -> int:  # noqa: C901 - one command's steps in order
    from ..estimate import (
        compare,
        estimate_analytic,
        evaluate,
        fit_fe,
        fixed_poisson,
        format_table,
        initial_guess,
        param_names,
        plot_comparison,
    )
    from ..io import DataError, RunFolder, load_experiment
    from ..sim import Material
    from ..sim._modes import mode_from_name

    spec = _param_spec(args)  # bad flags fail before any work
    init = Material.from_file(args.init) if args.init else None
    nu = fixed_poisson(spec)
    if args.route == "analytic" and init is not None:
        raise DataError(
            "--init: the analytic route starts each step from its own grid search; --init is the FE route's"
        )
    exp = heartbeat(lambda: load_experiment(args.experiment), f"reading {args.experiment}", args.quiet)
    mode = mode_from_name(args.mode) if args.mode else None
    truth = _read_truth(args.truth) if args.truth else None
    n_fe = len(param_names(args.branches, args.fit_c3))
    if args.route in ("fe", "both"):
        exp.require_force("fe", n_fe)
    exp.require_force("analytic", 2 * args.branches + int(args.fit_c3))  # the analytic route starts the FE one
    folder = RunFolder(args.out, " ".join(["rheojax", *sys.argv[1:]]), overwrite=args.overwrite)
    out = folder.path
    say = (lambda *a: None) if args.quiet else print
    if folder.removed:
        say(f"removed {len(folder.removed)} file(s) of the previous run in {out} (listed in its manifest)")
    say(
        f"experiment {args.experiment}: {len(exp.t)} force samples, "
        f"{0 if exp.markers is None else len(exp.markers.times)} marker frames"
        + ("" if exp.recovery is None else f", {len(exp.recovery.times)} recovery travel samples")
        + f"; {exp.note}"
    )
    if args.route == "both":
        say("running both routes (the FE route compiles the simulation and its Jacobian first: ~1 min)...")
        res = compare(
            exp,
            truth=truth,
            mode=mode,
            n_branches=args.branches,
            fit_c3=args.fit_c3,
            verbose=not args.quiet,
            init=init,
            params=spec,
            max_iterations=args.max_iterations,
        )
        mat = res["routes"]["fe"]["material"]
        params = dict(res["routes"]["fe"]["params"])
        params["routes"] = {
            k: {**v["params"], "force_rms_N": v["force_rms_N"], "shape_rms_m": v["shape_rms_m"], "wall_s": v["wall_s"]}
            for k, v in res["routes"].items()
        }
        table = format_table(res)
        say(table)
        folder.file("comparison.txt").write_text(table + "\n")
        folder.file("comparison.json").write_text(json.dumps(_jsonable(res), indent=2))
        plot_comparison(res, exp, folder.file("fit.png"))
    else:
        if args.route == "analytic":
            try:
                fs, wall = estimate_analytic(exp, n_branches=args.branches, fit_c3=args.fit_c3, params=spec)
            except ValueError as e:
                raise DataError(f"--fix/--bound: {e}") from None
            params, mat = fs.to_dict(), fs.material
            params["wall_s_after_jit"] = wall
        else:
            say("FE route: compiling the simulation and its Jacobian (~1 min), then Levenberg-Marquardt...")
            fe = fit_fe(
                exp,
                init
                if init is not None
                else initial_guess(exp, n_branches=args.branches, fit_c3=args.fit_c3, poisson=nu),
                mode=mode,
                n_branches=args.branches,
                fit_c3=args.fit_c3,
                verbose=not args.quiet,
                params=spec,
                max_iterations=args.max_iterations,
            )
            params, mat = fe.to_dict(), fe.material
            assert isinstance(mat, Material)  # the CLI fits one material
            params["wall_s"] = fe.wall_s
        ev = evaluate(mat, exp)
        params["force_rms_N"], params["shape_rms_m"] = ev["force_rms_N"], ev.get("shape_rms_m")
        plot_comparison({"routes": {args.route: {"eval": ev}}}, exp, folder.file("fit.png"))
        say(json.dumps(params, indent=2))
    params["route"] = args.route
    params["units"] = {"poisson": "1", "E": "Pa", "c, alpha, c3": "Pa s"}
    folder.file("params.json").write_text(json.dumps(_jsonable(params), indent=2))
    folder.file("material.toml").write_text(material_toml(mat, f"fitted by rheojax fit --route {args.route}"))
    problems = fit_problems(params, exp)
    if problems:
        params["problems"] = problems
        folder.file("params.json").write_text(json.dumps(_jsonable(params), indent=2))
    folder.finish(problems=problems)
    say(f"wrote {out}/params.json, material.toml (rheojax simulate --material) and fit.png")
    if problems:
        for p in problems:
            print(f"error: the fit is not trustworthy: {p}", file=sys.stderr)
        return 3
    return 0


def material_toml(material, comment: str) -> str:
    """The material as a scenario's ``[material]`` table (floats at full precision)."""
    lines = [f"# {comment}", "[material]"]
    lines += [f"{k} = {float(v)!r}" for k, v in material.to_dict().items()]
    return "\n".join(lines) + "\n"


def _param_spec(args) -> dict:
    """The routes' ``params`` from ``--fix NAME=V`` and ``--bound NAME=LO:HI``."""
    from ..estimate import param_names, parse_assignment, parse_bound, parse_params
    from ..io import DataError

    spec: dict = {}
    try:
        for text in args.fix:
            name, value = parse_assignment(text)
            spec.setdefault(name, {}).update(value=value, vary=False)
        for text in args.bound:
            name, lo, hi = parse_bound(text)
            spec.setdefault(name, {}).update(min=lo, max=hi)
        parse_params(spec, param_names(args.branches, args.fit_c3))  # names, keys, bounds
    except (ValueError, TypeError) as e:
        raise DataError(f"--fix/--bound: {e}") from None
    return spec


def _read_truth(path: str):
    from ..io import DataError
    from ..io._files import read_text
    from ..sim import Material, MaterialError

    p = Path(path)
    try:
        return Material.from_dict(json.loads(read_text(p, "--truth", DataError)))
    except json.JSONDecodeError as e:
        raise DataError(f"--truth {p} line {e.lineno}: not valid JSON ({e.msg})") from None
    except (KeyError, TypeError, MaterialError) as e:
        raise DataError(f"--truth {p}: not a material's parameters ({e})") from None


def fit_problems(params: dict, experiment) -> list[str]:
    """Why a finished fit cannot be trusted (empty: no reason found): a force residual
    no better than a constant's, or moduli and viscosities that are not physical for a
    body that carried the measured force."""
    import numpy as np

    out = []
    f = np.asarray(experiment.force)
    spread = float(np.sqrt(np.mean((f - f.mean()) ** 2)))
    routes = params.get("routes") or {params.get("route", "fit"): params}
    for name, r in routes.items():
        rms = r.get("force_rms_N")
        if rms is not None and np.isfinite(rms) and spread > 0 and rms >= 0.9 * spread:
            out.append(
                f"the {name} route's force residual ({rms:.3g} N RMS) is no better than a constant's "
                f"({spread:.3g} N): the model does not describe these data"
            )
        if rms is not None and not np.isfinite(rms):
            out.append(f"the {name} route's fitted force is not finite")
        E = [v for k, v in r.items() if k.startswith("E") and k[1:].isdigit()]
        if any(not (np.isfinite(e) and e > 1.0) for e in E):
            out.append(f"the {name} route's moduli {E} Pa are not physical for a solid (E ≤ 1 Pa)")
    return out
