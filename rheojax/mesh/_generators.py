"""Mesh generators, numpy and scipy only: :func:`rectangle` (structured, a choice of
diagonal pattern), :func:`disk`, :func:`semicircle` (flat side down), :func:`polygon`
(any simple polygon outline), and in 3D :func:`box`, :func:`cylinder` and
:func:`hemisphere`. Each names its boundary node sets (``bottom``, ``top``, ...)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .._resources import check_mesh
from ._mesh import Mesh, MeshError, signed_volumes

__all__ = ["rectangle", "disk", "semicircle", "polygon", "box", "cylinder", "hemisphere"]


def _edge_sets(nodes: np.ndarray, tol: float) -> dict[str, np.ndarray]:
    lo, hi = nodes.min(0), nodes.max(0)
    # 2D: y is up (bottom/top); 3D: z is up, y is depth (front/back)
    names = (
        [("left", "right"), ("bottom", "top")]
        if nodes.shape[1] == 2
        else [("left", "right"), ("front", "back"), ("bottom", "top")]
    )
    out = {}
    for ax in range(nodes.shape[1]):
        out[names[ax][0]] = np.flatnonzero(np.abs(nodes[:, ax] - lo[ax]) <= tol)
        out[names[ax][1]] = np.flatnonzero(np.abs(nodes[:, ax] - hi[ax]) <= tol)
    return out


def rectangle(
    width: float,
    height: float,
    nx: int,
    ny: int,
    *,
    diagonal: str = "right",
    origin: tuple[float, float] = (0.0, 0.0),
) -> Mesh:
    """Structured rectangle [x0, x0 + width] x [y0, y0 + height], nx x ny cells, each
    split into two triangles.

    ``diagonal``: ``"right"`` (all cells split bottom-left to top-right), ``"left"``
    (bottom-right to top-left), ``"alternate"`` (checkerboard of the two, a
    "union-jack" pattern) or ``"crossed"`` (four triangles per cell around a centre
    node). Node sets: ``bottom``, ``top``, ``left``, ``right``, ``boundary``.
    """
    if not (width > 0 and height > 0):
        raise MeshError(f"rectangle needs width > 0 and height > 0, got {width}, {height}")
    if int(nx) != nx or int(ny) != ny or nx < 1 or ny < 1:
        raise MeshError(f"rectangle needs integer nx, ny >= 1, got nx={nx}, ny={ny}")
    if diagonal not in ("right", "left", "alternate", "crossed"):
        raise MeshError(f"diagonal must be right | left | alternate | crossed, got {diagonal!r}")
    nx, ny = int(nx), int(ny)
    check_mesh((nx + 1) * (ny + 1) + (nx * ny if diagonal == "crossed" else 0), 2)  # before building it
    xs = origin[0] + np.linspace(0.0, width, nx + 1)
    ys = origin[1] + np.linspace(0.0, height, ny + 1)
    X, Y = np.meshgrid(xs, ys)  # (ny+1, nx+1), node id = j*(nx+1) + i
    nodes = np.c_[X.ravel(), Y.ravel()]
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    i, j = i.ravel(), j.ravel()
    n00 = j * (nx + 1) + i
    n10, n01, n11 = n00 + 1, n00 + nx + 1, n00 + nx + 2
    if diagonal == "crossed":
        centre = len(nodes) + np.arange(nx * ny)
        cx = 0.5 * (nodes[n00] + nodes[n11])
        nodes = np.r_[nodes, cx]
        tris = np.concatenate(
            [np.c_[n00, n10, centre], np.c_[n10, n11, centre], np.c_[n11, n01, centre], np.c_[n01, n00, centre]]
        )
    else:
        right = np.ones_like(i, dtype=bool) if diagonal == "right" else np.zeros_like(i, dtype=bool)
        if diagonal == "alternate":
            right = (i + j) % 2 == 0
        t_right = np.concatenate([np.c_[n00, n10, n11], np.c_[n00, n11, n01]])
        t_left = np.concatenate([np.c_[n00, n10, n01], np.c_[n10, n11, n01]])
        r2 = np.r_[right, right]
        tris = np.where(r2[:, None], t_right, t_left)
    tol = 1e-9 * max(width, height)
    sets = _edge_sets(nodes, tol)
    mesh = Mesh(nodes, tris, sets)
    return mesh.with_node_set("boundary", mesh.boundary_nodes())


def _delaunay_mesh(points: np.ndarray, inside: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial import Delaunay

    tri = Delaunay(points).simplices
    cent = points[tri].mean(axis=1)
    tri = tri[inside(cent)]
    vol = signed_volumes(points, tri)
    x = points[tri]
    diam = np.max(np.linalg.norm(x[:, :, None] - x[:, None], axis=-1), axis=(1, 2))
    tri = tri[np.abs(vol) > 1e-8 * diam**2]  # hull slivers from collinear boundary points
    vol = signed_volumes(points, tri)
    tri[vol < 0] = tri[vol < 0][:, [1, 0, 2]]
    used = np.unique(tri)
    remap = -np.ones(len(points), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return points[used], remap[tri]


def _rings(radius: float, n_rings: int, full: bool) -> np.ndarray:
    pts = [np.zeros((1, 2))]
    for k in range(1, n_rings + 1):
        r = radius * k / n_rings
        if full:
            m = 6 * k
            a = 2 * np.pi * np.arange(m) / m
        else:
            m = 3 * k
            a = np.pi * np.arange(m + 1) / m
        pts.append(np.c_[r * np.cos(a), r * np.sin(a)])
    return np.concatenate(pts)


def disk(radius: float, n_rings: int = 8, *, center: tuple[float, float] = (0.0, 0.0)) -> Mesh:
    """Disk of the given radius: concentric rings (ring k has 6k nodes), Delaunay
    triangulated. Node sets: ``boundary``, ``bottom`` (lowest node), ``top``."""
    if not radius > 0:
        raise MeshError(f"disk radius must be > 0, got {radius}")
    if int(n_rings) != n_rings or n_rings < 1:
        raise MeshError(f"n_rings must be an integer >= 1, got {n_rings}")
    pts = _rings(radius, int(n_rings), True)
    r_in = radius * (1 - 1e-9)
    # a regular 6k-gon is inscribed in the circle: keep triangles inside the polygon
    nodes, tris = _delaunay_mesh(pts, lambda c: np.hypot(*c.T) < r_in)
    nodes = nodes + np.asarray(center)
    mesh = Mesh(nodes, tris)
    b = mesh.boundary_nodes()
    y = nodes[:, 1]
    return Mesh(nodes, tris, {"boundary": b, "bottom": b[[np.argmin(y[b])]], "top": b[[np.argmax(y[b])]]})


def semicircle(radius: float, n_rings: int = 8, *, center: tuple[float, float] = (0.0, 0.0)) -> Mesh:
    """Half-disk with its flat side down on y = center_y (ring k has 3k + 1 nodes).
    Node sets: ``bottom`` (the flat side), ``arc``, ``top`` (the apex), ``boundary``."""
    if not radius > 0:
        raise MeshError(f"semicircle radius must be > 0, got {radius}")
    if int(n_rings) != n_rings or n_rings < 1:
        raise MeshError(f"n_rings must be an integer >= 1, got {n_rings}")
    pts = _rings(radius, int(n_rings), False)
    pts[np.abs(pts[:, 1]) < 1e-12 * radius, 1] = 0.0
    nodes, tris = _delaunay_mesh(pts, lambda c: (np.hypot(*c.T) < radius) & (c[:, 1] > 0))
    nodes = nodes + np.asarray(center)
    mesh = Mesh(nodes, tris)
    b = mesh.boundary_nodes()
    tol = 1e-9 * radius
    bottom = np.flatnonzero(np.abs(nodes[:, 1] - center[1]) <= tol)
    arc = np.setdiff1d(b, bottom)
    arc = np.union1d(arc, bottom[np.argsort(nodes[bottom, 0])[[0, -1]]])
    top = b[[np.argmax(nodes[b, 1])]]
    return Mesh(nodes, tris, {"boundary": b, "bottom": bottom, "arc": arc, "top": top})


def _point_in_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    x, y = p[:, 0][:, None], p[:, 1][:, None]
    x0, y0 = poly[:, 0][None], poly[:, 1][None]
    x1, y1 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.sum(cond & (x < xint), axis=1) % 2 == 1


def _segment_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("pki,ki->pk", p[:, None] - a[None], ab) / np.sum(ab**2, 1)[None], 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(p[:, None] - proj, axis=-1), axis=1)


def _segments_intersect(poly: np.ndarray) -> bool:
    n = len(poly)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        for j in range(i + 1, n):
            if j == i or (j + 1) % n == i or (i + 1) % n == j:
                continue
            c, d = poly[j], poly[(j + 1) % n]
            d1, d2 = cross(a, b, c), cross(a, b, d)
            d3, d4 = cross(c, d, a), cross(c, d, b)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return True
    return False


def polygon(outline: Sequence[Sequence[float]], h: float) -> Mesh:
    """Mesh of the interior of a simple polygon (vertices in order, either sense).

    Boundary edges are subdivided to spacing ~h, the interior is filled with a
    triangular lattice of spacing h, and the points are Delaunay triangulated; triangles
    outside the outline are removed. Raises :class:`MeshError` if the outline is not
    simple or if a boundary segment is not recovered (refine ``h``, or use gmsh).
    Node sets: ``boundary``, ``bottom`` (nodes on the lowest y), ``top``.
    """
    poly = np.asarray(outline, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise MeshError("a polygon outline needs at least 3 (x, y) vertices")
    if not h > 0:
        raise MeshError(f"mesh spacing h must be > 0, got {h}")
    if _segments_intersect(poly):
        raise MeshError("the polygon outline intersects itself: it must be a simple polygon")
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    if abs(area) < 1e-14:
        raise MeshError("the polygon outline encloses no area")
    if area < 0:
        poly = poly[::-1]
    bpts = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / h)))
        bpts.append(a + (b - a) * (np.arange(n) / n)[:, None])
    bpts = np.concatenate(bpts)
    lo, hi = poly.min(0), poly.max(0)
    dy = h * np.sqrt(3) / 2
    rows = []
    for k, y in enumerate(np.arange(lo[1], hi[1] + dy, dy)):
        xs = np.arange(lo[0] + (k % 2) * h / 2, hi[0] + h, h)
        rows.append(np.c_[xs, np.full_like(xs, y)])
    grid = np.concatenate(rows)
    grid = grid[_point_in_polygon(grid, poly)]
    grid = grid[_segment_distance(grid, poly) > 0.55 * h]
    pts = np.r_[bpts, grid]
    nodes, tris = _delaunay_mesh(pts, lambda c: _point_in_polygon(c, poly))
    mesh = Mesh(nodes, tris)
    # every outline segment must be a union of mesh boundary edges
    bedges = mesh.boundary_facets()
    blen = np.sum(np.linalg.norm(nodes[bedges[:, 0]] - nodes[bedges[:, 1]], axis=1))
    plen = np.sum(np.linalg.norm(poly - np.roll(poly, -1, axis=0), axis=1))
    if abs(blen - plen) > 1e-9 * plen or abs(mesh.volumes.sum() - area * np.sign(area)) > 1e-9 * abs(area):
        raise MeshError(
            "the triangulation did not recover the polygon outline (a concave corner "
            "sharper than the spacing?): use a smaller h, or mesh with gmsh and rheojax.mesh.read"
        )
    b = mesh.boundary_nodes()
    tol = 1e-9 * float(np.max(hi - lo))
    y = nodes[:, 1]
    return Mesh(
        nodes,
        tris,
        {
            "boundary": b,
            "bottom": np.flatnonzero(np.abs(y - y.min()) <= tol),
            "top": np.flatnonzero(np.abs(y - y.max()) <= tol),
        },
    )


# ---------------------------------------------------------------------------------------
# 3D generators (linear tetrahedra); z is up
# ---------------------------------------------------------------------------------------

# the six tetrahedra of a cube around its main diagonal 0 -> 7 (vertex bits: x, y, z);
# every face diagonal runs from the lower to the higher corner, so neighbours conform
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])


def box(width: float, depth: float, height: float, nx: int, ny: int, nz: int, *, origin=(0.0, 0.0, 0.0)) -> Mesh:
    """Structured box [0, width] x [0, depth] x [0, height] (+ origin), nx x ny x nz
    cubes each cut into six tetrahedra. Node sets: ``bottom``/``top`` (z),
    ``left``/``right`` (x), ``front``/``back`` (y), ``boundary``."""
    for name, v in (("width", width), ("depth", depth), ("height", height)):
        if not v > 0:
            raise MeshError(f"box {name} must be > 0, got {v}")
    for name, v in (("nx", nx), ("ny", ny), ("nz", nz)):
        if int(v) != v or v < 1:
            raise MeshError(f"box needs integer {name} >= 1, got {v}")
    nx, ny, nz = int(nx), int(ny), int(nz)
    check_mesh((nx + 1) * (ny + 1) * (nz + 1), 3)  # before building it
    xs = origin[0] + np.linspace(0, width, nx + 1)
    ys = origin[1] + np.linspace(0, depth, ny + 1)
    zs = origin[2] + np.linspace(0, height, nz + 1)
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    nodes = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    idx = lambda i, j, k: (k * (ny + 1) + j) * (nx + 1) + i  # noqa: E731
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    corners = np.stack([idx(i + (b & 1), j + ((b >> 1) & 1), k + ((b >> 2) & 1)) for b in range(8)], axis=1)
    tets = corners[:, _KUHN].reshape(-1, 4)
    mesh = Mesh.oriented(nodes, tets, _edge_sets(nodes, 1e-9 * max(width, depth, height)))
    return mesh.with_node_set("boundary", mesh.boundary_nodes())


def cylinder(radius: float, height: float, n_rings: int = 4, nz: int = 4, *, center=(0.0, 0.0)) -> Mesh:
    """Cylinder of the given radius and height (axis z, base at z = 0): the disk mesh
    extruded in nz layers, each prism cut into three tetrahedra by the vertex-order
    rule (conforming). Node sets: ``bottom``, ``top``, ``side``, ``boundary``."""
    if not (radius > 0 and height > 0):
        raise MeshError(f"cylinder needs radius > 0 and height > 0, got {radius}, {height}")
    if int(nz) != nz or nz < 1:
        raise MeshError(f"cylinder needs an integer nz >= 1, got {nz}")
    base = disk(radius, n_rings, center=center)
    n2 = base.n_nodes
    nz = int(nz)
    zs = np.linspace(0.0, height, nz + 1)
    nodes = np.concatenate([np.c_[base.nodes, np.full(n2, z)] for z in zs])
    tri = np.sort(base.elements, axis=1)
    tets = []
    for layer in range(nz):
        a, b, c = (tri[:, m] + layer * n2 for m in range(3))
        A, B, C = a + n2, b + n2, c + n2
        tets += [np.c_[a, b, c, C], np.c_[a, b, B, C], np.c_[a, A, B, C]]
    tets = np.concatenate(tets)
    tol = 1e-9 * max(radius, height)
    r = np.hypot(nodes[:, 0] - center[0], nodes[:, 1] - center[1])
    sets = {
        "bottom": np.flatnonzero(np.abs(nodes[:, 2]) <= tol),
        "top": np.flatnonzero(np.abs(nodes[:, 2] - height) <= tol),
        "side": np.flatnonzero(r >= radius * (1 - 1e-9)),
    }
    mesh = Mesh.oriented(nodes, tets, sets)
    return mesh.with_node_set("boundary", mesh.boundary_nodes())


def hemisphere(radius: float, h: float | None = None) -> Mesh:
    """Hemisphere (flat side down on z = 0) meshed with gmsh (optional extra
    ``rheojax-fe[mesh]``). Node sets: ``bottom`` (the flat face), ``top`` (the apex),
    ``boundary``."""
    try:
        import gmsh
    except ImportError as e:  # pragma: no cover - depends on the extra
        raise ImportError("hemisphere meshes need gmsh: pip install 'rheojax-fe[mesh]'") from e
    h = radius / 5 if h is None else h
    gmsh.initialize(["-noenv"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("hemisphere")
        s = gmsh.model.occ.addSphere(0, 0, 0, radius)
        b = gmsh.model.occ.addBox(-radius, -radius, -radius, 2 * radius, 2 * radius, radius)
        gmsh.model.occ.cut([(3, s)], [(3, b)])
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.CharacteristicLengthMax", h)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        nodes = np.asarray(coords).reshape(-1, 3)
        etypes, _, enodes = gmsh.model.mesh.getElements(3)
        k = list(etypes).index(4)  # 4-node tetrahedra
        tets = np.asarray(enodes[k]).reshape(-1, 4)
    finally:
        gmsh.finalize()
    remap = {int(t): i for i, t in enumerate(tags)}
    tets = np.vectorize(remap.get)(tets)
    used = np.unique(tets)
    inv = -np.ones(len(nodes), dtype=np.int64)
    inv[used] = np.arange(len(used))
    nodes, tets = nodes[used], inv[tets]
    tol = 1e-6 * radius
    top = np.array([int(np.argmax(nodes[:, 2]))])
    mesh = Mesh.oriented(nodes, tets, {"bottom": np.flatnonzero(np.abs(nodes[:, 2]) <= tol), "top": top})
    return mesh.with_node_set("boundary", mesh.boundary_nodes())
