"""Coulomb friction (``friction = μ``): stick inside the cone, slide outside, events at
the transitions; checked against closed forms (a block on a slope, a pushed block's
plateau) and against the frictionless and sticking contacts it must tend to."""

import numpy as np
import pytest
from conftest import instrument_file, rel_err

import rheojax as rj
from rheojax.io import ScenarioError
from rheojax.sim import Trajectory, halfplane
from rheojax.sim._modes import mode_from_name

G = 9.81
THETA = np.deg2rad(20.0)  # tan θ = 0.364


def _rotated(phi):
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


def _slope_run(mu, slanted=True):
    """A 10 x 5 mm clay block resting on a floor tilted by θ (dynamic, gravity): the
    floor slanted (contacts in nodal frames), or horizontal with gravity tilted."""
    R = _rotated(THETA)
    block = rj.mesh.rectangle(0.01, 0.005, 4, 2)
    mesh = rj.mesh.Mesh(block.nodes @ R.T, block.elements, block.node_sets) if slanted else block
    normal, grav = (R @ [0.0, 1.0], (0.0, -G)) if slanted else ((0.0, 1.0), tuple(R.T @ [0.0, -G]))
    floor = halfplane("floor", (0.0, 0.0), normal, friction=mu)
    sc = rj.Scenario.build(
        mesh,
        [],
        0.2,
        body=rj.Body(thickness=0.01, density=1000.0, gravity=grav),
        mode=rj.Dynamic(damping=1e-3),
        instruments=[floor],
        ts=21,
        rtol=1e-8,
    )
    res = rj.simulate(rj.Material.preset("clay"), sc)
    m = sc.discretisation.asm.mass_lumped.reshape(-1, 2)[:, 0]
    u_cm = np.einsum("n,tnd->td", m, np.asarray(res.u)) / m.sum()
    frame = R if slanted else np.eye(2)  # columns: along the slope, normal to it
    return res, u_cm @ frame, np.asarray(res.reaction("floor")) @ frame


@pytest.mark.parametrize("mu", [0.2, 0.6])
def test_a_block_on_a_coulomb_slope(mu):
    """θ = 20°. With μ < tan θ the block slides and its centre of mass accelerates at
    g (sin θ - μ cos θ) once sliding (fit over the second half: ≤ 1e-6 relative), the floor's tangential force being μ
    times its normal force W cos θ. With μ > tan θ it stays: the centre moves by the
    elastic settling only (< 1 µm against 30 mm of sliding at μ = 0.2), and the floor
    carries the weight, tangentially W sin θ."""
    res, x, F = _slope_run(mu)
    ts = np.asarray(res.ts)
    W = 1000.0 * 0.01 * 0.005 * 0.01 * G
    assert F[-1, 1] == pytest.approx(W * np.cos(THETA), rel=1e-6)
    assert np.abs(x[:, 1]).max() <= 1e-6  # stays on the floor (settling: 0.5 µm)
    if mu < np.tan(THETA):
        assert int(res.n_events) >= 1  # the bottom nodes left the cone
        sel = ts >= 0.1
        accel = 2 * np.polyfit(ts[sel], x[sel, 0], 2)[0]
        assert accel == pytest.approx(-G * (np.sin(THETA) - mu * np.cos(THETA)), rel=1e-6)
        assert F[-1, 0] == pytest.approx(mu * F[-1, 1], rel=1e-6)  # friction up the slope
    else:
        assert int(res.n_events) == 0  # no node ever leaves the cone
        assert np.abs(x[:, 0]).max() <= 1e-6
        assert F[-1, 0] == pytest.approx(W * np.sin(THETA), rel=1e-6)


@pytest.mark.slow  # fast tier: test_a_block_on_a_coulomb_slope (slanted floor, nodal frames)
def test_a_coulomb_slope_equals_a_floor_under_tilted_gravity():
    """The sliding block on the slanted floor (frames) equals a horizontal floor under
    gravity tilted by θ (no frames), rotated back (≤ 1e-6)."""
    res, x, F = _slope_run(0.2, slanted=True)
    ref, x_ref, F_ref = _slope_run(0.2, slanted=False)
    assert rel_err(x, x_ref) <= 1e-6
    assert rel_err(F, F_ref) <= 1e-6


def _slope_run_3d(mu):
    """3D: a 10 x 10 x 5 mm clay box resting on a half-space tilted by θ about the axis
    (1, 1, 0)/√2 (every normal component nonzero: nodal frames), gravity -z."""
    from rheojax.sim import halfspace

    k = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    Q = np.eye(3) + np.sin(THETA) * Kx + (1 - np.cos(THETA)) * Kx @ Kx  # Rodrigues
    block = rj.mesh.box(0.01, 0.01, 0.005, 2, 2, 1)
    mesh = rj.mesh.Mesh(block.nodes @ Q.T, block.elements, block.node_sets)
    g = np.array([0.0, 0.0, -G])
    floor = halfspace("floor", (0.0, 0.0, 0.0), Q[:, 2], friction=mu)
    sc = rj.Scenario.build(
        mesh,
        [],
        0.1,
        body=rj.Body(density=1000.0, gravity=tuple(g)),
        mode=rj.Dynamic(damping=1e-3),
        instruments=[floor],
        ts=11,
        rtol=1e-8,
    )
    res = rj.simulate(rj.Material.preset("clay"), sc)
    m = sc.discretisation.asm.mass_lumped.reshape(-1, 3)[:, 0]
    u_cm = np.einsum("n,tnd->td", m, np.asarray(res.u)) / m.sum()
    n = Q[:, 2]
    down = g - (g @ n) * n
    down /= np.linalg.norm(down)
    side = np.cross(n, down)
    frame = np.stack([down, side, n], axis=1)  # downhill, across, normal
    return res, u_cm @ frame, np.asarray(res.reaction("floor")) @ frame


@pytest.mark.parametrize("mu", [0.2, pytest.param(0.6, marks=pytest.mark.slow)])  # 0.6: 2D covers staying
def test_a_box_on_a_coulomb_tilted_half_space(mu):
    """3D, θ = 20° about (1, 1, 0)/√2. μ = 0.2: the box slides downhill, its centre
    accelerating at g (sin θ - μ cos θ). A slide keeps its direction between events and
    turns where its velocity leaves a 1° cone, so the friction force errs in direction
    by < 1°: the bound on the acceleration's error is μ g cos θ (1 - cos 1°) / a = 1.8e-4
    (asserted ≤ 2e-4), on the sideways drift μ g cos θ sin 1° / a = 2e-2 of the slide
    (asserted), and friction = μ·normal to 2e-4.
    μ = 0.6: it stays (< 1 µm), the floor carrying the weight."""
    res, x, F = _slope_run_3d(mu)
    ts = np.asarray(res.ts)
    W = 1000.0 * 0.01 * 0.01 * 0.005 * G
    assert F[-1, 2] == pytest.approx(W * np.cos(THETA), rel=1e-6)
    assert np.abs(x[:, 2]).max() <= 1e-6
    if mu < np.tan(THETA):
        sel = ts >= 0.05
        accel = 2 * np.polyfit(ts[sel], x[sel, 0], 2)[0]
        assert accel == pytest.approx(G * (np.sin(THETA) - mu * np.cos(THETA)), rel=2e-4)
        assert np.abs(x[:, 1]).max() <= 2e-2 * np.abs(x[:, 0]).max()
        assert -F[-1, 0] == pytest.approx(mu * F[-1, 2], rel=2e-4)
    else:
        assert np.abs(x[:, :2]).max() <= 1e-6
        assert -F[-1, 0] == pytest.approx(W * np.sin(THETA), rel=1e-6)


def _push_scenario(friction, **options):
    """A 10 x 5 mm clay block on a fixed base, pressed 50 µm by a plate (0-1 s), which
    then moves 200 µm sideways (1-3 s); ``options`` go to Scenario.build."""
    W, H = 0.01, 0.005
    block = rj.mesh.rectangle(W, H, 4, 2)
    traj = Trajectory(np.array([0.0, 1.0, 3.0]), np.array([[0.0, 0.0], [0.0, -5e-5], [2e-4, -5e-5]]))
    plate = halfplane("plate", (0.0, H), (0.0, -1.0), trajectory=traj, friction=friction)
    return rj.Scenario.build(
        block, [rj.fixed("base", block.node_set("bottom"), [0, 1])], 3.0, instruments=[plate], **options
    )


def _push_run(friction, mode):
    """:func:`_push_scenario`, run in ``mode`` (31 saves, rtol 1e-8)."""
    sc = _push_scenario(friction, mode=mode, ts=31, rtol=1e-8, atol=1e-10)
    return sc, rj.simulate(rj.Material.preset("clay"), sc)


def test_a_pushed_block_plateaus_at_mu_times_the_normal_force():
    """Quasi-static. While pressed, the top corners slide outwards (their tangential
    force at the cone, |λ_t| = μ f_n) and the middle nodes stick; pushed sideways,
    every node of the top ends up sliding, and the plate's tangential force plateaus
    at μ times its normal force (≤ 1e-8), node by node too."""
    mu = 0.3
    sc, res = _push_run(mu, rj.QuasiStatic())
    top = sc.mesh.node_set("top")
    lam = np.asarray(res.lam)[:, top]  # (T, n_top, 2): forces on the body
    F = np.asarray(res.reaction("plate"))
    ts = np.asarray(res.ts)
    k1 = int(np.argmin(np.abs(ts - 1.0)))  # end of the press
    ratio1 = -lam[k1, :, 0] / lam[k1, :, 1]
    corners = np.isin(top, [top[np.argmin(sc.mesh.nodes[top, 0])], top[np.argmax(sc.mesh.nodes[top, 0])]])
    assert np.abs(np.abs(ratio1[corners]) - mu).max() <= 1e-8
    assert np.all(np.abs(ratio1[~corners]) < mu)  # inside the cone: sticking
    late = ts >= 2.0
    assert np.abs(-F[late, 0] / F[late, 1] - mu).max() <= 1e-8  # plateau; F_y < 0 presses
    assert np.abs(-lam[-1, :, 0] / lam[-1, :, 1] - mu).max() <= 1e-8
    assert F[k1 + 2, 0] > 0 and F[-1, 0] < 1.05 * mu * abs(F[-1, 1])  # builds up, then holds


@pytest.mark.slow  # fast tier: test_a_pushed_block_plateaus_at_mu_times_the_normal_force (QS)
def test_a_pushed_block_plateaus_in_dynamic_mode():
    """The same in the dynamic mode: the plateau at μ times the normal force."""
    mu = 0.3
    sc, res = _push_run(mu, rj.Dynamic())
    F = np.asarray(res.reaction("plate"))
    late = np.asarray(res.ts) >= 2.0
    assert np.abs(-F[late, 0] / F[late, 1] - mu).max() <= 1e-6


@pytest.mark.slow  # fast tier: the plateau test (QS) and the slope test (dynamic)
@pytest.mark.parametrize("mode", ["quasi-static", "dynamic"])
def test_coulomb_tends_to_frictionless_and_to_stick(mode):
    """μ = 0 equals the frictionless plate, μ = 1e-6 differs from it by O(μ), and μ = 1000
    equals the sticking plate (to the solver tolerance: ≤ 1e-7). Near μ = ∞ a top corner
    whose normal force vanishes leaves the cone with both slides running against their
    friction (no consistent Coulomb state) and is held, as the sticking plate holds it."""
    md = mode_from_name(mode)

    def cmp(a, b):
        ra, rb = np.asarray(a.reaction("plate")), np.asarray(b.reaction("plate"))
        return rel_err(a.u, b.u), rel_err(ra, rb)

    _, free = _push_run("frictionless", md)
    _, zero = _push_run(0.0, md)
    _, tiny = _push_run(1e-6, md)
    _, stick = _push_run("stick", md)
    _, huge = _push_run(1e3, md)
    assert max(cmp(zero, free)) <= 1e-7
    du, dF = cmp(tiny, free)
    assert 1e-7 < du <= 1e-4 and dF <= 1e-4  # O(μ): friction acts, weakly
    assert max(cmp(huge, stick)) <= 1e-7


# [dynamic] is slow: dynamic friction is covered by the 2D slope test, 3D sliding directions by [quasi-static]
@pytest.mark.parametrize("mode", ["quasi-static", pytest.param("dynamic", marks=pytest.mark.slow)])
def test_a_box_pushed_diagonally_by_a_coulomb_plate_3d(mode):
    """3D: a 10 x 10 x 5 mm box on a fixed base, pressed 50 µm by a plate with μ = 0.3,
    which then moves 200 µm along (1, 1)/√2.

    - At every save time and every top node, the contact force lies in the cone:
      |λ_t| ≤ μ f_n (quasi-static to 1e-9: the friction force is -μ f_n ŝ exactly;
      dynamic to 2e-4: the damper of the linearised direction adds a force across ŝ
      of at most tan 1° μ f_n, so |λ_t| ≤ μ f_n / cos 1°).
    - Pressed, the top nodes slide outwards at |λ_t| = μ f_n (the middle one sticks).
    - Pushed, every top node ends up sliding, its force along its velocity (within
      the 1° cone of the push), and the plate's
      tangential force points along the push at μ times its normal force:
      quasi-static ≤ 1e-7 from t = 1.5 s; dynamic ≤ 2e-4 (the 1° cone's bound, as for
      the slope) from t = 2 s, once the elastic shear has built up. The dynamic run
      needs the damper of the linearised friction direction: the light top nodes'
      velocity turns within microseconds of each frozen direction.
    """
    from rheojax.sim import halfspace

    block = rj.mesh.box(0.01, 0.01, 0.005, 2, 2, 1)
    d = np.array([1.0, 1.0]) / np.sqrt(2.0) * 2e-4
    traj = Trajectory(np.array([0.0, 1.0, 3.0]), np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -5e-5], [d[0], d[1], -5e-5]]))
    plate = halfspace("plate", (0.0, 0.0, 0.005), (0.0, 0.0, -1.0), trajectory=traj, friction=0.3)
    dyn = mode == "dynamic"
    sc = rj.Scenario.build(
        block,
        [rj.fixed("base", block.node_set("bottom"), [0, 1, 2])],
        3.0,
        mode=rj.Dynamic() if dyn else rj.QuasiStatic(),
        instruments=[plate],
        ts=31,
        rtol=1e-8,
        atol=1e-10,
    )
    res = rj.simulate(rj.Material.preset("clay"), sc)
    ts = np.asarray(res.ts)
    top = block.node_set("top")
    lam = np.asarray(res.lam)[:, top]  # (T, 9, 3)
    fn, lt = -lam[..., 2], np.linalg.norm(lam[..., :2], axis=-1)
    assert np.all(fn[1:] > 0)
    assert np.all(lt <= 0.3 * fn * (1.0 + (2e-4 if dyn else 1e-9)))
    pressed = (ts > 0.2) & (ts < 1.0)
    at_cone = np.abs(lt[pressed] / (0.3 * fn[pressed]) - 1.0) <= (2e-4 if dyn else 1e-9)
    assert at_cone.sum(axis=1).min() >= 7  # the middle node sticks; a corner may too
    F = np.asarray(res.reaction("plate"))
    late = ts >= (2.0 if dyn else 1.5)
    Ft, Fn = F[late, :2], -F[late, 2]
    tol = 2e-4 if dyn else 1e-7
    assert np.abs(np.linalg.norm(Ft, axis=1) / Fn - 0.3).max() <= tol * 0.3
    assert np.abs(Ft / np.linalg.norm(Ft, axis=1, keepdims=True) - d / np.linalg.norm(d)).max() <= tol
    node_dir = lam[late][..., :2] / lt[late][..., None]
    # each node's force follows its own sliding velocity (within the 1° cone), which
    # is the push's up to the body's creep
    assert np.abs(node_dir - d / np.linalg.norm(d)).max() <= np.sin(np.deg2rad(1.0))
    assert int(res.n_events) < 1000


def test_coulomb_friction_in_scenario_files_and_refusals(tmp_path):
    """``friction = 0.3`` in a scenario file is a Coulomb coefficient; a negative or
    non-number one and finite kinematics are refused with clear errors."""
    from rheojax.io import load_scenario
    from rheojax.sim import box_instrument

    text = instrument_file(
        """shape = "rectangle"
width = 0.01
height = 0.005
nx = 4
ny = 2""",
        """name = "plate"
shape = "halfplane"
point = [0.0, 0.005]
normal = [0.0, -1.0]
friction = FRICTION
times = [0.0, 1.0]
y = [0.0, -0.00005]""",
        1.0,
    )
    path = tmp_path / "s.toml"
    path.write_text(text.replace("FRICTION", "0.3"))
    sc = load_scenario(path)
    (plate,) = sc.scenario.instruments
    assert plate.coulomb and plate.mu == 0.3
    path.write_text(text.replace("FRICTION", "0.3").replace("[body]\n", '[body]\nkinematics = "finite"\n'))
    with pytest.raises(ScenarioError, match="Coulomb friction is implemented for small strain only"):
        load_scenario(path)
    path.write_text(text.replace("FRICTION", "-0.1"))
    with pytest.raises(ScenarioError, match="friction"):
        load_scenario(path)
    path.write_text(text.replace("FRICTION", '"sticky"'))
    with pytest.raises(ScenarioError, match="friction"):
        load_scenario(path)
    assert box_instrument("b", (0, 0, 0), (1, 1, 1), friction=0.3).coulomb  # 3D too
    with pytest.raises(ValueError, match="friction"):
        halfplane("p", (0, 0), (0, 1), friction=float("nan"))


def test_running_out_of_contact_events_is_an_error_not_zeros():
    """A contact run whose event budget (``max_events``) ends before the end time raises
    EventLimitError naming the time reached; the save times it never reached would
    otherwise be silent zeros."""
    from rheojax.sim import EventLimitError

    sc = _push_scenario(0.3, ts=31, max_events=2)
    with pytest.raises(EventLimitError, match=r"max_events = 2 .* t = [0-9.]+ s of 3 s"):
        rj.simulate(rj.Material.preset("clay"), sc)
    # a solve that runs out of steps is named as such (its segments run out after it)
    from rheojax.sim import StepLimitError

    sc = _push_scenario(0.3, ts=31, mode=rj.Dynamic(damping=0.0), max_steps=16, rtol=1e-10, atol=1e-12)
    with pytest.raises(StepLimitError, match="max_steps = 16"):
        rj.simulate(rj.Material.preset("clay"), sc)


@pytest.mark.extended  # ~2 min of compilation (reverse mode through stick, slide and release)
def test_gradient_through_sliding_coulomb_contact_equals_central_differences():
    """Reverse mode through a run in which the plate's contacts stick, slide and
    re-stick: the gradient of a force-and-shape loss with respect to the branch moduli
    is finite (the norms of zero tangential forces and velocities had an infinite
    derivative: NaN) and equals central differences (h = 1e-4) to 1e-5 relative. The
    slip velocities jump at the kinks of the plate's path (1 s, and its end at 3 s),
    which are segment bounds: located as events, a jump's root has no derivative and
    its implicit one is spurious."""
    import jax
    import jax.numpy as jnp

    sc = _push_scenario(0.3, ts=13, rtol=1e-9, atol=1e-12)
    base = rj.Material.preset("clay")
    top = sc.mesh.node_set("top")

    def loss(log_e):
        r = rj.simulate(rj.Material(base.poisson, jnp.exp(log_e), base.c, base.alpha), sc)
        return jnp.sum(r.reaction("plate")[:, 0] ** 2) * 1e-2 + 1e8 * jnp.sum(r.u[-1, top, 0] ** 2)

    x = jnp.log(base.E)
    g = np.asarray(jax.jit(jax.grad(loss))(x))
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 0.1)
    f = jax.jit(loss)
    h = 1e-4
    fd = np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(2)])
    assert np.abs(fd - g).max() <= 1e-5 * np.abs(g).max()
