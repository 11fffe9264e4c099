"""The command line and scenario files: outputs, and errors that name the key."""

import json
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest

import rheojax as rj
from rheojax.cli import main
from rheojax.io import load_scenario, parse_scenario

ROOT = Path(__file__).parents[1]
EX = ROOT / "examples"


def test_simulate_writes_force_csv_npz_and_plots(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", rj.LargeStrainWarning)  # the example runs the right kinematics
        assert main(["simulate", str(EX / "clay_flat.toml"), "--out", str(tmp_path), "--quiet"]) == 0
    lines = (tmp_path / "force.csv").read_text().splitlines()
    assert (
        lines[0].startswith("# t: s, force: N (compression positive); at t = 10.0 s a jump") and lines[1] == "t,force"
    )
    t, f = np.loadtxt(tmp_path / "force.csv", delimiter=",", skiprows=2).T
    assert t[0] == 0 and t[-1] == 20.0 and f.max() > 30 and np.all(np.diff(t) > 0)  # one row per time
    z = np.load(tmp_path / "result.npz")
    sf = load_scenario(EX / "clay_flat.toml")
    n = sf.scenario.mesh.n_nodes
    assert z["u"].shape == (len(z["t"]), n, 2) and z["nodes"].shape == (n, 2) and z["triangles"].shape[1] == 3
    assert np.array_equal(np.unique(z["t"]), t)  # the arrays keep both limits of the release
    for png in ("simulation.png", "snapshots.png"):
        assert (tmp_path / png).stat().st_size > 10000


def test_the_demo_fits_a_test_where_small_strain_is_right():
    """The demo's fit (both routes, the analytic one a small-strain model) runs at small
    strain, so its push must stay below the small-strain limit: the demo must not warn
    about its own data. Its simulations push the paper's 5 mm, at finite strain."""
    from rheojax.cli._demo import DEMO_FIT_SPEED, _demo_test
    from rheojax.sim._checks import SMALL_STRAIN_LIMIT

    mat = rj.Material.preset("clay")
    body = rj.Body(thickness=0.03, density=1000.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", rj.LargeStrainWarning)
        exp = _demo_test(mat, rj.mesh.rectangle(0.03, 0.015, 12, 6), body, 5.0, 20.0)
        res = rj.simulate(mat, exp.scenario)
    assert res.kinematics == "small" and 5.0 * DEMO_FIT_SPEED == pytest.approx(1e-3)
    assert 0.5 * SMALL_STRAIN_LIMIT < float(np.nanmax(np.asarray(res.peak_strain))) < SMALL_STRAIN_LIMIT


def test_example_scenarios_load():
    for name in ("clay_flat", "sweets_flat", "clay_flat_dynamic"):
        sf = load_scenario(EX / f"{name}.toml")
        assert sf.material is not None and sf.scenario.mesh.n_nodes == 91
    assert load_scenario(EX / "clay_flat_dynamic.toml").scenario.mode == rj.Dynamic()


def test_every_example_scenario_loads_and_says_how_to_run_it():
    files = sorted(EX.glob("*.toml"))
    assert len(files) >= 8
    for f in files:
        sf = load_scenario(f)
        assert sf.material is not None
        assert f"rheojax simulate examples/{f.name} " in f.read_text(), f"{f.name}: its Run line names another file"
    sw, no = (load_scenario(EX / f"semicircle_square{s}.toml").scenario for s in ("", "_noswitch"))
    assert (sw.switch.name, no.switch.name) == ("separation-onset", "none")
    assert load_scenario(EX / "box_clay_3d.toml").scenario.mesh.dim == 3


BASE = (EX / "clay_flat.toml").read_text()


@pytest.mark.parametrize(
    "edit, msg",
    [
        (("nx = 12", "nx = 12\nnz = 3"), r"mesh.nz: unknown key"),
        (("nx = 12", "nx = 12.5"), r"mesh.nx: must be an integer"),
        (('shape = "rectangle"', 'shape = "square"'), r"mesh.shape: must be one of rectangle"),
        (("speed = 1e-3", "speed = -1e-3"), r"protocol.speed: must be > 0"),
        (('plate = "stick"', 'plate = "glue"'), r"protocol.plate: must be one of stick \| slip"),
        (('criterion = "time"', 'criterion = "sometimes"'), r"switch.criterion: must be one of"),
        (('mode = "quasi-static"', 'mode = "static"'), r"solver.mode: must be one of"),
        (("rtol = 1e-6", 'rtol = "tight"'), r"solver.rtol: must be a number"),
        (("density = 1000.0", "density = 0.0"), r"body.density: must be > 0"),
        (('preset = "clay"', 'preset = "clay"\nE1 = -5.0'), r"material: E1 must be > 0"),
        (('preset = "clay"', 'preset = "clay"\nE7 = 5.0'), r"unknown material key 'E7'"),
        (("[switch]", "[swich]"), r"unknown section \[swich\]"),
        (("width = 0.03\n", ""), r"mesh.width: is required"),
        (("thickness = 0.03\n", ""), r"body.thickness: is required for a 2D mesh \(m: the sample's depth"),
    ],
)
def test_bad_scenario_keys_name_the_key(edit, msg):
    old, new = edit
    assert old in BASE
    with pytest.raises(rj.ScenarioError, match=msg):
        parse_scenario(tomllib.loads(BASE.replace(old, new, 1)))


def test_cli_reports_errors_with_exit_code(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(BASE.replace("nx = 12", "nx = 0"))
    assert main(["simulate", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "mesh.nx: must be > 0" in capsys.readouterr().err


def test_quasi_static_without_support_is_rejected():
    doc = tomllib.loads(BASE)
    mesh = rj.mesh.rectangle(0.03, 0.015, 4, 2)
    cons = [rj.prescribed("plate", mesh.node_set("top"), rj.Trajectory([0, 1], [0, -1e-3]), axis=1, end=0.5)]
    with pytest.raises(rj.ScenarioError, match="can move rigidly"):
        rj.Scenario.build(mesh, cons, 1.0)
    del doc


def test_fit_analytic_writes_params_json(tmp_path):
    exp = EX / "experiment_clay" / "experiment.toml"
    assert main(["fit", str(exp), "--route", "analytic", "--out", str(tmp_path), "--quiet"]) == 0
    p = json.loads((tmp_path / "params.json").read_text())
    for k in ("poisson", "E1", "E2", "c1", "c2", "c_parallel", "alpha1", "alpha2"):
        assert isinstance(p[k], float)
    assert "standard_errors" in p and "losses" in p
    truth = json.loads((exp.parent / "truth.json").read_text())
    assert abs(p["poisson"] / truth["poisson"] - 1) < 0.05
    assert (tmp_path / "fit.png").stat().st_size > 10000


def test_a_fitted_material_simulates_again_from_its_file(tmp_path):
    """fit -> material.toml -> simulate --material: the force of the fitted material."""
    exp = EX / "experiment_clay" / "experiment.toml"
    assert main(["fit", str(exp), "--route", "analytic", "--out", str(tmp_path / "fit"), "--quiet"]) == 0
    fitted = rj.Material.from_file(tmp_path / "fit" / "params.json")
    assert rj.Material.from_file(tmp_path / "fit" / "material.toml").to_dict() == fitted.to_dict()
    scenario = EX / "clay_flat.toml"
    args = ["simulate", str(scenario), "--material", str(tmp_path / "fit" / "material.toml")]
    assert main([*args, "--out", str(tmp_path / "sim"), "--quiet", "--no-plots"]) == 0
    got = np.load(tmp_path / "sim" / "result.npz")["force"]
    want = np.asarray(rj.simulate(fitted, load_scenario(scenario).scenario).force)
    assert np.max(np.abs(got - want)) <= 1e-8 * np.max(np.abs(want))
    assert json.loads((tmp_path / "sim" / "manifest.json").read_text())  # a finished run


@pytest.mark.parametrize(
    "flags, msg",
    [
        (["--fix", "nu=0.4"], "unknown parameter 'nu'"),
        (["--fix", "poisson"], "expected NAME=VALUE"),
        (["--bound", "E1=5"], "expected NAME=LO:HI"),
        (["--fix", "E1=5", "--bound", "E1=10:20"], "outside its bounds"),
        (["--init", str(EX / "experiment_clay" / "truth.json"), "--route", "analytic"], "--init is the FE route's"),
        (["--init", "missing.toml"], "does not exist"),
    ],
)
def test_fit_flags_are_checked_before_any_work(tmp_path, capsys, flags, msg):
    exp = EX / "experiment_clay" / "experiment.toml"
    assert main(["fit", str(exp), "--out", str(tmp_path), "--quiet", *flags]) == 2
    assert msg in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing was started


def test_a_2d_body_without_thickness_reports_forces_per_metre(tmp_path):
    """In Python a 2D body's thickness may be left out: its forces are then per metre
    of depth and say so; a scenario file must state it (above)."""
    sc = load_scenario(EX / "clay_flat.toml").scenario
    mat = rj.Material.preset("clay")
    per_m = rj.simulate(mat, sc.replace(body=rj.Body(kinematics=sc.body.kinematics)))
    deep = rj.simulate(mat, sc)
    assert per_m.force_unit == "N/m" and deep.force_unit == "N" and sc.body.thickness == 0.03
    # the same run to the integration's tolerance (rtol 1e-6: the step-size control
    # sees thickness-scaled multipliers), with the same steps
    peak = float(np.max(np.abs(deep.force)))
    assert np.max(np.abs(np.asarray(per_m.force) * 0.03 - deep.force)) <= 1e-7 * peak
    assert per_m.stats["num_steps"] == deep.stats["num_steps"]


def test_fit_of_a_force_only_record_and_a_fixed_poisson_ratio(tmp_path):
    """The experiment without its marker file: the analytic route fits the force set for
    the given Poisson's ratio and marks the rest not estimated; with markers, --fix
    poisson skips step 1."""
    src = EX / "experiment_clay"
    text = (src / "experiment.toml").read_text().replace('markers = "markers.csv"\n', "")
    (tmp_path / "exp.toml").write_text(text)
    (tmp_path / "force.csv").write_text((src / "force.csv").read_text())
    out = tmp_path / "fo"
    args = ["fit", str(tmp_path / "exp.toml"), "--route", "analytic", "--fix", "poisson=0.29"]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    p = json.loads((out / "params.json").read_text())
    assert p["poisson"] == 0.29 and p["deformation_set"] is None
    assert p["not_estimated"] == ["poisson", "eta_deformation1", "eta_deformation2"]
    assert rj.Material.from_file(out / "material.toml").poisson == 0.29
    # with markers, a fixed Poisson's ratio skips step 1, and a bound holds in step 2
    out2 = tmp_path / "mk"
    args = ["fit", str(src / "experiment.toml"), "--route", "analytic", "--fix", "poisson=0.29"]
    assert main([*args, "--bound", "E1=:3e4", "--out", str(out2), "--quiet"]) == 0  # E1's truth: 3.77e4
    p2 = json.loads((out2 / "params.json").read_text())
    assert p2["poisson"] == 0.29 and p2["not_estimated"] == ["poisson"] and len(p2["deformation_set"]) == 2
    assert p2["fixed"] == ["poisson"] and 2.9e4 < p2["E1"] <= 3e4  # on the bound, not merely below it


def test_a_3d_run_without_meshio_says_so_first_and_writes_the_rest(tmp_path, capsys, monkeypatch):
    """The VTU series needs the mesh extra: without it, a one-line note before the
    solve, then every other output (no ImportError at the end)."""
    text = (EX / "box_clay_3d.toml").read_text()
    text = text.replace("nx = 8\nny = 8\nnz = 4", "nx = 2\nny = 2\nnz = 1").replace(
        "end_time = 20.0", "end_time = 12.0"
    )
    (tmp_path / "box.toml").write_text(text)
    monkeypatch.setattr("rheojax.cli._simulate._have_meshio", lambda: False)
    rc = main(["simulate", str(tmp_path / "box.toml"), "--out", str(tmp_path / "o"), "--no-plots", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert err.index("meshio is not installed, so the ParaView (VTU) series is skipped") < err.index("compiling")
    assert not (tmp_path / "o" / "vtu").exists() and (tmp_path / "o" / "force.csv").exists()
    assert "vtu" not in json.loads((tmp_path / "o" / "summary.json").read_text())
