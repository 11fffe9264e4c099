"""The TOML reader: scenario files and experiment files (one reader for both).

Every section and key a file may hold is declared in :mod:`rheojax.io._keys` with its
meaning (SI units throughout); the reader reads only declared keys (reading an
undeclared one is a bug the test suite catches), reports unknown ones by file, section
and name, and checks every value's type and range.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import mesh as meshlib
from ..sim import Body, Scenario, ScenarioError, Switch, flat_compression
from ..sim._material import Material, MaterialError
from ..sim._modes import mode_from_name
from ..sim._protocol import Protocol, Trajectory, piecewise_linear, push_hold_release
from ..sim._scenario import PLATES
from ..sim._switch import CRITERIA
from ._experiment import (
    FORCE_UNITS,
    LENGTH_UNITS,
    TIME_UNITS,
    DataError,
    Experiment,
    locate,
    read_force_csv,
    read_markers_csv,
    recovery_from_travel,
)
from ._files import read_text
from ._keys import KEYS, declared_key

__all__ = [
    "ScenarioFile",
    "read_toml",
    "parse_scenario",
    "load_scenario",
    "load_experiment",
]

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

    def __init__(self, name: str, table: object, where: str, kind: str | None = None):
        if not isinstance(table, dict):
            raise ScenarioError(f"{where}[{name}] must be a table (a section of keys), got {table!r}")
        self.name, self.t, self.where, self.used = name, table, where, set()
        self.kind = name if kind is None else kind

    def _err(self, key, msg):
        return ScenarioError(f"{self.where}{self.name}.{key}: {msg}")

    def get(self, key: str, kind: type, default: Any = ..., *, choices=None, positive=False, nonneg=False) -> Any:
        if not declared_key(self.kind, key):
            raise AssertionError(f"the reader reads [{self.kind}] {key}, which the reader's KEYS do not declare")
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
            if nonneg and v < 0:
                raise self._err(key, f"must be >= 0, got {v}")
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

    def floats(self, key: str, default: Any = ...) -> Any:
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


_SECTIONS = tuple(KEYS)


def _mesh(sec: _Section, base: Path | None) -> meshlib.Mesh:
    shape = sec.get(
        "shape", str, choices=("rectangle", "disk", "semicircle", "polygon", "file", "box", "cylinder", "hemisphere")
    )
    try:
        if shape == "box":
            return meshlib.box(
                sec.get("width", float, positive=True),
                sec.get("depth", float, positive=True),
                sec.get("height", float, positive=True),
                sec.get("nx", int, positive=True),
                sec.get("ny", int, positive=True),
                sec.get("nz", int, positive=True),
            )
        if shape == "cylinder":
            return meshlib.cylinder(
                sec.get("radius", float, positive=True),
                sec.get("height", float, positive=True),
                sec.get("n_rings", int, 4, positive=True),
                sec.get("nz", int, 4, positive=True),
            )
        if shape == "hemisphere":
            return meshlib.hemisphere(sec.get("radius", float, positive=True), sec.get("h", float, None, positive=True))
        if shape == "rectangle":
            return meshlib.rectangle(
                sec.get("width", float, positive=True),
                sec.get("height", float, positive=True),
                sec.get("nx", int, positive=True),
                sec.get("ny", int, positive=True),
                diagonal=sec.get("diagonal", str, "right", choices=("right", "left", "alternate", "crossed")),
            )
        if shape in ("disk", "semicircle"):
            gen = meshlib.disk if shape == "disk" else meshlib.semicircle
            center = sec.floats("center", np.zeros(2))
            if np.shape(center) != (2,):
                raise sec._err("center", "must be [x, y]")
            return gen(
                sec.get("radius", float, positive=True), sec.get("n_rings", int, 8, positive=True), center=tuple(center)
            )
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
        if not declared_key("material", k):
            raise sec._err(
                k, "unknown key (allowed here: preset, poisson, E1, E2, ..., c1, ..., alpha1, ..., c_parallel)"
            )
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
                sec.get("speed", float, positive=True),
                sec.get("push_time", float, positive=True),
                sec.get("hold_time", float, 0.0, nonneg=True),
                sec.get("end_time", float, None),
            )
        times = sec.floats("times")
        disp = sec.floats("displacements")
        if times.shape != disp.shape:
            raise sec._err("displacements", f"needs one value per time ({len(times)}), got {len(disp)}")
        return piecewise_linear(
            times,
            disp,
            sec.get("end_time", float, positive=True),
            sec.get("release_time", float, float("inf"), positive=True),
        )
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
    if mesh.dim == 2 and "thickness" not in b.t:
        raise b._err(
            "thickness",
            "is required for a 2D mesh (m: the sample's depth out of the plane; every force scales with it)",
        )
    body = Body(
        thickness=b.get("thickness", float, None, positive=True) if mesh.dim == 2 else None,
        density=b.get("density", float, 1000.0, positive=True),
        gravity=b.get("gravity", float, 0.0),
        plane=b.get("plane", str, "strain", choices=("strain", "stress")),
        kinematics=b.get("kinematics", str, "small", choices=("small", "finite")),
        volumetric=b.get("volumetric", str, "auto", choices=("auto", "element", "nodal")),
    )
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
        plate = pr.get("plate", str, "stick", choices=tuple(PLATES))
        top = pr.get("top", str, "top")
        bottom = pr.get("bottom", str, "bottom")
        for key, name in (("top", top), ("bottom", bottom)):
            if name not in mesh.node_sets:
                raise pr._err(key, f"no node set {name!r} on this mesh (have {sorted(mesh.node_sets)})")
    sw = secs["switch"]
    crit = sw.get(
        "criterion",
        str,
        "time" if np.isfinite(protocol.release_time) else "none",
        choices=tuple(CRITERIA),
    )
    switch = Switch(
        crit, sw.get("time", float, None), sw.get("instrument", str, None), sw.get("after", float, 0.0, nonneg=True)
    )
    so = secs["solver"]
    mode_name = so.get("mode", str, "quasi-static", choices=("quasi-static", "dynamic"))
    opts = dict(
        rtol=so.get("rtol", float, 1e-6, positive=True),
        atol=so.get("atol", float, None, positive=True),
        psi=so.get("psi", float, 2000.0, positive=True),
        max_steps=so.get("max_steps", int, 16384, positive=True),
        linear=so.get("linear", str, "auto", choices=("auto", "banded", "sparse", "iterative")),
    )
    mass = so.get("mass", str, "lumped", choices=("lumped", "consistent"))
    damping = so.get("damping", float, 1e-4, nonneg=True)
    opts["mode"] = mode_from_name(mode_name, mass=mass, damping=damping)
    max_events = so.get("max_events", int, None, positive=True)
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
            sc = Scenario.build(
                mesh,
                fixed_list,
                protocol.end_time,
                body=body,
                switch=switch,
                ts=ts,
                instruments=instruments,
                protocol=protocol,
                max_events=max_events,
                **opts,
            )
        else:
            sc = flat_compression(
                mesh, protocol, plate=plate, top=top, bottom=bottom, switch=switch, body=body, ts=ts, **opts
            )
    except (ScenarioError, ValueError, NotImplementedError) as e:
        raise ScenarioError(f"{where}{e}") from None
    snapshots = list(map(float, snaps)) if snaps is not None else _default_snapshots(protocol)
    outside = [t for t in snapshots if not 0.0 <= t <= protocol.end_time]
    if outside:
        raise ScenarioError(f"{where}[output] snapshots {outside} lie outside the run [0, {protocol.end_time:g}] s")
    return ScenarioFile(sc, material, snapshots, None, doc, animation)


def _tables(items, name: str, where: str) -> list:
    """The tables of an array of tables ([[name]]), or one table."""
    if isinstance(items, dict):
        return [items]
    if not isinstance(items, list):
        raise ScenarioError(f"{where}[[{name}]] must be tables (sections [[{name}]]), got {items!r}")
    return items


def _fixed(items, mesh, where):
    from ..sim._constraints import fixed

    items = _tables(items, "fixed", where)
    out = []
    for k, item in enumerate(items):
        sec = _Section(f"fixed[{k}]", item, where, "fixed")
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
    from ..sim import box_instrument, halfplane, polygon_instrument, rectangle_instrument, square

    items = _tables(items, "instrument", where)
    shapes = ("square", "rectangle", "polygon", "halfplane") if dim == 2 else ("box", "halfspace")
    axes = "xyz"[:dim]
    out = []
    for k, item in enumerate(items):
        sec = _Section(f"instrument[{k}]", item, where, "instrument")
        name = sec.get("name", str, f"instrument{k}")
        shape = sec.get("shape", str, choices=shapes)
        if isinstance(sec.t.get("friction"), _NUM) and not isinstance(sec.t.get("friction"), bool):
            friction = sec.get("friction", float, nonneg=True)  # a Coulomb coefficient
        else:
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
                    inst = square(
                        name, center, sec.get("side", float, positive=True), trajectory=traj, friction=friction
                    )
                elif shape == "box":
                    size = sec.floats("size")
                    if size.shape != (3,):
                        raise sec._err("size", "must be [x, y, z] edge lengths")
                    inst = box_instrument(name, center, size, trajectory=traj, friction=friction)
                else:
                    inst = rectangle_instrument(
                        name,
                        center,
                        sec.get("width", float, positive=True),
                        sec.get("height", float, positive=True),
                        trajectory=traj,
                        friction=friction,
                    )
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


def read_toml(path: Path, what: str) -> dict:
    """The parsed TOML document of a scenario or experiment file."""
    text = read_text(path, what, ScenarioError)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None


def load_scenario(path: str | Path) -> ScenarioFile:
    """Read a scenario TOML file (see the module docstring for the keys)."""
    path = Path(path)
    doc = read_toml(path, "scenario")
    sf = parse_scenario(doc, path.parent, where=f"{path}: ")
    sf.path = path
    return sf


def load_experiment(path) -> Experiment:
    """Read an experiment file: a scenario file without [material], with

    .. code-block:: toml

        [data]
        force = "force.csv"        # columns t, force (s, N), compression positive
        markers = "markers.csv"    # columns t, id, x, y (s, -, m)
        # optional: force_columns = ["t", "force"], marker_columns = ["t", "id", "x", "y"],
        # time_unit = "s" | "ms", force_unit = "N" | "mN" | "kN" | "g" | "kgf", length_unit = "m" | "mm",
        # skip_rows = 0, displacement_column = "Distance (mm)",
        # note = "synthetic: ..."

    Paths are relative to the experiment file.
    """
    path = Path(path)
    doc = read_toml(path, "experiment")
    where = f"{path}: "
    if "material" in doc:
        raise ScenarioError(f"{where}an experiment file has no [material] section (that is what is estimated)")
    if "data" not in doc:
        raise ScenarioError(f"{where}missing section [data]")
    sf = parse_scenario(doc, path.parent, where, allow_data=True)
    sec = _Section("data", doc["data"], where)
    fcols = sec.get("force_columns", list, ["t", "force"])
    mcols = sec.get("marker_columns", list, ["t", "id", "x", "y"])
    tu = sec.get("time_unit", str, "s", choices=tuple(TIME_UNITS))
    fu = sec.get("force_unit", str, "N", choices=tuple(FORCE_UNITS))
    lu = sec.get("length_unit", str, "m", choices=tuple(LENGTH_UNITS))
    note = sec.get("note", str, "")
    sign = sec.get("force_positive", str, "compression", choices=("compression", "tension"))
    fpath = path.parent / sec.get("force", str)
    mfile = sec.get("markers", str, None)
    skip = sec.get("skip_rows", int, 0, nonneg=True)
    dcol = sec.get("displacement_column", str, None)
    du = sec.get("displacement_unit", str, lu, choices=tuple(LENGTH_UNITS))
    rec = sec.get("recovery_travel", bool, False)
    sec.finish()
    if rec and dcol is None:
        raise ScenarioError(
            f"{where}[data] recovery_travel = true needs the record's travel: name it with displacement_column"
        )
    got = read_force_csv(
        fpath,
        time_column=fcols[0],
        force_column=fcols[1],
        time_unit=tu,
        force_unit=fu,
        skip_rows=skip,
        displacement_column=dcol,
        length_unit=du,
    )
    t, f = got[0], got[1]
    disp = got[2] if dcol else None
    if sign == "tension":
        f = -f
    recovery = None
    if disp is not None:
        _check_travel(sf.scenario, t, disp, fpath, dcol, until_release=rec)
        if rec:
            recovery = recovery_from_travel(sf.scenario, t, disp, source=str(fpath))
    end = sf.scenario.end_time
    if t[-1] > end * (1 + 1e-12):
        raise DataError(
            f"{fpath}: the force data run to t = {t[-1]:g} s, past the protocol's end_time = {end:g} s "
            f"({path} [protocol]); raise end_time or trim the data"
        )
    markers = el = w = None
    if mfile is not None:
        mpath = path.parent / mfile
        markers = read_markers_csv(mpath, columns=mcols, time_unit=tu, length_unit=lu, dim=sf.scenario.mesh.dim)
        if markers.times[-1] > end * (1 + 1e-12):
            raise DataError(
                f"{mpath}: the marker frames run to t = {markers.times[-1]:g} s, past the protocol's "
                f"end_time = {end:g} s ({path} [protocol]); raise end_time or trim the data"
            )
        try:
            el, w = locate(sf.scenario.mesh, markers.positions[0], what="marker")
        except DataError as e:
            raise DataError(f"{mpath}: {e} (marker ids {markers.ids.tolist()})") from None
    return Experiment(sf.scenario, t, f, markers, el, w, note, str(fpath), disp, recovery)


def _check_travel(scenario, t, disp, path, column: str, until_release: bool = False) -> None:
    """The record's instrument travel must be the protocol's plate travel (up to its
    sign): the simulation drives the plate by the protocol, not by the record. With
    ``until_release`` only up to the release (after it the probe follows the face)."""
    if scenario.protocol is None:
        return
    t_r = float(scenario.protocol.release_time)
    if until_release:
        keep = t <= t_r
        t, disp = t[keep], disp[keep]
    plate = np.abs(np.asarray(scenario.plate_trajectory().position_np(t)).reshape(len(t), -1)[:, 0])
    dev = np.abs(np.abs(disp) - plate)
    k = int(np.argmax(dev))
    if dev[k] > 0.02 * max(float(np.max(plate)), 1e-12):
        raise DataError(
            f"{path}: the {column!r} column ({abs(disp[k]):.6g} m at t = {t[k]:g} s) departs from the protocol's "
            f"plate travel ({plate[k]:.6g} m) by more than 2 % of the push: align the record's zero (e.g. "
            "the trigger point) with the protocol, or fix the protocol"
            + (
                "; if the probe followed the recovering surface after the release, say so with [data] "
                "recovery_travel = true"
                if not until_release and t[k] > t_r
                else ""
            )
        )
