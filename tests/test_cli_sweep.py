"""``rheojax sweep``: a grid or a table of parameter sets, one row per member in
sweep.csv equal to the members simulated one by one; a rerun resumes from the store and
computes nothing; bad sweep files are one-line errors; on a local Dask cluster
(--workers) the table is the same."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import rheojax as rj
from rheojax.cli import main
from rheojax.io import load_scenario

EX = Path(__file__).resolve().parents[1] / "examples"
SMALL = (EX / "clay_flat.toml").read_text().replace("nx = 12", "nx = 6").replace("ny = 6", "ny = 3")


def _files(tmp_path, parameters: str, extra: str = "") -> Path:
    (tmp_path / "flat.toml").write_text(SMALL)
    (tmp_path / "sweep.toml").write_text(f'scenario = "flat.toml"\n\n[parameters]\n{parameters}\n{extra}')
    return tmp_path / "sweep.toml"


def _rows(out: Path) -> list[dict]:
    lines = (out / "sweep.csv").read_text().splitlines()
    assert lines[0].startswith("# peak_force_N: N")
    return list(csv.DictReader(lines[1:]))


def test_a_grid_sweep_writes_one_row_per_member_and_resumes(tmp_path, capsys):
    sweep = _files(tmp_path, "E1 = [2e4, 6e4]\npoisson = [0.3, 0.45]", "[sweep]\nchunk_size = 3\n")
    out = tmp_path / "o"
    assert main(["sweep", str(sweep), "--out", str(out), "--quiet"]) == 0
    rows = _rows(out)
    assert [(float(r["E1"]), float(r["poisson"])) for r in rows] == [(2e4, 0.3), (2e4, 0.45), (6e4, 0.3), (6e4, 0.45)]
    sf = load_scenario(tmp_path / "flat.toml")
    top = int(np.argmax(sf.scenario.mesh.nodes[:, 1]))
    z = np.load(out / "sweep.npz")
    for k, r in enumerate(rows):  # each member as simulated on its own
        one = rj.simulate(sf.material.replace(E1=float(r["E1"]), poisson=float(r["poisson"])), sf.scenario)
        assert r["status"] == "ok"
        assert float(r["peak_force_N"]) == pytest.approx(float(np.max(one.force)), rel=1e-12)
        h = sf.scenario.mesh.nodes[top, 1] + float(one.u[-1, top, 1])
        assert float(r["final_top_height_m"]) == pytest.approx(h, rel=1e-12)
        assert np.allclose(z["force"][k], np.asarray(one.force), rtol=1e-12, atol=1e-12)
    assert z["parameter_names"].tolist() == ["E1", "poisson"] and z["ok"].all()
    store = json.loads((out / "store" / "manifest.json").read_text())
    assert store["done"] == [0, 1] and [r["computed"] for r in store["runs"]] == [[0, 1]]
    # the same command again: every chunk is read back from the store
    assert main(["sweep", str(sweep), "--out", str(out), "--quiet"]) == 0
    store = json.loads((out / "store" / "manifest.json").read_text())
    assert [r["computed"] for r in store["runs"]] == [[0, 1], []]
    assert _rows(out) == rows
    # a changed sweep file does not silently reuse the store
    _files(tmp_path, "E1 = [2e4, 7e4]\npoisson = [0.3, 0.45]", "[sweep]\nchunk_size = 3\n")
    assert main(["sweep", str(sweep), "--out", str(out), "--quiet"]) == 2
    assert "holds another sweep" in capsys.readouterr().err


def test_a_table_of_parameter_sets_and_bad_sweep_files(tmp_path, capsys):
    (tmp_path / "sets.csv").write_text("# two clays\nE1,c1\n3e4,1e7\n5e4,2e7\n")
    sweep = _files(tmp_path, 'file = "sets.csv"')
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    rows = _rows(tmp_path / "o")
    assert [(float(r["E1"]), float(r["c1"])) for r in rows] == [(3e4, 1e7), (5e4, 2e7)]
    for params, message in [
        ("E9 = [1.0]", "unknown material key 'E9'"),
        ("E1 = []", "parameters.E1 must be a non-empty list of numbers"),
        ("E1 = [-1.0]", "member 0 (E1 = -1)"),
    ]:
        bad = _files(tmp_path, params)
        assert main(["sweep", str(bad), "--out", str(tmp_path / "bad"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
    (tmp_path / "sets.csv").write_text("E1,c1\n3e4,x\n")
    assert main(["sweep", str(_files(tmp_path, 'file = "sets.csv"')), "--out", str(tmp_path / "b2")]) == 2
    assert "sets.csv line 2: not all numbers" in capsys.readouterr().err
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "b3"), "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err


@pytest.mark.extended  # ~1 min: a local cluster starts and its workers compile
def test_a_sweep_on_a_local_dask_cluster_writes_the_same_table(tmp_path):
    sweep = _files(tmp_path, "E1 = [2e4, 4e4, 6e4]", "[sweep]\nchunk_size = 1\n")
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "here"), "--quiet"]) == 0
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "dask"), "--workers", "2", "--quiet"]) == 0
    here, there = _rows(tmp_path / "here"), _rows(tmp_path / "dask")
    assert [float(r["peak_force_N"]) for r in there] == [float(r["peak_force_N"]) for r in here]
    summary = json.loads((tmp_path / "dask" / "summary.json").read_text())
    assert summary["members"] == 3 and summary["where"] == "on a local Dask cluster of 2 workers"
