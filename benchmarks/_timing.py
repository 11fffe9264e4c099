"""Shared helpers of the benchmark scripts (imported as a sibling module)."""

from __future__ import annotations

import os
import time


def single_threaded() -> None:
    """Run XLA and the BLAS libraries single-threaded, on one core, for stable numbers
    (XLA_FLAGS, OPENBLAS_NUM_THREADS, OMP_NUM_THREADS and MKL_NUM_THREADS only where not set already).
    One core also keeps jaxlib 0.10's batched LAPACK kernels from deadlocking a larger
    thread pool (README, "Batched sweeps on CPU"). Call before importing jax."""
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")  # PARDISO (the sparse backend)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def compile_and_time(fn, arg, repeats: int) -> dict:
    """Jit ``fn``, compile it for ``arg``, run once (warm-up), then ``repeats`` timed runs.

    Returns ``out`` (the warm-up result), ``compiled`` (the compiled function),
    ``compile_s``, ``median_s`` (None without timed runs), ``all_s`` and ``xla_temp_MB``
    (XLA's planned temporary buffers; None if not reported).
    """
    import jax
    import numpy as np

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(arg).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(arg))
    times = []
    for _ in range(repeats):
        t1 = time.perf_counter()
        jax.block_until_ready(compiled(arg))
        times.append(time.perf_counter() - t1)
    mem = compiled.memory_analysis()
    temp = None if mem is None else round(mem.temp_size_in_bytes / 2**20, 2)
    return {
        "out": out,
        "compiled": compiled,
        "compile_s": round(compile_s, 3),
        "median_s": round(float(np.median(times)), 5) if times else None,
        "all_s": [round(t, 5) for t in times],
        "xla_temp_MB": temp,
    }


def timed_calls(f, repeats: int):
    """(the first call's result, its seconds, the median seconds of ``repeats`` more)."""
    import jax
    import numpy as np

    t0 = time.perf_counter()
    out = jax.block_until_ready(f())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return out, first, float(np.median(ts))
