r"""The vector fields: dynamic (Eq. 2-4 with CSM) and quasi-static (massless limit).

State. The branch forces are written F_i = E_i M_γ q_i, where q_i is branch i's spring
elongation field (metres, like u). Then the paper's branch law
F_i' + (E_i/η_i) F_i = E_i M_γ v becomes q_i' = v - r_i q_i with r_i = E_i / η_i(κ), and
the internal force is F = M_γ z with z = Σ_i E_i q_i + c3 v. This is the paper's model,
unchanged (F_i is recovered as E_i M_γ q_i); it keeps every state component in
displacement units, which is what makes one tolerance fit all of them.

Dynamic mode (state u, v, q):

    M v' = -M_γ (Σ E_i q_i + c_v v) + f + λ,     c_v = c3 + β_K Σ E_i

with the constrained dofs following the CSM error dynamics
a_c = d'' - 2ψ (v_c - d') - ψ² (u_c - d) and λ the multipliers. β_K is the
stiffness-proportional damping: an extra dashpot β_K Σ E_i in parallel, which damps
elastic waves (their rate grows with frequency) and leaves slow responses alone.

Quasi-static mode (state u, q), the limit M -> 0: the free-dof equilibrium
P_f (M_γ z - f) = 0 determines v. With H = -K_ff^{-1} K_fc (K = M_γ; the static
"lifting" of constrained values into the body, precomputed per constraint set) and
g = K_ff^{-1} f_f:

    c3 > 0:  v_f = -(y_f - g_f)/c3 + H (y_c / c3 + v_c),            y = Σ E_i q_i
    c3 = 0:  v_f =  R_f / E + H (v_c - R_c / E),   R = Σ E_i r_i q_i,  E = Σ E_i

(the second is the time derivative of the equilibrium, exact while it holds), and
v_c = d' - ψ (u_c - d). Both forms are v = -a_f + H (a_c + v_c): the vector field and
its resolvent need only products with H, no solve. When the constraint set changes
(release) the springs respond instantly: :meth:`QuasiStaticTerm.equilibrate` applies
the elastic jump that restores equilibrium with the new free set (c3 = 0).

Both terms are affine in the state for a fixed κ and constraint set, and expose their
resolvent (I - θJ)^{-1} for :class:`rheojax.sim._solvers.LinearESDIRK`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..fe._assembly import Assembly, scatter_dofs
from ..fe._linalg import Matrix, NodeCoupling, RowMix, combine
from ..fe._linear import Factor, Layout
from ._solvers import AffineTerm, LinearESDIRK

__all__ = ["State", "Outputs", "SegmentTerm", "QuasiStaticTerm", "DynamicTerm", "dynamic_bands"]


class State(eqx.Module):
    """The solver state, in the units of the scenario (u, q in ``su``; v in ``sv``).

    Attributes:
        q: spring elongation field of each Maxwell branch, (N, ndof).
        u: nodal displacements, (ndof,).
        v: nodal velocities (dynamic mode; ``None`` in the quasi-static one).
    """

    q: Float[Array, "N ndof"]
    u: Float[Array, " ndof"]
    v: Float[Array, " ndof"] | None = None


class Outputs(eqx.Module):
    """What is saved at each save time.

    Attributes:
        u: displacements (m), (ndof,).
        lam: multipliers = reaction forces on the body (N), (ndof,); zero off the
            constrained dofs.
        reactions: total reaction per constraint (and instrument) and component (N).
        inst_force: compressive contact force of each instrument (N), or None.
        jmin, strain: smallest element J = det F and largest principal strain
            (:func:`rheojax.fe._hyperelastic.peak_strain`), added by the drivers.
    """

    u: Float[Array, " ndof"]
    lam: Float[Array, " ndof"]
    reactions: Float[Array, "c d"]
    inst_force: Float[Array, " ni"] | None = None
    jmin: Float[Array, ""] | None = None
    strain: Float[Array, ""] | None = None


class SegmentTerm(AffineTerm):
    """The vector field of one segment (constant κ and active set): what both modes'
    terms share, and what the drivers ask of them.

    ``cdofs`` are the (static) dofs that may be constrained during the segment and
    ``cactive`` says which are (1.0) -- all of them for boundary constraints, the
    active contacts for instruments. ``owner`` maps each to the constraint or
    instrument its multiplier is reported under.
    """

    # the drivers save the states and compute the outputs afterwards, along the save
    # times (``outputs_along``), instead of computing them at each save time
    saves_states: ClassVar[bool] = False
    # its integrator's first stage solves the starting equilibrium from the state as
    # it comes (afresh), so a driver may skip the mode's ``start_segment`` where that
    # state is already a good Newton start (one traced solve less)
    starts_itself: ClassVar[bool] = False

    asm: Assembly
    K: Float[Array, " nnz"]
    free: Float[Array, " ndof"]
    cdofs: np.ndarray
    cactive: Float[Array, " nc"]
    owner: Array
    n_owner: int = eqx.field(static=True)
    targets: Callable
    f: Float[Array, " ndof"]
    E: Float[Array, " N *em"]  # (N, m): per element (finite strain, a heterogeneous body)
    r: Float[Array, " N *em"]
    c3: Float[Array, " *em"]
    psi: float
    su: float
    sv: float
    mix: RowMix | None  # sliding Coulomb contacts: their row operation (None: none)
    slide: Float[Array, " nc"] | None  # which cdofs slide (their friction force is reported)
    damp: NodeCoupling | None  # dynamic 3D slides: the linearised friction direction (None: none)

    @property
    def n_dof(self) -> int:
        return self.asm.n_dof

    @property
    def report(self) -> Float[Array, " nc"]:
        """1.0 on the cdofs whose contact force is reported: the active constraints and
        the sliding Coulomb dofs."""
        return self.cactive if self.slide is None else self.cactive + self.slide

    def _mixed(self, x: Float[Array, "ndof ..."]) -> Float[Array, "ndof ..."]:
        return x if self.mix is None else self.mix.apply(x)

    def node_velocity(self, t: Float[ArrayLike, ""], y: Any) -> Float[Array, " ndof"]:
        """The nodal velocities (m/s) at (t, y) (for slip events)."""
        raise NotImplementedError(f"{type(self).__name__} has no velocity for Coulomb friction")

    def target(
        self, t: Float[ArrayLike, ""], ref: Float[ArrayLike, ""] | None
    ) -> tuple[Float[Array, " nc"], Float[Array, " nc"]]:
        return self.targets(t, ref)

    def reactions_by_constraint(self, lam_c: Float[Array, " nc"]) -> Float[Array, "c d"]:
        """Σ λ per (owner, component): shape (n_owner, dim)."""
        d = self.asm.dim
        comp = jnp.asarray(self.cdofs) % d
        seg = jnp.asarray(self.owner) * d + comp
        out = jax.ops.segment_sum(lam_c * self.report, seg, num_segments=self.n_owner * d)
        return out.reshape(self.n_owner, d)

    def packed_outputs(self, u: Float[Array, " ndof"], lam_c: Float[Array, " nc"]) -> Outputs:
        """Outputs from the displacements and the multipliers at ``cdofs``."""
        return Outputs(u, scatter_dofs(self.n_dof, jnp.asarray(self.cdofs), lam_c), self.reactions_by_constraint(lam_c))

    @abc.abstractmethod
    def outputs(self, t: Float[ArrayLike, ""], y: Any, args: Any) -> Outputs:
        """Displacements and multipliers at (t, y)."""

    def displacement(self, t: Float[ArrayLike, ""], y: Any) -> Float[Array, " ndof"]:
        """The nodal displacements (m) at (t, y)."""
        return y.u * self.su

    def solver(self) -> diffrax.AbstractAdaptiveSolver:
        """The diffrax solver for this term."""
        return LinearESDIRK()


class QuasiStaticTerm(SegmentTerm):
    """Massless limit; :class:`State` (u, q) in units of ``su``."""

    H: Float[Array, "ndof ng"]
    g: Float[Array, " ndof"]
    rep: np.ndarray  # one constrained-dof position per lifting group

    def _split(self, y):
        return y.u * self.su, y.q * self.su

    def _pack(self, du, dq):
        return State(u=du / self.su, q=dq / self.su)

    def _lift(self, x_c):
        """H x_c, using that x_c is constant on each lifting group (zero off them)."""
        return self.H @ x_c[jnp.asarray(self.rep)]

    def _velocity(self, a, v_c):
        c = jnp.asarray(self.cdofs)
        v_c = v_c * self.cactive
        return -self.free * a + self._lift((a[c] + v_c) * self.cactive) + scatter_dofs(self.n_dof, c, v_c)

    def _a(self, q):
        E, r, c3 = self.E, self.r, self.c3
        pos = c3 > 0
        c3s = jnp.where(pos, c3, 1.0)
        y = jnp.tensordot(E, q, axes=1)
        R = jnp.tensordot(E * r, q, axes=1)
        return jnp.where(pos, (y - self.g) / c3s, -R / jnp.sum(E))

    def velocity(
        self, t: Float[ArrayLike, ""], y: State, ref: Float[ArrayLike, ""] | None = None
    ) -> Float[Array, " ndof"]:
        u, q = self._split(y)
        c = jnp.asarray(self.cdofs)
        d, dv = self.target(t, ref)
        v_c = dv - self.psi * (u[c] - d)
        return self._velocity(self._a(q), v_c)

    def rhs(self, t: Float[ArrayLike, ""], y: State, args: Any, ref: Float[ArrayLike, ""] | None = None) -> State:
        _, q = self._split(y)
        v = self.velocity(t, y, ref)
        return self._pack(v, v[None] - self.r[:, None] * q)

    def prepare(self, theta: Float[ArrayLike, ""], ref: Float[ArrayLike, ""], args: Any) -> Any:
        return theta

    def resolve(self, theta: Any, x: State, args: Any) -> State:
        xu, xq = self._split(x)
        E, r, c3 = self.E, self.r, self.c3
        c = jnp.asarray(self.cdofs)
        w = 1.0 / (1.0 + theta * r)
        v_c = -self.psi * xu[c] / (1.0 + theta * self.psi)
        pos = c3 > 0
        S = jnp.sum(E * w)
        T = jnp.sum(E * r * w)
        Yb = jnp.tensordot(E * w, xq, axes=1)
        rho = jnp.tensordot(E * r * w, xq, axes=1)
        a = jnp.where(pos, Yb / jnp.where(pos, c3 + theta * S, 1.0), -rho / (jnp.sum(E) - theta * T))
        V = self._velocity(a, v_c)
        return self._pack(xu + theta * V, (xq + theta * V[None]) * w[:, None])

    def equilibrate(self, y: State, t0: Float[ArrayLike, ""] | None = None) -> State:
        """Elastic jump restoring free-dof equilibrium (springs respond instantly; with
        c3 > 0 the dashpot forbids a jump and the state is returned unchanged). The
        jump does not depend on the time ``t0``."""
        u, q = self._split(y)
        c = jnp.asarray(self.cdofs)
        ysum = jnp.tensordot(self.E, q, axes=1)
        delta = self.free * (self.g - ysum + self._lift(ysum[c] * self.cactive)) / jnp.sum(self.E)
        delta = jnp.where(self.c3 > 0, 0.0, 1.0) * delta
        return State(u=(u + delta) / self.su, q=(q + delta[None]) / self.su)

    def outputs(self, t: Float[ArrayLike, ""], y: State, args: Any) -> Outputs:
        """Displacements and multipliers λ_c = (M_γ z - f)_c (reaction forces on the
        body), computed on the constrained rows only."""
        u, q = self._split(y)
        v = self.velocity(t, y)
        z = jnp.tensordot(self.E, q, axes=1) + self.c3 * v
        c = self.cdofs
        rows = np.isin(self.asm.rows, c)
        local = np.searchsorted(c, self.asm.rows[rows])
        Kz = jax.ops.segment_sum(self.K[np.flatnonzero(rows)] * z[self.asm.cols[rows]], local, num_segments=len(c))
        lam_c = (Kz - self.f[jnp.asarray(c)]) * self.report
        return self.packed_outputs(u, lam_c)

    def node_velocity(self, t: Float[ArrayLike, ""], y: State) -> Float[Array, " ndof"]:
        return self.velocity(t, y)


def dynamic_bands(
    asm: Assembly, layout: Layout, K: Float[Array, " nnz"], mass: Float[Array, " n"], consistent: bool
) -> tuple[Matrix, Matrix]:
    """K and the mass matrix in the layout's form, for :class:`DynamicTerm` (once per simulation)."""
    if not consistent:
        mass = jnp.zeros(len(asm.rows), jnp.asarray(mass).dtype).at[jnp.asarray(asm.diag_index)].set(mass)
    return layout.matrix(K), layout.matrix(mass)


class DynamicTerm(SegmentTerm):
    """Inertial model with CSM; :class:`State` (u, q in ``su``; v in ``sv``)."""

    mass_values: Float[Array, " n"]  # lumped (ndof,) or consistent (nnz,) values
    consistent: bool = eqx.field(static=True)
    layout: Layout
    mass_factor: Factor | None
    c_v: Float[Array, ""]
    K_ell: Float[Array, "ndof w"]  # K row by row (Assembly.ell, made once per simulation)
    K_band: Matrix  # K and the mass matrix in the layout's form (its .matrix), made once
    M_band: Matrix

    def _K_mv(self, x):
        return self.asm.ell_matvec(self.K_ell, x)

    def _split(self, y):
        return y.u * self.su, y.v * self.sv, y.q * self.su

    def _pack(self, du, dv, dq):
        return State(u=du / self.su, q=dq / self.su, v=dv / self.sv)

    def _mass_mv(self, x):
        return self.asm.matvec(self.mass_values, x) if self.consistent else self.mass_values * x

    def acceleration(
        self, t: Float[ArrayLike, ""], y: State, ref: Float[ArrayLike, ""] | None = None
    ) -> tuple[Float[Array, " ndof"], Float[Array, " ndof"]]:
        u, v, q = self._split(y)
        c = jnp.asarray(self.cdofs)
        d, dv = self.target(t, ref)
        z = jnp.tensordot(self.E, q, axes=1) + self.c_v * v
        F = self.f - self._K_mv(z)
        a_c = scatter_dofs(self.n_dof, c, self.cactive * (-2.0 * self.psi * (v[c] - dv) - self.psi**2 * (u[c] - d)))
        Fa = F
        if self.damp is not None:  # the friction force's turn with the sliding velocity
            Fa = F - self.damp.apply(v - scatter_dofs(self.n_dof, c, dv))
        if self.consistent:
            assert self.mass_factor is not None  # made by Dynamic.term with consistent mass
            a = self.layout.solve(self.mass_factor, self._mixed(Fa - self._mass_mv(a_c)), self.free) + a_c
        elif self.mix is None:
            a = self.free * Fa / self.mass_values + a_c
        else:  # a sliding row b: m_b a_b = F_b - s μ σ λ_a, λ_a = m_a a_a - F_a
            a = self.free * self._mixed(Fa - self.mass_values * a_c) / self.mass_values + a_c
        return a, F

    def rhs(self, t: Float[ArrayLike, ""], y: State, args: Any, ref: Float[ArrayLike, ""] | None = None) -> State:
        _, v, q = self._split(y)
        a, _ = self.acceleration(t, y, ref)
        return self._pack(v, a, v[None] - self.r[:, None] * q)

    def _shift(self, theta):
        w = 1.0 / (1.0 + theta * self.r)
        s = theta * jnp.sum(self.E * w) + self.c_v
        return w, s

    def prepare(self, theta: Float[ArrayLike, ""], ref: Float[ArrayLike, ""], args: Any) -> Any:
        _, s = self._shift(theta)
        lay, M = self.layout, self.M_band
        if self.damp is not None:  # its damper C enters as θ C
            M = lay.with_coupling(M, self.damp, theta)
        A = combine((theta * s, 1.0), (self.K_band, M))
        if self.mix is not None:  # sliding Coulomb contacts: the free rows of E (θ s K + M)
            return theta, lay.factor_matrix_mixed(A, self.mix, self.free)
        return theta, lay.factor_matrix(A, self.free)

    def resolve(self, prepared: Any, x: State, args: Any) -> State:
        theta, fac = prepared
        xu, xv, xq = self._split(x)
        c = jnp.asarray(self.cdofs)
        w, s = self._shift(theta)
        psi = self.psi
        wvc = self.cactive * (xv[c] - theta * psi**2 * xu[c]) / (1.0 + theta * psi) ** 2
        Wc = scatter_dofs(self.n_dof, c, wvc)
        zb = jnp.tensordot(self.E * w, xq, axes=1)
        # A Wc = θ s K Wc + M Wc: one product with K for both terms
        rhs = self._mass_mv(xv - Wc) - theta * self._K_mv(zb + s * Wc)
        if self.damp is not None:
            rhs = rhs - theta * self.damp.apply(Wc)
        Wv = self.layout.solve(fac, self._mixed(rhs), self.free) + Wc
        return self._pack(xu + theta * Wv, Wv, (xq + theta * Wv[None]) * w[:, None])

    def outputs(self, t: Float[ArrayLike, ""], y: State, args: Any) -> Outputs:
        u, _, _ = self._split(y)
        a, F = self.acceleration(t, y)
        lam_c = (self._mass_mv(a) - F)[jnp.asarray(self.cdofs)] * self.report
        return self.packed_outputs(u, lam_c)

    def node_velocity(self, t: Float[ArrayLike, ""], y: State) -> Float[Array, " ndof"]:
        assert y.v is not None
        return y.v * self.sv
