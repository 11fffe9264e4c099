"""Heterogeneous bodies (one material per element group, finite kinematics): identical
groups equal the homogeneous body, side-by-side layers whose materials differ by a
factor add their forces exactly, gradients per group against finite differences, the
errors, and a fit that recovers both layers of a two-layer sample."""

import warnings

import diffrax
import jax
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj
from rheojax.estimate import fit_fe, synthetic_experiment
from rheojax.sim import MaterialError, fixed, prescribed

W, H = 0.02, 0.01
MESH = rj.mesh.rectangle(W, H, 6, 3)
PROT = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
FINITE = rj.Body(thickness=0.02, kinematics="finite", volumetric="element")
CLAY = rj.Material.preset("clay")


def _sliding_plates(mode=None, body=FINITE):
    """Bottom on rollers (one corner pinned), the top pushed down and free to slide:
    a homogeneous body deforms uniformly under it."""
    nodes = MESH.nodes
    corner = [int(np.argmin(nodes[:, 0] + nodes[:, 1]))]
    cons = [
        fixed("bottom", MESH.node_set("bottom"), (1,)),
        fixed("corner", corner, (0,)),
        prescribed("plate", MESH.node_set("top"), PROT.trajectory, axis=1, end=PROT.release_time),
    ]
    kw = {} if mode is None else {"mode": mode}
    return rj.Scenario.build(
        MESH, cons, PROT.end_time, protocol=PROT, force_on="plate", body=body, ts=np.linspace(0, 9.9, 34), **kw
    )


SLIDING = _sliding_plates()


def _left_third(x):
    return x[:, 0] < W / 3


def test_element_groups_label_by_centroid():
    g = rj.mesh.element_groups(MESH, _left_third, lambda x: x[:, 1] > 0.8 * H)
    c = rj.mesh.centroids(MESH)
    assert np.array_equal(g == 2, c[:, 1] > 0.8 * H)  # the last region wins
    assert np.array_equal(g == 1, (c[:, 0] < W / 3) & ~(c[:, 1] > 0.8 * H))
    with pytest.raises(rj.MeshError, match="one bool per element"):
        rj.mesh.element_groups(MESH, lambda x: x[:3, 0] > 0)


@pytest.mark.parametrize(
    "mode",
    [rj.QuasiStatic(), pytest.param(rj.Dynamic(), marks=pytest.mark.slow)],  # dyn: ~1 min of compilation
    ids=["qs", "dyn"],
)
def test_identical_groups_equal_the_homogeneous_body(mode):
    sc = SLIDING if isinstance(mode, rj.QuasiStatic) else _sliding_plates(mode)
    g = rj.mesh.element_groups(MESH, _left_third)
    one = rj.simulate(CLAY, sc)
    two = rj.simulate(rj.Heterogeneous([CLAY, CLAY], g), sc)
    assert rel_err(two.force, one.force) <= 1e-12
    assert np.abs(np.asarray(two.u) - np.asarray(one.u)).max() <= 1e-12 * np.abs(np.asarray(one.u)).max()


def test_side_by_side_layers_add_their_forces():
    """Two columns under sliding plates, the right one's moduli and viscosities k times
    the left's (same ν and relaxation rates): the uniform deformation of the homogeneous
    body solves both (its stress scales with k, the viscous flow does not depend on it),
    so the force is the area-weighted sum, F = F_left (a_left + k a_right), at finite
    strain and through the viscous relaxation.

    The two runs are separate adaptive integrations: each equilibrium is solved only to
    the Newton tolerance, and that residual noise moves each run's step sizes a little,
    so the two differ by an amount proportional to the Newton tolerance, which at the
    default tolerance is of the order of the 1e-9 asserted here. The equilibria are
    solved to 1e-12 so that the comparison checks the model's additivity, not that
    noise."""
    k = 3.0
    stiff = rj.Material(CLAY.poisson, k * CLAY.E, k * CLAY.c, k * CLAY.alpha, 0.0)
    g = rj.mesh.element_groups(MESH, _left_third)  # 2 of 6 columns: a third of the area
    tight = rj.Body(thickness=0.02, kinematics=rj.fe.Finite(newton_tol=1e-12), volumetric="element")
    sliding = _sliding_plates(body=tight)
    hom = rj.simulate(CLAY, sliding)
    het = rj.simulate(rj.Heterogeneous([CLAY, stiff], g), sliding)  # the left third stiff
    expected = np.asarray(hom.force) * (k / 3.0 + 2.0 / 3.0)
    assert rel_err(het.force, expected) <= 1e-9
    # and the body's shape is the homogeneous one
    assert np.abs(np.asarray(het.u) - np.asarray(hom.u)).max() <= 1e-9 * np.abs(np.asarray(hom.u)).max()


@pytest.mark.extended  # ~1 min of compilation
def test_gradient_with_respect_to_one_groups_modulus_matches_finite_differences():
    """Forward mode (as the FE route's Jacobian is taken; reverse mode goes through the
    same per-element laws and compiles several times longer)."""
    g = rj.mesh.element_groups(MESH, _left_third)
    soft = CLAY.replace(E1=0.5 * float(CLAY.E[0]))

    def peak(E1_left):
        left = rj.Material(CLAY.poisson, CLAY.E.at[0].set(E1_left), CLAY.c, CLAY.alpha, 0.0)
        body = rj.Heterogeneous([left, soft], g)
        return rj.simulate(body, SLIDING, adjoint=diffrax.ForwardMode()).force[20]

    E1 = float(CLAY.E[0])
    grad = jax.jacfwd(peak)(E1)
    h = 1e-4 * E1
    fd = (peak(E1 + h) - peak(E1 - h)) / (2 * h)
    assert grad > 0
    assert abs(grad - fd) <= 1e-6 * abs(fd)


def test_a_sweep_of_heterogeneous_bodies_equals_a_loop():
    from rheojax.sweep import stack, sweep_simulate

    g = rj.mesh.element_groups(MESH, _left_third)
    bodies = [rj.Heterogeneous([CLAY.replace(E1=e), CLAY], g) for e in (2e4, 5e4, 8e4)]
    out = sweep_simulate(stack(bodies), SLIDING, outputs=_force)
    for k, b in enumerate(bodies):
        assert rel_err(out[k], rj.simulate(b, SLIDING).force) <= 1e-12


def _force(r):
    return r.force


def test_bad_heterogeneous_bodies_are_refused():
    g = rj.mesh.element_groups(MESH, _left_third)
    with pytest.raises(MaterialError, match="same number of branches"):
        rj.Heterogeneous([CLAY, rj.Material(0.3, [1e4], [1e5])], g)
    with pytest.raises(MaterialError, match="group indices"):
        rj.Heterogeneous([CLAY, CLAY], np.where(g == 1, 2, 0))
    with pytest.raises(MaterialError, match="integer"):
        rj.Heterogeneous([CLAY, CLAY], g.astype(float))
    with pytest.raises(ValueError, match="mesh has 36"):
        rj.simulate(rj.Heterogeneous([CLAY, CLAY], g[:-1]), SLIDING)
    small = SLIDING.replace(body=rj.Body(thickness=0.02))
    with pytest.raises(ValueError, match="finite kinematics"):
        rj.simulate(rj.Heterogeneous([CLAY, CLAY], g), small)


def _two_layers():
    mesh = rj.mesh.rectangle(W, H, 6, 4)
    g = rj.mesh.element_groups(mesh, lambda x: x[:, 1] > H / 2)  # 1: the top layer
    bottom = rj.Material(0.3, [4e4], [1.6e5], [4e4])
    top = rj.Material(0.4, [1.5e4], [4.5e4], [1.5e4])
    sc = rj.flat_compression(mesh, PROT, body=FINITE, switch=rj.Switch("time"), rtol=1e-9)
    return g, (bottom, top), sc


@pytest.mark.slow  # ~4 min: the forward-mode Jacobian of the finite-strain run compiles
def test_fit_recovers_both_layers_of_a_two_layer_sample():
    """Noise-free force and marker track of a two-layer sample (soft top, stiff bottom;
    four parameters each): the FE route recovers all eight to 1e-4, where the force
    alone would see only the layers' combined response."""
    g, layers, sc = _two_layers()
    exp = synthetic_experiment(
        rj.Heterogeneous(list(layers), g),
        sc,
        frame_times=[0, 5, 9.9, 10.5, 12, 15, 20],
        force_times=np.linspace(0, 20, 81),
    )
    init = rj.Heterogeneous([layers[0].replace(E1=3e4, poisson=0.33), layers[1].replace(E1=2e4, poisson=0.33)], g)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_fe(exp, init, n_branches=1, max_iterations=40)
    assert fit.names[:4] == ("poisson[0]", "E1[0]", "eta_force1[0]", "eta_deformation1[0]")
    for k, truth in enumerate(layers):
        got = fit.material.group(k)
        for name in ("poisson", "E", "force_set", "deformation_set"):
            assert rel_err(getattr(got, name), getattr(truth, name)) <= 1e-4, (k, name)
