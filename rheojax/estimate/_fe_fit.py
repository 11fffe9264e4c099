r"""Parameter estimation by the FE route: :func:`fit_fe` fits (γ, E_i, η_i⁺ = c_i + α_i,
η_i⁻ = c_i - α_i[, c3]) by Levenberg-Marquardt (or an optax optimiser) on the residuals of
the full simulation (force curve and every marker frame, :mod:`rheojax.estimate._fe_residuals`),
with the Jacobian from forward-mode autodiff through diffrax (``diffrax.ForwardMode``) and
the scenario's switching criterion. Its start is the four-step route's estimate
(:func:`rheojax.estimate.four_step_estimator`, the paper's analytic route), with the
deformation set refitted to the recovery track (:func:`initial_guess`); its standard
errors come from the grouped sandwich (:mod:`rheojax.estimate._uncertainty`).
"""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from jaxtyping import Array

from ..io._experiment import Experiment
from ..sim._material import Heterogeneous, Material
from ..sim._modes import AbstractMode
from ..sim._simulate import reverse_adjoint
from . import _analytic as analytic
from ._fe_residuals import FAILED_RESIDUAL, FELoss, FEResiduals, FreeResiduals, JointResiduals
from ._fourstep import MarkerGeometry, estimate_analytic, least_squares
from ._least_squares import OffsetLevenbergMarquardt, relative_offset
from ._optimize import minimize
from ._parameters import material_to_theta, param_names, physical_parameters
from ._spec import ParameterSpec, initial_value
from ._uncertainty import IdentifiabilityWarning, grouped_sandwich

__all__ = ["FEFit", "fit_fe", "initial_guess", "data_warnings"]


def data_warnings(experiment: Experiment, n_branches: int = 2) -> list[str]:
    """What the experiment's data cannot determine, from their structure alone."""
    out = []
    mk = experiment.markers
    prot = experiment.scenario.protocol
    t_r = prot.release_time if prot is not None else np.inf
    if mk is None and experiment.recovery is not None:
        out.append(
            "no marker frames: Poisson's ratio is determined by the force alone (only through the geometry "
            "factor); the deformation set by the recovery travel of the contact face"
        )
        return out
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


class FEFit(eqx.Module):
    """Result of :func:`fit_fe`.

    Attributes:
        material: the fitted parameters.
        theta: unconstrained parameters (logistic γ, logs of E_i, η_i⁺, η_i⁻[, c3]).
        names: the free parameters' names, matching ``se`` and ``cov``.
        se: standard errors of the free physical parameters (delta method).
        cov: covariance of the free parameters' unconstrained coordinates (θ where a
            parameter has no bound; Gauss-Newton, noise variance per data group
            estimated from the residuals).
        cond: condition number of the parameters' correlation matrix (from the
            Gauss-Newton covariance): large means some combination is undetermined.
        information: share of each parameter's Fisher information from each data group
            (rows: parameters; columns: ``groups``).
        force_rms, shape_rms: RMS residuals of force (N) and shape (m: markers and
            recovery travel).
        steps: iterations (Levenberg-Marquardt, or the optax optimiser's); wall_s:
            seconds (incl. compilation).
        offset: the relative offset of Bates and Watts at the result (how far a
            Gauss-Newton step would still move it, in units of the confidence
            region's radius; inf where undefined, e.g. noise-free data fitted exactly).
        history: the loss ½ Σ r² at every iteration (optax optimisers; None for
            Levenberg-Marquardt).
        fixed: the names of the parameters held fixed.
        spec: the parameter specification the fit ran with (free, fixed, bounds).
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
    offset: float = eqx.field(static=True, default=float("nan"))
    fixed: tuple[str, ...] = eqx.field(static=True, default=())
    spec: ParameterSpec | None = None

    @property
    def values(self) -> dict[str, float]:
        """Every fitted parameter's value (free and fixed), by name."""
        names = self.spec.names if self.spec is not None else self.names
        phys = np.asarray(physical_parameters(self.material, any(n.startswith("c_parallel") for n in names)))
        return {n: float(v) for n, v in zip(names, phys)}

    def report(self) -> str:
        """An lmfit-like report: every parameter's value, standard error and status
        (free, fixed, held at a bound), the fit's statistics, the strongest
        correlations between the free parameters, and the warnings."""
        se = dict(zip(self.names, np.asarray(self.se, float))) if self.se is not None else {}
        lines = ["[[Fit statistics]]"]
        lines.append(f"    iterations         = {self.steps}")
        lines.append(f"    force RMS          = {self.force_rms:.6g} N")
        if np.isfinite(self.shape_rms):
            lines.append(f"    shape RMS          = {self.shape_rms:.6g} m")
        lines.append(f"    relative offset    = {self.offset:.3g}  (converged: <= 1e-3)")
        lines.append(f"    condition number   = {self.cond:.3g}")
        lines.append(f"    wall time          = {self.wall_s:.1f} s")
        lines.append("[[Parameters]]")
        for n, v in self.values.items():
            desc = self.spec.describe(n) if self.spec is not None else {"vary": True, "at_bound": False}
            if not desc["vary"]:
                status = "(fixed)"
            elif desc.get("at_bound"):
                status = "(at bound)"
            elif desc.get("undetermined"):
                status = "(not determined: the data do not depend on it here)"
            elif n in se and np.isfinite(se[n]):
                status = f"+/- {se[n]:.4g} ({100 * se[n] / abs(v):.2f}%)"
            else:
                status = "+/- inf (not determined)"
            lines.append(f"    {n:<20} {v:>12.6g} {status}")
        if self.cov is not None and len(self.names) > 1:
            c = np.asarray(self.cov, float)
            d = np.sqrt(np.clip(np.diag(c), 1e-300, None))
            corr = c / np.outer(d, d)
            pairs = [
                (abs(corr[i, j]), self.names[i], self.names[j], corr[i, j])
                for i in range(len(self.names))
                for j in range(i + 1, len(self.names))
                if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= 0.5
            ]
            if pairs:
                lines.append("[[Correlations]] (|corr| >= 0.5)")
                for _, a, b, r in sorted(pairs, reverse=True)[:10]:
                    lines.append(f"    C({a}, {b}) = {r:+.4f}")
        if self.warnings:
            lines.append("[[Warnings]]")
            lines += [f"    {w}" for w in self.warnings]
        return "\n".join(lines)

    def __repr__(self) -> str:
        return f"FEFit({', '.join(f'{k}={v:.6g}' for k, v in self.values.items())}; {self.steps} iterations)"

    def _repr_html_(self) -> str:
        import html

        return f"<pre>{html.escape(self.report())}</pre>"

    def to_dict(self) -> dict:
        out: dict[str, Any] = dict(self.material.to_dict())
        se = dict(zip(self.names, np.asarray(self.se, float))) if self.se is not None else {}
        out["parameters"] = {
            n: {
                "value": v,
                "stderr": float(se[n]) if n in se and np.isfinite(se[n]) else None,
                **(self.spec.describe(n) if self.spec is not None else {"vary": True, "min": None, "max": None}),
            }
            for n, v in self.values.items()
        }
        out["standard_errors"] = {n: float(s) for n, s in se.items()}
        out["losses"] = {"force_rms_N": self.force_rms, "shape_rms_m": self.shape_rms}
        out["condition_number"] = self.cond
        out["relative_offset"] = self.offset if np.isfinite(self.offset) else None
        out["warnings"] = list(self.warnings)
        return out


def initial_guess(
    experiment: Experiment, *, n_branches: int = 2, fit_c3: bool = False, poisson: float | None = None
) -> Material:
    """Start for the FE route: γ and the force set from the four-step route (steps 1-2,
    exact in the quasi-static regime), the deformation set fitted to the recovery track
    with the closed-form quasi-static recovery (:func:`rheojax.estimate.recovery_scale`),
    which honours the switch and the finite record. Falls back to the four-step
    deformation set when there is no recovery track. ``poisson``: γ when known. A
    force-only record starts from the force set for the given (or the four-step route's
    assumed) γ, with the deformation set equal to the force set."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        fs, _ = estimate_analytic(experiment, n_branches=n_branches, fit_c3=fit_c3, warn=False, poisson=poisson)
    m0 = fs.material
    if experiment.markers is None:
        return m0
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
    verbose: bool = False,
    optimizer: optax.GradientTransformation | None = None,
    labels: Sequence[str] | None = None,
    groups: Sequence[int] | None = None,
    forward_mode: bool = True,
    offset_tol: float = 1e-3,
    params: Mapping[str, Any] | None = None,
    max_iterations: int = 60,
    max_steps: int | None = None,
) -> FEFit:
    """Fit (γ, E_i, η_i⁺ = c_i + α_i, η_i⁻ = c_i - α_i[, c3]) by Levenberg-Marquardt on
    the residuals of the full FE simulation (force and all marker frames), with the
    scenario's switching criterion. ``init`` defaults to the four-step estimate.
    Levenberg-Marquardt stops when the relative offset of Bates and Watts falls to
    ``offset_tol`` (what a further Gauss-Newton step would change, in units of the
    confidence region's radius: :mod:`rheojax.estimate._least_squares`; reported as
    ``FEFit.offset``), or when the parameters and residuals stop changing (relative
    1e-7), or after ``max_iterations`` iterations.

    Which data determine which parameters (reported in ``FEFit.information``): the
    held shape fixes γ; the force curve fixes E_i and the force set η_i⁺ (and c3); the
    recovery fixes the deformation set η_i⁻ -- a single recovered frame only fixes one
    combination of them (mainly Σ η_i⁻), a recovery track resolves each.

    Several experiments (a sequence) are fitted jointly: one material for all, their
    residuals concatenated (``labels`` name them in ``FEFit.groups``); ``init``
    defaults to the first one's four-step estimate.

    ``optimizer``: an optax optimiser (e.g. ``optax.lbfgs()``) to minimise ½ Σ r² with
    gradients instead of Levenberg-Marquardt (:func:`rheojax.estimate.minimize`, at most
    ``max_iterations`` iterations; ``FEFit.history`` holds the loss history). The gradients
    are taken in forward mode (``forward_mode=True``: one tangent per parameter, like
    the Levenberg-Marquardt Jacobian; for these few parameters it compiles faster than
    reverse mode) or in reverse mode through every simulation.

    A heterogeneous body (one material per element group, finite kinematics): pass
    ``init`` as a :class:`rheojax.Heterogeneous`, or ``groups`` (the group of each
    element) to start every group at the four-step estimate. Every group's parameters
    are fitted (names ``"E1[k]"`` for group k); the marker tracks are what tell the
    groups apart, as the force alone sees only their combined response.

    ``params``: which parameters are free, fixed or bounded, and their initial values,
    as in lmfit (:class:`rheojax.estimate.Param`; names as in ``FEFit.names``: poisson,
    E1, eta_force1, eta_deformation1, ..., c_parallel): e.g. ``{"poisson": {"value":
    0.49, "vary": False}, "E1": {"min": 1e3, "max": 1e6}}``; a plain name applies to
    every group of a heterogeneous body. Bounds hold at every trial point
    (:mod:`rheojax.estimate._spec`); the standard errors, the covariance and the
    identifiability report cover the free parameters; a parameter that ends at a bound
    is named in the warnings. ``max_iterations`` limits the optimiser's iterations
    (``max_steps`` is its old name, deprecated).
    """
    if max_steps is not None:
        warnings.warn("fit_fe(max_steps=) is now max_iterations=", DeprecationWarning, stacklevel=2)
        max_iterations = max_steps
    t0 = time.perf_counter()
    warns: list[str] = []
    exps = _experiments(experiment)
    init, groups = _start(exps, init, groups, n_branches, fit_c3, initial_value(params, "poisson"))
    n_groups = None if groups is None else int(np.max(np.asarray(groups))) + 1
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
    names = param_names(n_branches, fit_c3, n_groups)
    if all(e.markers is None for e in exps):
        params = _force_only_params(params, names, warns, recovery=any(e.recovery is not None for e in exps))
    spec = ParameterSpec.build(names, material_to_theta(init, fit_c3), params)
    joint = JointResiduals([FEResiduals(e, **common) for e in exps], labels)
    theta0 = _feasible_start(
        eqx.filter_jit(lambda th, args: joint(th, args)), joint, spec.theta_fixed, n_branches, n_groups, warns
    )
    if theta0 is not spec.theta_fixed:  # the user's values stay as given
        spec = ParameterSpec.build(names, theta0, params)

    def run(spec: ParameterSpec) -> tuple[FreeResiduals, Any, Any, int, Any, str | None]:
        """(residuals, their jitted function, the optimum φ, iterations, loss history, why
        it did not converge) of the fit of ``spec``'s free parameters from its start."""
        resid = FreeResiduals(joint, spec)
        fn = eqx.filter_jit(lambda phi, args: resid(phi, args))
        phi0 = spec.phi(spec.theta_fixed)
        if optimizer is None:
            solver = OffsetLevenbergMarquardt(
                rtol=1e-7, atol=1e-9, offset_tol=offset_tol, verbose=_progress if verbose else None
            )
            sol = optx.least_squares(fn, solver, phi0, max_steps=max_iterations, throw=False)
            n_iter = int(sol.stats["num_steps"])
            why = None
            if sol.result != optx.RESULTS.successful:
                why = f"FE route (Levenberg-Marquardt): stopped after {n_iter} iterations without converging"
            return resid, fn, sol.value, n_iter, None, why
        if forward_mode:  # the residuals' own (forward-mode) adjoint
            loss = FELoss(resid)
        else:
            rev = [FEResiduals(e, adjoint=reverse_adjoint(e.scenario), **common) for e in exps]
            loss = FELoss(FreeResiduals(JointResiduals(rev), spec))
        res = minimize(loss, phi0, optimizer, steps=max_iterations, progress=verbose or None, forward_mode=forward_mode)
        why = None
        if not res.converged:
            why = f"FE route ({type(optimizer).__name__}): stopped after {res.steps} iterations ({res.reason})"
        return resid, fn, res.theta, res.steps, res.history, why

    resid, fn, phi, n_iter, history, why = run(spec)
    r = np.asarray(fn(phi, None))
    # A bound the optimum lies beyond: the smooth map onto the bounded range flattens
    # next to it, so the optimiser only creeps towards it. Where the loss still falls
    # outwards, hold those parameters at their bounds and fit the rest (one round of
    # an active-set method); keep that fit if it is no worse.
    J = None  # the Jacobian at the result, where it is needed before the uncertainty
    near = spec.near_bounds(spec.theta(phi), gap=0.05)
    if near:
        J = _jacobian(resid, phi)
        g = J.T @ r
        k = {n: j for j, n in enumerate(spec.free_names)}
        outward = [n for n, side in near if side * g[k[n]] < 0]
        if outward:
            held = spec.hold(spec.theta(phi), outward)
            resid2, fn2, phi2, n2, history2, why2 = run(held)
            r2 = np.asarray(fn2(phi2, None))
            if np.sum(r2**2) <= np.sum(r**2) * (1 + 1e-9):
                spec, resid, fn, phi, r, history, why, J = held, resid2, fn2, phi2, r2, history2, why2, None
            n_iter += n2
    theta = spec.theta(phi)
    J = _jacobian(resid, phi) if J is None else J
    # A parameter that ran to where the data no longer depend on it (a relaxation
    # time far beyond the record: a viscosity towards infinity) is not determined by
    # the data; the optimiser crawls after it without end. It is held where it is:
    # the others are optimal given it, and their standard errors are conditional on it.
    # (in θ, the log or logit, not φ: a bounded parameter's map flattens by its bound)
    dtheta = np.diag(np.asarray(jax.jacfwd(spec.theta)(phi))[np.asarray(spec.free, int)])
    norms = np.linalg.norm(J, axis=0) / np.maximum(np.abs(dtheta), 1e-300)
    flat = [n for n, c in zip(spec.free_names, norms) if c <= UNDETERMINED * norms.max()]
    if flat and len(flat) < len(norms):
        keep = [k for k, n in enumerate(spec.free_names) if n not in flat]
        vals = dict(zip(spec.names, np.asarray(physical_parameters(joint.material(theta), fit_c3))))
        for n, c in zip(spec.free_names, norms):
            if n in flat:
                how = (
                    "not at all"
                    if c == 0
                    else f"a unit change of its logarithm moves them by {c / norms.max():.1g} of what the "
                    "strongest parameter's does"
                )
                warns.append(
                    f"{n} is not determined by these data: at {vals[n]:.4g} the residuals do not depend on it "
                    f"({how}), so any value beyond fits as well; held there. The other standard errors are "
                    "conditional on it: they understate the uncertainty of parameters that trade off against it "
                    "(profile it: refit with it fixed at smaller values and compare the losses)"
                )
        spec = spec.hold_undetermined(theta, flat)
        resid = FreeResiduals(joint, spec)
        phi, J = spec.phi(theta), J[:, keep]
    unc = _uncertainty(resid, phi, r, fit_c3, J)
    if why is not None and flat and unc.offset <= offset_tol:
        why = None  # converged in the others: it ran out of iterations crawling after the undetermined
    if why is not None:
        warns.append(why)
    warns += unc.warnings + spec.at_bounds()
    if len(exps) == 1:
        warns += data_warnings(exps[0], n_branches)
    for w in warns:
        warnings.warn(w, IdentifiabilityWarning, stacklevel=2)
    force_rms, shape_rms = resid.rms(r)
    return FEFit(
        material=joint.material(theta),
        theta=theta,
        names=spec.free_names,
        fixed=spec.fixed_names,
        spec=spec,
        se=jnp.asarray(unc.se),
        cov=jnp.asarray(unc.cov),
        cond=unc.cond,
        information=unc.information,
        groups=tuple(resid.groups),
        force_rms=force_rms,
        shape_rms=shape_rms,
        steps=n_iter,
        wall_s=time.perf_counter() - t0,
        warnings=tuple(warns),
        history=history,
        offset=unc.offset,
    )


UNDETERMINED = 1e-4
"""A free parameter whose column of the residuals' Jacobian (in its logarithm, or
logit) is at most this fraction of the largest column's norm is not determined by the
data: the fit holds it where it ran to and says so."""


def _progress(**kwargs) -> None:
    """One line per Levenberg-Marquardt step on stderr (optimistix's verbose hook)."""

    def show(k, loss, best, accepted):
        line = f"Levenberg-Marquardt step {int(k) + 1}: loss {float(loss):.6g}"
        if int(accepted) > 0:  # the first step evaluates the start
            line += f", best {float(best):.6g}, {int(accepted)} accepted"
        print(line, file=sys.stderr, flush=True)

    jax.debug.callback(
        show,
        kwargs["num_steps"][1],
        kwargs["loss_this_step"][1],
        kwargs["loss_last_accepted_step"][1],
        kwargs["accepted_steps"][1],
    )


def _force_only_params(
    params: Mapping[str, Any] | None, names: Sequence[str], warns: list[str], recovery: bool = False
) -> dict:
    """``params`` with Poisson's ratio and the deformation set held at their start
    where the user did not specify them: a force record determines E_i G(ν) (so not ν
    beside the E_i; exactly so at small strain, where every branch shares G(ν)) and the
    force set, not the deformation set. With a ``recovery`` travel (shape data of the
    contact face) only ν is held: the travel determines the deformation set."""
    out = dict(params or {})
    held = []
    for n in names:
        base = n.split("[")[0]
        hold = base == "poisson" or (base.startswith("eta_deformation") and not recovery)
        if hold and n not in out and base not in out:
            out[base] = {"vary": False}
            held.append(base)
    if held:
        what = "a force record with a recovery travel" if recovery else "a force record"
        why = (
            "Poisson's ratio trades off against the moduli"
            if recovery
            else "Poisson's ratio trades off against the moduli, the deformation set acts only on the recovered shape"
        )
        warns.append(
            f"FE route: the data are {what} without marker frames, which does not determine "
            f"{', '.join(dict.fromkeys(held))}: held at their start values ({why}); give them in params= or "
            "--fix if known, or free them with params={name: {'vary': True}}"
        )
    return out


def _experiments(experiment: Experiment | Sequence[Experiment]) -> list[Experiment]:
    exps = [experiment] if isinstance(experiment, Experiment) else list(experiment)
    if not exps or not all(isinstance(e, Experiment) for e in exps):
        raise TypeError("fit_fe takes an Experiment or a sequence of Experiments")
    return exps


def _start(
    exps: list[Experiment],
    init: Material | Heterogeneous | None,
    groups: Sequence[int] | None,
    n_branches: int,
    fit_c3: bool,
    given_poisson: float | None = None,
) -> tuple[Material | Heterogeneous, Sequence[int] | None]:
    """The starting material (default: the four-step estimate; one copy per group for
    a heterogeneous body) and the element groups, checked against the data."""
    if isinstance(init, Heterogeneous):
        if groups is not None and tuple(int(k) for k in np.asarray(groups)) != init.groups:
            raise ValueError("groups differs from init.groups; give one of them")
        groups = init.groups
    n_groups = None if groups is None else int(np.max(np.asarray(groups))) + 1
    for e in exps:
        e.require_force("fe", len(param_names(n_branches, fit_c3, n_groups)))
    if init is None:
        init = initial_guess(exps[0], n_branches=n_branches, fit_c3=fit_c3, poisson=given_poisson)
    if groups is not None and isinstance(init, Material):
        assert n_groups is not None
        init = Heterogeneous([init] * n_groups, groups)
    if init.n_branches != n_branches:
        raise ValueError(f"init has {init.n_branches} branches, n_branches={n_branches}")
    return init, groups


def _feasible_start(fn, resid: JointResiduals, theta0, n_branches: int, n_groups: int | None, warns: list[str]):
    """``theta0``, or where the simulation cannot run from it (e.g. a deformation set so
    fast that the finite-strain quasi-static integrator hits its step limit) the same
    with the deformation set at the force set (no dual-moduli difference), which is as
    slow as the loading the data show."""
    if not np.all(np.asarray(fn(theta0, None)) == FAILED_RESIDUAL):
        return theta0
    N = n_branches
    blocks = jnp.reshape(theta0, (n_groups or 1, -1))
    theta0 = blocks.at[:, 1 + 2 * N : 1 + 3 * N].set(blocks[:, 1 + N : 1 + 2 * N]).ravel()
    warns.append(
        "FE route: the simulation fails from the initial parameters; the deformation set starts at the force set"
    )
    if np.all(np.asarray(fn(theta0, None)) == FAILED_RESIDUAL):
        raise RuntimeError(
            "FE route: the simulation fails from the initial parameters (step limit reached or non-finite "
            f"results: {resid.material(theta0).to_dict()}); pass `init`"
        )
    return theta0


class _Uncertainty(eqx.Module):
    cov: np.ndarray
    se: np.ndarray
    cond: float = eqx.field(static=True)
    information: np.ndarray
    warnings: list[str] = eqx.field(static=True)
    offset: float = eqx.field(static=True)


def _jacobian(resid: FreeResiduals, phi) -> np.ndarray:
    """The residuals' Jacobian at ``phi`` (forward mode: the residuals' own adjoint)."""
    return np.asarray(jax.jit(jax.jacfwd(lambda ph: resid(ph)))(phi))


def _uncertainty(resid: FreeResiduals, phi, r: np.ndarray, fit_c3: bool, J: np.ndarray) -> _Uncertainty:
    """Standard errors of the free physical parameters (the sandwich of the Jacobian
    ``J`` at ``phi``), each one's information by data group, and warnings for what the
    data do not determine."""
    names = resid.spec.free_names
    free = np.asarray(resid.spec.free, int)

    def to_phys(ph):
        return physical_parameters(resid.material(ph), fit_c3)[free]

    cov, se, cond, info = grouped_sandwich(J, r, resid.group_index(), len(resid.groups), phi, to_phys)
    rel = se / np.maximum(np.abs(np.asarray(to_phys(phi))), 1e-300)
    warns = [
        f"{n} is poorly determined by these data (relative standard error {x:.2g})"
        for n, x in zip(names, rel)
        if x > 0.5
    ]
    if cond > 1e8:
        warns.append(f"the parameters are strongly correlated: condition number of their correlation matrix {cond:.3g}")
    return _Uncertainty(cov, se, cond, info, warns, float(relative_offset(jnp.asarray(J), jnp.asarray(r))))
