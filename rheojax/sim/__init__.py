"""Simulation: materials, protocols, constraints, instruments, scenarios, the two modes,
and ``simulate(material, scenario) -> Result``.

Everything here is re-exported by :mod:`rheojax`; the underscored modules are the
machinery (vector fields, solvers, the contact event loop).
"""

from __future__ import annotations

from ._constraints import Constraint, fixed, prescribed
from ._contact import (
    Instrument,
    box_instrument,
    halfplane,
    halfspace,
    polygon_instrument,
    rectangle_instrument,
    square,
)
from ._material import Heterogeneous, Material, MaterialError, lame_factors
from ._modes import AbstractMode, Dynamic, QuasiStatic
from ._monitor import RunMonitor, StopRequested
from ._protocol import Protocol, Trajectory, piecewise_linear, push_hold_release
from ._result import Result
from ._scenario import Body, Discretisation, Scenario, ScenarioError, Schedule, SolverOptions, Switch, flat_compression
from ._simulate import (
    ConstraintWarning,
    EventLimitError,
    FiniteStrainError,
    LargeStrainWarning,
    LockingWarning,
    SimulationError,
    StepLimitError,
    constraint_residual,
    simulate,
)

__all__ = [
    "Material",
    "Heterogeneous",
    "MaterialError",
    "lame_factors",
    "Protocol",
    "Trajectory",
    "piecewise_linear",
    "push_hold_release",
    "Constraint",
    "fixed",
    "prescribed",
    "Instrument",
    "polygon_instrument",
    "rectangle_instrument",
    "square",
    "box_instrument",
    "halfplane",
    "halfspace",
    "AbstractMode",
    "QuasiStatic",
    "Dynamic",
    "Body",
    "Switch",
    "Scenario",
    "Discretisation",
    "Schedule",
    "SolverOptions",
    "ScenarioError",
    "flat_compression",
    "Result",
    "RunMonitor",
    "StopRequested",
    "simulate",
    "constraint_residual",
    "SimulationError",
    "FiniteStrainError",
    "StepLimitError",
    "EventLimitError",
    "LargeStrainWarning",
    "ConstraintWarning",
    "LockingWarning",
]
