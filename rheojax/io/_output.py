"""Writing simulation results: arrays (``.npz``) and ParaView time series (``.vtu`` +
``.pvd``). The force CSV is written by :func:`rheojax.io.write_force_csv`, which
reads the same format."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..mesh._mesh import require_meshio

__all__ = ["write_result_npz", "write_vtu_series"]


def write_result_npz(path: str | Path, result: Any, **extra) -> None:
    """Arrays ``t``, ``nodes``, ``triangles`` (or ``tetrahedra``), ``u`` (T, n, d, metres),
    ``force``, ``lam`` (multipliers), ``reactions`` and ``reaction_names``."""
    mesh = result.mesh
    key = "triangles" if mesh.dim == 2 else "tetrahedra"
    np.savez_compressed(
        path,
        t=np.asarray(result.ts),
        nodes=mesh.nodes,
        **{key: mesh.elements},
        u=np.asarray(result.u),
        force=np.asarray(result.force),
        lam=np.asarray(result.lam),
        reactions=np.asarray(result.reactions),
        reaction_names=np.asarray(result.names),
        **extra,
    )


# ---------------------------------------------------------------------------------------
# Experiments: a scenario file without [material], with a [data] section


def write_vtu_series(result, directory, name: str = "rheojax", *, every: int = 1) -> Path:
    """One .vtu file per saved time (point data ``displacement`` and ``multiplier``)
    and a ParaView collection ``<name>.pvd`` that lists them with their times."""
    meshio = require_meshio()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    mesh = result.mesh
    cell = "triangle" if mesh.dim == 2 else "tetra"
    pad = (lambda a: np.c_[a, np.zeros(len(a))]) if mesh.dim == 2 else (lambda a: a)
    ts = np.asarray(result.ts)
    u = np.asarray(result.u)
    lam = np.asarray(result.lam)
    entries = []
    for k in range(0, len(ts), every):
        fname = f"{name}_{k:05d}.vtu"
        m = meshio.Mesh(
            pad(mesh.nodes), [(cell, mesh.elements)], point_data={"displacement": pad(u[k]), "multiplier": pad(lam[k])}
        )
        m.write(str(directory / fname))
        entries.append(f'    <DataSet timestep="{float(ts[k])!r}" part="0" file="{fname}"/>')
    pvd = directory / f"{name}.pvd"
    pvd.write_text(
        '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
        + "\n".join(entries)
        + "\n  </Collection>\n</VTKFile>\n"
    )
    return pvd
