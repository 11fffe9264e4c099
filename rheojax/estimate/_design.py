"""Experiment design: how well a planned test would determine the parameters.

For a planned test (a scenario, its force samples and camera frames) and a prior
material, :func:`predicted_errors` simulates the test without noise and takes the FE
route's Jacobian J of its residuals (:class:`rheojax.estimate.FEResiduals`: the force
curve and every marker frame) at the prior. With the stated noise (independent,
Gaussian: force noise as a fraction of the peak force, marker noise in metres, as
:func:`rheojax.estimate.synthetic_experiment` adds it) the covariance of the FE
route's estimate is, to first order, the sandwich B⁻¹ (Jᵀ S J) B⁻¹ with B = JᵀJ and S
the residuals' noise variances: the route minimises the unweighted sum of squares of
its group-normalised residuals (:func:`rheojax.estimate._uncertainty.grouped_sandwich` is the same
formula with S estimated from a fit's residuals). The delta method maps it to the
physical parameters. :func:`choose_protocol` takes the first of several planned
tests (shortest first, say) whose every relative standard error is below a target.

A prior is needed because the model is nonlinear: the information depends on where
the parameters are. A test designed for one material may not suit another whose
relaxation times differ by much.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Float

from ..io._experiment import Experiment
from ..sim._material import Material
from ..sim._modes import AbstractMode
from ._fe_residuals import FEResiduals
from ._parameters import material_to_theta, param_names, physical_parameters
from ._uncertainty import normalised_condition, sandwich_errors

__all__ = ["Design", "predicted_errors", "choose_protocol"]


class Design(eqx.Module):
    """The predicted precision of one planned test.

    Attributes:
        label: what the test is (for tables and plots).
        names: parameter names (:func:`rheojax.estimate.param_names`).
        value: the prior's physical parameters.
        rel_se: predicted standard error / value of each parameter.
        cond: condition number of the normalised Fisher information (large: some
            combination of parameters is not determined).
        duration: the test's end time (s).
    """

    label: str = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    value: Float[np.ndarray, " p"]
    rel_se: Float[np.ndarray, " p"]
    cond: float = eqx.field(static=True)
    duration: float = eqx.field(static=True)

    @property
    def worst(self) -> tuple[str, float]:
        """The least determined parameter and its relative standard error."""
        k = int(np.argmax(self.rel_se))
        return self.names[k], float(self.rel_se[k])

    def table(self) -> str:
        rows = [f"{self.label}: {self.duration:g} s, condition number {self.cond:.3g}"]
        rows += [f"  {n:>18} {v:12.5g}  ± {100 * r:.3g} %" for n, v, r in zip(self.names, self.value, self.rel_se)]
        return "\n".join(rows)


def predicted_errors(
    material: Material,
    experiment: Experiment,
    *,
    force_noise: float,
    marker_noise: float,
    label: str = "",
    n_branches: int | None = None,
    fit_c3: bool = False,
    mode: AbstractMode | None = None,
) -> Design:
    """The FE route's predicted relative standard errors for ``experiment``'s test
    (its scenario, force samples and frames; its recorded values are not used) if
    the body were ``material`` and the data had the stated noise.

    Args:
        force_noise: standard deviation of the force noise, as a fraction of the peak
            force (of ``experiment``'s record: a noise-free synthetic one, say).
        marker_noise: standard deviation of the marker positions (m).
    """
    if force_noise <= 0 and marker_noise <= 0:
        raise ValueError("give the noise of the data (force_noise and/or marker_noise > 0)")
    N = material.n_branches if n_branches is None else int(n_branches)
    resid = FEResiduals(
        experiment, n_branches=N, fit_c3=fit_c3, c3=float(material.c3), mode=mode, poisson=float(material.poisson)
    )
    theta = material_to_theta(material, fit_c3)
    J = np.asarray(jax.jit(jax.jacfwd(lambda th: resid(th)))(theta))
    if not np.all(np.isfinite(J)):
        raise RuntimeError(f"the simulation of {label or 'the test'} failed at the prior material")
    # the residuals' noise: force entries are (F - data) / peak * wf (the record's peak
    # force), marker entries (x - data) / uscale * wm
    n_f = len(resid.fi)
    sd = np.empty(J.shape[0])
    sd[:n_f] = max(force_noise, 1e-300) * resid.wf  # fscale is the record's peak force
    if J.shape[0] > n_f:
        sd[n_f:] = max(marker_noise, 1e-300) / resid.uscale * resid.wm
    # the FE route minimises the unweighted |r|^2: its covariance is the sandwich
    # B^-1 (J^T S J) B^-1 with B = J^T J and S the residuals' noise variances
    jac = np.asarray(jax.jacfwd(lambda th: physical_parameters(resid.material(th), fit_c3))(theta))
    _, se = sandwich_errors(J, sd**2, jac)
    value = np.asarray(physical_parameters(material, fit_c3))
    Jw = J / sd[:, None]
    cond = normalised_condition(Jw.T @ Jw)
    return Design(
        label=label,
        names=tuple(param_names(N, fit_c3)),
        value=value,
        rel_se=se / np.maximum(np.abs(value), 1e-300),
        cond=cond,
        duration=float(experiment.scenario.end_time),
    )


def choose_protocol(designs: Sequence[Design], target: float = 0.1) -> int:
    """The index of the first design whose every relative standard error is at most
    ``target`` (order the candidates by preference, e.g. shortest first); if none
    reaches it, the one whose worst parameter is best determined."""
    if not designs:
        raise ValueError("no candidate tests")
    for k, d in enumerate(designs):
        if np.all(d.rel_se <= target):
            return k
    return int(np.argmin([d.worst[1] for d in designs]))
