"""Sweeps: vmap equals a Python loop; chunked equals unchunked; sharding over devices."""

import json
import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np

import rheojax as rj
from rheojax import analytic as an
from rheojax.sweep import stack, sweep_analytic, sweep_simulate

MESH = rj.mesh.rectangle(0.03, 0.015, 6, 3)
BODY = rj.Body(thickness=0.03, density=1000.0)


def _materials(n, seed=0):
    rng = np.random.default_rng(seed)
    base = rj.Material.preset("clay")
    out = []
    for _ in range(n):
        f = np.exp(rng.normal(0, 0.3, size=5))
        out.append(rj.Material(0.25 + 0.1 * rng.random(), base.E * f[:2], base.c * f[2:4], base.alpha * f[4]))
    return out


def test_sweep_simulate_equals_loop_and_chunks():
    # a batched adaptive solve rounds differently from a single one, so steps may differ
    # at the level of rtol: use a tight rtol to make the comparison sharp
    sc = rj.flat_compression(MESH, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), body=BODY, ts=21, rtol=1e-10)
    mats = _materials(5)
    pick = lambda r: {"force": r.force, "u": r.u}
    full = sweep_simulate(stack(mats), sc, outputs=pick)
    chunked = sweep_simulate(stack(mats), sc, outputs=pick, chunk_size=2)
    for k, m in enumerate(mats):
        one = rj.simulate(m, sc)
        assert np.allclose(full["force"][k], one.force, rtol=1e-9, atol=1e-12)
        assert np.allclose(full["u"][k], one.u, rtol=1e-9, atol=1e-15)
    assert np.allclose(chunked["force"], full["force"], rtol=1e-12)
    assert isinstance(chunked["force"], np.ndarray)  # gathered on the host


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


def test_sharding_across_two_host_devices(tmp_path):
    script = textwrap.dedent(
        """
        import json, jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        import rheojax as rj
        from rheojax import analytic as an
        from rheojax.sweep import batch_map, stack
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
        print(json.dumps({"devices": len(jax.devices()), "shards": len(out.sharding.device_set),
                          "err": float(np.abs(np.asarray(out) - loop).max()),
                          "sim_err": float(np.abs(np.asarray(sims) - sims_loop).max())}))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2 and out["shards"] == 2
    assert out["err"] < 1e-12 and out["sim_err"] < 1e-9
