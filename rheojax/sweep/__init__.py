"""Batches: simulations, the analytic model and four-step fits over many parameter sets,
compiled once per scenario, chunked to fit memory, sharded over devices; failed members
are reported, not fatal.

Strategies (:class:`Sequential`, :class:`Lockstep`, :class:`PerMember`) say how a batch
of simulations advances in time; :func:`simulate_lockstep` is the shared-step one.
"""

from __future__ import annotations

from ._lockstep import BatchResult, lockstep_supported, simulate_lockstep
from ._sweep import (
    Lockstep,
    PerMember,
    Sequential,
    SweepWarning,
    batch_map,
    deadlock_risk,
    stack,
    sweep_analytic,
    sweep_four_step,
    sweep_simulate,
)

__all__ = [
    "sweep_simulate",
    "sweep_analytic",
    "sweep_four_step",
    "batch_map",
    "stack",
    "Sequential",
    "Lockstep",
    "PerMember",
    "SweepWarning",
    "deadlock_risk",
    "simulate_lockstep",
    "BatchResult",
    "lockstep_supported",
]
