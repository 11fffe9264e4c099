"""The FE route's residuals: the simulation of a parameter set against an experiment's
force curve and marker frames, normalised per data group; joint residuals of several
experiments that share one material; the loss ½ Σ r² for gradient-based optimisers."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..fe._kinematics import Finite
from ..io._experiment import Experiment, right_limit_index
from ..sim._material import Heterogeneous, Material
from ..sim._modes import AbstractMode, QuasiStatic
from ..sim._result import Result
from ..sim._simulate import reverse_adjoint, simulate
from ._parameters import group_theta, theta_to_material
from ._spec import ParameterSpec

__all__ = ["FAILED_RESIDUAL", "FEResiduals", "JointResiduals", "FreeResiduals", "FELoss", "fe_loss"]


FAILED_RESIDUAL = 1e3
"""Residual given to every datum where the simulation of a trial parameter set fails
(the normalised residuals of a fair fit are O(0.01-1))."""


class FEResiduals:
    """Residuals of the FE simulation against an experiment (force curve, every
    marker frame after t = 0, and the recovery travel where there is one), normalised
    per data group so that each group has comparable weight; a pure function of the
    unconstrained parameters."""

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
        self.recovery = experiment.recovery
        if self.recovery is not None:  # the probe's travel after the release: shape data of the face
            rec = self.recovery
            self.ri = right_limit_index(all_ts, rec.times)
            self.hdata = jnp.asarray(rec.travel)
            self.hscale = float(max(np.max(np.abs(rec.travel)), 1e-30))
            self.wr = np.sqrt(marker_weight / len(rec.times))
            self.groups += ["recovery travel"]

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
        parts = [rf]
        if self.markers is not None:
            um = self.experiment.interpolate(res.u[self.ui])  # (K, M, d)
            parts.append(((um - self.udata) / self.uscale * self.wm).ravel())
        if self.recovery is not None:
            parts.append((self.recovery.travel_of(res.u[self.ri]) - self.hdata) / self.hscale * self.wr)
        r = jnp.concatenate(parts)
        failed = (res.num_steps >= self.scenario.options.max_steps) | ~jnp.all(jnp.isfinite(r))
        safe = jnp.where(failed, 0.0, r)  # double where: no NaN in the derivative
        return jnp.where(failed, FAILED_RESIDUAL, safe)

    def group_index(self) -> np.ndarray:
        g = [np.zeros(len(self.fi), dtype=int)]
        if self.markers is not None:
            M, d = self.udata.shape[1:]
            g.append(np.repeat(self.frame_group, M * d))
        if self.recovery is not None:
            g.append(np.full(len(self.ri), len(self.groups) - 1))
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
        """RMS force residual (N) and shape residual (m: markers and recovery travel),
        over all experiments."""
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
            if p.recovery is not None:
                n_h = len(p.ri)
                rh = r[k : k + n_h] / p.wr * p.hscale
                u2, nu = u2 + float(np.sum(rh**2)), nu + n_h
                k += n_h
        return float(np.sqrt(f2 / max(nf, 1))), (float(np.sqrt(u2 / nu)) if nu else float("nan"))


class FreeResiduals:
    """:class:`JointResiduals` as a function of the free parameters' unconstrained
    vector φ of a :class:`rheojax.estimate.ParameterSpec` (fixed parameters held,
    bounds applied)."""

    def __init__(self, residuals: JointResiduals, spec: ParameterSpec):
        self.residuals, self.spec = residuals, spec
        self.groups = residuals.groups

    def material(self, phi: Float[Array, " f"]) -> Material | Heterogeneous:
        return self.residuals.material(self.spec.theta(phi))

    def __call__(self, phi: Float[Array, " f"], args: Any = None) -> Float[Array, " r"]:
        return self.residuals(self.spec.theta(phi), args)

    def group_index(self) -> np.ndarray:
        return self.residuals.group_index()

    def rms(self, r: np.ndarray) -> tuple[float, float]:
        return self.residuals.rms(r)


class FELoss(eqx.Module):
    """½ Σ r² of :class:`JointResiduals` (or :class:`FreeResiduals`): a scalar loss of
    the unconstrained parameters for gradient-based optimisers (reverse-mode gradients
    through the simulations)."""

    residuals: JointResiduals | FreeResiduals = eqx.field(static=True)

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
    ``adjoint=diffrax.ForwardMode()`` wrap it in :func:`rheojax.estimate.forward_gradient`).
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
