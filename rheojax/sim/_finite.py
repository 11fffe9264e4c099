r"""The vector fields at finite strain (:class:`rheojax.Finite`), both modes.

State (:class:`FiniteState`): the branches' viscous internal variables ξ (per branch
and element, :mod:`rheojax.fe._hyperelastic`), the displacements u (in the scenario's
unit ``su``) and, in the dynamic mode, the velocities v (in ``sv``).

Quasi-static (:class:`FiniteQuasiStaticTerm`): at every evaluation the free dofs are put
in nonlinear equilibrium with the constrained values d(t) and the current ξ
(:func:`rheojax.fe._equilibrium.solve_equilibrium`), and ξ' is the flow rule at that
equilibrium. The results are the equilibrium u*, their derivatives come from the
implicit function theorem, and the step-size control measures ξ alone
(:class:`FiniteNorm`). The state's u is only where Newton starts when nothing better is
known: each solve starts from the cubic extrapolation in time of the last four
equilibria found (:class:`Warm`), with the factorisation the one before ended with
(modified Newton across stages and steps); u' = 0, and every step ends with the state's
u set to its last stage's equilibrium (:meth:`FiniteQuasiStaticTerm.settle`), so that a
segment ends on the solution. The remaining ODE in ξ is not stiff (its rates are the
branches' E_i/η_i), so an explicit adaptive Runge-Kutta method integrates it
(:class:`rheojax.sim._solvers.StartedTsit5`); the outputs at the save times are computed
after the solve, along the save times, in the same way
(:meth:`FiniteQuasiStaticTerm.outputs_along`). A Newton solve that fails (no
convergence, inverted elements) makes the vector field non-finite, and the step is
rejected and retried with a smaller one. A release is a nonlinear elastic
re-equilibration with the new free set (:meth:`equilibrate`). c3 > 0 is not offered in
this mode (it would make u a stiff state of its own).

Dynamic (:class:`FiniteDynamicTerm`): M v' = f - ∂W/∂u - C(u) v + λ with the
neo-Hookean springs, the finite-strain dashpot c_v = c3 + β_K ΣE_i, CSM rows as in
the small-strain model, and ξ' the flow rule. The implicit stages are solved by
modified Newton (:class:`rheojax.sim._solvers.NewtonESDIRK`) with one factorisation
of M + θC + θ² Σ_i w_i K_i per step (K_i branch i's tangent at the step start,
w_i = 1/(1 + θ r_i) from eliminating ξ), reused across the stages.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..fe import _hyperelastic as hy
from ..fe._assembly import scatter_dofs
from ..fe._equilibrium import (
    EquilibriumParams,
    EquilibriumProblem,
    NewtonStart,
    solve_equilibrium,
)
from ..fe._kinematics import Finite
from ..fe._linalg import Matrix, combine
from ..fe._linear import Factor, Layout
from ._dynamics import Outputs, SegmentTerm
from ._solvers import NewtonESDIRK, StartedTsit5

__all__ = ["FiniteState", "Warm", "FiniteNorm", "FiniteQuasiStaticTerm", "FiniteDynamicTerm"]


class FiniteState(eqx.Module):
    """The finite-strain solver state.

    Attributes:
        xi: viscous internal variable ξ = (I - C_v⁻¹)/2 of each branch and element
            (dimensionless; the viscous strain at small strain), (N, m, c).
        u: nodal displacements in units of ``su``, (ndof,).
        v: nodal velocities in units of ``sv`` (dynamic mode; ``None`` otherwise).
    """

    xi: Float[Array, "N m c"]
    u: Float[Array, " ndof"]
    v: Float[Array, " ndof"] | None = None


def _before(a, b) -> Bool[Array, " *t"]:
    """Whether times a lie before b by more than rounding (b = -inf: never)."""
    return a < b - 1e-9 * (1.0 + jnp.abs(b))


class Warm(eqx.Module):
    """What a quasi-static equilibrium solve hands the next one: the factorisation it
    ended with (:class:`rheojax.fe._equilibrium.NewtonStart`) and the last
    :attr:`ORDER` + 1 equilibria it and its predecessors found, u* (m) at times t
    (newest last), from which the next solve starts: their polynomial extrapolation to
    the new time (cubic through four; of the degree one less than the number known
    while fewer are). ``known``: how many are (none: the guess is the state's u);
    ``solves``: how many solves handed it on. Never differentiated: it only says where
    Newton starts.

    Consecutive save times and stages on one piece of the forcing lie on a smooth path
    u*(t), so the first Newton correction only removes the cubic's error, ~h⁴u⁗; the
    polynomial goes through the equilibria on t's piece only (:meth:`guess`), and the
    newest equilibrium replaces a guess that would invert an element."""

    ORDER: ClassVar[int] = 3

    newton: NewtonStart
    t: Float[Array, " k"]
    u: Float[Array, "k ndof"]
    known: Int[Array, ""]
    solves: Int[Array, ""]

    @classmethod
    def blank(cls, newton: NewtonStart, n_dof: int, dtype) -> Warm:
        """A start that knows no equilibrium yet."""
        k = cls.ORDER + 1
        return cls(newton, jnp.zeros(k, dtype), jnp.zeros((k, n_dof), dtype), jnp.asarray(0), jnp.asarray(0))

    def guess(
        self, t, fallback: Float[Array, " ndof"], admissible: Callable, since: Float[ArrayLike, ""] = -jnp.inf
    ) -> Float[Array, " ndof"]:
        """The extrapolation to t, or the newest equilibrium where that is not
        ``admissible`` (an inverted element); ``fallback`` while none is known.

        Only the newest equilibria at times from ``since`` on (the last kink of the
        forcing before t) enter the polynomial: u*(t) is smooth on each piece of the
        forcing, but one through equilibria before a kink extrapolates the old rate past
        it (at the end of a push, a hold would start from a deeper push)."""
        k = self.t.shape[0]
        # how many of the newest lie on t's piece (a step that ends at a kink ends just
        # before it: its equilibrium is the kink's)
        on_piece = ~_before(self.t, since) & (jnp.arange(k) >= k - self.known)
        usable = jnp.sum(jnp.cumprod(on_piece[::-1]))

        def safe(x):
            return jnp.where(x == 0, 1.0, x)

        def lagrange(n):  # through the newest n
            ts, us = self.t[k - n :], self.u[k - n :]
            weights = [math.prod((t - ts[j]) / safe(ts[i] - ts[j]) for j in range(n) if j != i) for i in range(n)]
            return sum(w * ui for w, ui in zip(weights, us, strict=True))

        newest = self.u[k - 1]
        pred = newest
        for n in range(2, k + 1):
            pred = jnp.where(usable >= n, lagrange(n), pred)
        return jnp.where(self.known == 0, fallback, jnp.where(admissible(pred), pred, newest))

    def after(self, newton: NewtonStart, t, u, ok) -> Warm:
        """The start for the next solve. A converged solve's equilibrium joins those
        kept (replacing the newest where it is at the same time, the oldest dropping
        out); a failed one is dropped (its factorisation is handed on either way)."""
        t = jax.lax.stop_gradient(jnp.asarray(t, self.t.dtype))
        u = jax.lax.stop_gradient(u)
        same = (self.known > 0) & (t == self.t[-1])
        shifted_t = jnp.where(same, self.t.at[-1].set(t), jnp.concatenate([self.t[1:], t[None]]))
        shifted_u = jnp.where(same, self.u.at[-1].set(u), jnp.concatenate([self.u[1:], u[None]]))
        known = jnp.where(same, self.known, jnp.minimum(self.known + 1, self.t.shape[0]))
        return Warm(
            newton,
            jnp.where(ok, shifted_t, self.t),
            jnp.where(ok, shifted_u, self.u),
            jnp.where(ok, known, self.known),
            self.solves + 1,
        )

    @property
    def newest(self) -> tuple[Float[Array, ""], Float[Array, " ndof"]]:
        """(t, u*) of the newest equilibrium known."""
        return self.t[-1], self.u[-1]


class FiniteNorm(eqx.Module):
    """The step-size controller's norm of a finite-strain state: the RMS norm with ξ
    (dimensionless) in units of ``strain_unit``, the strain the forcing imposes (the
    displacement unit over the body's size), as u is in units of su. Without it ξ,
    ~1e-4 at small strain, would be controlled only to the absolute tolerance, and a
    relaxation would be crossed in one step.

    A quasi-static state (no v) is measured by ξ alone: its u is only where the next
    equilibrium solve starts (every result is the equilibrium u*(ξ, t), whose error is
    that of ξ)."""

    strain_unit: float = eqx.field(static=True)

    def __call__(self, y: Any) -> Array:
        if isinstance(y, FiniteState):
            if y.v is None:
                return optx.rms_norm(y.xi / self.strain_unit)
            y = FiniteState(xi=y.xi / self.strain_unit, u=y.u, v=y.v)
        return optx.rms_norm(y)


class _FiniteTerm(SegmentTerm):
    # E and r: (N,), or (N, m) per branch and element for a heterogeneous body
    # (rheojax.Heterogeneous); gl, gm, c3: scalars or per element (m,)
    el: hy.Elements
    layout: Layout
    gl: Float[Array, " *em"]
    gm: Float[Array, " *em"]
    kin: Finite = eqx.field(static=True)

    @property
    def mu(self):
        return self.E * self.gm

    @property
    def lam(self):
        return self.E * self.gl

    def internal(self, u, xi):
        return hy.internal_force(self.el, u, xi, self.mu, self.lam)

    def flow(self, u, xi):
        return hy.flow(self.el, u, xi, self.r, self.gl, self.gm)


class FiniteQuasiStaticTerm(_FiniteTerm):
    """Massless limit at finite strain (see the module docstring). Its drivers save the
    states and compute the outputs afterwards (:meth:`outputs_along`), so that the
    equilibria at consecutive save times share factorisations."""

    saves_states: ClassVar[bool] = True
    starts_itself: ClassVar[bool] = True

    # the velocity kinks of the forcing inside the segment (where the guesses restart)
    kinks: tuple[float, ...] = eqx.field(static=True, default=())

    def problem(self) -> EquilibriumProblem:
        return EquilibriumProblem(
            self.el,
            self.layout,
            jnp.asarray(self.free),
            self.cdofs,
            self.kin.newton_tol * self.su,
            self.kin.max_newton,
            self.kin.reuse_ratio,
        )

    def params(self, xi, d) -> EquilibriumParams:
        return EquilibriumParams(xi, self.mu, self.lam, self.f, d)

    def solve(self, t, y: FiniteState, ref=None, start: NewtonStart | None = None, guess=None):
        """(u*, the last factorisation, converged, the forces ∂W/∂u - f at u*) at (t, y),
        Newton from ``guess`` (default: y's u) and the factorisation ``start`` (None: a
        fresh one)."""
        d, _ = self.target(t, ref)
        p = self.params(y.xi, d)
        guess = y.u * self.su if guess is None else jax.lax.stop_gradient(guess)
        u, fac, ok, _, F = solve_equilibrium(p, guess, problem=self.problem(), start=start)
        return u, fac, ok, F

    def admissible(self, u: Float[Array, " ndof"]) -> Bool[Array, ""]:
        """Whether u is finite and inverts no element (a Newton start)."""
        return jnp.all(jnp.isfinite(u)) & (jnp.min(hy.jacobians(self.el, u)) > 0)

    def blank_start(self, t, y: FiniteState) -> Warm:
        """A start that the first solve refactorises, from y's u (:class:`StartedTsit5`)."""
        d, _ = self.target(t, None)
        u = jax.lax.stop_gradient(y.u * self.su)
        return Warm.blank(self.problem().blank_start(u, self.params(y.xi, d)), u.shape[0], u.dtype)

    def last_kink(self, t) -> Float[Array, ""]:
        """The last kink of the forcing before t (-inf: none)."""
        if not self.kinks:
            return jnp.asarray(-jnp.inf)
        kk = jnp.asarray(self.kinks)
        return jnp.max(jnp.where(_before(kk, t), kk, -jnp.inf))

    def solve_from(self, t, y: FiniteState, start: Warm | None, ref=None):
        """(u*, converged, the start for the next solve, the forces at u*) at (t, y),
        Newton from where ``start`` left off (None: from y's u, with a fresh
        factorisation)."""
        start = self.blank_start(t, y) if start is None else start
        guess = start.guess(t, y.u * self.su, self.admissible, self.last_kink(t))
        u, fac, ok, F = self.solve(t, y, ref, start.newton, guess)
        return u, ok, start.after(fac, t, u, ok), F

    def displacement(self, t: Float[ArrayLike, ""], y: FiniteState) -> Float[Array, " ndof"]:
        return self.solve(t, y)[0]

    def rhs(self, t, y: FiniteState, args: Any, ref=None) -> FiniteState:
        return self.rhs_from(t, y, None, ref)[0]

    def rhs_from(self, t, y: FiniteState, start: Warm | None, ref=None) -> tuple[FiniteState, Warm]:
        """The vector field at (t, y), its equilibrium solved from ``start`` (where the
        last solve left off), and the start for the next solve."""
        u, ok, warm, _ = self.solve_from(t, y, start, ref)
        bad = jnp.where(ok, 0.0, jnp.nan)
        # u' = 0: the solves start from the extrapolated equilibria, and every step
        # ends with u on its last stage's equilibrium (settle)
        return FiniteState(xi=self.flow(u, y.xi) + bad, u=jnp.zeros_like(y.u) + bad), warm

    def settle(self, t, y: FiniteState, start: Warm) -> FiniteState:
        """y with its u set to the equilibrium the last solve found at (t, y) (the last
        stage of a step is at its end point), so that a segment ends on the solution
        (a release re-equilibrates from there)."""
        t_new, u_new = start.newest
        at = (start.known > 0) & (t_new == t)
        return FiniteState(xi=y.xi, u=jnp.where(at, u_new / self.su, y.u), v=y.v)

    def prepare(self, theta, ref, args):
        raise NotImplementedError("the quasi-static finite-strain term is integrated explicitly")

    def resolve(self, prepared, x, args):
        raise NotImplementedError("the quasi-static finite-strain term is integrated explicitly")

    def solver(self) -> diffrax.AbstractAdaptiveSolver:
        return StartedTsit5()

    def equilibrate(self, y: FiniteState, t0: Float[ArrayLike, ""]) -> FiniteState:
        """The nonlinear elastic re-equilibration at a segment start (a release): the
        springs respond at once with the new free set, ξ is unchanged."""
        u, _, ok, _ = self.solve(t0, y)
        u = jax.lax.stop_gradient(u)  # a Newton start only: no derivative through it
        return FiniteState(xi=y.xi, u=jnp.where(ok, u / self.su, y.u), v=y.v)

    def outputs(self, t, y: FiniteState, args: Any) -> Outputs:
        return self.outputs_from(t, y, None)[0]

    def outputs_from(self, t, y: FiniteState, start: Warm | None) -> tuple[Outputs, Warm]:
        """:meth:`outputs` with the equilibrium solved from ``start``, and the start for
        the next solve."""
        u, ok, warm, F = self.solve_from(t, y, start)
        lam_c = F[jnp.asarray(self.cdofs)] * self.cactive
        out = self.packed_outputs(u, lam_c)
        bad = jnp.where(ok, 0.0, jnp.nan)
        return Outputs(out.u + bad, out.lam + bad, out.reactions + bad), warm

    def outputs_along(
        self, ts: Float[Array, " T"], ys: FiniteState, finish: Callable = lambda t, out: out
    ) -> tuple[Any, Warm]:
        """``finish(t, outputs)`` at a sequence of save times and their states, each
        equilibrium solved from where the one before left off, and the last start
        (its counts: the solves' work)."""

        def one(start, x):
            out, start = self.outputs_from(x[0], x[1], start)
            return start, finish(x[0], out)

        y0 = jax.tree_util.tree_map(lambda a: a[0], ys)
        warm, outs = jax.lax.scan(one, self.blank_start(ts[0], y0), (ts, ys))
        return outs, warm


class _Prepared(eqx.Module):
    theta: Float[Array, ""]
    fac: Factor
    K: tuple
    C: tuple
    u0: Float[Array, " ndof"]
    xi0: Float[Array, "N m c"]


class FiniteDynamicTerm(_FiniteTerm):
    """Inertial model at finite strain with CSM (see the module docstring)."""

    mass_values: Float[Array, " n"]
    consistent: bool = eqx.field(static=True)
    mass_factor: Factor | None
    M_band: Matrix
    c_v: Float[Array, " *em"]

    def _mass_mv(self, x):
        return self.asm.matvec(self.mass_values, x) if self.consistent else self.mass_values * x

    def _split(self, y):
        return y.u * self.su, y.v * self.sv, y.xi

    def displacement(self, t: Float[ArrayLike, ""], y: FiniteState) -> Float[Array, " ndof"]:
        return y.u * self.su

    def acceleration(self, t, y: FiniteState, ref=None):
        u, v, xi = self._split(y)
        c = jnp.asarray(self.cdofs)
        d, dv = self.target(t, ref)
        F = self.f - self.internal(u, xi) - hy.dashpot_force(self.el, u, v, self.c_v, self.gl, self.gm)
        a_c = scatter_dofs(self.n_dof, c, self.cactive * (-2.0 * self.psi * (v[c] - dv) - self.psi**2 * (u[c] - d)))
        if self.consistent:
            assert self.mass_factor is not None
            a = self.layout.solve(self.mass_factor, F - self._mass_mv(a_c), self.free) + a_c
        else:
            a = self.free * F / self.mass_values + a_c
        return a, F

    def rhs(self, t, y: FiniteState, args: Any, ref=None) -> FiniteState:
        u, v, xi = self._split(y)
        a, _ = self.acceleration(t, y, ref)
        return FiniteState(xi=self.flow(u, xi), u=v / self.su, v=a / self.sv)

    def solver(self) -> diffrax.AbstractAdaptiveSolver:
        return NewtonESDIRK(iterations=self.kin.stage_iterations)

    def prepare(self, theta, ref, args, y0: FiniteState | None = None) -> _Prepared:
        assert y0 is not None  # NewtonESDIRK passes the step's start
        u0, _, xi0 = self._split(y0)
        w = 1.0 / (1.0 + theta * self.r)
        K = hy.tangent_matrix(self.el, self.layout, u0, xi0, self.mu, self.lam, w)
        C = hy.dashpot_matrix(self.el, self.layout, u0, self.c_v, self.gl, self.gm)
        fac = self.layout.factor_matrix(combine((1.0, theta, theta**2), (self.M_band, C, K)), self.free)
        return _Prepared(jnp.asarray(theta), fac, K, C, u0, xi0)

    def resolve(self, prepared: _Prepared, x: FiniteState, args: Any) -> FiniteState:
        """An approximate (I - θJ)⁻¹ x: J with the tangents at the step start, ξ
        eliminated with its own relaxation (exact at small strain)."""
        th = prepared.theta
        xu, xv, xxi = self._split(x)
        c = jnp.asarray(self.cdofs)
        psi = self.psi
        w = 1.0 / (1.0 + th * self.r)
        wvc = self.cactive * (xv[c] - th * psi**2 * xu[c]) / (1.0 + th * psi) ** 2
        Wc = scatter_dofs(self.n_dof, c, wvc)
        lay = self.layout

        band = lay.matvec

        _, dR = jax.jvp(
            lambda xi: self.internal(prepared.u0, xi), (prepared.xi0,), (hy.per_element(w)[..., None] * xxi,)
        )
        rhs = self._mass_mv(xv - Wc) - th * band(prepared.K, xu + th * Wc) - th * band(prepared.C, Wc) - th * dR
        Wv = lay.solve(prepared.fac, rhs, self.free) + Wc
        du = xu + th * Wv
        # the linearised strain of du (ε̄ with the averaged nodal volume)
        zero = jnp.zeros_like(du)
        _, H = jax.jvp(lambda x: hy.modified_gradients(self.el, x), (zero,), (du,))
        eps = hy.to_components(0.5 * (H + jnp.swapaxes(H, -1, -2)), self.el.dim)
        dxi = hy.per_element(w)[..., None] * (xxi + th * hy.per_element(self.r)[..., None] * eps[None])
        return FiniteState(xi=dxi, u=du / self.su, v=Wv / self.sv)

    def outputs(self, t, y: FiniteState, args: Any) -> Outputs:
        u, _, _ = self._split(y)
        a, F = self.acceleration(t, y)
        lam_c = (self._mass_mv(a) - F)[jnp.asarray(self.cdofs)] * self.cactive
        return self.packed_outputs(u, lam_c)


def check_finite_material(c3) -> None:
    """The quasi-static finite-strain mode takes c3 = 0 (concrete values only)."""
    try:
        val = np.asarray(c3)
    except Exception:  # noqa: BLE001 - traced
        return
    if np.any(val > 0):
        raise ValueError(
            "finite kinematics in the quasi-static mode needs c3 = 0 (a parallel dashpot makes the "
            "displacement a stiff state of its own); use the dynamic mode for c3 > 0"
        )
