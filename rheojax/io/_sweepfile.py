"""Sweep files: a scenario file and a table of parameter sets (``rheojax sweep``).

.. code-block:: toml

    scenario = "clay_flat.toml"     # relative to this file; its [material] is the base

    [parameters]                    # a grid: every combination, the last key fastest
    E1 = [2e4, 4e4, 8e4]
    poisson = [0.3, 0.45]
    # or one row per member: file = "sets.csv" (columns named as [material] keys)

    [sweep]                         # optional
    chunk_size = 16                 # members per chunk (default: four chunks per worker)

Every member is the base material with the row's values in place of its own.
"""

from __future__ import annotations

import csv
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..sim._errors import ScenarioError
from ..sim._material import Material, MaterialError
from ._files import read_text
from ._schema import ScenarioFile, load_scenario, read_toml

__all__ = ["SweepFile", "load_sweep"]


@dataclass
class SweepFile:
    """What a sweep file describes.

    Attributes:
        path: the sweep file.
        scenario_file: the scenario every member runs (and its base material).
        names: the varied material keys, in the table's order.
        values: every member's values of them, (B, len(names)).
        materials: every member's material.
        chunk_size: members per chunk, or None (the default).
    """

    path: Path
    scenario_file: ScenarioFile
    names: tuple[str, ...]
    values: np.ndarray
    materials: list[Material]
    chunk_size: int | None


def load_sweep(path: str | Path) -> SweepFile:
    """Read a sweep file (see the module docstring); errors name the file, key or row."""
    path = Path(path)
    doc = read_toml(path, "sweep")
    where = f"{path}: "
    extra = sorted(set(doc) - {"scenario", "parameters", "sweep"})
    if extra:
        raise ScenarioError(f"{where}unknown key {extra[0]!r} (allowed: scenario, [parameters], [sweep])")
    if not isinstance(doc.get("scenario"), str):
        raise ScenarioError(f'{where}scenario = "FILE.toml" is required (the scenario every member runs)')
    sf = load_scenario(path.parent / doc["scenario"])
    if sf.material is None:
        raise ScenarioError(f"{where}{doc['scenario']} has no [material]: the sweep varies that base material")
    params = doc.get("parameters")
    if not isinstance(params, dict) or not params:
        raise ScenarioError(f'{where}[parameters] is required: lists of values (a grid), or file = "sets.csv"')
    base = sf.material.to_dict()
    if "file" in params:
        if len(params) > 1:
            raise ScenarioError(f"{where}[parameters] has a file and lists: give one or the other")
        names, rows, labels = _table(path.parent / str(params["file"]))
    else:
        names = tuple(params)
        for n, v in params.items():
            if not isinstance(v, list) or not v or not all(isinstance(x, (int, float)) for x in v):
                raise ScenarioError(f"{where}parameters.{n} must be a non-empty list of numbers, got {v!r}")
        rows = [tuple(float(x) for x in combo) for combo in itertools.product(*params.values())]
        labels = [f"member {k}" for k in range(len(rows))]
    unknown = [n for n in names if n not in base]
    if unknown:
        raise ScenarioError(f"{where}unknown material key {unknown[0]!r} (the base material has: {', '.join(base)})")
    materials = []
    for row, label in zip(rows, labels):
        try:
            materials.append(sf.material.replace(**dict(zip(names, row))))
        except (MaterialError, ValueError) as e:
            raise ScenarioError(
                f"{where}{label} ({', '.join(f'{n} = {x:g}' for n, x in zip(names, row))}): {e}"
            ) from None
    sweep = doc.get("sweep", {})
    if not isinstance(sweep, dict) or set(sweep) - {"chunk_size"}:
        raise ScenarioError(f"{where}[sweep] takes chunk_size only")
    chunk = sweep.get("chunk_size")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ScenarioError(f"{where}sweep.chunk_size must be a positive integer, got {chunk!r}")
    return SweepFile(path, sf, tuple(names), np.asarray(rows, float).reshape(len(rows), len(names)), materials, chunk)


def _table(path: Path) -> tuple[tuple[str, ...], list[tuple[float, ...]], list[str]]:
    """The columns and rows of a parameter-set CSV (blank lines and ``#`` comments skipped)."""
    lines = [(i + 1, ln) for i, ln in enumerate(read_text(path, "parameter", ScenarioError).splitlines())]
    lines = [(i, ln) for i, ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) < 2:
        raise ScenarioError(f"{path}: a header and at least one row of parameter values are needed")
    reader = csv.reader([ln for _, ln in lines])
    names = tuple(h.strip() for h in next(reader))
    rows, labels = [], []
    for (n, _), row in zip(lines[1:], reader):
        if len(row) != len(names):
            raise ScenarioError(f"{path} line {n}: {len(row)} fields, the header has {len(names)}")
        try:
            rows.append(tuple(float(x) for x in row))
        except ValueError:
            raise ScenarioError(f"{path} line {n}: not all numbers: {row}") from None
        labels.append(f"{path.name} line {n}")
    return names, rows, labels
