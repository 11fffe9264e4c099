r"""Simulation modes: quasi-static and dynamic, as types.

A mode owns everything that differs between the massless limit and the inertial model
(the vector fields themselves are in :mod:`rheojax.sim._dynamics`):

- the state it integrates (:meth:`AbstractMode.initial_state`),
- the term of a segment (:meth:`AbstractMode.term`) from the per-simulation
  :class:`Operators` and a segment's :class:`ConstraintView`,
- what happens when a segment starts (:meth:`AbstractMode.start_segment`): in the
  quasi-static mode the springs re-equilibrate instantly with the new free set,
- the first step, the step-size controller and the reverse-mode adjoint.

Both simulation drivers (:mod:`rheojax.simulate` for static constraint sets,
:mod:`rheojax.sim._events` for contact) build their terms here, so the two cannot drift.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Hashable
from typing import Any, ClassVar, Literal

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from ..fe import _hyperelastic as hy
from ..fe._assembly import Assembly
from ..fe._frames import BlockMap, block_map, rotate_dofs, rotate_values
from ..fe._kinematics import AbstractKinematics, Finite, Small
from ..fe._lifting import lifting, selection
from ..fe._linalg import Matrix, NodeCoupling, RowMix
from ..fe._linear import Layout
from ._dynamics import DynamicTerm, Outputs, QuasiStaticTerm, SegmentTerm, State, dynamic_bands
from ._finite import FiniteDynamicTerm, FiniteNorm, FiniteQuasiStaticTerm, FiniteState
from ._material import Material
from ._solvers import QuantisedStepSize

__all__ = ["AbstractMode", "QuasiStatic", "Dynamic", "Operators", "ConstraintView", "mode_from_name"]


class Operators(eqx.Module):
    """What a simulation computes once from the material: stiffness values, body force,
    and the scales of the state.

    Attributes:
        asm, layout: the discretisation's assembly and band layout.
        K: values of M_γ = γλ Jλ + γμ Jμ on the assembly's pattern (m; times a branch
            modulus E_i it is that branch's stiffness).
        f: body force per dof (N).
        material: the parameters.
        psi: CSM frequency (1/s); su, sv: units of displacement and velocity states.
        gravity: whether ``f`` is nonzero (static).
        el: element data for the finite-strain laws and the strain diagnostics.
        gl, gm: Lamé factors per unit modulus (per element for a heterogeneous body).
        kinematics: small or finite strain.
        frames: nodal frames (n_nodes, d, d) the operators are expressed in
            (:mod:`rheojax.fe._frames`; None: global coordinates), see :meth:`rotated`;
            blocks: the pattern's node blocks that rotate matrix values (with frames).
    """

    asm: Assembly
    layout: Layout
    K: Float[Array, " nnz"]
    f: Float[Array, " ndof"]
    material: Material
    psi: float
    su: float
    sv: float
    gravity: bool = eqx.field(static=True)
    el: hy.Elements | None = None
    gl: Float[Array, " *em"] | float = 0.0
    gm: Float[Array, " *em"] | float = 0.0
    kinematics: AbstractKinematics = eqx.field(static=True, default=Small())
    frames: Float[Array, "n d d"] | None = None
    blocks: BlockMap | None = None

    @property
    def finite(self) -> bool:
        return isinstance(self.kinematics, Finite)

    def rotated(self, frames: Float[Array, "n d d"]) -> Operators:
        """The operators in the nodal frames ``frames`` (:mod:`rheojax.fe._frames`): the
        stiffness Tᵀ K T on the same pattern and the body force Tᵀ f (the mass follows
        in the dynamic mode: :meth:`Dynamic.mass_values`). Small strain only."""
        if self.finite:
            raise NotImplementedError("nodal frames (frictionless slanted faces) with finite kinematics")
        bmap = block_map(self.asm.rows, self.asm.cols, self.asm.n_dof, self.asm.dim)
        return eqx.tree_at(
            lambda o: (o.K, o.f, o.frames, o.blocks),
            self,
            (rotate_values(self.K, bmap, frames), rotate_dofs(self.f, frames), frames, bmap),
            is_leaf=lambda x: x is None,
        )

    def diagnose(self, out: Outputs) -> Outputs:
        """``out`` with the smallest element J and the peak principal strain of its u."""
        if self.el is None:
            return out
        jmin = jnp.min(hy.jacobians(self.el, out.u))
        strain = hy.peak_strain(self.el, out.u, self.finite)
        return eqx.tree_at(lambda o: (o.jmin, o.strain), out, (jmin, strain), is_leaf=lambda x: x is None)

    def error_norm(self, length: float) -> Callable:
        """The step-size controller's norm for this state (``length``: the body's
        size): the RMS norm, with a finite-strain state's ξ in units of su / length
        (:class:`rheojax.sim._finite.FiniteNorm`)."""
        return FiniteNorm(self.su / length) if self.finite else optx.rms_norm

    def finite_fields(self) -> dict:
        assert self.el is not None and isinstance(self.kinematics, Finite)
        return dict(
            el=self.el, layout=self.layout, gl=jnp.asarray(self.gl), gm=jnp.asarray(self.gm), kin=self.kinematics
        )


class ConstraintView(eqx.Module):
    """The constraints of one segment as the vector fields see them.

    Attributes:
        free: 1.0 on free dofs (ndof,).
        cdofs: dofs that may be constrained during the segment (static).
        cactive: which of them are (1.0): all for boundary constraints, the active
            contacts for instruments.
        owner: the constraint or instrument each one's multiplier is reported under.
        n_owner: number of owners.
        targets: ``targets(t, ref) -> (d, d')`` at ``cdofs``.
        lift_dofs, lift_cols, lift_vals, n_lift: the lifting selection P
            (:func:`rheojax.fe._lifting.selection`); ``rep``: one position in ``cdofs``
            per column of P (a constrained value is constant on a column's dofs).
        lift_key: a hashable key under which the segment's lifting may be shared with
            other segments of the same simulation (None: not shared).
        mix, slide: sliding Coulomb contacts (None: no Coulomb instrument): the row
            operation that puts the friction forces on the sliding dofs, and which of
            ``cdofs`` slide (their contact force is reported like a multiplier).
        damp: dynamic 3D Coulomb contacts: the damper of the linearised friction
            direction on the sliding dofs (None: none;
            :meth:`rheojax.sim._contact.ContactTargets.damper`).
        kinks: the velocity kinks of the forcing inside the segment (static).
    """

    free: Float[Array, " ndof"]
    cdofs: np.ndarray
    cactive: Float[Array, " nc"]
    owner: Int[Array, " nc"]
    n_owner: int = eqx.field(static=True)
    targets: Any = None
    lift_dofs: Any = None
    lift_cols: Any = None
    lift_vals: Any = 1.0
    n_lift: int = eqx.field(static=True, default=0)
    rep: np.ndarray | None = None
    lift_key: Hashable | None = eqx.field(static=True, default=None)
    mix: RowMix | None = None
    slide: Float[Array, " nc"] | None = None
    damp: NodeCoupling | None = None
    kinks: tuple[float, ...] = eqx.field(static=True, default=())


class DynamicBands(eqx.Module):
    """The dynamic mode's per-simulation constants: K in row (ELLPACK) form for the
    products inside the time loop, K and M in band form for the factorisations."""

    K_ell: Float[Array, "ndof w"]
    K_band: Matrix
    M_band: Matrix


class AbstractMode(eqx.Module):
    """A simulation mode (see the module docstring). Final subclasses:
    :class:`QuasiStatic`, :class:`Dynamic`."""

    name: ClassVar[str]
    # whether every segment needs its constraints to hold the body (a static equilibrium)
    needs_support: ClassVar[bool]

    @abc.abstractmethod
    def initial_state(self, ops: Operators) -> State | FiniteState:
        """The body at rest and undeformed."""

    def prepare(self, ops: Operators) -> Any:
        """What every segment's term shares, computed once per simulation (outside any
        loop over segments)."""
        return None

    @abc.abstractmethod
    def term(self, ops: Operators, prepared: Any, kappa, view: ConstraintView, cache: dict) -> SegmentTerm:
        """The vector field of one segment. ``prepared`` is :meth:`prepare`'s; ``cache``
        memoises, within one trace, what segments with the same ``view.lift_key``
        share (liftings, mass factors)."""

    @abc.abstractmethod
    def start_segment(self, term: SegmentTerm, y: Any, t0) -> Any:
        """The state a segment starting at ``t0`` starts from, given where the previous
        one ended."""

    @abc.abstractmethod
    def dt0(self, t0, t1, *, after_event: bool = False, carried=None) -> float | Float[Array, ""]:
        """The first step of a segment [t0, t1]. ``carried``: a step size the segment
        may start with instead (finite; NaN: none), where the previous segment ended at
        an event that leaves the dynamics smooth (see :meth:`proposal`)."""

    def proposal(self, controller_state) -> Float[Array, ""]:
        """The step size the controller proposed last (from its final state, a
        ``SaveAt(controller_state=True)``), for the next segment's :meth:`dt0`; NaN
        where the controller does not tell it."""
        return jnp.asarray(jnp.nan)

    @abc.abstractmethod
    def controller(
        self, rtol: float, atol: float, norm: Callable = optx.rms_norm
    ) -> diffrax.AbstractAdaptiveStepSizeController:
        """The step-size controller (before clipping to the protocol's kinks); ``norm``
        measures the scaled error of a step (a batch: :func:`rheojax.sweep._lockstep.batch_norm`)."""

    @abc.abstractmethod
    def adjoint(self) -> diffrax.AbstractAdjoint:
        """The reverse-mode adjoint ``simulate`` uses by default."""

    def step_controller(
        self, rtol: float, atol: float, kinks, norm: Callable = optx.rms_norm
    ) -> diffrax.AbstractStepSizeController:
        """:meth:`controller`, told the velocity kinks of the forcing (``jump_ts``)
        so that no step straddles one."""
        ctrl = self.controller(rtol, atol, norm)
        if len(kinks):
            ctrl = diffrax.ClipStepSizeController(ctrl, jump_ts=kinks)
        return ctrl

    @staticmethod
    def common(ops: Operators, kappa, view: ConstraintView) -> dict:
        E, r = ops.material.E, ops.material.rates(kappa)
        if E.ndim == 2:  # per element (m, N) (a heterogeneous body, finite strain): (N, m)
            E, r = E.T, r.T
        return dict(
            asm=ops.asm,
            K=ops.K,
            free=view.free,
            cdofs=view.cdofs,
            cactive=view.cactive,
            owner=view.owner,
            n_owner=view.n_owner,
            targets=view.targets,
            f=ops.f,
            E=E,
            r=r,
            c3=ops.material.c3,
            psi=ops.psi,
            su=ops.su,
            sv=ops.sv,
            mix=view.mix,
            slide=view.slide,
            damp=view.damp,
        )


class QuasiStatic(AbstractMode):
    """The massless limit: the free dofs are in equilibrium at every instant; the state
    is (u, q). A release makes the springs jump to the new equilibrium."""

    name: ClassVar[str] = "quasi-static"
    needs_support: ClassVar[bool] = True

    def initial_state(self, ops: Operators) -> State | FiniteState:
        n, nb = ops.asm.n_dof, ops.material.n_branches
        if ops.finite:
            assert ops.el is not None
            return FiniteState(xi=jnp.zeros((nb, ops.el.n_elements, hy.n_components(ops.el.dim))), u=jnp.zeros(n))
        return State(u=jnp.zeros(n), q=jnp.zeros((nb, n)))

    def lifting(self, ops: Operators, view: ConstraintView, cache: dict):
        key = ("lifting", view.lift_key)
        if view.lift_key is not None and key in cache:
            return cache[key]
        n = ops.asm.n_dof
        if view.n_lift == 0 and not ops.gravity:
            out = (jnp.zeros((n, 0)), jnp.zeros(n))
        else:
            P = selection(n, view.lift_dofs, view.lift_cols, view.n_lift, view.lift_vals)
            out = lifting(ops.asm, ops.layout, ops.K, ops.f, view.free, P, view.mix)
        if view.lift_key is not None:
            cache[key] = out
        return out

    def term(
        self, ops: Operators, prepared: None, kappa, view: ConstraintView, cache: dict
    ) -> QuasiStaticTerm | FiniteQuasiStaticTerm:
        if ops.finite:
            return FiniteQuasiStaticTerm(**ops.finite_fields(), **self.common(ops, kappa, view), kinks=view.kinks)
        H, g = self.lifting(ops, view, cache)
        assert view.rep is not None  # the quasi-static mode needs the lifting's representatives
        return QuasiStaticTerm(H=H, g=g, rep=view.rep, **self.common(ops, kappa, view))

    def start_segment(self, term: QuasiStaticTerm | FiniteQuasiStaticTerm, y: Any, t0) -> Any:
        return term.equilibrate(y, t0)

    def dt0(self, t0, t1, *, after_event: bool = False, carried=None) -> float | Float[Array, ""]:
        # a segment that starts at a contact event starts at a kink of the solution; a
        # quasi-static segment takes a few steps, and restarts from the small step
        return 1e-5 * (t1 - t0) if after_event else (t1 - t0) * 1e-3

    def controller(self, rtol: float, atol: float, norm: Callable = optx.rms_norm) -> diffrax.PIDController:
        return diffrax.PIDController(rtol=rtol, atol=atol, norm=norm)

    def adjoint(self) -> diffrax.RecursiveCheckpointAdjoint:
        # Quasi-static solves take few steps per segment (a dozen for a
        # push-hold-release): a checkpoint per step (32 slots: the state only, no
        # factorisation is carried) avoids the recomputation of diffrax's default
        # schedule.
        return diffrax.RecursiveCheckpointAdjoint(checkpoints=32)


class Dynamic(AbstractMode):
    """The inertial model with CSM; the state is (u, q, v).

    Attributes:
        mass: ``"lumped"`` (diagonal, the default) or ``"consistent"``.
        damping: stiffness-proportional damping β_K (s): an extra dashpot β_K·ΣE_i in
            parallel, which makes elastic waves die out (0 disables it).
    """

    mass: Literal["lumped", "consistent"] = eqx.field(static=True, default="lumped")
    damping: float = eqx.field(static=True, default=1e-4)
    name: ClassVar[str] = "dynamic"
    needs_support: ClassVar[bool] = False

    def __check_init__(self):
        if self.mass not in ("lumped", "consistent"):
            raise ValueError(f"mass must be lumped | consistent, got {self.mass!r}")
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"damping must be a finite number >= 0, got {self.damping}")

    @property
    def consistent(self) -> bool:
        return self.mass == "consistent"

    def initial_state(self, ops: Operators) -> State | FiniteState:
        n, nb = ops.asm.n_dof, ops.material.n_branches
        if ops.finite:
            assert ops.el is not None
            xi = jnp.zeros((nb, ops.el.n_elements, hy.n_components(ops.el.dim)))
            return FiniteState(xi=xi, u=jnp.zeros(n), v=jnp.zeros(n))
        return State(u=jnp.zeros(n), q=jnp.zeros((nb, n)), v=jnp.zeros(n))

    def mass_values(self, ops: Operators) -> Float[Array, " n"]:
        """The lumped (per dof) or consistent (on the pattern) mass, in the operators'
        frames. A lumped mass is the same for every component of a node, so rotating
        it changes nothing."""
        asm = ops.asm
        if not self.consistent:
            return jnp.asarray(asm.mass_lumped)
        mass = jnp.asarray(asm.mass_consistent)
        if ops.frames is None:
            return mass
        assert ops.blocks is not None  # set with the frames (Operators.rotated)
        return rotate_values(mass, ops.blocks, ops.frames)

    def prepare(self, ops: Operators) -> DynamicBands:
        """K row by row, K and the mass matrix in band form: once per simulation (per
        segment where the segment has its own nodal frames)."""
        mass = self.mass_values(ops)
        K_band, M_band = dynamic_bands(ops.asm, ops.layout, ops.K, mass, self.consistent)
        return DynamicBands(ops.asm.ell(ops.K), K_band, M_band)

    def term(
        self, ops: Operators, prepared: DynamicBands, kappa, view: ConstraintView, cache: dict
    ) -> DynamicTerm | FiniteDynamicTerm:
        mass = self.mass_values(ops)
        mfac = None
        if self.consistent:
            key = ("mass factor", view.lift_key)
            mfac = cache.get(key) if view.lift_key is not None else None
            if mfac is None:
                if view.mix is None:
                    mfac = ops.layout.factor(mass, view.free)
                else:  # sliding Coulomb contacts: the free rows of E M
                    mfac = ops.layout.factor_matrix_mixed(ops.layout.matrix(mass), view.mix, view.free)
                if view.lift_key is not None:
                    cache[key] = mfac
        c_v = ops.material.c3 + self.damping * jnp.sum(ops.material.E, axis=-1)
        if ops.finite:
            return FiniteDynamicTerm(
                mass_values=mass,
                consistent=self.consistent,
                mass_factor=mfac,
                M_band=prepared.M_band,
                c_v=c_v,
                **ops.finite_fields(),
                **self.common(ops, kappa, view),
            )
        return DynamicTerm(
            mass_values=mass,
            consistent=self.consistent,
            layout=ops.layout,
            mass_factor=mfac,
            c_v=c_v,
            K_ell=prepared.K_ell,
            K_band=prepared.K_band,
            M_band=prepared.M_band,
            **self.common(ops, kappa, view),
        )

    def start_segment(self, term: DynamicTerm | FiniteDynamicTerm, y: Any, t0) -> Any:
        return y

    def dt0(self, t0, t1, *, after_event: bool = False, carried=None) -> float | Float[Array, ""]:
        if not after_event:
            return min(1e-5, (t1 - t0) * 1e-3)
        fresh = jnp.minimum(1e-5, 1e-3 * (t1 - t0))
        if carried is None:
            return fresh
        return jnp.where(jnp.isfinite(carried), jnp.minimum(carried, t1 - t0), fresh)

    def proposal(self, controller_state) -> Float[Array, ""]:
        return QuantisedStepSize.proposal(controller_state)

    def controller(self, rtol: float, atol: float, norm: Callable = optx.rms_norm) -> QuantisedStepSize:
        # the wrapped controller supplies rtol, atol, norm (properties; pyright expects fields)
        return QuantisedStepSize(diffrax.PIDController(rtol=rtol, atol=atol, norm=norm))  # pyright: ignore[reportCallIssue]

    def adjoint(self) -> diffrax.RecursiveCheckpointAdjoint:
        # hundreds of steps per segment and a banded factor in the solver state: keep
        # diffrax's default (memory-bounded) checkpoint schedule
        return diffrax.RecursiveCheckpointAdjoint()


def mode_from_name(
    name: str, *, mass: Literal["lumped", "consistent"] = "lumped", damping: float = 1e-4
) -> AbstractMode:
    """``"quasi-static"`` or ``"dynamic"`` (scenario files, the CLI) as a mode."""
    if name == QuasiStatic.name:
        return QuasiStatic()
    if name == Dynamic.name:
        return Dynamic(mass=mass, damping=float(damping))
    raise ValueError(f"mode must be quasi-static | dynamic, got {name!r}")
