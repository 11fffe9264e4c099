"""Watching a simulation while it runs: a live status line, the outputs saved so far,
and a stop request that ends the run at its next step.

A compiled simulation is one XLA computation: Python (and Ctrl-C) gets control back
only when it ends. A :class:`RunMonitor` passed as ``simulate(..., progress=monitor)``
puts two host callbacks into the solve: one per step (simulated time and step count
for the status line; it raises :class:`StopRequested` once :meth:`RunMonitor.request_stop`
was called, which aborts the computation within one step) and one per save time (the
outputs, kept so that a stopped run still has what it computed:
:meth:`RunMonitor.saved`).

JAX does not write computations that contain host callbacks to its persistent
compilation cache, so a monitored run compiles every time; the command line monitors
runs on a terminal and leaves scripted runs (no terminal) cacheable.
"""

from __future__ import annotations

import io
import sys
import threading
import time
from typing import Any, TextIO

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["RunMonitor", "StopRequested"]


class StopRequested(Exception):
    """Raised inside a monitored solve after :meth:`RunMonitor.request_stop`."""


class RunMonitor:
    """Host side of a monitored run (see the module docstring).

    Args:
        end_time: the run's end time (s), for the status line.
        stream: where the status goes (None: nowhere).
        refresh: seconds between status updates.
        record: keep the outputs at every save time (for a partial result).
    """

    def __init__(
        self, end_time: float, stream: TextIO | io.TextIOBase | None = sys.stderr, refresh: float = 0.25, record=True
    ):
        self.end_time = float(end_time)
        self.stream = stream
        self.refresh = float(refresh)
        self.record = bool(record)
        self.steps = 0
        self.t = 0.0
        self.records: list[tuple[float, Any]] = []
        self._stop = threading.Event()
        self._started = time.perf_counter()
        self._last = 0.0
        self._tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    # -- called from the host side ----------------------------------------------------
    def request_stop(self) -> None:
        """End the run at its next step (it raises :class:`StopRequested` there)."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def status(self) -> str:
        wall = time.perf_counter() - self._started
        return f"t = {self.t:.4g} s of {self.end_time:.4g} s · {self.steps:,} steps · {wall:.1f} s"

    def saved(self) -> tuple[np.ndarray, Any] | None:
        """(save times, outputs stacked along a leading axis) of the save times the run
        passed, in order (None: none yet). A time saved twice keeps the later value."""
        if not self.records:
            return None
        last: dict[float, Any] = {}
        for t, out in self.records:
            last[t] = out
        ts = np.array(sorted(last))
        outs = [last[t] for t in ts]
        return ts, jax.tree_util.tree_map(lambda *a: np.stack(a), *outs)

    def close(self) -> None:
        if self.stream is not None and self._tty:
            self.stream.write("\n")
            self.stream.flush()

    # -- callbacks from inside the solve ---------------------------------------------
    def on_step(self, t) -> None:
        self.steps += 1
        self.t = max(self.t, float(t))
        if self._stop.is_set():
            raise StopRequested(f"stopped at t = {self.t:.6g} s on request")
        now = time.perf_counter()
        if self.stream is not None and now - self._last >= (self.refresh if self._tty else 10.0):
            self._last = now
            self.stream.write(("\r" if self._tty else "") + self.status() + ("" if self._tty else "\n"))
            self.stream.flush()

    def on_save(self, t, out) -> None:
        if self.record:
            self.records.append((float(t), jax.tree_util.tree_map(np.asarray, out)))

    # -- inside the solve --------------------------------------------------------------
    def meter(self, t0, t1) -> diffrax.AbstractProgressMeter:
        """The diffrax progress meter of a solve over [t0, t1]."""
        return _MonitorMeter(self, jnp.asarray(t0, float), jnp.asarray(t1, float))

    def saving(self, t, out):
        """``out``, after handing it to the host (in a SubSaveAt's ``fn``)."""
        jax.debug.callback(self.on_save, t, out)
        return out


class _MonitorMeter(diffrax.AbstractProgressMeter):
    monitor: RunMonitor = eqx.field(static=True)
    t0: Any
    t1: Any

    def init(self):
        return jnp.asarray(0)

    def step(self, state, progress):
        jax.debug.callback(self.monitor.on_step, self.t0 + progress * (self.t1 - self.t0))
        return state + 1

    def close(self, state):
        return None
