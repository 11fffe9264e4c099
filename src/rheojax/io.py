"""Files: scenario TOML files, and writing simulation results.

Scenario file (SI units; every key is checked, unknown ones are reported with their
name)::

    [mesh]      shape = "rectangle" | "disk" | "semicircle" | "polygon" | "file"
                rectangle: width, height, nx, ny, diagonal = "right"|"left"|"alternate"|"crossed"
                disk / semicircle: radius, n_rings, center = [x, y]
                polygon: vertices = [[x, y], ...], h
                file: path (relative to the scenario file), orient = false
    [material]  preset = "clay" | "sweets" (optional); poisson, E1, E2, c1, c2, c3,
                alpha1, alpha2 set or override (c3: the parallel dashpot; more branches:
                E3.., c3.., alpha3.. with the dashpot then named c_parallel)
    [body]      density, thickness, gravity (m/s², along -y), plane = "strain"|"stress"
    [protocol]  kind = "push-hold-release": speed, push_time, hold_time, end_time
                kind = "piecewise-linear": times, displacements (plate y, m), end_time,
                       release_time (optional)
                plate = "stick" | "slip"; top = "top", bottom = "bottom" (node sets)
    [switch]    criterion = "time" | "contact-loss" | "none"; time (default: release)
    [solver]    mode = "quasi-static" | "dynamic"; rtol, atol, psi, mass =
                "lumped"|"consistent", damping (β_K, s), max_steps
    [output]    n_save (number of save times) or times = [...]; snapshots = [t, ...]
"""

from __future__ import annotations

import csv
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import mesh as meshlib
from .material import Material, MaterialError
from .protocol import Protocol, piecewise_linear, push_hold_release
from .scenario import Body, Scenario, ScenarioError, Switch, flat_compression

__all__ = ["ScenarioFile", "load_scenario", "parse_scenario", "write_force_csv", "write_result_npz"]

_NUM = (int, float)


@dataclass
class ScenarioFile:
    """What a scenario file describes."""

    scenario: Scenario
    material: Material | None
    snapshots: list[float] = field(default_factory=list)
    path: Path | None = None
    raw: dict = field(default_factory=dict)


class _Section:
    """Typed access to one TOML table, remembering which keys were read."""

    def __init__(self, name: str, table: dict, where: str):
        if not isinstance(table, dict):
            raise ScenarioError(f"{where}[{name}] must be a table")
        self.name, self.t, self.where, self.used = name, table, where, set()

    def _err(self, key, msg):
        return ScenarioError(f"{self.where}{self.name}.{key}: {msg}")

    def get(self, key, kind, default=..., *, choices=None, positive=False, nonneg=False):
        self.used.add(key)
        if key not in self.t:
            if default is ...:
                raise self._err(key, "is required")
            return default
        v = self.t[key]
        if kind is float:
            if isinstance(v, bool) or not isinstance(v, _NUM):
                raise self._err(key, f"must be a number, got {v!r}")
            v = float(v)
            if not np.isfinite(v):
                raise self._err(key, f"must be finite, got {v}")
            if positive and not v > 0:
                raise self._err(key, f"must be > 0, got {v}")
            if nonneg and not v >= 0:
                raise self._err(key, f"must be >= 0, got {v}")
        elif kind is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise self._err(key, f"must be an integer, got {v!r}")
            if positive and v <= 0:
                raise self._err(key, f"must be > 0, got {v}")
        elif kind is str:
            if not isinstance(v, str):
                raise self._err(key, f"must be a string, got {v!r}")
            if choices is not None and v not in choices:
                raise self._err(key, f"must be one of {' | '.join(choices)}, got {v!r}")
        elif kind is list:
            if not isinstance(v, list):
                raise self._err(key, f"must be a list, got {v!r}")
        elif kind is bool:
            if not isinstance(v, bool):
                raise self._err(key, f"must be true or false, got {v!r}")
        return v

    def floats(self, key, default=...):
        v = self.get(key, list, default)
        if v is default:
            return v
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self._err(key, f"must be a list of numbers, got {v!r}") from None
        if not np.all(np.isfinite(arr)):
            raise self._err(key, "must contain finite numbers")
        return arr

    def finish(self):
        extra = sorted(set(self.t) - self.used)
        if extra:
            raise self._err(extra[0], f"unknown key (allowed here: {', '.join(sorted(self.used))})")


_SECTIONS = ("mesh", "material", "body", "protocol", "switch", "solver", "output")


def _mesh(sec: _Section, base: Path | None) -> meshlib.Mesh:
    shape = sec.get("shape", str, choices=("rectangle", "disk", "semicircle", "polygon", "file"))
    try:
        if shape == "rectangle":
            return meshlib.rectangle(
                sec.get("width", float, positive=True), sec.get("height", float, positive=True),
                sec.get("nx", int, positive=True), sec.get("ny", int, positive=True),
                diagonal=sec.get("diagonal", str, "right", choices=("right", "left", "alternate", "crossed")),
            )
        if shape in ("disk", "semicircle"):
            gen = meshlib.disk if shape == "disk" else meshlib.semicircle
            center = sec.floats("center", np.zeros(2))
            if np.shape(center) != (2,):
                raise sec._err("center", "must be [x, y]")
            return gen(sec.get("radius", float, positive=True), sec.get("n_rings", int, 8, positive=True), center=tuple(center))
        if shape == "polygon":
            verts = sec.floats("vertices")
            if verts.ndim != 2 or verts.shape[1] != 2:
                raise sec._err("vertices", "must be a list of [x, y] pairs")
            return meshlib.polygon(verts, sec.get("h", float, positive=True))
        p = Path(sec.get("path", str))
        if not p.is_absolute() and base is not None:
            p = base / p
        return meshlib.read(p, orient=sec.get("orient", bool, False))
    except meshlib.MeshError as e:
        raise ScenarioError(f"{sec.where}mesh: {e}") from None


def _material(sec: _Section) -> Material:
    preset = sec.get("preset", str, None)
    vals = {}
    for k in list(sec.t):
        if k == "preset":
            continue
        vals[k] = sec.get(k, float)
    try:
        return Material.preset(preset, **vals) if preset else Material.from_dict(vals)
    except MaterialError as e:
        raise ScenarioError(f"{sec.where}material: {e}") from None


def _protocol(sec: _Section) -> Protocol:
    kind = sec.get("kind", str, "push-hold-release", choices=("push-hold-release", "piecewise-linear"))
    try:
        if kind == "push-hold-release":
            return push_hold_release(
                sec.get("speed", float, positive=True), sec.get("push_time", float, positive=True),
                sec.get("hold_time", float, 0.0, nonneg=True), sec.get("end_time", float, None),
            )
        times = sec.floats("times")
        disp = sec.floats("displacements")
        if times.shape != disp.shape:
            raise sec._err("displacements", f"needs one value per time ({len(times)}), got {len(disp)}")
        return piecewise_linear(times, disp, sec.get("end_time", float, positive=True),
                                sec.get("release_time", float, float("inf"), positive=True))
    except ValueError as e:
        if isinstance(e, ScenarioError):
            raise
        raise ScenarioError(f"{sec.where}protocol: {e}") from None


def parse_scenario(doc: dict, base: Path | None = None, where: str = "") -> ScenarioFile:
    """Build a scenario (and material, if given) from a parsed TOML document."""
    for k in doc:
        if k not in _SECTIONS:
            raise ScenarioError(f"{where}unknown section [{k}] (allowed: {', '.join(_SECTIONS)})")
    if "mesh" not in doc:
        raise ScenarioError(f"{where}missing section [mesh]")
    if "protocol" not in doc:
        raise ScenarioError(f"{where}missing section [protocol]")
    secs = {k: _Section(k, doc.get(k, {}), where) for k in _SECTIONS}
    mesh = _mesh(secs["mesh"], base)
    material = _material(secs["material"]) if "material" in doc else None
    b = secs["body"]
    try:
        body = Body(
            thickness=b.get("thickness", float, 1.0, positive=True),
            density=b.get("density", float, 1000.0, positive=True),
            gravity=b.get("gravity", float, 0.0),
            plane=b.get("plane", str, "strain", choices=("strain", "stress")),
        )
    except ScenarioError:
        raise
    pr = secs["protocol"]
    protocol = _protocol(pr)
    plate = pr.get("plate", str, "stick", choices=("stick", "slip"))
    top = pr.get("top", str, "top")
    bottom = pr.get("bottom", str, "bottom")
    for key, name in (("top", top), ("bottom", bottom)):
        if name not in mesh.node_sets:
            raise pr._err(key, f"no node set {name!r} on this mesh (have {sorted(mesh.node_sets)})")
    sw = secs["switch"]
    crit = sw.get("criterion", str, "time" if np.isfinite(protocol.release_time) else "none",
                  choices=("time", "contact-loss", "none"))
    switch = Switch(crit, sw.get("time", float, None))
    so = secs["solver"]
    opts = dict(
        mode=so.get("mode", str, "quasi-static", choices=("quasi-static", "dynamic")),
        rtol=so.get("rtol", float, 1e-6, positive=True),
        atol=so.get("atol", float, None, positive=True),
        psi=so.get("psi", float, 2000.0, positive=True),
        mass=so.get("mass", str, "lumped", choices=("lumped", "consistent")),
        damping=so.get("damping", float, 1e-4, nonneg=True),
        max_steps=so.get("max_steps", int, 16384, positive=True),
    )
    out = secs["output"]
    times = out.floats("times", None)
    n_save = out.get("n_save", int, 201, positive=True)
    snaps = out.floats("snapshots", None)
    for s in secs.values():
        s.finish()
    try:
        sc = flat_compression(mesh, protocol, plate=plate, top=top, bottom=bottom, switch=switch, body=body,
                              ts=times if times is not None else n_save, **opts)
    except ScenarioError as e:
        raise ScenarioError(f"{where}{e}") from None
    snapshots = list(map(float, snaps)) if snaps is not None else _default_snapshots(protocol)
    return ScenarioFile(sc, material, snapshots, None, doc)


def _default_snapshots(p: Protocol) -> list[float]:
    out = [0.0]
    if p.push_time is not None:
        out.append(p.push_time)
    if np.isfinite(p.release_time) and p.release_time < p.end_time:
        out.append(p.release_time)
    out.append(p.end_time)
    return sorted(set(out))


def load_scenario(path: str | Path) -> ScenarioFile:
    """Read a scenario TOML file (see the module docstring for the keys)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"scenario file {path} does not exist")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    sf = parse_scenario(doc, path.parent, where=f"{path}: ")
    sf.path = path
    return sf


def write_force_csv(path: str | Path, ts, force) -> None:
    """``t,force`` (s, N; compression positive)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "force"])
        for t, f in zip(np.asarray(ts), np.asarray(force)):
            w.writerow([repr(float(t)), repr(float(f))])


def write_result_npz(path: str | Path, result: Any, **extra) -> None:
    """Arrays ``t``, ``nodes``, ``triangles`` (or ``tetrahedra``), ``u`` (T, n, d, metres),
    ``force``, ``lam`` (multipliers), ``reactions`` and ``reaction_names``."""
    mesh = result.mesh
    key = "triangles" if mesh.dim == 2 else "tetrahedra"
    np.savez_compressed(
        path,
        t=np.asarray(result.ts),
        nodes=mesh.nodes,
        **{key: mesh.elements},
        u=np.asarray(result.u),
        force=np.asarray(result.force),
        lam=np.asarray(result.lam),
        reactions=np.asarray(result.reactions),
        reaction_names=np.asarray(result.names),
        **extra,
    )
