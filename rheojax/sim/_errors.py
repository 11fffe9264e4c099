"""What can go wrong in a simulation: a scenario that is inconsistent, a run that
cannot reach its end, and results that should not be trusted as they are."""

from __future__ import annotations

__all__ = [
    "ScenarioError",
    "SimulationError",
    "FiniteStrainError",
    "StepLimitError",
    "EventLimitError",
    "LargeStrainWarning",
    "ConstraintWarning",
    "LockingWarning",
]


class ScenarioError(ValueError):
    """A scenario is inconsistent or a scenario file has a bad key or value."""


class SimulationError(RuntimeError):
    """A simulation could not reach its end time."""


class FiniteStrainError(SimulationError):
    """A finite-strain simulation could not continue: elements would invert or the
    equilibrium (Newton) did not converge, however small the steps."""


class StepLimitError(SimulationError):
    """A solve used up ``max_steps`` before the end of its segment."""


class EventLimitError(SimulationError):
    """A contact simulation used up its ``max_events`` segments before the end."""


class LargeStrainWarning(UserWarning):
    """A small-strain simulation went beyond small strain."""


class ConstraintWarning(UserWarning):
    """The solution does not follow the prescribed displacements to the tolerance."""


class LockingWarning(UserWarning):
    """Nearly incompressible material on plain linear elements (volumetric locking)."""
