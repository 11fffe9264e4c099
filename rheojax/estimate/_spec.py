r"""Which fitted parameters move, where they start, and within what bounds: the lmfit-like
specification of :func:`rheojax.estimate.fit_fe` (``params={"poisson": {"value": 0.49,
"vary": False}, "E1": {"min": 1e3}}``).

The optimisers move an unconstrained vector φ of the *free* parameters only. Each free
parameter's internal coordinate θ (logistic for Poisson's ratio, the logarithm for the
rest: :mod:`rheojax.estimate._parameters`) is a smooth monotone map of its φ: the
identity without bounds; ``lo + softplus(φ)`` (``hi - softplus(-φ)``) with a lower (upper)
bound, linear away from it, so a bound that is not active does not bend the
Gauss-Newton geometry; ``lo + (hi - lo)·sigmoid(φ)`` with both. Fixed parameters keep
their θ. A bound therefore holds exactly at every trial point of either optimiser.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._coords import POISSON_RANGE, logit_from_poisson, poisson_from_logit

__all__ = [
    "Param",
    "ParameterSpec",
    "parse_params",
    "parse_assignment",
    "parse_bound",
    "fixed_poisson",
    "initial_value",
]


class Param(eqx.Module):
    """The specification of one fitted parameter (physical units: Pa, Pa·s, 1).

    Attributes:
        value: the initial value (None: the start's); a fixed parameter keeps it.
        vary: False holds the parameter at ``value``.
        min, max: bounds (None: unbounded on that side).
    """

    value: float | None = None
    vary: bool = True
    min: float | None = None
    max: float | None = None

    def __check_init__(self):
        for k in ("value", "min", "max"):
            v = getattr(self, k)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{k} must be finite, got {v}")
        if self.min is not None and self.max is not None and not self.min < self.max:
            raise ValueError(f"min must be < max, got min={self.min}, max={self.max}")
        if self.value is not None and (
            (self.min is not None and self.value < self.min) or (self.max is not None and self.value > self.max)
        ):
            raise ValueError(f"the initial value {self.value} lies outside its bounds [{self.min}, {self.max}]")


_KEYS = {"value", "vary", "min", "max"}


def parse_params(params: Mapping[str, Any] | None, names: Sequence[str]) -> dict[str, Param]:
    """The specification of every name in ``names`` from a mapping of name to
    :class:`Param`, to a dict with keys value / vary / min / max, or to a number (an
    initial value). For a heterogeneous body, a plain name (``"E1"``) applies to every
    group's copy (``"E1[0]"``, ``"E1[1]"``, ...) and a group's own name overrides it."""
    params = dict(params or {})
    base = {re.sub(r"\[\d+\]$", "", n) for n in names}
    for k in params:
        if k not in names and k not in base:
            raise ValueError(f"unknown parameter {k!r} in params; the fitted parameters are {', '.join(names)}")
    out = {}
    for n in names:
        spec = params.get(n, params.get(re.sub(r"\[\d+\]$", "", n)))
        out[n] = _param(n, spec)
    return out


def _param(name: str, spec: Any) -> Param:
    if spec is None:
        return Param()
    if isinstance(spec, Param):
        return spec
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        return Param(value=float(spec))
    if isinstance(spec, Mapping):
        bad = set(spec) - _KEYS
        if bad:
            raise ValueError(f"params[{name!r}]: unknown key(s) {sorted(bad)}; expected value, vary, min, max")
        try:
            return Param(
                value=None if spec.get("value") is None else float(spec["value"]),
                vary=bool(spec.get("vary", True)),
                min=None if spec.get("min") is None else float(spec["min"]),
                max=None if spec.get("max") is None else float(spec["max"]),
            )
        except ValueError as e:
            raise ValueError(f"params[{name!r}]: {e}") from None
    raise TypeError(f"params[{name!r}] must be a number, a dict or a Param, got {type(spec).__name__}")


def _to_internal(name: str, x: float) -> float:
    """The internal coordinate θ of a physical value (logit for Poisson's ratio, log
    for the moduli and viscosities)."""
    if name.startswith("poisson"):
        if not POISSON_RANGE[0] < x < POISSON_RANGE[1]:
            raise ValueError(f"{name} = {x}: Poisson's ratio is fitted within {POISSON_RANGE}")
        return float(logit_from_poisson(x))
    if not x > 0:
        raise ValueError(f"{name} = {x}: must be > 0")
    return math.log(x)


def _to_physical(name: str, t: float) -> float:
    return float(poisson_from_logit(t)) if name.startswith("poisson") else math.exp(t)


class ParameterSpec(eqx.Module):
    """The map between the free parameters' unconstrained vector φ and the full
    internal vector θ (see the module's docstring).

    Attributes:
        names: every fitted parameter's name, in θ's order.
        free: indices in θ of the free parameters.
        theta_fixed: θ with every parameter at its initial value.
        lo, hi: every parameter's bounds in θ's coordinate (-inf / inf: none).
        specs: every parameter's :class:`Param`.
        held: free parameters held at a bound (:meth:`hold`).
        undetermined: free parameters held where the data stopped depending on them
            (:meth:`hold_undetermined`).
    """

    names: tuple[str, ...] = eqx.field(static=True)
    free: tuple[int, ...] = eqx.field(static=True)
    theta_fixed: Float[Array, " p"]
    lo: tuple[float, ...] = eqx.field(static=True)
    hi: tuple[float, ...] = eqx.field(static=True)
    specs: tuple[Param, ...] = eqx.field(static=True)
    held: tuple[str, ...] = eqx.field(static=True, default=())
    undetermined: tuple[str, ...] = eqx.field(static=True, default=())

    @classmethod
    def build(cls, names: Sequence[str], theta0: Float[Array, " p"], params: Mapping[str, Any] | None) -> ParameterSpec:
        """From the start θ0 (in ``names``' order) and the user's ``params``. Initial
        values outside their bounds are an error (:class:`Param`); a start taken from ``theta0`` outside
        them is moved inside (1 % of a two-sided range, or a factor e^0.01 from a
        one-sided bound)."""
        names = tuple(names)
        specs = parse_params(params, names)
        theta = np.array(np.asarray(theta0, float))
        lo = np.full(len(names), -np.inf)
        hi = np.full(len(names), np.inf)
        for i, n in enumerate(names):
            s = specs[n]
            if s.min is not None:
                lo[i] = _to_internal(n, s.min)
            if s.max is not None:
                hi[i] = _to_internal(n, s.max)
            if s.value is not None:
                theta[i] = _to_internal(n, s.value)
        from_start = np.array([specs[n].value is None and specs[n].vary for n in names])
        theta = np.where(from_start, np.clip(theta, *_inner_bounds(lo, hi)), theta)
        free = tuple(i for i, n in enumerate(names) if specs[n].vary)
        if not free:
            raise ValueError("every parameter is fixed: nothing to fit")
        return cls(
            names,
            free,
            jnp.asarray(theta),
            tuple(float(x) for x in lo),
            tuple(float(x) for x in hi),
            tuple(specs[n] for n in names),
        )

    def hold(self, theta: Float[Array, " p"], names: Sequence[str]) -> ParameterSpec:
        """The same specification with the free parameters ``names`` held at the bound
        they are next to (the others start from ``theta``): the active set of a
        bounded optimum."""
        t = np.array(np.asarray(theta, float))
        for n in names:
            i = self.names.index(n)
            a, b = self.lo[i], self.hi[i]
            t[i] = a if (not math.isfinite(b)) or (math.isfinite(a) and t[i] - a <= b - t[i]) else b
        held = set(names) | set(self.held)
        free = tuple(i for i in self.free if self.names[i] not in held)
        if not free:
            raise ValueError("every parameter is at a bound or fixed: nothing to fit")
        order = tuple(n for n in self.names if n in held)
        return ParameterSpec(self.names, free, jnp.asarray(t), self.lo, self.hi, self.specs, order, self.undetermined)

    def hold_undetermined(self, theta: Float[Array, " p"], names: Sequence[str]) -> ParameterSpec:
        """The same specification with the free parameters ``names`` held at their
        values in ``theta`` (the others start from ``theta`` too): parameters the data
        no longer depend on."""
        gone = set(names) | set(self.undetermined)
        free = tuple(i for i in self.free if self.names[i] not in gone)
        if not free:
            raise ValueError("the data determine none of the free parameters")
        order = tuple(n for n in self.names if n in gone)
        t = jnp.asarray(np.asarray(theta, float))
        return ParameterSpec(self.names, free, t, self.lo, self.hi, self.specs, self.held, order)

    @property
    def free_names(self) -> tuple[str, ...]:
        return tuple(self.names[i] for i in self.free)

    def within(self, theta: Float[Array, "*b p"]) -> Float[Array, "*b p"]:
        """θ (any leading axes) with every free parameter moved inside its bounds as
        :meth:`build` moves a start, the fixed ones as given; traceable."""
        free = np.zeros(len(self.names), bool)
        free[list(self.free)] = True
        return jnp.where(free, jnp.clip(theta, *_inner_bounds(np.asarray(self.lo), np.asarray(self.hi))), theta)

    def started_from(self, theta: Float[Array, " p"]) -> ParameterSpec:
        """The same specification with its free parameters starting from ``theta``
        moved inside their bounds (:meth:`within`); fixed ones keep their values."""
        free = np.zeros(len(self.names), bool)
        free[list(self.free)] = True
        return eqx.tree_at(lambda s: s.theta_fixed, self, self.within(jnp.where(free, theta, self.theta_fixed)))

    @property
    def fixed_names(self) -> tuple[str, ...]:
        """The parameters the user fixed (not those held at a bound)."""
        return tuple(n for n, s in zip(self.names, self.specs) if not s.vary)

    def theta(self, phi: Float[Array, " f"]) -> Float[Array, " p"]:
        """The full internal vector θ of the free parameters' φ."""
        a, b = np.asarray(self.lo)[list(self.free)], np.asarray(self.hi)[list(self.free)]
        lo, hi = jnp.asarray(a), jnp.asarray(b)
        both = np.isfinite(a) & np.isfinite(b)
        only_lo = np.isfinite(a) & ~np.isfinite(b)
        only_hi = ~np.isfinite(a) & np.isfinite(b)
        zero = jnp.zeros_like(phi)
        t = jnp.where(
            both,
            jnp.where(both, lo, 0.0) + jnp.where(both, hi - lo, 0.0) * jax.nn.sigmoid(phi),
            jnp.where(
                only_lo,
                jnp.where(only_lo, lo, 0.0) + jax.nn.softplus(phi),
                jnp.where(only_hi, jnp.where(only_hi, hi, 0.0) - jax.nn.softplus(-phi), phi + zero),
            ),
        )
        return self.theta_fixed.at[np.asarray(self.free, int)].set(t)

    def phi(self, theta: Float[Array, " p"]) -> Float[Array, " f"]:
        """The inverse of :meth:`theta` on the free parameters (θ strictly inside its
        bounds); traceable, so a start computed under ``jit`` can be mapped."""
        free = np.asarray(self.free, int)
        t = jnp.asarray(theta, float)[free]
        a, b = np.asarray(self.lo)[free], np.asarray(self.hi)[free]
        both = np.isfinite(a) & np.isfinite(b)
        only_lo = np.isfinite(a) & ~np.isfinite(b)
        only_hi = ~np.isfinite(a) & np.isfinite(b)
        lo, hi = jnp.asarray(np.where(np.isfinite(a), a, 0.0)), jnp.asarray(np.where(np.isfinite(b), b, 1.0))
        s = jnp.where(both, (t - lo) / (hi - lo), 0.5)
        y_lo = jnp.where(only_lo, t - lo, 1.0)
        y_hi = jnp.where(only_hi, hi - t, 1.0)
        return jnp.where(
            both,
            jnp.log(s) - jnp.log1p(-s),
            jnp.where(only_lo, _softplus_inverse(y_lo), jnp.where(only_hi, -_softplus_inverse(y_hi), t)),
        )

    def near_bounds(self, theta: Float[Array, " p"], gap: float) -> list[tuple[str, int]]:
        """(name, side) of the free parameters within ``gap`` of a bound in the
        internal coordinate (relative to the range of a two-sided bound); side -1 for
        a lower bound, +1 for an upper one."""
        t = np.asarray(theta, float)
        out = []
        for i in self.free:
            x, a, b = t[i], self.lo[i], self.hi[i]
            scale = (b - a) if math.isfinite(b - a) else 1.0
            if math.isfinite(a) and x - a <= gap * scale:
                out.append((self.names[i], -1))
            elif math.isfinite(b) and b - x <= gap * scale:
                out.append((self.names[i], 1))
        return out

    def at_bounds(self) -> list[str]:
        """What to say of the parameters held at a bound."""
        out = []
        for n in self.held:
            i = self.names.index(n)
            t = float(self.theta_fixed[i])
            side, b = ("lower", self.lo[i]) if t == self.lo[i] else ("upper", self.hi[i])
            out.append(f"{n} is at its {side} bound {_to_physical(n, b):.6g} (held there; no standard error)")
        return out

    def describe(self, name: str) -> dict[str, Any]:
        """The specification of ``name`` as a JSON-ready dict (vary, min, max, and
        whether the fit ended holding it at a bound, or where the data stopped
        depending on it)."""
        s = self.specs[self.names.index(name)]
        return {
            "vary": s.vary,
            "min": s.min,
            "max": s.max,
            "at_bound": name in self.held,
            "undetermined": name in self.undetermined,
        }


def _inner_bounds(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a start is moved inside [lo, hi]: 1 % of a two-sided range inside, or
    0.01 inside a one-sided bound (θ's coordinate: a factor e^0.01 for a log-parameter)."""
    margin = np.where(np.isfinite(hi - lo), 0.01 * (hi - lo), 0.01)
    return lo + margin, hi - margin


def _softplus_inverse(y: Float[Array, " f"]) -> Float[Array, " f"]:
    """x with log(1 + e^x) = y > 0."""
    return y + jnp.log(-jnp.expm1(-y))


def initial_value(params: Mapping[str, Any] | None, name: str) -> float | None:
    """The initial value ``params`` gives ``name`` (None: none)."""
    return _param(name, (params or {}).get(name)).value


def fixed_poisson(params: Mapping[str, Any] | None) -> float | None:
    """The value of Poisson's ratio where ``params`` fixes it (None otherwise)."""
    p = _param("poisson", (params or {}).get("poisson"))
    return p.value if not p.vary else None


def parse_assignment(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` (the command line's ``--fix``)."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise ValueError(f"{text!r}: {value!r} is not a number") from None


def parse_bound(text: str) -> tuple[str, float | None, float | None]:
    """``NAME=LO:HI`` with either side left empty (the command line's ``--bound``)."""
    name, sep, rng = text.partition("=")
    lo, colon, hi = rng.partition(":")
    if not sep or not colon or not name.strip() or not (lo.strip() or hi.strip()):
        raise ValueError(f"expected NAME=LO:HI (either side may be empty), got {text!r}")
    try:
        return name.strip(), float(lo) if lo.strip() else None, float(hi) if hi.strip() else None
    except ValueError:
        raise ValueError(f"{text!r}: the bounds must be numbers") from None
