r"""Kinematics as a choice: small strain (the paper's model) or finite strain.

- :class:`Small`: linearised strain ε = sym ∇u, the paper's model exactly (every
  branch acts through the unit-modulus stiffness M_γ; the state is linear).
- :class:`Finite`: total Lagrangian finite strain on the same P1 elements. Every
  spring is compressible neo-Hookean, every Maxwell branch has a viscous internal
  variable per element, c3 is a Newtonian dashpot on the rate of deformation
  (:mod:`rheojax.fe._hyperelastic` has the equations; ``docs/finite.md`` derives them).

A body's kinematics is ``Body(kinematics=Finite())`` (or the strings ``"small"``,
``"finite"``, as in ``[body] kinematics = "finite"`` of a scenario file).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx

__all__ = ["AbstractKinematics", "Small", "Finite", "kinematics_from_name"]


class AbstractKinematics(eqx.Module):
    """Small or finite strain (final subclasses :class:`Small`, :class:`Finite`)."""

    name: ClassVar[str]


class Small(AbstractKinematics):
    """Linearised kinematics: the paper's model (the default)."""

    name: ClassVar[str] = "small"


class Finite(AbstractKinematics):
    """Finite strain, total Lagrangian, neo-Hookean springs.

    Attributes:
        newton_tol: the quasi-static equilibrium solve stops when its distance to the
            equilibrium -- the last Newton correction, or its geometric estimate
            ρ/(1-ρ)·|δ| while the corrections contract at the rate ρ -- is below
            ``newton_tol`` times the scenario's displacement unit.
        max_newton: most Newton iterations per equilibrium solve; a solve that does
            not converge in them rejects the step (and, if that persists, fails the run
            with a message that says so).
        stage_iterations: modified-Newton iterations per implicit stage (dynamic mode);
            the last correction enters the error estimate, so a stage that has not
            converged makes the step be rejected.
        reuse_ratio: the quasi-static equilibrium solves keep a factorisation of the
            tangent while it contracts their corrections by this ratio per iteration or
            better, and refactorise otherwise (modified Newton).
    """

    newton_tol: float = eqx.field(static=True, default=1e-10)
    max_newton: int = eqx.field(static=True, default=25)
    stage_iterations: int = eqx.field(static=True, default=3)
    reuse_ratio: float = eqx.field(static=True, default=0.25)
    name: ClassVar[str] = "finite"

    def __check_init__(self):
        if not self.newton_tol > 0:
            raise ValueError(f"newton_tol must be > 0, got {self.newton_tol}")
        if self.max_newton < 1 or self.stage_iterations < 1:
            raise ValueError("max_newton and stage_iterations must be >= 1")
        if not 0 < self.reuse_ratio < 1:
            raise ValueError(f"reuse_ratio must lie in (0, 1), got {self.reuse_ratio}")


def kinematics_from_name(name: str | AbstractKinematics) -> AbstractKinematics:
    """``"small"`` or ``"finite"`` (scenario files, the CLI) as a kinematics type."""
    if isinstance(name, AbstractKinematics):
        return name
    if name == Small.name:
        return Small()
    if name == Finite.name:
        return Finite()
    raise ValueError(f"kinematics must be small | finite, got {name!r}")
