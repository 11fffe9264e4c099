"""rheojax: JAX-differentiable finite elements for rheological objects.

Wang & Hirai's parallel five-element model with dual-moduli dashpots, Lagrange-
multiplier constraints with CSM stabilisation, diffrax time integration (dynamic and
quasi-static), the paper's analytic force model, and parameter estimation.

Needs 64-bit floats: ``jax.config.update("jax_enable_x64", True)`` before use.
"""

from . import mesh
from .constraints import Constraint, fixed, prescribed
from .kinematics import Finite, Small
from .material import Material, MaterialError, lame_factors
from .mesh import Mesh, MeshError
from .modes import AbstractMode, Dynamic, QuasiStatic
from .protocol import Protocol, Trajectory, piecewise_linear, push_hold_release
from .result import Result
from .scenario import Body, Scenario, ScenarioError, Switch, flat_compression
from .simulate import FiniteStrainError, LargeStrainWarning, simulate
from .volumetric import AutoVolumetric, ElementVolume, NodalVolume

__version__ = "0.1.0"

__all__ = [
    "mesh",
    "Mesh",
    "MeshError",
    "AbstractMode",
    "QuasiStatic",
    "Dynamic",
    "Small",
    "Finite",
    "ElementVolume",
    "NodalVolume",
    "AutoVolumetric",
    "Material",
    "MaterialError",
    "lame_factors",
    "Constraint",
    "fixed",
    "prescribed",
    "Protocol",
    "Trajectory",
    "piecewise_linear",
    "push_hold_release",
    "Body",
    "Scenario",
    "ScenarioError",
    "Switch",
    "flat_compression",
    "Result",
    "simulate",
    "FiniteStrainError",
    "LargeStrainWarning",
]
