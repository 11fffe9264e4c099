r"""The static lifting: how constrained values spread into the body.

With the free/constrained split of the stiffness K = M_γ, the static response of the
free dofs to values x_c on the constrained ones and to a body force f is

.. math:: u_f = H x_c + g, \qquad H = -K_{ff}^{-1} K_{fc}, \qquad g = K_{ff}^{-1} f_f .

The quasi-static vector field needs only products with H (see
:mod:`rheojax.sim._dynamics`), so H is formed once per constraint set, for the columns a
*selection* P (n_dof × k) picks: one column per group of constrained dofs that provably
share a value (static constraint sets), or one per dof of a superset (contact, where the
active set is only known at run time). The analytic model's geometry factor is the
same solve for the plate pattern (:func:`lift_pattern`).

Each is one banded solve of K_ff with k + 1 right-hand sides.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._assembly import Assembly
from ._linalg import RowMix
from ._linear import Layout

__all__ = ["selection", "lifting", "lift_pattern"]


def selection(
    n_dof: int,
    dofs: Int[ArrayLike, " m"],
    columns: Int[ArrayLike, " m"],
    n_columns: int,
    values: Float[ArrayLike, " m"] | float = 1.0,
) -> Float[Array, "ndof k"]:
    """P with ``values`` at (dofs[j], columns[j]) and zeros elsewhere."""
    return jnp.zeros((n_dof, n_columns)).at[jnp.asarray(dofs), jnp.asarray(columns)].set(values)


def lifting(
    asm: Assembly,
    layout: Layout,
    K: Float[Array, " nnz"],
    f: Float[Array, " ndof"],
    free: Float[Array, " ndof"],
    P: Float[Array, "ndof k"],
    mix: RowMix | None = None,
) -> tuple[Float[Array, "ndof k"], Float[Array, " ndof"]]:
    """(H P, g) = (-K_ff^{-1} K_fc P, K_ff^{-1} f_f), zero on constrained rows.

    With sliding Coulomb contacts (``mix``: the row operation E of their friction
    forces, :class:`rheojax.fe._linalg.RowMix`) the free equations are those of E K:
    H = -(EK)_ff^{-1} (EK)_fc and g = (EK)_ff^{-1} (Ef)_f."""
    rhs = jnp.concatenate([asm.matvec(K, P), f[:, None]], axis=1)
    if mix is None:
        X = layout.solve_values(K, rhs, free)
    else:
        X = layout.solve_values_mixed(K, mix, mix.apply(rhs), free)
    return -X[:, :-1], X[:, -1]


def lift_pattern(
    asm: Assembly,
    layout: Layout,
    K: Float[Array, " nnz"],
    free: Float[Array, " ndof"] | np.ndarray,
    pattern: Float[Array, " ndof"],
) -> Float[Array, " ndof"]:
    """The static displacement field that equals ``pattern`` on the constrained dofs
    (and is in equilibrium without load on the free ones): pattern + H pattern."""
    return pattern - layout.solve_values(K, asm.matvec(K, pattern), jnp.asarray(free))
