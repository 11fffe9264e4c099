"""Finite kinematics: gradients through the Newton solves (both modes) and vmap
(split from test_finite.py so that the two test workers share the load)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj


# [qs] is in the extended tier (~2 min of compilation, reverse mode through the Newton
# solves); [dyn] is slow: the finite dynamic solve is covered by test_finite's energy
# balance, forward-mode Jacobians at finite strain by the heterogeneous gradient and fits
@pytest.mark.parametrize(
    "mode",
    [pytest.param(rj.QuasiStatic(), marks=pytest.mark.extended), pytest.param(rj.Dynamic(), marks=pytest.mark.slow)],
    ids=["qs", "dyn"],
)
def test_gradients_match_finite_differences(mode):
    """d(Σ force²)/d(E1, c2) through a 30 % finite-strain push-hold-release against
    central differences: reverse mode in the quasi-static mode, forward mode
    (``jax.jacfwd``, the Levenberg-Marquardt route) in the dynamic one. (Reverse mode
    through the dynamic finite-strain solve needed minutes and gigabytes here.)"""
    mesh = rj.mesh.rectangle(0.03, 0.015, 4, 2)
    prot = rj.push_hold_release(1e-3, 4.5, 1.0, 8.0)
    sc = rj.flat_compression(
        mesh, prot, body=rj.Body(thickness=0.03, kinematics="finite"), mode=mode, ts=np.linspace(0, 8, 9)
    )
    base = rj.Material.preset("clay")

    def material(t):
        return rj.Material(base.poisson, jnp.stack([t[0], base.E[1]]), jnp.stack([base.c[0], t[1]]), base.alpha)

    def loss(t, adjoint=None):
        return jnp.sum(rj.simulate(material(t), sc, adjoint=adjoint).force ** 2)

    th = jnp.array([float(base.E[0]), float(base.c[1])])
    if isinstance(mode, rj.QuasiStatic):
        g = jax.grad(loss)(th)  # reverse mode through the implicit Newton tangents
    else:
        g = jax.jacfwd(lambda t: loss(t, diffrax.ForwardMode()))(th)
    for i in range(2):
        h = 1e-4 * float(th[i])
        e = jnp.zeros(2).at[i].set(h)
        fd = (loss(th + e) - loss(th - e)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-4)


@pytest.mark.slow  # default tier: test_heterogeneous's sweep (PerMember is this vmap) at finite strain
def test_vmap_equals_a_loop():
    mesh = rj.mesh.rectangle(0.03, 0.015, 4, 2)
    prot = rj.push_hold_release(1e-3, 4.5, 1.0, 8.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03, kinematics="finite"), ts=np.linspace(0, 8, 9))
    mats = [rj.Material.preset("clay"), rj.Material.preset("clay", E1=5e4, c2=8e5)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *mats)
    forces = jax.vmap(lambda m: rj.simulate(m, sc).force)(batch)
    for k, m in enumerate(mats):
        assert rel_err(forces[k], rj.simulate(m, sc).force) <= 1e-10
