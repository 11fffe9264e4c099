"""Batches: simulations, the analytic model and four-step fits over many parameter sets,
compiled once per scenario, chunked to fit memory, sharded over devices; failed members
are reported, not fatal.

Strategies (:class:`Sequential`, :class:`Lockstep`, :class:`PerMember`) say how a batch
of simulations advances in time; :func:`simulate_lockstep` is the shared-step one.
``executor=`` runs a sweep's chunks on a Dask cluster (:func:`local_cluster`, or a
``distributed.Client`` of a scheduler) or a process pool; ``store=`` keeps every
finished chunk, so that an interrupted sweep resumes where it stopped.
:func:`fit_many` runs a batch of FE-route fits the same way, one task per fit.
"""

from __future__ import annotations

from ._executors import local_cluster
from ._fits import fit_many
from ._lockstep import BatchResult, lockstep_supported, simulate_lockstep
from ._store import StoreError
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
    "local_cluster",
    "StoreError",
    "fit_many",
]
