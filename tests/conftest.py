"""Test configuration: 64-bit floats (rheojax requires them; see README), cheap
compiler settings, equinox errors as NaNs, and a compilation cache on disk that the two
test workers share (the suite's time is almost all compilation)."""

import os
import sys
from pathlib import Path

# The suite is compile-bound (each test builds its own programs; their runs take
# milliseconds to seconds), so its programs are compiled with LLVM's cheap settings:
# -30 % on a simulation test's wall time (44 -> 31 s; these flags change how fast the
# machine code runs, not the arithmetic it does, IEEE and without fast-math as before).
# Set before JAX starts its backend; a user's own XLA_FLAGS are kept and come last (they win).
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if os.environ.get("RHEOJAX_TEST_FAST_COMPILE", "1") != "0":
    os.environ["XLA_FLAGS"] = f"{_FAST_COMPILE} {os.environ.get('XLA_FLAGS', '')}".strip()

# diffrax checks its inputs in-graph with equinox runtime errors, host callbacks that keep
# every simulation out of JAX's persistent compilation cache. With errors as NaNs (read by
# equinox on import; the CLI does the same for its own process) a program that another
# test, module or worker already compiled is read from the cache below instead. No test
# relies on an in-graph raise: a concrete simulate() checks its results on the host.
os.environ.setdefault("EQX_ON_ERROR", "nan")
if "equinox" in sys.modules and os.environ["EQX_ON_ERROR"] == "nan":
    raise RuntimeError("equinox was imported before the test configuration could set EQX_ON_ERROR")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
# Tests that build the same program in different modules, often on the other worker,
# compile it once per run through a persistent cache (keyed by the program and the
# compiler options, so an entry never stands in for a changed program). JAX keeps no
# entry for a program with host callbacks (a live status line's), so those compile
# each time. The processes tests start (CLI runs, the notebook) share the cache.
# RHEOJAX_TEST_JAX_CACHE="" turns it off.
_cache = os.environ.get("RHEOJAX_TEST_JAX_CACHE", str(Path(__file__).parents[1] / ".pytest_cache" / "jax"))
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    os.environ.setdefault("RHEOJAX_CACHE_DIR", _cache)  # the CLI's own setting
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)  # other processes (the notebook's kernel)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")

import rheojax as rj  # noqa: E402


def pytest_configure(config):
    """Each test process runs on one core (pytest-xdist's worker k on core k), set before
    JAX starts its CPU thread pool, whose size follows the affinity. With jaxlib 0.10 a
    batched LAPACK kernel (the Cholesky, LU or QR of a vmapped batch) splits its batch over
    that pool and blocks its own pool thread until the parts finish: as many such kernels
    at once as the pool has threads wait for work no free thread can take, and the process
    sleeps forever (seen in the 256-fit sweep: every XLA worker in BlockingCounter::Wait
    under lapack_dpotrf_ffi). A pool of one thread runs the batch inline. See docs/sweeps.md,
    "A deadlock of batched LAPACK kernels on CPU". The xdist controller, which runs no test, keeps every core
    for its workers to share out."""
    if not hasattr(os, "sched_setaffinity"):
        return
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        return
    cores = sorted(os.sched_getaffinity(0))
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    k = int(worker[2:]) if worker[2:].isdigit() else 0
    os.sched_setaffinity(0, {cores[k % len(cores)]})


@pytest.fixture(scope="module", autouse=True)
def _fresh_jax_caches():
    """Drop the compiled executables of the previous test module. Every scenario is its
    own compilation (the scenario is static, hashed by identity) and a worker runs many
    modules; with all of them alive a worker process crashed in XLA's compiler (a
    segfault in the unwinder, seen twice in full runs, never in a module run alone)."""
    jax.clear_caches()
    yield


@pytest.fixture(scope="session")
def flat_mesh():
    """The reference flat sample of the paper's clay test: 30 x 15 mm, 12 x 6 cells."""
    return rj.mesh.rectangle(0.03, 0.015, 12, 6)


@pytest.fixture(scope="session")
def body():
    return rj.Body(thickness=0.03, density=1000.0)


@pytest.fixture(scope="session")
def protocol():
    """Push 5 mm at 1 mm/s, hold 5 s, release, recover to 20 s."""
    return rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)


def execute_notebook(path: Path) -> str:
    """Run a notebook top to bottom (in its folder); the text of its outputs."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=1200, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


def instrument_file(mesh: str, instrument: str, end_time: float, extra: str = "") -> str:
    """The text of a scenario file: the body ``mesh`` (the [mesh] table's lines) of
    clay (1 m deep in 2D: forces per metre of depth), fixed at its bottom, and one instrument
    (the [[instrument]] table's lines), for ``end_time`` s; ``extra``: further tables."""
    three_d = any(f'shape = "{s}"' in mesh for s in ("box", "cylinder", "hemisphere"))
    return f"""
[mesh]
{mesh.strip()}
[material]
preset = "clay"
[body]
{"" if three_d else "thickness = 1.0"}
[protocol]
kind = "instruments"
end_time = {end_time}
[[fixed]]
node_set = "bottom"
[[instrument]]
{instrument.strip()}
{extra.strip()}
"""


def at_small_strain(text: str) -> str:
    """A scenario file's text without its ``kinematics`` line: the small-strain model
    (the shipped examples with large strains set finite kinematics)."""
    return "".join(line for line in text.splitlines(keepends=True) if not line.startswith("kinematics"))


def rel_err(a, b, ref=None):
    a, b = np.asarray(a), np.asarray(b)
    ref = np.max(np.abs(b)) if ref is None else ref
    return float(np.max(np.abs(a - b)) / ref)


# The longest files first (sums of test durations in the last full run, 2026-12-20), so that
# the two workers, which take whole files (--dist loadfile, in collection order with
# --no-loadscope-reorder), finish together instead of one running a long file alone at
# the end (xdist's default order is by the number of tests in a file). The two notebooks
# lead the extended tier, the contact and estimation files the default one.
_FIRST = (
    "test_notebook_identification",  # extended tier: ~10 min alone
    "test_notebook",  # extended tier: ~3 min
    "test_contact",
    "test_estimate",
    "test_bad_inputs",
    "test_friction",
    "test_sweep",
    "test_3d",
    "test_finite",
    "test_simulate",
    "test_finite_gradients",
    "test_heterogeneous",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).stem, len(_FIRST)))
