r"""The parallel rheological model: N Maxwell branches with dual-moduli dashpots and a
parallel dashpot c3.

Branch i is a spring E_i in series with a dashpot of viscosity

.. math:: η_i(κ) = c_i + κ α_i, \qquad κ = +1 \text{ before the switch}, -1 \text{ after},

so the branch carries the *force set* (c_i + α_i) until the switching criterion fires
and the *deformation set* (c_i - α_i) afterwards (Wang & Hirai, Eq. 8-10). All
branches act through the same unit-modulus stiffness M_γ = γλ Jλ + γμ Jμ, with Lamé
factors per unit modulus

.. math:: γλ = \frac{ν}{(1+ν)(1-2ν)} \;(\text{plane strain, 3D}), \quad
          γλ = \frac{ν}{1-ν^2} \;(\text{plane stress}), \qquad γμ = \frac{1}{2(1+ν)}.

Parameters are validated at construction (when concrete): E_i > 0, c_i > 0,
c_i - |α_i| > 0 (both sets positive), c3 >= 0, ν in (-1, 0.5).
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..fe._plane import AbstractPlane, plane_from_name

__all__ = ["Material", "Heterogeneous", "MaterialError", "lame_factors", "presets", "PARAM_NAMES"]

PARAM_NAMES = ("poisson", "E1", "E2", "c1", "c2", "c_parallel", "alpha1", "alpha2")


class MaterialError(ValueError):
    """Invalid material parameters."""


def lame_factors(poisson: Float[ArrayLike, "*batch"], plane: AbstractPlane | str = "strain") -> tuple[Any, Any]:
    """(γλ, γμ): Lamé factors per unit Young's modulus (:mod:`rheojax.fe._plane`)."""
    return plane_from_name(plane).lame_factors(poisson)


def _concrete(x) -> np.ndarray | None:
    if isinstance(x, jax.core.Tracer):  # pyright: ignore[reportAttributeAccessIssue]
        return None
    try:
        return np.asarray(x)
    except Exception:  # noqa: BLE001 - abstract values of any kind
        return None


def _check_shapes(poisson, E, c, alpha, c3) -> None:
    """Shapes of the parameters (before any field is set, so the error is this one)."""
    if E.ndim == 0:
        raise MaterialError(
            f"E must hold one modulus per Maxwell branch, shape (N,), got the scalar {E}; "
            "for one branch write E=[...], c=[...]"
        )
    if E.shape[-1] == 0:
        raise MaterialError("a material needs at least one Maxwell branch (E, c of length >= 1), got none")
    if E.shape != c.shape or E.shape != alpha.shape:
        raise MaterialError(
            f"E, c and alpha need the same number of branches, got shapes {E.shape}, {c.shape}, {alpha.shape}"
        )
    batch = E.shape[:-1]
    want = f"shape {batch} or a scalar" if batch else "a scalar"
    for name in ("poisson", "c3"):
        shape = {"poisson": poisson, "c3": c3}[name].shape
        if shape not in (batch, ()):
            raise MaterialError(
                f"{name} has shape {shape}, but E has shape {E.shape}: {E.shape[-1]} branch(es) "
                f"and batch shape {batch}; {name} is one value per parameter set ({want})"
            )


class Material(eqx.Module):
    """Parallel model: Maxwell branches (E_i, c_i ± α_i) plus a dashpot c3.

    Attributes:
        poisson: Poisson's ratio γ (ν).
        E: branch spring moduli, shape (N,), Pa.
        c: branch base viscosities, shape (N,), Pa·s.
        alpha: dual-moduli offsets, shape (N,), Pa·s (0: no switching effect).
        c3: parallel dashpot, Pa·s (>= 0).

    Batched materials (leading batch axes on every field) work with ``jax.vmap``.
    """

    poisson: Float[Array, "*batch"]
    E: Float[Array, "*batch N"]
    c: Float[Array, "*batch N"]
    alpha: Float[Array, "*batch N"]
    c3: Float[Array, "*batch"]

    def __init__(
        self,
        poisson: ArrayLike,
        E: ArrayLike | Sequence[float],
        c: ArrayLike | Sequence[float],
        alpha: ArrayLike | Sequence[float] | None = None,
        c3: ArrayLike = 0.0,
    ):
        E = jnp.asarray(E, dtype=float)
        c = jnp.asarray(c, dtype=float)
        alpha = jnp.zeros_like(c) if alpha is None else jnp.asarray(alpha, dtype=float)
        poisson, c3 = jnp.asarray(poisson, dtype=float), jnp.asarray(c3, dtype=float)
        _check_shapes(poisson, E, c, alpha, c3)
        self.poisson = poisson
        self.E, self.c, self.alpha = E, c, alpha
        self.c3 = c3

    def __check_init__(self):
        maybe = {k: _concrete(getattr(self, k)) for k in ("poisson", "E", "c", "alpha", "c3")}
        vals = {k: v for k, v in maybe.items() if v is not None}
        if len(vals) < len(maybe):
            return  # traced: checked by the caller's transformations, not here
        nu, E, c, a, c3 = (vals[k] for k in ("poisson", "E", "c", "alpha", "c3"))
        for name, v in vals.items():
            if not np.all(np.isfinite(v)):
                raise MaterialError(f"{name} must be finite, got {v}")
        if np.any(nu <= -1.0) or np.any(nu >= 0.5):
            raise MaterialError(f"Poisson's ratio must lie in (-1, 0.5), got {nu}")
        for i in range(E.shape[-1]):
            if np.any(E[..., i] <= 0):
                raise MaterialError(f"E{i + 1} must be > 0 Pa, got {E[..., i]}")
            if np.any(c[..., i] <= 0):
                raise MaterialError(f"c{i + 1} must be > 0 Pa·s, got {c[..., i]}")
            if np.any(c[..., i] - np.abs(a[..., i]) <= 0):
                raise MaterialError(
                    f"c{i + 1} - |alpha{i + 1}| must be > 0 (both dashpot sets positive), "
                    f"got c{i + 1}={c[..., i]}, alpha{i + 1}={a[..., i]}"
                )
        if np.any(c3 < 0):
            raise MaterialError(f"c3 must be >= 0 Pa·s, got {c3}")

    # -- derived quantities ---------------------------------------------------------
    @property
    def n_branches(self) -> int:
        return int(self.E.shape[-1])

    def viscosity(self, kappa: Float[ArrayLike, ""]) -> Float[Array, "*batch N"]:
        """Branch viscosities η_i = c_i + κ α_i."""
        return self.c + kappa * self.alpha

    def rates(self, kappa: Float[ArrayLike, ""]) -> Float[Array, "*batch N"]:
        """Branch relaxation rates E_i / η_i (1/s)."""
        return self.E / self.viscosity(kappa)

    @property
    def force_set(self) -> Float[Array, "*batch N"]:
        return self.c + self.alpha

    @property
    def deformation_set(self) -> Float[Array, "*batch N"]:
        return self.c - self.alpha

    def lame(self, plane: AbstractPlane | str = "strain") -> tuple[Any, Any]:
        return lame_factors(self.poisson, plane)

    # -- display ----------------------------------------------------------------------
    def _rows(self) -> list[tuple[str, str, str]] | None:
        """(name, value, unit) of every flat key, or None where the fields are traced
        or batched."""
        if any(_concrete(getattr(self, k)) is None for k in ("poisson", "E", "c", "alpha", "c3")):
            return None
        if np.ndim(self.poisson) != 0:
            return None
        units = {"poisson": "1", "E": "Pa", "c": "Pa·s", "a": "Pa·s"}
        out = []
        for k, v in self.to_dict().items():
            unit = units.get(k.rstrip("0123456789")[:1] if k != "poisson" else k, "Pa·s")
            out.append((k, f"{v:.6g}", unit))
        return out

    def __repr__(self) -> str:
        rows = self._rows()
        if rows is None:
            return eqx.tree_pformat(self)
        return "Material(" + ", ".join(f"{k}={v}" for k, v, _ in rows) + ")"

    def _repr_html_(self) -> str:
        rows = self._rows()
        if rows is None:
            return f"<pre>{eqx.tree_pformat(self)}</pre>"
        body = "".join(f"<tr><td>{k}</td><td>{v}</td><td>{u}</td></tr>" for k, v, u in rows)
        return f"<table><tr><th>parameter</th><th>value</th><th>unit</th></tr>{body}</table>"

    # -- conversions ----------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict) -> Material:
        """From flat keys: ``poisson``, ``E1..EN``, ``c1..cN``, ``alpha1..alphaN`` and the
        parallel dashpot ``c_parallel`` (the paper's ``c3`` is read as it when N <= 2;
        with N >= 3, ``c3`` is the third branch's viscosity)."""
        d = dict(d)
        if "poisson" not in d:
            raise MaterialError("material needs 'poisson'")
        n = 0
        while f"E{n + 1}" in d:
            n += 1
        if n == 0:
            raise MaterialError("material needs at least one branch: E1, c1")
        par = "c3" if n <= 2 else "c_parallel"
        allowed = {"poisson", "c_parallel", par}
        allowed |= {f"E{i}" for i in range(1, n + 1)} | {f"c{i}" for i in range(1, n + 1)}
        allowed |= {f"alpha{i}" for i in range(1, n + 1)}
        for k in d:
            if k not in allowed:
                raise MaterialError(
                    f"unknown material key {k!r} (expected poisson, E1..E{n}, c1..c{n}, alpha1..alpha{n}, {par})"
                )
        if n <= 2 and "c3" in d and "c_parallel" in d:
            raise MaterialError("give the parallel dashpot once: c3 or c_parallel")
        try:
            E = [float(d[f"E{i}"]) for i in range(1, n + 1)]
            c = [float(d[f"c{i}"]) for i in range(1, n + 1)]
        except KeyError as e:
            raise MaterialError(f"material is missing {e.args[0]!r}") from None
        a = [float(d.get(f"alpha{i}", 0.0)) for i in range(1, n + 1)]
        c3 = float(d.get(par, d.get("c_parallel", 0.0)))
        return cls(float(d["poisson"]), E, c, a, c3)

    def to_dict(self) -> dict[str, float]:
        """Flat keys (see :meth:`from_dict`; the parallel dashpot is always
        ``c_parallel``), SI units."""
        n = self.n_branches
        out = {"poisson": float(self.poisson)}
        for i in range(n):
            out[f"E{i + 1}"] = float(self.E[i])
        for i in range(n):
            out[f"c{i + 1}"] = float(self.c[i])
        out["c_parallel"] = float(self.c3)
        for i in range(n):
            out[f"alpha{i + 1}"] = float(self.alpha[i])
        return out

    @classmethod
    def from_file(cls, path: str | Path) -> Material:
        """A material from a file: ``.toml`` with a ``[material]`` table as in a scenario
        file (``preset`` and flat keys; or the flat keys at the top level), or ``.json``
        with the flat keys (:meth:`from_dict`) — also the ``material.json`` and
        ``params.json`` a fit writes, whose other entries are skipped."""
        p = Path(path)
        if not p.is_file():
            raise MaterialError(f"material file {p} does not exist or is not a file")
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise MaterialError(f"material file {p} cannot be read as text: {e}") from None
        try:
            if p.suffix.lower() == ".toml":
                doc = tomllib.loads(text)
            elif p.suffix.lower() == ".json":
                doc = json.loads(text)
            else:
                raise MaterialError(f"material file {p}: expected a .toml or .json file")
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
            raise MaterialError(f"material file {p}: not valid {p.suffix[1:].upper()} ({e})") from None
        if not isinstance(doc, dict):
            raise MaterialError(f"material file {p}: expected a table of parameters")
        d = doc.get("material", doc)
        if not isinstance(d, dict):
            raise MaterialError(f"material file {p}: 'material' is not a table of parameters")
        if d is doc and ("parameters" in doc or "standard_errors" in doc):  # a fit's params.json
            d = {k: v for k, v in doc.items() if _is_material_key(k)}
        d = dict(d)
        try:
            name = d.pop("preset", None)
            return cls.preset(name, **d) if name is not None else cls.from_dict(d)
        except (TypeError, ValueError) as e:
            raise MaterialError(f"material file {p}: {e}") from None

    @classmethod
    def preset(cls, name: str, **overrides) -> Material:
        """A Table I material (``"clay"``, ``"sweets"``), optionally with overrides."""
        table = presets()
        if name not in table:
            raise MaterialError(f"unknown material preset {name!r}; available: {sorted(table)}")
        return cls.from_dict(_merge(table[name], overrides))

    def replace(self, **kw) -> Material:
        """A copy with some flat keys changed (``E1=...``, ``alpha2=...``)."""
        return Material.from_dict(_merge(self.to_dict(), kw))


class Heterogeneous(eqx.Module):
    """A body made of several materials: one :class:`Material` per element group (a
    two-layer sample, a stiff inclusion). Every group has the same number of branches;
    element e obeys ``materials[groups[e]]``.

    Attributes:
        materials: the groups' parameters, stacked along a leading axis (G,).
        groups: the group of each element of the mesh (static; e.g. from
            :func:`rheojax.mesh.element_groups`).

    Runs with finite kinematics (``Body(kinematics="finite")``), whose branch states
    live per element; at small strain the branch states are nodal and assume one
    relaxation rate per branch for the whole body. A sweep stacks Heterogeneous
    materials with the same groups (:func:`rheojax.sweep.stack`), and ``jax.grad``
    differentiates with respect to every group's parameters.
    """

    materials: Material
    groups: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, materials: Material | Sequence[Material], groups: ArrayLike | Sequence[int]):
        if not isinstance(materials, Material):
            items = list(materials)
            if not items or not all(isinstance(m, Material) for m in items):
                raise MaterialError("Heterogeneous takes a sequence of Materials (one per group)")
            nb = {m.n_branches for m in items}
            if len(nb) != 1:
                raise MaterialError(f"every group needs the same number of branches, got {sorted(nb)}")
            if any(m.E.ndim != 1 for m in items):
                raise MaterialError("each group's Material is one parameter set (no batch axes)")
            materials = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)
        assert isinstance(materials, Material)
        g = np.asarray(groups)
        if g.ndim != 1 or g.size == 0 or not np.issubdtype(g.dtype, np.integer):
            raise MaterialError(f"groups must be a 1-D array of integer group indices, one per element, got {g!r:.80}")
        n_groups = int(materials.E.shape[-2]) if materials.E.ndim >= 2 else 0
        if n_groups == 0:
            raise MaterialError("Heterogeneous needs stacked materials, one per group (leading axis)")
        if g.min() < 0 or g.max() >= n_groups:
            raise MaterialError(
                f"group indices must lie in 0..{n_groups - 1} ({n_groups} materials), got {g.min()}..{g.max()}"
            )
        self.materials = materials
        self.groups = tuple(int(k) for k in g)

    @property
    def n_groups(self) -> int:
        return int(self.materials.E.shape[-2])

    @property
    def n_elements(self) -> int:
        return len(self.groups)

    @property
    def n_branches(self) -> int:
        return self.materials.n_branches

    def group(self, k: int) -> Material:
        """The material of group ``k``."""
        return jax.tree_util.tree_map(lambda x: x[k], self.materials)

    def to_dict(self) -> dict[str, Any]:
        """``{"groups": [flat keys of each group's material (Material.to_dict)], "element_groups": [...]}``."""
        return {
            "groups": [self.group(k).to_dict() for k in range(self.n_groups)],
            "element_groups": list(self.groups),
        }

    def per_element(self) -> Material:
        """The parameters of every element: a Material with batch shape (m,)."""
        idx = np.asarray(self.groups)
        return jax.tree_util.tree_map(lambda x: x[idx], self.materials)


def _is_material_key(k: str) -> bool:
    return k in ("poisson", "c_parallel") or re.fullmatch(r"(E|c|alpha)\d+", k) is not None


def _merge(base: dict, overrides: dict) -> dict:
    """``base`` updated by ``overrides``, where either may name the parallel dashpot of a
    two-branch material by the paper's ``c3`` or by ``c_parallel``."""
    n = sum(1 for k in {**base, **overrides} if k.startswith("E") and k[1:].isdigit())
    out = dict(base)
    if n <= 2 and ("c3" in overrides or "c_parallel" in overrides):
        out.pop("c3", None)
        out.pop("c_parallel", None)
    out.update(overrides)
    return out


def presets() -> dict[str, dict[str, float]]:
    """Table I of the paper (SI units; c3 is not given there and is 0)."""
    text = resources.files("rheojax").joinpath("data/table1.json").read_text()
    return json.loads(text)["materials"]
