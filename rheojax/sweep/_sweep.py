"""Parameter sweeps: batches of simulations, analytic forces and four-step fits,
compiled once per shape, chunked to fit memory, sharded across devices.

* :func:`sweep_simulate` runs one scenario for a batch of materials. Its ``strategy``
  says how: :class:`Sequential` (the default on CPU) runs the members one after another
  in one compiled call, each with its own steps, every device its share at once;
  :class:`Lockstep` (the default on accelerators where it applies) advances the whole
  batch with one shared step sequence (:mod:`rheojax.sweep._lockstep`: no batched branch, the
  loop's overhead paid once); :class:`PerMember` is ``jax.vmap`` of
  :func:`rheojax.simulate` (each member its own steps; contact and finite strain). A member whose run fails is
  reported (:class:`SweepWarning`, ``with_status=True``), and never stalls the others.
* :func:`sweep_analytic` and :func:`sweep_four_step` map the analytic force and the
  four-step estimator over batches; :func:`batch_map` is the mechanism for any function.

The compiled batch function is cached by what it computes (the scenario object, the
``outputs`` function, the strategy): calling a sweep again with the same arguments
does not recompile. Pass the same ``outputs`` function object each time (a new lambda
per call is a new function, and compiles anew).

Batches are cut into chunks (one compiled shape for all of them, the last padded) when
``chunk_size`` says so, or when the batch would not fit in memory (``chunk_size=None``,
the default, sizes chunks from :mod:`rheojax._resources`' estimate). With several
devices (``jax.devices()``, or ``devices=``) each chunk is laid out along a 1-D device
mesh (``jax.sharding.NamedSharding``); try it on CPU with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``. ``progress=True`` shows a tqdm
bar over the chunks (default: when there are several chunks and stderr is a terminal).
"""

from __future__ import annotations

import concurrent.futures
import functools
import importlib.metadata
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, ArrayLike, Float, PyTree

from .._resources import available_memory
from ..estimate._analytic import GeometryFactor, plate_force
from ..sim._material import Heterogeneous, Material
from ..sim._protocol import Trajectory
from ..sim._scenario import Scenario
from ..sim._simulate import simulate
from ..sim._static import Ref
from ._executors import batch_digest, batch_size, run_chunks_on
from ._lockstep import batch_discretisation, lockstep_core, lockstep_supported

__all__ = [
    "batch_map",
    "stack",
    "sweep_simulate",
    "sweep_analytic",
    "sweep_four_step",
    "Lockstep",
    "PerMember",
    "Sequential",
    "SweepWarning",
    "deadlock_risk",
]


class SweepWarning(UserWarning):
    """Some members of a sweep failed (their outputs are NaN), or the sweep runs where
    batched kernels can deadlock (:func:`deadlock_risk`)."""


class Lockstep(eqx.Module):
    """Advance the batch with one shared step sequence (:mod:`rheojax.sweep._lockstep`).
    Each member is integrated at least as accurately as its own adaptive run; results
    equal a loop of :func:`rheojax.simulate` to the solver tolerance."""


class Sequential(eqx.Module):
    """Each member alone, one after another inside one compiled call (``jax.lax.map``
    of :func:`rheojax.simulate`): its own step sequence and contact events, no batched
    branch and no shared steps, so a member costs what a loop of the jitted run costs
    per member. Sharded over several devices (on CPU: one per core, docs/sweeps.md), each
    device runs its share of the members at the same time (``jax.shard_map``)."""


class PerMember(eqx.Module):
    """``jax.vmap`` of :func:`rheojax.simulate`: every member its own step sequence
    (and, with instruments, its own contact events). The batched loop runs until the
    slowest member is done, and its branches are computed for every member."""


def stack(items: Sequence) -> object:
    """Stack a list of pytrees (e.g. Materials) along a new leading batch axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)


def _pad(xs, n: int):
    def p(x):
        x = jnp.asarray(x)
        if n == x.shape[0]:
            return x
        reps = jnp.broadcast_to(x[-1:], (n - x.shape[0],) + x.shape[1:])
        return jnp.concatenate([x, reps])

    return jax.tree_util.tree_map(p, xs)


@eqx.filter_jit
def _vmapped(fn: Callable, xs: PyTree) -> PyTree:
    # the compiled function is cached on ``fn``'s static part (a plain function: by
    # identity; a Module: its static fields, its arrays traced): it compiles once
    return jax.vmap(fn)(xs)


@functools.cache
def _installed_jaxlib() -> str:
    # package metadata is read from disk: once per process, not at every sweep call
    return importlib.metadata.version("jaxlib")


def deadlock_risk(jaxlib_version: str | None = None, cores: int | None = None) -> str | None:
    """Why a batched run may deadlock here, or None. With jaxlib < 0.11 on CPU, a
    batched LAPACK kernel (the Cholesky, LU or QR of a vmapped batch) splits its batch
    over XLA's CPU thread pool and blocks its pool thread until the parts finish: as
    many such kernels at once as the pool has threads sleep forever. The pool has a
    thread per core of the process (also with one device per core: seen with two host
    devices on two cores), so a process limited to one core runs them inline.
    :class:`Sequential` runs no batched kernels. ``jaxlib_version`` and ``cores``
    default to the installed jaxlib and this process's CPU affinity."""
    if jaxlib_version is None:
        jaxlib_version = _installed_jaxlib()
    try:
        major, minor = (int(p) for p in jaxlib_version.split(".")[:2])
    except ValueError:  # pragma: no cover - an unusual version string
        return None
    if cores is None:
        if not hasattr(os, "sched_getaffinity") or jax.default_backend() != "cpu":
            return None
        cores = len(os.sched_getaffinity(0))
    if (major, minor) >= (0, 11) or cores <= 1:
        return None
    return (
        f"jaxlib {jaxlib_version} on CPU with {cores} cores: batched LAPACK kernels can deadlock XLA's "
        "thread pool (0 % CPU, forever). Use strategy=Sequential() (no batched kernels), limit JAX to one "
        "core before it starts (taskset -c 0, or os.sched_setaffinity(0, {0}) before importing jax), or "
        "use jaxlib >= 0.11"
    )


def _run_chunks(
    run: Callable[[PyTree], PyTree],
    xs: PyTree,
    *,
    chunk_size: int | None,
    devices: Sequence | None,
    progress: bool | None,
    batched: bool = True,
) -> PyTree:
    """``run`` (a batch -> batched outputs) over ``xs`` in chunks, sharded over devices.
    ``batched``: whether ``run`` vmaps (and so may hit :func:`deadlock_risk`)."""
    B = batch_size(xs)
    if B == 0:
        raise ValueError("the batch is empty")
    if batched:  # only a vmapped batch runs batched LAPACK kernels
        risk = deadlock_risk()
        if risk is not None:
            warnings.warn(risk, SweepWarning, stacklevel=3)
    devices = list(jax.devices() if devices is None else devices)
    nd = len(devices)
    mesh = Mesh(np.array(devices), ("batch",)) if nd > 1 else None

    def one(chunk, n):
        m = -(-n // nd) * nd  # a multiple of the device count
        chunk = _pad(chunk, m)
        if mesh is not None:
            chunk = jax.device_put(chunk, NamedSharding(mesh, PartitionSpec("batch")))
        return jax.tree_util.tree_map(lambda y: y[:n], run(chunk))

    if chunk_size is None or chunk_size >= B:
        return one(xs, B)
    chunk_size = max(int(chunk_size), 1)
    starts = range(0, B, chunk_size)
    if progress is None:
        progress = len(starts) > 1 and sys.stderr.isatty()
    if progress:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="sweep", unit="chunk")
    outs = []
    for s in starts:
        n = min(chunk_size, B - s)
        chunk = jax.tree_util.tree_map(lambda x, s=s, n=n: x[s : s + n], xs)
        out = one(_pad(chunk, chunk_size), chunk_size)  # one compiled shape for every chunk
        outs.append(jax.tree_util.tree_map(lambda y, n=n: np.asarray(y)[:n], out))
    return jax.tree_util.tree_map(lambda *ys: np.concatenate(ys), *outs)


@eqx.filter_jit
def _mapped(fn: Callable, xs: PyTree, mesh: Mesh | None) -> PyTree:
    # jax.lax.map: one member after another, each with its own loops; with a device
    # mesh, every device maps its share of the batch at the same time
    run = functools.partial(jax.lax.map, fn)
    if mesh is None:
        return run(xs)
    spec = PartitionSpec("batch")
    return jax.shard_map(run, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(xs)


def _mapped_per_device(fn: Callable, xs: PyTree, mesh: Mesh) -> PyTree:
    """``jax.lax.map(fn)`` of each device's shard of ``xs``, run on every device at once
    (a host thread each), the results gathered on the host. (One compilation per
    device. Not ``jax.shard_map``: inside it a traced value's shape carries the manual
    mesh and a constant's does not, and lineax's structure checks in optimistix's
    solvers then fail, "pytree does not match out_structure".)"""
    leaves, tree = jax.tree_util.tree_flatten(xs)

    def run(dev):
        part = [next(sh.data for sh in leaf.addressable_shards if sh.device == dev) for leaf in leaves]
        return jax.block_until_ready(_mapped(fn, jax.tree_util.tree_unflatten(tree, part), None))

    # one host thread per device: a CPU device runs its executable on the calling
    # thread, so devices dispatched one after the other would run one after the other
    devices = list(mesh.devices.ravel())
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(devices)) as pool:
        outs = list(pool.map(run, devices))
    return jax.tree_util.tree_map(lambda *ys: np.concatenate([np.asarray(y) for y in ys]), *outs)


def _device_mesh(devices: Sequence | None) -> Mesh | None:
    devs = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devs), ("batch",)) if len(devs) > 1 else None


def batch_map(
    fn: Callable,
    xs: PyTree,
    *,
    strategy: Sequential | PerMember | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    progress: bool | None = None,
    executor: Any | None = None,
    store: str | os.PathLike | None = None,
) -> PyTree:
    """``fn`` over the leading axis of the pytree ``xs``, optionally in chunks and
    sharded over devices (see the module docstring). Returns stacked results (numpy
    arrays on the host when chunked). Compiled once per ``fn`` and shape.

    ``executor``: run the chunks on a Dask ``distributed.Client`` or a
    :class:`concurrent.futures.Executor` (each chunk this function, locally, on a
    worker; :mod:`rheojax.sweep._executors`); ``store``: a folder that keeps every
    finished chunk, so that a rerun computes only what is missing.

    ``strategy``: :class:`PerMember` (the default) is ``jax.vmap(fn)``, right for
    arithmetic without data-dependent loops; :class:`Sequential` maps ``fn`` over the
    members one after another (``jax.lax.map``, each device its share), right for
    iterative solvers whose members converge at different iterations (a vmapped
    while loop runs every member until the slowest is done, both sides of every
    batched branch)."""
    if executor is not None or store is not None:
        task = (_batch_chunk, (fn, strategy), {})
        key = f"batch_map {_name(fn)} {type(strategy).__name__} {batch_digest(fn)}"
        out, _ = run_chunks_on(executor, task, xs, chunk_size=chunk_size, store=store, progress=progress, key=key)
        return out
    if strategy is None or isinstance(strategy, PerMember):
        return _run_chunks(
            functools.partial(_vmapped, fn), xs, chunk_size=chunk_size, devices=devices, progress=progress
        )
    if isinstance(strategy, Sequential):
        mesh = _device_mesh(devices)
        if mesh is None:
            run = lambda c: _mapped(fn, c, None)  # noqa: E731
        else:
            run = lambda c: _mapped_per_device(fn, c, mesh)  # noqa: E731
        return _run_chunks(run, xs, chunk_size=chunk_size, devices=devices, progress=progress, batched=False)
    raise TypeError(f"strategy must be Sequential() or PerMember(), got {strategy!r}")


def _batch_chunk(xs: PyTree, fn: Callable, strategy: Sequential | PerMember | None) -> PyTree:
    """A worker's share of :func:`batch_map`: the chunk, on this process's devices."""
    return batch_map(fn, xs, strategy=strategy, progress=False)


def _name(fn: Any) -> str:
    return getattr(fn, "__qualname__", type(fn).__qualname__)


def _whole(result):
    return result


class _PerMemberRun(eqx.Module):
    scenario: Ref = eqx.field(static=True)
    outputs: Callable = eqx.field(static=True)

    def __call__(self, m: Material | Heterogeneous):
        res = simulate(m, self.scenario.obj, throw=False)
        return self.outputs(res), jnp.all(jnp.isfinite(res.u))


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _lockstep_run(materials: Material, scenario: Ref, outputs: Callable, averaged: bool):
    batch = lockstep_core(materials, scenario, averaged)
    return eqx.filter_vmap(outputs)(batch.result), batch.ok


def _formulations(materials: Material | Heterogeneous, scenario: Scenario) -> np.ndarray | None:
    """Which members run on the averaged nodal volume, where a concrete batch's ν fall
    on both sides of ``volumetric="auto"``'s switch (else None: one formulation)."""
    sides = _sides(materials, scenario)
    return sides if sides is not None and 0 < sides.sum() < len(sides) else None


def _sides(materials: Material | Heterogeneous, scenario: Scenario) -> np.ndarray | None:
    """Whether each member runs on the averaged nodal volume (None: ν traced)."""
    m = materials.materials if isinstance(materials, Heterogeneous) else materials
    try:
        nus = np.asarray(m.poisson, float)
    except Exception:  # noqa: BLE001 - traced
        return None
    nus = nus.reshape(nus.shape[0], -1).max(axis=1)
    disc = scenario.discretisation
    return np.array([disc.resolve(float(v)).averaged for v in nus])


def _batch_averaged(materials: Material | Heterogeneous, scenario: Scenario) -> bool:
    """The formulation of a batch on one side of the switch (a traced ν: the element
    one, as :func:`rheojax.simulate` takes)."""
    sides = _sides(materials, scenario)
    return bool(sides[0]) if sides is not None else scenario.discretisation.resolve(jnp.zeros(())).averaged


def _take(xs: PyTree, idx: np.ndarray) -> PyTree:
    return jax.tree_util.tree_map(lambda x: x[np.asarray(idx)], xs)


@functools.lru_cache(maxsize=16)
def _pinned(scenario: Ref, averaged: bool) -> Ref:
    """The scenario with the volumetric formulation of the batch written in (a member's
    ν is traced inside the batch, where ``volumetric="auto"`` could not read it); one
    object per scenario and formulation, so that a sweep compiles once."""
    sc: Scenario = scenario.obj
    pinned = sc.pin_volumetric(1.0 if averaged else -1.0)  # any ν on the batch's side of the switch
    return scenario if pinned is sc else Ref(pinned)


def _default_strategy(scenario: Scenario) -> Lockstep | Sequential | PerMember:
    """On CPU, :class:`Sequential`: a member costs there what it costs alone (its
    arithmetic, not the dispatch, dominates a step), so batching buys nothing and the
    shared steps of :class:`Lockstep` (as many as its slowest member needs) cost
    more. Elsewhere (accelerators, where the members
    of a batch run in parallel), :class:`Lockstep` where it applies, else
    :class:`PerMember`."""
    if jax.default_backend() == "cpu":
        return Sequential()
    return Lockstep() if lockstep_supported(scenario) is None else PerMember()


def _auto_chunk(scenario: Scenario, B: int) -> int | None:
    """A chunk size that fits in half the available memory (None: the batch fits)."""
    avail = available_memory()
    if avail is None:
        return None
    per = max(scenario.memory_estimate()["total"], 1)
    fit = max(int(0.5 * avail // per), 1)
    return None if fit >= B else fit


def sweep_simulate(
    materials: Material | Heterogeneous,
    scenario: Scenario,
    *,
    outputs: Callable | None = None,
    strategy: Lockstep | Sequential | PerMember | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    progress: bool | None = None,
    with_status: bool = False,
    executor: Any | None = None,
    store: str | os.PathLike | None = None,
) -> PyTree:
    """Simulate one scenario for a batch of materials (leading axis).

    Args:
        materials: a batch (:func:`stack` of Materials, or of Heterogeneous bodies
            with the same groups).
        scenario: the scenario every member runs.
        outputs: what to keep from each member's :class:`rheojax.Result` (default: the
            whole result). Pass the same function object on every call (see the module
            docstring).
        strategy: :class:`Sequential` (the default on CPU), :class:`Lockstep` (the
            default elsewhere where it applies: no instruments, small strain) or
            :class:`PerMember`. A batch whose Poisson's ratios fall on both sides of
            ``volumetric="auto"``'s switch runs as two sweeps, one per formulation:
            each member on the one :func:`rheojax.simulate` chooses for it.
        chunk_size: members per compiled call (default: what fits in memory).
        devices: devices to shard each chunk over (default: all).
        progress: a progress bar over the chunks.
        with_status: also return which members succeeded, ``(outputs, ok)``.
        executor: run the chunks on a Dask ``distributed.Client`` (e.g.
            :func:`rheojax.sweep.local_cluster`) or any
            :class:`concurrent.futures.Executor`: each chunk is this sweep, run
            locally on a worker, and the results come back in order
            (:mod:`rheojax.sweep._executors`). ``chunk_size`` then defaults to four
            chunks per worker; ``devices`` are each worker's own.
        store: a folder that keeps every finished chunk (npz, with a manifest): a
            rerun with the same arguments computes only the missing chunks.

    Failed members (a run that stops being finite or uses up ``max_steps``) have NaN
    outputs and are named in a :class:`SweepWarning`.
    """
    is_batch = (isinstance(materials, Material) and materials.E.ndim == 2) or (
        isinstance(materials, Heterogeneous) and materials.materials.E.ndim == 3
    )
    if not is_batch:
        raise ValueError("sweep_simulate takes a batch of materials: rheojax.sweep.stack([...])")
    outputs = _whole if outputs is None else outputs
    if executor is not None or store is not None:
        task = (_simulate_chunk, (scenario, outputs, strategy), {})
        key = f"simulate {_name(outputs)} {type(strategy).__name__} {batch_digest(scenario)}"
        (out, ok), _ = run_chunks_on(
            executor, task, materials, chunk_size=chunk_size, store=store, progress=progress, key=key
        )
        _warn_failed(np.asarray(ok))
        return (out, ok) if with_status else out
    sides = _formulations(materials, scenario)
    if sides is not None:  # ν on both sides of "auto"'s switch: one sweep per formulation
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SweepWarning)
            parts = [
                sweep_simulate(
                    _take(materials, np.flatnonzero(sides == a)),
                    scenario,
                    outputs=outputs,
                    strategy=strategy,
                    chunk_size=chunk_size,
                    devices=devices,
                    progress=progress,
                    with_status=True,
                )
                for a in (False, True)
            ]
        order = np.argsort(np.r_[np.flatnonzero(~sides), np.flatnonzero(sides)], kind="stable")
        out, ok = jax.tree_util.tree_map(lambda *ys: np.concatenate([np.asarray(y) for y in ys])[order], *parts)
        _warn_failed(ok)
        return (out, ok) if with_status else out
    if strategy is None:
        strategy = _default_strategy(scenario)
    if isinstance(strategy, Lockstep):
        why = lockstep_supported(scenario)
        if why is not None:
            raise ValueError(f"strategy Lockstep() cannot run this scenario: {why}; use PerMember()")
        if not isinstance(materials, Material):
            raise ValueError("strategy Lockstep() runs one material per member (small strain); use Sequential()")
        ref = Ref(scenario)  # hashed by the scenario's identity: the same scenario compiles once
        averaged = batch_discretisation(materials, scenario)
        run = lambda xs: _lockstep_run(xs, ref, outputs, averaged)  # noqa: E731
    elif isinstance(strategy, PerMember):
        ref = _pinned(Ref(scenario), _batch_averaged(materials, scenario))
        run = functools.partial(_vmapped, _PerMemberRun(ref, outputs))
    elif isinstance(strategy, Sequential):
        mesh = _device_mesh(devices)
        ref = _pinned(Ref(scenario), _batch_averaged(materials, scenario))
        run = lambda xs: _mapped(_PerMemberRun(ref, outputs), xs, mesh)  # noqa: E731
    else:
        raise TypeError(f"strategy must be Lockstep(), Sequential() or PerMember(), got {strategy!r}")
    B = batch_size(materials)
    if chunk_size is None:
        chunk_size = _auto_chunk(scenario, B)
    vmapped = not isinstance(strategy, Sequential)
    out, ok = _run_chunks(run, materials, chunk_size=chunk_size, devices=devices, progress=progress, batched=vmapped)
    ok = np.asarray(ok)
    _warn_failed(ok)
    return (out, ok) if with_status else out


def _warn_failed(ok: np.ndarray) -> None:
    if not ok.all():
        bad = np.flatnonzero(~ok)
        shown = ", ".join(str(int(i)) for i in bad[:20]) + (" ..." if len(bad) > 20 else "")
        warnings.warn(
            f"{len(bad)} of {len(ok)} members failed (non-finite state or max_steps reached): {shown}; "
            "their outputs are NaN or incomplete",
            SweepWarning,
            stacklevel=3,
        )


def _simulate_chunk(
    materials: Material | Heterogeneous, scenario: Scenario, outputs: Callable, strategy: Any
) -> tuple[PyTree, np.ndarray]:
    """A worker's share of :func:`sweep_simulate`: the chunk, with which members
    succeeded (the caller reports the failures of the whole batch)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SweepWarning)
        return sweep_simulate(materials, scenario, outputs=outputs, strategy=strategy, progress=False, with_status=True)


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
    ts_key = tuple(float(t) for t in np.ravel(np.asarray(ts)))
    fn = _AnalyticForce(Ref(geometry), Ref(trajectory), ts_key, float(t_release), t_switch)
    return batch_map(fn, materials, **kw)


class _AnalyticForce(eqx.Module):
    # all static (the geometry and trajectory by identity): the same arguments compile once
    geometry: Ref = eqx.field(static=True)
    trajectory: Ref = eqx.field(static=True)
    ts: tuple[float, ...] = eqx.field(static=True)
    t_release: float = eqx.field(static=True)
    t_switch: float | None = eqx.field(static=True)

    def __call__(self, m: Material) -> Array:
        return plate_force(
            m, self.geometry.obj, self.trajectory.obj, np.asarray(self.ts), self.t_release, self.t_switch
        )


def sweep_four_step(
    estimator: Callable, data: PyTree, *, strategy: Sequential | PerMember | None = None, **kw: Any
) -> PyTree:
    """The four-step estimator (:func:`rheojax.estimate.four_step_estimator`) over a
    batch of data sets (e.g. noise realisations), chunked like every sweep (keywords of
    :func:`batch_map`).

    ``strategy`` defaults to :class:`Sequential` on CPU: each fit's Levenberg-Marquardt
    loops stop when that fit has converged, where under ``vmap`` (:class:`PerMember`,
    the default elsewhere) every loop of the batch runs until its slowest member is
    done (on the example record: 372 iterations against a mean of 112)."""
    if strategy is None:
        strategy = Sequential() if jax.default_backend() == "cpu" else PerMember()
    return batch_map(estimator, data, strategy=strategy, **kw)
