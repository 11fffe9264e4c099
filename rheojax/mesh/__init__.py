"""Meshes: the immutable :class:`Mesh` of linear triangles (2D) or tetrahedra (3D) with
named node sets, its generators, and meshio file reading."""

from __future__ import annotations

from ._generators import box, cylinder, disk, hemisphere, polygon, rectangle, semicircle
from ._mesh import Mesh, MeshError, centroids, element_groups, signed_volumes
from ._read import read

__all__ = [
    "Mesh",
    "MeshError",
    "rectangle",
    "disk",
    "semicircle",
    "polygon",
    "box",
    "cylinder",
    "hemisphere",
    "read",
    "signed_volumes",
    "centroids",
    "element_groups",
]
