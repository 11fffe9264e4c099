"""Command line: ``rheojax simulate | fit | demo``.

A thin layer over the Python API. The CLI (and only the CLI) turns on 64-bit floats and
JAX's persistent compilation cache for its own process; importing this package loads
neither JAX nor equinox, so that it can.
"""

from __future__ import annotations

from ._fit import fit_problems
from ._main import build_parser, entry, main
from ._process import cache_dir

__all__ = ["main", "entry", "build_parser", "fit_problems", "cache_dir"]
