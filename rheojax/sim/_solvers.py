r"""A structure-exploiting ESDIRK solver for affine vector fields, as a diffrax solver.

For y' = f(t, y) = J y + g(t) an ESDIRK stage Y_i = R_i + γh f(t_i, Y_i) (R_i the
explicit part) has the exact solution

.. math:: f(t_i, Y_i) = (I - γh J)^{-1} f(t_i, R_i),

so each stage costs one vector-field evaluation and one application of the
*resolvent* (I - γhJ)^{-1}: no Newton iteration, no dense Jacobian, no cancellation in
(Y_i - R_i)/γ. The term supplies the resolvent (:class:`AffineTerm`); it can prepare
(factorise) it once per step because γh is the same for every stage of an ESDIRK.

The tableau is Kværnø's 5(4) method (A-L stable, stiffly accurate, 7 stages, FSAL),
the one diffrax's ``Kvaerno5`` uses (Kværnø, BIT 44 (2004) 489-502); its dense output
here is quintic Hermite rather than cubic.

Forcing that is piecewise in time (plate velocities) is evaluated on the piece of the
step: the solver passes ``ref = (t0 + t1) / 2`` so that stages outside [t0, t1]
(c_3 = 1.23) extrapolate that piece. With the kinks given to the step-size controller
as ``jump_ts``, every step lies on one piece and the method keeps its order.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from diffrax import AbstractTerm
from jaxtyping import Array, Float

__all__ = [
    "AffineTerm",
    "LinearESDIRK",
    "NewtonESDIRK",
    "StartedTsit5",
    "QuinticHermiteInterpolation",
    "QuantisedStepSize",
    "reuse_or_compute",
]


def _kvaerno5_tableau():
    """Kværnø's 5(4) tableau, from diffrax's public ``Kvaerno5.tableau``: the full
    7 x 7 A (explicit first stage, γ = 0.26 on the diagonal), the weights, the error
    weights and the stage times."""
    tab = diffrax.Kvaerno5.tableau
    n = len(tab.b_sol)
    A = np.zeros((n, n))
    for i, row in enumerate(tab.a_lower):
        A[i + 1, : len(row)] = row
    return A, np.asarray(tab.a_diagonal, float), np.asarray(tab.b_sol), np.asarray(tab.b_error), np.r_[0.0, tab.c]


_A, _DIAG, _B, _BERR, _C = _kvaerno5_tableau()
_g = float(_DIAG[1])


class AffineTerm(AbstractTerm):
    """An ODE term y' = J y + g(t) with J constant, exposing its resolvent.

    Subclasses implement :meth:`rhs` (the vector field, with an optional ``ref`` time
    that selects the piece of piecewise forcing), :meth:`prepare` (anything that
    depends on θ = γh only, e.g. a factorisation) and :meth:`resolve`, which returns
    (I - θJ)^{-1} x.
    """

    @abc.abstractmethod
    def rhs(self, t, y, args, ref=None):
        """The vector field f(t, y)."""

    @abc.abstractmethod
    def prepare(self, theta, ref, args) -> Any:
        """Precompute what the resolvent needs for this θ (called once per step)."""

    @abc.abstractmethod
    def resolve(self, prepared, x, args):
        """(I - θ J)^{-1} x."""

    # diffrax.AbstractTerm interface ------------------------------------------------
    def vf(self, t, y, args):
        return self.rhs(t, y, args)

    def contr(self, t0, t1, **kwargs):
        return t1 - t0

    def prod(self, vf, control):
        return jtu.tree_map(lambda v: control * v, vf)


def _unwrap(terms) -> AffineTerm:
    # diffeqsolve wraps every term to normalise the direction of time (its WrapTerm,
    # not public API): look through any wrapper by its ``term`` field. Forward time only
    # (t0 < t1): the wrapper's direction is then +1.
    while not isinstance(terms, AffineTerm) and isinstance(getattr(terms, "term", None), AbstractTerm):
        terms = terms.term
    if not isinstance(terms, AffineTerm):
        raise TypeError(f"LinearESDIRK needs an AffineTerm, got {type(terms).__name__}")
    return terms


class QuinticHermiteInterpolation(diffrax.AbstractLocalInterpolation):
    """Fifth-order Hermite interpolation from y, y' and y'' at both ends of a step.

    Kvaerno5 comes with cubic Hermite dense output only (error O(h^4)), which on the
    long steps of slow relaxation is far less accurate than the steps themselves;
    matching y'' as well makes the dense output as accurate as the 5th-order steps.
    """

    t0: Any
    t1: Any
    coeffs: Any  # pytree of (6, ...) arrays: y0, h f0, h^2 f0', y1, h f1, h^2 f1'

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return jtu.tree_map(lambda a, b: a - b, self.evaluate(t1), self.evaluate(t0))
        th = (t0 - self.t0) / jnp.where(self.t1 == self.t0, 1.0, self.t1 - self.t0)
        th2, th3 = th * th, th * th * th
        th4, th5 = th3 * th, th3 * th2
        basis = jnp.stack(
            [
                1 - 10 * th3 + 15 * th4 - 6 * th5,
                th - 6 * th3 + 8 * th4 - 3 * th5,
                0.5 * (th2 - 3 * th3 + 3 * th4 - th5),
                10 * th3 - 15 * th4 + 6 * th5,
                -4 * th3 + 7 * th4 - 3 * th5,
                0.5 * (th3 - 2 * th4 + th5),
            ]
        )
        return jtu.tree_map(lambda c: jnp.tensordot(basis, c, axes=1), self.coeffs)

    @classmethod
    def from_derivatives(cls, *, t0, t1, y0, y1, f0, df0, f1, df1):
        h = t1 - t0
        coeffs = jtu.tree_map(
            lambda a, b, c, d, e, f: jnp.stack([a, h * b, h * h * c, d, h * e, h * h * f]),
            y0,
            f0,
            df0,
            y1,
            f1,
            df1,
        )
        return cls(t0=t0, t1=t1, coeffs=coeffs)


class LinearESDIRK(diffrax.AbstractAdaptiveSolver):
    """Kværnø 5(4) ESDIRK, linearly implicit: exact for affine terms (:class:`AffineTerm`).

    One ``prepare`` (e.g. a sparse factorisation) per step and one resolvent application
    per implicit stage; FSAL. Dense output is quintic Hermite: y'' = ∂f/∂t + J f comes
    from one ``jax.jvp`` of the vector field per step (also FSAL). Use with
    ``diffrax.PIDController``.
    """

    term_structure: ClassVar = AffineTerm
    interpolation_cls: ClassVar[Callable[..., diffrax.AbstractLocalInterpolation]] = (
        QuinticHermiteInterpolation.from_derivatives
    )

    def order(self, terms):
        return 5

    def error_order(self, terms):
        return 5

    def init(self, terms, t0, t1, y0, args):
        term = _unwrap(terms)
        f0, df0 = _f_and_df(term, t0, y0, args, t0)
        shape = jax.eval_shape(lambda: term.prepare(jnp.asarray(1.0, jnp.result_type(t0, float)), t0, args))
        blank = jtu.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
        return f0, df0, jnp.asarray(-1.0, jnp.result_type(t0, float)), blank

    def func(self, terms, t0, y0, args):
        return _unwrap(terms).rhs(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        term = _unwrap(terms)
        h = t1 - t0
        ref = t0 + 0.5 * h
        theta = _g * h
        f_prev, df_prev, theta_prev, prep_prev = solver_state
        # after a jump (or a rejected step: FSAL values are then those of y0 anyway)
        f0, df0 = reuse_or_compute(
            jnp.logical_not(made_jump), (f_prev, df_prev), (term, t0, y0, args, ref), fn=_f_and_df
        )
        # J is constant over the solve, so what `prepare` makes depends on θ alone: keep
        # the last one while the step size is unchanged (see QuantisedStepSize)
        same = jnp.abs(theta - theta_prev) <= 1e-9 * jnp.abs(theta)
        prepared = reuse_or_compute(same, prep_prev, (term, theta, ref, args), fn=_prepare)
        theta = jnp.where(same, theta_prev, theta)
        # stages 1..6 in a scan over a buffer of all 7 increments k_j = h f_j (rows of A
        # are zero past the diagonal): one traced copy of rhs + resolve, not six
        k0 = jtu.tree_map(lambda f: h * f, f0)
        buf = jtu.tree_map(lambda k: jnp.zeros((7,) + k.shape, k.dtype).at[0].set(k), k0)

        def stage(buf, i):
            a = jnp.asarray(_A)[i]
            Ri = jtu.tree_map(lambda y, kb: y + jnp.tensordot(a, kb, axes=1), y0, buf)
            ti = t0 + jnp.asarray(_C)[i] * h
            w = term.resolve(prepared, term.rhs(ti, Ri, args, ref=ref), args)
            buf = jtu.tree_map(lambda kb, ww: kb.at[i].set(h * ww), buf, w)
            return buf, None

        buf, _ = jax.lax.scan(stage, buf, jnp.arange(1, 7))
        y1 = jtu.tree_map(lambda y, kb: y + jnp.tensordot(jnp.asarray(_B), kb, axes=1), y0, buf)
        y_error = jtu.tree_map(lambda kb: jnp.tensordot(jnp.asarray(_BERR), kb, axes=1), buf)
        # stiffly accurate: the last stage is y1, and its w = f(t1, y1)
        f1 = jtu.tree_map(lambda kb, f: jnp.where(h > 0, kb[6] / jnp.where(h > 0, h, 1.0), f), buf, f0)
        df1 = _df(term, t1, y1, f1, args, ref)
        dense_info = dict(y0=y0, y1=y1, f0=f0, df0=df0, f1=f1, df1=df1)
        return y1, y_error, dense_info, (f1, df1, theta, prepared), diffrax.RESULTS.successful


def _prepare(term, theta, ref, args):
    return term.prepare(theta, ref, args)


def _while_select(skip, prev, operands, fn):
    # a while loop of zero or one trip: XLA updates its carry in place, whereas a
    # `lax.cond` copies its operands and results (on XLA:CPU, for the banded factor
    # and the term's bands, a good part of a dynamic step)
    def body(state):
        return jnp.zeros_like(state[0]), fn(*operands)

    return jax.lax.while_loop(lambda state: state[0], body, (jnp.logical_not(skip), prev))[1]


@eqx.filter_custom_jvp
def reuse_or_compute(skip, prev, operands, *, fn):
    """``prev if skip else fn(*operands)``, without the copies of a ``lax.cond``.

    ``fn(*operands)`` must return a pytree like ``prev`` (floating-point leaves). A zero-or-one-trip
    ``lax.while_loop`` in the primal (cheap: no copies; but while loops have no
    reverse-mode derivative), a ``lax.cond`` on the tangents (linear, so it
    transposes): forward and reverse mode both work, and give what the ``cond`` gives.
    """
    return _while_select(skip, prev, operands, fn)


@reuse_or_compute.def_jvp
def _reuse_or_compute_jvp(primals, tangents, *, fn):
    skip, prev, operands = primals
    _, dprev, doperands = tangents
    out = _while_select(skip, prev, operands, fn)
    # symbolic zeros (None) may stand for a leaf or a whole subtree
    zeros = lambda t, p: jtu.tree_map(jnp.zeros_like, p) if t is None else t  # noqa: E731
    dprev = jtu.tree_map(zeros, dprev, prev, is_leaf=lambda x: x is None)

    def tangent_new():
        _, dout = eqx.filter_jvp(lambda ops: fn(*ops), (operands,), (doperands,))
        return jtu.tree_map(zeros, dout, out, is_leaf=lambda x: x is None)

    return out, jax.lax.cond(skip, lambda: dprev, tangent_new)


def _df(term, t, y, f, args, ref):
    """y'' = ∂f/∂t + (∂f/∂y) f, exactly, by forward-mode autodiff."""
    _, df = jax.jvp(lambda tt, yy: term.rhs(tt, yy, args, ref=ref), (t, y), (jnp.ones_like(t), f))
    return df


def _f_and_df(term, t, y, args, ref):
    f = term.rhs(t, y, args, ref=ref)
    return f, _df(term, t, y, f, args, ref)


class QuantisedStepSize(diffrax.AbstractAdaptiveStepSizeController):
    """Rounds the step sizes an adaptive controller proposes down to a geometric ladder
    h = ratio^k, so that consecutive steps often share h, and :class:`LinearESDIRK`
    reuses its factorisation of (M + γh s K). The ladder costs a few percent more
    steps; the factorisation, the dominant cost of a dynamic step, is skipped on
    every repeat. With ``hold = m`` an accepted step grows only when the proposal is
    more than m rungs above it (hysteresis, as in Hairer & Wanner's RADAU5): a few
    more steps, far fewer factorisations. Wrap this in
    ``diffrax.ClipStepSizeController`` for ``jump_ts``.
    """

    controller: diffrax.AbstractAdaptiveStepSizeController
    ratio: float = 2.0**0.25
    hold: int = 1

    @property
    def rtol(self):
        return self.controller.rtol

    @property
    def atol(self):
        return self.controller.atol

    @property
    def norm(self):
        return self.controller.norm

    def _q(self, dt):
        dt = jax.lax.stop_gradient(dt)
        k = jnp.floor(jnp.log(dt) / jnp.log(self.ratio) + 1e-9)
        return jnp.where(dt > 0, self.ratio**k, dt)

    def wrap(self, direction):
        return QuantisedStepSize(self.controller.wrap(direction), self.ratio, self.hold)  # pyright: ignore[reportCallIssue]

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t1_, state = self.controller.init(terms, t0, t1, y0, dt0, args, func, error_order)
        h = self._q(t1_ - t0)
        return t0 + h, (state, h)

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state):
        keep, nt0, nt1, jump, state, result = self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state[0]
        )
        h_new = self._q(nt1 - nt0)
        if self.hold:
            # hysteresis: an accepted step may grow only by more than ``hold`` rungs;
            # proposals up to ``hold`` rungs above keep h, and the factorisation
            h_prev = self._q(t1 - t0)
            stay = keep & (h_new > h_prev) & (h_new <= h_prev * self.ratio**self.hold * (1 + 1e-9))
            h_new = jnp.where(stay, h_prev, h_new)
        return keep, nt0, nt0 + h_new, jump, (state, h_new), result

    @staticmethod
    def proposal(controller_state) -> Float[Array, ""]:
        """The step size the controller proposed last (for the step after the last one)."""
        return controller_state[1]


def _reject_nonfinite(y0, y1, y_error):
    """A step whose candidate or error is not finite (a vector field that reported a
    failed inner solve) gets an infinite error: the controller rejects it and shrinks
    the step (a NaN error would poison the step-size update instead)."""
    leaves = jtu.tree_leaves((y1, y_error))
    bad = jnp.logical_not(jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])))
    y1 = jtu.tree_map(lambda a, b: jnp.where(bad, a, b), y0, y1)
    y_error = jtu.tree_map(lambda e: jnp.where(bad, jnp.inf, e), y_error)
    return y1, y_error


def _tsit5_tableau():
    """Tsitouras' 5(4) tableau, from diffrax's public ``Tsit5.tableau``: the full 7 x 7 A
    (the last row is the weights: FSAL), the weights, the error weights, the stage times."""
    tab = diffrax.Tsit5.tableau
    A = np.zeros((7, 7))
    for i, row in enumerate(tab.a_lower):
        A[i + 1, : len(row)] = row
    return A, np.asarray(tab.b_sol), np.asarray(tab.b_error), np.r_[0.0, tab.c]


_TA, _TB, _TBERR, _TC = _tsit5_tableau()


class StartedTsit5(diffrax.AbstractAdaptiveSolver):
    """Tsitouras' 5(4) method (diffrax's ``Tsit5`` tableau and dense output) for a vector
    field whose every evaluation solves an equilibrium by Newton's method
    (:class:`rheojax.sim._finite.FiniteQuasiStaticTerm`): the solver hands each
    evaluation the factorisation the last one ended with, from stage to stage and step
    to step, so that a solve refactorises only where that one no longer contracts fast
    (:class:`rheojax.fe._equilibrium.NewtonStart`). The term provides
    ``rhs_from(t, y, start) -> (f, start)``, ``blank_start(t, y)`` and
    ``settle(t1, y1, start) -> y1`` (the step's end state, which the term may correct
    with what the last stage, at that state, solved). Non-finite steps (a Newton solve
    that failed) are rejected."""

    term_structure: ClassVar = AbstractTerm
    interpolation_cls: ClassVar[Callable[..., diffrax.AbstractLocalInterpolation]] = diffrax.Tsit5.interpolation_cls

    def order(self, terms):
        return 5

    def error_order(self, terms):
        return 5

    def init(self, terms, t0, t1, y0, args):
        # no first evaluation here: the first step makes it (FSAL unknown), in its one
        # traced copy of the vector field
        term = _unwrap_any(terms)
        f0 = jtu.tree_map(jnp.zeros_like, y0)
        return f0, term.blank_start(t0, y0), jnp.asarray(False)

    def func(self, terms, t0, y0, args):
        return _unwrap_any(terms).rhs(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        term = _unwrap_any(terms)
        h = t1 - t0
        f_prev, start, known = solver_state
        # the first-stage value: FSAL's, unless unknown (the first step, after a jump)
        reuse0 = known & jnp.logical_not(made_jump)
        buf = jtu.tree_map(lambda f: jnp.zeros((7,) + f.shape, f.dtype).at[0].set(h * f), f_prev)

        def stage(carry, i):
            buf, start = carry
            a = jnp.asarray(_TA)[i]
            yi = jtu.tree_map(lambda y, kb: y + jnp.tensordot(a, kb, axes=1), y0, buf)
            ti = t0 + jnp.asarray(_TC)[i] * h
            f, start = jax.lax.cond((i == 0) & reuse0, lambda: (f_prev, start), lambda: term.rhs_from(ti, yi, start))
            buf = jtu.tree_map(lambda kb, ff: kb.at[i].set(h * ff), buf, f)
            return (buf, start), None

        # stages 0..6, the last at y1 (FSAL): one traced copy of the Newton solve
        (buf, start), _ = jax.lax.scan(stage, (buf, start), jnp.arange(7))
        f0 = jtu.tree_map(lambda kb, f: jnp.where(h > 0, kb[0] / jnp.where(h > 0, h, 1.0), f), buf, f_prev)
        y1 = jtu.tree_map(lambda y, kb: y + jnp.tensordot(jnp.asarray(_TB), kb, axes=1), y0, buf)
        y_error = jtu.tree_map(lambda kb: jnp.tensordot(jnp.asarray(_TBERR), kb, axes=1), buf)
        f1 = jtu.tree_map(lambda kb, f: jnp.where(h > 0, kb[6] / jnp.where(h > 0, h, 1.0), f), buf, f0)
        y1, y_error = _reject_nonfinite(y0, y1, y_error)
        dense_info = dict(y0=y0, y1=y1, k=buf)
        y1 = term.settle(t1, y1, start)
        return y1, y_error, dense_info, (f1, start, jnp.asarray(True)), diffrax.RESULTS.successful


def _unwrap_any(terms) -> Any:
    # the term inside diffeqsolve's direction wrapper (see _unwrap)
    inner = getattr(terms, "term", None)
    while isinstance(inner, AbstractTerm):
        terms, inner = inner, getattr(inner, "term", None)
    return terms


class NewtonESDIRK(LinearESDIRK):
    """Kværnø 5(4) ESDIRK for nonlinear terms: every implicit stage is solved by
    ``iterations`` modified-Newton iterations with the term's approximate resolvent
    (``term.prepare(θ, ref, args, y0)``, its Jacobian taken at a step's start). The last
    correction enters the error estimate, so a stage that has not converged makes the
    step be rejected; non-finite steps are rejected too.

    The resolvent is kept from step to step while the step size is unchanged (see
    :class:`QuantisedStepSize`) and the last step's stage iterations contracted by
    ``reuse_ratio`` or better -- a W-method's use of an approximate Jacobian: the error
    estimate tells when it no longer serves -- and prepared afresh otherwise."""

    iterations: int = eqx.field(static=True, default=2)
    reuse_ratio: float = eqx.field(static=True, default=0.1)
    # Dense output: cubic Hermite on the first and last stage derivatives (as diffrax's
    # Kvaerno5). The quintic one needs y'' = J f, and J times the stage iterates'
    # residual, amplified by the stiff modes, would spoil it.
    interpolation_cls: ClassVar[Callable[..., diffrax.AbstractLocalInterpolation]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def init(self, terms, t0, t1, y0, args):
        term = _unwrap(terms)
        one = jnp.asarray(1.0, jnp.result_type(t0, float))
        shape = jax.eval_shape(lambda: _prepare_at(term, one, t0, args, y0))
        blank = jtu.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
        return term.rhs(t0, y0, args, ref=t0), -one, blank, one

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        term = _unwrap(terms)
        h = t1 - t0
        ref = t0 + 0.5 * h
        theta = _g * h
        f_prev, theta_prev, prep_prev, rho_prev = solver_state
        f0 = reuse_or_compute(jnp.logical_not(made_jump), f_prev, (term, t0, y0, args, ref), fn=_f)
        same = (jnp.abs(theta - theta_prev) <= 1e-9 * jnp.abs(theta)) & (rho_prev <= self.reuse_ratio)
        prepared = reuse_or_compute(same, prep_prev, (term, theta, ref, args, y0), fn=_prepare_at)
        theta = jnp.where(same, theta_prev, theta)
        k0 = jtu.tree_map(lambda f: h * f, f0)
        buf = jtu.tree_map(lambda k: jnp.zeros((7,) + k.shape, k.dtype).at[0].set(k), k0)
        conv0 = jtu.tree_map(jnp.zeros_like, y0)

        def rms(x):
            return jnp.max(jnp.stack([jnp.sqrt(jnp.mean(a * a)) for a in jtu.tree_leaves(x)]))

        def stage(carry, i):
            buf, conv, rho_max = carry
            a = jnp.asarray(_A)[i]
            Ri = jtu.tree_map(lambda y, kb: y + jnp.tensordot(a, kb, axes=1), y0, buf)
            ti = t0 + jnp.asarray(_C)[i] * h
            w = term.resolve(prepared, term.rhs(ti, Ri, args, ref=ref), args)
            prev, dw = w, w
            for _ in range(self.iterations - 1):
                Yi = jtu.tree_map(lambda r, ww: r + theta * ww, Ri, w)
                g = jtu.tree_map(lambda f, ww: f - ww, term.rhs(ti, Yi, args, ref=ref), w)
                prev, dw = dw, term.resolve(prepared, g, args)
                w = jtu.tree_map(lambda ww, d: ww + d, w, dw)
            # what the stage still lacks: about ρ/(1 - ρ) times the last correction, ρ the
            # contraction of the iteration (Hairer & Wanner's estimate; ρ = 1: unknown)
            if self.iterations > 1:
                rho = rms(dw) / jnp.maximum(rms(prev), 1e-300)
                # converged to round-off: the ratio of two noise-level corrections means nothing
                rho = jnp.where(rms(dw) <= 1e-13 * rms(w), 0.0, rho)
                lack = jnp.where(rho < 0.9, rho / (1.0 - jnp.minimum(rho, 0.9)), jnp.inf)
            else:
                rho = lack = jnp.asarray(0.0)
            conv = jtu.tree_map(lambda c, d: c + lack * jnp.abs(theta * d), conv, dw)
            buf = jtu.tree_map(lambda kb, ww: kb.at[i].set(h * ww), buf, w)
            return (buf, conv, jnp.maximum(rho_max, rho)), None

        (buf, conv, rho_max), _ = jax.lax.scan(stage, (buf, conv0, jnp.zeros_like(theta)), jnp.arange(1, 7))
        y1 = jtu.tree_map(lambda y, kb: y + jnp.tensordot(jnp.asarray(_B), kb, axes=1), y0, buf)
        y_error = jtu.tree_map(lambda kb, c: jnp.abs(jnp.tensordot(jnp.asarray(_BERR), kb, axes=1)) + c, buf, conv)
        f1 = jtu.tree_map(lambda kb, f: jnp.where(h > 0, kb[6] / jnp.where(h > 0, h, 1.0), f), buf, f0)
        y1, y_error = _reject_nonfinite(y0, y1, y_error)
        dense_info = dict(y0=y0, y1=y1, k=buf)
        return y1, y_error, dense_info, (f1, theta, prepared, rho_max), diffrax.RESULTS.successful


def _f(term, t, y, args, ref):
    return term.rhs(t, y, args, ref=ref)


def _prepare_at(term, theta, ref, args, y0):
    return term.prepare(theta, ref, args, y0)
