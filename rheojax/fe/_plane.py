r"""The 2D hypothesis as a choice: plane strain (ε₃₃ = 0, the default) or plane stress
(σ₃₃ = 0). It fixes the Lamé factors per unit Young's modulus of the stiffness
E·(γλ Jλ + γμ Jμ):

.. math:: γ_μ = \frac{1}{2(1 + ν)}, \qquad
          γ_λ = \frac{ν}{(1 + ν)(1 - 2ν)} \ \text{(strain)}, \quad
          γ_λ = \frac{ν}{1 - ν^2} \ \text{(stress)}.

3D bodies take the plane-strain factors (they are the 3D ones). Finite strain is plane
strain (F₃₃ = 1) or 3D.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import equinox as eqx
from jaxtyping import ArrayLike, Float

__all__ = ["AbstractPlane", "PlaneStrain", "PlaneStress", "plane_from_name"]


class AbstractPlane(eqx.Module):
    """Plane strain or plane stress (final subclasses :class:`PlaneStrain`, :class:`PlaneStress`)."""

    name: ClassVar[str]

    @abc.abstractmethod
    def lame_factors(self, poisson: Float[ArrayLike, "*batch"]) -> tuple[Any, Any]:
        """(γλ, γμ): Lamé factors per unit Young's modulus."""


class PlaneStrain(AbstractPlane):
    """ε₃₃ = 0 (a long body, or 3D): the default."""

    name: ClassVar[str] = "strain"

    def lame_factors(self, poisson: Float[ArrayLike, "*batch"]) -> tuple[Any, Any]:
        nu = poisson
        return nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), 1.0 / (2.0 * (1.0 + nu))


class PlaneStress(AbstractPlane):
    """σ₃₃ = 0 (a thin plate); small strain only."""

    name: ClassVar[str] = "stress"

    def lame_factors(self, poisson: Float[ArrayLike, "*batch"]) -> tuple[Any, Any]:
        nu = poisson
        return nu / (1.0 - nu * nu), 1.0 / (2.0 * (1.0 + nu))


def plane_from_name(name: str | AbstractPlane) -> AbstractPlane:
    """``"strain"`` or ``"stress"`` (scenario files) as a plane hypothesis."""
    if isinstance(name, AbstractPlane):
        return name
    if name == PlaneStrain.name:
        return PlaneStrain()
    if name == PlaneStress.name:
        return PlaneStress()
    raise ValueError(f"plane must be 'strain' or 'stress', got {name!r}")
