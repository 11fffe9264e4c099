"""Simulation: materials, protocols, constraints, instruments and their friction, the
body, the κ switch, scenarios, the two modes, and ``simulate(material, scenario) ->
Result``.

Everything here is re-exported by :mod:`rheojax`; the underscored modules are the
machinery (vector fields, solvers, the contact event loop).
"""

from __future__ import annotations

from ._body import Body
from ._checks import constraint_residual
from ._constraints import Constraint, fixed, prescribed
from ._discretisation import Discretisation
from ._errors import (
    ConstraintWarning,
    EventLimitError,
    FiniteStrainError,
    LargeStrainWarning,
    LockingWarning,
    ScenarioError,
    SimulationError,
    StepLimitError,
)
from ._friction import AbstractFriction, Coulomb, Frictionless, Stick
from ._instruments import (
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
from ._result import NewtonCounts, Result
from ._scenario import Scenario, SolverOptions, flat_compression
from ._schedule import Schedule
from ._simulate import simulate
from ._switch import AbstractCriterion, AtTime, ContactLoss, Never, SeparationOnset, Switch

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
    "AbstractFriction",
    "Frictionless",
    "Stick",
    "Coulomb",
    "Body",
    "Switch",
    "AbstractCriterion",
    "AtTime",
    "Never",
    "ContactLoss",
    "SeparationOnset",
    "AbstractMode",
    "QuasiStatic",
    "Dynamic",
    "Scenario",
    "Discretisation",
    "Schedule",
    "SolverOptions",
    "flat_compression",
    "Result",
    "NewtonCounts",
    "RunMonitor",
    "StopRequested",
    "simulate",
    "constraint_residual",
    "ScenarioError",
    "SimulationError",
    "FiniteStrainError",
    "StepLimitError",
    "EventLimitError",
    "LargeStrainWarning",
    "ConstraintWarning",
    "LockingWarning",
]
