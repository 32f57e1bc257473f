"""`pilco import`: CSV and MCAP trials from elsewhere, every rejection rule, all-or-nothing, fit."""

from __future__ import annotations

import json

import numpy as np
import pytest

import pilco_cli.stages.importer as importer
from core.rollout import random_controller, run_trial
from pilco_cli.lock import RunLock
from pilco_cli.rundir import RunDir
from pilco_cli.trials import TrialInfo, read_trial, write_trial
from tests.cli.conftest import PYTHON_SYSTEM, user_error
from tests.cli.fakesys import Pendulum

COLUMNS = ("t", "theta_dot", "theta", "torque")
FAST = ("model.restarts=0", "model.max_iter=20", "policy.n_basis=5", "optimizer.max_iter=5")


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


@pytest.fixture
def run(cli, write, tmp_path):
    """A run of the numpy pendulum of tests/cli/fakesys.py (dt 0.1 s, 10 steps, |u| <= 2)."""
    config = write("fake.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    path = tmp_path / "R"
    args = ["init", config, "--run", path]
    for item in FAST:
        args += ["--set", item]
    ok(cli(*args))
    return path


def recorded(T, seed=0):
    """A trial of T steps of the fake pendulum with random controls: states, controls."""
    system = Pendulum(dt=0.1, init_mean=[0.0, 0.0], init_std=[0.1, 0.1], noise_std=0.01)
    rng = np.random.default_rng(seed)
    return run_trial(system, random_controller(rng, system.u_max), T, rng)


def csv_text(states, controls, t, columns=COLUMNS):
    """CSV in the documented format (every number written exactly, by repr)."""
    T = controls.shape[0]
    values = {"t": t, "theta_dot": states[:, 0], "theta": states[:, 1]}
    lines = [",".join(columns)]
    for k in range(T + 1):
        cells = [
            (repr(float(controls[k, 0])) if k < T else "")
            if c == "torque"
            else repr(float(values[c][k]))
            for c in columns
        ]
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def good_csv(write, name="good.csv", T=7, seed=0, t0=100.0, columns=COLUMNS):
    states, controls = recorded(T, seed)
    t = t0 + 0.1 * np.arange(T + 1)
    return write(name, csv_text(states, controls, t, columns)), states, controls


def snapshot(run):
    """run.json's bytes and the trial files, to show that nothing changed."""
    return (run / "run.json").read_bytes(), sorted(p.name for p in (run / "trials").glob("*"))


def test_csv_and_mcap_import_then_fit(cli, run, write, tmp_path):
    # a CSV (columns in another order, starting at t = 100 s, 7 steps, not the horizon's 10)
    path, states, controls = good_csv(write, columns=("theta", "t", "torque", "theta_dot"))
    # and an MCAP trial of 12 steps, recorded by another pilco (source random, another seed)
    s2, u2 = recorded(12, seed=5)
    info = TrialInfo(
        scenario="elsewhere",
        dt=0.1,
        seed=99,
        source="random",
        state_names=("theta_dot", "theta"),
        control_names=("torque",),
        u_max=(2.0,),
    )
    write_trial(tmp_path / "other.mcap", s2, u2, info)
    out = ok(cli("import", run, path, tmp_path / "other.mcap"))
    assert "trial 0: trials/trial-000.mcap (7 steps of 0.1 s, imported from" in out
    assert "trial 1: trials/trial-001.mcap (12 steps of 0.1 s, imported from" in out
    ledger = RunDir.open(run).ledger
    assert [(t.index, t.source, t.steps) for t in ledger.trials] == [
        (0, "imported", 7),
        (1, "imported", 12),
    ]
    assert ledger.trials[0].figures["imported_from"] == "good.csv"
    for k, (x, u) in enumerate([(states, controls), (s2, u2)]):
        trial = read_trial(run / "trials" / f"trial-{k:03d}.mcap")
        np.testing.assert_array_equal(trial.states, x)
        np.testing.assert_array_equal(trial.controls, u)
        np.testing.assert_allclose(trial.t, 0.1 * np.arange(len(x)), atol=1e-12)
        assert trial.info.source == "imported" and trial.info.seed == ledger.seed
        assert trial.info.scenario == "tests.cli.fakesys:Pendulum"
    # fit trains on the imported trials alone, whatever their lengths
    ok(cli("fit", run))
    doc = json.loads((run / "iter-001" / "model.json").read_text())
    assert doc["n"] == 7 + 12
    assert doc["trials"] == ["trials/trial-000.mcap", "trials/trial-001.mcap"]
    # a random trial afterwards gets the next index and joins the training set
    ok(cli("collect", run, "--random"))
    assert [t.index for t in RunDir.open(run).ledger.trials] == [0, 1, 2]
    assert "refitting" in ok(cli("fit", run))
    assert json.loads((run / "iter-001" / "model.json").read_text())["n"] == 7 + 12 + 10


def test_the_same_file_twice_is_imported_once(cli, run, write):
    path, _, _ = good_csv(write)
    ok(cli("import", run, path))
    before = snapshot(run)
    out = ok(cli("import", run, path))
    assert f"{path}: already imported as trials/trial-000.mcap: skipped" in out
    assert snapshot(run) == before
    copy = write("copy.csv", path.read_text())  # same bytes, another name: same trial
    assert "skipped" in ok(cli("import", run, copy, path))
    assert snapshot(run) == before


def test_the_same_trial_in_other_bytes_is_imported_once(cli, run, write, tmp_path):
    path, _, _ = good_csv(write)
    ok(cli("import", run, path))
    before = snapshot(run)
    text = path.read_text()
    # a byte-order mark, Windows line endings, the columns reordered, the times shifted
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    crlf = tmp_path / "crlf.csv"
    crlf.write_bytes(text.replace("\n", "\r\n").encode("utf-8"))
    states, controls = recorded(7, 0)
    moved = write("moved.csv", csv_text(states, controls, 3.0 + 0.1 * np.arange(8), COLUMNS[::-1]))
    out = ok(cli("import", run, bom, crlf, moved))
    for p in (bom, crlf, moved):
        assert f"{p}: already imported as trials/trial-000.mcap: skipped" in out
    assert snapshot(run) == before
    # twice in one call: the second is skipped; another trial is not
    other, _, _ = good_csv(write, "other.csv", seed=1)
    other_bom = tmp_path / "other-bom.csv"
    other_bom.write_bytes(b"\xef\xbb\xbf" + other.read_bytes())
    out = ok(cli("import", run, other, other_bom))
    assert f"{other_bom}: already imported as {other}: skipped" in out
    assert [t.figures["imported_from"] for t in RunDir.open(run).ledger.trials] == [
        "good.csv",
        "other.csv",
    ]


def _rows(text):
    return text.splitlines()


def _set_cell(text, row, column, value):
    """``text`` with the cell at spreadsheet ``row`` (1 = header) and ``column`` replaced."""
    lines = _rows(text)
    cells = lines[row - 1].split(",")
    cells[COLUMNS.index(column)] = value
    lines[row - 1] = ",".join(cells)
    return "\n".join(lines) + "\n"


def _bad(text):
    """Mutations of a good 7-step CSV (rows 2..9): (name, new text, expected needles)."""
    lines = _rows(text)
    late = [line.split(",") for line in lines]
    late[5][0] = repr(float(late[5][0]) + 0.03)  # row 6 comes 0.03 s late
    return [
        (
            "missing",
            "\n".join(",".join(c for c in line.split(",")[:3]) for line in lines),
            ["header (row 1)", "missing column(s) torque", "t,theta_dot,theta,torque"],
        ),
        (
            "extra",
            "\n".join([lines[0] + ",pressure"] + [line + ",1" for line in lines[1:]]),
            ["header (row 1)", "unknown column(s) pressure"],
        ),
        (
            "trailing-comma",
            "\n".join(line + "," for line in lines),
            ["header (row 1)", "unknown column(s) (empty name)"],
        ),
        (
            "renamed",
            text.replace("theta_dot", "omega", 1),
            ["missing column(s) theta_dot; unknown column(s) omega"],
        ),
        ("duplicate", text.replace("theta_dot", "theta", 1), ["column(s) theta appear more"]),
        ("word", _set_cell(text, 5, "theta", "abc"), ["row 5, column theta", "'abc' is not a num"]),
        (
            "nan",
            _set_cell(text, 4, "theta_dot", "nan"),
            ["row 4, column theta_dot", "not a finite"],
        ),
        ("inf", _set_cell(text, 3, "torque", "-inf"), ["row 3, column torque", "not a finite"]),
        (
            "late",
            "\n".join(",".join(c) for c in late),
            ["row 6, column t", "is not the run's system.dt = 0.1 s", "2 bad step(s)"],
        ),
        (
            "bound",
            _set_cell(text, 7, "torque", "2.5"),
            ["row 7, column torque", "control 2.5 is outside the bounds ±2"],
        ),
        (
            "last-control",
            _set_cell(text, 9, "torque", "0.5"),
            ["row 9, column torque", "last row (the final state) must leave its control"],
        ),
        (
            "gap-control",
            _set_cell(text, 4, "torque", ""),
            ["row 4, column torque", "empty control cell"],
        ),
        ("empty-state", _set_cell(text, 8, "theta", " "), ["row 8, column theta", "empty cell"]),
        (
            "short-row",
            "\n".join(lines[:4] + [lines[4].rsplit(",", 1)[0]] + lines[5:]),
            ["row 5", "3 cells, but the header has 4 columns"],
        ),
        (
            "blank-row",
            "\n".join(lines[:4] + [""] + lines[4:]),
            ["row 5", "empty, but the header has 4"],
        ),
        ("one-row", "\n".join(lines[:2]), ["1 row(s) after the header", "at least 2"]),
        ("empty", "", ["empty; expected a header t,theta_dot,theta,torque"]),
        ("semicolons", text.replace(",", ";"), ["must be comma-separated"]),
    ]


def test_each_bad_csv_gets_one_message_and_nothing_changes(cli, run, write, tmp_path):
    good, _, _ = good_csv(write)
    cases = _bad(good.read_text())
    before = snapshot(run)
    for name, text, needles in cases:
        path = write(f"{name}.csv", text)
        err = user_error(cli("import", run, good, path), f"{path}: ", *needles)
        assert "1 of 2 file(s) rejected, nothing was imported" in err, (name, err)
        assert str(good) not in err, (name, err)  # the good file is not blamed
        assert len(err.strip().splitlines()) == 2, (name, err)  # the summary and one line
        assert snapshot(run) == before, name
    # every bad file at once: one line each
    paths = [tmp_path / f"{name}.csv" for name, _, _ in cases]
    err = user_error(cli("import", run, *paths))
    assert f"{len(cases)} of {len(cases)} file(s) rejected" in err
    lines = err.strip().splitlines()[1:]
    assert [line.split(": ")[0].strip() for line in lines] == [str(p) for p in paths]
    assert snapshot(run) == before


def test_bad_mcap_files(cli, run, write, tmp_path):
    s, u = recorded(5)
    base = dict(
        scenario="x",
        dt=0.1,
        seed=0,
        source="random",
        state_names=("theta_dot", "theta"),
        control_names=("torque",),
        u_max=(2.0,),
    )
    cases = {}
    for name, changes, needles in [
        ("names", dict(state_names=("w", "theta")), ["field state_names", "[w, theta]"]),
        ("order", dict(state_names=("theta", "theta_dot")), ["field state_names", "same order"]),
        ("controls", dict(control_names=("force",)), ["field control_names", "[force]"]),
        ("dt", dict(dt=0.05), ["field dt", "says dt = 0.05 s"]),
    ]:
        write_trial(tmp_path / f"{name}.mcap", s, u, TrialInfo(**{**base, **changes}))
        cases[name] = needles
    # controls beyond the run's bounds (the file's own u_max is larger)
    write_trial(tmp_path / "bound.mcap", s, u * 2, TrialInfo(**{**base, "u_max": (4.0,)}))
    k = int(np.argmax(np.abs(u[:, 0]) * 2 > 2.0))
    cases["bound"] = [f"message {k}, torque", "outside the bounds ±2"]
    # irregular time stamps
    t = 0.1 * np.arange(6)
    t[3:] += 0.05
    write_trial(tmp_path / "time.mcap", s, u, TrialInfo(**base), t=t)
    cases["time"] = ["message 3, t", "is not the run's system.dt"]
    # a truncated file, and something that is not MCAP at all
    data = (tmp_path / "names.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    cases["cut"] = ["file: cannot be read as an MCAP trial: it is truncated or corrupt"]
    write("text.mcap", "t,theta\n")
    cases["text"] = ["file: cannot be read as an MCAP trial"]
    before = snapshot(run)
    for name, needles in cases.items():
        path = tmp_path / f"{name}.mcap"
        user_error(cli("import", run, path), f"{path}: ", *needles)
        assert snapshot(run) == before
    missing = tmp_path / "nope.csv"
    user_error(cli("import", run, missing), f"{missing}: file: not found")


def test_tolerances(cli, run, write):
    states, controls = recorded(6)
    jitter = np.random.default_rng(1).uniform(-0.005, 0.005, 7)  # up to 5% of dt
    t = 0.1 * np.arange(7) + jitter
    path = write("jitter.csv", csv_text(states, controls, t))
    user_error(cli("import", run, path), "tolerance 0.001 · dt")
    ok(cli("import", run, path, "--dt-tol", "0.2"))
    # a control a hair above the bound (rounding on the machine) is put on the bound
    controls = controls.copy()
    controls[2, 0] = 2.0 * (1 + 1e-9)
    path = write("edge.csv", csv_text(states, controls, 0.1 * np.arange(7)))
    ok(cli("import", run, path))
    trial = read_trial(run / "trials" / "trial-001.mcap")
    assert trial.controls[2, 0] == 2.0


def test_trials_of_a_policy_run_on_the_machine(cli, run, write):
    a, _, _ = good_csv(write, "a.csv", seed=1)
    user_error(cli("import", run, a, "--iteration", "1"), "has no policy of iteration 1")
    assert RunDir.open(run).ledger.trials == []
    ok(cli("import", run, a))
    ok(cli("fit", run))
    ok(cli("optimize", run))
    b, _, _ = good_csv(write, "b.csv", seed=2)
    ok(cli("import", run, b, "--iteration", "1"))
    rec = RunDir.open(run).ledger.trials[-1]
    assert (rec.index, rec.source, rec.iteration) == (1, "imported", 1)
    trial = read_trial(run / rec.file)
    assert (trial.info.source, trial.info.iteration) == ("imported", 1)


def test_a_failed_write_leaves_nothing(cli, run, write, monkeypatch):
    a, _, _ = good_csv(write, "a.csv", seed=1)
    b, _, _ = good_csv(write, "b.csv", seed=2)
    before = snapshot(run)
    real, calls = importer.write_trial, []

    def failing(path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))  # as atomic_open names it
        real(path, *args, **kwargs)

    monkeypatch.setattr(importer, "write_trial", failing)
    result = cli("import", run, a, b)
    # a full disk is the user's to fix: one error naming the file (it was a traceback)
    user_error(result, f"error: {calls[1]}: No space left on device (ENOSPC); free space")
    assert snapshot(run) == before and len(calls) == 2
    assert RunDir.open(run).ledger.trials == []


def test_user_errors(cli, run, write, tmp_path):
    path, _, _ = good_csv(write)
    user_error(cli("import", tmp_path / "nope", path), "is not a run directory")
    assert cli("import", run, path, "--dt-tol", "-1").exit_code == 2  # typer's own check
    with RunLock(run):
        user_error(cli("import", run, path), "is in use by process")
    assert RunDir.open(run).ledger.trials == []


# ----------------------------------------------------------------------------- size limits


def big_csv(path, rows, seed=0):
    """A valid CSV of ``rows`` rows (random states and controls within the bounds)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(rows, 2))
    u = rng.uniform(-2.0, 2.0, rows)
    with open(path, "w", encoding="utf-8") as f:
        f.write("t,theta_dot,theta,torque\n")
        for k in range(rows):
            last = "" if k == rows - 1 else repr(float(u[k]))
            f.write(f"{0.1 * k!r},{float(x[k, 0])!r},{float(x[k, 1])!r},{last}\n")
    return path


def test_csv_import_memory_is_bounded_by_3x_the_file(tmp_path):
    import tracemalloc

    from pilco_cli.csvtrials import TrialSpec

    path = big_csv(tmp_path / "long.csv", 60_000)  # about 4 MB
    size = path.stat().st_size
    spec = TrialSpec(("theta_dot", "theta"), ("torque",), 0.1, (2.0,))
    tracemalloc.start()
    try:
        trial = importer.read_any(path, spec)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert trial.states.shape == (60_000, 2) and trial.controls.shape == (59_999, 1)
    assert peak <= 3 * size, (peak, size)  # reading the whole text took about 18x


def long_csv(write, name, T, seed=3):
    states, controls = recorded(T, seed)
    return write(name, csv_text(states, controls, 0.1 * np.arange(T + 1))), states, controls


def test_a_recording_far_longer_than_the_horizon_is_refused_unless_told(cli, run, write):
    path, states, controls = long_csv(write, "long.csv", 45)  # the run's trials: 10 steps
    before = snapshot(run)
    err = user_error(
        cli("import", run, path),
        f"{path}: 45 steps, more than 2 x the run's trial length of 10 steps",
        "system.horizon = 1 s",
        "--split cuts it into trials of 10 steps, --allow-long imports it whole",
    )
    assert "nothing was imported" in err
    assert snapshot(run) == before
    # twice the horizon is still fine
    ok(cli("import", run, long_csv(write, "twice.csv", 20, seed=4)[0]))
    before = snapshot(run)
    user_error(cli("import", run, path, "--split", "--allow-long"), "not both")
    assert snapshot(run) == before
    # --split: 4 trials of 10 steps and the remainder of 5 (half the horizon: kept)
    out = ok(cli("import", run, path, "--split"))
    assert f"{path}: 45 steps cut into 5 trial(s) of at most 10 steps" in out
    ledger = RunDir.open(run).ledger
    pieces = ledger.trials[1:]
    assert [t.steps for t in pieces] == [10, 10, 10, 10, 5]
    assert [t.figures["first_step"] for t in pieces] == [0, 10, 20, 30, 40]
    for rec in pieces:
        a = rec.figures["first_step"]
        trial = read_trial(run / rec.file)
        np.testing.assert_array_equal(trial.states, states[a : a + rec.steps + 1])
        np.testing.assert_array_equal(trial.controls, controls[a : a + rec.steps])
        np.testing.assert_allclose(trial.t, 0.1 * np.arange(rec.steps + 1), atol=1e-12)
    # importing it again adds nothing (the same file)
    assert "already imported" in ok(cli("import", run, path, "--split"))
    assert len(RunDir.open(run).ledger.trials) == 6


def test_split_drops_a_short_remainder_and_allow_long_imports_whole(cli, run, write):
    path, _, _ = long_csv(write, "long43.csv", 43)
    out = ok(cli("import", run, path, "--split"))
    assert "cut into 4 trial(s)" in out and "its last 3 step(s) are dropped" in out
    assert [t.steps for t in RunDir.open(run).ledger.trials] == [10, 10, 10, 10]
    other, _, _ = long_csv(write, "long50.csv", 50, seed=6)
    ok(cli("import", run, other, "--allow-long"))
    assert RunDir.open(run).ledger.trials[-1].steps == 50


def test_import_checks_its_memory(cli, run, write):
    path, _, _ = long_csv(write, "long.csv", 45)
    before = snapshot(run)
    user_error(
        cli("import", run, path, "--split", "--max-memory", "1K"),
        "import would need about",
        "1 file(s) of",
        "at most 48 rows of 4 columns",
        "(--max-memory 1K)",
    )
    user_error(cli("import", run, path, "--max-memory", "lots"), "--max-memory 'lots'")
    assert snapshot(run) == before
    ok(cli("import", run, path, "--split", "--max-memory", "1G"))
