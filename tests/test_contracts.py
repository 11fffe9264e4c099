"""Contract tests for the solver pieces: each term's resolvent is (I - θJ)⁻¹ with J the
Jacobian of its vector field (from jax.jacfwd), the time schedule cuts where it must,
and the event bisection finds roots to its tolerance."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from jax.flatten_util import ravel_pytree

import rheojax as rj
from rheojax.sim import halfplane
from rheojax.sim._events import EventLoop, StepBisection
from rheojax.sim._pairs import PairState, Slip
from rheojax.sim._simulate import operators

MESH = rj.mesh.rectangle(0.02, 0.01, 4, 2)
PROT = rj.push_hold_release(1e-3, 2.0, 1.0, 5.0)


def _random_state(y0, key):
    flat, unravel = ravel_pytree(y0)
    return unravel(jax.random.normal(key, flat.shape))


def _check_resolvent(term, y0, t, theta):
    flat0, unravel = ravel_pytree(y0)
    f = lambda yf: ravel_pytree(term.rhs(t, unravel(yf), None, ref=t))[0]  # noqa: E731
    J = jax.jacfwd(f)(flat0)
    # affine: the Jacobian is the same anywhere
    J2 = jax.jacfwd(f)(flat0 + 1.0)
    assert np.allclose(J, J2, rtol=0, atol=1e-12 * np.abs(J).max())
    x = _random_state(y0, jax.random.PRNGKey(0))
    got = ravel_pytree(term.resolve(term.prepare(theta, t, None), x, None))[0]
    want = np.linalg.solve(np.eye(len(flat0)) - theta * np.asarray(J), np.asarray(ravel_pytree(x)[0]))
    assert np.abs(np.asarray(got) - want).max() <= 1e-9 * np.abs(want).max()


@pytest.mark.parametrize(
    "mode, material, gravity",
    [
        (rj.QuasiStatic(), rj.Material.preset("clay"), 0.0),
        (rj.QuasiStatic(), rj.Material.preset("clay", c3=2e5), 9.81),
        (rj.Dynamic(), rj.Material.preset("sweets"), 9.81),
        (rj.Dynamic(mass="consistent", damping=1e-3), rj.Material.preset("clay", c3=1e4), 0.0),
    ],
    ids=["qs", "qs-c3-gravity", "dyn-lumped", "dyn-consistent"],
)
def test_resolvent_is_the_inverse_of_i_minus_theta_j(mode, material, gravity):
    sc = rj.flat_compression(MESH, PROT, body=rj.Body(thickness=0.01, gravity=gravity), mode=mode)
    ops = operators(material, sc)
    prepared = mode.prepare(ops)
    for seg in sc.schedule.segments:  # pushed (plate active) and released
        term = mode.term(ops, prepared, seg.kappa, seg.view(sc.constraints), {})
        y0 = mode.initial_state(ops)
        for theta in (1e-4, 0.3):
            _check_resolvent(term, y0, 0.5 * (seg.t0 + seg.t1), theta)


def test_finite_strain_resolvent_exact_at_rest_and_contracting_when_deformed():
    """The dynamic finite-strain term's approximate resolvent (tangents at the step
    start, ξ eliminated with its own relaxation): (I - θJ)⁻¹ to round-off in the
    undeformed state, and a modified-Newton contraction ρ(I - R(I - θJ)) < 0.05 at
    random states with ~10 % strains and viscous strains."""
    mode = rj.Dynamic()
    mat = rj.Material.preset("clay")
    sc = rj.flat_compression(MESH, PROT, body=rj.Body(thickness=0.01, kinematics="finite"), mode=mode)
    ops = operators(mat, sc)
    seg = sc.schedule.segments[0]
    term = mode.term(ops, mode.prepare(ops), seg.kappa, seg.view(sc.constraints), {})
    y0 = mode.initial_state(ops)
    flat0, unravel = ravel_pytree(y0)
    rng = np.random.default_rng(1)
    for scale in (0.0, 0.3):
        r = unravel(jnp.asarray(rng.normal(size=flat0.shape)))
        y = type(y0)(xi=0.1 * scale * r.xi, u=scale * r.u, v=1e-3 * scale * r.v)
        flat, _ = ravel_pytree(y)
        J = np.asarray(jax.jacfwd(lambda yf: ravel_pytree(term.rhs(0.5, unravel(yf), None, ref=0.5))[0])(flat))
        for theta in (1e-4, 0.3):
            P = term.prepare(theta, 0.5, None, y)
            R = np.asarray(
                jax.vmap(lambda xf, P=P: ravel_pytree(term.resolve(P, unravel(xf), None))[0], in_axes=1, out_axes=1)(
                    jnp.eye(len(flat))
                )
            )
            A = np.eye(len(flat)) - theta * J
            if scale == 0.0:
                assert np.abs(R @ A - np.eye(len(flat))).max() <= 1e-9
            else:
                assert np.abs(np.linalg.eigvals(np.eye(len(flat)) - R @ A)).max() < 0.05


@pytest.mark.parametrize(
    "mode, friction", [(rj.QuasiStatic(), "stick"), (rj.Dynamic(), "stick"), (rj.Dynamic(), "frictionless")]
)
def test_resolvent_of_a_contact_segment(mode, friction):
    """A segment with some contacts active (a floor under half the bottom): sticking, or
    frictionless and slanted by 20°, so that the segment runs in nodal frames."""
    normal = (0.0, 1.0) if friction == "stick" else (np.sin(0.35), np.cos(0.35))
    floor = halfplane("floor", (0.0, 0.0), normal, friction=friction)
    fixed = [rj.fixed("left", MESH.node_set("left"))]
    sc = rj.Scenario.build(MESH, fixed, 1.0, mode=mode, instruments=[floor])
    mat = rj.Material.preset("clay")
    ops = operators(mat, sc)
    loop = EventLoop(ops, mode.prepare(ops), sc, mode.adjoint(), True)
    st = sc.schedule.contact
    bottom = set(MESH.node_set("bottom").tolist())
    active = np.array([int(n) in bottom and k % 2 == 0 for k, n in enumerate(st.cand_nodes)])
    pairs = PairState.start(active, np.zeros(len(active), int), 2)
    term, frames = loop.term(pairs, jnp.asarray(1.0), 0.0)
    assert (frames is not None) == (friction == "frictionless")
    assert 0 < float(jnp.sum(term.cactive)) < len(st.S)
    _check_resolvent(term, mode.initial_state(ops), 0.3, 0.05)


def test_schedule_cuts_at_release_and_switch_and_keeps_both_limits():
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    sc = rj.flat_compression(MESH, prot, switch=rj.Switch("time", time=7.0), ts=21)
    segs = sc.schedule.segments
    assert [(s.t0, s.t1) for s in segs] == [(0.0, 7.0), (7.0, 10.0), (10.0, 20.0)]
    assert [s.kappa for s in segs] == [1.0, -1.0, -1.0]
    assert segs[0].kinks == (5.0,) and segs[1].kinks == () and segs[2].kinks == ()
    # the plate is active before the release only
    plate = [c.name for c in sc.constraints].index("plate")
    assert [plate in s.cset.active for s in segs] == [True, True, False]
    # save times: the switch time once (the state is continuous there), the release twice
    ts = np.concatenate([s.ts for s in segs])
    assert np.array_equal(ts, sc.ts)
    assert np.sum(ts == 7.0) == 1 and np.sum(ts == 10.0) == 2
    assert np.all(np.diff(ts) >= 0) and ts[0] == 0.0 and ts[-1] == 20.0
    # the default switch is the release
    sc2 = rj.flat_compression(MESH, prot, switch=rj.Switch("time"))
    assert [s.kappa for s in sc2.schedule.segments] == [1.0, -1.0]
    # replace() keeps the mesh work and rebuilds only what changed
    sc3 = sc.replace(rtol=1e-8)
    assert sc3.discretisation is sc.discretisation and sc3.schedule is sc.schedule
    assert sc3.options.rtol == sc3.options.atol == 1e-8
    sc4 = sc.replace(ts=11)
    assert sc4.discretisation is sc.discretisation and len(sc4.ts) < len(sc.ts)


@pytest.mark.parametrize(
    "fn, root",
    [
        (lambda t, _: jnp.cos(t) - 0.5, np.pi / 3),
        # a minimum over pairs with a kink between them (what chattering contact gives)
        (lambda t, _: jnp.minimum(2.0 - t, 3.0 * (1.5 - t)), 1.5),  # kink at 1.25, before the root
    ],
    ids=["smooth", "kinked-min"],
)
def test_event_bisection_locates_falling_roots(fn, root):
    solver = StepBisection(rtol=0.0, atol=1e-10, flip=True)
    sol = optx.root_find(fn, solver, 1.0, options={"lower": 0.0, "upper": 2.0}, throw=True)
    assert abs(float(sol.value) - root) <= 1e-10
    assert int(sol.stats["num_steps"]) <= 40  # halves the bracket each step: log2(2 / 1e-10) = 34.2


@pytest.mark.parametrize("mass", ["lumped", "consistent"])
def test_resolvent_of_a_3d_coulomb_slide_with_its_damper(mass):
    """A dynamic 3D segment in which the top nodes of a box slide on a Coulomb plate
    (μ = 0.3, directions at random in the plane): the friction row operation and the
    damper of the linearised direction (nonsymmetric, coupling each node's two
    tangential dofs) are in the vector field and in its resolvent alike."""
    from rheojax.sim import halfspace

    block = rj.mesh.box(0.01, 0.01, 0.005, 2, 2, 1)
    plate = halfspace("plate", (0.0, 0.0, 0.005), (0.0, 0.0, -1.0), friction=0.3)
    mode = rj.Dynamic(mass=mass)
    sc = rj.Scenario.build(
        block, [rj.fixed("base", block.node_set("bottom"), [0, 1, 2])], 1.0, mode=mode, instruments=[plate]
    )
    ops = operators(rj.Material.preset("clay"), sc)
    loop = EventLoop(ops, mode.prepare(ops), sc, mode.adjoint(), True)
    st = sc.schedule.contact
    P = len(st.cand_nodes)
    top = set(block.node_set("top").tolist())
    active = np.array([int(n) in top for n in st.cand_nodes])
    phi = np.asarray(jax.random.uniform(jax.random.PRNGKey(3), (P,), minval=0.0, maxval=2 * np.pi))
    sdir = np.stack([np.cos(phi), np.sin(phi), np.zeros(P)], axis=1)
    pairs = dataclasses.replace(
        PairState.start(active, np.zeros(P, int), 3),
        slip=jnp.where(active, Slip.SLIDE, Slip.STICK),  # every active pair slides
        sdir=jnp.asarray(sdir),
        sdamp=jnp.where(active, 50.0, 0.0),  # ζ (N s/m)
    )
    term, _ = loop.term(pairs, jnp.asarray(1.0), 0.0)
    assert term.damp is not None and float(jnp.abs(term.damp.off).max()) > 0
    _check_resolvent(term, mode.initial_state(ops), 0.3, 0.05)
