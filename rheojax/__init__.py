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
_REEXPORTED = ("sim", "fe")  # every public name of these is a name of the package
_NAMES = {"Mesh": "mesh", "MeshError": "mesh", "ResourceError": "_resources"}

if TYPE_CHECKING:
    from . import estimate, fe, io, mesh, plot, sim, sweep  # noqa: F401
    from ._resources import ResourceError  # noqa: F401
    from .fe import *  # noqa: F403
    from .mesh import Mesh, MeshError  # noqa: F401
    from .sim import *  # noqa: F403


def _where(name: str) -> str | None:
    if name in _NAMES:
        return _NAMES[name]
    for sub in _REEXPORTED:
        if name in importlib.import_module(f".{sub}", __name__).__all__:
            return sub
    return None


def __getattr__(name: str):
    if name in _SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    where = None if name.startswith("__") else _where(name)
    if where is None:
        raise AttributeError(f"module 'rheojax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{where}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    names = {n for sub in _REEXPORTED for n in importlib.import_module(f".{sub}", __name__).__all__}
    return sorted(set(globals()) | set(_SUBPACKAGES) | set(_NAMES) | names)


__version__ = "0.1.0"
