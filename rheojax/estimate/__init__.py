"""Parameter estimation, by two routes that can be compared.

- the **analytic route**: the paper's closed forms (push/hold exponentials, the
  residual-deformation identity, the geometry factor) and its four-step estimator
  (:func:`estimate_analytic`, :func:`four_step_estimator`);
- the **FE route**: least squares through the whole simulation (:func:`fit_fe`,
  :func:`fe_loss` for pipelines of one's own, :func:`minimize` with optax);
- both side by side (:func:`compare`), standard errors and identifiability
  (:class:`IdentifiabilityWarning`), the design of a test (:func:`predicted_errors`,
  :func:`choose_protocol`) and synthetic experiments (:func:`synthetic_experiment`).
"""

from __future__ import annotations

from ._analytic import (
    GeometryFactor,
    branch_amplitudes,
    geometry_factor,
    plate_force,
    push_hold_force,
    rate_response,
    recovery_scale,
    residual_scale,
)
from ._compare import compare, evaluate, format_table, plot_comparison, strain_statement
from ._design import Design, choose_protocol, predicted_errors
from ._fe_fit import FEFit, data_warnings, fit_fe, initial_guess
from ._fe_residuals import FELoss, FEResiduals, FreeResiduals, JointResiduals, fe_loss
from ._fourstep import FourStepData, FourStepResult, estimate_analytic, four_step_estimator, four_step_warnings
from ._optimize import Minimized, forward_gradient, minimize
from ._parameters import material_to_theta, param_names, theta_to_material
from ._spec import Param, ParameterSpec, fixed_poisson, parse_assignment, parse_bound, parse_params
from ._synthetic import default_frames, default_markers, random_materials, synthetic_experiment
from ._uncertainty import IdentifiabilityWarning, gauss_newton_covariance, sandwich_errors

__all__ = [
    "GeometryFactor",
    "geometry_factor",
    "branch_amplitudes",
    "rate_response",
    "plate_force",
    "push_hold_force",
    "residual_scale",
    "recovery_scale",
    "FourStepData",
    "FourStepResult",
    "estimate_analytic",
    "four_step_estimator",
    "four_step_warnings",
    "FEFit",
    "FELoss",
    "FEResiduals",
    "JointResiduals",
    "FreeResiduals",
    "Param",
    "ParameterSpec",
    "parse_params",
    "parse_assignment",
    "parse_bound",
    "fixed_poisson",
    "fit_fe",
    "fe_loss",
    "initial_guess",
    "data_warnings",
    "material_to_theta",
    "theta_to_material",
    "param_names",
    "Minimized",
    "minimize",
    "forward_gradient",
    "IdentifiabilityWarning",
    "gauss_newton_covariance",
    "sandwich_errors",
    "compare",
    "evaluate",
    "format_table",
    "plot_comparison",
    "strain_statement",
    "Design",
    "predicted_errors",
    "choose_protocol",
    "synthetic_experiment",
    "random_materials",
    "default_markers",
    "default_frames",
]
