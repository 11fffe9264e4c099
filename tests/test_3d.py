"""3D: tetrahedral meshes with the same physics, constraints, analytic model and
estimation."""

import numpy as np
import pytest
from conftest import instrument_file, rel_err

import rheojax as rj
from rheojax.estimate import _analytic as an
from rheojax.fe._assembly import assemble, element_matrices
from rheojax.sim import lame_factors


def rigid_modes_3d(nodes):
    x = nodes - nodes.mean(0)
    modes = []
    for k in range(3):
        m = np.zeros_like(x)
        m[:, k] = 1
        modes.append(m.ravel())
    for i, j in ((0, 1), (1, 2), (0, 2)):
        m = np.zeros_like(x)
        m[:, i], m[:, j] = -x[:, j], x[:, i]
        modes.append(m.ravel())
    return np.stack(modes, axis=1)


@pytest.mark.parametrize(
    "make", [lambda: rj.mesh.box(0.03, 0.02, 0.015, 3, 2, 2), lambda: rj.mesh.cylinder(0.02, 0.01, 2, 2)]
)
def test_rigid_null_space_is_six_dimensional(make):
    mesh = make()
    asm = assemble(mesh)
    K = asm.dense(asm.stiffness(*lame_factors(0.3)))
    assert np.allclose(K, K.T, atol=1e-14 * np.abs(K).max())
    ev = np.linalg.eigvalsh(K)
    assert ev.min() > -1e-10 * ev.max()
    assert np.sum(ev < 1e-9 * ev.max()) == 6
    assert np.abs(K @ rigid_modes_3d(mesh.nodes)).max() < 1e-10 * np.abs(K).max()


def test_meshes_conform_and_fill_their_volume():
    b = rj.mesh.box(0.03, 0.02, 0.015, 4, 3, 2)
    assert np.isclose(b.volumes.sum(), 0.03 * 0.02 * 0.015)
    assert len(b.boundary_facets()) == 4 * (4 * 3 + 4 * 2 + 3 * 2)  # conforming: no interior faces exposed
    c = rj.mesh.cylinder(0.02, 0.01, 3, 2)
    k = 18  # the outer ring of 3 rings: a regular 18-gon
    assert np.isclose(c.volumes.sum(), 0.5 * k * 0.02**2 * np.sin(2 * np.pi / k) * 0.01)
    n_tri = 6 * 3**2
    assert len(c.boundary_facets()) == 2 * n_tri + 2 * k * 2


def test_patch_test_3d():
    mesh = rj.mesh.cylinder(0.02, 0.015, 3, 3)
    asm = assemble(mesh)
    K = asm.dense(asm.stiffness(*lame_factors(0.27)))
    Fg = np.array([[1e-3, 4e-4, -2e-4], [-2e-4, -7e-4, 3e-4], [5e-4, 1e-4, 6e-4]])
    u_exact = (mesh.nodes @ Fg.T).ravel()
    b = mesh.boundary_nodes()
    c = (b[:, None] * 3 + np.arange(3)).ravel()
    f = np.setdiff1d(np.arange(asm.n_dof), c)
    assert len(f) > 10
    u = u_exact.copy()
    u[f] = np.linalg.solve(K[np.ix_(f, f)], -K[np.ix_(f, c)] @ u_exact[c])
    assert np.abs(u - u_exact).max() < 1e-9 * np.abs(u_exact).max()


def test_tet_element_matrices_from_energy():
    rng = np.random.default_rng(2)
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.01 + rng.normal(0, 1e-3, (4, 3))
    mesh = rj.Mesh.oriented(nodes, [[0, 1, 2, 3]])
    Jl, Jm, Mc, Ml = element_matrices(mesh, density=900.0)
    V = mesh.volumes[0]
    X = np.c_[mesh.nodes, np.ones(4)]
    for _ in range(3):
        ue = rng.normal(size=12)
        grad = np.linalg.solve(X, ue.reshape(4, 3))[:3].T
        eps = 0.5 * (grad + grad.T)
        assert np.isclose(ue @ Jl[0] @ ue, V * np.trace(eps) ** 2, rtol=1e-10)
        assert np.isclose(ue @ Jm[0] @ ue, V * 2 * np.sum(eps * eps), rtol=1e-10)  # D_μ = diag(2,2,2,1,1,1)
    assert np.isclose(Ml[0].sum(), 3 * 900.0 * V)


def test_3d_force_equals_eq_5_6():
    mesh = rj.mesh.box(0.03, 0.03, 0.015, 4, 4, 2)
    mat = rj.Material.preset("clay")
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 12.0)
    sc = rj.flat_compression(mesh, prot, ts=61)
    res = rj.simulate(mat, sc)
    G = an.geometry_factor(sc, mat.poisson).G
    ts = np.asarray(res.ts)
    sel = ts < 10.0
    assert rel_err(res.force[sel], an.push_hold_force(mat, G, 1e-3, 5.0, ts[sel])) <= 1e-4


@pytest.mark.parametrize("lateral", [pytest.param("free", marks=pytest.mark.slow), "confined"])  # free: as confined
def test_uniaxial_box_closed_form(lateral):
    """Frictionless top and bottom: a single spring branch gives the plate force
    E A/H δ, times (1-ν)/((1+ν)(1-2ν)) when the side faces are held normally."""
    W, D, H, nu = 0.03, 0.02, 0.015, 0.31
    mesh = rj.mesh.box(W, D, H, 3, 2, 2)
    bottom = mesh.node_set("bottom")
    prot = rj.push_hold_release(1e-3, 2.0, 1.0)
    cons = [rj.fixed("floor", bottom, (2,)), rj.prescribed("plate", mesh.node_set("top"), prot.trajectory, axis=2)]
    if lateral == "free":
        corner = bottom[np.argmin(np.sum(mesh.nodes[bottom] ** 2, axis=1))]
        other = bottom[np.argmax(mesh.nodes[bottom, 0] - mesh.nodes[bottom, 1])]
        cons += [rj.fixed("anchor", [corner], (0, 1)), rj.fixed("anchor2", [other], (1,))]
        factor = 1.0
    else:
        cons += [
            rj.fixed("x-sides", np.r_[mesh.node_set("left"), mesh.node_set("right")], (0,)),
            rj.fixed("y-sides", np.r_[mesh.node_set("front"), mesh.node_set("back")], (1,)),
        ]
        factor = (1 - nu) / ((1 + nu) * (1 - 2 * nu))
    sc = rj.Scenario.build(mesh, cons, 3.0)
    G = float(an.geometry_factor(sc, nu).G)
    assert G == pytest.approx(W * D / H * factor, rel=1e-10)
    E = 5e4
    mat = rj.Material(nu, [E], [1e16])  # a single spring branch (no relaxation over 3 s)
    res = rj.simulate(mat, sc)
    t = np.asarray(res.ts)
    d = -np.asarray(prot.trajectory.position_np(t))
    assert rel_err(res.force, E * W * D / H * factor * d) < 1e-6


def test_3d_io_and_vtu_series(tmp_path):
    pytest.importorskip("meshio")
    from rheojax.io import write_vtu_series

    mesh = rj.mesh.box(0.03, 0.02, 0.015, 2, 2, 1)
    for ext in ("msh", "vtu", "xdmf"):
        mesh.write(tmp_path / f"b.{ext}")
        back = rj.mesh.read(tmp_path / f"b.{ext}")
        assert back.dim == 3 and np.allclose(back.nodes, mesh.nodes) and np.array_equal(back.elements, mesh.elements)
    bad = rj.Mesh.oriented(mesh.nodes, mesh.elements).elements.copy()
    bad[3, [0, 1]] = bad[3, [1, 0]]
    with pytest.raises(rj.MeshError, match=r"element 3 .* is inverted: signed volume"):
        rj.Mesh(mesh.nodes, bad)
    sc = rj.flat_compression(mesh, rj.push_hold_release(1e-3, 1.0, 1.0, 3.0), ts=7)
    res = rj.simulate(rj.Material.preset("clay"), sc)
    pvd = write_vtu_series(res, tmp_path / "vtu", "box")
    text = pvd.read_text()
    assert text.count("<DataSet") == len(res.ts) and 'timestep="1.0"' in text
    import meshio

    m = meshio.read(tmp_path / "vtu" / "box_00003.vtu")
    assert np.allclose(m.point_data["displacement"], np.asarray(res.u)[3])


def test_hemisphere_with_gmsh():
    pytest.importorskip("gmsh")
    h = rj.mesh.hemisphere(0.02, 0.005)
    exact = 2 / 3 * np.pi * 0.02**3
    assert 0.95 * exact < h.volumes.sum() < exact
    assert np.all(h.volumes > 0) and len(h.node_set("bottom")) > 10


MESH3 = rj.mesh.box(0.03, 0.03, 0.015, 3, 3, 2)
TRUTH3 = rj.Material(0.33, [4e4, 1e5], [1.6e5, 4.5e4], [4e4, 5e3])
MARKERS3 = np.array([[0.005, 0.01, 0.004], [0.015, 0.015, 0.0075], [0.025, 0.02, 0.011], [0.01, 0.025, 0.012]])
FRAMES3 = [0.0, 9.9, 10.5, 11.5, 13.0, 16.0, 20.0]


@pytest.mark.slow  # fast tier: test_3d_force_equals_eq_5_6 (3D geometry factor), test_estimate's four-step tests
def test_3d_four_step_recovers_parameters():
    """Synthetic 3D experiment (box, markers inside the body), no switching: the
    four-step route (geometry factor from a 3D static solve) recovers γ, E_i and the
    force set."""
    import warnings

    from rheojax.estimate import IdentifiabilityWarning, estimate_analytic, synthetic_experiment

    truth = TRUTH3
    sc = rj.flat_compression(MESH3, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), rtol=1e-10, switch=rj.Switch("none"))
    exp = synthetic_experiment(truth, sc, markers=MARKERS3, frame_times=FRAMES3, force_times=np.linspace(0, 20, 201))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        fs, _ = estimate_analytic(exp)
    assert abs(float(fs.poisson) / 0.33 - 1) < 1e-3
    assert rel_err(fs.E / truth.E, 1.0, ref=1.0) < 1e-3
    assert rel_err(fs.eta_force / truth.force_set, 1.0, ref=1.0) < 1e-3


@pytest.mark.slow  # the FE route is dimension-independent code, exercised in 2D in the fast tier
def test_3d_fe_route_recovers_parameters():
    import warnings

    from rheojax.estimate import IdentifiabilityWarning, fit_fe, synthetic_experiment

    truth, markers, frames = TRUTH3, MARKERS3, FRAMES3
    sc_sw = rj.flat_compression(MESH3, rj.push_hold_release(1e-3, 5.0, 5.0, 20.0), rtol=1e-10, switch=rj.Switch("time"))
    exp_sw = synthetic_experiment(
        truth, sc_sw, markers=markers, frame_times=frames, force_times=np.linspace(0, 20, 201)
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        fe = fit_fe(exp_sw, rtol=1e-8)
    got, want = fe.material.to_dict(), truth.to_dict()
    for k in want:
        if k != "c_parallel":
            assert abs(got[k] / want[k] - 1) < 1e-2, (k, got[k], want[k])


BOX = rj.mesh.box(0.02, 0.02, 0.01, 3, 3, 2)


@pytest.mark.parametrize(
    "friction, plate, shape",
    [
        ("frictionless", "slip", "box"),
        # fast tier for 3D sticking: test_3d_sticking_contact_made_during_the_run_holds_both_tangential_directions
        pytest.param("stick", "stick", "box", marks=pytest.mark.slow),
        pytest.param("frictionless", "slip", "halfspace", marks=pytest.mark.slow),  # fast tier: the box
    ],
)
def test_3d_wide_box_instrument_equals_prescribed_plate(friction, plate, shape):
    """3D contact: a box wider than the sample (or a half-space), touching its top from
    t = 0, pushes and holds; same force and shape as the prescribed plate (≤ 1e-3)."""
    from rheojax.sim import box_instrument, halfspace

    mat = rj.Material.preset("clay")
    prot = rj.push_hold_release(1e-3, 2.0, 2.0, 4.0, release=False)
    ts = np.linspace(0, 4, 9)
    ref = rj.simulate(mat, rj.flat_compression(BOX, prot, plate=plate, switch=rj.Switch("none"), ts=ts))
    traj = rj.Trajectory([0.0, 2.0], [[0.0, 0.0, 0.0], [0.0, 0.0, -2e-3]])
    if shape == "box":
        inst = box_instrument(
            "plate", (0.01, 0.01, 0.01 + 0.005), (0.04, 0.04, 0.01), trajectory=traj, friction=friction
        )
    else:
        inst = halfspace("plate", (0.0, 0.0, 0.01), (0.0, 0.0, -1.0), trajectory=traj, friction=friction)
    sc = rj.Scenario.build(BOX, [rj.fixed("bottom", BOX.node_set("bottom"))], 4.0, instruments=[inst], ts=ts)
    res = rj.simulate(mat, sc)
    assert rel_err(res.force, ref.force) <= 1e-3
    assert rel_err(res.u, ref.u, ref=2e-3) <= 1e-3
    assert int(res.n_events) == 0


def test_3d_contact_events_and_contact_loss_switch():
    """A box instrument 0.5 mm above the top of a 3D sample comes down at 1 mm/s,
    pushes, holds and goes back: first contact at t = 0.5 s (all top nodes at once);
    no penetration beyond the tolerance, no pulling; the force equals the prescribed
    plate's; κ switches when contact is lost on the way back (the runs agree before).
    """
    from rheojax.sim import box_instrument

    mat = rj.Material.preset("clay")
    traj = rj.Trajectory([0.0, 2.5, 4.5, 6.5, 8.0], [[0, 0, 0], [0, 0, -2.5e-3], [0, 0, -2.5e-3], [0, 0, 0], [0, 0, 0]])
    top = box_instrument("top", (0.01, 0.01, 0.0105 + 0.005), (0.04, 0.04, 0.01), trajectory=traj)
    out = {}
    for crit in ("contact-loss", "none"):
        sw = rj.Switch(crit, instrument="top") if crit != "none" else rj.Switch("none")
        sc = rj.Scenario.build(
            BOX, [rj.fixed("bottom", BOX.node_set("bottom"))], 8.0, instruments=[top], switch=sw, ts=81
        )
        out[crit] = (sc, rj.simulate(mat, sc))
    sc, res = out["contact-loss"]
    F = np.asarray(res.instrument_forces)
    t = np.asarray(res.ts)
    first = t[np.flatnonzero(F[:, 0] > 0)[0]]
    assert 0.5 <= first <= 0.6 + 1e-9  # saved every 0.1 s; touching (zero force) at 0.5
    assert float(np.max(F[t < 0.5 - 1e-9, 0])) == 0.0
    lost = float(np.asarray(res.contact_lost)[0])
    assert 4.5 < lost < 6.5 and float(res.switch_time) == pytest.approx(lost, abs=1e-12)
    # penetration of the top instrument: top nodes never above the instrument's face
    z_face = 0.0105 + np.asarray(traj.position_np(t))[:, 2]
    z_top = BOX.nodes[BOX.node_set("top"), 2][None] + np.asarray(res.u)[:, BOX.node_set("top"), 2]
    assert np.max(z_top - z_face[:, None]) <= sc.schedule.contact.eps_g + 1e-12
    assert np.all(F >= -1e-9)
    # pushed 2 mm into the sample at 2.5 s (the first 0.5 mm closed the gap): the
    # prescribed-plate force of a push starting at 0.5 s
    ref = rj.simulate(
        mat,
        rj.flat_compression(
            BOX,
            rj.piecewise_linear([0.0, 0.5, 2.5], [0.0, 0.0, -2e-3], 2.5),
            plate="slip",
            switch=rj.Switch("none"),
            ts=np.array([0.0, 1.5, 2.5]),
        ),
    )
    k = int(np.argmin(np.abs(t - 2.5)))
    assert rel_err(F[k, 0], float(ref.force[-1])) <= 1e-3
    # the two runs are the same run until the switch, and differ after it
    u_sw, u_no = np.asarray(res.u), np.asarray(out["none"][1].u)
    before = t < lost - 1e-9
    assert np.max(np.abs(u_sw[before] - u_no[before])) <= 1e-9 * np.max(np.abs(u_no))
    assert np.max(np.abs(u_sw[-1] - u_no[-1])) > 1e-2 * np.max(np.abs(u_no[-1]))


def test_3d_instruments_in_scenario_files(tmp_path):
    from rheojax.io import ScenarioError, load_scenario

    text = instrument_file(
        """shape = "box"
width = 0.02
depth = 0.02
height = 0.01
nx = 2
ny = 2
nz = 1""",
        """name = "top"
shape = "box"
center = [0.01, 0.01, 0.0155]
size = [0.04, 0.04, 0.01]
times = [0.0, 2.0, 4.0]
z = [0.0, -0.002, 0.0]""",
        4.0,
        '[switch]\ncriterion = "contact-loss"\ninstrument = "top"',
    )
    (tmp_path / "s.toml").write_text(text)
    sc = load_scenario(tmp_path / "s.toml").scenario
    (inst,) = sc.instruments
    assert inst.dim == 3 and np.allclose(inst.offset_np(np.asarray(2.0)), [0, 0, -0.002])
    assert sc.constraints[0].components == (0, 1, 2)  # [[fixed]] defaults to every direction
    (tmp_path / "b.toml").write_text(text.replace('shape = "box"\ncenter', 'shape = "square"\ncenter'))
    with pytest.raises(ScenarioError, match=r"instrument\[0\]\.shape: must be one of box \| halfspace"):
        load_scenario(tmp_path / "b.toml")
    (tmp_path / "c.toml").write_text(text.replace("center = [0.01, 0.01, 0.0155]", "center = [0.01, 0.0155]"))
    with pytest.raises(ScenarioError, match=r"instrument\[0\]\.center: must be \[x, y, z\]"):
        load_scenario(tmp_path / "c.toml")


def test_3d_sticking_contact_made_during_the_run_holds_both_tangential_directions():
    """A sticking box instrument meets the top of a 3D sample mid-run and pushes down: the
    top nodes keep the x and y positions they had when they touched (zero lateral
    displacement, the body was unloaded), and the force equals that of a sticking plate
    prescribed from the start with the same delayed push."""
    from rheojax.sim import box_instrument

    mat = rj.Material.preset("clay")
    traj = rj.Trajectory([0.0, 2.5], [[0, 0, 0], [0, 0, -2.5e-3]])  # touches at t = 0.5 s
    top = box_instrument("top", (0.01, 0.01, 0.0105 + 0.005), (0.04, 0.04, 0.01), trajectory=traj, friction="stick")
    ts = np.linspace(0, 2.5, 11)
    sc = rj.Scenario.build(BOX, [rj.fixed("bottom", BOX.node_set("bottom"))], 2.5, instruments=[top], ts=ts)
    res = rj.simulate(mat, sc)
    assert int(res.n_events) >= 1
    top_nodes = BOX.node_set("top")
    u = np.asarray(res.u)
    assert np.abs(u[:, top_nodes, :2]).max() < 1e-9  # stuck where they touched
    plate = rj.prescribed(
        "plate", top_nodes, rj.Trajectory([0.0, 0.5, 2.5], [0.0, 0.0, -2e-3]), axis=2, hold_axes=(0, 1)
    )
    ref = rj.simulate(mat, rj.Scenario.build(BOX, [rj.fixed("bottom", BOX.node_set("bottom")), plate], 2.5, ts=ts))
    assert rel_err(np.asarray(res.instrument_forces)[:, 0], ref.force) <= 1e-3


@pytest.mark.slow  # fast tier: test_contact's slope (2D: the same frames code) and test_frames (3D frames)
def test_3d_block_on_a_frictionless_tilted_half_space_slides_along_the_plane():
    """Dynamic mode, 3D: a box resting on a frictionless half-space tilted by 20° about
    the axis (1, 1, 0)/√2 (so every normal component is nonzero) under gravity -z. The
    floor pushes along its normal only, so the centre of mass moves in the plane at
    the part of g in it, ½ (g - (g·n) n) t² (≤ 1e-6 relative; normal to it only the
    elastic settling, ≤ 1e-4 of the slide), and the floor carries the
    weight's normal part; the same problem rotated so that the floor is z = 0 (gravity
    tilted instead, no nodal frames) gives the same motion rotated back (≤ 1e-6)."""
    from rheojax.sim import halfspace

    th, g, T = np.deg2rad(20.0), 9.81, 0.1
    k = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    Q = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx  # Rodrigues
    block = rj.mesh.box(0.01, 0.01, 0.005, 2, 2, 1)
    gvec = np.array([0.0, 0.0, -g])

    def run(slanted):
        mesh = rj.mesh.Mesh(block.nodes @ Q.T, block.elements, block.node_sets) if slanted else block
        normal, grav = (Q[:, 2], gvec) if slanted else (np.array([0.0, 0.0, 1.0]), Q.T @ gvec)
        floor = halfspace("floor", (0.0, 0.0, 0.0), normal, friction="frictionless")
        sc = rj.Scenario.build(
            mesh,
            [],
            T,
            body=rj.Body(density=1000.0, gravity=tuple(grav)),
            mode=rj.Dynamic(damping=1e-3),
            instruments=[floor],
            ts=11,
            rtol=1e-8,
        )
        return sc, rj.simulate(rj.Material.preset("clay"), sc)

    sc, res = run(True)
    _, ref = run(False)
    assert sc.instruments[0].needs_frames
    u, ts = np.asarray(res.u), np.asarray(res.ts)
    m = sc.discretisation.asm.mass_lumped.reshape(-1, 3)[:, 0]
    u_cm = np.einsum("n,tnd->td", m, u) / m.sum()
    n = Q[:, 2]
    a_plane = gvec - (gvec @ n) * n
    slide = 0.5 * ts[:, None] ** 2 * a_plane[None]
    u_n = u_cm @ n  # the elastic settling under the weight
    assert rel_err(u_cm - u_n[:, None] * n[None], slide) <= 1e-6
    assert np.abs(u_n).max() <= 1e-4 * np.abs(slide).max()
    weight = 1000.0 * 0.01 * 0.01 * 0.005 * g
    F = np.asarray(res.instrument_forces)[:, 0]
    assert F[-1] == pytest.approx(weight * np.cos(th), rel=1e-6)
    assert rel_err(u @ Q, ref.u) <= 1e-6
    assert np.abs(F - np.asarray(ref.instrument_forces)[:, 0]).max() <= 1e-6 * weight
