"""Meshes: an immutable pytree of nodes, simplices and named node sets.

A :class:`Mesh` holds reference node coordinates ``nodes`` (n, d), simplex connectivity
``elements`` (m, d + 1) -- linear triangles in 2D, linear tetrahedra in 3D -- and named
node sets (``"bottom"``, ``"top"``, ...). It is an ``equinox.Module``: frozen, a pytree,
safe to close over in ``jax.jit``.

The generators are :mod:`rheojax.mesh._mesh._generators`; :func:`rheojax.mesh.read` and
:meth:`Mesh.write` go through meshio (optional extra ``rheojax-fe[mesh]``).

Every element must be positively oriented (counter-clockwise triangles, right-handed
tetrahedra) and non-degenerate; a violation raises :class:`MeshError` naming the
element.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import equinox as eqx
import numpy as np
from jaxtyping import ArrayLike, Float, Int

__all__ = ["Mesh", "MeshError", "signed_volumes", "centroids", "element_groups", "require_meshio"]


class MeshError(ValueError):
    """A mesh is malformed (bad shapes, inverted or degenerate elements, ...)."""


def signed_volumes(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Signed area (2D) or volume (3D) of each simplex; positive when well oriented."""
    x = nodes[elements]  # (m, k, d)
    edges = x[:, 1:, :] - x[:, :1, :]  # (m, d, d)
    d = nodes.shape[1]
    return np.linalg.det(edges) / math.factorial(d)


def _check(nodes: np.ndarray, elements: np.ndarray) -> None:
    if nodes.ndim != 2 or nodes.shape[1] not in (2, 3):
        raise MeshError(f"nodes must have shape (n, 2) or (n, 3), got {nodes.shape}")
    d = nodes.shape[1]
    if elements.ndim != 2 or elements.shape[1] != d + 1:
        raise MeshError(f"elements must have shape (m, {d + 1}) for a {d}D mesh, got {elements.shape}")
    if not np.all(np.isfinite(nodes)):
        bad = int(np.argwhere(~np.isfinite(nodes))[0, 0])
        raise MeshError(f"node {bad} has a non-finite coordinate {nodes[bad].tolist()}")
    if elements.size == 0:
        raise MeshError("the mesh has no elements")
    if elements.min() < 0 or elements.max() >= len(nodes):
        bad = int(np.argwhere((elements < 0) | (elements >= len(nodes)))[0, 0])
        raise MeshError(f"element {bad} refers to node(s) {elements[bad].tolist()} outside 0..{len(nodes) - 1}")
    vol = signed_volumes(nodes, elements)
    x = nodes[elements]
    diam = np.max(np.linalg.norm(x[:, :, None, :] - x[:, None, :, :], axis=-1), axis=(1, 2))
    scale = diam**d / math.factorial(d)
    degenerate = np.abs(vol) <= 1e-10 * np.maximum(scale, np.finfo(float).tiny)
    if np.any(degenerate):
        bad = int(np.argmax(degenerate))
        raise MeshError(
            f"element {bad} (nodes {elements[bad].tolist()}) is degenerate: "
            f"its {'area' if d == 2 else 'volume'} is {vol[bad]:.3e}"
        )
    if np.any(vol < 0):
        bad = int(np.argmax(vol < 0))
        raise MeshError(
            f"element {bad} (nodes {elements[bad].tolist()}) is inverted: signed "
            f"{'area' if d == 2 else 'volume'} {vol[bad]:.3e} < 0. Order its nodes "
            f"{'counter-clockwise' if d == 2 else 'right-handed'}, or build the mesh with "
            "Mesh.oriented(nodes, elements)"
        )


class Mesh(eqx.Module):
    """Linear simplex mesh (triangles in 2D, tetrahedra in 3D).

    Attributes:
        nodes: reference coordinates, shape (n, d), metres.
        elements: node indices of each simplex, shape (m, d + 1), positively oriented.
        node_sets: named index arrays into ``nodes`` (e.g. ``"bottom"``, ``"top"``).
    """

    nodes: Float[np.ndarray, "n d"]
    elements: Int[np.ndarray, "m k"]
    node_sets: dict[str, np.ndarray]

    def __init__(
        self,
        nodes: ArrayLike | Sequence[Sequence[float]],
        elements: ArrayLike | Sequence[Sequence[int]],
        node_sets: Mapping[str, Sequence[int] | np.ndarray] | None = None,
    ):
        nodes = np.asarray(nodes, dtype=np.float64)
        elements = np.asarray(elements)
        if not np.issubdtype(elements.dtype, np.integer):
            if elements.size and np.any(elements != np.round(elements)):
                raise MeshError("element connectivity must be integer node indices")
            elements = elements.astype(np.int64)
        elements = elements.astype(np.int64)
        _check(nodes, elements)
        sets = {}
        for name, idx in (node_sets or {}).items():
            idx = np.unique(np.asarray(idx, dtype=np.int64))
            if idx.size and (idx.min() < 0 or idx.max() >= len(nodes)):
                raise MeshError(f"node set {name!r} refers to nodes outside 0..{len(nodes) - 1}")
            sets[name] = idx
        self.nodes = nodes
        self.elements = elements
        self.node_sets = sets

    # -- construction helpers -------------------------------------------------------
    @classmethod
    def oriented(cls, nodes, elements, node_sets=None) -> Mesh:
        """Build a mesh after flipping negatively oriented elements (degenerate ones
        still raise)."""
        nodes = np.asarray(nodes, dtype=np.float64)
        elements = np.array(elements, dtype=np.int64)
        vol = signed_volumes(nodes, elements)
        flip = vol < 0
        elements[flip, 0], elements[flip, 1] = elements[flip, 1], elements[flip, 0].copy()
        return cls(nodes, elements, node_sets)

    def with_node_set(self, name: str, idx) -> Mesh:
        """A copy with one more (or a replaced) named node set."""
        sets = dict(self.node_sets)
        sets[name] = np.asarray(idx)
        return Mesh(self.nodes, self.elements, sets)

    # -- geometry ---------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return int(self.nodes.shape[1])

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.elements.shape[0])

    @property
    def volumes(self) -> np.ndarray:
        """Element areas (2D) or volumes (3D)."""
        return signed_volumes(self.nodes, self.elements)

    @property
    def size(self) -> float:
        """Diameter of the bounding box."""
        return float(np.linalg.norm(self.nodes.max(0) - self.nodes.min(0)))

    def boundary_facets(self) -> np.ndarray:
        """Facets (edges in 2D, triangles in 3D) that belong to exactly one element."""
        k = self.elements.shape[1]
        faces = np.concatenate([np.delete(self.elements, i, axis=1) for i in range(k)], axis=0)
        key = np.sort(faces, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return faces[counts[inv.ravel()] == 1]

    def boundary_nodes(self) -> np.ndarray:
        return np.unique(self.boundary_facets())

    def select(self, predicate: Callable[..., np.ndarray], *, boundary_only: bool = False) -> np.ndarray:
        """Indices of nodes where ``predicate(x, y[, z])`` is true (vectorised)."""
        mask = np.asarray(predicate(*self.nodes.T), dtype=bool)
        if mask.shape != (self.n_nodes,):
            raise MeshError("a node predicate must return one boolean per node")
        idx = np.flatnonzero(mask)
        if boundary_only:
            idx = np.intersect1d(idx, self.boundary_nodes())
        return idx

    def nodes_at(self, axis: int, value: float, tol: float | None = None) -> np.ndarray:
        """Nodes whose coordinate ``axis`` equals ``value`` (to ``tol``, default 1e-9 of
        the mesh size)."""
        tol = 1e-9 * self.size if tol is None else tol
        return np.flatnonzero(np.abs(self.nodes[:, axis] - value) <= tol)

    def node_set(self, name: str) -> np.ndarray:
        try:
            return self.node_sets[name]
        except KeyError:
            raise KeyError(f"no node set {name!r}; this mesh has {sorted(self.node_sets)}") from None

    # -- I/O --------------------------------------------------------------------------
    def write(self, path: str | Path, point_data: Mapping[str, np.ndarray] | None = None) -> None:
        """Write through meshio (format from the extension: .msh, .vtu, .xdmf, ...).

        XDMF goes through h5py (meshio stores its heavy data in HDF5), which the
        ``mesh`` extra installs.
        """
        meshio = require_meshio()
        cell = "triangle" if self.dim == 2 else "tetra"
        pts = self.nodes if self.dim == 3 else np.c_[self.nodes, np.zeros(self.n_nodes)]
        m = meshio.Mesh(pts, [(cell, self.elements)], point_data=dict(point_data or {}))
        for name, idx in self.node_sets.items():
            mask = np.zeros(self.n_nodes, dtype=np.int32)
            mask[idx] = 1
            m.point_data[f"set:{name}"] = mask
        m.write(str(path))


def centroids(mesh: Mesh) -> Float[np.ndarray, "m d"]:
    """The centroid of every element, (m, d)."""
    return mesh.nodes[mesh.elements].mean(axis=1)


def element_groups(mesh: Mesh, *regions: Callable[[np.ndarray], np.ndarray]) -> Int[np.ndarray, " m"]:
    """Group indices of the elements (for :class:`rheojax.Heterogeneous`): 0 for the
    elements in none of the ``regions``, k for those whose centroid region k (a
    function of the centroids (m, d) -> bool (m,)) holds (the last region wins where
    several do). E.g. a two-layer sample: ``element_groups(mesh, lambda x: x[:, 1] > h / 2)``."""
    c = centroids(mesh)
    out = np.zeros(len(c), dtype=int)
    for k, region in enumerate(regions, start=1):
        inside = np.asarray(region(c), dtype=bool)
        if inside.shape != (len(c),):
            raise MeshError(f"region {k} must return one bool per element ({len(c)}), got shape {inside.shape}")
        out[inside] = k
    return out


def require_meshio():
    try:
        import meshio
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError("reading and writing mesh files needs meshio: pip install 'rheojax-fe[mesh]'") from e
    return meshio
