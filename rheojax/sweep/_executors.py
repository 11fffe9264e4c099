"""Sweeps beyond one process: a batch cut into chunks, each chunk run by the local
sweep on a worker of an executor -- a Dask ``distributed.Client`` (a LocalCluster on a
laptop, a scheduler on a cluster) or any :class:`concurrent.futures.Executor` -- and the
results put back in order; with a store, every finished chunk written to disk so that a
rerun computes only what is missing.

A worker compiles once: the sweep's static part (the function, the scenario, the
``outputs`` function, the strategy) travels as one cloudpickled payload with a digest,
and a worker keeps the objects it unpickled for a digest (:func:`_unpickled`), so the
chunks it runs share one compiled function (the local sweeps cache it by the identity
of those objects). With Dask the payload is sent to each worker once. A worker also
takes the caller's 64-bit setting and persistent compilation cache directory
(:class:`WorkerConfig`): workers on a shared file system then share compiled programs.

Chunks have one shape (the last one padded with copies of its last member, trimmed
again here), so a worker compiles one program for all of them. A chunk whose worker
dies is run again elsewhere (Dask's retries), and its members appear once in the
result: results are placed by chunk index.
"""

from __future__ import annotations

import concurrent.futures
import functools
import hashlib
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from jaxtyping import PyTree

from ._store import ChunkStore

__all__ = [
    "WorkerConfig",
    "Payload",
    "run_chunks_on",
    "as_finished",
    "batch_size",
    "local_cluster",
    "is_dask_client",
    "batch_digest",
]


@dataclass(frozen=True)
class WorkerConfig:
    """The caller's JAX settings a worker takes before it runs a chunk.

    Attributes:
        x64: ``jax_enable_x64`` (rheojax needs it).
        cache_dir: the persistent compilation cache directory, or None.
    """

    x64: bool
    cache_dir: str | None

    @classmethod
    def of_caller(cls) -> WorkerConfig:
        cache = jax.config.jax_compilation_cache_dir  # pyright: ignore[reportAttributeAccessIssue]
        return cls(bool(jax.config.jax_enable_x64), cache or None)  # pyright: ignore[reportAttributeAccessIssue]

    def apply(self) -> None:
        """Set these on the worker's JAX (a worker is a process that this sweep drives,
        not a program that imported rheojax: its settings follow the caller's)."""
        if bool(jax.config.jax_enable_x64) != self.x64:  # pyright: ignore[reportAttributeAccessIssue]
            jax.config.update("jax_enable_x64", self.x64)
        if self.cache_dir and jax.config.jax_compilation_cache_dir != self.cache_dir:  # pyright: ignore[reportAttributeAccessIssue]
            jax.config.update("jax_compilation_cache_dir", self.cache_dir)


@dataclass(frozen=True)
class Payload:
    """The static part of a sweep, cloudpickled: ``fn(chunk, *args, **kwargs)`` runs a
    chunk; ``digest`` names it (sha256 of the bytes)."""

    data: bytes
    digest: str
    config: WorkerConfig

    @classmethod
    def of(cls, fn: Callable, args: tuple, kwargs: dict) -> Payload:
        try:
            import cloudpickle
        except ImportError:
            raise ImportError(
                "a sweep on an executor needs cloudpickle (it sends the scenario to the workers): "
                'pip install cloudpickle, or pip install -e ".[distributed]"'
            ) from None
        data = cloudpickle.dumps((fn, args, kwargs))
        return cls(data, hashlib.sha256(data).hexdigest(), WorkerConfig.of_caller())


@functools.lru_cache(maxsize=4)
def _unpickled(digest: str, data: bytes) -> tuple[Callable, tuple, dict]:
    # one unpickled copy per payload and worker process: the chunks a worker runs share
    # the same objects, hence the same compiled function
    import pickle

    return pickle.loads(data)


def run_chunk(payload: Payload, chunk: PyTree) -> PyTree:
    """Run one chunk on this process (a worker's task): the payload's function on
    ``chunk``, the outputs as NumPy arrays."""
    payload.config.apply()
    fn, args, kwargs = _unpickled(payload.digest, payload.data)
    out = fn(chunk, *args, **kwargs)
    return jax.tree_util.tree_map(np.asarray, out)


def is_dask_client(executor: Any) -> bool:
    """Whether ``executor`` is a Dask ``distributed.Client`` (by duck type: Dask is
    optional)."""
    return type(executor).__module__.startswith("distributed") and hasattr(executor, "scatter")


def _n_workers(executor: Any) -> int:
    if is_dask_client(executor):
        return max(len(executor.scheduler_info().get("workers", {})), 1)
    n = getattr(executor, "_max_workers", None)  # concurrent.futures' pools
    return int(n) if isinstance(n, int) and n > 0 else max(os.cpu_count() or 1, 1)


def batch_digest(xs: PyTree) -> str:
    """sha256 of a batch's leaves (shapes, dtypes and bytes): which members a store holds."""
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(xs):
        if isinstance(leaf, (np.ndarray, jax.Array, np.generic, int, float, complex, bool)):
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"{a.shape}{a.dtype}".encode())
            h.update(a.tobytes())
        else:  # a function or an object: by its kind (its bytes are not stable across runs)
            h.update(type(leaf).__qualname__.encode())
    return h.hexdigest()


def batch_size(xs: PyTree) -> int:
    """The common leading (batch) size of the pytree's leaves."""
    sizes = {int(np.shape(x)[0]) for x in jax.tree_util.tree_leaves(xs)}
    if len(sizes) != 1:
        raise ValueError(f"all leaves need the same leading batch size, got {sorted(sizes)}")
    return sizes.pop()


def _chunk(xs: PyTree, start: int, size: int, n_members: int) -> PyTree:
    """Members [start, start + size) of ``xs``, padded with copies of the last member."""
    stop = min(start + size, n_members)

    def cut(x):
        x = np.asarray(x)[start:stop]
        if len(x) < size:
            x = np.concatenate([x, np.repeat(x[-1:], size - len(x), axis=0)])
        return x

    return jax.tree_util.tree_map(cut, xs)


def run_chunks_on(
    executor: Any | None,
    task: tuple[Callable, tuple, dict],
    xs: PyTree,
    *,
    chunk_size: int | None,
    store: str | os.PathLike | None = None,
    progress: bool | None = None,
    retries: int = 2,
    key: str = "",
) -> tuple[PyTree, dict]:
    """Run ``task`` = (fn, args, kwargs), ``fn(chunk, *args, **kwargs)``, over the batch
    ``xs`` in chunks on ``executor`` (None: in this process, one chunk after another),
    write each finished chunk to ``store`` and read those a previous run finished from
    it. Returns (the outputs, in member order; a dict of counts: chunks, computed,
    reused).

    ``chunk_size`` defaults to four chunks per worker. ``key`` names what is computed
    (with the batch's digest it must match the store's). ``retries``: Dask's retries of
    a chunk whose task failed (a worker lost counts against Dask's own
    ``allowed-failures``)."""
    B = batch_size(xs)
    if B == 0:
        raise ValueError("the batch is empty")
    workers = 1 if executor is None else _n_workers(executor)
    if chunk_size is None:
        chunk_size = -(-B // (4 * workers))
    chunk_size = max(1, min(int(chunk_size), B))
    starts = list(range(0, B, chunk_size))
    st = None
    if store is not None:
        st = ChunkStore.open(
            store, key=hashlib.sha256((key + batch_digest(xs)).encode()).hexdigest(), n_members=B, chunk_size=chunk_size
        )
    done = {} if st is None else {k: st.load(k) for k in st.done()}
    todo = [k for k in range(len(starts)) if k not in done]
    finished = as_finished(executor, task, todo, lambda k: _chunk(xs, starts[k], chunk_size, B), retries)
    if progress is None:
        progress = len(starts) > 1 and sys.stderr.isatty()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(starts), initial=len(done), desc="sweep", unit="chunk")
    computed, failed = [], []
    try:
        for k, result in finished:
            try:
                out = result()
            except Exception as e:  # a chunk that failed for good (after Dask's retries)
                failed.append((k, e))
                continue  # the others still finish, and are kept
            done[k] = out
            computed.append(k)
            if st is not None:
                st.save(k, out)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if st is not None:
            st.record_run(computed)
    if failed:
        k, e = min(failed, key=lambda f: f[0])
        kept = f"; the store keeps the {len(done)} finished" if st is not None else ""
        msg = f"{len(failed)} of {len(starts)} chunks failed{kept} (chunk {k}: {e})"
        try:
            err = type(e)(msg)
        except Exception:  # an exception type with other arguments
            err = RuntimeError(msg)
        raise err from e
    outs = [done[k] for k in range(len(starts))]
    n_last = B - starts[-1]
    outs[-1] = jax.tree_util.tree_map(lambda y: np.asarray(y)[:n_last], outs[-1])
    result = jax.tree_util.tree_map(lambda *ys: np.concatenate([np.asarray(y) for y in ys]), *outs)
    return result, {"chunks": len(starts), "computed": len(computed), "reused": len(starts) - len(computed)}


def as_finished(
    executor: Any | None,
    task: tuple[Callable, tuple, dict],
    keys: Sequence[int],
    chunk_of: Callable[[int], PyTree],
    retries: int = 2,
) -> Iterator[tuple[int, Callable[[], PyTree]]]:
    """Run ``task`` = (fn, args, kwargs) on the chunk ``chunk_of(k)`` of every key, and
    yield (k, a function that returns its outputs or raises its error) as the chunks
    finish: here, one after another (no executor), or on the executor (a Dask client
    gets the task once per worker, with ``retries``)."""
    if executor is None:
        fn, args, kwargs = task
        for k in keys:
            try:
                out = jax.tree_util.tree_map(np.asarray, fn(chunk_of(k), *args, **kwargs))
            except Exception as e:
                yield k, functools.partial(_reraise, e)
                continue
            yield k, (lambda out=out: out)
        return
    payload = Payload.of(*task)
    if is_dask_client(executor):  # the payload goes to every worker once, not with each chunk
        from distributed import as_completed

        shared = executor.scatter(payload, broadcast=True, hash=False)  # a key of its own: no race with a release
        futures = {executor.submit(run_chunk, shared, chunk_of(k), retries=retries, pure=False): k for k in keys}
        for fut in as_completed(list(futures)):
            yield futures[fut], fut.result
        return
    futures = {executor.submit(run_chunk, payload, chunk_of(k)): k for k in keys}
    for fut in concurrent.futures.as_completed(list(futures)):
        yield futures[fut], fut.result


def _reraise(e: BaseException):
    raise e


def local_cluster(n_workers: int | None = None, **kw: Any):
    """A Dask LocalCluster for sweeps on this machine: ``n_workers`` processes (default:
    one per core), one thread each, each pinned to its own core (so its XLA thread pool
    has one thread: workers × threads ≤ cores; a worker restarted after a crash is not
    pinned again). Returns the ``distributed.Client`` (close it, or use it as a context
    manager). Keywords go to ``distributed.LocalCluster``."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ImportError(
            'local_cluster needs Dask: pip install "dask[distributed]", or pip install -e ".[distributed]"'
        ) from None
    if n_workers is None:
        n_workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Dask's notes on ports and dashboards
        cluster = LocalCluster(
            n_workers=int(n_workers),
            threads_per_worker=1,
            processes=True,
            env={**env, **kw.pop("env", {})},  # pyright: ignore[reportArgumentType]
            dashboard_address=kw.pop("dashboard_address", None),
            **kw,
        )
    client = Client(cluster)
    # one core each, before a worker's JAX starts its CPU thread pool (whose size
    # follows the affinity): workers x threads <= cores
    if hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        for i, addr in enumerate(sorted(client.scheduler_info()["workers"])):
            client.run(_pin, cores[i % len(cores)], workers=[addr])
    return client


def _pin(core: int) -> int:
    os.sched_setaffinity(0, {core})
    return core
