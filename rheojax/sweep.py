"""Parameter sweeps: ``jax.vmap`` over batches, chunked for batches larger than memory,
sharded across devices when there are several.

:func:`batch_map` is the one mechanism; :func:`sweep_simulate`, :func:`sweep_analytic`
and :func:`sweep_four_step` apply it to the FE simulation (one scenario, many
materials), the analytic force and the four-step estimator (many data sets).

* Without ``chunk_size`` the whole batch is one ``jit(vmap(fn))`` call.
* With ``chunk_size`` the batch is cut into chunks processed one after the other by the
  same compiled function (padded to full chunks), and the results are gathered on the
  host: device memory is bounded by one chunk.
* With more than one device (``jax.devices()``, or ``devices=``) each call's batch is
  laid out along a 1-D device mesh with ``jax.sharding.NamedSharding`` and XLA
  partitions the vmapped computation across them. On CPU, try it with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=2``.

A note on speed: vmap runs every member of a batch of adaptive solves until the slowest
finishes, and turns branches into selects; see the benchmarks for what it buys.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, ArrayLike, Float, PyTree

from .analytic import GeometryFactor, plate_force
from .material import Material
from .protocol import Trajectory
from .scenario import Scenario
from .simulate import simulate

__all__ = ["batch_map", "stack", "sweep_simulate", "sweep_analytic", "sweep_four_step"]


def stack(items: Sequence) -> object:
    """Stack a list of pytrees (e.g. Materials) along a new leading batch axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)


def _batch_size(xs) -> int:
    sizes = {int(np.shape(x)[0]) for x in jax.tree_util.tree_leaves(xs)}
    if len(sizes) != 1:
        raise ValueError(f"all leaves need the same leading batch size, got {sorted(sizes)}")
    return sizes.pop()


def _pad(xs, n: int):
    def p(x):
        x = jnp.asarray(x)
        if n == x.shape[0]:
            return x
        reps = jnp.broadcast_to(x[-1:], (n - x.shape[0],) + x.shape[1:])
        return jnp.concatenate([x, reps])

    return jax.tree_util.tree_map(p, xs)


def batch_map(
    fn: Callable,
    xs: PyTree,
    *,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    progress: bool = False,
) -> PyTree:
    """``vmap(fn)(xs)`` over the leading axis of the pytree ``xs``, optionally in
    chunks and sharded over devices (see the module docstring). Returns stacked results
    (numpy arrays on the host when chunked)."""
    B = _batch_size(xs)
    devices = list(jax.devices() if devices is None else devices)
    nd = len(devices)
    vf = jax.jit(jax.vmap(fn))
    mesh = Mesh(np.array(devices), ("batch",)) if nd > 1 else None

    def run(chunk, n):
        m = -(-n // nd) * nd  # a multiple of the device count
        chunk = _pad(chunk, m)
        if mesh is not None:
            chunk = jax.device_put(chunk, NamedSharding(mesh, PartitionSpec("batch")))
        out = vf(chunk)
        return jax.tree_util.tree_map(lambda y: y[:n], out)

    if chunk_size is None or chunk_size >= B:
        return run(xs, B)
    outs = []
    starts = range(0, B, chunk_size)
    if progress:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="sweep", unit="chunk")
    for s in starts:
        n = min(chunk_size, B - s)
        chunk = jax.tree_util.tree_map(lambda x, s=s, n=n: x[s : s + n], xs)
        chunk = _pad(chunk, chunk_size)  # one compiled shape for every chunk
        out = run(chunk, chunk_size)
        outs.append(jax.tree_util.tree_map(lambda y, n=n: np.asarray(y)[:n], out))
    return jax.tree_util.tree_map(lambda *ys: np.concatenate(ys), *outs)


def sweep_simulate(materials: Material, scenario: Scenario, *, outputs: Callable | None = None, **kw: Any) -> PyTree:
    """Simulate one scenario for a batch of materials (leading axis). ``outputs``
    selects what to keep from each :class:`Result` (default: the whole result)."""
    outputs = outputs or (lambda r: r)
    return batch_map(lambda m: outputs(simulate(m, scenario)), materials, **kw)


def sweep_analytic(
    materials: Material,
    geometry: GeometryFactor,
    trajectory: Trajectory,
    ts: Float[ArrayLike, " T"] | Sequence[float],
    t_release: float,
    t_switch: float | None = None,
    **kw: Any,
) -> Float[Array, "B T"]:
    """Analytic plate force (Eq. 5-6 generalised) for a batch of materials, (B, T)."""
    return batch_map(lambda m: plate_force(m, geometry, trajectory, ts, t_release, t_switch), materials, **kw)


def sweep_four_step(estimator: Callable, data: PyTree, **kw: Any) -> PyTree:
    """The four-step estimator over a batch of data sets (e.g. noise realisations).

    On CPU a Python loop over the jitted estimator is faster (0.43x for vmap at 64
    fits: every member iterates until the slowest has converged), and a vmap of the
    estimator's Levenberg-Marquardt while-loops over 128 or more data sets was seen to
    hang on XLA's CPU runtime (0 % CPU, jax 0.10.2, with and without async dispatch;
    the cause is not yet known). Use it on accelerators, or in chunks.
    """
    return batch_map(estimator, data, **kw)
