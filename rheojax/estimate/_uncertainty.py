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

__all__ = [
    "IdentifiabilityWarning",
    "inv_information",
    "gauss_newton_covariance",
    "grouped_sandwich",
    "sandwich_errors",
    "normalised_condition",
]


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


def normalised_condition(H: Float[np.ndarray, "p p"]) -> float:
    """Identifiability: the condition number of the diagonally normalised information
    matrix ``H`` (= that of the parameters' correlation matrix; scale-free); infinite
    where a direction is not determined at all."""
    d = np.sqrt(np.clip(np.diag(H), 1e-300, None))
    ev = np.linalg.eigvalsh(H / np.outer(d, d))
    return float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")


def sandwich_errors(
    J: Float[np.ndarray, "n p"], S: Float[np.ndarray, " n"], jac_phys: Float[np.ndarray, "q p"]
) -> tuple[Float[np.ndarray, "p p"], Float[np.ndarray, " q"]]:
    """The covariance B⁻¹ (Jᵀ S J) B⁻¹ (B = JᵀJ; S: the residuals' noise variances) of
    an unweighted least-squares estimate, and the standard errors of the physical
    parameters (``jac_phys``: their derivatives in the fitted ones; delta method).

    A direction B does not determine (eigenvalue ≤ 1e-16 of the largest: the data do
    not depend on it) has infinite variance: every physical parameter that moves along
    it gets an infinite standard error. (Flooring the eigenvalue instead, as for an
    information matrix, would shrink that variance to nothing here: the sandwich
    multiplies the floored inverse by Jᵀ S J, which vanishes in that direction too.)
    The returned covariance is that of the determined directions."""
    ev, V = np.linalg.eigh(J.T @ J)
    det = ev > ev[-1] * 1e-16 + 1e-300
    Binv = (V[:, det] / ev[det]) @ V[:, det].T
    cov = Binv @ (J.T @ (S[:, None] * J)) @ Binv
    se = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jac_phys, cov, jac_phys), 0, None))
    if not np.all(det):
        along = np.abs(jac_phys @ V[:, ~det]).max(axis=1)
        scale = np.linalg.norm(jac_phys, axis=1)
        se = np.where(along > 1e-8 * np.maximum(scale, 1e-300), np.inf, se)
    return cov, se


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

    Returns (covariance of ``theta`` (:func:`sandwich_errors`), standard errors of
    ``to_phys(theta)`` by the delta method (infinite where the data do not determine
    it), condition number of the normalised information, share of each parameter's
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
    jac_phys = np.asarray(jax.jacfwd(to_phys)(theta))  # d phys / d theta (diagonal here)
    cov, se = sandwich_errors(J, S, jac_phys)
    cond = normalised_condition(H)
    info = np.zeros((p, n_groups))
    for g in range(n_groups):
        sel = groups == g
        info[:, g] = np.sum((J[sel] ** 2) * W[sel, None], axis=0)
    info = info / np.maximum(info.sum(axis=1, keepdims=True), 1e-300)
    return np.asarray(cov), se, cond, info
