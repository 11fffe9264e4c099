r"""The vector fields at finite strain (:class:`rheojax.Finite`), both modes.

State (:class:`FiniteState`): the branches' viscous internal variables ξ (per branch
and element, :mod:`rheojax.fe._hyperelastic`), the displacements u (in the scenario's
unit ``su``) and, in the dynamic mode, the velocities v (in ``sv``).

Quasi-static (:class:`FiniteQuasiStaticTerm`): at every evaluation the free dofs are
put in nonlinear equilibrium with the constrained values d(t) and the current ξ
(:func:`rheojax.fe._equilibrium.solve_equilibrium`, Newton from the state's u). Then
ξ' is the flow rule at that equilibrium and u' = ∂u*/∂ξ · ξ' + ∂u*/∂d · d', the
implicit-function derivative (taken with the factorisation in hand), so that the state's
u tracks the equilibrium and each Newton solve starts next to it. The state's u is only
that starting point: the results are the equilibrium u*, their derivatives come from
the implicit function theorem, and the step-size control measures ξ alone
(:class:`FiniteNorm`). The remaining ODE in ξ is not stiff (its rates are the
branches' E_i/η_i), so an explicit adaptive Runge-Kutta method integrates it
(:class:`rheojax.sim._solvers.StartedTsit5`), handing every equilibrium solve the
factorisation the one before ended with (modified Newton across stages and steps); the
outputs at the save times are computed after the solve, along the save times, in the
same way (:meth:`FiniteQuasiStaticTerm.outputs_along`). A
Newton solve that fails (no convergence, inverted elements) makes the vector field
non-finite, and the step is rejected and retried with a smaller one. A release is a
nonlinear elastic re-equilibration with the new free set (:meth:`equilibrate`).
c3 > 0 is not offered in this mode (it would make u a stiff state of its own).

Dynamic (:class:`FiniteDynamicTerm`): M v' = f - ∂W/∂u - C(u) v + λ with the
neo-Hookean springs, the finite-strain dashpot c_v = c3 + β_K ΣE_i, CSM rows as in
the small-strain model, and ξ' the flow rule. The implicit stages are solved by
modified Newton (:class:`rheojax.sim._solvers.NewtonESDIRK`) with one factorisation
of M + θC + θ² Σ_i w_i K_i per step (K_i branch i's tangent at the step start,
w_i = 1/(1 + θ r_i) from eliminating ξ), reused across the stages.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from ..fe import _hyperelastic as hy
from ..fe._assembly import scatter_dofs
from ..fe._equilibrium import (
    EquilibriumParams,
    EquilibriumProblem,
    NewtonStart,
    equilibrium_tangent,
    solve_equilibrium,
)
from ..fe._kinematics import Finite
from ..fe._linalg import Matrix, combine
from ..fe._linear import Factor, Layout
from ._dynamics import Outputs, SegmentTerm
from ._solvers import NewtonESDIRK, StartedTsit5

__all__ = ["FiniteState", "FiniteNorm", "FiniteQuasiStaticTerm", "FiniteDynamicTerm"]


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


class FiniteNorm(eqx.Module):
    """The step-size controller's norm of a finite-strain state: the RMS norm with ξ
    (dimensionless) in units of ``strain_unit``, the strain the forcing imposes (the
    displacement unit over the body's size), as u is in units of su. Without it ξ,
    ~1e-4 at small strain, would be controlled only to the absolute tolerance, and a
    relaxation would be crossed in one step.

    A quasi-static state (no v) is measured by ξ alone: its u is only where the next
    equilibrium solve starts (every result is the equilibrium u*(ξ, t), whose error is
    that of ξ), and its rate, the implicit-function derivative taken with whatever
    factorisation is in hand, need not be accurate."""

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

    def solve(self, t, y: FiniteState, ref=None, start: NewtonStart | None = None):
        """(u*, the last factorisation, converged, parameters, targets' velocities) at
        (t, y), Newton from y's u and the factorisation ``start`` (None: a fresh one)."""
        d, dv = self.target(t, ref)
        p = self.params(y.xi, d)
        u, fac, ok, _ = solve_equilibrium(p, y.u * self.su, problem=self.problem(), start=start)
        return u, fac, ok, p, dv

    def blank_start(self, t, y: FiniteState) -> NewtonStart:
        """A Newton start that the first solve refactorises (:class:`StartedTsit5`)."""
        d, _ = self.target(t, None)
        return self.problem().blank_start(y.u * self.su, self.params(y.xi, d))

    def displacement(self, t: Float[ArrayLike, ""], y: FiniteState) -> Float[Array, " ndof"]:
        return self.solve(t, y)[0]

    def rhs(self, t, y: FiniteState, args: Any, ref=None) -> FiniteState:
        return self.rhs_from(t, y, None, ref)[0]

    def rhs_from(self, t, y: FiniteState, start: NewtonStart | None, ref=None) -> tuple[FiniteState, NewtonStart]:
        """The vector field at (t, y), its equilibrium solved from ``start``, and the
        factorisation that solve ended with."""
        u, fac, ok, p, dv = self.solve(t, y, ref, start)
        dxi = self.flow(u, y.xi)
        zero = jnp.zeros_like
        dp = EquilibriumParams(dxi, zero(p.mu), zero(p.lam), zero(p.f), dv)
        # u' only steers the next Newton start: no derivative is taken through it, and
        # the factorisation in hand serves
        du = jax.lax.stop_gradient(
            equilibrium_tangent(self.problem(), u, jax.lax.stop_gradient(p), jax.lax.stop_gradient(dp), fac.fac)
        )
        bad = jnp.where(ok, 0.0, jnp.nan)
        return FiniteState(xi=dxi + bad, u=du / self.su + bad), fac

    def prepare(self, theta, ref, args):
        raise NotImplementedError("the quasi-static finite-strain term is integrated explicitly")

    def resolve(self, prepared, x, args):
        raise NotImplementedError("the quasi-static finite-strain term is integrated explicitly")

    def solver(self) -> diffrax.AbstractAdaptiveSolver:
        return StartedTsit5()

    def equilibrate(self, y: FiniteState, t0: Float[ArrayLike, ""]) -> FiniteState:
        """The nonlinear elastic re-equilibration at a segment start (a release): the
        springs respond at once with the new free set, ξ is unchanged."""
        u, _, ok, _, _ = self.solve(t0, y)
        u = jax.lax.stop_gradient(u)  # a Newton start only: no derivative through it
        return FiniteState(xi=y.xi, u=jnp.where(ok, u / self.su, y.u), v=y.v)

    def outputs(self, t, y: FiniteState, args: Any) -> Outputs:
        return self.outputs_from(t, y, None)[0]

    def outputs_from(self, t, y: FiniteState, start: NewtonStart | None) -> tuple[Outputs, NewtonStart]:
        """:meth:`outputs` with the equilibrium solved from ``start``, and the
        factorisation that solve ended with."""
        u, fac, ok, p, _ = self.solve(t, y, None, start)
        lam_c = (self.internal(u, y.xi) - self.f)[jnp.asarray(self.cdofs)] * self.cactive
        out = self.packed_outputs(u, lam_c)
        bad = jnp.where(ok, 0.0, jnp.nan)
        return Outputs(out.u + bad, out.lam + bad, out.reactions + bad), fac

    def outputs_along(self, ts: Float[Array, " T"], ys: FiniteState, finish: Callable = lambda t, out: out) -> Outputs:
        """``finish(t, outputs)`` at a sequence of save times and their states, each
        equilibrium solved from the factorisation the one before ended with."""

        def one(start, x):
            out, start = self.outputs_from(x[0], x[1], start)
            return start, finish(x[0], out)

        y0 = jax.tree_util.tree_map(lambda a: a[0], ys)
        return jax.lax.scan(one, self.blank_start(ts[0], y0), (ts, ys))[1]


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
