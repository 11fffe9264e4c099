"""Watching a simulation while it runs: a live status line, the outputs saved so far,
and a stop request that ends the run at its next step.

A compiled simulation is one XLA computation: Python (and Ctrl-C) gets control back
only when it ends. A :class:`RunMonitor` passed as ``simulate(..., progress=monitor)``
puts two host callbacks into the solve: one every few steps (simulated time and step
count for the status line; it raises :class:`StopRequested` once
:meth:`RunMonitor.request_stop` was called, which aborts the computation within a few
steps) and one per save time (the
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
from typing import Any, Literal, TextIO

import diffrax
import equinox as eqx
import equinox.internal as eqxi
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
        stream: where the status goes (default: sys.stderr at construction; None: nowhere).
        refresh: seconds between status updates.
        record: keep the outputs at every save time (for a partial result).
        bar: show the progress as a tqdm bar (``tqdm.auto``: a widget in Jupyter)
            instead of a status line; default: in a Jupyter kernel only.
    """

    def __init__(
        self,
        end_time: float,
        stream: TextIO | io.TextIOBase | Literal["stderr"] | None = "stderr",
        refresh: float = 0.25,
        record: bool = True,
        bar: bool | None = None,
    ):
        out: TextIO | io.TextIOBase | None = sys.stderr if isinstance(stream, str) else stream  # the current one
        self.end_time = float(end_time)
        self.stream = out
        self.refresh = float(refresh)
        self.record = bool(record)
        self.steps = 0
        self.t = 0.0
        self.records: list[tuple[float, Any]] = []
        self._base = 0
        self._open = False  # a status line without its newline yet (terminal)
        self._stop = threading.Event()
        self._started = time.perf_counter()
        self._last = 0.0
        self._tty = bool(out is not None and getattr(out, "isatty", lambda: False)())
        self.bar = bool(out is not None and (_in_notebook() if bar is None else bar))
        self._bar: Any = None  # the tqdm bar of the current run

    # A monitor that only displays (record=False) compares equal to another with the
    # same display settings, so that ``simulate(..., progress=True)`` does not recompile on
    # every call; the compiled callbacks then report to the first such monitor, whose
    # counters restart with each run (:meth:`on_start`). A recording monitor is itself.
    def _key(self):
        key = ("display", self.end_time, id(self.stream), self.refresh, self.bar)
        return key if not self.record else ("own", id(self))

    def __eq__(self, other):
        return isinstance(other, RunMonitor) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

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
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self.stream is not None and self._tty and self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False

    # -- callbacks from inside the solve ---------------------------------------------
    def on_start(self, t0) -> None:
        """A solve begins at ``t0``; at t0 = 0 a new run: the counters restart."""
        if float(np.max(t0)) == 0.0:
            self.steps, self.t, self._last, self._base = 0, 0.0, 0.0, 0
            self._started = time.perf_counter()
            if self.bar:
                from tqdm.auto import tqdm

                self.close()
                self._bar = tqdm(total=self.end_time, desc="simulate", unit="s", file=self.stream, leave=True)
        self._base = self.steps  # steps of the earlier solves of this run

    def on_end(self, t_reached, n) -> None:
        """A solve ended at ``t_reached`` after ``n`` steps; the last one of a run ends the
        status line."""
        self.steps = self._base + int(np.max(n))
        self.t = max(self.t, float(np.max(t_reached)))
        if self._bar is not None:
            self._show_bar()
            if self.t >= self.end_time * (1 - 1e-12):
                self.close()
            return
        if self.t >= self.end_time * (1 - 1e-12) and self.stream is not None:
            self._open = False
            self.stream.write(("\r" if self._tty else "") + self.status() + "\n")
            self.stream.flush()

    def on_step(self, t, n=None) -> None:
        """Step ``n`` of the current solve (every few steps) reached ``t``."""
        self.steps = self.steps + 1 if n is None else self._base + int(np.max(n))
        self.t = max(self.t, float(np.max(t)))
        if self._stop.is_set():
            raise StopRequested(f"stopped at t = {self.t:.6g} s on request")
        now = time.perf_counter()
        if self._bar is not None:
            if now - self._last >= self.refresh:
                self._last = now
                self._show_bar()
            return
        if self.stream is not None and now - self._last >= (self.refresh if self._tty else max(self.refresh, 10.0)):
            self._last = now
            self._open = self._tty
            self.stream.write(("\r" if self._tty else "") + self.status() + ("" if self._tty else "\n"))
            self.stream.flush()

    def _show_bar(self) -> None:
        self._bar.n = min(self.t, self.end_time)
        self._bar.set_postfix_str(f"{self.steps:,} steps", refresh=False)
        self._bar.refresh()

    def on_save(self, t, out) -> None:
        if self.record:
            self.records.append((float(t), jax.tree_util.tree_map(np.asarray, out)))

    # -- inside the solve --------------------------------------------------------------
    def meter(self, t0, t1) -> diffrax.AbstractProgressMeter:
        """The diffrax progress meter of a solve over [t0, t1]."""
        return _MonitorMeter(self, jnp.asarray(t0, float), jnp.asarray(t1, float))

    def saving(self, t, out):
        """``out``, after handing it to the host (in a SubSaveAt's ``fn``)."""
        if self.record:
            jax.debug.callback(self.on_save, t, out, ordered=True)
        return out


def _in_notebook() -> bool:
    """Whether this runs in a Jupyter kernel (where a status line on stderr is lost)."""
    shell = getattr(sys.modules.get("IPython"), "get_ipython", lambda: None)()
    return shell is not None and "IPKernelApp" in getattr(shell, "config", {})


class _MonitorMeter(diffrax.AbstractProgressMeter):
    monitor: RunMonitor = eqx.field(static=True)
    t0: Any
    t1: Any

    every: int = eqx.field(static=True, default=8)  # steps between callbacks (each costs ~1 ms)

    def init(self):
        jax.debug.callback(self.monitor.on_start, self.t0, ordered=True)
        # steps of this solve, and the time reached (a solve that ends at an event stops short of t1)
        return jnp.asarray(0), jnp.asarray(self.t0, float)

    def step(self, state, progress):
        n, t_reached = state
        t = self.t0 + progress * (self.t1 - self.t0)
        n = n + 1

        def report():
            jax.debug.callback(self.monitor.on_step, t, n, ordered=True)

        jax.lax.cond(eqxi.nonbatchable(eqxi.unvmap_max(n) % self.every == 1), report, lambda: None)
        return n, jnp.maximum(t_reached, t)

    def close(self, state):
        jax.debug.callback(self.monitor.on_end, state[1], state[0], ordered=True)
