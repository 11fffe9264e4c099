r"""Nodal frames: rotated coordinates at nodes pressed by slanted frictionless faces.

A frictionless contact constrains one component of a node's displacement, the one
along the face normal n, and leaves the others free. The constraint machinery is
dof-wise -- a constrained dof follows its target, a free one obeys the equations of
motion -- which is exactly right when n is a coordinate axis. For any other face the
node's dofs are expressed in a frame whose axis a (the coordinate axis closest to n)
*is* n: with R_k the frame of node k (orthogonal, columns = its axes in global
coordinates) and T the block diagonal of the R_k,

.. math:: u = T\,\tilde u, \qquad \tilde K = T^\mathsf{T} K T, \qquad
          \tilde f = T^\mathsf{T} f, \qquad \tilde M = T^\mathsf{T} M T,

n·u_k is the single dof ũ_{k,a}, and the dof-wise machinery applies unchanged to the
rotated system. The multipliers come out rotated as well (λ = T λ̃). A node that is not
in such a contact keeps R_k = I, and so does every node of a face whose normal is an
axis (:func:`face_frame` is the identity there), so the rotation changes nothing where
none is needed.

T is block diagonal per node, so the rotated matrices live on the same sparsity
pattern (a node pair's d x d block is complete in a finite-element pattern) and the
band layout, which keeps a node's dofs together, is unchanged.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = ["face_frame", "is_axis_aligned", "BlockMap", "block_map", "rotate_dofs", "rotate_values"]


def is_axis_aligned(normals: Float[ArrayLike, "F d"]) -> np.ndarray:
    """Whether each unit normal (F, d) is a coordinate axis (±x, ±y or ±z)."""
    n = np.abs(np.asarray(normals, dtype=float))
    return np.isclose(n.max(axis=1), 1.0) & np.isclose(n.min(axis=1), 0.0)


def face_frame(n: Float[ArrayLike, "*b d"]) -> Float[Array, "*b d d"]:
    """The frame of a node pressed by a face with unit normal ``n`` (..., d): the
    orthogonal matrix (..., d, d) whose column a, for a the axis of n's largest
    component, is σn (σ = the sign of that component), and whose other columns are the
    remaining coordinate axes made orthogonal to it (Gram-Schmidt, in axis order).
    For n = ±e_a it is the identity."""
    n = jnp.asarray(n)
    d = n.shape[-1]
    a = jnp.argmax(jnp.abs(n), axis=-1)
    sigma = jnp.sign(jnp.take_along_axis(n, a[..., None], axis=-1))
    m = sigma * n
    eye = jnp.eye(d, dtype=n.dtype)
    cols = []
    for j in range(d):
        e = jnp.broadcast_to(eye[j], n.shape)
        r = e - jnp.sum(e * m, axis=-1, keepdims=True) * m
        for i, c in enumerate(cols):
            # c_a = m is projected out above already; the other earlier columns here
            w = jnp.where((a == i)[..., None], 0.0, jnp.sum(e * c, axis=-1, keepdims=True))
            r = r - w * c
        is_a = (a == j)[..., None]
        nrm2 = jnp.sum(r * r, axis=-1, keepdims=True)
        r = r / jnp.sqrt(jnp.where(is_a, 1.0, nrm2))  # guarded: the unused branch stays finite
        cols.append(jnp.where(is_a, m, r))
    return jnp.stack(cols, axis=-1)


def rotate_dofs(
    x: Float[Array, "ndof ..."], frames: Float[Array, "n d d"], *, inverse: bool = False
) -> Float[Array, "ndof ..."]:
    """x̃ = Tᵀ x (global -> frames), or T x̃ with ``inverse`` (frames -> global), for a
    dof vector (or a dof x k array) ``x``."""
    n, d = frames.shape[0], frames.shape[1]
    xb = x.reshape((n, d) + x.shape[1:])
    spec = "nij,nj...->ni..." if inverse else "nji,nj...->ni..."
    return jnp.einsum(spec, frames, xb).reshape(x.shape)


class BlockMap(eqx.Module):
    """Where the d x d node block of every entry of a sparse pattern lies: entry e
    couples dof (p, i) with dof (q, j); ``index[e, k, l]`` is the entry coupling (p, k)
    with (q, l). Static (numpy), made once per pattern."""

    index: Int[np.ndarray, "nnz d d"]
    row_node: Int[np.ndarray, " nnz"]
    col_node: Int[np.ndarray, " nnz"]
    row_comp: Int[np.ndarray, " nnz"]
    col_comp: Int[np.ndarray, " nnz"]


def block_map(rows: Int[np.ndarray, " nnz"], cols: Int[np.ndarray, " nnz"], n_dof: int, dim: int) -> BlockMap:
    """:class:`BlockMap` of the coalesced pattern (rows, cols) on ``n_dof`` dofs.

    Raises:
        ValueError: a node block of the pattern is incomplete (then no rotation of the
            nodes keeps the pattern).
    """
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    key = rows * n_dof + cols
    order = np.argsort(key, kind="stable")
    skey = key[order]
    p, i = rows // dim, rows % dim
    q, j = cols // dim, cols % dim
    k = np.arange(dim)
    want = (p[:, None, None] * dim + k[None, :, None]) * n_dof + (q[:, None, None] * dim + k[None, None, :])
    loc = np.searchsorted(skey, want)
    loc = np.minimum(loc, len(skey) - 1)
    if not np.all(skey[loc] == want):
        raise ValueError("the sparsity pattern has incomplete node blocks: nodal frames cannot rotate it")
    return BlockMap(order[loc], p, q, i, j)


def rotate_values(values: Float[Array, " nnz"], bmap: BlockMap, frames: Float[Array, "n d d"]) -> Float[Array, " nnz"]:
    """The values of Tᵀ A T on the same pattern, for A given by ``values``:
    (Tᵀ A T)_{(p,i),(q,j)} = Σ_kl R_p[k, i] A_{(p,k),(q,l)} R_q[l, j]."""
    ri = frames[bmap.row_node, :, bmap.row_comp]  # (nnz, d): R_p[:, i]
    rj = frames[bmap.col_node, :, bmap.col_comp]  # (nnz, d): R_q[:, j]
    blocks = jnp.asarray(values)[bmap.index]  # (nnz, d, d): A_{(p,k),(q,l)}
    return jnp.einsum("ek,ekl,el->e", ri, blocks, rj)
