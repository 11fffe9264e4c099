r"""Nonlinear static equilibrium of the free dofs: Newton on the sparse tangent, with a
line search that keeps every element uninverted, differentiated implicitly.

For given internal variables ξ, spring moduli (μ_i, λ_i), body force f and prescribed
values d on the constrained dofs, the free dofs solve

.. math:: R_f(u) = \big(∂_u W(u, ξ) - f\big)_f = 0, \qquad u_c = d .

Newton: K_ff δ = -R_f with K the tangent (:func:`rheojax.fe._hyperelastic.tangent_matrix`,
factorised by the layout's backend, :mod:`rheojax.fe._linear`); the factorisation is kept while the corrections
contract fast (by the ratio ``reuse_ratio`` or better) and refreshed otherwise -- modified Newton, as
FEBio and Abaqus reform their stiffness only when the convergence slows. A solve may be
handed the factorisation an earlier one ended with (:class:`NewtonStart`): a sequence of
nearby equilibria (the stages and steps of an integrator, consecutive save times) then
refactorises only where that one no longer serves. Where the tangent is not positive
definite (a compressed body just released, compressive prestress) it is shifted,
K_ff + σ s I with the smallest σ that factorises (Levenberg–Marquardt), so that δ is a
descent direction of the potential Π = W - f·u. The step is halved until every element
keeps J > 0 and the residual (or, for a shifted step, Π) decreases. The solve stops when
the distance left to the equilibrium is below ``tol`` (m) and reports whether it
converged: an unshifted correction below ``tol``, or, where two full steps in a row with
one factorisation contract at the rate ρ < 1, the estimate ρ/(1-ρ)·|δ| of what the
remaining iterations would add (Hairer & Wanner's stopping rule for simplified Newton).

Derivatives (forward and reverse mode) follow the implicit function theorem:
δu_f = -K_ff⁻¹ (∂R_f/∂p · δp), δu_c = δd, one extra factorisation and one solve per
tangent, never an unrolled Newton loop (:func:`solve_equilibrium` is a
``custom_jvp``; its tangent is linear, so reverse mode transposes it).

No library offers this on CPU inside jit/vmap: ``optimistix.Newton`` solves its linear
systems through lineax, which would materialise the dense Jacobian; here the tangent
stays banded or sparse.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _hyperelastic as hy
from ._linear import Factor, Layout

__all__ = ["EquilibriumProblem", "EquilibriumParams", "NewtonStart", "solve_equilibrium", "equilibrium_tangent"]


def _place(n: int, idx, vals):
    # a scatter-add (the dofs are distinct): unlike a scatter-set it transposes, for
    # reverse mode through the implicit tangent
    return jnp.zeros((n,), vals.dtype).at[jnp.asarray(idx)].add(vals)


class EquilibriumParams(eqx.Module):
    """What the equilibrium depends on (the differentiable inputs).

    Attributes:
        xi: viscous internal variables, (N, m, c).
        mu, lam: branch Lamé moduli (Pa), (N,).
        f: body force (N), (ndof,).
        d: prescribed values at the constrained dofs (m), (nc,).
    """

    xi: Float[Array, "N m c"]
    mu: Float[Array, " N *em"]
    lam: Float[Array, " N *em"]
    f: Float[Array, " ndof"]
    d: Float[Array, " nc"]


class NewtonStart(eqx.Module):
    """A factorisation a Newton solve may start with: that of an earlier solve's
    tangent (modified Newton), with its shift σ (:meth:`EquilibriumProblem.shifted_factor`).

    Where it still contracts the corrections fast (ratio < 1/4) the solve keeps it and
    costs a residual and a solve per iteration; otherwise it refactorises, as a
    solve without a start does from its first iteration. ``valid``: False for a blank
    start (shapes only), which the solve refactorises at once.
    """

    fac: Factor
    sigma: Float[Array, ""]
    valid: Bool[Array, ""]
    factorisations: Int[Array, ""]  # how many the solves that handed it on made, in all
    iterations: Int[Array, ""]  # and how many Newton iterations


class EquilibriumProblem(eqx.Module):
    """The mesh, layout and constraint set of an equilibrium solve (not differentiated).

    Attributes:
        el, layout: element data and the linear-solver layout.
        free: 1.0 on free dofs, (ndof,).
        cdofs: dofs whose values ``EquilibriumParams.d`` holds (those with free = 0 are
            prescribed, the others are ignored).
        tol: convergence threshold on the Newton correction (m).
        max_iter: most Newton iterations.
        reuse_ratio: a factorisation is kept while it contracts the corrections by at
            least this ratio per iteration, and refreshed otherwise.
    """

    el: hy.Elements
    layout: Layout
    free: Float[Array, " ndof"]
    cdofs: Int[Array | np.ndarray, " nc"]
    tol: float = eqx.field(static=True)
    max_iter: int = eqx.field(static=True)
    reuse_ratio: float = eqx.field(static=True, default=0.25)

    def impose(self, u: Float[Array, " ndof"], d: Float[Array, " nc"]) -> Float[Array, " ndof"]:
        """u with its constrained dofs set to d."""
        fixed = 1.0 - self.free
        return self.free * u + fixed * _place(self.el.n_dof, self.cdofs, d)

    def forces(self, u: Float[Array, " ndof"], p: EquilibriumParams) -> Float[Array, " ndof"]:
        """∂W/∂u - f on every dof: the residual on the free ones, minus the reactions
        on the constrained ones."""
        return hy.internal_force(self.el, u, p.xi, p.mu, p.lam) - p.f

    def residual(self, u: Float[Array, " ndof"], p: EquilibriumParams) -> Float[Array, " ndof"]:
        """R_f (zero on constrained dofs)."""
        return self.free * self.forces(u, p)

    def factor(self, u: Float[Array, " ndof"], p: EquilibriumParams) -> Factor:
        K = hy.tangent_matrix(self.el, self.layout, u, p.xi, p.mu, p.lam)
        return self.layout.factor_matrix(K, self.free)

    def potential(self, u: Float[Array, " ndof"], p: EquilibriumParams) -> Float[Array, ""]:
        """Π(u) = W(u, ξ) - f·u, whose gradient on the free dofs is the residual."""
        return hy.energy(self.el, u, p.xi, p.mu, p.lam) - jnp.dot(p.f, u)

    def shifted_factor(
        self, u: Float[Array, " ndof"], p: EquilibriumParams, sigma0: Float[Array, ""]
    ) -> tuple[Factor, Float[Array, ""]]:
        """Factorisation of K_ff + σ s I with the smallest σ ∈ {0} ∪ {σ₀·10^k} that is
        positive definite (s: the mean diagonal of K_ff), and σ.

        A compressed body just released from an instrument (compressive prestress) or
        one near a buckling load has an indefinite tangent: plain Newton would take a
        non-descent direction, and the Cholesky factorisation fails. The shifted
        system gives a descent direction of the potential (Levenberg–Marquardt); σ
        falls back to 0 as Newton nears a stable equilibrium, where the convergence is
        quadratic again."""
        lay = self.layout
        K = hy.tangent_matrix(self.el, lay, u, p.xi, p.mu, p.lam)
        scale = lay.mean_free_diagonal(K, self.free)

        def attempt(sigma):
            fac = lay.factor_matrix(lay.shifted(K, sigma * scale), self.free)
            return fac, lay.factor_ok(fac)

        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(m)) for m in K]))

        def cond(c):  # a non-finite tangent is not tried at all
            _, _, ok, k = c
            return (~ok) & (k < 15) & finite

        def body(c):  # attempt k: σ₀, then 10 times the last σ (at least 1e-6)
            sigma, _, _, k = c
            sigma = jnp.where(k == 0, sigma0, jnp.where(sigma > 0, 10.0 * sigma, 1e-6))
            fac, ok = attempt(sigma)
            return sigma, fac, ok, k + 1

        # one traced factorisation (the loop's): each is a large program to compile
        blank = jtu.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(lambda: attempt(sigma0)[0]))
        init = (jnp.asarray(sigma0, K[0].dtype), blank, jnp.asarray(False), jnp.asarray(0))
        sigma, fac, ok, _ = jax.lax.while_loop(cond, body, init)
        return fac, jnp.where(ok, sigma, jnp.inf)

    def blank_start(self, u: Float[Array, " ndof"], p: EquilibriumParams) -> NewtonStart:
        """A :class:`NewtonStart` of the right shapes that a solve refactorises at once."""
        shape = jax.eval_shape(lambda: self.factor(u, p))
        fac = jtu.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
        return NewtonStart(fac, jnp.asarray(0.0), jnp.asarray(False), jnp.asarray(0), jnp.asarray(0))

    def newton(
        self, p: EquilibriumParams, guess: Float[Array, " ndof"], start: NewtonStart | None = None
    ) -> tuple[Float[Array, " ndof"], NewtonStart, Bool[Array, ""], Int[Array, ""], Float[Array, " ndof"]]:
        """(u, last factorisation, converged, iterations, :meth:`forces` at u) from
        ``guess``, starting with the factorisation ``start`` where it serves (None: a
        fresh one)."""
        u0 = guess
        F0 = self.forces(u0, p)
        start = self.blank_start(u0, p) if start is None else start
        big = jnp.asarray(jnp.inf)

        def cond(c):
            _, _, _, it, done, _, _, _, _, _, _ = c
            return (~done) & (it < self.max_iter)

        def body(c):
            u, F, fac, it, _, prev, last, sigma, nfac, _, clean = c
            R = self.free * F
            # refactorise where the factorisation in hand contracts too slowly (or is
            # blank); a shifted one is always refreshed, starting from a smaller shift
            refresh = (prev > self.reuse_ratio) | (sigma > 0)
            fresh, sigma = jax.lax.cond(
                refresh,
                lambda: self.shifted_factor(u, p, jnp.where(sigma > 1e-5, 0.01 * sigma, 0.0)),
                lambda: (fac, sigma),
            )
            # constrained dofs move to their targets within the step (the linearised
            # predictor δ_f = -K_ff⁻¹(R_f + K_fc δ_c)): a target far from the guess
            # never inverts elements by being imposed at once
            dc = self.impose(u, p.d) - u
            moving = jnp.max(jnp.abs(dc)) > self.tol
            # (once the targets are reached, dc is zero to the tolerance, and so is K dc)
            Kdc = jax.lax.cond(
                moving, lambda: jax.jvp(lambda x: self.residual(x, p), (u,), (dc,))[1], lambda: jnp.zeros_like(R)
            )
            delta = dc - self.layout.solve(fresh, R + Kdc, self.free)
            nd = jnp.max(jnp.abs(delta))
            r0 = jnp.linalg.norm(R)

            # the potential is a merit of shifted steps only
            shifted = sigma > 0
            pi0 = jax.lax.cond(shifted, lambda: self.potential(u, p), lambda: jnp.zeros((), R.dtype))
            slope = jnp.dot(R, delta)  # < 0: δ is a descent direction of Π

            def trial(alpha):
                ut = u + alpha * delta
                Ft = self.forces(ut, p)
                Rt = self.free * Ft
                # merit: the residual, or the potential (Armijo) — a shifted step far
                # from equilibrium lowers the energy before the residual. While the
                # targets are not reached neither is a merit: any step that keeps the
                # elements uninverted is taken
                descent = jax.lax.cond(
                    shifted, lambda: self.potential(ut, p) <= pi0 + 1e-4 * alpha * slope, lambda: jnp.asarray(False)
                )
                good = (jnp.min(hy.jacobians(self.el, ut)) > 0) & (
                    (jnp.linalg.norm(Rt) <= (1.0 - 1e-4 * alpha) * r0)
                    | descent
                    | (alpha * nd <= 10.0 * self.tol)
                    | moving
                )
                return ut, Ft, good

            def ls_cond(s):
                alpha, _, _, good = s
                return (~good) & (alpha > 1e-4)

            def ls_body(s):
                alpha = 0.5 * s[0]
                ut, Ft, good = trial(alpha)
                return alpha, ut, Ft, good

            # the first pass tries the full step (α = 1): one traced copy of the trial
            alpha, ut, Ft, good = jax.lax.while_loop(ls_cond, ls_body, (jnp.asarray(2.0), u, F, jnp.asarray(False)))
            # the contraction measured on the full Newton step decides the next refresh
            # (after the first step it is unknown: a fresh factorisation is refreshed, a
            # valid start kept)
            measured = jnp.isfinite(last)
            rho = nd / jnp.where(measured & (last > 0), last, 1.0)
            ratio = jnp.where(measured, rho, jnp.where(start.valid, 0.0, 1.0))
            ratio = jnp.where(alpha < 1.0, 1.0, ratio)
            # converged when the distance left to the equilibrium is below the
            # tolerance: the correction itself, or, where two full steps in a row
            # with one factorisation contract at the rate ρ < 1, its estimate
            # ρ/(1-ρ)·|δ| (the geometric tail of the iterations still to come)
            settled = good & ~moving & (sigma == 0)
            full = settled & (alpha == 1.0)
            rated = clean & full & ~refresh & (rho < 1.0)  # clean: the last step was full
            left = jnp.where(rated, rho / (1.0 - rho) * nd, jnp.inf)
            conv = settled & ((nd <= self.tol) | (left <= self.tol))
            # a damped step too short to matter ends the solve too (unconverged)
            stop = conv | (settled & (alpha * nd <= self.tol))
            un = jnp.where(good, ut, u)
            Fn = jnp.where(good, Ft, F)
            return (
                un,
                Fn,
                fresh,
                it + 1,
                # a step that finds no descent ends the solve, unless it was taken with
                # an earlier factorisation: the next one refactorises
                stop | (~good & refresh),
                jnp.where(good, ratio, 1.0),
                jnp.where(good, nd, big),
                sigma,
                nfac + refresh.astype(nfac.dtype),
                conv,
                full,
            )

        # a blank start refactorises at once (contraction "1"); a valid one is trusted
        # for its first correction, and judged by the contraction of the next
        prev0 = jnp.where(start.valid, 0.0, 1.0)
        # a non-finite guess (a later stage of a step whose earlier stage failed) is
        # not solved: it fails at once instead of factorising non-finite tangents
        hopeless = ~(jnp.all(jnp.isfinite(u0)) & jnp.all(jnp.isfinite(F0)))
        no = jnp.asarray(False)
        init = (u0, F0, start.fac, jnp.asarray(0), hopeless, prev0, big, start.sigma, start.factorisations, no, no)
        u, F, fac, it, _, _, _, sigma, nfac, conv, _ = jax.lax.while_loop(cond, body, init)
        ok = conv & (jnp.min(hy.jacobians(self.el, u)) > 0)
        return u, NewtonStart(fac, sigma, jnp.asarray(True), nfac, start.iterations + it), ok, it, F


def equilibrium_tangent(
    problem: EquilibriumProblem,
    u: Float[Array, " ndof"],
    p: EquilibriumParams,
    dp: EquilibriumParams,
    fac: Factor | None = None,
) -> Float[Array, " ndof"]:
    """δu = ∂u*/∂p · δp at the equilibrium u (implicit function theorem); ``fac`` is a
    factorisation of the tangent at u (computed when not given; an earlier one gives an
    approximate δu, e.g. for a Newton start)."""
    uf = u * problem.free

    def res(q: EquilibriumParams):
        return problem.residual(problem.impose(uf, q.d), q)

    _, dR = jax.jvp(res, (p,), (dp,))
    fac = problem.factor(u, p) if fac is None else fac
    du_f = -problem.layout.solve(fac, dR, problem.free)
    return du_f + (1.0 - problem.free) * _place(problem.el.n_dof, problem.cdofs, dp.d)


@eqx.filter_custom_jvp
def solve_equilibrium(
    p: EquilibriumParams,
    guess: Float[Array, " ndof"],
    *,
    problem: EquilibriumProblem,
    start: NewtonStart | None = None,
):
    """(u*, the last factorisation as a :class:`NewtonStart`, converged, iterations,
    the forces ∂W/∂u - f at u* (:meth:`EquilibriumProblem.forces`: the reactions, negated,
    on the constrained dofs)): the equilibrium nearest ``guess`` (see the module
    docstring), Newton starting with the factorisation ``start`` where it serves.
    Differentiable in ``p``; ``guess`` and ``start`` only start Newton."""
    return _newton(problem, p, guess, start)


@eqx.filter_jit
def _newton(problem: EquilibriumProblem, p: EquilibriumParams, guess: Float[Array, " ndof"], start):
    # one trace per problem structure: a vector field calls this at every stage, save
    # and output, each of which diffrax traces separately; the trace is cached here
    # instead of repeated
    return problem.newton(p, guess, start)


@solve_equilibrium.def_jvp
def _solve_equilibrium_jvp(primals, tangents, *, problem: EquilibriumProblem, start: NewtonStart | None = None):
    p, guess = primals
    dp, _ = tangents
    u, fac, ok, it, F = _newton(problem, p, guess, start)
    nofac = jtu.tree_map(lambda _: None, fac)
    if dp is None:
        return (u, fac, ok, it, F), (None, nofac, None, None, None)
    dp = jtu.tree_map(lambda t, x: jnp.zeros_like(x) if t is None else t, dp, p, is_leaf=lambda x: x is None)
    du = equilibrium_tangent(problem, u, p, dp)
    _, dF = jax.jvp(problem.forces, (u, p), (du, dp))
    return (u, fac, ok, it, F), (du, nofac, None, None, dF)
