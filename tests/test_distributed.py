"""Sweeps on executors: a Dask LocalCluster (2 worker processes) and a process pool
give the local sweep's results exactly (simulations and four-step fits); a failing
member is reported, not fatal; a worker killed mid-chunk loses nothing and duplicates
nothing; a sweep interrupted with a store resumes computing only its missing chunks.

Functions sent to workers are defined inside the tests: cloudpickle sends those by
value (a module-level function of this test file would be looked up by name on the
worker, which cannot import the tests)."""

import concurrent.futures
import json
import multiprocessing
import os
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import rheojax as rj
from rheojax.estimate import four_step_estimator, random_materials
from rheojax.io import load_experiment
from rheojax.sweep import StoreError, SweepWarning, local_cluster, stack, sweep_four_step, sweep_simulate

ROOT = Path(__file__).resolve().parents[1]
MESH = rj.mesh.rectangle(0.03, 0.015, 6, 3)
SC = rj.flat_compression(
    MESH, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), body=rj.Body(thickness=0.03), ts=21, rtol=1e-10
)
MATS = stack(random_materials(6, seed=4))


def _leaves_equal(a, b, rtol=1e-12):
    import jax

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x, float), np.asarray(y, float)
        assert x.shape == y.shape
        assert np.allclose(x, y, rtol=rtol, atol=0, equal_nan=True), np.max(np.abs(x - y))


@pytest.fixture(scope="module")
def client():
    with local_cluster(2) as c:
        yield c


@pytest.fixture(scope="module")
def noisy_records():
    """Four-step data sets: the example record with four noise realisations."""
    exp = load_experiment(ROOT / "examples" / "experiment_clay" / "experiment.toml")
    est, data = four_step_estimator(exp)
    rng = np.random.default_rng(3)
    scale = 0.002 * float(np.max(np.asarray(data.force)))
    sets = [
        eqx.tree_at(lambda d: d.force, data, data.force + scale * rng.normal(size=data.force.shape)) for _ in range(4)
    ]
    return est, stack(sets)


def test_a_local_cluster_sweep_equals_the_local_sweep(client, noisy_records):
    def pick(r):
        return {"force": r.force, "top": r.u[:, -1, 1]}

    local = sweep_simulate(MATS, SC, outputs=pick)
    on_dask = sweep_simulate(MATS, SC, outputs=pick, executor=client, chunk_size=2)
    _leaves_equal(on_dask, local)
    assert isinstance(on_dask["force"], np.ndarray) and on_dask["force"].shape == local["force"].shape == (6, 22)
    est, batch = noisy_records
    _leaves_equal(sweep_four_step(est, batch, executor=client, chunk_size=3), sweep_four_step(est, batch))


def test_a_failing_member_on_a_cluster_is_reported_and_the_others_are_unharmed(client):
    bad = eqx.tree_at(lambda m: m.E, MATS, MATS.E.at[4, 0].set(jnp.nan))

    def peak(r):
        return r.force.max()

    with pytest.warns(SweepWarning, match=r"1 of 6 members failed .*: 4;"):
        out, ok = sweep_simulate(bad, SC, outputs=peak, executor=client, chunk_size=4, with_status=True)
    assert ok.tolist() == [True, True, True, True, False, True]
    ref = sweep_simulate(MATS, SC, outputs=peak)
    assert np.allclose(np.delete(out, 4), np.delete(ref, 4), rtol=1e-12, atol=0)


@pytest.mark.extended  # ~1 min: a worker restarts and compiles again
def test_a_worker_killed_mid_chunk_loses_nothing_and_duplicates_nothing(client, tmp_path):
    flag = str(tmp_path / "killed")

    def peak_or_die(r):  # traced on a worker: the first worker to compile it dies there
        if not os.path.exists(flag):
            Path(flag).touch()
            os._exit(1)
        return r.force.max()

    def peak(r):
        return r.force.max()

    out = sweep_simulate(MATS, SC, outputs=peak_or_die, executor=client, chunk_size=2)
    assert os.path.exists(flag)  # a worker did die
    assert out.shape == (6,)
    assert np.allclose(out, sweep_simulate(MATS, SC, outputs=peak), rtol=1e-12, atol=0)


class _FailsAfter(concurrent.futures.Executor):
    """Runs tasks here and fails every one after the first ``n`` (an interrupted run)."""

    def __init__(self, n):
        self.n, self.submitted = n, 0

    def submit(self, fn, /, *args, **kwargs):
        f = concurrent.futures.Future()
        self.submitted += 1
        if self.submitted > self.n:
            f.set_exception(RuntimeError("the cluster went away"))
        else:
            f.set_result(fn(*args, **kwargs))
        return f


def test_a_sweep_resumed_from_its_store_computes_only_the_missing_chunks(tmp_path):
    def peak(r):
        return r.force.max()

    store = tmp_path / "store"
    with pytest.raises(RuntimeError, match="the cluster went away"):
        sweep_simulate(MATS, SC, outputs=peak, executor=_FailsAfter(2), store=store, chunk_size=2)
    manifest = json.loads((store / "manifest.json").read_text())
    assert manifest["done"] == [0, 1] and sorted(p.name for p in store.glob("chunk_*.npz")) == [
        "chunk_000000.npz",
        "chunk_000001.npz",
    ]
    out = sweep_simulate(MATS, SC, outputs=peak, store=store, chunk_size=2)  # in this process
    runs = json.loads((store / "manifest.json").read_text())["runs"]
    assert [r["computed"] for r in runs] == [[0, 1], [2]]  # only the missing chunk
    assert np.allclose(out, sweep_simulate(MATS, SC, outputs=peak), rtol=1e-12, atol=0)
    again = sweep_simulate(MATS, SC, outputs=peak, store=store, chunk_size=2)  # all read back
    assert json.loads((store / "manifest.json").read_text())["runs"][-1]["computed"] == []
    assert np.array_equal(again, out)
    # the store holds this sweep: another batch, or other chunks, are refused
    with pytest.raises(StoreError, match="holds another sweep"):
        sweep_simulate(stack(random_materials(6, seed=5)), SC, outputs=peak, store=store, chunk_size=2)
    with pytest.raises(StoreError, match="in chunks of 2"):
        sweep_simulate(MATS, SC, outputs=peak, store=store, chunk_size=3)


@pytest.mark.extended  # ~1 min: two spawned processes compile the sweep
def test_a_process_pool_sweep_equals_the_local_sweep():
    def peak(r):
        return r.force.max()

    ctx = multiprocessing.get_context("spawn")  # JAX is multithreaded: no fork
    with concurrent.futures.ProcessPoolExecutor(2, mp_context=ctx) as pool:
        out = sweep_simulate(MATS, SC, outputs=peak, executor=pool)
    assert np.allclose(out, sweep_simulate(MATS, SC, outputs=peak), rtol=1e-12, atol=0)


@pytest.mark.extended  # ~2 min: FE fits compile here and on both workers
def test_a_batch_of_fe_fits_on_a_cluster_equals_the_fits_here(client):
    """Every specimen of a series fitted on the cluster gives the fit made here; a
    specimen whose fit cannot run is reported and the others are kept."""
    from rheojax.estimate import synthetic_experiment
    from rheojax.io import Experiment
    from rheojax.sweep import fit_many

    prot = rj.push_hold_release(1e-3, 5.0, 10.0, 30.0)
    sc = rj.flat_compression(MESH, prot, body=rj.Body(thickness=0.03), switch=rj.Switch("time"), rtol=1e-9)
    truth = rj.Material(0.3, [3e4, 1e4], [1.5e5, 1e4], [5e4, 2e3])
    exps = [
        synthetic_experiment(
            truth, sc, frame_times=[0.0], force_times=np.linspace(0, 30, 61), force_noise=0.003, seed=s
        )
        for s in (1, 2)
    ]
    exps = [Experiment(e.scenario, e.t, e.force, None, None, None, "force only") for e in exps]
    short = Experiment(sc, exps[0].t[:3], exps[0].force[:3], None, None, None, "too short")
    kw = dict(params={"poisson": {"value": 0.3, "vary": False}}, max_iterations=3)
    here = fit_many(exps, **kw)
    with pytest.warns(SweepWarning, match=r"1 of 3 fits failed \(2: DataError"):
        there = fit_many([*exps, short], executor=client, **kw)
    assert there[2] is None
    for a, b in zip(here, there[:2]):
        assert a is not None and b is not None and a.names == b.names
        assert np.allclose(np.asarray(a.theta), np.asarray(b.theta), rtol=1e-12, atol=0)
        assert np.allclose(np.asarray(a.se), np.asarray(b.se), rtol=1e-10, atol=0)
