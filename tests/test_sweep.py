"""Sweeps: batched runs equal a Python loop (both strategies, both modes); failing
members are reported, not stalling the batch; chunked equals unchunked; a second call
does not recompile; sharding over devices."""

import json
import os
import subprocess
import sys
import textwrap
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import rheojax as rj
from rheojax.estimate import _analytic as an
from rheojax.estimate import random_materials
from rheojax.sweep import (
    Lockstep,
    PerMember,
    Sequential,
    SweepWarning,
    simulate_lockstep,
    stack,
    sweep_analytic,
    sweep_simulate,
)

MESH = rj.mesh.rectangle(0.03, 0.015, 6, 3)
BODY = rj.Body(thickness=0.03, density=1000.0)


def _materials(n, seed=0):
    return random_materials(n, seed=seed)


def _pick(r):
    return {"force": r.force, "u": r.u}


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


# one scenario (and batch shapes 4 and 2) for the quasi-static sweeps: compiled once per strategy
SC = rj.flat_compression(MESH, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), body=BODY, ts=21, rtol=1e-10)
MATS = _materials(4)


@pytest.fixture(scope="module")
def loop():
    return [rj.simulate(m, SC) for m in MATS]


@pytest.mark.parametrize(
    "strategy", [Lockstep(), Sequential(), PerMember()], ids=["lockstep", "sequential", "per-member"]
)
def test_sweep_simulate_equals_loop_and_chunks(strategy, loop):
    # the batch's steps differ from each member's own (lockstep: shared; per member:
    # rounded differently), so the results agree to the integration error: at rtol
    # 1e-10 that is below 1e-8
    full = sweep_simulate(stack(MATS), SC, outputs=_pick, strategy=strategy)
    chunked = sweep_simulate(stack(MATS), SC, outputs=_pick, strategy=strategy, chunk_size=2)
    for k, one in enumerate(loop):
        assert _rel(full["force"][k], one.force) < 1e-8
        assert _rel(full["u"][k], one.u) < 1e-8
    assert np.allclose(chunked["force"], full["force"], rtol=1e-12)
    assert isinstance(chunked["force"], np.ndarray)  # gathered on the host


@pytest.mark.parametrize(
    "strategy", [Lockstep(), Sequential(), PerMember()], ids=["lockstep", "sequential", "per-member"]
)
def test_a_failing_member_is_reported_and_does_not_stall_the_batch(strategy, loop):
    batch = stack(MATS)
    batch = eqx.tree_at(lambda m: m.E, batch, batch.E.at[2, 0].set(jnp.nan))  # past Material's checks
    with pytest.warns(SweepWarning, match=r"1 of 4 members failed .*: 2;"):
        out, ok = sweep_simulate(batch, SC, outputs=_pick, strategy=strategy, with_status=True)
    assert ok.tolist() == [True, True, False, True]
    for k in (0, 1, 3):  # the others are unharmed
        assert _rel(out["force"][k], loop[k].force) < 1e-8
    assert not np.all(np.isfinite(np.asarray(out["force"][2])))


def test_lockstep_dynamic_equals_loop_and_shares_one_step_sequence():
    prot = rj.push_hold_release(1e-3, 0.5, 0.5, 2.0)
    sc = rj.flat_compression(MESH, prot, body=BODY, mode=rj.Dynamic(), ts=21, rtol=1e-9)
    mats = _materials(3, seed=2)
    batch = simulate_lockstep(stack(mats), sc)
    assert bool(np.all(batch.ok))
    steps = np.asarray(batch.result.num_steps)
    assert np.all(steps == steps[0])  # one step sequence for the batch
    own = []
    for k, m in enumerate(mats):
        one = rj.simulate(m, sc)
        own.append(int(one.num_steps))
        assert _rel(batch.result.force[k], one.force) < 1e-7
        assert _rel(batch.result.u[k], one.u) < 1e-7
    # every step is accurate enough for every member: at least the most any member needs, roughly
    assert steps[0] >= 0.9 * max(own)


def test_a_second_sweep_does_not_recompile():
    sc = SC
    traced = []

    def force(r):
        traced.append(1)  # runs only while tracing
        return r.force

    mats = stack(MATS[:2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = sweep_simulate(mats, sc, outputs=force)
        b = sweep_simulate(mats, sc, outputs=force)
    assert len(traced) == 1
    assert np.array_equal(np.asarray(a), np.asarray(b))


def test_lockstep_refuses_what_it_cannot_run():
    sc = rj.flat_compression(
        MESH, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), body=rj.Body(thickness=0.03, kinematics="finite")
    )
    with pytest.raises(ValueError, match="finite-strain"):
        sweep_simulate(stack(_materials(2)), sc, strategy=Lockstep())
    with pytest.raises(ValueError, match="batch of materials"):
        sweep_simulate(_materials(1)[0], sc)


def test_sweep_analytic_equals_loop():
    sc = rj.flat_compression(MESH, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), body=BODY)
    mats = _materials(7, seed=1)
    geo = an.geometry_factor(sc, 0.3)
    traj = sc.constraint("plate").trajectory
    ts = jnp.linspace(0, 9.9, 50)
    F = sweep_analytic(stack(mats), geo, traj, ts, 10.0, 10.0)
    for k, m in enumerate(mats):
        assert np.allclose(F[k], an.plate_force(m, geo, traj, ts, 10.0, 10.0), rtol=1e-12)
    assert F.shape == (7, 50)


@pytest.mark.extended  # ~2.5 min: a subprocess on two host devices compiles every sweep per device
def test_sharding_across_two_host_devices(tmp_path):
    script = textwrap.dedent(
        """
        import json, jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        import rheojax as rj
        from rheojax.estimate import _analytic as an
        from rheojax.sweep import Sequential, batch_map, stack, sweep_simulate
        mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
        prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
        sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03), rtol=1e-10)
        geo = an.geometry_factor(sc, 0.3)
        traj = sc.constraint("plate").trajectory
        ts = np.linspace(0, 9.9, 20)
        mats = [rj.Material.preset("clay", E1=e) for e in (2e4, 3e4, 4e4, 5e4, 6e4)]
        f = lambda m: an.plate_force(m, geo, traj, ts, 10.0)
        out = batch_map(f, stack(mats))
        loop = np.stack([f(m) for m in mats])
        sims = batch_map(lambda m: rj.simulate(m, sc).force, stack(mats[:3]))
        sims_loop = np.stack([rj.simulate(m, sc).force for m in mats[:3]])
        # each device maps its share of the members (3: padded to 4)
        seq = sweep_simulate(stack(mats[:3]), sc, outputs=lambda r: r.force, strategy=Sequential())
        # four-step fits: each device's shard dispatched to it (lineax under shard_map fails)
        from rheojax.estimate import FourStepData, four_step_estimator
        from rheojax.sweep import sweep_four_step
        from rheojax.estimate import synthetic_experiment
        exp = synthetic_experiment(mats[0], sc.replace(ts=np.linspace(0, 20, 41)), force_times=np.linspace(0, 20, 41))
        est, data = four_step_estimator(exp)
        datas = [FourStepData(data.t, data.force * (1 + 0.01 * k), data.weight, data.u_held, data.u_rec)
                 for k in range(3)]
        fits = sweep_four_step(est, stack(datas))
        fit_err = max(float(np.abs(np.asarray(fits.E[k]) / np.asarray(est(d).E) - 1).max())
                      for k, d in enumerate(datas))
        print(json.dumps({"devices": len(jax.devices()), "shards": len(out.sharding.device_set),
                          "err": float(np.abs(np.asarray(out) - loop).max()),
                          "sim_err": float(np.abs(np.asarray(sims) - sims_loop).max()),
                          "seq_err": float(np.abs(np.asarray(seq) - sims_loop).max()),
                          "fit_err": fit_err}))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2 and out["shards"] == 2
    assert out["err"] < 1e-12 and out["sim_err"] < 1e-9 and out["seq_err"] < 1e-9
    assert out["fit_err"] < 1e-9


def test_deadlock_risk_is_named_where_batched_lapack_kernels_can_deadlock():
    """jaxlib < 0.11 on a CPU pool of several threads: a warning that names the remedy;
    one core (as in this suite) or a newer jaxlib: none."""
    from rheojax.sweep import deadlock_risk

    msg = deadlock_risk("0.10.2", cores=2)
    assert msg is not None and "0.10.2" in msg and "2 cores" in msg and "sched_setaffinity" in msg
    assert "Sequential" in msg
    assert deadlock_risk("0.10.2", cores=1) is None
    assert deadlock_risk("0.11.2", cores=2) is None
    assert deadlock_risk("1.0.0", cores=16) is None
    assert deadlock_risk() is None  # this suite runs each worker on one core (conftest)


@pytest.mark.parametrize(
    "strategy",
    [Sequential(), pytest.param(Lockstep(), marks=pytest.mark.slow)],  # the split comes before the strategy
    ids=["sequential", "lockstep"],
)
def test_a_batch_across_the_volumetric_switch_runs_each_member_on_its_own_formulation(strategy):
    """With volumetric = "auto" a member with ν at or above the switch runs on the
    averaged nodal volume, as rheojax.simulate runs it, whatever the batch around it."""
    base = rj.Material.preset("clay")
    mats = [base.replace(poisson=nu) for nu in (0.3, 0.47, 0.35, 0.49)]
    out, ok = sweep_simulate(stack(mats), SC, outputs=_pick, strategy=strategy, with_status=True)
    assert ok.all()
    for k, m in enumerate(mats):
        assert _rel(out["force"][k], rj.simulate(m, SC).force) < 1e-8
