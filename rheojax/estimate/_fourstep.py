r"""The paper's four-step analytic route (Wang & Hirai §III-C), jitted end to end.

1. :func:`step1_poisson`: Poisson's ratio γ from the held shape. In the quasi-static
   regime the held displacement is d(t) p̂(γ), so γ minimises |u_held - d_held L p̂(γ)|
   over the markers (L interpolates nodal fields at the markers; p̂ from one banded
   solve per γ).
2. :func:`step2_force_set`: the force set (E_i, η_i⁺ = c_i + α_i, optionally c3) from
   Eq. 5-6 with the geometry factor G(γ). For fixed relaxation rates the force is
   *linear* in the η_i, so a grid of rate combinations with linear least squares gives
   the start (variable projection) and Levenberg-Marquardt (optimistix) refines all
   parameters.
3. :func:`step3_sum_c`: Σc from Eq. 7: the recovered shape is ρ L w(γ) with
   ρ = ∫F dt / (s G Σc); fitting ρ to the recovered frame gives
   Σc = (Σ_i E_i A_i + c3 d(t_r)) / ρ.
4. :func:`step4_deformation_set`: the deformation set η_i⁻: refit the force with the
   E_i (and c3) of step 2 and Σ η_i⁻ + c3 = Σc fixed (a softmax parametrisation keeps
   every η_i⁻ positive and the sum exact). Then c_i = (η_i⁺ + η_i⁻)/2 and
   α_i = (η_i⁺ - η_i⁻)/2 (Table I's columns).

Positivity is by reparametrisation (logs, softmax, a logistic map for γ), never by
clipping. Standard errors come from the Gauss-Newton Hessian of each step.

The route is an approximation: step 3 uses the *unswitched* identity and takes the last
recorded frame for u(∞). :func:`rheojax.estimate.compare` measures its bias beside the
FE route.
"""

from __future__ import annotations

import functools
import itertools
import math
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, PyTree

from ..io._experiment import DataError, Experiment, Recovery, marker_values
from ..sim._material import Material
from ..sim._protocol import Trajectory
from ..sim._scenario import Scenario
from . import _analytic as analytic
from ._coords import POISSON_RANGE, logit_from_poisson, poisson_from_logit
from ._parameters import param_names
from ._spec import Param, ParameterSpec, parse_params
from ._uncertainty import IdentifiabilityWarning, gauss_newton_covariance

__all__ = [
    "FourStepData",
    "FourStepResult",
    "FourStepSetup",
    "MarkerGeometry",
    "four_step",
    "four_step_estimator",
    "estimate_analytic",
    "four_step_warnings",
    "step1_poisson",
    "step2_force_set",
    "step3_sum_c",
    "step4_deformation_set",
    "poisson_from_logit",
    "logit_from_poisson",
    "least_squares",
]


def _rms(x, w=None):
    if w is None:
        return jnp.sqrt(jnp.mean(x**2))
    return jnp.sqrt(jnp.sum(w * x**2) / jnp.maximum(jnp.sum(w), 1.0))


def least_squares(
    fn: Callable, y0: PyTree, args: Any = None, rtol: float = 1e-10, atol: float = 1e-12, max_steps: int = 256
) -> PyTree:
    """Levenberg-Marquardt (optimistix) on residuals ``fn(y, args)``; the solution."""
    sol = optx.least_squares(
        fn, optx.LevenbergMarquardt(rtol=rtol, atol=atol), y0, args, max_steps=max_steps, throw=False
    )
    return sol.value


class FourStepData(eqx.Module):
    """The data the four-step route uses (batchable with ``jax.vmap``).

    Attributes:
        t, force: force record (s, N).
        weight: per-sample weights (1: the samples are the push/hold record, t < release).
        u_held: marker displacements in the last frame before release, (M, d).
        u_rec: marker displacements in the last frame, (M, d); with a recovery travel
            instead of markers, the probe's last travel, (1, 1).
    """

    t: Float[Array, " n"]
    force: Float[Array, " n"]
    weight: Float[Array, " n"]
    u_held: Float[Array, "M d"]
    u_rec: Float[Array, "M d"]


class FourStepResult(eqx.Module):
    """Estimates of the four-step route (SI units).

    ``losses``: RMS residual of each step -- (1) held shape (m), (2) force with the force
    set (N), (3) recovered shape (m), (4) force with the deformation set (N).
    ``se``: standard errors of γ, E_i, η_i⁺ (and c3) from the Gauss-Newton Hessians
    of steps 1-2; ``cond``: condition number of step 2's JᵀJ; ``unresolved``: the
    branches whose fitted rate lies outside step 2's rate grid (a relaxation time beyond
    100 t_release or below t_push / 50 with the default grid: the record does not
    resolve it; its rate may have stopped at step 2's bound).
    ``poisson_given``: γ was given (or, for a force-only record, assumed), not fitted
    (step 1 skipped; ``se_poisson`` NaN). ``force_only``: the record had no shape data
    (marker frames or a recovery travel), so steps 3-4 were skipped: the deformation set is not determined and is
    reported equal to the force set (no dual-moduli difference), Σc, ρ and the losses of
    steps 1, 3, 4 NaN.
    """

    poisson: Float[Array, ""]
    E: Float[Array, " N"]
    eta_force: Float[Array, " N"]
    eta_deformation: Float[Array, " N"]
    c3: Float[Array, ""]
    sum_c: Float[Array, ""]
    G: Float[Array, ""]
    rho: Float[Array, ""]
    losses: Float[Array, " 4"]
    se_poisson: Float[Array, ""]
    se_E: Float[Array, " N"]
    se_eta_force: Float[Array, " N"]
    se_c3: Float[Array, ""]
    cond: Float[Array, ""]
    unresolved: Bool[Array, " N"]
    poisson_given: bool = eqx.field(static=True, default=False)
    force_only: bool = eqx.field(static=True, default=False)
    fixed: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def c(self) -> Float[Array, " N"]:
        return 0.5 * (self.eta_force + self.eta_deformation)

    @property
    def alpha(self) -> Float[Array, " N"]:
        return 0.5 * (self.eta_force - self.eta_deformation)

    @property
    def material(self) -> Material:
        return Material(self.poisson, self.E, self.c, self.alpha, self.c3)

    def to_dict(self) -> dict:
        out: dict[str, Any] = dict(self.material.to_dict())
        out["sum_c"] = None if self.force_only else float(self.sum_c)
        out["losses"] = {
            f"step{k + 1}": float(v) if np.isfinite(v) else None for k, v in enumerate(np.asarray(self.losses))
        }

        def num(x):
            x = float(x)
            return x if np.isfinite(x) else None

        se = {"poisson": num(self.se_poisson)}
        for i in range(len(self.E)):
            se[f"E{i + 1}"] = num(self.se_E[i])
            se[f"eta_force{i + 1}"] = num(self.se_eta_force[i])
        if float(self.c3) > 0 or not float(self.se_c3) == 0:
            se["c_parallel"] = num(self.se_c3)
        out["standard_errors"] = se
        if self.fixed:
            out["fixed"] = list(self.fixed)
        out["force_set"] = [float(x) for x in self.eta_force]
        out["deformation_set"] = None if self.force_only else [float(x) for x in self.eta_deformation]
        if self.force_only or self.poisson_given:
            out["not_estimated"] = (["poisson"] if self.poisson_given else []) + (
                [f"eta_deformation{i + 1}" for i in range(len(self.E))] if self.force_only else []
            )
        return out


class MarkerGeometry(eqx.Module):
    """The analytic patterns of a scenario (:func:`rheojax.estimate.geometry_factor`)
    at the markers. Without markers but with a recovery travel (``recovery``), step 3
    compares the residual pattern at the probe instead: the face's least compression
    along the push (:meth:`rheojax.io.Recovery.travel_of`)."""

    scenario: Scenario
    elements: np.ndarray
    weights: np.ndarray
    recovery: Recovery | None = None

    def at_markers(self, field: Float[Array, " ndof"]) -> Float[Array, "M d"]:
        d = self.scenario.mesh.dim
        return marker_values(self.scenario.mesh, self.elements, self.weights, field.reshape(-1, d))

    def held(self, gamma: Float[ArrayLike, ""]) -> tuple[Float[Array, ""], Float[Array, "M d"], float]:
        """G, the plate pattern p̂ at the markers, and the push direction s."""
        geo = analytic.geometry_factor(self.scenario, gamma, residual=False)
        return geo.G, self.at_markers(geo.p), geo.sign

    def residual_pattern(self, gamma: Float[ArrayLike, ""]) -> Float[Array, "M d"]:
        geo = analytic.geometry_factor(self.scenario, gamma)
        return self.at_markers(geo.w)


RATE_MARGIN = 10.0
"""Default factor by which step 2's rate bounds lie beyond its start grid's ends."""


class FourStepSetup(eqx.Module):
    """What the four steps need from the experiment's setup (not its data).

    Attributes:
        geometry: patterns at the markers.
        trajectory: the plate's trajectory.
        t_release: release time (s).
        d_held, d_release: plate displacement at the held frame and at release (m).
        dv: plate velocity at the force samples (for c3's term).
        grid: relaxation-rate grid of step 2's start (1/s); combos: its N-subsets.
        rate_margin: step 2 holds its rates within the grid's range widened by this
            factor at both ends.
        n_branches, fit_c3: the model.
        poisson: γ when given (step 1 is skipped), else None.
        force_only: no shape data (steps 3-4 are skipped). Without marker frames but
            with a recovery travel (``geometry.recovery``), step 3 fits the probe's
            last travel.
        poisson_spec: bounds on γ for step 1 (None: none).
        force_spec: fixed and bounded parameters of step 2, in (log E_i, log η_i⁺[,
            log c3]) order (None: none).
        deformation_bounds: (min, max) of each η_i⁻ in step 4 (None: none; a fixed
            η_i⁻ has min = max).
        fixed: the parameters the user fixed (no standard errors).
    """

    geometry: MarkerGeometry
    trajectory: Trajectory
    t_release: float = eqx.field(static=True)
    d_held: float = eqx.field(static=True)
    d_release: float = eqx.field(static=True)
    dv: Float[Array, " n"]
    grid: np.ndarray
    combos: np.ndarray
    n_branches: int = eqx.field(static=True)
    fit_c3: bool = eqx.field(static=True)
    rate_margin: float = eqx.field(static=True, default=RATE_MARGIN)
    poisson: float | None = eqx.field(static=True, default=None)
    force_only: bool = eqx.field(static=True, default=False)
    poisson_spec: ParameterSpec | None = None
    force_spec: ParameterSpec | None = None
    deformation_bounds: tuple[tuple[float, float], ...] | None = eqx.field(static=True, default=None)
    fixed: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def deformation_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) of the η_i⁻ as arrays (:attr:`deformation_bounds`, which must be set)."""
        assert self.deformation_bounds is not None
        lo, hi = zip(*self.deformation_bounds)
        return np.array(lo, float), np.array(hi, float)

    def basis(
        self, data: FourStepData, G: Float[ArrayLike, ""], sign: float, rates: Float[ArrayLike, " R"]
    ) -> tuple[Float[Array, "n R"], Float[Array, " R"]]:
        """Force per unit η of each branch with the given rates, and ∫ E a per unit η."""
        rates = jnp.asarray(rates)
        a, A = analytic.rate_response(rates, self.trajectory, data.t, self.t_release)
        return jnp.asarray(sign * G * rates * a), rates * A


def step1_poisson(
    setup: FourStepSetup, data: FourStepData
) -> tuple[Float[Array, ""], Float[Array, ""], float, Float[Array, ""], Float[Array, ""]]:
    """Step 1: γ from the held shape. Returns (γ, G, s, RMS residual (m), SE of γ)."""
    geom = setup.geometry
    uscale = jnp.maximum(jnp.max(jnp.abs(data.u_held)), 1e-30)

    def res1(s, _):
        _, Lp, _ = geom.held(poisson_from_logit(s))
        return ((data.u_held - setup.d_held * Lp) / uscale).ravel()

    s_grid = logit_from_poisson(jnp.array([0.05, 0.2, 0.35, 0.45]))
    spec = setup.poisson_spec
    if spec is not None:  # start inside the bounds, move φ with s = s(φ) within them
        s_grid = spec.within(s_grid[:, None])[:, 0]
    costs = jax.vmap(lambda s: jnp.sum(res1(s, None) ** 2))(s_grid)
    s_start = s_grid[jnp.argmin(costs)]
    if spec is None:
        s1 = least_squares(res1, s_start)
    else:
        to_s = lambda phi: spec.theta(phi)[0]  # noqa: E731
        s1 = to_s(least_squares(lambda phi, _: res1(to_s(phi), None), spec.phi(s_start[None])))
    gamma = poisson_from_logit(s1)
    G, _, sign = geom.held(gamma)
    loss1 = _rms(res1(s1, None)) * uscale
    J1 = jax.jacfwd(lambda s: res1(s, None))(s1)[:, None]
    cov1, _ = gauss_newton_covariance(J1, res1(s1, None))
    se_gamma = jnp.sqrt(cov1[0, 0]) * jax.grad(poisson_from_logit)(s1)
    return gamma, G, sign, loss1, se_gamma


class ForceSet(eqx.Module):
    """Step 2's result: E_i, η_i⁺ = E_i / r_i, c3, the RMS force residual (N), standard
    errors, the condition number of JᵀJ, and which rates lie outside the grid."""

    rates: Float[Array, " N"]
    E: Float[Array, " N"]
    eta: Float[Array, " N"]
    c3: Float[Array, ""]
    loss: Float[Array, ""]
    se_E: Float[Array, " N"]
    se_eta: Float[Array, " N"]
    se_c3: Float[Array, ""]
    cond: Float[Array, ""]
    unresolved: Bool[Array, " N"]


def _from_phys(ph, N):
    """(log E, log η, [log c3]) -> (log r, log η, [log c3])."""
    return jnp.concatenate([ph[:N] - ph[N : 2 * N], ph[N:]])


WALL_SHARPNESS = 20.0
"""Sharpness of step 2's smooth wall at its rate bounds (per unit of log-rate)."""


def step2_force_set(setup: FourStepSetup, data: FourStepData, G: Float[ArrayLike, ""], sign: float) -> ForceSet:
    """Step 2: the force set by variable projection on a rate grid, then LM.

    Both Levenberg-Marquardt solves add a smooth one-sided wall on each log-rate beyond
    the grid's range widened by ``setup.rate_margin`` (a residual of about ``max(lo -
    log r, 0) + max(log r - hi, 0)`` per branch; with the default grid and margin the
    relaxation times stay between t_push / 500 and 1000 t_release). A branch that the
    record does not resolve (a relaxation time far beyond it lies in a valley where the
    cost hardly changes) stops near that bound instead of wandering along the valley
    until the step limit. Inside the grid's range the wall's rows are below e⁻⁴⁶
    (:data:`WALL_SHARPNESS` times the log of the margin): the fit is unchanged, even on
    noise-free data. (A logistic map onto the range does not do this: Gauss-Newton's
    steps in the mapped variable grow as the map saturates; a kinked wall makes them
    zigzag across it.)
    """
    N, fit_c3, dv = setup.n_branches, setup.fit_c3, setup.dv
    w = data.weight
    fscale = jnp.max(jnp.abs(data.force * w))
    grid, combos = setup.grid, setup.combos
    lo = float(np.log(np.min(grid) / setup.rate_margin))
    hi = float(np.log(np.max(grid) * setup.rate_margin))

    def wall(log_r):
        return (jax.nn.softplus(WALL_SHARPNESS * (lo - log_r)) + jax.nn.softplus(WALL_SHARPNESS * (log_r - hi))) / (
            WALL_SHARPNESS
        )

    def basis(rates):
        return setup.basis(data, G, sign, rates)

    Bg, _ = basis(jnp.asarray(grid))
    cols = [Bg[:, combos[:, i]] for i in range(N)]
    X = jnp.stack(cols, axis=-1)  # (n, C, N)
    if fit_c3:
        X = jnp.concatenate([X, jnp.broadcast_to((sign * G * dv)[:, None, None], X.shape[:2] + (1,))], axis=-1)
    Xw = X * jnp.sqrt(w)[:, None, None]
    yw = data.force * jnp.sqrt(w)
    XtX = jnp.einsum("ncp,ncq->cpq", Xw, Xw)
    Xty = jnp.einsum("ncp,n->cp", Xw, yw)
    reg = 1e-12 * jnp.trace(XtX, axis1=1, axis2=2)[:, None, None] * jnp.eye(XtX.shape[-1])
    coef = jnp.linalg.solve(XtX + reg, Xty[..., None])[..., 0]  # (C, N(+1)): normal equations
    resid = jnp.sum(yw**2) - 2 * jnp.sum(coef * Xty, axis=1) + jnp.einsum("cp,cpq,cq->c", coef, XtX, coef)
    resid = jnp.where(jnp.all(coef > 0, axis=1), resid, jnp.inf)
    best = jnp.argmin(resid)
    eta0 = jnp.maximum(coef[best, :N], 1e-12 * jnp.max(coef[best, :N]))
    theta0 = jnp.concatenate([jnp.log(jnp.asarray(grid)[jnp.asarray(combos)[best]]), jnp.log(eta0)])
    if fit_c3:
        theta0 = jnp.concatenate([theta0, jnp.log(jnp.maximum(coef[best, N:], 1e-6 * jnp.max(eta0)))])

    def model2(theta):
        r, eta = jnp.exp(theta[:N]), jnp.exp(theta[N : 2 * N])
        B, _ = basis(r)
        F = B @ eta
        c3 = jnp.exp(theta[2 * N]) if fit_c3 else jnp.zeros(())
        return F + c3 * sign * G * dv, c3

    def res2(theta, _):
        F, _ = model2(theta)
        return (F - data.force) * jnp.sqrt(w) / fscale

    # variable projection: for given rates the η (and c3) are a linear least-squares
    # solution, so Levenberg-Marquardt runs on the N log-rates alone -- far better
    # conditioned than the joint problem -- and a short joint polish keeps every
    # parameter positive by its log-parametrisation
    def design(log_r):
        B, _ = basis(jnp.exp(log_r))
        if fit_c3:
            B = jnp.concatenate([B, (sign * G * dv)[:, None]], axis=1)
        return B * jnp.sqrt(w)[:, None]

    def projected(log_r):
        X = design(log_r)
        coef = jnp.linalg.solve(X.T @ X + 1e-300 * jnp.eye(X.shape[1]), X.T @ yw)
        return coef, X @ coef - yw

    rates_vp = least_squares(
        lambda lr, _: jnp.concatenate([projected(lr)[1] / fscale, wall(lr)]), theta0[:N], max_steps=200
    )
    coef_vp, _ = projected(rates_vp)
    ok = jnp.all(coef_vp > 0)
    theta_vp = jnp.concatenate([rates_vp, jnp.log(jnp.abs(coef_vp) + 1e-300)])
    theta2 = least_squares(
        lambda th, _: jnp.concatenate([res2(th, None), wall(th[:N])]), jnp.where(ok, theta_vp, theta0), max_steps=200
    )
    to_phys = lambda th: jnp.concatenate([th[:N] + th[N : 2 * N], th[N:]])  # noqa: E731  log r + log η = log E
    spec = setup.force_spec
    if spec is not None:
        # fixed and bounded parameters: from the unconstrained optimum moved inside the
        # bounds (and the fixed values), Levenberg-Marquardt in the free parameters' φ
        spec = spec.started_from(to_phys(theta2))
        th_of = lambda phi: _from_phys(spec.theta(phi), N)  # noqa: E731
        phi2 = least_squares(
            lambda phi, _: jnp.concatenate([res2(th_of(phi), None), wall(th_of(phi)[:N])]),
            spec.phi(spec.theta_fixed),
            max_steps=200,
        )
        theta2 = th_of(phi2)
    r_f, eta_f = jnp.exp(theta2[:N]), jnp.exp(theta2[N : 2 * N])
    E = r_f * eta_f
    _, c3 = model2(theta2)
    loss2 = _rms(res2(theta2, None) * fscale / jnp.sqrt(jnp.maximum(w, 1e-300)) * (w > 0), w)
    # standard errors in (log E, log η, log c3), of the free parameters only
    J2 = jax.jacfwd(lambda ph: res2(_from_phys(ph, N), None))(to_phys(theta2))
    keep = w > 0
    if spec is None:
        cov2, cond2 = gauss_newton_covariance(J2 * keep[:, None], res2(theta2, None) * keep)
        se_log = jnp.sqrt(jnp.clip(jnp.diag(cov2), 0.0))
    else:
        free = np.asarray(spec.free, int)
        cov2, cond2 = gauss_newton_covariance(J2[:, free] * keep[:, None], res2(theta2, None) * keep)
        se_log = jnp.full(J2.shape[1], jnp.nan).at[free].set(jnp.sqrt(jnp.clip(jnp.diag(cov2), 0.0)))
    se_c3 = c3 * se_log[2 * N] if fit_c3 else jnp.zeros(())
    unresolved = (r_f < np.min(grid)) | (r_f > np.max(grid))
    return ForceSet(r_f, E, eta_f, c3, loss2, E * se_log[:N], eta_f * se_log[N : 2 * N], se_c3, cond2, unresolved)


def step3_sum_c(
    setup: FourStepSetup,
    data: FourStepData,
    gamma: Float[ArrayLike, ""],
    G: Float[ArrayLike, ""],
    sign: float,
    fset: ForceSet,
) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
    """Step 3: Σc from Eq. 7 and the recovered frame. Returns (Σc, ρ, RMS residual (m))."""
    geom = setup.geometry
    if geom.recovery is None:
        Lw = geom.residual_pattern(gamma)
        rho = jnp.sum(Lw * data.u_rec) / jnp.sum(Lw * Lw)
        loss3 = _rms(data.u_rec - rho * Lw)
    else:  # the probe's travel h = min_i p·(ρ w_i): ρ max_i p·w_i for ρ < 0, ρ min_i p·w_i for ρ > 0
        rec, d = geom.recovery, geom.scenario.mesh.dim
        w = analytic.geometry_factor(geom.scenario, gamma).w.reshape(-1, d)
        pw = w[np.asarray(rec.nodes)] @ jnp.asarray(rec.direction)
        h = data.u_rec[0, 0]
        rho_neg, rho_pos = h / jnp.max(pw), h / jnp.min(pw)
        rho = jnp.where(rho_neg < 0, rho_neg, rho_pos)
        loss3 = jnp.abs(rec.travel_of(rho * w) - h)
    _, IA = setup.basis(data, G, sign, fset.rates)
    sum_c = (jnp.sum(IA * fset.eta) + fset.c3 * setup.d_release) / rho
    return sum_c, rho, loss3


def step4_deformation_set(
    setup: FourStepSetup,
    data: FourStepData,
    G: Float[ArrayLike, ""],
    sign: float,
    fset: ForceSet,
    sum_c: Float[ArrayLike, ""],
) -> tuple[Float[Array, " N"], Float[Array, ""]]:
    """Step 4: the deformation set with E_i, c3 and Σc fixed. Returns (η⁻, RMS force
    residual (N))."""
    N, dv = setup.n_branches, setup.dv
    w = data.weight
    fscale = jnp.max(jnp.abs(data.force * w))
    E, c3 = fset.E, fset.c3
    budget = sum_c - c3

    def eta_def(phi):
        return budget * jax.nn.softmax(jnp.concatenate([phi, jnp.zeros(1)]))

    def res4(phi, _):
        eta = eta_def(phi)
        B, _ = setup.basis(data, G, sign, E / eta)
        return (B @ eta + c3 * sign * G * dv - data.force) * jnp.sqrt(w) / fscale

    if N > 1:
        phi0 = jnp.log(fset.eta[:-1]) - jnp.log(fset.eta[-1])
        phi = least_squares(res4, phi0)
    else:
        phi = jnp.zeros(0)
    eta_d = eta_def(phi)
    bounds = setup.deformation_bounds
    if bounds is not None:
        a, b = setup.deformation_box

        def res4_eta(eta):
            B, _ = setup.basis(data, G, sign, E / eta)
            return (B @ eta + c3 * sign * G * dv - data.force) * jnp.sqrt(w) / fscale

        if np.all(a == b):  # every η_i⁻ given: Σc's constraint is not imposed
            eta_d = jnp.asarray(a)
        else:
            feasible = (jnp.sum(a) <= budget) & (budget <= jnp.sum(b))
            # from the unconstrained optimum moved into the box on the simplex
            _, psi = _box_simplex(jnp.zeros(N - 1), a, b, budget, start=jnp.asarray(eta_d))
            if N > 1:
                psi = least_squares(lambda p, _: res4_eta(_box_simplex(p, a, b, budget)[0]), psi)
            eta_d = jnp.where(feasible, _box_simplex(psi, a, b, budget)[0], jnp.nan)
        loss4 = _rms(res4_eta(eta_d) * fscale / jnp.sqrt(jnp.maximum(w, 1e-300)) * (w > 0), w)
        return eta_d, loss4
    loss4 = _rms(res4(phi, None) * fscale / jnp.sqrt(jnp.maximum(w, 1e-300)) * (w > 0), w)
    return jnp.asarray(eta_d), loss4


def _box_simplex(
    psi: Float[Array, " k"],
    a: np.ndarray,
    b: np.ndarray,
    total: Float[ArrayLike, ""],
    start: Float[Array, " N"] | None = None,
) -> tuple[Float[Array, " N"], Float[Array, " k"]]:
    """The point of {a ≤ η ≤ b, Σ η = total} of the unconstrained ``psi`` (N - 1 values),
    by stick-breaking: η_k runs between the least and the most the remaining total and
    the later bounds leave it, logistically in ψ_k; η_N takes the rest. With ``start``,
    the ψ of ``start`` moved inside the set (each fraction within [0.01, 0.99]) instead.
    Returns (η, ψ)."""
    N = len(a)
    rest = jnp.asarray(total, float)
    eta, out = [], []
    for k in range(N - 1):
        lo = jnp.maximum(a[k], rest - np.sum(b[k + 1 :]))
        hi = jnp.minimum(b[k], rest - np.sum(a[k + 1 :]))
        if start is None:
            frac = jax.nn.sigmoid(psi[k])
            p = psi[k]
        else:
            frac = jnp.clip((start[k] - lo) / jnp.where(hi > lo, hi - lo, 1.0), 0.01, 0.99)
            p = jnp.log(frac) - jnp.log1p(-frac)
        x = lo + (hi - lo) * frac
        eta.append(x)
        out.append(p)
        rest = rest - x
    eta.append(rest)
    return jnp.stack(eta), jnp.stack(out) if out else jnp.zeros(0)


def four_step(setup: FourStepSetup, data: FourStepData) -> FourStepResult:
    """The four steps in order (pure; jit and vmap over ``data``); step 1 only where γ
    is not given, steps 3-4 only where there are marker frames."""
    nan = jnp.asarray(jnp.nan)
    if setup.poisson is None:
        gamma, G, sign, loss1, se_gamma = step1_poisson(setup, data)
    else:
        gamma, loss1, se_gamma = jnp.asarray(setup.poisson), nan, nan
        geo = analytic.geometry_factor(setup.geometry.scenario, gamma, residual=False)
        G, sign = geo.G, geo.sign
    fset = step2_force_set(setup, data, G, sign)
    if setup.force_only:  # not determined: the force set, within any bounds given
        eta_d = fset.eta
        if setup.deformation_bounds is not None:
            eta_d = jnp.clip(eta_d, *setup.deformation_box)
        sum_c, rho, loss3, loss4 = nan, nan, nan, nan
    else:
        sum_c, rho, loss3 = step3_sum_c(setup, data, gamma, G, sign, fset)
        eta_d, loss4 = step4_deformation_set(setup, data, G, sign, fset, sum_c)
    return FourStepResult(
        poisson=gamma,
        E=fset.E,
        eta_force=fset.eta,
        eta_deformation=eta_d,
        c3=fset.c3,
        sum_c=sum_c,
        G=G,
        rho=rho,
        losses=jnp.stack([loss1, fset.loss, loss3, loss4]),
        se_poisson=se_gamma,
        se_E=fset.se_E,
        se_eta_force=fset.se_eta,
        se_c3=fset.se_c3,
        cond=fset.cond,
        unresolved=fset.unresolved,
        poisson_given=setup.poisson is not None,
        force_only=setup.force_only,
        fixed=setup.fixed,
    )


ASSUMED_POISSON = 0.3
"""Poisson's ratio the four-step route assumes for a force-only record when none is
given (a force record fixes only E_i G(ν), not ν: the estimate warns)."""


def four_step_estimator(
    experiment: Experiment,
    *,
    n_branches: int = 2,
    fit_c3: bool = False,
    rate_grid: int = 24,
    rate_margin: float = RATE_MARGIN,
    poisson: float | None = None,
    params: Mapping[str, Any] | None = None,
):
    """Build the jitted four-step estimator for an experiment's setup.

    Returns ``(estimate, data)``: ``estimate(data) -> FourStepResult`` is a pure,
    jitted function of :class:`FourStepData` (vmap it over batches of data sets), and
    ``data`` is the experiment's own data. Step 2 starts from the best of ``rate_grid``
    relaxation rates (geometric, from 0.01 / t_release to 50 / t_push) and holds its rates
    within that range widened by ``rate_margin`` at both ends (:func:`step2_force_set`).

    ``poisson``: Poisson's ratio when known (step 1 is skipped). A record without
    marker frames (force only) gives what a force record determines: the force set
    (E_i, η_i⁺, c3) for the given Poisson's ratio (:data:`ASSUMED_POISSON` if none is
    given: the force fixes E_i G(ν), not ν), with steps 3-4 skipped -- the deformation
    set is not determined without shape data (:attr:`FourStepResult.force_only`).
    A recovery travel instead of marker frames (:attr:`rheojax.io.Experiment.recovery`)
    is shape data of the contact face: step 1 needs ``poisson`` (or assumes it, as for
    a force record), step 3 fits the last travel sample as the recovered shape.

    ``params``: fixed and bounded parameters, as for :func:`rheojax.estimate.fit_fe`
    (names of :func:`rheojax.estimate.param_names`). Each step honours the bounds of
    what it fits: step 1 those of ``poisson``, step 2 those of the force set (E_i,
    eta_force_i, c_parallel; fixed ones need a ``value``), step 4 those of the
    deformation set under step 3's Σc (a fixed eta_deformation_i has min = max; where
    all are fixed they are taken as given). Standard errors cover the free parameters
    only. Initial values of free parameters are not used: each step starts from its
    own grid search.
    """
    if not rate_margin > 1.0:
        raise ValueError(f"rate_margin must be > 1 (a factor beyond the rate grid's ends), got {rate_margin!r}")
    sc = experiment.scenario
    prot = sc.protocol
    if prot is None or not np.isfinite(prot.release_time):
        raise DataError("the four-step route needs a push-hold-release protocol (a release)")
    experiment.require_force("analytic", 2 * int(n_branches) + bool(fit_c3))
    specs = parse_params(params, param_names(int(n_branches), bool(fit_c3)))
    poisson = _given_poisson(specs["poisson"], poisson)
    mk = experiment.markers
    no_markers = mk is None or experiment.marker_elements is None or experiment.marker_weights is None
    rec = experiment.recovery if no_markers else None  # shape data, when present, stay markers
    force_only = no_markers and rec is None
    t_r = float(prot.release_time)
    traj = sc.plate_trajectory()
    d = sc.mesh.dim
    if no_markers:
        geometry = MarkerGeometry(sc, np.zeros((0,), int), np.zeros((0, d + 1)), rec)
        # the recovered shape: the probe's last travel (a recovery travel), or none
        u_rec = jnp.zeros((0, d)) if rec is None else jnp.asarray(rec.travel[-1:]).reshape(1, 1)
        u_held = jnp.zeros_like(u_rec)  # unused: step 1 is skipped
        d_held = float(np.ravel(traj.position_np(t_r))[0])
        if poisson is None:
            what = "a force record" if rec is None else "a force record with a recovery travel"
            poisson = _assumed_poisson(specs["poisson"])
            warnings.warn(
                f"four-step route: {what} does not determine Poisson's ratio (the force fixes E_i G(nu), not nu): "
                f"assumed {poisson:g}, and the E_i scale with it; give it if known (poisson=, --fix poisson=)",
                IdentifiabilityWarning,
                stacklevel=3,
            )
    else:
        assert mk is not None
        if not np.any(mk.times < t_r):
            raise DataError(
                f"the four-step route needs a marker frame before the release at t = {t_r:g} s (the held shape)"
            )
        k_held = mk.frame_before(t_r)
        if mk.times[-1] <= t_r:
            raise DataError(
                f"the four-step route needs a marker frame after the release at t = {t_r:g} s (the recovered "
                f"shape); the last frame is at t = {mk.times[-1]:g} s"
            )
        geometry = MarkerGeometry(sc, np.asarray(experiment.marker_elements), np.asarray(experiment.marker_weights))
        u_held, u_rec = jnp.asarray(mk.displacements[k_held]), jnp.asarray(mk.displacements[-1])
        d_held = float(np.ravel(traj.position_np(mk.times[k_held]))[0])
    keep = np.asarray(experiment.t) < t_r  # the route uses the push and hold only
    t = np.asarray(experiment.t)[keep]
    if force_only and len(t) < 2 * int(n_branches) + bool(fit_c3) + 1:
        raise DataError(f"the four-step route needs force samples before the release at t = {t_r:g} s")
    data = FourStepData(
        t=jnp.asarray(t),
        force=jnp.asarray(np.asarray(experiment.force)[keep]),
        weight=jnp.ones(len(t)),
        u_held=u_held,
        u_rec=u_rec,
    )
    t_p = float(prot.push_time) if prot.push_time is not None else t_r
    setup = FourStepSetup(
        geometry=geometry,
        trajectory=traj,
        t_release=t_r,
        d_held=d_held,
        d_release=float(np.ravel(traj.position_np(t_r))[0]),
        # d'(t) at the data times (for c3's term): piecewise constant
        dv=jnp.asarray(traj.velocity_np(t).reshape(len(t), -1)[:, 0]),
        grid=np.geomspace(0.01 / t_r, 50.0 / max(t_p, 1e-12), rate_grid),
        combos=np.array(list(itertools.combinations(range(rate_grid), int(n_branches)))),
        n_branches=int(n_branches),
        fit_c3=bool(fit_c3),
        rate_margin=float(rate_margin),
        poisson=None if poisson is None else float(poisson),
        force_only=force_only,
        **_step_specs(specs, int(n_branches), bool(fit_c3), poisson is None),
    )
    return jax.jit(functools.partial(four_step, setup)), data


def _bounded(p: Param) -> bool:
    return not p.vary or p.min is not None or p.max is not None


def _given_poisson(p: Param, poisson: float | None) -> float | None:
    """Poisson's ratio taken as given: the ``poisson`` argument or a fixed ``params`` entry."""
    if not p.vary:
        if p.value is None:
            raise ValueError("params['poisson'] is fixed without a value")
        if poisson is not None and float(poisson) != p.value:
            raise ValueError(f"poisson={poisson} and params fix poisson at {p.value}: give one")
        poisson = p.value
    if poisson is not None and not POISSON_RANGE[0] < float(poisson) < POISSON_RANGE[1]:
        raise ValueError(f"poisson must lie in {POISSON_RANGE}, got {poisson}")
    if (
        poisson is not None
        and p.vary
        and ((p.min is not None and poisson < p.min) or (p.max is not None and poisson > p.max))
    ):
        raise ValueError(f"poisson={poisson} lies outside its bounds [{p.min}, {p.max}]")
    return None if poisson is None else float(poisson)


def _assumed_poisson(p: Param) -> float:
    """The Poisson's ratio a record without the held shape is fitted with: the initial
    value, else :data:`ASSUMED_POISSON` where the bounds allow it, else the middle of
    the bounds."""
    if p.value is not None:
        return p.value
    lo = POISSON_RANGE[0] if p.min is None else p.min
    hi = POISSON_RANGE[1] if p.max is None else p.max
    return ASSUMED_POISSON if lo <= ASSUMED_POISSON <= hi else 0.5 * (lo + hi)


def _step_specs(specs: Mapping[str, Param], N: int, fit_c3: bool, fit_poisson: bool) -> dict[str, Any]:
    """The :class:`FourStepSetup` fields of the fixed and bounded parameters."""
    out: dict[str, Any] = {"fixed": tuple(n for n, p in specs.items() if not p.vary)}
    for n in out["fixed"]:
        if specs[n].value is None:
            raise ValueError(f"params[{n!r}] is fixed without a value")
    if fit_poisson and _bounded(specs["poisson"]):
        out["poisson_spec"] = ParameterSpec.build(["poisson"], jnp.zeros(1), {"poisson": specs["poisson"]})
    names2 = [f"E{i + 1}" for i in range(N)] + [f"eta_force{i + 1}" for i in range(N)]
    names2 += ["c_parallel"] if fit_c3 else []
    if any(_bounded(specs[n]) for n in names2):
        if all(not specs[n].vary for n in names2):
            raise ValueError(f"the analytic route fits the force set: free at least one of {', '.join(names2)}")
        out["force_spec"] = ParameterSpec.build(names2, jnp.zeros(len(names2)), {n: specs[n] for n in names2})
    names4 = [specs[f"eta_deformation{i + 1}"] for i in range(N)]
    if any(_bounded(p) for p in names4):
        out["deformation_bounds"] = tuple(
            (p.value, p.value)
            if not p.vary
            else (0.0 if p.min is None else p.min, math.inf if p.max is None else p.max)
            for p in names4
        )
    return out


def estimate_analytic(experiment: Experiment, *, warn: bool = True, **kw: Any) -> tuple[FourStepResult, float]:
    """Run the four-step route on an experiment (keywords of
    :func:`four_step_estimator`); returns (result, wall seconds after JIT). Warns
    (:class:`IdentifiabilityWarning`) when step 2 is ill-conditioned or a parameter's
    relative standard error exceeds 0.5; raises :class:`rheojax.io.DataError` where
    the bounds of the deformation set cannot hold with step 3's Σc."""
    est, data = four_step_estimator(experiment, **kw)
    res = jax.block_until_ready(est(data))
    if not res.force_only and np.any(np.isnan(np.asarray(res.eta_deformation))):
        budget = float(res.sum_c - res.c3)
        raise DataError(
            f"four-step route, step 4: the bounds on eta_deformation_i cannot hold with their sum fixed by step 3 "
            f"(sum of eta_deformation_i = sum_c - c_parallel = {budget:.6g} Pa s): widen them, or fit by the FE route"
        )
    t0 = time.perf_counter()
    res = jax.block_until_ready(est(data))
    wall = time.perf_counter() - t0
    if warn:
        for w in four_step_warnings(res):
            warnings.warn(w, IdentifiabilityWarning, stacklevel=2)
    return res, wall


def four_step_warnings(res: FourStepResult) -> list[str]:
    out = []
    if res.force_only:
        out.append(
            "four-step route: a force record without marker frames does not determine the deformation set "
            "(eta_deformation_i): reported equal to the force set; add marker frames after the release "
            "(the recovery) to estimate it"
        )
    if float(res.cond) > 1e8:
        out.append(
            f"four-step route, step 2: the force set is poorly conditioned (correlation condition number "
            f"{float(res.cond):.3g}): relaxation times much longer than the record are not resolved"
        )
    for i in np.flatnonzero(np.asarray(res.unresolved)):
        tau = float(res.eta_force[i] / res.E[i])
        out.append(
            f"four-step route, step 2: branch {i + 1}'s relaxation time ({tau:.3g} s) lies beyond what the record "
            f"resolves (its rate may have stopped at the fit's bound), so eta_force{i + 1} is not determined (E{i + 1} "
            f"acts as a spring over a long relaxation, a dashpot over a fast one)"
        )
    for name, v, se in (
        [("poisson", res.poisson, res.se_poisson)]
        + [(f"E{i + 1}", res.E[i], res.se_E[i]) for i in range(len(res.E))]
        + [(f"eta_force{i + 1}", res.eta_force[i], res.se_eta_force[i]) for i in range(len(res.E))]
    ):
        if float(se) > 0.5 * abs(float(v)):
            out.append(f"four-step route: {name} is poorly determined (relative standard error {float(se / v):.2g})")
    return out
