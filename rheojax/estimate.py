r"""Parameter estimation: the paper's four-step analytic route and the FE route.

**Four-step route** (Wang & Hirai §III-C), jitted end to end:

1. Poisson's ratio γ from the held shape: in the quasi-static regime the held
   displacement is d(t) p̂(γ), so γ minimises |u_held - d_held L p̂(γ)| over the markers
   (L interpolates nodal fields at the markers; p̂ from one banded solve per γ).
2. Force set (E_i, η_i⁺ = c_i + α_i, optionally c3) from Eq. 5-6 with the geometry
   factor G(γ). For fixed relaxation rates the force is *linear* in the η_i, so a grid
   of rate combinations with linear least squares gives the start (variable
   projection) and Levenberg-Marquardt (optimistix) refines all parameters.
3. Σc from Eq. 7: the recovered shape is ρ L w(γ) with ρ = ∫F dt / (s G Σc); fitting ρ
   to the recovered frame gives Σc = (Σ_i E_i A_i + c3 d(t_r)) / ρ.
4. Deformation set η_i⁻: refit the force with the E_i (and c3) of step 2 and
   Σ η_i⁻ + c3 = Σc fixed (a softmax parametrisation keeps every η_i⁻ positive and the
   sum exact). Then c_i = (η_i⁺ + η_i⁻)/2 and α_i = (η_i⁺ - η_i⁻)/2 (Table I's columns).

Positivity is by reparametrisation (logs, softmax, a logistic map for γ), never by
clipping. Standard errors come from the Gauss-Newton Hessian of each step.

The route is an approximation: step 3 uses the *unswitched* identity and takes the last
recorded frame for u(∞). :func:`compare` measures its bias beside the FE route.

**FE route**: :func:`fit_fe` fits (γ, E_i, η_i⁺, η_i⁻[, c3]) by Levenberg-Marquardt on
the residuals of the full simulation (force curve and every marker frame), with the
Jacobian from forward-mode autodiff through diffrax (``diffrax.ForwardMode``).
"""

from __future__ import annotations

import itertools
import time
import warnings
from collections.abc import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from . import analytic
from .io import Experiment
from .material import PARAM_NAMES, Material
from .scenario import Scenario
from .simulate import simulate

__all__ = [
    "FourStepData",
    "FourStepResult",
    "four_step_estimator",
    "estimate_analytic",
    "FEFit",
    "fit_fe",
    "IdentifiabilityWarning",
    "gauss_newton_covariance",
    "initial_guess",
    "data_warnings",
    "four_step_warnings",
]

_GAMMA_LO, _GAMMA_HI = -0.9, 0.499


class IdentifiabilityWarning(UserWarning):
    """The data do not determine some parameter (combination)."""


def _gamma(s):
    return _GAMMA_LO + (_GAMMA_HI - _GAMMA_LO) * jax.nn.sigmoid(s)


def _gamma_inv(g):
    x = (g - _GAMMA_LO) / (_GAMMA_HI - _GAMMA_LO)
    return jnp.log(x) - jnp.log1p(-x)


def _rms(x, w=None):
    if w is None:
        return jnp.sqrt(jnp.mean(x**2))
    return jnp.sqrt(jnp.sum(w * x**2) / jnp.maximum(jnp.sum(w), 1.0))


def inv_information(H, xp=jnp):
    """Inverse of a Fisher information matrix that never hides an undetermined
    direction: eigenvalues are floored at 1e-16 of the largest (a pseudo-inverse would
    give such directions zero variance instead of a huge one)."""
    ev, V = xp.linalg.eigh(H)
    ev = xp.maximum(ev, ev[-1] * 1e-16 + 1e-300)
    return (V / ev) @ V.T


def gauss_newton_covariance(J: Float[Array, "n p"], residual: Float[Array, " n"]):
    """σ² (JᵀJ)⁻¹ with σ² = |r|² / (n - p); also the condition number of the
    diagonally normalised JᵀJ (= that of the parameters' correlation matrix)."""
    n, p = J.shape
    JtJ = J.T @ J
    sigma2 = jnp.sum(residual**2) / jnp.maximum(n - p, 1)
    d = jnp.sqrt(jnp.maximum(jnp.diag(JtJ), 1e-300))
    ev = jnp.linalg.eigvalsh(JtJ / jnp.outer(d, d))
    cond = ev[-1] / jnp.maximum(ev[0], ev[-1] * 1e-300)
    return sigma2 * inv_information(JtJ), cond


class FourStepData(eqx.Module):
    """The data the four-step route uses (batchable with ``jax.vmap``).

    Attributes:
        t, force: force record (s, N).
        weight: per-sample weights (1: the samples are the push/hold record, t < release).
        u_held: marker displacements in the last frame before release, (M, d).
        u_rec: marker displacements in the last frame, (M, d).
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
    of steps 1-2; ``cond``: condition number of step 2's JᵀJ.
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

    @property
    def c(self):
        return 0.5 * (self.eta_force + self.eta_deformation)

    @property
    def alpha(self):
        return 0.5 * (self.eta_force - self.eta_deformation)

    @property
    def material(self) -> Material:
        return Material(self.poisson, self.E, self.c, self.alpha, self.c3)

    def to_dict(self) -> dict:
        out = self.material.to_dict()
        out["sum_c"] = float(self.sum_c)
        out["losses"] = {f"step{k + 1}": float(v) for k, v in enumerate(np.asarray(self.losses))}
        se = {"poisson": float(self.se_poisson)}
        for i in range(len(self.E)):
            se[f"E{i + 1}"] = float(self.se_E[i])
            se[f"eta_force{i + 1}"] = float(self.se_eta_force[i])
        if float(self.c3) > 0 or float(self.se_c3) > 0:
            se["c3"] = float(self.se_c3)
        out["standard_errors"] = se
        out["force_set"] = [float(x) for x in self.eta_force]
        out["deformation_set"] = [float(x) for x in self.eta_deformation]
        return out


class _Geometry:
    """Marker interpolation and the scenario, for the analytic patterns."""

    def __init__(self, scenario: Scenario, nodes: np.ndarray, weights: np.ndarray):
        self.scenario, self.nodes, self.weights = scenario, np.asarray(nodes), np.asarray(weights)

    def at_markers(self, field):
        d = self.scenario.asm.dim
        f = field.reshape(-1, d)
        return jnp.einsum("mkd,mk->md", f[self.nodes], jnp.asarray(self.weights))

    def held(self, gamma):
        geo = analytic.geometry_factor(self.scenario, gamma, residual=False)
        return geo.G, self.at_markers(geo.p), geo.sign

    def residual_pattern(self, gamma):
        geo = analytic.geometry_factor(self.scenario, gamma)
        return self.at_markers(geo.w)


def _lm(fn, y0, args=None, rtol=1e-10, atol=1e-12, max_steps=256):
    sol = optx.least_squares(
        fn, optx.LevenbergMarquardt(rtol=rtol, atol=atol), y0, args, max_steps=max_steps, throw=False
    )
    return sol.value


def four_step_estimator(
    experiment: Experiment,
    *,
    n_branches: int = 2,
    fit_c3: bool = False,
    rate_grid: int = 24,
):
    """Build the jitted four-step estimator for an experiment's setup.

    Returns ``(estimate, data)``: ``estimate(data) -> FourStepResult`` is a pure,
    jitted function of :class:`FourStepData` (vmap it over batches of data sets), and
    ``data`` is the experiment's own data.
    """
    sc = experiment.scenario
    prot = sc.protocol
    if prot is None or not np.isfinite(prot.release_time):
        raise ValueError("the four-step route needs a push-hold-release protocol (a release)")
    if experiment.markers is None:
        raise ValueError("the four-step route needs marker frames (held and recovered shapes)")
    mk = experiment.markers
    t_r = float(prot.release_time)
    k_held = mk.frame_before(t_r)
    if mk.times[-1] <= t_r:
        raise ValueError("the four-step route needs a recovered frame after the release")
    traj = sc.constraint(sc.instrument).trajectory
    d_held = float(np.ravel(traj.position_np(mk.times[k_held]))[0])
    geom = _Geometry(sc, sc.mesh.elements[experiment.marker_elements], experiment.marker_weights)
    keep = np.asarray(experiment.t) < t_r  # the route uses the push and hold only
    t = np.asarray(experiment.t)[keep]
    data = FourStepData(
        t=jnp.asarray(t),
        force=jnp.asarray(np.asarray(experiment.force)[keep]),
        weight=jnp.ones(len(t)),
        u_held=jnp.asarray(mk.displacements[k_held]),
        u_rec=jnp.asarray(mk.displacements[-1]),
    )
    N = int(n_branches)
    t_p = float(prot.push_time) if prot.push_time is not None else t_r
    grid = np.geomspace(0.01 / t_r, 50.0 / max(t_p, 1e-12), rate_grid)
    combos = np.array(list(itertools.combinations(range(rate_grid), N)))
    # d'(t) at the data times (for c3's term): piecewise constant
    j = np.searchsorted(traj.times, t, side="right")
    dv = jnp.asarray(traj._slope[j, 0])
    d_rel = float(np.ravel(traj.position_np(t_r))[0])

    def estimate(data: FourStepData) -> FourStepResult:
        w = data.weight
        fscale = jnp.max(jnp.abs(data.force * w))
        uscale = jnp.maximum(jnp.max(jnp.abs(data.u_held)), 1e-30)

        # step 1: γ from the held shape
        def res1(s, _):
            _, Lp, _ = geom.held(_gamma(s))
            return ((data.u_held - d_held * Lp) / uscale).ravel()

        s_grid = _gamma_inv(jnp.array([0.05, 0.2, 0.35, 0.45]))
        costs = jax.vmap(lambda s: jnp.sum(res1(s, None) ** 2))(s_grid)
        s1 = _lm(res1, s_grid[jnp.argmin(costs)])
        gamma = _gamma(s1)
        G, _, sign = geom.held(gamma)
        loss1 = _rms(res1(s1, None)) * uscale
        J1 = jax.jacfwd(lambda s: res1(s, None))(s1)[:, None]
        cov1, _ = gauss_newton_covariance(J1, res1(s1, None))
        se_gamma = jnp.sqrt(cov1[0, 0]) * jax.grad(_gamma)(s1)

        # step 2: force set by variable projection on a rate grid, then LM
        def basis(rates):
            a, A = analytic.rate_response(rates, traj, data.t, t_r)
            return sign * G * rates * a, rates * A  # force per unit η, and ∫ E a per unit η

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

        rates_vp = _lm(lambda lr, _: projected(lr)[1] / fscale, theta0[:N], max_steps=200)
        coef_vp, _ = projected(rates_vp)
        ok = jnp.all(coef_vp > 0)
        theta_vp = jnp.concatenate([rates_vp, jnp.log(jnp.abs(coef_vp) + 1e-300)])
        theta2 = _lm(res2, jnp.where(ok, theta_vp, theta0), max_steps=200)
        r_f, eta_f = jnp.exp(theta2[:N]), jnp.exp(theta2[N : 2 * N])
        E = r_f * eta_f
        _, c3 = model2(theta2)
        loss2 = _rms(res2(theta2, None) * fscale / jnp.sqrt(jnp.maximum(w, 1e-300)) * (w > 0), w)
        # standard errors in (log E, log η, log c3)
        to_phys = lambda th: jnp.concatenate([th[:N] + th[N : 2 * N], th[N:]])  # log r + log η = log E
        J2 = jax.jacfwd(lambda ph: res2(_from_phys(ph, N), None))(to_phys(theta2))
        keep = w > 0
        cov2, cond2 = gauss_newton_covariance(J2 * keep[:, None], res2(theta2, None) * keep)
        se_log = jnp.sqrt(jnp.clip(jnp.diag(cov2), 0.0))
        se_E = E * se_log[:N]
        se_eta = eta_f * se_log[N : 2 * N]
        se_c3 = c3 * se_log[2 * N] if fit_c3 else jnp.zeros(())

        # step 3: Σc from Eq. 7 and the recovered frame
        Lw = geom.residual_pattern(gamma)
        rho = jnp.sum(Lw * data.u_rec) / jnp.sum(Lw * Lw)
        loss3 = _rms(data.u_rec - rho * Lw)
        _, IA = basis(r_f)
        sum_c = (jnp.sum(IA * eta_f) + c3 * d_rel) / rho

        # step 4: deformation set with E_i, c3 and Σc fixed
        budget = sum_c - c3

        def eta_def(phi):
            return budget * jax.nn.softmax(jnp.concatenate([phi, jnp.zeros(1)]))

        def res4(phi, _):
            eta = eta_def(phi)
            B, _ = basis(E / eta)
            return (B @ eta + c3 * sign * G * dv - data.force) * jnp.sqrt(w) / fscale

        if N > 1:
            phi0 = jnp.log(eta_f[:-1]) - jnp.log(eta_f[-1])
            phi = _lm(res4, phi0)
        else:
            phi = jnp.zeros(0)
        eta_d = eta_def(phi)
        loss4 = _rms(res4(phi, None) * fscale / jnp.sqrt(jnp.maximum(w, 1e-300)) * (w > 0), w)
        return FourStepResult(
            poisson=gamma, E=E, eta_force=eta_f, eta_deformation=eta_d, c3=c3, sum_c=sum_c, G=G, rho=rho,
            losses=jnp.stack([loss1, loss2, loss3, loss4]), se_poisson=se_gamma, se_E=se_E,
            se_eta_force=se_eta, se_c3=se_c3, cond=cond2,
        )

    return jax.jit(estimate), data


def _from_phys(ph, N):
    """(log E, log η, [log c3]) -> (log r, log η, [log c3])."""
    return jnp.concatenate([ph[:N] - ph[N : 2 * N], ph[N:]])


def estimate_analytic(experiment: Experiment, *, warn: bool = True, **kw) -> tuple[FourStepResult, float]:
    """Run the four-step route on an experiment; returns (result, wall seconds after
    JIT). Warns (:class:`IdentifiabilityWarning`) when step 2 is ill-conditioned or a
    parameter's relative standard error exceeds 0.5."""
    est, data = four_step_estimator(experiment, **kw)
    res = jax.block_until_ready(est(data))
    t0 = time.perf_counter()
    res = jax.block_until_ready(est(data))
    wall = time.perf_counter() - t0
    if warn:
        for w in four_step_warnings(res):
            warnings.warn(w, IdentifiabilityWarning, stacklevel=2)
    return res, wall


def four_step_warnings(res: FourStepResult) -> list[str]:
    out = []
    if float(res.cond) > 1e8:
        out.append(
            f"four-step route, step 2: the force set is poorly conditioned (correlation condition number "
            f"{float(res.cond):.3g}): relaxation times much longer than the record are not resolved"
        )
    for name, v, se in [("poisson", res.poisson, res.se_poisson)] + [
        (f"E{i + 1}", res.E[i], res.se_E[i]) for i in range(len(res.E))
    ] + [(f"eta_force{i + 1}", res.eta_force[i], res.se_eta_force[i]) for i in range(len(res.E))]:
        if float(se) > 0.5 * abs(float(v)):
            out.append(f"four-step route: {name} is poorly determined (relative standard error {float(se / v):.2g})")
    return out


def data_warnings(experiment: Experiment, n_branches: int = 2) -> list[str]:
    """What the experiment's data cannot determine, from their structure alone."""
    out = []
    mk = experiment.markers
    prot = experiment.scenario.protocol
    t_r = prot.release_time if prot is not None else np.inf
    if mk is None:
        out.append("no marker frames: Poisson's ratio and the deformation set are determined by the force alone "
                   "(Poisson's ratio only through the geometry factor; the deformation set not at all)")
        return out
    if not np.any((mk.times > 0) & (mk.times < t_r)):
        out.append("no marker frame before release: Poisson's ratio is determined only through the force")
    n_after = int(np.sum(mk.times > t_r))
    if n_after == 0:
        out.append("no marker frame after release: the deformation set is not determined")
    elif n_after == 1 and n_branches > 1:
        out.append(
            "only one recovered frame: it fixes one combination of the deformation set (mainly Σ η_i⁻), "
            "not each η_i⁻; record a recovery track to resolve them"
        )
    return out


# ---------------------------------------------------------------------------------------
# FE route
# ---------------------------------------------------------------------------------------


def _theta_to_material(theta, N, fit_c3, c3_fixed):
    gamma = _gamma(theta[0])
    E = jnp.exp(theta[1 : 1 + N])
    ef = jnp.exp(theta[1 + N : 1 + 2 * N])
    ed = jnp.exp(theta[1 + 2 * N : 1 + 3 * N])
    c3 = jnp.exp(theta[1 + 3 * N]) if fit_c3 else jnp.asarray(c3_fixed, float)
    return Material(gamma, E, 0.5 * (ef + ed), 0.5 * (ef - ed), c3)


def _material_to_theta(m: Material, fit_c3: bool):
    parts = [jnp.atleast_1d(_gamma_inv(m.poisson)), jnp.log(m.E), jnp.log(m.force_set), jnp.log(m.deformation_set)]
    if fit_c3:
        parts.append(jnp.atleast_1d(jnp.log(jnp.maximum(m.c3, 1e-3))))
    return jnp.concatenate(parts)


def _param_names(N, fit_c3):
    names = ["poisson"] + [f"E{i + 1}" for i in range(N)] + [f"eta_force{i + 1}" for i in range(N)]
    names += [f"eta_deformation{i + 1}" for i in range(N)]
    return names + (["c3"] if fit_c3 else [])


class FEFit(eqx.Module):
    """Result of :func:`fit_fe`.

    Attributes:
        material: the fitted parameters.
        theta: unconstrained parameters (logistic γ, logs of E_i, η_i⁺, η_i⁻[, c3]).
        names: parameter names, matching ``se`` and ``cov``.
        se: standard errors of the physical parameters (delta method).
        cov: covariance of ``theta`` (Gauss-Newton, noise variance per data group
            estimated from the residuals).
        cond: condition number of the parameters' correlation matrix (from the
            Gauss-Newton covariance): large means some combination is undetermined.
        information: share of each parameter's Fisher information from each data group
            (rows: parameters; columns: ``groups``).
        force_rms, shape_rms: RMS residuals of force (N) and markers (m).
        steps: Levenberg-Marquardt iterations; wall_s: seconds (incl. compilation).
    """

    material: Material
    theta: Array
    names: tuple[str, ...] = eqx.field(static=True)
    se: Array = None
    cov: Array = None
    cond: float = eqx.field(static=True, default=float("nan"))
    information: np.ndarray = None
    groups: tuple[str, ...] = eqx.field(static=True, default=())
    force_rms: float = eqx.field(static=True, default=float("nan"))
    shape_rms: float = eqx.field(static=True, default=float("nan"))
    steps: int = eqx.field(static=True, default=0)
    wall_s: float = eqx.field(static=True, default=float("nan"))
    warnings: tuple[str, ...] = eqx.field(static=True, default=())

    def to_dict(self) -> dict:
        out = self.material.to_dict()
        out["standard_errors"] = {n: float(s) for n, s in zip(self.names, np.asarray(self.se))}
        out["losses"] = {"force_rms_N": self.force_rms, "shape_rms_m": self.shape_rms}
        out["condition_number"] = self.cond
        out["warnings"] = list(self.warnings)
        return out


class FEResiduals:
    """Residuals of the FE simulation against an experiment (force curve and every
    marker frame after t = 0), normalised per data group so that each group has
    comparable weight; a pure function of the unconstrained parameters."""

    def __init__(self, experiment: Experiment, *, mode: str | None = None, n_branches: int = 2,
                 fit_c3: bool = False, c3: float = 0.0, force_weight: float = 1.0, marker_weight: float = 1.0,
                 rtol: float | None = None, adjoint: diffrax.AbstractAdjoint | None = None):
        sc = experiment.scenario
        frames = experiment.markers.times if experiment.markers is not None else np.zeros(0)
        ts = np.unique(np.r_[experiment.t, frames])
        kw = dict(ts=ts)
        if mode is not None:
            kw["mode"] = mode
        if rtol is not None:
            kw["rtol"] = rtol
        self.scenario = sc.replace(**kw)
        all_ts = np.asarray(self.scenario.ts)
        self.fi = np.searchsorted(all_ts, experiment.t, side="right") - 1
        self.N, self.fit_c3, self.c3 = int(n_branches), bool(fit_c3), float(c3)
        self.force = jnp.asarray(experiment.force)
        self.fscale = float(np.max(np.abs(experiment.force)))
        self.groups = ["force"]
        self.markers = experiment.markers
        self.adjoint = adjoint if adjoint is not None else diffrax.ForwardMode()
        if experiment.markers is not None:
            mk = experiment.markers
            self.ui = np.searchsorted(all_ts, mk.times[1:], side="right") - 1
            self.mnodes = sc.mesh.elements[experiment.marker_elements]
            self.mw = jnp.asarray(experiment.marker_weights)
            self.udata = jnp.asarray(mk.displacements[1:])
            self.uscale = float(max(np.max(np.abs(mk.displacements)), 1e-30))
            t_r = sc.protocol.release_time if sc.protocol is not None else np.inf
            self.frame_group = np.where(mk.times[1:] < t_r, 1, 2)
            self.groups += ["markers before release", "markers after release"]
        self.wf = np.sqrt(force_weight / len(experiment.t))
        self.wm = np.sqrt(marker_weight / max(1, 0 if experiment.markers is None else self.udata.size))

    def material(self, theta) -> Material:
        return _theta_to_material(theta, self.N, self.fit_c3, self.c3)

    def simulate(self, theta):
        return simulate(self.material(theta), self.scenario, adjoint=self.adjoint)

    def __call__(self, theta, args=None):
        res = self.simulate(theta)
        rf = (res.force[self.fi] - self.force) / self.fscale * self.wf
        if self.markers is None:
            return rf
        u = res.u[self.ui]  # (K, n, d)
        um = jnp.einsum("kmjd,mj->kmd", u[:, self.mnodes, :], self.mw)
        ru = (um - self.udata) / self.uscale * self.wm
        return jnp.concatenate([rf, ru.ravel()])

    def group_index(self) -> np.ndarray:
        g = [np.zeros(len(self.fi), dtype=int)]
        if self.markers is not None:
            M, d = self.udata.shape[1:]
            g.append(np.repeat(self.frame_group, M * d))
        return np.concatenate(g)


def _diagnostics(J, r, groups, group_names, names, theta, to_phys):
    """Covariance with a noise variance per data group, information shares, warnings."""
    J, r = np.asarray(J), np.asarray(r)
    p = J.shape[1]
    S = np.zeros(len(r))  # noise variance of each residual, estimated per data group
    for g in np.unique(groups):
        sel = groups == g
        S[sel] = max(np.sum(r[sel] ** 2) / max(sel.sum() - p * sel.sum() / len(r), 1.0), 1e-300)
    W = 1.0 / S
    H = J.T @ (W[:, None] * J)
    # the fit minimised |r|^2 with fixed group weights, not the W-weighted loss: the
    # covariance of that estimator is the sandwich B^-1 (J^T S J) B^-1, B = J^T J
    Binv = inv_information(J.T @ J, np)
    cov = Binv @ (J.T @ (S[:, None] * J)) @ Binv
    # identifiability: condition number of the diagonally normalised information matrix
    # (= that of the parameters' correlation matrix; scale-free)
    dh = np.sqrt(np.clip(np.diag(H), 1e-300, None))
    ev = np.linalg.eigvalsh(H / np.outer(dh, dh))
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    info = np.zeros((p, len(group_names)))
    for g in range(len(group_names)):
        sel = groups == g
        info[:, g] = np.sum((J[sel] ** 2) * W[sel, None], axis=0)
    info = info / np.maximum(info.sum(axis=1, keepdims=True), 1e-300)
    jac_phys = np.asarray(jax.jacfwd(to_phys)(theta))  # d phys / d theta (diagonal here)
    se = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jac_phys, cov, jac_phys), 0, None))
    return cov, se, cond, info


def initial_guess(experiment: Experiment, *, n_branches: int = 2, fit_c3: bool = False) -> Material:
    """Start for the FE route: γ and the force set from the four-step route (steps 1-2,
    exact in the quasi-static regime), the deformation set fitted to the recovery track
    with the closed-form quasi-static recovery (:func:`rheojax.analytic.recovery_scale`),
    which honours the switch and the finite record. Falls back to the four-step
    deformation set when there is no recovery track."""
    fs, _ = estimate_analytic(experiment, n_branches=n_branches, fit_c3=fit_c3, warn=False)
    m0 = fs.material
    mk = experiment.markers
    sc = experiment.scenario
    t_r = sc.protocol.release_time
    after = np.flatnonzero(mk.times > t_r)
    if len(after) < 1:
        return m0
    traj = sc.constraint(sc.instrument).trajectory
    geom = _Geometry(sc, sc.mesh.elements[experiment.marker_elements], experiment.marker_weights)
    Lp = geom.held(fs.poisson)[1]
    u_after = jnp.asarray(mk.displacements[after])
    scale = float(np.max(np.abs(mk.displacements)))
    t_sw = sc.switch_time

    def res(log_eta_d, _):
        m = Material(fs.poisson, fs.E, 0.5 * (fs.eta_force + jnp.exp(log_eta_d)),
                     0.5 * (fs.eta_force - jnp.exp(log_eta_d)), fs.c3)
        beta = analytic.recovery_scale(m, traj, t_r, mk.times[after], t_sw)
        return ((beta[:, None, None] * Lp[None] - u_after) / scale).ravel()

    x0 = jnp.log(jnp.minimum(fs.eta_deformation, 0.999 * fs.eta_force))
    x = jax.jit(lambda x0: _lm(res, x0))(x0)
    if not np.all(np.isfinite(np.asarray(x))):
        return m0
    eta_d = jnp.exp(x)
    return Material(fs.poisson, fs.E, 0.5 * (fs.eta_force + eta_d), 0.5 * (fs.eta_force - eta_d), fs.c3)


def fit_fe(
    experiment: Experiment,
    init: Material | None = None,
    *,
    mode: str | None = None,
    n_branches: int = 2,
    fit_c3: bool = False,
    force_weight: float = 1.0,
    marker_weight: float = 1.0,
    rtol: float | None = None,
    max_steps: int = 60,
    verbose: bool = False,
) -> FEFit:
    """Fit (γ, E_i, η_i⁺ = c_i + α_i, η_i⁻ = c_i - α_i[, c3]) by Levenberg-Marquardt on
    the residuals of the full FE simulation (force and all marker frames), with the
    scenario's switching criterion. ``init`` defaults to the four-step estimate.

    Which data determine which parameters (reported in ``FEFit.information``): the
    held shape fixes γ; the force curve fixes E_i and the force set η_i⁺ (and c3); the
    recovery fixes the deformation set η_i⁻ -- a single recovered frame only fixes one
    combination of them (mainly Σ η_i⁻), a recovery track resolves each.
    """
    t0 = time.perf_counter()
    warns = []
    if init is None:
        init = initial_guess(experiment, n_branches=n_branches, fit_c3=fit_c3)
    if init.n_branches != n_branches:
        raise ValueError(f"init has {init.n_branches} branches, n_branches={n_branches}")
    resid = FEResiduals(experiment, mode=mode, n_branches=n_branches, fit_c3=fit_c3, c3=float(init.c3),
                        force_weight=force_weight, marker_weight=marker_weight, rtol=rtol)
    theta0 = _material_to_theta(init, fit_c3)
    solver = optx.LevenbergMarquardt(rtol=1e-7, atol=1e-9, verbose=bool(verbose))
    fn = eqx.filter_jit(lambda th, args: resid(th, args))
    sol = optx.least_squares(fn, solver, theta0, max_steps=max_steps, throw=False)
    theta = sol.value
    r = np.asarray(fn(theta, None))
    J = jax.jit(jax.jacfwd(lambda th: resid(th)))(theta)
    names = _param_names(n_branches, fit_c3)

    def to_phys(th):
        m = _theta_to_material(th, n_branches, fit_c3, float(init.c3))
        parts = [jnp.atleast_1d(m.poisson), m.E, m.force_set, m.deformation_set]
        if fit_c3:
            parts.append(jnp.atleast_1d(m.c3))
        return jnp.concatenate(parts)

    groups = resid.group_index()
    cov, se, cond, info = _diagnostics(J, r, groups, resid.groups, names, theta, to_phys)
    phys = np.asarray(to_phys(theta))
    rel = se / np.maximum(np.abs(phys), 1e-300)
    for n, rr in zip(names, rel):
        if rr > 0.5:
            warns.append(f"{n} is poorly determined by these data (relative standard error {rr:.2g})")
    if cond > 1e8:
        warns.append(f"the parameters are strongly correlated: condition number of their correlation matrix {cond:.3g}")
    mk = experiment.markers
    warns += data_warnings(experiment, n_branches)
    for w in warns:
        warnings.warn(w, IdentifiabilityWarning, stacklevel=2)
    f_n = len(resid.fi)
    force_rms = float(np.sqrt(np.mean((r[:f_n] / resid.wf * resid.fscale) ** 2)))
    shape_rms = float(np.sqrt(np.mean((r[f_n:] / resid.wm * resid.uscale) ** 2))) if mk is not None else float("nan")
    return FEFit(
        material=resid.material(theta), theta=theta, names=tuple(names), se=jnp.asarray(se), cov=jnp.asarray(cov),
        cond=cond, information=info, groups=tuple(resid.groups), force_rms=force_rms, shape_rms=shape_rms,
        steps=int(sol.stats["num_steps"]), wall_s=time.perf_counter() - t0, warnings=tuple(warns),
    )
