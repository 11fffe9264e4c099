"""Reading meshes through meshio: triangles (2D) and tetrahedra (3D), node sets from
point data and gmsh physical groups."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._mesh import Mesh, MeshError, require_meshio

__all__ = ["read"]


def read(path: str | Path, *, orient: bool = False) -> Mesh:
    """Read a triangle (2D) or tetrahedron (3D) mesh through meshio.

    A 2D mesh stored with a zero z column is read as 2D. Point data named
    ``set:<name>`` (as written by :meth:`Mesh.write`) become node sets; gmsh physical
    groups on points/lines become node sets too. ``orient=True`` flips negatively
    oriented elements instead of rejecting them.
    """
    meshio = require_meshio()
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"mesh file {path} does not exist")
    m = meshio.read(str(path))
    tets = [c.data for c in m.cells if c.type == "tetra"]
    tris = [c.data for c in m.cells if c.type == "triangle"]
    pts = np.asarray(m.points, dtype=np.float64)
    if tets:
        elements, nodes = np.concatenate(tets), pts[:, :3]
    elif tris:
        elements = np.concatenate(tris)
        if pts.shape[1] == 3 and np.ptp(pts[:, 2]) > 1e-12 * max(np.ptp(pts), 1e-300):
            raise MeshError(f"{path}: triangles that are not in a plane z = const")
        nodes = pts[:, :2]
    else:
        raise MeshError(f"{path}: no triangle or tetra cells (found {[c.type for c in m.cells]})")
    used = np.unique(elements)
    if len(used) < len(nodes):  # drop orphan points (e.g. gmsh geometry points)
        remap = -np.ones(len(nodes), dtype=np.int64)
        remap[used] = np.arange(len(used))
        elements = remap[elements]
        old_index = used
        nodes = nodes[used]
    else:
        remap = np.arange(len(nodes))
        old_index = np.arange(len(nodes))
    sets = {}
    for key, val in m.point_data.items():
        if key.startswith("set:"):
            val = np.asarray(val)[old_index]
            sets[key[4:]] = np.flatnonzero(val > 0)
    # gmsh physical groups on lower-dimensional cells
    names = {int(v[0]): k for k, v in (m.field_data or {}).items()}
    phys = m.cell_data.get("gmsh:physical")
    if phys is not None:
        for block, tags in zip(m.cells, phys):
            if (
                block.type in ("vertex", "line", "triangle")
                and not (tris and block.type == "triangle")
                and not (tets and block.type == "tetra")
            ):
                for tag in np.unique(tags):
                    name = names.get(int(tag), f"physical{int(tag)}")
                    nn = remap[np.unique(block.data[tags == tag])]
                    nn = nn[nn >= 0]
                    sets[name] = np.union1d(sets.get(name, np.zeros(0, np.int64)), nn)
    return (Mesh.oriented if orient else Mesh)(nodes, elements, sets)
