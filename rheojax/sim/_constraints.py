r"""Boundary constraints imposed with Lagrange multipliers and the CSM.

A :class:`Constraint` ties some displacement components of a node set to a target:
zero (fixed) or a prescribed piecewise-linear trajectory d(t) (a plate), over an active
time window ``[start, end)`` (``end`` = release). Every constraint is linear,
``u[dof] = d(t)``, and the constraint stabilisation method replaces it by critically
damped error dynamics (Wang & Hirai, Eq. 3)

.. math:: (u - d)'' + 2ψ (u - d)' + ψ^2 (u - d) = 0

(dynamic mode), or its first-order analogue (u - d)' + ψ (u - d) = 0 in the
quasi-static mode. The multipliers λ -- one per constrained dof -- are the reaction
forces the constraint applies to the body.

A :class:`ConstraintSet` is the numpy description of which dofs are constrained during
one time segment and where their targets come from.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._protocol import Trajectory

__all__ = [
    "Constraint",
    "ConstraintSet",
    "StaticTargets",
    "fixed",
    "prescribed",
    "constraint_set",
    "target_vector",
    "targets",
]


class Constraint(eqx.Module):
    """Components ``components`` of nodes ``nodes`` follow a target during [start, end).

    Attributes:
        name: label (reactions are reported under it).
        nodes: node indices.
        components: constrained directions (0 = x, 1 = y, 2 = z); ``()`` for a fixed
            constraint means every direction of the mesh (resolved by the scenario).
        trajectory: displacement of each constrained component, values of shape
            (K, len(components)); ``None`` means fixed at zero.
        start, end: active window (seconds); ``end`` is the release time.
        push: unit vector along which the instrument force is reported (compression
            positive: force = Σ λ · push), or None.
    """

    name: str = eqx.field(static=True)
    nodes: np.ndarray
    components: tuple[int, ...] = eqx.field(static=True)
    trajectory: Trajectory | None
    start: float = eqx.field(static=True, default=-np.inf)
    end: float = eqx.field(static=True, default=np.inf)
    push: np.ndarray | None = None

    def __check_init__(self):
        if len(np.asarray(self.nodes)) == 0:
            raise ValueError(f"constraint {self.name!r} has no nodes")
        if len(set(self.components)) != len(self.components) or (not self.components and self.trajectory is not None):
            raise ValueError(f"constraint {self.name!r}: components must be distinct, got {self.components}")
        if self.trajectory is not None:
            m = self.trajectory.values.reshape(len(self.trajectory.times), -1).shape[1]
            if m != len(self.components):
                raise ValueError(
                    f"constraint {self.name!r}: trajectory has {m} columns for {len(self.components)} components"
                )
        if not self.end > self.start:
            raise ValueError(f"constraint {self.name!r}: end ({self.end}) must be after start ({self.start})")

    def for_dim(self, dim: int) -> Constraint:
        """This constraint on a ``dim``-dimensional mesh: ``()`` becomes every direction;
        a component the mesh does not have is an error."""
        if not self.components:
            return Constraint(
                self.name, self.nodes, tuple(range(dim)), self.trajectory, self.start, self.end, self.push
            )
        if max(self.components) >= dim:
            raise ValueError(f"constraint {self.name!r}: component {max(self.components)} on a {dim}D mesh")
        return self

    @property
    def moving(self) -> bool:
        return self.trajectory is not None and bool(np.any(self.trajectory.values != 0))

    def kinks(self) -> np.ndarray:
        return np.zeros(0) if self.trajectory is None else self.trajectory.kinks


def fixed(
    name: str,
    nodes: Int[ArrayLike, " n"] | Sequence[int | np.integer],
    components: Sequence[int] = (),
    *,
    start: float = -np.inf,
    end: float = np.inf,
) -> Constraint:
    """Nodes held at zero displacement in ``components`` (default: every direction)."""
    return Constraint(
        name, np.asarray(nodes, dtype=np.int64), tuple(int(c) for c in components), None, float(start), float(end)
    )


def prescribed(
    name: str,
    nodes: Int[ArrayLike, " n"] | Sequence[int | np.integer],
    trajectory: Trajectory,
    *,
    axis: int = 1,
    hold_axes: Sequence[int] = (),
    start: float = -np.inf,
    end: float = np.inf,
) -> Constraint:
    """Nodes whose component ``axis`` follows the scalar ``trajectory`` (a plate);
    components in ``hold_axes`` are held at zero while the constraint is active
    (``hold_axes=(0,)`` is a sticking plate, ``()`` a frictionless one)."""
    vals = np.asarray(trajectory.values, dtype=float).reshape(len(trajectory.times))
    comps = (int(axis), *[int(a) for a in hold_axes])
    cols = np.c_[vals, np.zeros((len(vals), len(comps) - 1))]
    traj = Trajectory(trajectory.times, cols)
    push = np.zeros(3)  # sliced to the mesh dimension where used
    first = vals[np.flatnonzero(vals)[0]] if np.any(vals) else -1.0
    push[axis] = np.sign(first)
    return Constraint(name, np.asarray(nodes, dtype=np.int64), comps, traj, float(start), float(end), push)


class ConstraintSet(eqx.Module):
    """Constrained dofs during one segment.

    Attributes:
        active: indices (into the scenario's constraint list) of active constraints.
        cdofs: constrained dof indices, (n_c,).
        owner: which constraint each constrained dof belongs to, (n_c,).
        col: column of each constrained dof in the target vector τ(t) = [0, traj_1(t), ...].
        free: 1.0 on free dofs, 0.0 on constrained ones, (n_dof,).
    """

    active: tuple[int, ...] = eqx.field(static=True)
    cdofs: np.ndarray
    owner: np.ndarray
    col: np.ndarray
    free: np.ndarray

    @property
    def key(self) -> tuple[int, ...]:
        return self.active

    @property
    def n_c(self) -> int:
        return len(self.cdofs)


def constraint_set(constraints: Sequence[Constraint], active: Sequence[int], n_nodes: int, dim: int) -> ConstraintSet:
    """Collect the dofs of the active constraints. A dof claimed by two active
    constraints belongs to the first; that is only allowed when the later one holds it
    at zero (e.g. a corner node in 'bottom' and 'left')."""
    n_dof = n_nodes * dim
    owner = -np.ones(n_dof, dtype=np.int64)
    col = np.zeros(n_dof, dtype=np.int64)
    offset = 1
    for j in active:
        con = constraints[j]
        nodes = np.asarray(con.nodes)
        if nodes.min() < 0 or nodes.max() >= n_nodes:
            raise ValueError(f"constraint {con.name!r} refers to nodes outside the mesh")
        for k, comp in enumerate(con.components):
            if comp >= dim:
                raise ValueError(f"constraint {con.name!r} constrains component {comp} of a {dim}D mesh")
            dofs = nodes * dim + comp
            taken = owner[dofs] >= 0
            if np.any(taken):
                other = constraints[int(owner[dofs[taken][0]])]
                if con.moving or other.moving:
                    raise ValueError(
                        f"constraints {other.name!r} and {con.name!r} both prescribe node "
                        f"{int(dofs[taken][0] // dim)} component {comp}; node sets of moving "
                        "constraints must not overlap others"
                    )
            dofs = dofs[~taken]
            owner[dofs] = j
            col[dofs] = offset + k if con.trajectory is not None else 0
        if con.trajectory is not None:
            offset += len(con.components)
    cdofs = np.flatnonzero(owner >= 0)
    free = (owner < 0).astype(np.float64)
    return ConstraintSet(tuple(int(a) for a in active), cdofs, owner[cdofs], col[cdofs], free)


def target_vector(
    constraints: Sequence[Constraint],
    indices: Sequence[int],
    t: Float[ArrayLike, ""],
    ref: Float[ArrayLike, ""] | None = None,
) -> tuple[Float[Array, " m"], Float[Array, " m"]]:
    """τ(t) = [0, traj_j(t) for j in indices with a trajectory] and its time derivative:
    the vector that a constrained dof's target column (``ConstraintSet.col``,
    ``ContactSetup.s_col``) indexes (piece of each trajectory chosen at ``ref``)."""
    pos, vel = [jnp.zeros(1)], [jnp.zeros(1)]
    for j in indices:
        traj = constraints[j].trajectory
        if traj is not None:
            pos.append(jnp.ravel(traj.position(t, ref)))
            vel.append(jnp.ravel(traj.velocity(t, ref)))
    return jnp.concatenate(pos), jnp.concatenate(vel)


def targets(
    constraints: Sequence[Constraint],
    cset: ConstraintSet,
    t: Float[ArrayLike, ""],
    ref: Float[ArrayLike, ""] | None = None,
) -> tuple[Float[Array, " nc"], Float[Array, " nc"]]:
    """(d, d') at the constrained dofs of ``cset`` at time t (piece chosen at ``ref``)."""
    pos, vel = target_vector(constraints, cset.active, t, ref)
    col = jnp.asarray(cset.col)
    return pos[col], vel[col]


class StaticTargets(eqx.Module):
    """Targets of a fixed constraint set: d(t), d'(t) at its constrained dofs."""

    constraints: tuple[Constraint, ...]
    cset: ConstraintSet

    def __call__(self, t: Float[ArrayLike, ""], ref: Float[ArrayLike, ""] | None = None):
        return targets(self.constraints, self.cset, t, ref)
