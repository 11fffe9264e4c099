"""Nodal frames (rheojax.fe._frames): the face frame, rotated dof vectors and rotated
matrices on the assembly's pattern, against dense linear algebra."""

import jax.numpy as jnp
import numpy as np
import pytest

import rheojax as rj
from rheojax.fe._frames import block_map, face_frame, is_axis_aligned, rotate_dofs, rotate_values


@pytest.mark.parametrize("dim", [2, 3])
def test_face_frame_is_orthogonal_has_the_normal_as_its_axis_and_is_the_identity_on_axes(dim):
    rng = np.random.default_rng(dim)
    n = rng.normal(size=(200, dim))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    R = np.asarray(face_frame(jnp.asarray(n)))
    eye = np.eye(dim)
    assert np.abs(np.einsum("bki,bkj->bij", R, R) - eye).max() <= 1e-14
    a = np.argmax(np.abs(n), axis=1)
    sigma = np.sign(n[np.arange(len(n)), a])
    assert np.abs(R[np.arange(len(n)), :, a] - sigma[:, None] * n).max() <= 1e-15
    axes = np.concatenate([eye, -eye])
    assert np.all(is_axis_aligned(axes)) and not np.any(is_axis_aligned(n))
    assert np.array_equal(np.asarray(face_frame(jnp.asarray(axes))), np.broadcast_to(eye, (2 * dim, dim, dim)))
    # a normal close to an axis gives a frame close to the identity (no flips)
    near = eye[dim - 1] + 1e-3 * rng.normal(size=dim)
    assert np.abs(np.asarray(face_frame(jnp.asarray(near / np.linalg.norm(near)))) - eye).max() < 1e-2


@pytest.mark.parametrize("dim", [2, 3])
def test_rotated_values_and_vectors_equal_the_dense_rotation(dim):
    """Tᵀ K T on the pattern (stiffness and consistent mass), Tᵀ x and T x̃, for random
    frames at every node; the lumped mass is the same for every component of a node,
    which is why the dynamic mode leaves it unrotated."""
    mesh = rj.mesh.rectangle(0.03, 0.015, 4, 2) if dim == 2 else rj.mesh.box(0.02, 0.02, 0.01, 2, 2, 1)
    asm = rj.Scenario.build(mesh, [rj.fixed("bottom", mesh.node_set("bottom"))], 1.0).discretisation.asm
    rng = np.random.default_rng(0)
    n = rng.normal(size=(mesh.n_nodes, dim))
    R = face_frame(jnp.asarray(n / np.linalg.norm(n, axis=1, keepdims=True)))
    T = np.zeros((asm.n_dof, asm.n_dof))
    for k in range(mesh.n_nodes):
        T[k * dim : (k + 1) * dim, k * dim : (k + 1) * dim] = np.asarray(R[k])
    bmap = block_map(asm.rows, asm.cols, asm.n_dof, dim)
    for values in (asm.stiffness(0.7, 0.3), jnp.asarray(asm.mass_consistent)):
        A = asm.dense(values)
        got = asm.dense(rotate_values(values, bmap, R))
        assert np.abs(got - T.T @ A @ T).max() <= 1e-13 * np.abs(A).max()
        assert np.abs(got - A).max() > 1e-3 * np.abs(A).max()  # the frames do rotate
    x = rng.normal(size=(asm.n_dof, 3))
    assert np.abs(np.asarray(rotate_dofs(jnp.asarray(x), R)) - T.T @ x).max() <= 1e-14
    assert np.abs(np.asarray(rotate_dofs(jnp.asarray(x), R, inverse=True)) - T @ x).max() <= 1e-14
    lumped = asm.mass_lumped.reshape(-1, dim)
    assert np.array_equal(lumped, np.repeat(lumped[:, :1], dim, axis=1))


def test_an_incomplete_node_block_is_refused():
    rows, cols = np.array([0, 0, 1, 1, 2]), np.array([0, 1, 0, 1, 2])  # node 1's block lacks (3, 3) ...
    with pytest.raises(ValueError, match="incomplete node blocks"):
        block_map(rows, cols, 4, 2)
