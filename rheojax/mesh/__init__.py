"""Meshes: the immutable :class:`Mesh` of linear triangles (2D) or tetrahedra (3D) with
named node sets, its generators, and meshio file reading."""

from __future__ import annotations

from ._mesh import (
    Mesh,
    MeshError,
    box,
    centroids,
    cylinder,
    disk,
    element_groups,
    hemisphere,
    polygon,
    read,
    rectangle,
    semicircle,
    signed_volumes,
)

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
