"""Experiments: what was measured in a compression test, and its data files.

An :class:`Experiment` is a scenario (the setup: mesh, constraints, protocol; no
material -- that is what is estimated) with a force record and, optionally, marker
frames: material points tracked by a camera. This module reads and writes the two CSV
formats (force: ``t, force``; markers: ``t, id, x, y[, z]``), with errors that name the
file and the line, and locates markers in the mesh. The experiment *file* (TOML) is
read by :mod:`rheojax.io._schema`.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..mesh._mesh import Mesh
from ..sim._protocol import Protocol
from ..sim._scenario import Scenario
from ._files import read_text

__all__ = [
    "DataError",
    "TIME_UNITS",
    "FORCE_UNITS",
    "LENGTH_UNITS",
    "read_force_csv",
    "write_force_csv",
    "write_table_csv",
    "Markers",
    "read_markers_csv",
    "Recovery",
    "recovery_from_travel",
    "Experiment",
    "locate",
    "marker_values",
    "right_limit_index",
    "write_experiment",
]


class DataError(ValueError):
    """An experiment data file is malformed; the message names the file and line."""


STANDARD_GRAVITY = 9.80665
"""m/s², by which texture analysers' gram- and kilogram-force are newtons."""

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "min": 60.0}
FORCE_UNITS = {
    "N": 1.0,
    "mN": 1e-3,
    "kN": 1e3,
    "g": 1e-3 * STANDARD_GRAVITY,  # gram-force, as texture analysers write "g"
    "gf": 1e-3 * STANDARD_GRAVITY,
    "kgf": STANDARD_GRAVITY,
    "lbf": 0.45359237 * STANDARD_GRAVITY,
}
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}


def _delimiter(header: str) -> str:
    """The field separator of a header line: a tab, a semicolon or a comma."""
    for d in ("\t", ";", ","):
        if d in header:
            return d
    return ","


def _read_csv(path: Path, columns: Sequence[str], skip_rows: int = 0):
    """Rows of the named columns, as floats (comma-, semicolon- or tab-separated, the
    separator taken from the header; ``skip_rows`` lines of an instrument's preamble
    before it; blank lines and ``#`` comments skipped); errors name the file and line."""
    lines = read_text(path, "data", DataError).splitlines()
    if skip_rows >= len(lines):
        raise DataError(f"{path}: skip_rows = {skip_rows}, but the file has {len(lines)} lines")
    body = [
        (i + 1, ln) for i, ln in enumerate(lines) if i >= skip_rows and ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not body:
        raise DataError(f"{path}: empty file")
    hline, header = body[0]
    delim = _delimiter(header)
    names = [h.strip() for h in next(csv.reader([header], delimiter=delim))]
    missing = [c for c in columns if c not in names]
    if missing:
        raise DataError(f"{path} line {hline}: missing column {missing[0]!r} (the header has: {', '.join(names)})")
    idx = [names.index(c) for c in columns]
    out = {c: [] for c in columns}
    lineno = []
    for n, ln in body[1:]:
        row = next(csv.reader([ln], delimiter=delim))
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


def read_force_csv(
    path: str | Path,
    *,
    time_column: str = "t",
    force_column: str = "force",
    time_unit: str = "s",
    force_unit: str = "N",
    skip_rows: int = 0,
    displacement_column: str | None = None,
    length_unit: str = "m",
) -> tuple[Float[np.ndarray, " n"], ...]:
    """Force-time CSV (or TSV) -> (t in s, force in N[, displacement in m]). Time must
    increase; a time repeated on two consecutive rows is a jump (a release: the left and
    the right limit) and keeps the right limit, the row after the jump, which is what a
    simulation is compared with (and what :func:`write_force_csv` writes).
    Units: :data:`TIME_UNITS`, :data:`FORCE_UNITS` (``g``, ``kgf`` are forces, with
    standard gravity), :data:`LENGTH_UNITS`. With ``displacement_column`` the third
    array is that column (e.g. a texture analyser's probe travel)."""
    path = Path(path)
    for what, unit, table in (("time", time_unit, TIME_UNITS), ("force", force_unit, FORCE_UNITS)):
        if unit not in table:
            raise DataError(f"{path}: unknown {what} unit {unit!r} (known: {', '.join(table)})")
    if length_unit not in LENGTH_UNITS:
        raise DataError(f"{path}: unknown length unit {length_unit!r} (known: {', '.join(LENGTH_UNITS)})")
    cols = [time_column, force_column] + ([displacement_column] if displacement_column else [])
    rows, lines = _read_csv(path, cols, skip_rows)
    t = rows[time_column] * TIME_UNITS[time_unit]
    f = rows[force_column] * FORCE_UNITS[force_unit]
    disp = rows[displacement_column] * LENGTH_UNITS[length_unit] if displacement_column else None
    dt = np.diff(t)
    triple = np.flatnonzero((dt[:-1] == 0) & (dt[1:] == 0))
    if triple.size:
        k = int(triple[0])
        raise DataError(f"{path} line {lines[k + 2]}: time {rows[time_column][k]} appears on three rows")
    keep = np.r_[dt != 0, True]  # of a repeated time, the last row
    t, f, lines = t[keep], f[keep], [ln for ln, k in zip(lines, keep) if k]
    disp = None if disp is None else disp[keep]
    rows = {time_column: rows[time_column][keep]}
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0])
        raise DataError(
            f"{path} line {lines[k + 1]}: time {rows[time_column][k + 1]} does not increase "
            f"(previous row, line {lines[k]}: {rows[time_column][k]})"
        )
    return (t, f) if disp is None else (t, f, disp)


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


def read_markers_csv(
    path: str | Path,
    *,
    columns: Sequence[str] = ("t", "id", "x", "y"),
    time_unit: str = "s",
    length_unit: str = "m",
    dim: int = 2,
) -> Markers:
    """Marker CSV (columns t, id, x, y[, z]) -> :class:`Markers`. Every frame must hold
    the same marker ids as the first, which must be at t = 0; rows sorted by time."""
    path = Path(path)
    columns = list(columns)
    rows, lines = _read_csv(path, columns)
    tcol, icol, xcols = columns[0], columns[1], columns[2:]
    t = rows[tcol] * TIME_UNITS[time_unit]
    ids = rows[icol]
    if np.any(ids != np.round(ids)):
        k = int(np.flatnonzero(ids != np.round(ids))[0])
        raise DataError(f"{path} line {lines[k]}: marker id {ids[k]} is not an integer")
    ids = ids.astype(np.int64)
    bad = np.flatnonzero(np.diff(t) < 0)
    if bad.size:
        k = int(bad[0])
        raise DataError(
            f"{path} line {lines[k + 1]}: time {t[k + 1]} is before the previous row's {t[k]} (sort rows by time)"
        )
    frames = np.unique(t)
    if frames[0] != 0.0:
        raise DataError(
            f"{path} line {lines[0]}: the first frame must be at t = 0 (the initial shape), got t = {frames[0]}"
        )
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
            pos[k, order, j] = rows[c][sel] * LENGTH_UNITS[length_unit]
    return Markers(first, frames, pos)


class Recovery(eqx.Module):
    """The instrument's travel after the release, where the probe followed the
    recovering contact face under (almost) zero force: a creep-recovery record, shape
    data of the contact face.

    A flat probe resting on the face touches its highest point, so the recorded travel
    at time t is the least compression of the face's nodes along the push,
    ``min_i p · u_i(t)`` (:meth:`travel_of`).

    Attributes:
        times: sample times after the release (s), (K,).
        travel: the probe's travel at them (m), compression positive (into the body), (K,).
        nodes: the contact face: the node indices of the pushing constraint, (F,).
        direction: the unit push direction p, (d,).
    """

    times: np.ndarray
    travel: np.ndarray
    nodes: np.ndarray
    direction: np.ndarray

    def travel_of(self, u: Float[ArrayLike, "... n d"]) -> Float[Array, ...]:
        """The probe's travel on a body displaced by ``u`` (..., n_nodes, d): the
        least compression of the face's nodes along the push."""
        face = jnp.asarray(u)[..., np.asarray(self.nodes), :] @ jnp.asarray(self.direction)
        return jnp.min(face, axis=-1)


def recovery_from_travel(
    scenario: Scenario, t: Float[ArrayLike, " n"], travel: Float[ArrayLike, " n"], *, source: str = "the record"
) -> Recovery:
    """The samples of an instrument-travel record after the scenario's release, as a
    :class:`Recovery` of the face that the pushing constraint (``force_on``) holds.
    ``travel`` may count either way: its sign is taken from the push (compression
    positive)."""
    t, travel = np.asarray(t, float), np.asarray(travel, float)
    if t.shape != travel.shape or t.ndim != 1:
        raise DataError(f"{source}: times and travel must be 1-D arrays of one length, got {t.shape}, {travel.shape}")
    prot = scenario.protocol
    t_r = float(prot.release_time) if prot is not None else np.inf
    if not np.isfinite(t_r):
        raise DataError(f"{source}: a recovery travel needs a protocol with a release")
    after = t > t_r
    if not np.any(after):
        raise DataError(f"{source}: no travel samples after the release at t = {t_r:g} s (the recovery)")
    pushing = (t > 0) & (t <= t_r)
    sign = float(np.sign(np.median(travel[pushing]))) if np.any(pushing) else 1.0
    con = scenario.constraint(scenario.force_on) if scenario.force_on is not None else None
    if con is None or con.trajectory is None:
        raise DataError(
            f"{source}: a recovery travel needs a scenario pushed by a moving plate (a prescribed constraint)"
        )
    d = scenario.mesh.dim
    p = np.asarray(con.push[:d], float) if con.push is not None else np.eye(d)[-1] * -1.0
    return Recovery(
        times=t[after],
        travel=(sign or 1.0) * travel[after],
        nodes=np.asarray(con.nodes),
        direction=p / np.linalg.norm(p),
    )


class Experiment(eqx.Module):
    """A compression experiment: the scenario it was run in, and its data.

    Attributes:
        scenario: mesh, constraints, protocol (the file's sections without [material]).
        t, force: force record (s, N; compression positive).
        markers: marker frames, or None.
        marker_elements, marker_weights: containing element and barycentric weights of
            each marker's initial position, (M,) and (M, d+1).
        note: free text from the file ([data] note), e.g. "synthetic: ...".
        source: where the force data came from (named in errors about them).
        displacement: the instrument's travel at the force samples (m), where the
            record has it (a force-displacement pair), else None.
        recovery: the travel after the release as shape data of the contact face
            (:class:`Recovery`; ``[data] recovery_travel = true``), else None.
    """

    scenario: Scenario
    t: np.ndarray
    force: np.ndarray
    markers: Markers | None
    marker_elements: np.ndarray | None
    marker_weights: np.ndarray | None
    note: str = ""
    source: str = "the force data"
    displacement: np.ndarray | None = None
    recovery: Recovery | None = None

    @property
    def has_shape_data(self) -> bool:
        """Marker frames or a recovery travel: data that see the recovered shape."""
        return self.markers is not None or self.recovery is not None

    def require_force(self, route: str, n_params: int) -> None:
        """A :class:`DataError` saying what is missing when the force record cannot
        determine ``n_params`` parameters by ``route`` (``"analytic"``: the push and the
        hold; ``"fe"``: the whole record), or when its sign is not compression positive."""
        t, f = np.asarray(self.t), np.asarray(self.force)
        t_r = self.release_time
        p = self.protocol
        t_p = float(p.push_time) if p is not None and p.push_time is not None else t_r
        use = t < t_r if route == "analytic" else np.ones(len(t), bool)
        span = f"before the release at t = {t_r:g} s" if route == "analytic" and np.isfinite(t_r) else "in all"
        n = int(np.sum(use))
        if n <= n_params:
            raise DataError(
                f"{self.source}: {n} force sample(s) {span}, but the {route} route fits {n_params} parameters "
                f"from them: record more samples (at least {n_params + 1}, spread over the push and the hold)"
            )
        if route == "analytic":
            n_push = int(np.sum((t > 0) & (t <= t_p)))
            n_hold = int(np.sum((t > t_p) & (t < t_r)))
            if n_push < 2 or (t_r > t_p and n_hold < 2):
                raise DataError(
                    f"{self.source}: the analytic route needs force samples during the push (0, {t_p:g}] s and the "
                    f"hold ({t_p:g}, {t_r:g}) s; have {n_push} and {n_hold}"
                )
        pushing = f[(t > 0) & (t < t_r)] if np.isfinite(t_r) else f[t > 0]
        if len(pushing) and np.median(pushing) < 0:
            raise DataError(
                f"{self.source}: the force is negative while the plate pushes (median {np.median(pushing):.3g} N): "
                "rheojax takes compression as positive; if the data are tension-positive, say so with "
                '[data] force_positive = "tension"'
            )

    @property
    def protocol(self) -> Protocol | None:
        return self.scenario.protocol

    @property
    def release_time(self) -> float:
        """When the plate lets go (s; inf: never)."""
        p = self.scenario.protocol
        return float(p.release_time) if p is not None else float("inf")

    def require_markers(self) -> Markers:
        """The marker frames, or a :class:`DataError` saying that they are needed."""
        if self.markers is None or self.marker_elements is None or self.marker_weights is None:
            raise DataError("this needs marker frames (a markers file in the experiment's [data])")
        return self.markers

    def interpolate(self, u: Float[ArrayLike, "... n d"]) -> Float[Array, "... M d"]:
        """Displacement field(s) (..., n_nodes, d) at the markers -> (..., M, d)."""
        if self.marker_elements is None or self.marker_weights is None:
            raise DataError("this experiment has no markers")
        return marker_values(self.scenario.mesh, self.marker_elements, self.marker_weights, u)


def marker_values(
    mesh: Mesh, elements: np.ndarray, weights: np.ndarray, u: Float[ArrayLike, "... n d"]
) -> Float[Array, "... M d"]:
    """A nodal field (..., n_nodes, d) at points given by their containing ``elements``
    (M,) and barycentric ``weights`` (M, d+1) (see :func:`locate`): (..., M, d)."""
    nodes = mesh.elements[np.asarray(elements)]  # (M, k)
    return jnp.einsum("...mkd,mk->...md", jnp.asarray(u)[..., nodes, :], jnp.asarray(weights))


def right_limit_index(
    ts: Float[ArrayLike, " T"] | Sequence[float], times: Float[ArrayLike, " K"]
) -> Int[np.ndarray, " K"]:
    """Index into sorted save times ``ts`` of each of ``times``; a time saved twice (a
    release: left and right limit) gives its right limit."""
    return np.searchsorted(np.asarray(ts), times, side="right") - 1


def locate(
    mesh: Mesh, points: Float[np.ndarray, "p d"], *, what: str = "point"
) -> tuple[Int[np.ndarray, " p"], Float[np.ndarray, "p k"]]:
    """Containing element and barycentric weights of each point; error if outside."""
    X = mesh.nodes[mesh.elements]  # (m, k, d)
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


def write_force_csv(
    path: str | Path,
    ts: Float[ArrayLike, " T"] | Sequence[float],
    force: Float[ArrayLike, " T"],
    unit: str = "N",
) -> None:
    """``t,force`` (s, N -- or ``unit``; compression positive), after a ``#`` line that
    states the units (readers of these files skip it). One row per time, so that the
    time is a unique index (e.g. for pandas): at a time saved twice (a release: the left
    and the right limit) the row holds the value after the jump, and the ``#`` line
    gives the value before it."""
    write_table_csv(path, ts, {"force": force}, f"force: {unit} (compression positive)", unit)


def write_table_csv(
    path: str | Path,
    ts: Float[ArrayLike, " T"] | Sequence[float],
    columns: dict[str, Float[ArrayLike, " T"]],
    units: str,
    unit: str = "N",
) -> None:
    """``t`` and the named columns, after a ``#`` line ``t: s, <units>``; one row per
    time (see :func:`write_force_csv`), the values before each jump in that line."""
    ts = np.asarray(ts, float)
    cols = {k: np.asarray(v, float).reshape(len(ts)) for k, v in columns.items()}
    left = np.flatnonzero(np.diff(ts) == 0)  # the left limits of the jumps
    note = "".join(
        f"; at t = {float(ts[k])!r} s a jump (the row: after it; before it: "
        + ", ".join(f"{name} {float(v[k])!r} {unit}" for name, v in cols.items())
        + ")"
        for k in left
    )
    keep = np.ones(len(ts), bool)
    keep[left] = False
    with open(path, "w", newline="") as fh:
        fh.write(f"# t: s, {units}{note}\n")
        w = csv.writer(fh)
        w.writerow(["t", *cols])
        for i in np.flatnonzero(keep):
            w.writerow([repr(float(ts[i]))] + [repr(float(v[i])) for v in cols.values()])


def write_experiment(
    directory: str | Path,
    scenario_toml: str,
    t: Float[ArrayLike, " n"],
    force: Float[ArrayLike, " n"],
    markers: Markers | None = None,
    note: str = "",
) -> Path:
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
        data.append(f"note = {json.dumps(note)}")
    (directory / "experiment.toml").write_text(scenario_toml.rstrip() + "\n\n" + "\n".join(data) + "\n")
    return directory / "experiment.toml"
