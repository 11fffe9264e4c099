"""Contact with rigid instruments: equivalence with prescribed plates, no penetration
and no pulling, event location, gravity on a contact floor, switching direction,
gradients through contact-switched simulations."""

import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import at_small_strain, instrument_file, rel_err

import rheojax as rj
from rheojax.estimate import _analytic as an
from rheojax.sim import halfplane, rectangle_instrument, square

ROOT = Path(__file__).resolve().parents[1]

BODY = rj.Body(thickness=0.03, density=1000.0)
MESH = rj.mesh.rectangle(0.03, 0.015, 12, 6)


def _plate_instrument(traj2, friction):
    return rectangle_instrument("plate", (0.015, 0.015 + 0.005), 0.06, 0.01, trajectory=traj2, friction=friction)


def _plate_scenario(traj2, end, friction="frictionless", **kw):
    """MESH on a fixed bottom under the wide plate instrument moving along ``traj2``."""
    return rj.Scenario.build(
        MESH,
        [rj.fixed("bottom", MESH.node_set("bottom"))],
        end,
        body=BODY,
        instruments=[_plate_instrument(traj2, friction)],
        **kw,
    )


@pytest.mark.parametrize(
    "friction, plate, mode",
    [
        ("frictionless", "slip", rj.QuasiStatic()),
        # fast tier for sticking: the slanted-faces test; for dynamic contact: the contact floor
        pytest.param("stick", "stick", rj.QuasiStatic(), marks=pytest.mark.slow),
        pytest.param("frictionless", "slip", rj.Dynamic(), marks=pytest.mark.slow),
        pytest.param("stick", "stick", rj.Dynamic(), marks=pytest.mark.slow),
    ],
)
def test_wide_instrument_equals_prescribed_plate(friction, plate, mode):
    """A flat sample pushed by a wide instrument through contact: same force and shape
    as the prescribed-plate constraint (≤ 1e-3; in fact ~1e-6)."""
    mat = rj.Material.preset("clay")
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 10.0, release=False)
    ts = np.linspace(0, 10, 21)
    ref = rj.simulate(
        mat, rj.flat_compression(MESH, prot, body=BODY, plate=plate, switch=rj.Switch("none"), ts=ts, mode=mode)
    )
    traj = rj.Trajectory([0.0, 5.0], [[0.0, 0.0], [0.0, -5e-3]])
    sc = _plate_scenario(traj, 10.0, friction, mode=mode, ts=ts)
    res = rj.simulate(mat, sc)
    t = np.asarray(res.ts)
    sel = t > (0.1 if isinstance(mode, rj.Dynamic) else -1)
    assert rel_err(res.force[sel], ref.force[sel]) <= 1e-3
    assert rel_err(res.u, ref.u, ref=5e-3) <= 1e-3
    assert int(res.n_events) == 0  # in contact from t = 0 to the end


@pytest.fixture(scope="module")
def semicircle():
    m = rj.mesh.semicircle(0.04, 6)
    traj = rj.Trajectory([0, 4, 8, 12, 16], [[0, 0], [0, -0.025], [0, -0.025], [0, 0], [0, 0]])
    inst = square("square", (0.0, 0.0405 + 0.05), 0.1, trajectory=traj)
    out = {}
    for sw in ("contact-loss", "separation-onset", "none"):
        sc = rj.Scenario.build(
            m,
            [rj.fixed("floor", m.node_set("bottom"))],
            16.0,
            body=rj.Body(thickness=0.03, density=1200.0),
            instruments=[inst],
            switch=rj.Switch(sw, instrument="square") if sw != "none" else rj.Switch("none"),
            ts=161,
        )
        out[sw] = (sc, rj.simulate(rj.Material.preset("sweets"), sc))
    return m, inst, out


def test_no_penetration_no_pulling(semicircle):
    m, inst, out = semicircle
    sc, res = out["contact-loss"]
    x = m.nodes[None] + np.asarray(res.u)
    face = 0.0405 + inst.offset_np(np.asarray(res.ts))[:, 1]
    penetration = np.max(x[:, :, 1] - face[:, None])
    assert penetration <= sc.schedule.contact.eps_g  # the stated tolerance (1e-6 of the 25 mm stroke)
    F = np.asarray(res.instrument_forces)
    assert F.min() >= -1e-8 and F.max() > 30  # contact forces only push
    lam_y = np.asarray(res.lam)[:, :, 1]
    top_side = m.nodes[:, 1] > 1e-9  # nodes that can touch the square (not the floor)
    assert lam_y[:, top_side].max() <= 1e-8  # the square only ever pushes down on them
    assert int(res.n_events) > 5 and not np.isnan(float(res.contact_lost[0]))


def test_switching_leaves_more_residual_deformation(semicircle):
    m, _, out = semicircle
    top = m.node_set("top")[0]
    sag = {k: -float(np.asarray(r.u)[-1, top, 1]) for k, (_, r) in out.items()}
    assert sag["contact-loss"] > 1.5 * sag["none"] > 0
    sw, _ = out["contact-loss"]
    r_sw = out["contact-loss"][1]
    assert float(r_sw.switch_time) == pytest.approx(float(r_sw.contact_lost[0]))
    assert np.isnan(float(out["none"][1].switch_time))


def _in_contact(res, m):
    """Number of nodes the square pushes on (a downward multiplier) at each save time."""
    top_side = m.nodes[:, 1] > 1e-9
    return np.sum(np.asarray(res.lam)[:, top_side, 1] < -1e-9, axis=1)


def test_separation_onset_switches_at_the_first_separation(semicircle):
    """Criterion "separation-onset": κ switches when the first node in contact with the
    square lets go (here as the square starts back), not when the last one does; the
    body then recovers faster and loses contact earlier than without switching."""
    m, _, out = semicircle
    r_on, r_loss, r_none = (out[k][1] for k in ("separation-onset", "contact-loss", "none"))
    ts = np.asarray(r_on.ts)
    t_on, t_lost_on = float(r_on.switch_time), float(r_on.contact_lost[0])
    t_lost_none = float(r_none.contact_lost[0])
    assert 8.0 < t_on < t_lost_on < t_lost_none  # starts back at 8 s
    assert float(r_loss.switch_time) == pytest.approx(float(r_loss.contact_lost[0]))
    # up to the switch the run is the unswitched one; in that run the number of nodes in
    # contact first falls between the save times around t_on (the active set shrinks)
    before = ts < t_on
    assert np.allclose(np.asarray(r_on.u)[before], np.asarray(r_none.u)[before], rtol=0, atol=1e-9)
    n = _in_contact(r_none, m)
    k_fall = int(np.flatnonzero(np.diff(n) < 0)[0]) + 1
    assert ts[k_fall - 1] < t_on <= ts[k_fall]
    assert n[k_fall] > 0  # still touching: an onset, not the loss
    # the switch leaves more of the deformation in place than no switch (deformation set)
    top = m.node_set("top")[0]
    assert -float(np.asarray(r_on.u)[-1, top, 1]) > 1.5 * -float(np.asarray(r_none.u)[-1, top, 1])


def test_separation_onset_after_ignores_earlier_separations(semicircle):
    m, inst, out = semicircle
    sc0, r_on = out["separation-onset"]
    t_on = float(r_on.switch_time)
    later = sc0.replace(switch=rj.Switch("separation-onset", instrument="square", after=t_on + 0.3))
    r = rj.simulate(rj.Material.preset("sweets"), later)
    t_sw = float(r.switch_time)
    assert t_sw >= t_on + 0.3 and t_sw <= float(r.contact_lost[0])


def test_separation_onset_of_a_prescribed_plate_is_its_release(flat_mesh, body, protocol):
    """A prescribed plate lets go of every node at once: onset = loss = the release; the
    scenario file takes the criterion by name."""
    from rheojax.io import parse_scenario

    sc = rj.flat_compression(flat_mesh, protocol, body=body, switch=rj.Switch("separation-onset"))
    assert sc.switch_time == protocol.release_time
    doc = tomllib.loads((ROOT / "examples" / "semicircle_square.toml").read_text())
    assert doc["switch"]["criterion"] == "separation-onset"
    doc["switch"]["after"] = 2.0
    sf = parse_scenario(doc, ROOT / "examples")
    assert sf.scenario.switch == rj.Switch("separation-onset", instrument="square", after=2.0)
    with pytest.raises(rj.ScenarioError, match="after applies to criteria 'contact-loss' and 'separation-onset'"):
        rj.Switch("time", after=1.0)


def test_contact_loss_event_located():
    """Retracting plate over a flat sample (frictionless contact = slip plate): contact
    is lost when the analytic plate force (Eq. 5-6 generalised) returns to zero."""
    mat = rj.Material(0.3, [3e4, 6e4], [3e5, 1.2e5], [1e5, 2e4])
    d = 2e-3
    traj = rj.Trajectory([0.0, 2.0, 6.0], [[0.0, 0.0], [0.0, -d], [0.0, d]])
    sc = _plate_scenario(traj, 6.0, ts=61, rtol=1e-8, switch=rj.Switch("contact-loss", instrument="plate"))
    res = rj.simulate(mat, sc)
    t_loss = float(res.contact_lost[0])
    # the same plate as a prescribed (slip) constraint: the analytic force and its root
    plate = rj.prescribed("plate", MESH.node_set("top"), rj.Trajectory([0.0, 2.0, 6.0], [0.0, -d, d]), axis=1)
    sc_p = rj.Scenario.build(MESH, [rj.fixed("bottom", MESH.node_set("bottom")), plate], 6.0, body=BODY)
    geo = an.geometry_factor(sc_p, mat.poisson)
    tt = np.linspace(2.0, 6.0, 400001)
    F = np.asarray(an.plate_force(mat, geo, plate.trajectory, tt, 6.0))
    k = np.flatnonzero((F[:-1] > 0) & (F[1:] <= 0))[0]
    t_exact = tt[k] - F[k] * (tt[k + 1] - tt[k]) / (F[k + 1] - F[k])
    assert 2.0 < t_exact < 4.0  # the body lags the plate: loss before the plate is back
    assert abs(t_loss - t_exact) <= 1e-4
    assert float(res.switch_time) == pytest.approx(t_loss)


def test_gravity_on_a_contact_floor_equals_weight():
    m = rj.mesh.rectangle(0.03, 0.015, 8, 4)
    floor = halfplane("floor", (0.0, 0.0), (0.0, 1.0), friction="stick")
    g = 9.81
    sc = rj.Scenario.build(
        m,
        [],
        1.5,
        body=rj.Body(thickness=0.03, density=1000.0, gravity=g),
        mode=rj.Dynamic(damping=1e-3),
        instruments=[floor],
        ts=31,
    )
    res = rj.simulate(rj.Material.preset("clay"), sc)
    weight = 1000.0 * 0.03 * 0.03 * 0.015 * g
    assert float(res.instrument_forces[-1, 0]) == pytest.approx(weight, rel=1e-6)
    assert float(np.asarray(res.reaction("floor"))[-1, 1]) == pytest.approx(weight, rel=1e-6)


def test_gradient_through_contact_switched_simulation(semicircle):
    m, inst, out = semicircle
    sc = out["contact-loss"][0].replace(rtol=1e-9, ts=np.linspace(0, 16, 17))
    base = rj.Material.preset("sweets")
    top = m.node_set("top")[0]

    def loss(log_e):
        mat = rj.Material(base.poisson, jnp.exp(log_e), base.c, base.alpha)
        r = rj.simulate(mat, sc)
        return jnp.sum(r.force**2) * 1e-3 + 1e4 * r.u[-1, top, 1] ** 2

    x = jnp.log(base.E)
    g = np.asarray(jax.jit(jax.grad(loss))(x))
    f = jax.jit(loss)
    h = 1e-5
    for i in range(2):
        e = jnp.zeros(2).at[i].set(h)
        fd = (f(x + e) - f(x - e)) / (2 * h)
        assert abs(fd - g[i]) <= 1e-4 * np.abs(g).max() + 1e-9, (i, fd, g[i])


# fast tier: test_gravity_on_a_contact_floor_equals_weight (dynamic contact), test_3d.py's contact events
@pytest.mark.slow
def test_dropped_disk_between_two_instruments_bounces_lands_and_switches_on_release(tmp_path):
    """The disk example in small: free fall onto a lower instrument (chatter: many
    events), an upper one that strikes, stops at a kink of its trajectory (an event on
    the last step before a kink used to start a zero-length step: NaN), holds and
    returns. Contact losses before ``after`` must not switch; the floor carries the
    weight at the end."""
    from rheojax.io import load_scenario

    text = (ROOT / "examples" / "disk_two_instruments.toml").read_text()
    text = text.replace("n_save = 201", "n_save = 51")  # the example mesh: its run hit the kink
    # at small strain: the switching is the point (the example runs finite strain)
    text = at_small_strain(text)
    results = {}
    for crit in ("contact-loss", "none"):
        t = (
            text
            if crit != "none"
            else text.replace('criterion = "contact-loss"', 'criterion = "none"').replace(
                'instrument = "upper"\nafter = 3.0', ""
            )
        )
        (tmp_path / "d.toml").write_text(t)
        sf = load_scenario(tmp_path / "d.toml")
        res = rj.simulate(sf.material, sf.scenario)
        F = np.asarray(res.instrument_forces)
        assert np.all(np.isfinite(F)) and np.all(np.isfinite(np.asarray(res.u)))
        assert int(res.n_events) > 10
        results[crit] = res
    sw, no = results["contact-loss"], results["none"]
    lost_upper = float(np.asarray(sw.contact_lost)[1])
    assert 5.0 < lost_upper < 7.0  # while the upper instrument moves back up
    assert float(sw.switch_time) == pytest.approx(lost_upper, abs=1e-12)
    assert np.isnan(float(no.switch_time))
    mesh = sf.scenario.mesh
    weight = 1200.0 * 0.03 * 9.81 * float(np.sum(mesh.volumes))
    assert rel_err(np.asarray(sw.instrument_forces)[-1, 0], weight) < 1e-3
    # t = 3 s is a kink of the upper trajectory: the saved state there is the pressed body
    k = int(np.argmin(np.abs(np.asarray(sw.ts) - 3.0)))
    assert float(np.asarray(sw.instrument_forces)[k, 1]) > 1.0
    top = int(np.argmax(mesh.nodes[:, 1]))
    assert float(sw.u[-1, top, 1]) < float(no.u[-1, top, 1]) < 0  # more residual with the switch


def test_switch_after_is_validated():
    with pytest.raises(
        rj.ScenarioError, match=r"switch.after applies to criteria 'contact-loss' and 'separation-onset' only"
    ):
        rj.Switch("time", 1.0, after=2.0)
    with pytest.raises(rj.ScenarioError, match=r"switch.after must be a finite time >= 0"):
        rj.Switch("contact-loss", after=-1.0)


def _rotated(phi):
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


# stick: fast tier for sticking on slanted faces: test_3d's sticking contact made during the run
# (any face: every component held) and test_polygon_instrument_in_scenario_files
@pytest.mark.parametrize("friction", [pytest.param("stick", marks=pytest.mark.slow), "frictionless"])
def test_contact_on_slanted_faces_is_rotation_invariant(friction):
    """The flat sample pressed by a plate that touches it mid-run (and lifts off again),
    with mesh, instrument and stroke all rotated by 30°, gives the unrotated run's
    displacements rotated by 30° and the same normal force (≤ 1e-6); no penetration
    beyond ε_g, no pulling. Sticking holds every component, so it needs nothing special;
    frictionless contact on the slanted face runs in rotated nodal frames
    (rheojax.fe._frames), the unrotated run in the global frame."""
    from rheojax.sim import polygon_instrument

    mat = rj.Material.preset("clay")
    R = _rotated(np.deg2rad(30.0))
    times = [0.0, 2.5, 4.0, 6.0]
    stroke = np.array([[0.0, 0.0], [0.0, -2.5e-3], [0.0, -2.5e-3], [0.0, 0.0]])  # touches at 0.5 s
    verts = np.array([[-0.015, 0.0155], [0.045, 0.0155], [0.045, 0.0255], [-0.015, 0.0255]])

    def run(Rm):
        mesh = rj.mesh.Mesh(MESH.nodes @ Rm.T, MESH.elements, MESH.node_sets)
        inst = polygon_instrument(
            "plate", verts @ Rm.T, trajectory=rj.Trajectory(times, stroke @ Rm.T), friction=friction
        )
        sc = rj.Scenario.build(
            mesh, [rj.fixed("bottom", mesh.node_set("bottom"))], 6.0, body=BODY, instruments=[inst], ts=25, rtol=1e-8
        )
        return mesh, inst, sc, rj.simulate(mat, sc)

    _, ref_inst, _, ref = run(np.eye(2))
    mesh, inst, sc, res = run(R)
    assert inst.needs_frames == (friction == "frictionless") and not ref_inst.needs_frames
    u_back = np.asarray(res.u) @ R  # rows: R^T u
    assert rel_err(u_back, ref.u) <= 1e-6
    F, F_ref = np.asarray(res.instrument_forces)[:, 0], np.asarray(ref.instrument_forces)[:, 0]
    assert F_ref.max() > 1.0 and rel_err(F, F_ref) <= 1e-6
    # the reaction vector (global components) is the unrotated one rotated
    assert rel_err(np.asarray(res.reaction("plate")), np.asarray(ref.reaction("plate")) @ R.T) <= 1e-6
    assert F.min() >= -1e-8  # only pushes
    assert not np.isnan(float(res.contact_lost[0]))  # lifted off again
    # no node inside the instrument by more than the stated tolerance
    x = mesh.nodes[None] + np.asarray(res.u)
    gaps = np.stack([np.asarray(inst.gap(jnp.asarray(x[k]), float(t))[0]) for k, t in enumerate(np.asarray(res.ts))])
    assert gaps.min() >= -sc.schedule.contact.eps_g - 1e-12


@pytest.mark.slow  # fast tier: test_gradient_through_contact_switched_simulation (the event loop's gradient)
def test_gradient_through_a_slanted_frictionless_contact_matches_differences():
    """d(Σ force²)/dE1 through a QS run whose plate, turned by 0.5 rad, touches the body
    mid-run on a slanted frictionless face (nodal frames) against central differences
    (≤ 1e-6 relative)."""
    from rheojax.sim import polygon_instrument

    R = _rotated(0.5)
    m0 = rj.mesh.rectangle(0.03, 0.015, 4, 2)
    mesh = rj.mesh.Mesh(m0.nodes @ R.T, m0.elements, m0.node_sets)
    verts = np.array([[-0.015, 0.0155], [0.045, 0.0155], [0.045, 0.0255], [-0.015, 0.0255]]) @ R.T
    stroke = np.array([[0.0, 0.0], [0.0, -2.5e-3], [0.0, -2.5e-3]]) @ R.T
    inst = polygon_instrument(
        "plate", verts, trajectory=rj.Trajectory([0.0, 2.5, 4.0], stroke), friction="frictionless"
    )
    sc = rj.Scenario.build(
        mesh, [rj.fixed("bottom", mesh.node_set("bottom"))], 4.0, body=BODY, instruments=[inst], ts=9, rtol=1e-9
    )
    base = rj.Material.preset("clay")

    def loss(e1):
        m = rj.Material(base.poisson, jnp.stack([e1, base.E[1]]), base.c, base.alpha)
        return jnp.sum(rj.simulate(m, sc).force ** 2)

    e = float(base.E[0])
    g = float(jax.jit(jax.grad(loss))(e))
    h = 1e-4 * e
    fd = float((loss(e + h) - loss(e - h)) / (2 * h))
    assert g == pytest.approx(fd, rel=1e-6) and abs(g) > 0


@pytest.mark.parametrize("mass", ["lumped", pytest.param("consistent", marks=pytest.mark.slow)])
def test_a_block_on_a_frictionless_slope_slides_at_g_sin_theta(mass):
    """Dynamic mode: a block resting on a frictionless floor tilted by θ = 20° under
    gravity. The contact force is normal to the floor, so the centre of mass slides down
    the slope at exactly g sin θ, -½ g sin θ t² (≤ 1e-6 relative), stays on it (normal
    motion: the elastic settling, ~1e-6 of the slide), and the floor carries W cos θ.
    The same problem rotated so that the floor is horizontal (gravity tilted instead, no
    nodal frames) gives the same motion rotated back (≤ 1e-6) and the same floor force."""
    th, g, T = np.deg2rad(20.0), 9.81, 0.2
    R = _rotated(th)
    block = rj.mesh.rectangle(0.01, 0.005, 4, 2)
    mat = rj.Material.preset("clay")

    def run(slanted):
        mesh = rj.mesh.Mesh(block.nodes @ R.T, block.elements, block.node_sets) if slanted else block
        normal, grav = (R @ [0.0, 1.0], (0.0, -g)) if slanted else ((0.0, 1.0), tuple(R.T @ [0.0, -g]))
        floor = halfplane("floor", (0.0, 0.0), normal, friction="frictionless")
        sc = rj.Scenario.build(
            mesh,
            [],
            T,
            body=rj.Body(thickness=0.01, density=1000.0, gravity=grav),
            mode=rj.Dynamic(damping=1e-3, mass=mass),
            instruments=[floor],
            ts=21,
            rtol=1e-8,
        )
        return sc, rj.simulate(mat, sc)

    sc, res = run(True)
    _, ref = run(False)
    u, ts = np.asarray(res.u), np.asarray(res.ts)
    m = sc.discretisation.asm.mass_lumped.reshape(-1, 2)[:, 0]  # nodal masses (equal per component)
    u_cm = np.einsum("n,tnd->td", m, u) / m.sum()
    slide = -0.5 * g * np.sin(th) * ts**2
    assert rel_err(u_cm @ (R @ [1.0, 0.0]), slide) <= 1e-6
    assert np.abs(u_cm @ (R @ [0.0, 1.0])).max() <= 1e-4 * np.abs(slide).max()
    weight = 1000.0 * 0.01 * 0.005 * 0.01 * g
    F = np.asarray(res.instrument_forces)[:, 0]
    assert F[-1] == pytest.approx(weight * np.cos(th), rel=1e-6)
    assert rel_err(u @ R, ref.u) <= 1e-6
    assert np.abs(F - np.asarray(ref.instrument_forces)[:, 0]).max() <= 1e-6 * weight


def test_polygon_instrument_in_scenario_files(tmp_path):
    """``shape = "polygon"`` with ``vertices``: a sticking or frictionless wedge parses
    (either vertex orientation); bad vertices and a non-convex polygon are reported
    with the file and the key, and so is a frictionless slanted face under finite
    kinematics."""
    from rheojax.io import load_scenario

    base = instrument_file(
        """shape = "rectangle"
width = 0.03
height = 0.015
nx = 6
ny = 3""",
        """name = "wedge"
shape = "polygon"
vertices = VERTS
friction = "FRICTION"
times = [0.0, 2.0]
y = [0.0, -0.002]""",
        2.0,
    )
    wedge = "[[0.015, 0.0155], [0.03, 0.03], [0.0, 0.03]]"

    def load(verts, friction="stick"):
        p = tmp_path / "s.toml"
        p.write_text(base.replace("VERTS", verts).replace("FRICTION", friction))
        return load_scenario(p)

    sf = load(wedge)
    inst = sf.scenario.instruments[0]
    assert inst.name == "wedge" and len(inst.faces_n) == 3
    assert np.allclose(np.linalg.norm(inst.faces_n, axis=1), 1.0)
    g = np.asarray(inst.gap(jnp.array([[0.015, 0.0155], [0.015, 0.0145], [0.015, 0.02]]), 0.0)[0])
    assert abs(g[0]) < 1e-15 and g[1] > 0 > g[2]  # on the tip, below it, inside
    assert np.allclose(
        load("[[0.0, 0.03], [0.03, 0.03], [0.015, 0.0155]]").scenario.instruments[0].faces_c.sum(), inst.faces_c.sum()
    )
    for verts, friction, msg in [
        ("[[0.0, 0.0], [1.0, 0.0]]", "stick", r"instrument\[0\].vertices: must be at least three"),
        ('"abc"', "stick", r"instrument\[0\].vertices"),
        ("[[0, 0], [2, 0], [1, 0.2], [1, 1]]", "stick", r"instrument\[0\]: .*must be convex"),
    ]:
        with pytest.raises(rj.ScenarioError, match=msg):
            load(verts, friction)
    # a frictionless wedge loads (its contacts will rotate nodal frames), except with
    # finite kinematics, where frames are not implemented
    assert load(wedge, "frictionless").scenario.instruments[0].needs_frames
    p = tmp_path / "f.toml"
    p.write_text(
        base.replace("VERTS", wedge)
        .replace("FRICTION", "frictionless")
        .replace("[body]\n", '[body]\nkinematics = "finite"\n')
    )
    with pytest.raises(rj.ScenarioError, match="slanted faces .* small strain only"):
        load_scenario(p)


@pytest.mark.parametrize("mode", [rj.QuasiStatic(), pytest.param(rj.Dynamic(), marks=pytest.mark.slow)])
def test_many_save_times_record_the_same_solution(mode):  # the saving is mode-free: [dyn] slow
    """A contact run saves at most events.SAVE_WINDOW states per segment and ends the
    segment after them: with 4x as many save times (three windows and more) the forces
    and displacements at the common times equal those of the coarse run (one window) to
    the solver's tolerance, and every row is recorded (finite, not the initial zeros)."""
    from rheojax.sim._events import SAVE_WINDOW

    mat = rj.Material.preset("clay")
    traj = rj.Trajectory([0.0, 2.0, 4.0], [[0.0, 0.0], [0.0, -1e-3], [0.0, -5e-4]])

    def run(n):
        return rj.simulate(mat, _plate_scenario(traj, 4.0, mode=mode, ts=n, rtol=1e-8))

    coarse, fine = run(25), run(97)
    assert 97 > 3 * SAVE_WINDOW
    F = np.asarray(fine.force)
    assert np.all(np.isfinite(F)) and np.all(np.abs(F[1:]) > 0)
    assert np.allclose(np.asarray(fine.ts)[::4], np.asarray(coarse.ts))
    assert rel_err(F[::4], coarse.force) <= 1e-6
    assert rel_err(np.asarray(fine.u)[::4], coarse.u) <= 1e-6


def test_a_sticking_square_lets_the_semicircle_go_without_chatter():
    """The semicircle under a sticking square (dynamic): as the square retracts, nodes
    are released where they pull while the constraint's integration error leaves them
    penetrating the face by more than ε_g. Such a node must not be activated again at
    the same instant (and released again, without end); its activation is measured
    from its gap at the release. The run ends with
    few events and loses contact when the quasi-static run does, up to inertia."""
    m = rj.mesh.semicircle(0.04, 6)
    traj = rj.Trajectory([0, 4, 8, 12, 16], [[0, 0], [0, -0.025], [0, -0.025], [0, 0], [0, 0]])
    inst = square("square", (0.0, 0.0405 + 0.05), 0.1, trajectory=traj, friction="stick")
    lost = {}
    for mode in (rj.Dynamic(), rj.QuasiStatic()):
        sc = rj.Scenario.build(
            m,
            [rj.fixed("floor", m.node_set("bottom"))],
            16.0,
            body=rj.Body(thickness=0.03, density=1200.0),
            instruments=[inst],
            ts=33,
            mode=mode,
            rtol=1e-5,
        )
        res = rj.simulate(rj.Material.preset("sweets"), sc)
        assert not bool(res.out_of_events) and int(res.n_events) < 40
        lost[mode.name] = float(res.contact_lost[0])
    assert 8.0 < lost["dynamic"] < 12.0
    assert abs(lost["dynamic"] - lost["quasi-static"]) <= 0.05
