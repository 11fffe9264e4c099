r"""3 x 3 tensor algebra entry by entry, for the element laws at finite strain.

A :data:`Tensor3` is a 3 x 3 nested tuple whose entries are arrays of one shape (for
instance ``(N, m)``: branches and elements) or Python numbers. The numbers are the
structure: in plane strain F₁₃ = F₂₃ = F₃₁ = F₃₂ = 0 and F₃₃ = 1, and every product,
sum, determinant and inverse below folds them while the program is traced, so a 2D
element law only computes its 2 x 2 block and its out-of-plane entry.

Why entries and not arrays of shape (..., 3, 3): XLA on CPU evaluates a batched 3 x 3
matrix product as a loop over tiny dense products, and it cannot fuse a chain of them
with the elementwise work around it. Written entry by entry, a whole element law (F,
b_e, τ, the flow rule, and their derivatives) is elementwise arithmetic on
element-length vectors, which XLA fuses into a few vectorised loops.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = [
    "Entry",
    "Tensor3",
    "tensor",
    "of",
    "to_array",
    "add",
    "mul",
    "sub",
    "scale",
    "shift",
    "matmul",
    "transpose",
    "det",
    "inverse",
    "trace",
    "ddot",
]

Entry = Float[Array, "..."] | float
Tensor3 = tuple[tuple[Entry, Entry, Entry], tuple[Entry, Entry, Entry], tuple[Entry, Entry, Entry]]


def _number(a) -> bool:
    return isinstance(a, (int, float))


def mul(a: Entry, b: Entry) -> Entry:
    """a·b, folding the structural 0 and 1."""
    if (_number(a) and a == 0) or (_number(b) and b == 0):
        return 0.0
    if _number(a) and a == 1:
        return b
    if _number(b) and b == 1:
        return a
    return a * b


def add(a: Entry, b: Entry) -> Entry:
    """a + b, folding a structural 0."""
    if _number(a) and a == 0:
        return b
    if _number(b) and b == 0:
        return a
    return a + b


def sub(a: Entry, b: Entry) -> Entry:
    """a - b, folding a structural 0."""
    if _number(b) and b == 0:
        return a
    if _number(a) and a == 0:
        return mul(-1.0, b)
    return a - b


def tensor(f) -> Tensor3:
    """The tensor whose (i, j) entry is f(i, j)."""
    r0, r1, r2 = ((f(i, 0), f(i, 1), f(i, 2)) for i in range(3))
    return (r0, r1, r2)


def of(A: Float[Array, "... 3 3"]) -> Tensor3:
    """The entries of dense 3 x 3 tensors (no structure)."""
    return tensor(lambda i, j: A[..., i, j])


def to_array(A: Tensor3) -> Float[Array, "... 3 3"]:
    """The dense (..., 3, 3) array of A (its numbers broadcast to its arrays' shape)."""
    arrays = [a for row in A for a in row if not _number(a)]
    shape = jnp.broadcast_shapes(*(jnp.shape(a) for a in arrays))
    dtype = jnp.result_type(*arrays)
    rows = [jnp.stack([jnp.broadcast_to(jnp.asarray(a, dtype), shape) for a in row], axis=-1) for row in A]
    return jnp.stack(rows, axis=-2)


def scale(A: Tensor3, s: Entry) -> Tensor3:
    """s A."""
    return tensor(lambda i, j: mul(s, A[i][j]))


def shift(A: Tensor3, s: Entry) -> Tensor3:
    """A + s I."""
    return tensor(lambda i, j: add(A[i][j], s) if i == j else A[i][j])


def matmul(A: Tensor3, B: Tensor3) -> Tensor3:
    """A B."""

    def entry(i, j):
        s: Entry = 0.0
        for k in range(3):
            s = add(s, mul(A[i][k], B[k][j]))
        return s

    return tensor(entry)


def transpose(A: Tensor3) -> Tensor3:
    """Aᵀ."""
    return tensor(lambda i, j: A[j][i])


def _minor(A: Tensor3, r: tuple[int, int], c: tuple[int, int]) -> Entry:
    return sub(mul(A[r[0]][c[0]], A[r[1]][c[1]]), mul(A[r[0]][c[1]], A[r[1]][c[0]]))


def _adjugate(A: Tensor3) -> Tensor3:
    # adj(A)_ij = (-1)^(i+j) M_ji, written with cyclic indices so that no sign is needed
    def entry(i, j):
        return _minor(A, ((j + 1) % 3, (j + 2) % 3), ((i + 1) % 3, (i + 2) % 3))

    return tensor(entry)


def det(A: Tensor3) -> Entry:
    """det A (expanded along the first row)."""
    adj = _adjugate(A)
    return add(add(mul(A[0][0], adj[0][0]), mul(A[0][1], adj[1][0])), mul(A[0][2], adj[2][0]))


def inverse(A: Tensor3, det_A: Entry) -> Tensor3:
    """A⁻¹ = adj(A) / det A, with the determinant given (a guarded one, where it may
    vanish)."""
    return scale(_adjugate(A), 1.0 / det_A)


def trace(A: Tensor3) -> Entry:
    """tr A."""
    return add(add(A[0][0], A[1][1]), A[2][2])


def ddot(A: Tensor3, B: Tensor3) -> Entry:
    """A : B = Σ_ij A_ij B_ij."""
    s: Entry = 0.0
    for i in range(3):
        for j in range(3):
            s = add(s, mul(A[i][j], B[i][j]))
    return s
