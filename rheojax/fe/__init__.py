"""The discretisation: kinematics and volumetric formulations as types, assembly of the
Jλ, Jμ and mass matrices, the linear-solver backends (banded, sparse, iterative), nodal frames, the static lifting,
the finite-strain element laws and the equilibrium Newton solve.

The public names are the choices a user makes (re-exported by :mod:`rheojax`); the rest
is what the simulation layer (:mod:`rheojax.sim`) builds on.
"""

from __future__ import annotations

from ._kinematics import AbstractKinematics, Finite, Small
from ._linear import AutoLinear, Banded, Iterative, LinearSolver, Sparse
from ._plane import AbstractPlane, PlaneStrain, PlaneStress
from ._volumetric import AbstractVolumetric, AutoVolumetric, ElementVolume, NodalVolume

__all__ = [
    "AbstractKinematics",
    "AbstractPlane",
    "PlaneStrain",
    "PlaneStress",
    "Small",
    "Finite",
    "AbstractVolumetric",
    "ElementVolume",
    "NodalVolume",
    "AutoVolumetric",
    "LinearSolver",
    "AutoLinear",
    "Banded",
    "Sparse",
    "Iterative",
]
