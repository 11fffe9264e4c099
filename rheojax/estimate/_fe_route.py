r"""Parameter estimation by the FE route, and the data both routes need.

:func:`fit_fe` fits (γ, E_i, η_i⁺ = c_i + α_i, η_i⁻ = c_i - α_i[, c3]) by
Levenberg-Marquardt on the residuals of the full simulation (force curve and every
marker frame), with the Jacobian from forward-mode autodiff through diffrax
(``diffrax.ForwardMode``) and the scenario's switching criterion. Its start is the
four-step route's estimate (:mod:`rheojax.fourstep`, the paper's analytic route, whose
names this module re-exports), with the deformation set refitted to the recovery track
(:func:`initial_guess`). Uncertainty: :mod:`rheojax.uncertainty`.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from ..fe._kinematics import Finite
from ..io._experiment import Experiment, right_limit_index
from ..sim._material import Heterogeneous, Material
from ..sim._modes import AbstractMode, QuasiStatic
from ..sim._result import Result
from ..sim._simulate import reverse_adjoint, simulate
from . import _analytic as analytic
from ._fourstep import (
    FourStepData,
    FourStepResult,
    MarkerGeometry,
    estimate_analytic,
    four_step_estimator,
    four_step_warnings,
    least_squares,
    logit_from_poisson,
    poisson_from_logit,
)
from ._optimize import minimize
from ._uncertainty import IdentifiabilityWarning, gauss_newton_covariance, grouped_sandwich

__all__ = [
    "FourStepData",
    "FourStepResult",
    "four_step_estimator",
    "estimate_analytic",
    "four_step_warnings",
    "FEFit",
    "FEResiduals",
    "FELoss",
    "JointResiduals",
    "fe_loss",
    "fit_fe",
    "IdentifiabilityWarning",
    "gauss_newton_covariance",
    "initial_guess",
    "data_warnings",
    "material_to_theta",
    "theta_to_material",
    "group_theta",
    "physical_parameters",
    "param_names",
]


def data_warnings(experiment: Experiment, n_branches: int = 2) -> list[str]:
    """What the experiment's data cannot determine, from their structure alone."""
    out = []
    mk = experiment.markers
    prot = experiment.scenario.protocol
    t_r = prot.release_time if prot is not None else np.inf
    if mk is None:
        out.append(
            "no marker frames: Poisson's ratio and the deformation set are determined by the force alone "
            "(Poisson's ratio only through the geometry factor; the deformation set not at all)"
        )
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


def theta_to_material(theta: Float[Array, " p"], N: int, fit_c3: bool, c3_fixed: float) -> Material:
    gamma = poisson_from_logit(theta[0])
    E = jnp.exp(theta[1 : 1 + N])
    ef = jnp.exp(theta[1 + N : 1 + 2 * N])
    ed = jnp.exp(theta[1 + 2 * N : 1 + 3 * N])
    c3 = jnp.exp(theta[1 + 3 * N]) if fit_c3 else jnp.asarray(c3_fixed, float)
    return Material(gamma, E, 0.5 * (ef + ed), 0.5 * (ef - ed), c3)


def group_theta(
    theta: Float[Array, " p"], N: int, fit_c3: bool, c3_fixed: Float[ArrayLike, " G"], groups: Sequence[int]
) -> Heterogeneous:
    """The heterogeneous body of the unconstrained parameters: ``theta`` holds one
    block of :func:`theta_to_material`'s layout per group, group after group."""
    G = int(np.shape(c3_fixed)[0])
    blocks = jnp.reshape(theta, (G, -1))
    mats = jax.vmap(lambda t, c3: theta_to_material(t, N, fit_c3, c3))(blocks, jnp.asarray(c3_fixed, float))
    return Heterogeneous(mats, groups)


def material_to_theta(m: Material | Heterogeneous, fit_c3: bool) -> Float[Array, " p"]:
    """The unconstrained parameters of ``m`` (a Heterogeneous body: one block per group)."""
    if isinstance(m, Heterogeneous):
        return jnp.concatenate([material_to_theta(m.group(k), fit_c3) for k in range(m.n_groups)])
    parts = [
        jnp.atleast_1d(logit_from_poisson(m.poisson)),
        jnp.log(m.E),
        jnp.log(m.force_set),
        jnp.log(m.deformation_set),
    ]
    if fit_c3:
        parts.append(jnp.atleast_1d(jnp.log(jnp.maximum(m.c3, 1e-3))))
    return jnp.concatenate(parts)


def physical_parameters(m: Material | Heterogeneous, fit_c3: bool) -> Float[Array, " p"]:
    """The fitted physical parameters in :func:`param_names`' order: (γ, E_i, η_i⁺,
    η_i⁻[, c3]), group after group for a heterogeneous body."""
    if isinstance(m, Heterogeneous):
        return jnp.concatenate([physical_parameters(m.group(k), fit_c3) for k in range(m.n_groups)])
    parts = [jnp.atleast_1d(m.poisson), m.E, m.force_set, m.deformation_set]
    if fit_c3:
        parts.append(jnp.atleast_1d(m.c3))
    return jnp.concatenate(parts)


def param_names(N: int, fit_c3: bool, n_groups: int | None = None) -> list[str]:
    """Names of the physical parameters; with ``n_groups`` (a heterogeneous body) each
    group's set, named ``"E1[0]"`` etc."""
    names = ["poisson"] + [f"E{i + 1}" for i in range(N)] + [f"eta_force{i + 1}" for i in range(N)]
    names += [f"eta_deformation{i + 1}" for i in range(N)]
    names += ["c3"] if fit_c3 else []
    if n_groups is None:
        return names
    return [f"{n}[{k}]" for k in range(n_groups) for n in names]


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
        steps: iterations (Levenberg-Marquardt, or the optax optimiser's); wall_s:
            seconds (incl. compilation).
        history: the loss ½ Σ r² at every iteration (optax optimisers; None for
            Levenberg-Marquardt).
    """

    material: Material | Heterogeneous
    theta: Array
    names: tuple[str, ...] = eqx.field(static=True)
    se: Array | None = None
    cov: Array | None = None
    cond: float = eqx.field(static=True, default=float("nan"))
    information: np.ndarray | None = None
    groups: tuple[str, ...] = eqx.field(static=True, default=())
    force_rms: float = eqx.field(static=True, default=float("nan"))
    shape_rms: float = eqx.field(static=True, default=float("nan"))
    steps: int = eqx.field(static=True, default=0)
    wall_s: float = eqx.field(static=True, default=float("nan"))
    warnings: tuple[str, ...] = eqx.field(static=True, default=())
    history: np.ndarray | None = None

    def to_dict(self) -> dict:
        out: dict[str, Any] = dict(self.material.to_dict())
        out["standard_errors"] = {n: float(s) for n, s in zip(self.names, np.asarray(self.se))}
        out["losses"] = {"force_rms_N": self.force_rms, "shape_rms_m": self.shape_rms}
        out["condition_number"] = self.cond
        out["warnings"] = list(self.warnings)
        return out


FAILED_RESIDUAL = 1e3
"""Residual given to every datum where the simulation of a trial parameter set fails
(the normalised residuals of a fair fit are O(0.01-1))."""


class FEResiduals:
    """Residuals of the FE simulation against an experiment (force curve and every
    marker frame after t = 0), normalised per data group so that each group has
    comparable weight; a pure function of the unconstrained parameters."""

    def __init__(
        self,
        experiment: Experiment,
        *,
        mode: AbstractMode | None = None,
        n_branches: int = 2,
        fit_c3: bool = False,
        c3: float = 0.0,
        force_weight: float = 1.0,
        marker_weight: float = 1.0,
        rtol: float | None = None,
        adjoint: diffrax.AbstractAdjoint | None = None,
        poisson: float | None = None,
        groups: Sequence[int] | None = None,
    ):
        sc = experiment.scenario
        if poisson is not None:  # "auto" volumetric: decided once, from the initial ν
            sc = sc.pin_volumetric(poisson)
        frames = experiment.markers.times if experiment.markers is not None else np.zeros(0)
        ts = np.unique(np.r_[experiment.t, frames])
        kw: dict[str, Any] = dict(ts=ts)
        if mode is not None:
            kw["mode"] = mode
        if rtol is not None:
            kw["rtol"] = rtol
        if isinstance(sc.body.kinematics, Finite) and isinstance(kw.get("mode", sc.mode), QuasiStatic):
            # a trial that inverts elements is rejected step after step: let it fail
            # after 2,048 steps, not 16,384 (a good run takes tens)
            kw["max_steps"] = min(sc.options.max_steps, 2048)
        self.scenario = sc.replace(**kw)
        all_ts = np.asarray(self.scenario.ts)
        self.fi = right_limit_index(all_ts, experiment.t)
        self.N, self.fit_c3 = int(n_branches), bool(fit_c3)
        self.groups_of_elements = None if groups is None else tuple(int(k) for k in np.asarray(groups))
        if self.groups_of_elements is None:
            self.c3 = float(c3)
        else:  # one fixed c3 per group
            self.c3 = np.broadcast_to(np.asarray(c3, float), (max(self.groups_of_elements) + 1,)).copy()
        self.force = jnp.asarray(experiment.force)
        self.fscale = float(np.max(np.abs(experiment.force)))
        self.groups = ["force"]
        self.markers = experiment.markers
        self.adjoint = adjoint if adjoint is not None else diffrax.ForwardMode()
        if experiment.markers is not None:
            mk = experiment.markers
            self.ui = right_limit_index(all_ts, mk.times[1:])
            self.experiment = experiment
            self.udata = jnp.asarray(mk.displacements[1:])
            self.uscale = float(max(np.max(np.abs(mk.displacements)), 1e-30))
            t_r = sc.protocol.release_time if sc.protocol is not None else np.inf
            self.frame_group = np.where(mk.times[1:] < t_r, 1, 2)
            self.groups += ["markers before release", "markers after release"]
        self.wf = np.sqrt(force_weight / len(experiment.t))
        self.wm = np.sqrt(marker_weight / max(1, 0 if experiment.markers is None else self.udata.size))

    def material(self, theta: Float[Array, " p"]) -> Material | Heterogeneous:
        if self.groups_of_elements is not None:
            return group_theta(theta, self.N, self.fit_c3, self.c3, self.groups_of_elements)
        return theta_to_material(theta, self.N, self.fit_c3, float(self.c3))

    def simulate(self, theta: Float[Array, " p"], throw: bool = True) -> Result:
        return simulate(self.material(theta), self.scenario, adjoint=self.adjoint, throw=throw)

    def __call__(self, theta: Float[Array, " p"], args: Any = None) -> Float[Array, " r"]:
        # A trial parameter set the simulation cannot run (e.g. one that would invert
        # elements at finite strain) must not end the fit: its residuals are made
        # large, so the optimiser rejects the step and shrinks its trust region.
        res = self.simulate(theta, throw=False)
        rf = (res.force[self.fi] - self.force) / self.fscale * self.wf
        if self.markers is None:
            r = rf
        else:
            um = self.experiment.interpolate(res.u[self.ui])  # (K, M, d)
            ru = (um - self.udata) / self.uscale * self.wm
            r = jnp.concatenate([rf, ru.ravel()])
        failed = (res.num_steps >= self.scenario.options.max_steps) | ~jnp.all(jnp.isfinite(r))
        safe = jnp.where(failed, 0.0, r)  # double where: no NaN in the derivative
        return jnp.where(failed, FAILED_RESIDUAL, safe)

    def group_index(self) -> np.ndarray:
        g = [np.zeros(len(self.fi), dtype=int)]
        if self.markers is not None:
            M, d = self.udata.shape[1:]
            g.append(np.repeat(self.frame_group, M * d))
        return np.concatenate(g)


class JointResiduals:
    """The residuals of several experiments that share one parameter set (a joint
    fit: e.g. two push speeds, or a flat and a semicircle test), concatenated; each
    experiment's data groups stay groups of their own."""

    def __init__(self, parts: Sequence[FEResiduals], labels: Sequence[str] | None = None):
        if not parts:
            raise ValueError("a joint fit needs at least one experiment")
        self.parts = tuple(parts)
        if labels is None:
            labels = [f"experiment {k + 1}" for k in range(len(parts))]
        if len(parts) == 1:
            self.groups = list(parts[0].groups)
        else:
            self.groups = [f"{lab}: {g}" for lab, p in zip(labels, parts) for g in p.groups]

    def material(self, theta: Float[Array, " p"]) -> Material | Heterogeneous:
        return self.parts[0].material(theta)

    def __call__(self, theta: Float[Array, " p"], args: Any = None) -> Float[Array, " r"]:
        return jnp.concatenate([p(theta, args) for p in self.parts])

    def group_index(self) -> np.ndarray:
        out, off = [], 0
        for p in self.parts:
            out.append(p.group_index() + off)
            off += len(p.groups)
        return np.concatenate(out)

    def rms(self, r: np.ndarray) -> tuple[float, float]:
        """RMS force residual (N) and marker residual (m), over all experiments."""
        f2, nf, u2, nu, k = 0.0, 0, 0.0, 0, 0
        for p in self.parts:
            n_f = len(p.fi)
            rf = r[k : k + n_f] / p.wf * p.fscale
            f2, nf = f2 + float(np.sum(rf**2)), nf + n_f
            k += n_f
            if p.markers is not None:
                n_u = int(p.udata.size)
                ru = r[k : k + n_u] / p.wm * p.uscale
                u2, nu = u2 + float(np.sum(ru**2)), nu + n_u
                k += n_u
        return float(np.sqrt(f2 / max(nf, 1))), (float(np.sqrt(u2 / nu)) if nu else float("nan"))


class FELoss(eqx.Module):
    """½ Σ r² of :class:`JointResiduals`: a scalar loss of the unconstrained parameters
    for gradient-based optimisers (reverse-mode gradients through the simulations)."""

    residuals: JointResiduals = eqx.field(static=True)

    def __call__(self, theta: Float[Array, " p"]) -> Float[Array, ""]:
        r = self.residuals(theta)
        return 0.5 * jnp.sum(r * r)


def fe_loss(
    experiments: Experiment | Sequence[Experiment],
    *,
    n_branches: int = 2,
    fit_c3: bool = False,
    c3: float = 0.0,
    poisson: float | None = None,
    **kw: Any,
) -> FELoss:
    """The FE route's loss over one or several experiments sharing one material, as a
    function ``theta -> scalar`` (:func:`material_to_theta` maps a Material to theta);
    ``jax.grad`` of it differentiates through every simulation (reverse mode; with
    ``adjoint=diffrax.ForwardMode()`` wrap it in :func:`rheojax.optimize.forward_gradient`).
    ``kw`` as for :class:`FEResiduals` (mode, weights, rtol, groups)."""
    exps = [experiments] if isinstance(experiments, Experiment) else list(experiments)
    adjoint = kw.pop("adjoint", None)
    parts = [
        FEResiduals(
            e,
            n_branches=n_branches,
            fit_c3=fit_c3,
            c3=c3,
            poisson=poisson,
            adjoint=reverse_adjoint(e.scenario) if adjoint is None else adjoint,
            **kw,
        )
        for e in exps
    ]
    return FELoss(JointResiduals(parts))


def initial_guess(experiment: Experiment, *, n_branches: int = 2, fit_c3: bool = False) -> Material:
    """Start for the FE route: γ and the force set from the four-step route (steps 1-2,
    exact in the quasi-static regime), the deformation set fitted to the recovery track
    with the closed-form quasi-static recovery (:func:`rheojax.analytic.recovery_scale`),
    which honours the switch and the finite record. Falls back to the four-step
    deformation set when there is no recovery track."""
    fs, _ = estimate_analytic(experiment, n_branches=n_branches, fit_c3=fit_c3, warn=False)
    m0 = fs.material
    mk = experiment.require_markers()
    sc = experiment.scenario
    t_r = experiment.release_time
    after = np.flatnonzero(mk.times > t_r)
    if len(after) < 1:
        return m0
    traj = sc.plate_trajectory()
    geom = MarkerGeometry(sc, np.asarray(experiment.marker_elements), np.asarray(experiment.marker_weights))
    Lp = geom.held(fs.poisson)[1]
    u_after = jnp.asarray(mk.displacements[after])
    scale = float(np.max(np.abs(mk.displacements)))
    t_sw = sc.switch_time

    def res(log_eta_d, _):
        m = Material(
            fs.poisson,
            fs.E,
            0.5 * (fs.eta_force + jnp.exp(log_eta_d)),
            0.5 * (fs.eta_force - jnp.exp(log_eta_d)),
            fs.c3,
        )
        beta = analytic.recovery_scale(m, traj, t_r, mk.times[after], t_sw)
        return ((beta[:, None, None] * Lp[None] - u_after) / scale).ravel()

    x0 = jnp.log(jnp.minimum(fs.eta_deformation, 0.999 * fs.eta_force))
    x = jax.jit(lambda x0: least_squares(res, x0))(x0)
    if not np.all(np.isfinite(np.asarray(x))):
        return m0
    eta_d = jnp.exp(x)
    return Material(fs.poisson, fs.E, 0.5 * (fs.eta_force + eta_d), 0.5 * (fs.eta_force - eta_d), fs.c3)


def fit_fe(
    experiment: Experiment | Sequence[Experiment],
    init: Material | Heterogeneous | None = None,
    *,
    mode: AbstractMode | None = None,
    n_branches: int = 2,
    fit_c3: bool = False,
    force_weight: float = 1.0,
    marker_weight: float = 1.0,
    rtol: float | None = None,
    max_steps: int = 60,
    verbose: bool = False,
    optimizer: optax.GradientTransformation | None = None,
    labels: Sequence[str] | None = None,
    groups: Sequence[int] | None = None,
    forward_mode: bool = True,
) -> FEFit:
    """Fit (γ, E_i, η_i⁺ = c_i + α_i, η_i⁻ = c_i - α_i[, c3]) by Levenberg-Marquardt on
    the residuals of the full FE simulation (force and all marker frames), with the
    scenario's switching criterion. ``init`` defaults to the four-step estimate.

    Which data determine which parameters (reported in ``FEFit.information``): the
    held shape fixes γ; the force curve fixes E_i and the force set η_i⁺ (and c3); the
    recovery fixes the deformation set η_i⁻ -- a single recovered frame only fixes one
    combination of them (mainly Σ η_i⁻), a recovery track resolves each.

    Several experiments (a sequence) are fitted jointly: one material for all, their
    residuals concatenated (``labels`` name them in ``FEFit.groups``); ``init``
    defaults to the first one's four-step estimate.

    ``optimizer``: an optax optimiser (e.g. ``optax.lbfgs()``) to minimise ½ Σ r² with
    gradients instead of Levenberg-Marquardt (:func:`rheojax.optimize.minimize`, at most
    ``max_steps`` iterations; ``FEFit.history`` holds the loss history). The gradients
    are taken in forward mode (``forward_mode=True``: one tangent per parameter, like
    the Levenberg-Marquardt Jacobian; for these few parameters it compiles several
    times faster than reverse mode) or in reverse mode through every simulation.

    A heterogeneous body (one material per element group, finite kinematics): pass
    ``init`` as a :class:`rheojax.Heterogeneous`, or ``groups`` (the group of each
    element) to start every group at the four-step estimate. Every group's parameters
    are fitted (names ``"E1[k]"`` for group k); the marker tracks are what tell the
    groups apart, as the force alone sees only their combined response.
    """
    t0 = time.perf_counter()
    warns = []
    exps = [experiment] if isinstance(experiment, Experiment) else list(experiment)
    if not exps or not all(isinstance(e, Experiment) for e in exps):
        raise TypeError("fit_fe takes an Experiment or a sequence of Experiments")
    if isinstance(init, Heterogeneous):
        if groups is not None and tuple(int(k) for k in np.asarray(groups)) != init.groups:
            raise ValueError("groups differs from init.groups; give one of them")
        groups = init.groups
    n_groups = None if groups is None else int(np.max(np.asarray(groups))) + 1
    for e in exps:
        e.require_force("fe", len(param_names(n_branches, fit_c3, n_groups)))
    if init is None:
        init = initial_guess(exps[0], n_branches=n_branches, fit_c3=fit_c3)
    if groups is not None and isinstance(init, Material):
        assert n_groups is not None
        init = Heterogeneous([init] * n_groups, groups)
    if init.n_branches != n_branches:
        raise ValueError(f"init has {init.n_branches} branches, n_branches={n_branches}")
    base = init.materials if isinstance(init, Heterogeneous) else init
    common: dict[str, Any] = dict(
        mode=mode,
        n_branches=n_branches,
        fit_c3=fit_c3,
        c3=np.asarray(base.c3) if groups is not None else float(base.c3),
        force_weight=force_weight,
        marker_weight=marker_weight,
        rtol=rtol,
        poisson=float(np.max(np.asarray(base.poisson))),
        groups=groups,
    )
    resid = JointResiduals([FEResiduals(e, **common) for e in exps], labels)
    theta0 = material_to_theta(init, fit_c3)
    solver = optx.LevenbergMarquardt(rtol=1e-7, atol=1e-9, verbose=bool(verbose))
    fn = eqx.filter_jit(lambda th, args: resid(th, args))
    if np.all(np.asarray(fn(theta0, None)) == FAILED_RESIDUAL):
        # The simulation cannot run from the start (e.g. a deformation set so fast
        # that the finite-strain quasi-static integrator hits its step limit): start
        # the deformation set at the force set (no dual-moduli difference), which is
        # as slow as the loading the data show.
        N = n_branches
        blocks = jnp.reshape(theta0, (n_groups or 1, -1))
        theta0 = blocks.at[:, 1 + 2 * N : 1 + 3 * N].set(blocks[:, 1 + N : 1 + 2 * N]).ravel()
        msg = "FE route: the simulation fails from the initial parameters; the deformation set starts at the force set"
        warns.append(msg)
        if np.all(np.asarray(fn(theta0, None)) == FAILED_RESIDUAL):
            raise RuntimeError(
                "FE route: the simulation fails from the initial parameters (step limit reached or non-finite "
                f"results: {resid.material(theta0).to_dict()}); pass `init`"
            )
    history = None
    if optimizer is None:
        sol = optx.least_squares(fn, solver, theta0, max_steps=max_steps, throw=False)
        theta, n_iter = sol.value, int(sol.stats["num_steps"])
        if sol.result != optx.RESULTS.successful:
            warns.append(f"FE route (Levenberg-Marquardt): stopped after {n_iter} iterations without converging")
    else:
        if forward_mode:  # the residuals' own (forward-mode) adjoint
            loss = FELoss(resid)
        else:
            loss = FELoss(JointResiduals([FEResiduals(e, adjoint=reverse_adjoint(e.scenario), **common) for e in exps]))
        run = minimize(loss, theta0, optimizer, steps=max_steps, progress=verbose or None, forward_mode=forward_mode)
        theta, n_iter, history = run.theta, run.steps, run.history
        if not run.converged:
            warns.append(f"FE route ({type(optimizer).__name__}): stopped after {run.steps} iterations ({run.reason})")
    r = np.asarray(fn(theta, None))
    J = jax.jit(jax.jacfwd(lambda th: resid(th)))(theta)  # forward mode: the residuals' own adjoint
    names = param_names(n_branches, fit_c3, n_groups)

    def to_phys(th):
        return physical_parameters(resid.material(th), fit_c3)

    data_groups = resid.group_index()
    cov, se, cond, info = grouped_sandwich(J, r, data_groups, len(resid.groups), theta, to_phys)
    phys = np.asarray(to_phys(theta))
    rel = se / np.maximum(np.abs(phys), 1e-300)
    for n, rr in zip(names, rel):
        if rr > 0.5:
            warns.append(f"{n} is poorly determined by these data (relative standard error {rr:.2g})")
    if cond > 1e8:
        warns.append(f"the parameters are strongly correlated: condition number of their correlation matrix {cond:.3g}")
    if len(exps) == 1:
        warns += data_warnings(exps[0], n_branches)
    for w in warns:
        warnings.warn(w, IdentifiabilityWarning, stacklevel=2)
    force_rms, shape_rms = resid.rms(r)
    return FEFit(
        material=resid.material(theta),
        theta=theta,
        names=tuple(names),
        se=jnp.asarray(se),
        cov=jnp.asarray(cov),
        cond=cond,
        information=info,
        groups=tuple(resid.groups),
        force_rms=force_rms,
        shape_rms=shape_rms,
        steps=n_iter,
        wall_s=time.perf_counter() - t0,
        warnings=tuple(warns),
        history=history,
    )
