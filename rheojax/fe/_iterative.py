"""The iterative linear-solver backend: the matrix on its assembly pattern, solved by
Krylov iterations preconditioned by algebraic multigrid on the host
(:mod:`rheojax.fe._amg`) behind ``jax.pure_callback``.

It shares the sparse direct backend's pattern and interface
(:class:`rheojax.fe._sparse.PatternLayout`): a "factorisation" is the multigrid
hierarchy of the masked matrix, a solve conjugate gradients (symmetric) or GMRES
(nonsymmetric) to a relative residual ``rtol``. Its memory is a small multiple of the
matrix (no fill), so it reaches meshes whose direct factor does not fit; each solve
costs tens of V-cycles, so where a direct factor fits and is reused, that is faster.

Derivatives are those of the exact solve (``lax.custom_linear_solve``: tangent and
transposed solves are Krylov solves of the same matrix and of its transpose), exact to
the Krylov tolerance; ``jax.vmap`` runs the host solves of a batch one by one.

The positive-definite test of a factorisation (used by the shifted Newton solve) is
weaker than the direct one's inertia: finite values and a positive diagonal. An
indefinite symmetric matrix that passes it makes conjugate gradients fail to converge,
and the solve returns NaN, as the direct backend does for it.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ._amg import AmgPool, require
from ._sparse import PatternLayout

__all__ = ["IterativeLayout", "iterative_layout"]


class IterativeLayout(PatternLayout):
    """The iterative backend on a pattern (see the module docstring): its multigrid
    hierarchies and Krylov solves live in :attr:`pool`."""

    pool: AmgPool = eqx.field(static=True)

    name = "iterative"


def iterative_layout(
    rows: np.ndarray,
    cols: np.ndarray,
    n_dof: int,
    dim: int,
    nodes: np.ndarray,
    rtol: float = 1e-10,
    maxiter: int = 1000,
) -> IterativeLayout:
    """The iterative backend for the (node-blocked) pattern (rows, cols) on
    ``n_dof = n_nodes * dim`` dofs, with the nodes' coordinates (for the multigrid's
    rigid-body modes); raises ImportError where pyamg is missing."""
    require()
    nodes = np.asarray(nodes, np.float64)
    if nodes.shape != (n_dof // dim, dim):
        raise ValueError(f"nodes must have shape ({n_dof // dim}, {dim}), got {nodes.shape}")
    return IterativeLayout.on_pattern(
        rows, cols, n_dof, dim, lambda r, c: AmgPool(r, c, n_dof, dim, nodes, rtol, maxiter)
    )
