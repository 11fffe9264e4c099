"""Bad and edge-case inputs: each gives a clear one-line error, a warning, or a partial
result marked as such -- never wrong numbers with exit 0, never a traceback.

The table (the item numbers group the inputs by what they exercise):

==  ==============================================  =====================================
 #  input                                           outcome
==  ==============================================  =====================================
 1  psi far too small for the protocol              error (exit 2) naming psi and the lag
 1  psi small enough to miss the targets            ConstraintWarning with the miss
 2  nu = 0.49999 on plain P1 elements               LockingWarning; the default does not lock
 3  [switch] time < 0 or > end_time                 error naming the time and the run
 4  --out reused by another run                     the previous run's files removed
 4  --out not empty, not written by rheojax         error (exit 2) unless --overwrite
 5  tension-positive force data                     error naming the sign convention
 5  a fit no better than a constant                 error (exit 3) with the reason
 6  binary scenario file, a directory               error (exit 2) naming the file
 7  --out a file, not creatable, not writable       error (exit 2) before any work
 8  [solver] max_steps too small                    error (exit 1) naming segment and time
 9  one force row, data ending before the release   error naming what is missing
 9  --truth with bad JSON                           error naming file and line
10  Material shapes (nu per branch, no branch, ..)  MaterialError at construction
11  Ctrl-C while building                           "interrupted", exit 130
11  Ctrl-C during a solve                           stops within a step; partial results
12  a mesh or run too large for memory              ResourceError with the estimate
13  --version, instrument typo, data past the end,  the version; names listed; the file
    simulate's CSV into fit, snapshots = []         named; accepted; no blank figure
13  the live status line                            simulated time and steps, no ETA
14  a second CLI run of the same scenario           read from the compilation cache
==  ==============================================  =====================================
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import at_small_strain

import rheojax as rj
from rheojax import _resources as resources
from rheojax.cli import fit_problems, main
from rheojax.io import load_experiment, read_force_csv
from rheojax.sim import ConstraintWarning, LockingWarning, constraint_residual
from rheojax.sim import _monitor as monitor_mod

ROOT = Path(__file__).parents[1]
EX = ROOT / "examples"
FLAT = (EX / "clay_flat.toml").read_text()
FLAT_DYN = (EX / "clay_flat_dynamic.toml").read_text()


def run(args, capsys):
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err
    return rc, err


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    return lines[0]


def scenario_file(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# -- 1. psi -------------------------------------------------------------------------
def test_psi_far_too_small_is_an_error(tmp_path, capsys):
    f = scenario_file(tmp_path, FLAT_DYN.replace("psi = 2000.0", "psi = 0.1"))
    rc, err = run(["simulate", f, "--out", tmp_path / "o"], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert "psi = 0.1 /s is too small" in line and "~1/psi = 10 s" in line and "shortest phase of 5 s" in line


def test_psi_that_misses_the_targets_warns(flat_mesh, body):
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    sc = rj.flat_compression(flat_mesh, prot, body=body, mode=rj.Dynamic(), psi=20.0)
    with pytest.warns(ConstraintWarning, match=r"misses the prescribed displacements by up to"):
        res = rj.simulate(rj.Material.preset("clay"), sc)
    assert constraint_residual(res, sc) > 1e-3
    sc_ok = sc.replace(psi=2000.0)
    assert constraint_residual(rj.simulate(rj.Material.preset("clay"), sc_ok), sc_ok) < 1e-9


# -- 2. locking ---------------------------------------------------------------------
def test_nearly_incompressible_on_plain_elements_warns_and_auto_does_not_lock(flat_mesh):
    """The warning where plain P1 locks; none with the default (averaged nodal volume).
    Convergence of both formulations: tests/test_volumetric.py."""
    prot = rj.push_hold_release(1e-4, 3.0, 1.0, 5.0)
    m = rj.Material.preset("clay")
    m = rj.Material(0.49999, m.E, m.c, m.alpha, m.c3)
    peaks = {}
    for vol in ("element", "auto"):
        sc = rj.flat_compression(flat_mesh, prot, body=rj.Body(thickness=0.03, volumetric=vol))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            peaks[vol] = float(np.max(rj.simulate(m, sc).force))
        locking = [w for w in caught if issubclass(w.category, LockingWarning)]
        assert len(locking) == (vol == "element")
        if locking:
            assert 'volumetric="nodal"' in str(locking[0].message)
    assert peaks["element"] > 100 * peaks["auto"]


# -- 3. switch time -----------------------------------------------------------------
@pytest.mark.parametrize(
    "time, msg",
    [("-5.0", r"switch.time must be a finite time >= 0 s, got -5.0"), ("25.0", r"switch.time = 25 s lies outside")],
)
def test_switch_time_outside_the_run_is_an_error(tmp_path, capsys, time, msg):
    f = scenario_file(tmp_path, FLAT.replace("time = 10.0", f"time = {time}"))
    rc, err = run(["simulate", f, "--out", tmp_path / "o"], capsys)
    assert rc == 2
    assert re.search(msg, one_line_error(err))


# -- 4. reused output folders -------------------------------------------------------
def test_a_reused_output_folder_holds_only_the_new_run(tmp_path, capsys):
    out = tmp_path / "o"
    assert run(["simulate", EX / "clay_flat.toml", "--out", out, "--quiet"], capsys)[0] == 0
    assert (out / "snapshots.png").exists()
    (out / "mine.txt").write_text("a user's own file")
    rc, err = run(["simulate", EX / "clay_flat.toml", "--out", out, "--no-plots"], capsys)
    assert rc == 0 and "removed 5 file(s) of the previous run" in err
    assert not (out / "snapshots.png").exists() and (out / "mine.txt").exists()
    man = json.loads((out / "manifest.json").read_text())
    assert man["finished"] and sorted(man["files"]) == ["force.csv", "result.npz", "summary.json"]


def test_a_foreign_non_empty_folder_is_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "data.csv").write_text("1,2\n")
    rc, err = run(["simulate", EX / "clay_flat.toml", "--out", out, "--quiet"], capsys)
    assert rc == 2 and "is not empty and holds no manifest.json" in one_line_error(err)
    assert not (out / "force.csv").exists()
    rc, _ = run(["simulate", EX / "clay_flat.toml", "--out", out, "--quiet", "--overwrite", "--no-plots"], capsys)
    assert rc == 0 and (out / "force.csv").exists() and (out / "data.csv").exists()


# -- 5. force sign and fit plausibility ---------------------------------------------
def experiment_copy(tmp_path, force_rows=None, keep=None, extra_data=""):
    src = EX / "experiment_clay"
    d = tmp_path / "exp"
    d.mkdir()
    toml = (src / "experiment.toml").read_text()
    if extra_data:
        toml = toml.replace("[data]\n", "[data]\n" + extra_data + "\n")
    (d / "experiment.toml").write_text(toml)
    lines = (src / "force.csv").read_text().splitlines()
    rows = lines[1:]
    if keep is not None:
        rows = [r for r in rows if keep(float(r.split(",")[0]))]
    if force_rows is not None:
        rows = force_rows(rows)
    (d / "force.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    mk = (src / "markers.csv").read_text().splitlines()
    mrows = [r for r in mk[1:] if keep is None or keep(float(r.split(",")[0]))]
    (d / "markers.csv").write_text("\n".join([mk[0], *mrows]) + "\n")
    return d / "experiment.toml"


def negate(rows):
    return [f"{r.split(',')[0]},{-float(r.split(',')[1])!r}" for r in rows]


def test_tension_positive_force_data_are_refused_with_the_convention(tmp_path, capsys):
    exp = experiment_copy(tmp_path, force_rows=negate)
    rc, err = run(["fit", exp, "--route", "analytic", "--out", tmp_path / "o"], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert "force is negative while the plate pushes" in line and 'force_positive = "tension"' in line


def test_tension_positive_data_declared_as_such_read_as_compression(tmp_path):
    exp = experiment_copy(tmp_path, force_rows=negate, extra_data='force_positive = "tension"')
    got = load_experiment(exp)
    ref = load_experiment(EX / "experiment_clay" / "experiment.toml")
    assert np.array_equal(got.force, ref.force)


def test_a_fit_no_better_than_a_constant_is_reported(tmp_path):
    exp = load_experiment(EX / "experiment_clay" / "experiment.toml")
    spread = float(np.std(exp.force))
    good = {"route": "fe", "force_rms_N": 0.01 * spread, "E1": 1e5, "E2": 2e4}
    assert fit_problems(good, exp) == []
    flat = {"route": "fe", "force_rms_N": spread, "E1": 1e5, "E2": 2e4}
    assert "no better than a constant" in fit_problems(flat, exp)[0]
    tiny = {"route": "analytic", "force_rms_N": 0.01 * spread, "E1": 0.002, "E2": 2e-5}
    assert "not physical" in fit_problems(tiny, exp)[0]


# -- 6, 7. files and folders --------------------------------------------------------
def test_binary_scenario_file_and_directory_are_named(tmp_path, capsys):
    b = tmp_path / "b.toml"
    b.write_bytes(b"\x00\x01\xff binary")
    rc, err = run(["simulate", b, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and f"scenario file {b} is a binary file" in one_line_error(err)
    latin = tmp_path / "l.toml"
    latin.write_bytes(FLAT.encode() + "# caf\xe9\n".encode("latin-1"))
    rc, err = run(["simulate", latin, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "not UTF-8 text" in one_line_error(err)
    rc, err = run(["simulate", tmp_path, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "is a directory, not a file" in one_line_error(err)


def test_output_folder_problems_are_found_before_the_run(tmp_path, capsys, monkeypatch):
    f = tmp_path / "afile"
    f.write_text("")
    rc, err = run(["simulate", EX / "clay_flat.toml", "--out", f], capsys)
    assert rc == 2 and "is a file, not a folder" in one_line_error(err)
    rc, err = run(["simulate", EX / "clay_flat.toml", "--out", f / "sub"], capsys)
    assert rc == 2 and f"--out {f / 'sub'} cannot be created" in one_line_error(err)
    # unwritable (permissions do not bind root, so the write itself is made to fail)
    real = Path.write_text

    def deny(self, *a, **k):
        if ".rheojax-write-test" in self.name:
            raise PermissionError(13, "Permission denied")
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", deny)
    started = []
    monkeypatch.setattr(sys.modules["rheojax.sim._simulate"], "simulate", lambda *a, **k: started.append(1))
    rc, err = run(["simulate", EX / "clay_flat.toml", "--out", tmp_path / "ro"], capsys)
    assert rc == 2 and "is not writable: Permission denied" in one_line_error(err) and not started


# -- 8. max_steps -------------------------------------------------------------------
@pytest.mark.parametrize("kinematics", ["finite", "small"])
def test_too_few_steps_name_the_segment_and_time(tmp_path, capsys, kinematics):
    """A run that simply needs more steps says so, at either kinematics (at finite strain
    it is not taken for one whose steps were being rejected: none were)."""
    text = FLAT_DYN.replace("psi = 2000.0", "psi = 2000.0\nmax_steps = 20")
    assert 'kinematics = "finite"' in text
    if kinematics == "small":
        text = at_small_strain(text)
    f = scenario_file(tmp_path, text)
    rc, err = run(["simulate", f, "--out", tmp_path / "o"], capsys)
    assert rc == 1
    line = one_line_error(err)
    assert "max_steps = 20 (per solve) was used up in segment 1 of 2 (t = 0 to 10 s)" in line
    assert "last save time reached is t =" in line
    assert "Raise [solver] max_steps" in line


# -- 9. data sufficiency ------------------------------------------------------------
@pytest.mark.parametrize("route", ["analytic", "fe"])
def test_one_force_row_is_refused_up_front(tmp_path, capsys, route):
    exp = experiment_copy(tmp_path, force_rows=lambda rows: rows[:1])
    t0 = time.perf_counter()
    rc, err = run(["fit", exp, "--route", route, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and time.perf_counter() - t0 < 5
    line = one_line_error(err)
    assert "1 force sample(s)" in line and "record more samples" in line


def test_data_that_stop_before_the_release_say_what_is_missing(tmp_path, capsys):
    exp = experiment_copy(tmp_path, keep=lambda t: t < 8.0)
    rc, err = run(["fit", exp, "--route", "analytic", "--out", tmp_path / "o"], capsys)
    assert rc == 2
    assert "needs a marker frame after the release at t = 10 s" in one_line_error(err)


def test_bad_truth_json_names_the_file_and_line(tmp_path, capsys):
    t = tmp_path / "truth.json"
    t.write_text('{"poisson": 0.3,\n oops}')
    rc, err = run(["fit", EX / "experiment_clay" / "experiment.toml", "--truth", t, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and f"--truth {t} line 2: not valid JSON" in one_line_error(err)


# -- 10. material shapes ------------------------------------------------------------
@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(poisson=np.array([0.3, 0.3]), E=[1e5], c=[1e5]), r"poisson has shape \(2,\), but E has shape \(1,\)"),
        (dict(poisson=0.3, E=[], c=[]), r"at least one Maxwell branch"),
        (dict(poisson=0.3, E=1e5, c=1e5), r"one modulus per Maxwell branch, shape \(N,\), got the scalar"),
        (dict(poisson=0.3, E=[1e5, 2e5], c=[1e5]), r"same number of branches"),
        (dict(poisson=0.3, E=[1e5], c=[1e5], c3=np.array([1.0, 2.0])), r"c3 has shape \(2,\)"),
    ],
)
def test_material_shapes_are_checked_at_construction(kw, msg):
    with pytest.raises(rj.MaterialError, match=msg):
        rj.Material(**kw)


# -- 11. interrupts -----------------------------------------------------------------
def test_ctrl_c_while_building_is_one_line(tmp_path, capsys, monkeypatch):
    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("rheojax.io.load_scenario", interrupt)
    rc = main(["simulate", str(EX / "clay_flat.toml"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 130 and err.strip() == "interrupted"


def test_a_stop_request_ends_a_solve_within_a_step_with_what_was_saved(flat_mesh, body):
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    sc = rj.flat_compression(flat_mesh, prot, body=body, mode=rj.Dynamic(), rtol=1e-9)
    full = rj.simulate(rj.Material.preset("clay"), sc)
    mon = monitor_mod.RunMonitor(sc.end_time, stream=None)
    asked = []
    step = mon.on_step

    def on_step(t, n=None):  # the report at step 200 or after asks to stop
        step(t, n)
        if mon.steps >= 200 and not asked:
            asked.append(mon.steps)
            mon.request_stop()

    mon.on_step = on_step
    with pytest.raises(Exception, match="StopRequested"):
        rj.simulate(rj.Material.preset("clay"), sc, progress=mon)
    every = monitor_mod._MonitorMeter.every
    assert 200 <= asked[0] < 200 + every and asked[0] < mon.steps <= asked[0] + every  # the next report raised
    ts, out = mon.saved()
    assert 0 < len(ts) < len(np.unique(np.asarray(full.ts)))
    k = np.searchsorted(np.asarray(full.ts), ts[-1])
    assert np.allclose(out.u[-1], np.asarray(full.u)[k].ravel(), rtol=0, atol=1e-12)


def test_progress_true_shows_the_status_and_does_not_recompile(flat_mesh, body, protocol, capsys):
    import importlib

    sc = rj.flat_compression(flat_mesh, protocol, body=body, mode=rj.Dynamic())
    sim = importlib.import_module("rheojax.sim._simulate")
    plain = rj.simulate(rj.Material.preset("clay"), sc)
    n0 = sim._simulate._cache_size()
    for _ in range(2):
        res = rj.simulate(rj.Material.preset("clay"), sc, progress=True)
    assert sim._simulate._cache_size() == n0 + 1  # one more executable, shared by both calls
    assert np.array_equal(np.asarray(res.u), np.asarray(plain.u))
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"t = 20 s of 20 s · {int(res.num_steps):,} steps · ")


@pytest.mark.parametrize(
    "sig, flags",
    [(signal.SIGINT, ["--progress"]), (signal.SIGTERM, [])],
    ids=["ctrl-c with --progress", "sigterm without a terminal"],
)
def test_an_interrupted_cli_solve_writes_partial_results(tmp_path, sig, flags):
    """Ctrl-C, or a batch scheduler's SIGTERM to a run without a terminal (stderr is a
    pipe here): the run stops within a step and writes what it computed."""
    # 600 pushes and releases of 1 mm, one a second: ~40,000 steps, tens of seconds
    times = ", ".join(str(float(k)) for k in range(601))
    disp = ", ".join("0.0" if k % 2 == 0 else "-1e-3" for k in range(601))
    head, tail = FLAT_DYN.split("[protocol]")
    tail = tail[tail.index("[switch]") :].replace('criterion = "time"\ntime = 10.0', 'criterion = "none"')
    prot = f'[protocol]\nkind = "piecewise-linear"\ntimes = [{times}]\ndisplacements = [{disp}]\nend_time = 600.0\n\n'
    f = scenario_file(tmp_path, head + prot + tail.replace("psi = 2000.0", "psi = 2000.0\nmax_steps = 1000000"))
    out = tmp_path / "o"
    env = {**os.environ, "RHEOJAX_CACHE_DIR": str(tmp_path / "cache")}
    # pytest-xdist's workers ignore SIGINT, and an ignored signal stays ignored across
    # exec (Python then installs no KeyboardInterrupt handler): give the child the
    # default disposition, as a terminal would
    p = subprocess.Popen(
        [sys.executable, "-m", "rheojax.cli", "simulate", str(f), "--out", str(out), *flags, "--no-plots"],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert p.stderr is not None
    lines = []
    for line in p.stderr:  # the first status line comes with the first step
        lines.append(line)
        if " steps · " in line:
            break
    time.sleep(1.0)
    t_int = time.perf_counter()
    p.send_signal(sig)
    rest = p.stderr.read()
    rc = p.wait(timeout=60)
    stopped_in = time.perf_counter() - t_int
    assert rc == 130, "".join(lines) + rest
    assert stopped_in < 5.0
    assert "interrupted at t =" in rest and "Traceback" not in rest
    summary = json.loads((out / "summary.json").read_text())
    man = json.loads((out / "manifest.json").read_text())
    assert summary["partial"] and man["partial"] and not man["finished"]
    t = np.loadtxt(out / "force.csv", delimiter=",", skiprows=2)[:, 0]
    assert t[-1] == pytest.approx(summary["stopped_at_s"]) and 0 < t[-1] < 600.0


# -- 12. memory ---------------------------------------------------------------------
def test_a_mesh_too_large_is_refused_before_assembly(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: 8 * 10**9)
    f = scenario_file(tmp_path, FLAT.replace("nx = 12", "nx = 2000").replace("ny = 6", "ny = 1000"))
    t0 = time.perf_counter()
    rc, err = run(["simulate", f, "--out", tmp_path / "o"], capsys)
    assert rc == 1 and time.perf_counter() - t0 < 10
    line = one_line_error(err)
    assert "a mesh of 2,003,001 nodes needs at least" in line and "8 GB available" in line


def test_a_run_too_large_is_refused_with_the_estimate(flat_mesh, body, protocol, monkeypatch):
    sc = rj.flat_compression(flat_mesh, protocol, body=body, ts=20001)
    est = resources.estimate_bytes(sc.discretisation.asm.n_dof, 16, 20001)
    assert est["saves"] == 2 * 20001 * sc.discretisation.asm.n_dof * 8 * 2
    monkeypatch.setattr(resources, "available_memory", lambda: est["saves"] // 2)
    with pytest.raises(resources.ResourceError, match=r"saved outputs .* \(20,00\d save times\)"):
        rj.simulate(rj.Material.preset("clay"), sc)


@pytest.mark.parametrize("kinematics", ["small", "finite"])
def test_the_memory_estimate_bounds_what_the_compiled_run_allocates(kinematics):
    """The estimate is at least what XLA allocates for the compiled run (its buffers,
    arguments and outputs), and it counts the element-level buffers, more of them at
    finite strain."""
    mesh = rj.mesh.box(0.03, 0.03, 0.015, 4, 4, 2)
    sc = rj.flat_compression(mesh, rj.push_hold_release(1e-3, 1.0, 1.0, 3.0), body=rj.Body(kinematics=kinematics), ts=9)
    mat = rj.Material.preset("clay")
    ma = jax.jit(lambda m: rj.simulate(m, sc).force).lower(mat).compile().memory_analysis()
    est = sc.memory_estimate()
    xla = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    assert est["total"] >= xla > 0
    entries = len(mesh.elements) * 12**2
    copies = resources.ELEMENT_COPIES_FINITE if kinematics == "finite" else resources.ELEMENT_COPIES
    assert est["elements"] == copies * entries * 8 and est["total"] == est["bands"] + est["saves"] + est["elements"]


# -- 13. messages -------------------------------------------------------------------
def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("rheojax ")


def test_an_instrument_typo_lists_the_instruments(tmp_path, capsys):
    text = (EX / "disk_two_instruments.toml").read_text()
    assert 'instrument = "upper"' in text
    f = scenario_file(tmp_path, text.replace('instrument = "upper"', 'instrument = "uper"'))
    rc, err = run(["simulate", f, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "'uper'" in (line := one_line_error(err)) and "have [" in line and "'upper'" in line


def test_force_data_past_the_end_time_name_the_file(tmp_path, capsys):
    exp = experiment_copy(tmp_path, force_rows=lambda rows: [*rows, "400.0,0.0"])
    rc, err = run(["fit", exp, "--route", "analytic", "--out", tmp_path / "o"], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert "force.csv: the force data run to t = 400 s, past the protocol's end_time = 300 s" in line


def test_the_csv_simulate_writes_can_be_read_back_as_data(tmp_path, capsys):
    assert run(["simulate", EX / "clay_flat.toml", "--out", tmp_path / "o", "--quiet", "--no-plots"], capsys)[0] == 0
    csv = tmp_path / "o" / "force.csv"
    t_all = np.loadtxt(csv, delimiter=",", skiprows=2)  # the units line, the header
    assert np.all(np.diff(t_all[:, 0]) > 0)  # one row per time: a unique index
    t, f = read_force_csv(csv)
    assert np.array_equal(t, t_all[:, 0]) and np.array_equal(f, t_all[:, 1])
    # the release: the row holds the right limit, the units line the left one
    z = np.load(tmp_path / "o" / "result.npz")
    k = int(np.flatnonzero(np.diff(z["t"]) == 0)[0])
    row = int(np.flatnonzero(t == z["t"][k])[0])
    assert f[row] == z["force"][k + 1]
    head = csv.read_text().splitlines()[0]
    before = float(z["force"][k])
    assert f"at t = {float(z['t'][k])!r} s a jump (the row: after it; before it: force {before!r} N)" in head


def test_no_snapshots_writes_no_blank_figure(tmp_path, capsys):
    f = scenario_file(tmp_path, FLAT + "\n[output]\nsnapshots = []\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        warnings.filterwarnings("ignore", category=rj.LargeStrainWarning)
        rc, _ = run(["simulate", f, "--out", tmp_path / "o", "--quiet"], capsys)
    assert rc == 0 and not (tmp_path / "o" / "snapshots.png").exists()
    assert (tmp_path / "o" / "simulation.png").exists()
    g = scenario_file(tmp_path, FLAT + "\n[output]\nsnapshots = [30.0]\n", "g.toml")
    rc, err = run(["simulate", g, "--out", tmp_path / "o2"], capsys)
    assert rc == 2 and "snapshots [30.0] lie outside the run [0, 20] s" in one_line_error(err)


def test_the_status_line_shows_simulated_time_and_steps_not_an_eta():
    import io

    buf = io.StringIO()
    mon = monitor_mod.RunMonitor(20.0, stream=buf)
    mon.on_step(2.5)
    line = buf.getvalue().strip()
    assert line.startswith("t = 2.5 s of 20 s · 1 steps · ") and line.endswith(" s")
    assert "<" not in line and "%" not in line


def test_in_a_notebook_the_progress_is_a_tqdm_bar(flat_mesh, body, protocol, monkeypatch):
    """In a Jupyter kernel (where a status line on stderr is lost) the default display
    is tqdm's auto bar; it runs to the end time and is closed at the end."""
    import io

    assert not monitor_mod.RunMonitor(20.0).bar  # not in a kernel: the status line

    class Kernel:
        config = {"IPKernelApp": {}}

    monkeypatch.setitem(sys.modules, "IPython", type(sys)("IPython"))
    monkeypatch.setattr(sys.modules["IPython"], "get_ipython", lambda: Kernel(), raising=False)
    buf = io.StringIO()
    mon = monitor_mod.RunMonitor(protocol.end_time, stream=buf)
    assert mon.bar
    sc = rj.flat_compression(flat_mesh, protocol, body=body)
    rj.simulate(rj.Material.preset("clay"), sc, progress=mon)
    shown = buf.getvalue()
    assert "simulate: 100%" in shown and "steps" in shown and "t = " not in shown, shown
    assert mon._bar is None  # closed


def test_the_cli_says_it_is_compiling(tmp_path, capsys):
    rc, err = run(["simulate", EX / "clay_flat.toml", "--out", tmp_path / "o", "--no-plots"], capsys)
    assert rc == 0 and "91 nodes, quasi-static: compiling the simulation" in err


# -- 14. compilation cache ------------------------------------------------------------
def test_a_second_cli_run_reads_the_compilation_cache(tmp_path):
    """With --no-progress (no host callbacks, which JAX does not cache; such a run
    keeps no partial result when interrupted)."""
    env = {**os.environ, "RHEOJAX_CACHE_DIR": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "rheojax.cli", "simulate", str(EX / "clay_flat.toml"), "--quiet", "--no-plots"]
    cmd.append("--no-progress")
    walls = []
    for k in range(2):
        t0 = time.perf_counter()
        subprocess.run([*cmd, "--out", str(tmp_path / f"o{k}")], env=env, check=True, capture_output=True)
        walls.append(time.perf_counter() - t0)
        if k == 0:
            entries = {p.name for p in (tmp_path / "cache").iterdir()}
            assert any(n.startswith("jit__simulate") for n in entries), entries
    # the simulation's compilation (~4 s here) is read back, not redone
    assert walls[1] < walls[0] - 1.5, walls


def test_no_cache_leaves_the_cache_alone(tmp_path, monkeypatch):
    import argparse

    from rheojax import cli

    monkeypatch.setenv("RHEOJAX_CACHE_DIR", str(tmp_path / "c"))
    assert cli.cache_dir() == tmp_path / "c"
    cli._process.enable_cache(argparse.Namespace(no_cache=True))
    assert not (tmp_path / "c").exists()


def test_many_monitored_runs_leave_no_threads(flat_mesh, body, protocol):
    before = threading.active_count()
    sc = rj.flat_compression(flat_mesh, protocol, body=body)
    for _ in range(2):
        rj.simulate(rj.Material.preset("clay"), sc, progress=monitor_mod.RunMonitor(sc.end_time, stream=None))
    assert threading.active_count() == before
