"""The result of a simulation, and the one place that builds it (both drivers)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..fe._kinematics import kinematics_from_name
from ._dynamics import Outputs
from ._scenario import Scenario
from ._static import Ref

__all__ = ["Result", "NewtonCounts", "build_result"]


class NewtonCounts(eqx.Module):
    """The work of a run's nonlinear equilibrium solves (those of the integration and
    of the outputs at the save times), in all.

    Attributes:
        solves: equilibrium solves.
        iterations: Newton iterations of those solves.
        factorisations: factorisations of the tangent they made.
    """

    solves: Int[Array, ""]
    iterations: Int[Array, ""]
    factorisations: Int[Array, ""]

    def __add__(self, other: NewtonCounts) -> NewtonCounts:
        return NewtonCounts(
            self.solves + other.solves,
            self.iterations + other.iterations,
            self.factorisations + other.factorisations,
        )


class Result(eqx.Module):
    """Output of :func:`rheojax.simulate`.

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
            last lost contact (NaN: never); n_events: contact events;
            out_of_events: the contact segments (``max_events``) were used up before
            the end time (the outputs from there on are NaN).
        names: constraint names, then instrument names (the columns of ``reactions``).
        mode: the mode's name (``"quasi-static"`` or ``"dynamic"``).
        min_jacobian: smallest element J = det F at each save time (T,): how much
            an element was squashed (1: not at all).
        peak_strain: largest principal strain magnitude at each save time (T,):
            Hencky strain for finite kinematics, the linearised strain for small.
        kinematics: ``"small"`` or ``"finite"``.
        linear, linear_reason: the linear-solver backend that ran (``"banded"``,
            ``"sparse"`` or ``"iterative"``) and why it was chosen; :attr:`stats`
            gathers them with the step counts.
        krylov: with the iterative backend, (multigrid setups, solves, Krylov
            iterations) of the call, counted on the host where :func:`rheojax.simulate`
            ran outside jit/grad/vmap (None otherwise).
        newton: the work of the nonlinear equilibrium solves (:class:`NewtonCounts`;
            quasi-static finite strain without instruments, None otherwise).
        force_unit: the unit of ``force``, ``lam``, ``reactions`` and
            ``instrument_forces``: ``"N"``, or ``"N/m"`` for a 2D body without a
            thickness (forces per metre of depth).
    """

    ts: Float[Array, " T"]
    u: Float[Array, "T n d"]
    lam: Float[Array, "T n d"]
    reactions: Float[Array, "T c d"]
    force: Float[Array, " T"]
    kappa: Float[Array, " T"]
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    names: tuple[str, ...] = eqx.field(static=True)
    mesh_ref: Ref = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    instrument_forces: Float[Array, "T ni"] | None = None
    switch_time: Float[Array, ""] | None = None
    contact_lost: Float[Array, " ni"] | None = None
    n_events: Int[Array, ""] | None = None
    out_of_events: Bool[Array, ""] | None = None
    instruments_ref: Ref | None = eqx.field(static=True, default=None)
    min_jacobian: Float[Array, " T"] | None = None
    peak_strain: Float[Array, " T"] | None = None
    kinematics: str = eqx.field(static=True, default="small")
    linear: str = eqx.field(static=True, default="banded")
    linear_reason: str = eqx.field(static=True, default="")
    newton: NewtonCounts | None = None
    force_unit: str = eqx.field(static=True, default="N")
    krylov: tuple[int, int, int] | None = eqx.field(static=True, default=None)

    @property
    def stats(self) -> dict:
        """Solver statistics: steps, rejected steps, contact events, the
        linear-solver backend with the reason for it, and, where counted
        (:attr:`newton`), the equilibrium solves, their Newton iterations and
        factorisations, in all and per step (accepted or rejected), and, with the
        iterative backend (:attr:`krylov`), its multigrid setups, Krylov solves and
        iterations."""
        out = {
            "num_steps": int(self.num_steps),
            "num_rejected": int(self.num_rejected),
            "n_events": None if self.n_events is None else int(self.n_events),
            "linear": self.linear,
            "linear_reason": self.linear_reason,
        }
        if self.newton is not None:
            tried = max(int(self.num_steps) + int(self.num_rejected), 1)
            out["newton_solves"] = int(self.newton.solves)
            out["newton_iterations"] = int(self.newton.iterations)
            out["factorisations"] = int(self.newton.factorisations)
            out["factorisations_per_step"] = round(int(self.newton.factorisations) / tried, 3)
            out["newton_iterations_per_solve"] = round(int(self.newton.iterations) / max(int(self.newton.solves), 1), 3)
        if self.krylov is not None:
            setups, solves, iterations = self.krylov
            out["multigrid_setups"] = setups
            out["krylov_solves"] = solves
            out["krylov_iterations"] = iterations
            out["krylov_iterations_per_solve"] = round(iterations / max(solves, 1), 3)
        return out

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

    def table(self) -> dict[str, np.ndarray]:
        """The scalar time series as columns, one row per time: at a time saved twice
        (a release) the right limit, the value after the jump. Columns: ``t`` (s),
        ``force``, ``kappa``, each instrument's force (``force_<name>``), each
        constraint's and instrument's total reaction (``reaction_<name>_x``, ``_y``[,
        ``_z``]), ``min_jacobian`` and ``peak_strain`` where recorded. Forces are in
        :attr:`force_unit`."""
        ts = np.asarray(self.ts)
        keep = np.r_[np.diff(ts) != 0, True]
        cols: dict[str, np.ndarray] = {"t": ts, "force": np.asarray(self.force), "kappa": np.asarray(self.kappa)}
        if self.instrument_forces is not None and self.instruments_ref is not None:
            f = np.asarray(self.instrument_forces)
            for k, inst in enumerate(self.instruments_ref.obj):
                cols[f"force_{inst.name}"] = f[:, k]
        reac = np.asarray(self.reactions)
        for k, name in enumerate(self.names[: reac.shape[1]]):
            for j, ax in enumerate("xyz"[: reac.shape[2]]):
                cols[f"reaction_{name}_{ax}"] = reac[:, k, j]
        for name in ("min_jacobian", "peak_strain"):
            v = getattr(self, name)
            if v is not None:
                cols[name] = np.asarray(v)
        return {k: v[keep] for k, v in cols.items()}

    def to_dataframe(self):
        """:meth:`table` as a pandas DataFrame indexed by ``t`` (unique); the units in
        ``df.attrs["units"]``. Needs pandas (``pip install pandas``)."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(
                "Result.to_dataframe needs pandas, which rheojax does not install: pip install pandas "
                "(Result.table() gives the same columns as NumPy arrays)"
            ) from None
        cols = self.table()
        df = pd.DataFrame(cols).set_index("t")
        df.attrs["units"] = {
            k: ("s" if k == "t" else "" if k in ("kappa", "min_jacobian", "peak_strain") else self.force_unit)
            for k in cols
        }
        return df

    def plot(self, path=None, *, times=None, title=None):
        """Force curve and deformed-mesh snapshots (matplotlib); saved if ``path``."""
        from ..plot import plot_result

        return plot_result(self, path, times=times, title=title)


def build_result(
    scenario: Scenario,
    ts: Float[Array, " T"],
    out: Outputs,
    kappa: Float[ArrayLike, " T"],
    num_steps: Int[Array, ""],
    num_rejected: Int[Array, ""],
    *,
    switch_time: Float[Array, ""] | None = None,
    contact_lost: Float[Array, " ni"] | None = None,
    n_events: Int[Array, ""] | None = None,
    out_of_events: Bool[Array, ""] | None = None,
    newton: NewtonCounts | None = None,
) -> Result:
    """A :class:`Result` from the outputs saved at ``ts``. ``Result.force`` is the force
    on the scenario's ``force_on``: an instrument's contact force, or a constraint's
    reaction along its push direction (default -y / -z), compression positive."""
    mesh = scenario.mesh
    n, d = mesh.n_nodes, mesh.dim
    instruments = scenario.instruments
    inames = [i.name for i in instruments]
    names = tuple(c.name for c in scenario.constraints) + tuple(inames)
    name = scenario.force_on
    if name in inames:
        assert out.inst_force is not None  # the event loop records instrument forces
        force = out.inst_force[:, inames.index(name)]
    elif name is not None:
        con = scenario.constraint(name)
        push = jnp.asarray(con.push[:d]) if con.push is not None else jnp.zeros(d).at[-1].set(-1.0)
        force = out.reactions[:, names.index(name)] @ push
    else:
        force = jnp.zeros(len(ts))
    return Result(
        ts=jnp.asarray(ts),
        u=out.u.reshape(-1, n, d),
        lam=out.lam.reshape(-1, n, d),
        reactions=out.reactions,
        force=force,
        kappa=jnp.asarray(kappa),
        num_steps=num_steps,
        num_rejected=num_rejected,
        names=names,
        mesh_ref=scenario.discretisation.mesh_ref,
        mode=scenario.mode.name,
        instrument_forces=out.inst_force,
        switch_time=switch_time,
        contact_lost=contact_lost,
        n_events=n_events,
        out_of_events=out_of_events,
        instruments_ref=Ref(instruments) if instruments else None,
        min_jacobian=out.jmin,
        peak_strain=out.strain,
        kinematics=kinematics_from_name(scenario.body.kinematics).name,
        linear=scenario.discretisation.layout.name,
        linear_reason=scenario.discretisation.linear_reason,
        newton=newton,
        force_unit=scenario.body.force_unit(d),
    )
