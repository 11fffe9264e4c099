"""Uncertainty and identifiability of least-squares estimates (both routes).

Standard errors come from the Gauss-Newton approximation of the Fisher information,
JᵀJ / σ², with the noise variance σ² estimated from the residuals; identifiability from
the condition number of the *correlation* matrix (the diagonally normalised JᵀJ), which
is scale-free: a large value means that some combination of parameters is not
determined by the data.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = ["IdentifiabilityWarning", "inv_information", "gauss_newton_covariance", "grouped_sandwich"]


class IdentifiabilityWarning(UserWarning):
    """The data do not determine some parameter (combination)."""


def inv_information(H: Float[ArrayLike, "p p"], xp=jnp) -> Float[ArrayLike, "p p"]:
    """Inverse of a Fisher information matrix that never hides an undetermined
    direction: eigenvalues are floored at 1e-16 of the largest (a pseudo-inverse would
    give such directions zero variance instead of a huge one)."""
    ev, V = xp.linalg.eigh(H)
    ev = xp.maximum(ev, ev[-1] * 1e-16 + 1e-300)
    return (V / ev) @ V.T


def gauss_newton_covariance(
    J: Float[Array, "n p"], residual: Float[Array, " n"]
) -> tuple[Float[Array, "p p"], Float[Array, ""]]:
    """σ² (JᵀJ)⁻¹ with σ² = |r|² / (n - p); also the condition number of the
    diagonally normalised JᵀJ (= that of the parameters' correlation matrix)."""
    n, p = J.shape
    JtJ = J.T @ J
    sigma2 = jnp.sum(residual**2) / jnp.maximum(n - p, 1)
    d = jnp.sqrt(jnp.maximum(jnp.diag(JtJ), 1e-300))
    ev = jnp.linalg.eigvalsh(JtJ / jnp.outer(d, d))
    cond = ev[-1] / jnp.maximum(ev[0], ev[-1] * 1e-300)
    return sigma2 * inv_information(JtJ), cond


def grouped_sandwich(
    J: Float[ArrayLike, "n p"],
    r: Float[ArrayLike, " n"],
    groups: Int[np.ndarray, " n"],
    n_groups: int,
    theta: Float[Array, " p"],
    to_phys: Callable,
) -> tuple[Float[np.ndarray, "p p"], Float[np.ndarray, " p"], float, Float[np.ndarray, "p g"]]:
    """Covariance of a least-squares fit whose residuals come in data groups (force,
    markers before and after release) with a noise variance each.

    The fit minimised |r|² with fixed group weights, not the noise-weighted loss, so the
    covariance of that estimator is the sandwich B⁻¹ (Jᵀ S J) B⁻¹ with B = JᵀJ and S the
    per-residual noise variance (estimated per group from the residuals).

    Returns (covariance of ``theta``, standard errors of ``to_phys(theta)`` by the delta
    method, condition number of the normalised information, share of each parameter's
    information from each group (p, n_groups)).
    """
    J, r = np.asarray(J), np.asarray(r)
    p = J.shape[1]
    S = np.zeros(len(r))  # noise variance of each residual, estimated per data group
    for g in np.unique(groups):
        sel = groups == g
        S[sel] = max(np.sum(r[sel] ** 2) / max(sel.sum() - p * sel.sum() / len(r), 1.0), 1e-300)
    W = 1.0 / S
    H = J.T @ (W[:, None] * J)
    Binv = inv_information(J.T @ J, np)
    cov = Binv @ (J.T @ (S[:, None] * J)) @ Binv
    # identifiability: condition number of the diagonally normalised information matrix
    # (= that of the parameters' correlation matrix; scale-free)
    dh = np.sqrt(np.clip(np.diag(H), 1e-300, None))
    ev = np.linalg.eigvalsh(H / np.outer(dh, dh))
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    info = np.zeros((p, n_groups))
    for g in range(n_groups):
        sel = groups == g
        info[:, g] = np.sum((J[sel] ** 2) * W[sel, None], axis=0)
    info = info / np.maximum(info.sum(axis=1, keepdims=True), 1e-300)
    jac_phys = np.asarray(jax.jacfwd(to_phys)(theta))  # d phys / d theta (diagonal here)
    se = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jac_phys, cov, jac_phys), 0, None))
    return np.asarray(cov), se, cond, info
