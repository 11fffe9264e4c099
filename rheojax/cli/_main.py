"""The ``rheojax`` command's parser, its error codes and its entry point."""

from __future__ import annotations

import argparse
import os
import sys

from ._demo import cmd_demo
from ._fit import cmd_fit
from ._process import enable_cache, enable_x64, ignore_interrupts
from ._simulate import cmd_simulate
from ._sweep import cmd_sweep


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("rheojax-fe")
    except PackageNotFoundError:
        ver = "unknown (not installed)"
    p = argparse.ArgumentParser(prog="rheojax", description="Finite elements for rheological objects (JAX).")
    p.add_argument("--version", action="version", version=f"rheojax {ver}")
    sub = p.add_subparsers(dest="command", required=True)

    def common(q, out_default=None):
        q.add_argument("--out", required=out_default is None, default=out_default, help="output folder")
        q.add_argument("--overwrite", action="store_true", help="write into a non-empty folder not written by rheojax")
        q.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")

    s = sub.add_parser("simulate", help="run a scenario file, write force.csv, result.npz and plots")
    s.add_argument("scenario", help="scenario TOML file")
    common(s)
    s.add_argument("--mode", choices=("quasi-static", "dynamic"), help="override [solver] mode")
    s.add_argument("--preset", help="material preset if the file has no [material]")
    s.add_argument(
        "--material",
        help="material file (.toml with [material], or .json, e.g. a fit's material.toml): replaces [material]",
    )
    s.add_argument("--no-plots", action="store_true")
    s.add_argument("--quiet", action="store_true")
    g = s.add_mutually_exclusive_group()
    g.add_argument(
        "--progress",
        action="store_true",
        help="live status also without a terminal (default: live on a terminal, a line every 30 s without one)",
    )
    g.add_argument(
        "--no-progress",
        action="store_true",
        help="no status and no partial results on Ctrl-C/SIGTERM (the compiled run is then cached)",
    )
    s.set_defaults(func=cmd_simulate)
    f = sub.add_parser("fit", help="estimate parameters from an experiment file, write params.json and plots")
    f.add_argument("experiment", help="experiment TOML file (a scenario file with [data], without [material])")
    common(f)
    f.add_argument("--route", choices=("analytic", "fe", "both"), default="both")
    f.add_argument("--mode", choices=("quasi-static", "dynamic"), help="simulation mode of the FE route")
    f.add_argument("--branches", type=int, default=2, help="number of Maxwell branches")
    f.add_argument("--fit-c3", action="store_true", help="also fit the parallel dashpot (c_parallel)")
    f.add_argument("--truth", help="params.json with known parameters (synthetic data): report errors")
    f.add_argument("--init", metavar="FILE", help="FE route: start from this material file (.toml or .json)")
    f.add_argument(
        "--fix", metavar="NAME=VALUE", action="append", default=[], help="FE route: hold a parameter (repeatable)"
    )
    f.add_argument(
        "--bound",
        metavar="NAME=LO:HI",
        action="append",
        default=[],
        help="FE route: bound a parameter, either side may be empty (repeatable)",
    )
    f.add_argument("--max-iterations", type=int, default=60, help="FE route: iteration limit (default 60)")
    f.add_argument("--quiet", action="store_true")
    f.set_defaults(func=cmd_fit)
    w = sub.add_parser(
        "sweep", help="run a scenario for a table of parameter sets (on a Dask cluster), write sweep.csv"
    )
    w.add_argument("sweep", help="sweep TOML file: scenario = FILE and a [parameters] grid or file")
    common(w)
    where = w.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="run the chunks on a local Dask cluster of N worker processes")
    where.add_argument("--scheduler", metavar="ADDRESS", help="run the chunks on the Dask scheduler at ADDRESS")
    w.add_argument("--quiet", action="store_true")
    w.set_defaults(func=cmd_sweep)
    d = sub.add_parser("demo", help="the main demo: simulations of a clay sample and a fit, plots")
    common(d, out_default="demo_out")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    # diffrax checks its inputs with equinox runtime errors, which are host callbacks, and
    # JAX does not cache computations holding callbacks: errors become NaNs instead
    # (equinox reads this on import), and rheojax checks the results on the host.
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    try:
        args = build_parser().parse_args(argv)
        return _main(args)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130


def _main(args) -> int:
    import warnings

    from .._resources import ResourceError
    from ..io import DataError, OutputFolderError
    from ..mesh import MeshError
    from ..sim import MaterialError, ScenarioError, SimulationError
    from ..sweep import StoreError

    warnings.formatwarning = lambda message, category, *a, **k: f"warning: {message}\n"
    enable_x64()
    enable_cache(args)
    try:
        return args.func(args)
    except (ScenarioError, MeshError, DataError, MaterialError, FileNotFoundError, OutputFolderError, StoreError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (SimulationError, ResourceError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def entry() -> None:
    """The ``rheojax`` command: :func:`main`, then exit; a Ctrl-C while the process
    shuts down (JAX's exit handlers) is ignored, the work being done."""
    code = main()
    ignore_interrupts()
    sys.exit(code)
