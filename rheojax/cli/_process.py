"""The command line's process: 64-bit floats and JAX's compilation cache for itself,
heartbeats while files are read, and solves that a Ctrl-C or SIGTERM stops cleanly."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple


def enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


def cache_dir() -> Path:
    """Where the CLI keeps JAX's persistent compilation cache: $RHEOJAX_CACHE_DIR, else
    $XDG_CACHE_HOME/rheojax/jax, else ~/.cache/rheojax/jax."""
    if os.environ.get("RHEOJAX_CACHE_DIR"):
        return Path(os.environ["RHEOJAX_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "rheojax" / "jax"


def enable_cache(args) -> None:
    """JAX's persistent compilation cache, for the CLI's process (off: --no-cache)."""
    if getattr(args, "no_cache", False):
        return
    import jax

    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no cache rather than no run
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


class Monitoring(NamedTuple):
    """How a command-line run is watched: ``record`` keeps the outputs as they come (a
    partial result on Ctrl-C or SIGTERM); the status goes to ``stream`` (None: nowhere)
    every ``refresh`` seconds."""

    record: bool
    stream: Any
    refresh: float


def monitored(args) -> Monitoring:
    """Every run keeps partial results on Ctrl-C or SIGTERM, with or without a
    terminal, except with ``--no-progress`` (then it is cacheable: JAX does not cache
    programs with host callbacks). The status is live on a terminal (or with
    ``--progress``), a line every 30 s without one (a batch job's log), none with
    ``--quiet``."""
    if args.no_progress:
        return Monitoring(False, None, 0.0)
    if args.quiet:
        return Monitoring(True, None, 0.25)
    live = bool(args.progress or sys.stderr.isatty())
    return Monitoring(True, "stderr", 0.25 if live else 30.0)


def heartbeat(fn, what: str, quiet: bool, first: float = 3.0, every: float = 10.0):
    """``fn()``, saying on stderr that ``what`` is still going on if it takes more
    than ``first`` seconds (mesh building and assembly of large meshes take minutes)."""
    done = threading.Event()
    t0 = time.perf_counter()

    def beat():
        wait = first
        while not done.wait(wait):
            print(f"{what}: {time.perf_counter() - t0:.0f} s ...", file=sys.stderr, flush=True)
            wait = every

    th = threading.Thread(target=beat, daemon=True)
    if not quiet:
        th.start()
    try:
        return fn()
    finally:
        done.set()


class Interrupted(Exception):
    """The user stopped the run (Ctrl-C)."""


def _terminate(signum, frame):
    raise KeyboardInterrupt


def run_interruptibly(fn, monitor):
    """``fn()`` in a worker thread, so that Ctrl-C -- or SIGTERM, which batch
    schedulers send before they kill -- reaches Python at once: the monitor is asked
    to stop (the solve ends at its next step) and :class:`Interrupted` is raised. A
    second signal quits at once."""
    box: dict = {}
    previous = (
        signal.signal(signal.SIGTERM, _terminate) if threading.current_thread() is threading.main_thread() else None
    )

    def work():
        try:
            box["out"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            box["err"] = e

    th = threading.Thread(target=work, name="rheojax-solve", daemon=True)
    th.start()
    try:
        while th.is_alive():
            th.join(0.1)
    except KeyboardInterrupt:
        if monitor is None:
            raise
        monitor.request_stop()
        print(
            "\ninterrupted: stopping at the next step (Ctrl-C again quits at once, without output) ...",
            file=sys.stderr,
        )
        try:
            while th.is_alive():
                th.join(0.1)
        except KeyboardInterrupt:
            os._exit(130)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if monitor is not None and monitor.stop_requested:
        raise Interrupted()
    if "err" in box:
        raise box["err"]
    return box["out"]


def quiet_callback_logs() -> None:
    # a stop request aborts the solve from inside a host callback; JAX logs that as an
    # error with a traceback, which is what the user asked for here, not news
    import logging

    logging.getLogger("jax._src.debugging").setLevel(logging.CRITICAL)
    logging.getLogger("jax._src.callback").setLevel(logging.CRITICAL)


def ignore_interrupts() -> None:
    """From now on a Ctrl-C is ignored (the work is done; JAX's exit handlers run)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
