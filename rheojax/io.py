"""Files: scenario TOML files, and writing simulation results.

Scenario file (SI units; every key is checked, unknown ones are reported with their
name)::

    [mesh]      shape = "rectangle" | "disk" | "semicircle" | "polygon" | "file" |
                        "box" | "cylinder" | "hemisphere" (3D, z up)
                rectangle: width, height, nx, ny, diagonal = "right"|"left"|"alternate"|"crossed"
                box: width, depth, height, nx, ny, nz; cylinder: radius, height, n_rings, nz;
                hemisphere: radius, h (needs gmsh)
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
                kind = "instruments": with [[fixed]] (node_set, components) and
                [[instrument]] tables: name, shape = "square" (center, side) |
                "rectangle" (center, width, height) | "polygon" (vertices, convex) |
                "halfplane" (point, normal) | 3D: "box" (center, size) | "halfspace";
                friction = "frictionless" (axis-aligned faces) | "stick" (any face);
                times with x, y (, z) displacements (piecewise linear; none: fixed)
    [switch]    criterion = "time" | "contact-loss" | "none"; time (default: release);
                instrument (contact-loss), after (losses before it are ignored)
    [solver]    mode = "quasi-static" | "dynamic"; rtol, atol, psi, mass =
                "lumped"|"consistent", damping (β_K, s), max_steps
    [output]    n_save (number of save times) or times = [...]; snapshots = [t, ...]
"""

from __future__ import annotations

import csv
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import equinox as eqx

import numpy as np

from . import mesh as meshlib
from .material import Material, MaterialError
from .protocol import Protocol, Trajectory, piecewise_linear, push_hold_release
from .scenario import Body, Scenario, ScenarioError, Switch, flat_compression

__all__ = [
    "write_experiment", "locate", "write_vtu_series",
    "ScenarioFile", "load_scenario", "parse_scenario", "write_force_csv", "write_result_npz",
    "Markers", "Experiment", "load_experiment", "read_force_csv", "read_markers_csv", "DataError",
]


class DataError(ValueError):
    """An experiment data file is malformed; the message names the file and line."""

_NUM = (int, float)


@dataclass
class ScenarioFile:
    """What a scenario file describes."""

    scenario: Scenario
    material: Material | None
    snapshots: list[float] = field(default_factory=list)
    path: Path | None = None
    raw: dict = field(default_factory=dict)
    animation: str | None = None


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


_SECTIONS = ("mesh", "material", "body", "protocol", "switch", "solver", "output", "data", "fixed", "instrument")


def _mesh(sec: _Section, base: Path | None) -> meshlib.Mesh:
    shape = sec.get("shape", str, choices=("rectangle", "disk", "semicircle", "polygon", "file", "box", "cylinder", "hemisphere"))
    try:
        if shape == "box":
            return meshlib.box(
                sec.get("width", float, positive=True), sec.get("depth", float, positive=True),
                sec.get("height", float, positive=True), sec.get("nx", int, positive=True),
                sec.get("ny", int, positive=True), sec.get("nz", int, positive=True),
            )
        if shape == "cylinder":
            return meshlib.cylinder(sec.get("radius", float, positive=True), sec.get("height", float, positive=True),
                                    sec.get("n_rings", int, 4, positive=True), sec.get("nz", int, 4, positive=True))
        if shape == "hemisphere":
            return meshlib.hemisphere(sec.get("radius", float, positive=True), sec.get("h", float, None, positive=True))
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
    kind = sec.get("kind", str, "push-hold-release", choices=("push-hold-release", "piecewise-linear", "instruments"))
    try:
        if kind == "instruments":
            T = sec.get("end_time", float, positive=True)
            return Protocol(Trajectory([0.0], [0.0]), float("inf"), T)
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


def parse_scenario(doc: dict, base: Path | None = None, where: str = "", *, allow_data: bool = False) -> ScenarioFile:
    """Build a scenario (and material, if given) from a parsed TOML document."""
    for k in doc:
        if k not in _SECTIONS or (k == "data" and not allow_data):
            raise ScenarioError(f"{where}unknown section [{k}] (allowed: {', '.join(_SECTIONS)})")
    if "mesh" not in doc:
        raise ScenarioError(f"{where}missing section [mesh]")
    if "protocol" not in doc:
        raise ScenarioError(f"{where}missing section [protocol]")
    secs = {k: _Section(k, doc.get(k, {}), where) for k in _SECTIONS if k not in ("data", "fixed", "instrument")}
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
    with_instruments = pr.t.get("kind") == "instruments"
    if with_instruments:
        fixed_list = _fixed(doc.get("fixed", []), mesh, where)
        instruments = _instruments(doc.get("instrument", []), where, mesh.dim)
        if not instruments:
            raise ScenarioError(f"{where}protocol.kind = 'instruments' needs at least one [[instrument]]")
    else:
        for k in ("fixed", "instrument"):
            if k in doc:
                raise ScenarioError(f"{where}[[{k}]] needs protocol.kind = 'instruments'")
        plate = pr.get("plate", str, "stick", choices=("stick", "slip"))
        top = pr.get("top", str, "top")
        bottom = pr.get("bottom", str, "bottom")
        for key, name in (("top", top), ("bottom", bottom)):
            if name not in mesh.node_sets:
                raise pr._err(key, f"no node set {name!r} on this mesh (have {sorted(mesh.node_sets)})")
    sw = secs["switch"]
    crit = sw.get("criterion", str, "time" if np.isfinite(protocol.release_time) else "none",
                  choices=("time", "contact-loss", "none"))
    switch = Switch(crit, sw.get("time", float, None), sw.get("instrument", str, None),
                    sw.get("after", float, 0.0, nonneg=True))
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
    animation = out.get("animation", str, None)
    for s in secs.values():
        s.finish()
    ts = times if times is not None else n_save
    try:
        if with_instruments:
            sc = Scenario.build(mesh, fixed_list, protocol.end_time, body=body, switch=switch, ts=ts,
                                instruments=instruments, protocol=protocol, **opts)
        else:
            sc = flat_compression(mesh, protocol, plate=plate, top=top, bottom=bottom, switch=switch, body=body,
                                  ts=ts, **opts)
    except (ScenarioError, ValueError, NotImplementedError) as e:
        raise ScenarioError(f"{where}{e}") from None
    snapshots = list(map(float, snaps)) if snaps is not None else _default_snapshots(protocol)
    return ScenarioFile(sc, material, snapshots, None, doc, animation)


def _fixed(items, mesh, where):
    from .constraints import fixed

    if isinstance(items, dict):
        items = [items]
    out = []
    for k, item in enumerate(items):
        sec = _Section(f"fixed[{k}]", item, where)
        name = sec.get("node_set", str)
        if name not in mesh.node_sets:
            raise sec._err("node_set", f"no node set {name!r} on this mesh (have {sorted(mesh.node_sets)})")
        comps = sec.get("components", list, ["x", "y", "z"][: mesh.dim])
        axes = {"x": 0, "y": 1, "z": 2}
        if any(c not in axes or axes[c] >= mesh.dim for c in comps):
            raise sec._err("components", f"must be a list of {['x', 'y', 'z'][: mesh.dim]}, got {comps}")
        label = sec.get("name", str, name)
        sec.finish()
        out.append(fixed(label, mesh.node_set(name), [axes[c] for c in comps]))
    return out


def _instruments(items, where, dim=2):
    from .contact import box_instrument, halfplane, polygon_instrument, rectangle_instrument, square

    if isinstance(items, dict):
        items = [items]
    shapes = ("square", "rectangle", "polygon", "halfplane") if dim == 2 else ("box", "halfspace")
    axes = "xyz"[:dim]
    out = []
    for k, item in enumerate(items):
        sec = _Section(f"instrument[{k}]", item, where)
        name = sec.get("name", str, f"instrument{k}")
        shape = sec.get("shape", str, choices=shapes)
        friction = sec.get("friction", str, "frictionless", choices=("frictionless", "stick"))
        times = sec.floats("times", None)
        traj = None
        if times is not None:
            cols = [sec.floats(a, np.zeros(len(times))) for a in axes]
            for a, col in zip(axes, cols):
                if col.shape != times.shape:
                    raise sec._err(a, f"{', '.join(axes)} need one value per time ({len(times)})")
            try:
                traj = Trajectory(times, np.stack(cols, axis=1))
            except ValueError as e:
                raise sec._err("times", str(e)) from None
        try:
            if shape in ("halfplane", "halfspace"):
                point, normal = sec.floats("point"), sec.floats("normal")
                for key, v in (("point", point), ("normal", normal)):
                    if v.shape != (dim,):
                        raise sec._err(key, f"must have {dim} components")
                inst = halfplane(name, point, normal, trajectory=traj, friction=friction)
            elif shape == "polygon":
                verts = sec.get("vertices", list)
                try:
                    verts = np.asarray(verts, dtype=float)
                except (TypeError, ValueError):
                    raise sec._err("vertices", "must be a list of [x, y] points") from None
                if verts.ndim != 2 or verts.shape[1] != 2 or len(verts) < 3:
                    raise sec._err("vertices", f"must be at least three [x, y] points, got shape {verts.shape}")
                inst = polygon_instrument(name, verts, trajectory=traj, friction=friction)
            else:
                center = sec.floats("center")
                if center.shape != (dim,):
                    raise sec._err("center", f"must be [{', '.join(axes)}]")
                if shape == "square":
                    inst = square(name, center, sec.get("side", float, positive=True), trajectory=traj, friction=friction)
                elif shape == "box":
                    size = sec.floats("size")
                    if size.shape != (3,):
                        raise sec._err("size", "must be [x, y, z] edge lengths")
                    inst = box_instrument(name, center, size, trajectory=traj, friction=friction)
                else:
                    inst = rectangle_instrument(name, center, sec.get("width", float, positive=True),
                                                sec.get("height", float, positive=True), trajectory=traj, friction=friction)
        except (ValueError, NotImplementedError) as e:
            if isinstance(e, ScenarioError):
                raise
            raise ScenarioError(f"{where}instrument[{k}]: {e}") from None
        sec.finish()
        out.append(inst)
    return out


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


# ---------------------------------------------------------------------------------------
# Experiments: a scenario file without [material], with a [data] section
# ---------------------------------------------------------------------------------------

_TIME_UNITS = {"s": 1.0, "ms": 1e-3}
_FORCE_UNITS = {"N": 1.0, "mN": 1e-3, "kN": 1e3}
_LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}


def _read_csv(path: Path, columns: Sequence[str], numeric: Sequence[str]):
    """Rows of the named columns, as floats; errors name the file and the line."""
    if not path.exists():
        raise DataError(f"{path}: file not found")
    with open(path, newline="") as fh:
        lines = [ln for ln in fh.read().splitlines()]
    body = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise DataError(f"{path}: empty file")
    hline, header = body[0]
    names = [h.strip() for h in next(csv.reader([header]))]
    missing = [c for c in columns if c not in names]
    if missing:
        raise DataError(f"{path} line {hline}: missing column {missing[0]!r} (the header has: {', '.join(names)})")
    idx = [names.index(c) for c in columns]
    out = {c: [] for c in columns}
    lineno = []
    for n, ln in body[1:]:
        row = next(csv.reader([ln]))
        if len(row) < len(names):
            raise DataError(f"{path} line {n}: {len(row)} fields, the header has {len(names)}")
        for c, k in zip(columns, idx):
            txt = row[k].strip()
            try:
                v = float(txt)
            except ValueError:
                raise DataError(f"{path} line {n}: {c} = {txt!r} is not a number") from None
            if not np.isfinite(v):
                raise DataError(f"{path} line {n}: {c} is {txt} (must be finite)")
            out[c].append(v)
        lineno.append(n)
    if not lineno:
        raise DataError(f"{path}: no data rows")
    return {c: np.asarray(v) for c, v in out.items()}, np.asarray(lineno)


def read_force_csv(path, *, time_column="t", force_column="force", time_unit="s", force_unit="N"):
    """Force-time CSV -> (t in s, force in N, compression positive). Time must increase
    strictly."""
    path = Path(path)
    rows, lines = _read_csv(path, [time_column, force_column], [time_column, force_column])
    t = rows[time_column] * _TIME_UNITS[time_unit]
    f = rows[force_column] * _FORCE_UNITS[force_unit]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0])
        raise DataError(
            f"{path} line {lines[k + 1]}: time {rows[time_column][k + 1]} does not increase "
            f"(previous row, line {lines[k]}: {rows[time_column][k]})"
        )
    return t, f


class Markers(eqx.Module):
    """Marker (material point) positions over frames.

    Attributes:
        ids: marker ids, (M,).
        times: frame times (s), (K,), increasing; times[0] = 0 is the initial shape.
        positions: absolute positions (m), (K, M, d).
    """

    ids: np.ndarray
    times: np.ndarray
    positions: np.ndarray

    @property
    def displacements(self) -> np.ndarray:
        return self.positions - self.positions[:1]

    def frame_before(self, t: float) -> int:
        """Index of the last frame strictly before t."""
        k = np.flatnonzero(self.times < t)
        if not k.size:
            raise DataError(f"no marker frame before t = {t}")
        return int(k[-1])


def read_markers_csv(path, *, columns=("t", "id", "x", "y"), time_unit="s", length_unit="m", dim=2) -> Markers:
    """Marker CSV (columns t, id, x, y[, z]) -> :class:`Markers`. Every frame must hold
    the same marker ids as the first, which must be at t = 0; rows sorted by time."""
    path = Path(path)
    columns = list(columns)
    rows, lines = _read_csv(path, columns, columns)
    tcol, icol, xcols = columns[0], columns[1], columns[2:]
    t = rows[tcol] * _TIME_UNITS[time_unit]
    ids = rows[icol]
    if np.any(ids != np.round(ids)):
        k = int(np.flatnonzero(ids != np.round(ids))[0])
        raise DataError(f"{path} line {lines[k]}: marker id {ids[k]} is not an integer")
    ids = ids.astype(np.int64)
    bad = np.flatnonzero(np.diff(t) < 0)
    if bad.size:
        k = int(bad[0])
        raise DataError(f"{path} line {lines[k + 1]}: time {t[k + 1]} is before the previous row's {t[k]} (sort rows by time)")
    frames = np.unique(t)
    if frames[0] != 0.0:
        raise DataError(f"{path} line {lines[0]}: the first frame must be at t = 0 (the initial shape), got t = {frames[0]}")
    first = np.sort(ids[t == frames[0]])
    if len(np.unique(first)) != len(first):
        raise DataError(f"{path}: duplicate marker ids in the t = 0 frame")
    pos = np.zeros((len(frames), len(first), dim))
    for k, tf in enumerate(frames):
        sel = np.flatnonzero(t == tf)
        fid = ids[sel]
        extra = np.setdiff1d(fid, first)
        if extra.size:
            n = lines[sel[np.flatnonzero(fid == extra[0])[0]]]
            raise DataError(f"{path} line {n}: marker id {extra[0]} at t = {tf} is not in the t = 0 frame")
        if len(np.unique(fid)) != len(fid):
            n = lines[sel[0]]
            raise DataError(f"{path} line {n}: duplicate marker ids in the frame t = {tf}")
        if len(fid) != len(first):
            lack = np.setdiff1d(first, fid)
            raise DataError(f"{path} line {lines[sel[0]]}: the frame t = {tf} lacks marker id(s) {lack.tolist()}")
        order = np.searchsorted(first, fid)
        for j, c in enumerate(xcols[:dim]):
            pos[k, order, j] = rows[c][sel] * _LENGTH_UNITS[length_unit]
    return Markers(first, frames, pos)


class Experiment(eqx.Module):
    """A compression experiment: the scenario it was run in, and its data.

    Attributes:
        scenario: mesh, constraints, protocol (the file's sections without [material]).
        t, force: force record (s, N; compression positive).
        markers: marker frames, or None.
        marker_elements, marker_weights: containing element and barycentric weights of
            each marker's initial position, (M,) and (M, d+1).
        note: free text from the file ([data] note), e.g. "synthetic: ...".
    """

    scenario: Scenario
    t: np.ndarray
    force: np.ndarray
    markers: Markers | None
    marker_elements: np.ndarray | None
    marker_weights: np.ndarray | None
    note: str = ""

    @property
    def protocol(self) -> Protocol:
        return self.scenario.protocol

    def interpolate(self, u):
        """Displacement field(s) (..., n_nodes, d) at the markers -> (..., M, d)."""
        import jax.numpy as jnp

        nodes = self.scenario.mesh.elements[self.marker_elements]  # (M, k)
        w = jnp.asarray(self.marker_weights)
        return jnp.einsum("...mkd,mk->...md", jnp.asarray(u)[..., nodes, :], w)


def locate(mesh: meshlib.Mesh, points: np.ndarray, *, what="point"):
    """Containing element and barycentric weights of each point; error if outside."""
    X = mesh.nodes[mesh.elements]  # (m, k, d)
    d = mesh.dim
    T = np.transpose(X[:, 1:, :] - X[:, :1, :], (0, 2, 1))  # (m, d, d)
    Tinv = np.linalg.inv(T)
    lam = np.einsum("mij,pmj->pmi", Tinv, points[:, None, :] - X[None, :, 0, :])  # (p, m, d)
    bary = np.concatenate([1 - lam.sum(-1, keepdims=True), lam], axis=-1)  # (p, m, k)
    score = bary.min(-1)
    el = np.argmax(score, axis=1)
    ok = score[np.arange(len(points)), el] >= -1e-9
    if not np.all(ok):
        k = int(np.flatnonzero(~ok)[0])
        raise DataError(f"{what} {k} at {points[k].tolist()} lies outside the mesh")
    return el, bary[np.arange(len(points)), el]


def load_experiment(path) -> Experiment:
    """Read an experiment file: a scenario file without [material], with

    .. code-block:: toml

        [data]
        force = "force.csv"        # columns t, force (s, N), compression positive
        markers = "markers.csv"    # columns t, id, x, y (s, -, m)
        # optional: force_columns = ["t", "force"], marker_columns = ["t", "id", "x", "y"],
        # time_unit = "s" | "ms", force_unit = "N" | "mN" | "kN", length_unit = "m" | "mm",
        # note = "synthetic: ..."

    Paths are relative to the experiment file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"experiment file {path} does not exist")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    where = f"{path}: "
    if "material" in doc:
        raise ScenarioError(f"{where}an experiment file has no [material] section (that is what is estimated)")
    if "data" not in doc:
        raise ScenarioError(f"{where}missing section [data]")
    sf = parse_scenario(doc, path.parent, where, allow_data=True)
    sec = _Section("data", doc["data"], where)
    fcols = sec.get("force_columns", list, ["t", "force"])
    mcols = sec.get("marker_columns", list, ["t", "id", "x", "y"])
    tu = sec.get("time_unit", str, "s", choices=tuple(_TIME_UNITS))
    fu = sec.get("force_unit", str, "N", choices=tuple(_FORCE_UNITS))
    lu = sec.get("length_unit", str, "m", choices=tuple(_LENGTH_UNITS))
    note = sec.get("note", str, "")
    fpath = path.parent / sec.get("force", str)
    mfile = sec.get("markers", str, None)
    sec.finish()
    t, f = read_force_csv(fpath, time_column=fcols[0], force_column=fcols[1], time_unit=tu, force_unit=fu)
    markers = el = w = None
    if mfile is not None:
        mpath = path.parent / mfile
        markers = read_markers_csv(mpath, columns=mcols, time_unit=tu, length_unit=lu, dim=sf.scenario.mesh.dim)
        try:
            el, w = locate(sf.scenario.mesh, markers.positions[0], what="marker")
        except DataError as e:
            raise DataError(f"{mpath}: {e} (marker ids {markers.ids.tolist()})") from None
    return Experiment(sf.scenario, t, f, markers, el, w, note)


def write_experiment(directory, scenario_toml: str, t, force, markers: Markers | None = None, note: str = "") -> Path:
    """Write an experiment folder: experiment.toml (``scenario_toml`` plus a [data]
    section), force.csv and markers.csv."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    write_force_csv(directory / "force.csv", t, force)
    data = ["[data]", 'force = "force.csv"']
    if markers is not None:
        with open(directory / "markers.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "id", "x", "y"] + (["z"] if markers.positions.shape[-1] == 3 else []))
            for k, tf in enumerate(markers.times):
                for j, mid in enumerate(markers.ids):
                    w.writerow([repr(float(tf)), int(mid)] + [repr(float(v)) for v in markers.positions[k, j]])
        data.append('markers = "markers.csv"')
    if note:
        data.append(f"note = {json_str(note)}")
    (directory / "experiment.toml").write_text(scenario_toml.rstrip() + "\n\n" + "\n".join(data) + "\n")
    return directory / "experiment.toml"


def json_str(s: str) -> str:
    import json

    return json.dumps(s)


def write_vtu_series(result, directory, name: str = "rheojax", *, every: int = 1) -> Path:
    """One .vtu file per saved time (point data ``displacement`` and ``multiplier``)
    and a ParaView collection ``<name>.pvd`` that lists them with their times."""
    meshio = meshlib._meshio()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    mesh = result.mesh
    cell = "triangle" if mesh.dim == 2 else "tetra"
    pad = (lambda a: np.c_[a, np.zeros(len(a))]) if mesh.dim == 2 else (lambda a: a)
    ts = np.asarray(result.ts)
    u = np.asarray(result.u)
    lam = np.asarray(result.lam)
    entries = []
    for k in range(0, len(ts), every):
        fname = f"{name}_{k:05d}.vtu"
        m = meshio.Mesh(pad(mesh.nodes), [(cell, mesh.elements)],
                        point_data={"displacement": pad(u[k]), "multiplier": pad(lam[k])})
        m.write(str(directory / fname))
        entries.append(f'    <DataSet timestep="{float(ts[k])!r}" part="0" file="{fname}"/>')
    pvd = directory / f"{name}.pvd"
    pvd.write_text('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
                   + "\n".join(entries) + "\n  </Collection>\n</VTKFile>\n")
    return pvd
