"""The body's physical setting: thickness, density, gravity, the 2D hypothesis, the
kinematics and the volumetric formulation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..fe._kinematics import AbstractKinematics, Finite, Small, kinematics_from_name
from ..fe._plane import AbstractPlane, PlaneStrain, PlaneStress, plane_from_name
from ..fe._volumetric import AbstractVolumetric, AutoVolumetric, volumetric_from_name
from ._errors import ScenarioError

__all__ = ["Body"]


@dataclass(frozen=True)
class Body:
    """Thickness (m, 2D), density (kg/m³), gravity (m/s², acting along -y -- -z in 3D;
    or a vector), the 2D hypothesis (:class:`rheojax.fe.PlaneStrain`, the default, or
    :class:`rheojax.fe.PlaneStress`; the strings ``"strain"`` and ``"stress"`` are
    accepted), the kinematics (:class:`rheojax.fe.Small`, the default, or
    :class:`rheojax.fe.Finite`; ``"small"``, ``"finite"``) and the volumetric
    formulation (:mod:`rheojax.fe._volumetric`: ``"element"``, ``"nodal"`` --
    locking-free -- or ``"auto"``, the default: nodal for ν ≥ 0.45)."""

    thickness: float | None = None
    density: float = 1000.0
    gravity: float | tuple[float, ...] = 0.0
    plane: AbstractPlane | str = PlaneStrain()
    kinematics: AbstractKinematics | str = Small()
    volumetric: AbstractVolumetric | str = AutoVolumetric()

    def __post_init__(self):
        try:
            object.__setattr__(self, "kinematics", kinematics_from_name(self.kinematics))
            object.__setattr__(self, "volumetric", volumetric_from_name(self.volumetric))
            object.__setattr__(self, "plane", plane_from_name(self.plane))
        except ValueError as e:
            raise ScenarioError(f"body.{e}") from None
        if isinstance(self.kinematics, Finite) and isinstance(self.plane, PlaneStress):
            raise ScenarioError(
                "finite kinematics is plane strain (F33 = 1) or 3D; plane stress at finite strain "
                "needs an out-of-plane stretch per element and is not offered"
            )
        if self.thickness is not None and not self.thickness > 0:
            raise ScenarioError(f"body.thickness must be > 0, got {self.thickness}")
        if not self.density > 0:
            raise ScenarioError(f"body.density must be > 0, got {self.density}")

    @property
    def depth(self) -> float:
        """The out-of-plane thickness a 2D body is computed with (m): ``thickness``, or
        1 where it is not given, so that forces are per metre of depth (N/m)."""
        return 1.0 if self.thickness is None else float(self.thickness)

    def force_unit(self, dim: int) -> str:
        """The unit of forces on the body: ``"N"``, or ``"N/m"`` (per metre of depth)
        for a 2D body whose thickness is not given."""
        return "N/m" if dim == 2 and self.thickness is None else "N"

    def gravity_vector(self, dim: int) -> np.ndarray:
        g = np.asarray(self.gravity, dtype=float)
        if g.ndim == 0:
            out = np.zeros(dim)
            out[1 if dim == 2 else 2] = -float(g)
            return out
        if g.shape != (dim,):
            raise ScenarioError(f"body.gravity must be a scalar or a {dim}-vector, got {self.gravity}")
        return g
