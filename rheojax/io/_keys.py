"""Every section and key a scenario or experiment file may hold, with its meaning (SI
units throughout): the one declaration the reader (:mod:`rheojax.io._schema`) checks
against and the reference page of the documentation is rendered from
(:func:`toml_reference`; a test keeps the page and the reader in step)."""

from __future__ import annotations

import re

__all__ = ["KEYS", "PATTERNS", "declared_key", "toml_reference"]


# section -> key -> meaning. "fixed" and "instrument" are arrays of tables
# ([[fixed]], [[instrument]]); "data" belongs to experiment files only.
KEYS: dict[str, dict[str, str]] = {
    "mesh": {
        "shape": 'the body: "rectangle" | "disk" | "semicircle" | "polygon" | "file" (2D); '
        '"box" | "cylinder" | "hemisphere" (3D, z up)',
        "width": "rectangle, box: size along x (m)",
        "height": "rectangle: size along y; box, cylinder: size along z (m)",
        "depth": "box: size along y (m)",
        "nx": "rectangle, box: cells along x",
        "ny": "rectangle, box: cells along y",
        "nz": "box, cylinder: cells along z (cylinder default 4)",
        "diagonal": 'rectangle: how each cell is split, "right" (default) | "left" | "alternate" | "crossed"',
        "radius": "disk, semicircle, cylinder, hemisphere: radius (m)",
        "n_rings": "disk, semicircle (default 8), cylinder (default 4): rings of cells",
        "center": "disk, semicircle: centre [x, y] (m; default [0, 0])",
        "vertices": "polygon: outline [[x, y], ...] (m)",
        "h": "polygon: element size (m); hemisphere: element size (m; needs gmsh)",
        "path": "file: a mesh file that meshio reads (.msh, .vtu, .xdmf), relative to the scenario file",
        "orient": "file: reorient inverted elements instead of refusing them (default false)",
    },
    "material": {
        "preset": '"clay" | "sweets" (Table I of the paper); the other keys set or override values',
        "poisson": "Poisson's ratio",
        "E<i>": "spring modulus of branch i = 1, 2, ... (Pa)",
        "c<i>": "base viscosity of branch i (Pa s); with two branches c3 is read as the parallel dashpot",
        "alpha<i>": "dual-moduli offset of branch i (Pa s): viscosity c_i + kappa alpha_i",
        "c_parallel": "the parallel dashpot (Pa s; the paper's c3)",
    },
    "body": {
        "density": "density (kg/m^3; default 1000)",
        "thickness": "2D: out-of-plane thickness (m; required for a 2D mesh, ignored in 3D)",
        "gravity": "gravitational acceleration along -y (2D) or -z (3D) (m/s^2; default 0)",
        "plane": '2D hypothesis: "strain" (default) | "stress"',
        "kinematics": '"small" (default: the paper\'s linearised model) | "finite" (neo-Hookean finite strain)',
        "volumetric": '"auto" (default: "nodal" where Poisson >= 0.45) | "element" (plain P1) | "nodal" '
        "(averaged nodal volume, locking-free for nearly incompressible materials)",
    },
    "protocol": {
        "kind": '"push-hold-release" (default) | "piecewise-linear" (a plate) | "instruments" '
        "(with [[fixed]] and [[instrument]] tables)",
        "speed": "push-hold-release: plate speed (m/s, downwards)",
        "push_time": "push-hold-release: duration of the push (s)",
        "hold_time": "push-hold-release: duration of the hold (s; default 0)",
        "end_time": "end of the simulation (s; push-hold-release default: the release)",
        "times": "piecewise-linear: knot times of the plate trajectory (s)",
        "displacements": "piecewise-linear: plate displacement at each knot (m, negative = down)",
        "release_time": "piecewise-linear: when the plate lets go (s; default never)",
        "plate": 'plate protocols: "stick" (held sideways, default) | "slip" (frictionless)',
        "top": 'plate protocols: node set pushed by the plate (default "top")',
        "bottom": 'plate protocols: node set fixed to the ground (default "bottom")',
    },
    "fixed": {
        "node_set": "a node set of the mesh (e.g. bottom, top, left, right)",
        "components": 'directions held, e.g. ["x", "y"] (default: all)',
        "name": "label of its reaction (default: the node set's name)",
    },
    "instrument": {
        "name": "label of its force",
        "shape": '2D: "square" | "rectangle" | "polygon" | "halfplane"; 3D: "box" | "halfspace"',
        "friction": '"frictionless" (default; slanted faces: small strain only) | "stick" | a number μ >= 0: '
        "Coulomb friction with that coefficient (small strain)",
        "center": "square, rectangle, box: centre (m)",
        "side": "square: side length (m)",
        "width": "rectangle: size along x (m)",
        "height": "rectangle: size along y (m)",
        "size": "box: edge lengths [x, y, z] (m)",
        "vertices": "polygon: convex outline [[x, y], ...] (m, either orientation)",
        "point": "halfplane, halfspace: a point on the surface (m)",
        "normal": "halfplane, halfspace: outward normal (out of the instrument)",
        "times": "knot times of the instrument's translation (s; none: it stays fixed)",
        "<axis>": "x, y (, z): the translation at each knot (m; default 0)",
    },
    "switch": {
        "criterion": 'when kappa switches from +1 to -1: "time" (default with a release) | "contact-loss" (the '
        'body has let go of the instrument) | "separation-onset" (the body starts to let go) | "none"',
        "time": "time criterion: the switch time (s; default: the release)",
        "instrument": "contact criteria: the instrument (or prescribed plate) whose separation switches",
        "after": "contact criteria: separations before this time do not switch (s; default 0)",
    },
    "solver": {
        "mode": '"quasi-static" (default) | "dynamic"',
        "rtol": "relative tolerance of the adaptive steps (default 1e-6)",
        "atol": "absolute tolerance, in units of the state's scale (default: rtol)",
        "psi": "CSM frequency psi of the constraint stabilisation (1/s; default 2000)",
        "mass": 'dynamic mode: "lumped" (default) | "consistent"',
        "damping": "dynamic mode: stiffness-proportional damping beta_K (s; default 1e-4; 0: none)",
        "max_steps": "step limit of each segment (default 16384)",
        "linear": '"auto" (default) | "banded" | "sparse" | "iterative": the linear-solver backend (sparse: '
        "PARDISO, the sparse extra; iterative: conjugate gradients with algebraic multigrid, the iterative extra)",
        "max_events": "bound on contact events (segments) per simulation (default: from the number of contact "
        "pairs; instruments only)",
    },
    "output": {
        "n_save": "number of evenly spaced save times (default 201)",
        "times": "explicit save times (s), instead of n_save",
        "snapshots": "times of the deformed-mesh snapshots (s; default: start, end of push, release, end)",
        "animation": "file name of a GIF animation to write (2D)",
    },
    "data": {
        "force": "force CSV, relative to the experiment file (columns t, force; compression positive)",
        "markers": "marker CSV (columns t, id, x, y[, z]; the first frame at t = 0)",
        "force_columns": 'names of the time and force columns (default ["t", "force"])',
        "marker_columns": 'names of the time, id and coordinate columns (default ["t", "id", "x", "y"])',
        "time_unit": '"s" (default) | "ms" | "min"',
        "force_unit": '"N" (default) | "mN" | "kN" | "g" | "gf" | "kgf" | "lbf" (g, kgf, lbf: forces, with standard '
        "gravity 9.80665 m/s^2)",
        "length_unit": '"m" (default) | "mm" | "um" (markers and the displacement column)',
        "skip_rows": "lines before the force file's column header (an instrument's preamble; default 0)",
        "displacement_column": "name of the force file's instrument-travel column (a force-displacement record): "
        "checked against the protocol's plate travel",
        "displacement_unit": '"m" | "mm" | "um" of the displacement column (default: length_unit)',
        "recovery_travel": "true: after the release the displacement column is the travel of a probe that followed "
        "the recovering contact face under ~zero force (a creep-recovery record): shape data of the face for "
        "the fits (default false: the travel follows the protocol's plate throughout)",
        "note": 'free text, e.g. "synthetic: ..."',
        "force_positive": '"compression" (default) | "tension": the sign convention of the force column',
    },
}
PATTERNS = {"material": re.compile(r"(E|c|alpha)[1-9][0-9]*"), "instrument": re.compile(r"[xyz]")}


def declared_key(kind: str, key: str) -> bool:
    pat = PATTERNS.get(kind)
    return key in KEYS[kind] or (pat is not None and pat.fullmatch(key) is not None)


def toml_reference() -> str:
    """The scenario and experiment file reference (Markdown), from :data:`KEYS`."""
    titles = {
        "fixed": "[[fixed]] (protocol kind instruments)",
        "instrument": "[[instrument]] (protocol kind instruments)",
        "data": "[data] (experiment files only)",
    }
    out = [
        "# Scenario and experiment files",
        "",
        "Scenario files are TOML, in SI units. An experiment file is a scenario file without",
        "`[material]` (that is what is estimated) and with a `[data]` section. Every key is",
        "checked: an unknown key, a wrong type or a value out of range is reported with the",
        "file, the section and the key. This page is generated from the reader's own table of",
        "keys (`rheojax.io._keys.KEYS`), and a test keeps the two equal.",
        "",
    ]
    for kind, keys in KEYS.items():
        out += [f"## {titles.get(kind, f'[{kind}]')}", "", "| key | meaning |", "|---|---|"]
        out += [f"| `{k}` | {v} |" for k, v in keys.items()]
        out.append("")
    return "\n".join(out)
