r"""The internal coordinate of Poisson's ratio the estimators move: a logistic map of R
onto the open interval the routes estimate or take as given."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["POISSON_RANGE", "poisson_from_logit", "logit_from_poisson"]

_GAMMA_LO, _GAMMA_HI = -0.9, 0.499
POISSON_RANGE = (_GAMMA_LO, _GAMMA_HI)
"""The open interval of Poisson's ratios the routes estimate or take as given."""


def poisson_from_logit(s: Float[ArrayLike, ""]) -> Float[Array, ""]:
    """The logistic map from R onto Poisson's ratios in (-0.9, 0.499)."""
    return _GAMMA_LO + (_GAMMA_HI - _GAMMA_LO) * jax.nn.sigmoid(s)


def logit_from_poisson(g: Float[ArrayLike, "*n"]) -> Float[Array, "*n"]:
    """Inverse of :func:`poisson_from_logit`."""
    x = (g - _GAMMA_LO) / (_GAMMA_HI - _GAMMA_LO)
    return jnp.log(x) - jnp.log1p(-x)
