r"""The FE route's parameters: the physical set (γ, E_i, η_i⁺ = c_i + α_i,
η_i⁻ = c_i - α_i[, c3]) and the unconstrained vector θ the optimisers move (logistic γ,
logarithms of the rest), one block per element group for a heterogeneous body."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..sim._material import Heterogeneous, Material
from ._coords import logit_from_poisson, poisson_from_logit

__all__ = ["theta_to_material", "group_theta", "material_to_theta", "physical_parameters", "param_names"]


def theta_to_material(theta: Float[Array, " p"], N: int, fit_c3: bool, c3_fixed: float) -> Material:
    gamma = poisson_from_logit(theta[0])
    E = jnp.exp(theta[1 : 1 + N])
    ef = jnp.exp(theta[1 + N : 1 + 2 * N])
    ed = jnp.exp(theta[1 + 2 * N : 1 + 3 * N])
    c3 = jnp.exp(theta[1 + 3 * N]) if fit_c3 else jnp.asarray(c3_fixed, float)
    return Material(gamma, E, 0.5 * (ef + ed), 0.5 * (ef - ed), c3)


def group_theta(
    theta: Float[Array, " p"], N: int, fit_c3: bool, c3_fixed: Float[ArrayLike, " G"], groups: Sequence[int]
) -> Heterogeneous:
    """The heterogeneous body of the unconstrained parameters: ``theta`` holds one
    block of :func:`theta_to_material`'s layout per group, group after group."""
    G = int(np.shape(c3_fixed)[0])
    blocks = jnp.reshape(theta, (G, -1))
    mats = jax.vmap(lambda t, c3: theta_to_material(t, N, fit_c3, c3))(blocks, jnp.asarray(c3_fixed, float))
    return Heterogeneous(mats, groups)


def material_to_theta(m: Material | Heterogeneous, fit_c3: bool) -> Float[Array, " p"]:
    """The unconstrained parameters of ``m`` (a Heterogeneous body: one block per group)."""
    if isinstance(m, Heterogeneous):
        return jnp.concatenate([material_to_theta(m.group(k), fit_c3) for k in range(m.n_groups)])
    parts = [
        jnp.atleast_1d(logit_from_poisson(m.poisson)),
        jnp.log(m.E),
        jnp.log(m.force_set),
        jnp.log(m.deformation_set),
    ]
    if fit_c3:
        parts.append(jnp.atleast_1d(jnp.log(jnp.maximum(m.c3, 1e-3))))
    return jnp.concatenate(parts)


def physical_parameters(m: Material | Heterogeneous, fit_c3: bool) -> Float[Array, " p"]:
    """The fitted physical parameters in :func:`param_names`' order: (γ, E_i, η_i⁺,
    η_i⁻[, c3]), group after group for a heterogeneous body."""
    if isinstance(m, Heterogeneous):
        return jnp.concatenate([physical_parameters(m.group(k), fit_c3) for k in range(m.n_groups)])
    parts = [jnp.atleast_1d(m.poisson), m.E, m.force_set, m.deformation_set]
    if fit_c3:
        parts.append(jnp.atleast_1d(m.c3))
    return jnp.concatenate(parts)


def param_names(N: int, fit_c3: bool, n_groups: int | None = None) -> list[str]:
    """Names of the physical parameters; with ``n_groups`` (a heterogeneous body) each
    group's set, named ``"E1[0]"`` etc."""
    names = ["poisson"] + [f"E{i + 1}" for i in range(N)] + [f"eta_force{i + 1}" for i in range(N)]
    names += [f"eta_deformation{i + 1}" for i in range(N)]
    names += ["c_parallel"] if fit_c3 else []
    if n_groups is None:
        return names
    return [f"{n}[{k}]" for k in range(n_groups) for n in names]
