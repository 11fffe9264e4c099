"""``simulate(material, scenario) -> Result``: a pure function that jit, grad and vmap
go through.

Per segment (constant constraint set and κ) it builds the affine vector field
(:mod:`rheojax.dynamics`) and integrates it with ``diffrax.diffeqsolve`` using the
structure-exploiting :class:`rheojax.solvers.LinearESDIRK` and a PID step-size
controller that is told the protocol's velocity kinks (``jump_ts``). What depends on
the material but not on time is computed once per call: the stiffness values, the
band factorisation of the free block and, in the quasi-static mode, the lifting
H = -K_ff^{-1} K_fc of each constraint set.

Float64 is required (``jax.config.update("jax_enable_x64", True)`` before building
arrays): forces span 1e-3..1e3 N, viscosities 1e4..1e7 Pa·s and the analytic checks
hold to 1e-6; float32 cannot carry that.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .dynamics import DynamicTerm, QuasiStaticTerm, StaticTargets, dynamic_bands
from .material import Material
from .scenario import Ref, Scenario
from .solvers import LinearESDIRK, QuantisedStepSize

__all__ = ["simulate", "Result", "require_x64", "reverse_adjoint"]


def require_x64() -> None:
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "rheojax needs 64-bit floats: run jax.config.update('jax_enable_x64', True) "
            "at the start of your program (before creating any arrays)"
        )


class Result(eqx.Module):
    """Output of :func:`simulate`.

    Attributes:
        ts: save times (s), (T,). A time where the constraint set changes (a release)
            appears twice: the left and the right limit.
        u: nodal displacements (m), (T, n_nodes, d).
        lam: Lagrange multipliers = reaction forces on the body (N), (T, n_nodes, d);
            zero on unconstrained dofs.
        reactions: total reaction of each constraint (N), (T, n_constraints, d).
        force: force on the instrument (N), compression positive, (T,).
        num_steps, num_rejected: solver step counts over all segments.
        kappa: κ at each save time.
        instrument_forces: compressive contact force of each instrument (N), (T, n_inst).
        switch_time: when κ switched (NaN: never); contact_lost: when each instrument
            last lost contact (NaN: never); n_events: contact events.
        names: constraint names, then instrument names (the columns of ``reactions``).
    """

    ts: Float[Array, " T"]
    u: Float[Array, "T n d"]
    lam: Float[Array, "T n d"]
    reactions: Float[Array, "T c d"]
    force: Float[Array, " T"]
    kappa: Float[Array, " T"]
    num_steps: Array
    num_rejected: Array
    names: tuple[str, ...] = eqx.field(static=True)
    mesh_ref: Ref = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    instrument_forces: Array | None = None
    switch_time: Array | None = None
    contact_lost: Array | None = None
    n_events: Array | None = None
    instruments_ref: Ref | None = eqx.field(static=True, default=None)

    @property
    def mesh(self):
        return self.mesh_ref.obj

    def reaction(self, name: str) -> Float[Array, "T d"]:
        """Total reaction force of the named constraint on the body."""
        try:
            return self.reactions[..., self.names.index(name), :]
        except ValueError:
            raise KeyError(f"no constraint {name!r}; have {list(self.names)}") from None

    def positions(self) -> Float[Array, "T n d"]:
        """Deformed node positions."""
        return jnp.asarray(self.mesh.nodes) + self.u

    def plot(self, path=None, *, times=None, title=None):
        """Force curve and deformed-mesh snapshots (matplotlib); saved if ``path``."""
        from .plot import plot_result

        return plot_result(self, path, times=times, title=title)


def _stiffness(material: Material, scenario: Scenario):
    gl, gm = material.lame(scenario.body.plane)
    return scenario.asm.stiffness(gl, gm)


def _body_force(scenario: Scenario):
    g = scenario.body.gravity_vector(scenario.asm.dim)
    return jnp.asarray(scenario.asm.mass_lumped * np.tile(g, scenario.asm.n_dof // scenario.asm.dim))


def _lifting(scenario: Scenario, K, f, seg):
    """H_g = -K_ff^{-1} K_fc P for the segment's lifting groups P (ndof x n_groups),
    and g = K_ff^{-1} f_f. Nothing is factorised when neither is needed."""
    cset = seg.cset
    n = scenario.asm.n_dof
    gravity = bool(np.any(scenario.body.gravity_vector(scenario.asm.dim) != 0))
    if seg.n_groups == 0 and not gravity:
        return jnp.zeros((n, 0)), jnp.zeros(n)
    lay = scenario.layout
    free = jnp.asarray(cset.free)
    member = seg.groups >= 0
    P = jnp.zeros((n, seg.n_groups)).at[jnp.asarray(cset.cdofs[member]), jnp.asarray(seg.groups[member])].set(1.0)
    rhs = jnp.concatenate([scenario.asm.matvec(K, P), f[:, None]], axis=1)
    X = lay.solve_values(K, rhs, free)
    return -X[:, :-1], X[:, -1]


def _lifting_columns(scenario: Scenario, K, f, free, cactive):
    """Lifting with one column per superset dof (zero where inactive), for segments
    whose constraint set is only known at run time (contact)."""
    st = scenario.contact
    n = scenario.asm.n_dof
    lay = scenario.layout
    P = jnp.zeros((n, len(st.S))).at[jnp.asarray(st.S), jnp.arange(len(st.S))].set(cactive)
    rhs = jnp.concatenate([scenario.asm.matvec(K, P), f[:, None]], axis=1)
    X = lay.solve_values(K, rhs, free)
    return -X[:, :-1], X[:, -1]


def _term(material, scenario, seg, K, f, cache):
    kappa = seg.kappa
    r = material.rates(kappa)
    cs = seg.cset
    common = dict(
        asm=scenario.asm, K=K, free=jnp.asarray(cs.free), cdofs=cs.cdofs, cactive=jnp.ones(cs.n_c),
        owner=jnp.asarray(cs.owner), n_owner=len(scenario.constraints),
        targets=StaticTargets(scenario.constraints, cs), f=f, E=material.E, r=r, c3=material.c3,
        psi=scenario.psi, su=scenario.su,
    )
    key = seg.cset.key
    if scenario.mode == "quasi-static":
        if seg.lift_key not in cache:
            cache[seg.lift_key] = _lifting(scenario, K, f, seg)
        H, g = cache[seg.lift_key]
        rep = np.array([int(np.flatnonzero(seg.groups == k)[0]) for k in range(seg.n_groups)], dtype=np.int64)
        return QuasiStaticTerm(sv=scenario.sv, H=H, g=g, rep=rep, **common)
    consistent = scenario.mass == "consistent"
    if consistent:
        mass = jnp.asarray(scenario.asm.mass_consistent)
        if key not in cache:
            cache[key] = scenario.layout.factor(mass, jnp.asarray(seg.cset.free))
        mfac = cache[key]
    else:
        mass, mfac = jnp.asarray(scenario.asm.mass_lumped), None
    c_v = material.c3 + scenario.damping * jnp.sum(material.E)
    if "K_ell" not in cache:
        cache["K_ell"] = scenario.asm.ell(K)
        cache["bands"] = dynamic_bands(scenario.asm, scenario.layout, K, mass, consistent)
    K_band, M_band = cache["bands"]
    return DynamicTerm(
        sv=scenario.sv, mass=mass, consistent=consistent, layout=scenario.layout,
        mass_factor=mfac, c_v=c_v, K_ell=cache["K_ell"], K_band=K_band, M_band=M_band, **common,
    )


def _zeros(scenario: Scenario, material: Material):
    n, N = scenario.asm.n_dof, material.n_branches
    y = {"u": jnp.zeros(n), "q": jnp.zeros((N, n))}
    if scenario.mode == "dynamic":
        y["v"] = jnp.zeros(n)
    return y


def reverse_adjoint(scenario: Scenario) -> diffrax.RecursiveCheckpointAdjoint:
    """The reverse-mode adjoint ``simulate`` uses by default.

    Quasi-static solves take few steps per segment (12 for a push-hold-release), so
    a checkpoint per step (32 slots: the state only, no factorisation is carried)
    avoids the recomputation of diffrax's default schedule: one FE gradient at 1,035
    nodes costs ~4x the forward solve instead of ~8x. Dynamic solves take hundreds of
    steps per segment and carry a banded factor in the solver state, so they keep
    diffrax's default (memory-bounded) schedule.
    """
    if scenario.mode == "quasi-static":
        return diffrax.RecursiveCheckpointAdjoint(checkpoints=32)
    return diffrax.RecursiveCheckpointAdjoint()


def simulate(
    material: Material,
    scenario: Scenario,
    *,
    adjoint: diffrax.AbstractAdjoint | None = None,
    progress: bool = False,
    throw: bool = True,
) -> Result:
    """Simulate ``scenario`` with ``material``.

    Args:
        material: the parameters (differentiable; batch with ``jax.vmap``).
        scenario: everything else (mesh, constraints, protocol, mode, tolerances).
        adjoint: diffrax adjoint (default :func:`reverse_adjoint`: ``RecursiveCheckpointAdjoint``,
            the exact gradient of the discrete solve; ``diffrax.ForwardMode()`` for
            ``jax.jacfwd``).
        progress: show a tqdm progress bar per segment (not under vmap).
        throw: raise if a solve fails (e.g. max_steps reached); else NaN-free
            partial results with ``num_steps`` at the limit.

    Returns:
        :class:`Result`.
    """
    require_x64()
    if material.E.ndim != 1:
        raise ValueError(
            "simulate takes one parameter set; for a batch use jax.vmap or rheojax.sweep"
        )
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a rheojax.Scenario, got {type(scenario).__name__}")
    adjoint = reverse_adjoint(scenario) if adjoint is None else adjoint
    return _simulate(material, Ref(scenario), adjoint, bool(progress), bool(throw))


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _simulate(material: Material, scenario_ref: Ref, adjoint, progress: bool, throw: bool) -> Result:
    # The scenario is static (hashed by identity): its index arrays stay numpy and its
    # matrices become compile-time constants; only the material is traced.
    scenario: Scenario = scenario_ref.obj
    K = _stiffness(material, scenario)
    f = _body_force(scenario)
    cache: dict = {}
    y = _zeros(scenario, material)
    if scenario.instruments:
        return _result_events(material, scenario, K, f, y, adjoint, throw)
    outs, kappas, steps, rejected = [], [], [], []
    solver = LinearESDIRK()
    meter = diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter()
    for seg in scenario.segments:
        term = _term(material, scenario, seg, K, f, cache)
        if scenario.mode == "quasi-static":
            y = term.equilibrate(y)
        span = seg.t1 - seg.t0
        dt0 = span * 1e-3 if scenario.mode == "quasi-static" else min(1e-5, span * 1e-3)
        ctrl = diffrax.PIDController(rtol=scenario.rtol, atol=scenario.atol)
        if scenario.mode == "dynamic":
            ctrl = QuantisedStepSize(ctrl)
        if seg.kinks:
            ctrl = diffrax.ClipStepSizeController(ctrl, jump_ts=np.asarray(seg.kinks))
        save_ts = seg.ts if len(seg.ts) else np.array([seg.t1])
        saveat = diffrax.SaveAt(
            subs=[
                diffrax.SubSaveAt(ts=jnp.asarray(save_ts), fn=lambda t, yy, args, term=term: term.outputs(t, yy, args)),
                diffrax.SubSaveAt(t1=True),
            ]
        )
        sol = diffrax.diffeqsolve(
            term, solver, seg.t0, seg.t1, dt0, y, saveat=saveat, stepsize_controller=ctrl,
            max_steps=scenario.max_steps, adjoint=adjoint, throw=throw, progress_meter=meter,
        )
        out, y_end = sol.ys
        y = jax.tree_util.tree_map(lambda a: a[-1], y_end)
        if len(seg.ts):
            outs.append(out)
            kappas.append(np.full(len(seg.ts), seg.kappa))
        steps.append(sol.stats["num_steps"])
        rejected.append(sol.stats["num_rejected_steps"])
    cat = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *outs)
    n, d = scenario.mesh.n_nodes, scenario.mesh.dim
    names = tuple(c.name for c in scenario.constraints)
    reactions = cat["reactions"]
    if scenario.instrument is not None:
        con = scenario.constraint(scenario.instrument)
        push = jnp.asarray(con.push[:d]) if con.push is not None else jnp.zeros(d).at[-1].set(-1.0)
        force = reactions[:, names.index(scenario.instrument)] @ push
    else:
        force = jnp.zeros(len(scenario.ts))
    return Result(
        ts=jnp.asarray(scenario.ts),
        u=cat["u"].reshape(-1, n, d),
        lam=cat["lam"].reshape(-1, n, d),
        reactions=reactions,
        force=force,
        kappa=jnp.asarray(np.concatenate(kappas)),
        num_steps=jnp.sum(jnp.stack(steps)),
        num_rejected=jnp.sum(jnp.stack(rejected)),
        names=names,
        mesh_ref=scenario.mesh_ref,
        mode=scenario.mode,
    )


def _result_events(material, scenario, K, f, y0, adjoint, throw) -> Result:
    from .events import simulate_events

    fin = simulate_events(material, scenario, K, f, y0, adjoint, throw)
    acc = fin["acc"]
    n, d = scenario.mesh.n_nodes, scenario.mesh.dim
    names = tuple(c.name for c in scenario.constraints) + tuple(i.name for i in scenario.instruments)
    inames = [i.name for i in scenario.instruments]
    if scenario.instrument in inames:
        force = acc["inst_force"][:, inames.index(scenario.instrument)]
    elif scenario.instrument is not None:
        con = scenario.constraint(scenario.instrument)
        force = acc["reactions"][:, names.index(scenario.instrument)] @ jnp.asarray(con.push[:d])
    else:
        force = jnp.zeros(len(acc["ts"]))
    ts = acc["ts"]
    kappa = jnp.where(jnp.isnan(fin["t_switch"]) | (ts < fin["t_switch"]), 1.0, -1.0)
    return Result(
        ts=ts, u=acc["u"].reshape(-1, n, d), lam=acc["lam"].reshape(-1, n, d), reactions=acc["reactions"],
        force=force, kappa=kappa, num_steps=fin["steps"], num_rejected=fin["rejected"], names=names,
        mesh_ref=scenario.mesh_ref, mode=scenario.mode, instrument_forces=acc["inst_force"],
        switch_time=fin["t_switch"], contact_lost=fin["t_lost"], n_events=fin["n_events"],
        instruments_ref=Ref(scenario.instruments),
    )
