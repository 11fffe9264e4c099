"""Experiment files: loading, and errors that name the file and line."""

from pathlib import Path

import numpy as np
import pytest

import rheojax as rj
from rheojax.estimate import synthetic_experiment
from rheojax.io import DataError, load_experiment, read_force_csv, read_markers_csv, write_experiment

SCENARIO = """
[mesh]
shape = "rectangle"
width = 0.03
height = 0.015
nx = 6
ny = 3
[body]
thickness = 0.03
[protocol]
speed = 1e-3
push_time = 2.0
hold_time = 1.0
end_time = 6.0
"""


def test_round_trip(tmp_path):
    import tomllib

    from rheojax.io import parse_scenario

    sc = parse_scenario(tomllib.loads(SCENARIO)).scenario
    exp = synthetic_experiment(rj.Material.preset("clay"), sc, force_times=np.linspace(0, 6, 31), marker_noise=0.0)
    path = write_experiment(tmp_path, SCENARIO, exp.t, exp.force, exp.markers, note="synthetic test")
    back = load_experiment(path)
    assert np.allclose(back.t, exp.t) and np.allclose(back.force, exp.force)
    assert np.allclose(back.markers.positions, exp.markers.positions)
    assert back.note == "synthetic test"
    # markers are material points: interpolating the FE field reproduces them
    res = rj.simulate(rj.Material.preset("clay"), back.scenario.replace(ts=back.markers.times))
    i = np.searchsorted(np.asarray(res.ts), back.markers.times, side="right") - 1
    assert np.allclose(back.interpolate(np.asarray(res.u)[i]), back.markers.displacements, atol=1e-12)


def _write(p, text):
    p.write_text(text)
    return p


def test_force_csv_errors(tmp_path):
    f = _write(tmp_path / "f.csv", "time,F\n0,0\n1,2\n")
    with pytest.raises(DataError, match=r"f.csv line 1: missing column 't'"):
        read_force_csv(f)
    t, F = read_force_csv(f, time_column="time", force_column="F", force_unit="mN")
    assert np.allclose(F, [0, 2e-3])
    f = _write(tmp_path / "g.csv", "t,force\n0,0\n1,nan\n")
    with pytest.raises(DataError, match=r"g.csv line 3: force is nan"):
        read_force_csv(f)
    f = _write(tmp_path / "h.csv", "t,force\n0,0\n2,1\n1,1\n")
    with pytest.raises(DataError, match=r"h.csv line 4: time 1.0 does not increase"):
        read_force_csv(f)
    f = _write(tmp_path / "i.csv", "t,force\n0,0\n1,abc\n")
    with pytest.raises(DataError, match=r"i.csv line 3: force = 'abc' is not a number"):
        read_force_csv(f)


def test_marker_csv_errors(tmp_path):
    ok = "t,id,x,y\n0,1,0.0,0.0\n0,2,0.1,0.0\n5,1,0.0,-0.01\n5,2,0.1,-0.01\n"
    m = read_markers_csv(_write(tmp_path / "ok.csv", ok))
    assert m.positions.shape == (2, 2, 2) and np.allclose(m.displacements[1, :, 1], -0.01)
    bad = "t,id,x,y\n0,1,0.0,0.0\n0,2,0.1,0.0\n5,1,0.0,-0.01\n5,3,0.1,-0.01\n"
    with pytest.raises(DataError, match=r"m.csv line 5: marker id 3 at t = 5.0 is not in the t = 0 frame"):
        read_markers_csv(_write(tmp_path / "m.csv", bad))
    lack = "t,id,x,y\n0,1,0.0,0.0\n0,2,0.1,0.0\n5,1,0.0,-0.01\n"
    with pytest.raises(DataError, match=r"lacks marker id\(s\) \[2\]"):
        read_markers_csv(_write(tmp_path / "n.csv", lack))
    late = "t,id,x,y\n1,1,0.0,0.0\n"
    with pytest.raises(DataError, match="first frame must be at t = 0"):
        read_markers_csv(_write(tmp_path / "o.csv", late))
    unsorted = "t,id,x,y\n0,1,0.0,0.0\n5,1,0.0,-0.01\n2,1,0.0,-0.01\n"
    with pytest.raises(DataError, match=r"q.csv line 4: time 2.0 is before"):
        read_markers_csv(_write(tmp_path / "q.csv", unsorted))


def test_experiment_file_errors(tmp_path):
    _write(tmp_path / "force.csv", "t,force\n0,0\n1,1\n")
    _write(tmp_path / "markers.csv", "t,id,x,y\n0,1,0.5,0.5\n")
    exp = _write(tmp_path / "e.toml", SCENARIO + '[data]\nforce = "force.csv"\nmarkers = "markers.csv"\n')
    with pytest.raises(DataError, match=r"markers.csv: marker 0 at \[0.5, 0.5\] lies outside the mesh"):
        load_experiment(exp)
    exp = _write(tmp_path / "e2.toml", SCENARIO + '[material]\npreset = "clay"\n[data]\nforce = "force.csv"\n')
    with pytest.raises(rj.ScenarioError, match=r"no \[material\] section"):
        load_experiment(exp)
    exp = _write(tmp_path / "e3.toml", SCENARIO + '[data]\nforce = "force.csv"\nforse = 1\n')
    with pytest.raises(rj.ScenarioError, match=r"data.forse: unknown key"):
        load_experiment(exp)
    exp = _write(tmp_path / "e4.toml", SCENARIO + '[data]\nforce = "nope.csv"\n')
    with pytest.raises(DataError, match=r"data file .*nope.csv does not exist"):
        load_experiment(exp)


def test_a_texture_analyser_file_reads_as_its_si_twin(tmp_path):
    """A tab-separated export with a preamble, force in grams-force, time in ms and the
    probe travel in mm reads to the same experiment as the SI force.csv it came from."""
    src = Path(__file__).parents[1] / "examples" / "experiment_clay"
    toml = (src / "experiment.toml").read_text().replace('markers = "markers.csv"\n', "")
    (tmp_path / "force.csv").write_text((src / "force.csv").read_text())
    (tmp_path / "si.toml").write_text(toml)
    si = load_experiment(tmp_path / "si.toml")
    plate = np.abs(si.scenario.plate_trajectory().position_np(si.t).reshape(len(si.t), -1)[:, 0])
    rows = ["Exponent export\tclay sample 3", "Probe: 50 mm plate\t", "", "Time (msec)\tForce (g)\tDistance (mm)"]
    rows += [f"{t * 1e3:.17g}\t{f / 9.80665e-3:.17g}\t{d * 1e3:.17g}" for t, f, d in zip(si.t, si.force, plate)]
    (tmp_path / "ta.txt").write_text("\n".join(rows) + "\n")
    data = (
        '[data]\nforce = "ta.txt"\nskip_rows = 3\nforce_columns = ["Time (msec)", "Force (g)"]\n'
        'time_unit = "ms"\nforce_unit = "g"\ndisplacement_column = "Distance (mm)"\ndisplacement_unit = "mm"\n'
    )
    (tmp_path / "ta.toml").write_text(toml.split("[data]")[0] + data)
    ta = load_experiment(tmp_path / "ta.toml")
    assert np.allclose(ta.t, si.t, rtol=1e-13, atol=0) and np.allclose(ta.force, si.force, rtol=1e-13, atol=1e-15)
    assert ta.markers is None and np.allclose(ta.displacement, plate, rtol=1e-13, atol=1e-16)
    # the force-displacement curve, drawn into a notebook's axes
    ax = rj.plot.figure().add_subplot(1, 1, 1)
    assert rj.plot.plot_force({"data": (ta.displacement * 1e3, ta.force)}, xlabel="travel (mm)", ax=ax) is ax
    assert np.allclose(ax.lines[0].get_xdata(), ta.displacement * 1e3) and ax.get_xlabel() == "travel (mm)"
    # a travel that does not follow the protocol (an offset zero) is refused
    shifted = "\n".join(
        rows[:4] + [r.rsplit("\t", 1)[0] + f"\t{float(r.rsplit(chr(9), 1)[1]) + 1.0:.17g}" for r in rows[4:]]
    )
    (tmp_path / "ta.txt").write_text(shifted + "\n")
    with pytest.raises(DataError, match="departs from the protocol's plate travel"):
        load_experiment(tmp_path / "ta.toml")
    with pytest.raises(DataError, match="unknown force unit 'lb'"):
        read_force_csv(tmp_path / "ta.txt", force_unit="lb")


def test_a_creep_recovery_record_gives_the_travel_after_the_release_as_shape_data(tmp_path):
    """A texture analyser that follows the recovering surface after the release: its
    travel there is read as a recovery of the top face when the file says so, and
    refused (with the key to say so) when it does not."""
    src = Path(__file__).parents[1] / "examples" / "experiment_clay"
    toml = (src / "experiment.toml").read_text().split("[data]")[0]
    si = load_experiment(src / "experiment.toml")
    t_r = si.release_time
    plate = np.abs(si.scenario.plate_trajectory().position_np(si.t).reshape(len(si.t), -1)[:, 0])
    recovered = plate[si.t <= t_r][-1] * (0.4 + 0.6 * np.exp(-(si.t - t_r) / 20.0))
    travel = np.where(si.t > t_r, recovered, plate)
    rows = ["Time (s),Force (N),Distance (mm)"] + [
        f"{t:.17g},{f:.17g},{-d * 1e3:.17g}"
        for t, f, d in zip(si.t, si.force, travel)  # counted downwards
    ]
    (tmp_path / "ta.csv").write_text("\n".join(rows) + "\n")
    data = (
        '[data]\nforce = "ta.csv"\nforce_columns = ["Time (s)", "Force (N)"]\n'
        'displacement_column = "Distance (mm)"\ndisplacement_unit = "mm"\n'
    )
    (tmp_path / "plain.toml").write_text(toml + data)
    with pytest.raises(DataError, match=r"after the release, say so with \[data\] recovery_travel = true"):
        load_experiment(tmp_path / "plain.toml")
    (tmp_path / "rec.toml").write_text(toml + data + "recovery_travel = true\n")
    e = load_experiment(tmp_path / "rec.toml")
    assert e.recovery is not None and e.has_shape_data and e.markers is None
    after = si.t > t_r
    assert np.array_equal(e.recovery.times, si.t[after])
    assert np.allclose(e.recovery.travel, recovered[after], rtol=1e-13, atol=0)  # compression positive
    top = np.flatnonzero(np.isclose(si.scenario.mesh.nodes[:, 1], 0.015))
    assert sorted(e.recovery.nodes.tolist()) == top.tolist()
    (tmp_path / "nodisp.toml").write_text(
        toml + '[data]\nforce = "ta.csv"\nforce_columns = ["Time (s)", "Force (N)"]\nrecovery_travel = true\n'
    )
    with pytest.raises(rj.ScenarioError, match="recovery_travel = true needs the record's travel"):
        load_experiment(tmp_path / "nodisp.toml")
