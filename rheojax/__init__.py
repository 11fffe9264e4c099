"""rheojax: JAX-differentiable finite elements for rheological objects.

Wang & Hirai's parallel five-element model with dual-moduli dashpots, Lagrange-
multiplier constraints with CSM stabilisation, diffrax time integration (dynamic and
quasi-static), the paper's analytic force model, and parameter estimation.

Needs 64-bit floats: ``jax.config.update("jax_enable_x64", True)`` before use.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

# Names are imported on first use (PEP 562), so that ``rheojax.cli`` can set up its
# process (equinox's error mode, JAX's cache) before JAX and equinox are imported.
_WHERE = {
    "mesh": None,
    "Constraint": "constraints",
    "fixed": "constraints",
    "prescribed": "constraints",
    "Finite": "kinematics",
    "Small": "kinematics",
    "Material": "material",
    "Heterogeneous": "material",
    "MaterialError": "material",
    "lame_factors": "material",
    "Mesh": "mesh",
    "MeshError": "mesh",
    "AbstractMode": "modes",
    "Dynamic": "modes",
    "QuasiStatic": "modes",
    "Protocol": "protocol",
    "Trajectory": "protocol",
    "piecewise_linear": "protocol",
    "push_hold_release": "protocol",
    "Result": "result",
    "Body": "scenario",
    "Scenario": "scenario",
    "ScenarioError": "scenario",
    "Switch": "scenario",
    "flat_compression": "scenario",
    "FiniteStrainError": "simulate",
    "LargeStrainWarning": "simulate",
    "simulate": "simulate",
    "AutoVolumetric": "volumetric",
    "ElementVolume": "volumetric",
    "NodalVolume": "volumetric",
}

if TYPE_CHECKING:
    from . import mesh
    from .constraints import Constraint, fixed, prescribed
    from .kinematics import Finite, Small
    from .material import Heterogeneous, Material, MaterialError, lame_factors
    from .mesh import Mesh, MeshError
    from .modes import AbstractMode, Dynamic, QuasiStatic
    from .protocol import Protocol, Trajectory, piecewise_linear, push_hold_release
    from .result import Result
    from .scenario import Body, Scenario, ScenarioError, Switch, flat_compression
    from .simulate import FiniteStrainError, LargeStrainWarning, simulate
    from .volumetric import AutoVolumetric, ElementVolume, NodalVolume


class _Package(types.ModuleType):
    """The package module: ``rheojax.simulate`` stays the function when the submodule
    of that name is first imported (Python then sets the package's attribute to the
    submodule, which the eager ``from .simulate import simulate`` used to undo)."""

    def __setattr__(self, name, value):
        if name in _FUNCTIONS and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


_FUNCTIONS = {"simulate"}
sys.modules[__name__].__class__ = _Package


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'rheojax' has no attribute {name!r}")
    where = _WHERE[name]
    if where is None:
        return importlib.import_module(f".{name}", __name__)
    value = getattr(importlib.import_module(f".{where}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE))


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
    "Heterogeneous",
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
