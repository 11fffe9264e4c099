"""rheojax: JAX-differentiable finite elements for rheological objects.

Wang & Hirai's parallel five-element model with dual-moduli dashpots, Lagrange-
multiplier constraints with CSM stabilisation, diffrax time integration (dynamic and
quasi-static), the paper's analytic force model, and parameter estimation.

The public API, by layer (each a subpackage; its underscored modules are internals):

- :mod:`rheojax.mesh`: meshes and their generators;
- :mod:`rheojax.fe`: the discretisation (kinematics and volumetric choices);
- :mod:`rheojax.sim`: materials, protocols, constraints, instruments, scenarios, modes,
  :func:`simulate` -- re-exported here;
- :mod:`rheojax.io`: scenario and experiment files, outputs;
- :mod:`rheojax.estimate`: the analytic and FE estimation routes;
- :mod:`rheojax.sweep`: batches over parameter sets;
- :mod:`rheojax.plot`: figures.

Needs 64-bit floats: ``jax.config.update("jax_enable_x64", True)`` before use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# Names are imported on first use (PEP 562), so that ``rheojax.cli`` can set up its
# process (equinox's error mode, JAX's cache) before JAX and equinox are imported.
_SUBPACKAGES = ("mesh", "fe", "sim", "io", "estimate", "sweep", "plot")
_WHERE = {
    "Mesh": "mesh",
    "MeshError": "mesh",
    "AbstractKinematics": "fe",
    "Small": "fe",
    "Finite": "fe",
    "AbstractVolumetric": "fe",
    "ElementVolume": "fe",
    "NodalVolume": "fe",
    "AutoVolumetric": "fe",
    "ResourceError": "_resources",
    **{
        name: "sim"
        for name in (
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
            "SolverOptions",
            "ScenarioError",
            "flat_compression",
            "Result",
            "RunMonitor",
            "simulate",
            "SimulationError",
            "FiniteStrainError",
            "StepLimitError",
            "EventLimitError",
            "LargeStrainWarning",
            "ConstraintWarning",
            "LockingWarning",
        )
    },
}

if TYPE_CHECKING:
    from . import estimate, fe, io, mesh, plot, sim, sweep
    from ._resources import ResourceError
    from .fe import (
        AbstractKinematics,
        AbstractVolumetric,
        AutoVolumetric,
        ElementVolume,
        Finite,
        NodalVolume,
        Small,
    )
    from .mesh import Mesh, MeshError
    from .sim import (
        AbstractMode,
        Body,
        Constraint,
        ConstraintWarning,
        Dynamic,
        EventLimitError,
        FiniteStrainError,
        Heterogeneous,
        Instrument,
        LargeStrainWarning,
        LockingWarning,
        Material,
        MaterialError,
        Protocol,
        QuasiStatic,
        Result,
        RunMonitor,
        Scenario,
        ScenarioError,
        SimulationError,
        SolverOptions,
        StepLimitError,
        Switch,
        Trajectory,
        box_instrument,
        fixed,
        flat_compression,
        halfplane,
        halfspace,
        lame_factors,
        piecewise_linear,
        polygon_instrument,
        prescribed,
        push_hold_release,
        rectangle_instrument,
        simulate,
        square,
    )


def __getattr__(name: str):
    if name in _SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    if name not in _WHERE:
        raise AttributeError(f"module 'rheojax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE) | set(_SUBPACKAGES))


__version__ = "0.1.0"

__all__ = [
    "mesh",
    "fe",
    "sim",
    "io",
    "estimate",
    "sweep",
    "plot",
    "Mesh",
    "MeshError",
    "AbstractKinematics",
    "Small",
    "Finite",
    "AbstractVolumetric",
    "ElementVolume",
    "NodalVolume",
    "AutoVolumetric",
    "ResourceError",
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
    "SolverOptions",
    "ScenarioError",
    "flat_compression",
    "Result",
    "RunMonitor",
    "simulate",
    "SimulationError",
    "FiniteStrainError",
    "StepLimitError",
    "EventLimitError",
    "LargeStrainWarning",
    "ConstraintWarning",
    "LockingWarning",
]
