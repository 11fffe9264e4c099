"""Mesh generators, validation errors, meshio I/O."""

import numpy as np
import pytest

import rheojax as rj
from rheojax.mesh import Mesh, MeshError


@pytest.mark.parametrize("diagonal", ["right", "left", "alternate", "crossed"])
def test_rectangle(diagonal):
    m = rj.mesh.rectangle(0.03, 0.015, 6, 3, diagonal=diagonal)
    assert np.isclose(m.volumes.sum(), 0.03 * 0.015)
    assert np.all(m.volumes > 0)
    assert np.allclose(m.nodes[m.node_set("bottom"), 1], 0)
    assert np.allclose(m.nodes[m.node_set("top"), 1], 0.015)
    assert len(m.node_set("top")) == 7
    assert m.n_elements == (4 if diagonal == "crossed" else 2) * 18


def test_disk_and_semicircle_areas():
    n = 6
    d = rj.mesh.disk(0.02, n)
    k = 6 * n  # outer ring: regular k-gon
    assert np.isclose(d.volumes.sum(), 0.5 * k * 0.02**2 * np.sin(2 * np.pi / k))
    assert len(d.boundary_nodes()) == k
    s = rj.mesh.semicircle(0.04, n)
    k = 3 * n
    assert np.isclose(s.volumes.sum(), 0.5 * k * 0.04**2 * np.sin(np.pi / k))
    assert np.allclose(s.nodes[s.node_set("bottom"), 1], 0)
    assert len(s.node_set("bottom")) == 2 * n + 1
    assert np.isclose(s.nodes[s.node_set("top")[0], 1], 0.04)


def test_polygon_concave():
    verts = [(0, 0), (1, 0), (1, 1), (0.5, 0.4), (0, 1)]
    m = rj.mesh.polygon(verts, 0.1)
    assert np.isclose(m.volumes.sum(), 0.7)
    # boundary length equals the outline's
    e = m.boundary_facets()
    L = np.linalg.norm(m.nodes[e[:, 0]] - m.nodes[e[:, 1]], axis=1).sum()
    P = np.asarray(verts, float)
    assert np.isclose(L, np.linalg.norm(P - np.roll(P, -1, 0), axis=1).sum())
    # clockwise input gives the same mesh area
    assert np.isclose(rj.mesh.polygon(verts[::-1], 0.1).volumes.sum(), 0.7)


def test_mesh_errors_name_the_element():
    nodes = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], float)
    with pytest.raises(MeshError, match=r"element 1 \(nodes \[1, 2, 3\]\) is inverted"):
        Mesh(nodes, [[0, 1, 2], [1, 2, 3]])
    with pytest.raises(MeshError, match=r"element 0 .* is degenerate"):
        Mesh(np.array([[0, 0], [1, 0], [2, 0]], float), [[0, 1, 2]])
    with pytest.raises(MeshError, match="element 0 refers to node"):
        Mesh(nodes, [[0, 1, 7]])
    with pytest.raises(MeshError, match=r"shape \(m, 3\)"):
        Mesh(nodes, [[0, 1, 2, 3]])
    with pytest.raises(MeshError, match="non-finite"):
        Mesh(np.array([[0, 0], [1, np.nan], [0, 1]]), [[0, 1, 2]])
    fixed = Mesh.oriented(nodes, [[0, 1, 2], [1, 2, 3]])
    assert np.all(fixed.volumes > 0)
    with pytest.raises(MeshError, match="intersects itself"):
        rj.mesh.polygon([(0, 0), (1, 1), (1, 0), (0, 1)], 0.1)
    with pytest.raises(MeshError, match="nx, ny >= 1"):
        rj.mesh.rectangle(1, 1, 0, 2)
    with pytest.raises(MeshError, match="radius must be > 0"):
        rj.mesh.disk(-1.0)


def test_meshio_round_trip(tmp_path):
    pytest.importorskip("meshio")
    m = rj.mesh.semicircle(0.04, 4)
    for ext in ("vtu", "msh"):
        p = tmp_path / f"m.{ext}"
        m.write(p)
        r = rj.mesh.read(p)
        assert r.dim == 2
        assert np.allclose(r.nodes, m.nodes)
        assert np.array_equal(r.elements, m.elements)
        if ext == "vtu":
            assert np.array_equal(r.node_set("bottom"), m.node_set("bottom"))
    with pytest.raises(FileNotFoundError):
        rj.mesh.read(tmp_path / "missing.vtu")


def test_node_selection():
    m = rj.mesh.rectangle(2.0, 1.0, 4, 2)
    left_half = m.select(lambda x, y: x < 1.0 + 1e-12)
    assert len(left_half) == 3 * 3
    assert np.array_equal(m.nodes_at(0, 0.0), m.node_set("left"))
    with pytest.raises(KeyError, match="no node set 'lid'"):
        m.node_set("lid")
