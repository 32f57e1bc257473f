"""`pilco collect` through the CLI, on the MuJoCo cart-pole and on a python system."""

from __future__ import annotations

import json

import numpy as np
from mcap.reader import make_reader

from pilco_cli.rundir import RunDir
from pilco_cli.trials import read_trial
from tests.cli.conftest import CARTPOLE, PYTHON_SYSTEM, user_error


def init(cli, run, *args):
    r = cli("init", CARTPOLE, "--run", run, *args)
    assert r.exit_code == 0, r.output


def test_cartpole_trial_readable_with_plain_mcap(cli, tmp_path):
    """The issue's check: 40 steps (4 s) of 4-D states 0.1 s apart, |u| <= 10 N, schemas
    everywhere."""
    run = tmp_path / "R"
    init(cli, run)
    r = cli("collect", run, "--random")
    assert r.exit_code == 0, r.output
    path = run / "trials" / "trial-000.mcap"
    with open(path, "rb") as f:  # no project code below
        reader = make_reader(f)
        summary = reader.get_summary()
        records = list(reader.iter_messages())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    for ch in summary.channels.values():
        assert ch.schema_id in summary.schemas
        assert summary.schemas[ch.schema_id].encoding == "jsonschema"
    steps = [json.loads(m.data) for _, _, m in records]
    assert len(steps) == 41  # 40 steps: x_0 .. x_40
    states = np.array([s["state"] for s in steps])
    controls = np.array([s["control"] for s in steps[:-1]])
    assert states.shape == (41, 4) and controls.shape == (40, 1)
    assert "control" not in steps[-1]
    assert np.allclose(np.diff([s["t"] for s in steps]), 0.1, rtol=0, atol=1e-12)
    assert np.all(np.diff([m.log_time for _, _, m in records]) == 100_000_000)
    assert np.all(np.abs(controls) <= 10.0) and np.abs(controls).max() > 1.0
    assert np.all(np.abs(states[0]) < 0.6)  # x0 ~ N(0, 0.1^2 I)
    assert np.abs(states[:, 3]).max() > 0.05  # the random force moved the pole
    p = meta["pilco"]
    assert (p["scenario"], p["dt"], p["source"], p["seed"]) == ("cartpole", "0.1", "random", "0")
    assert json.loads(p["state_names"]) == ["x", "x_dot", "theta_dot", "theta"]
    ledger = RunDir.open(run).ledger
    assert [(t.index, t.file, t.source, t.steps) for t in ledger.trials] == [
        (0, "trials/trial-000.mcap", "random", 40)
    ]
    assert ledger.stages["collect"].state == "done"


def test_collect_is_idempotent_and_trials_adds(cli, tmp_path):
    run = tmp_path / "R"
    init(cli, run)
    cli("collect", run, "--random")
    r = cli("collect", run, "--random")
    assert r.exit_code == 0 and "nothing to do" in r.stdout
    r = cli("collect", run, "--random", "--trials", 2)
    assert r.exit_code == 0, r.output
    assert [t.file for t in RunDir.open(run).ledger.trials] == [
        f"trials/trial-00{k}.mcap" for k in range(3)
    ]
    a, b = (read_trial(run / "trials" / f"trial-00{k}.mcap") for k in (0, 1))
    assert not np.allclose(a.controls, b.controls)


def test_same_seed_same_trials(cli, tmp_path):
    for name, seed in (("A", 0), ("B", 0), ("C", 1)):
        init(cli, tmp_path / name, "--seed", seed)
        cli("collect", tmp_path / name, "--random", "--trials", 2)
    tr = {
        n: [read_trial(tmp_path / n / "trials" / f"trial-00{k}.mcap") for k in (0, 1)]
        for n in "ABC"
    }
    for a, b in zip(tr["A"], tr["B"], strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.controls, b.controls)
    assert not np.allclose(tr["A"][0].controls, tr["C"][0].controls)


def test_python_system_and_nan_refused(cli, write, tmp_path):
    run = tmp_path / "P"
    assert (
        cli("init", write("p.toml", PYTHON_SYSTEM.format(cls="Pendulum")), "--run", run).exit_code
        == 0
    )
    assert cli("collect", run, "--random").exit_code == 0
    tr = read_trial(run / "trials" / "trial-000.mcap")
    assert tr.states.shape == (11, 2) and np.all(np.abs(tr.controls) <= 2.0)
    assert tr.info.scenario == "tests.cli.fakesys:Pendulum"

    run = tmp_path / "N"
    cli("init", write("n.toml", PYTHON_SYSTEM.format(cls="NaNPendulum")), "--run", run)
    user_error(cli("collect", run, "--random"), "refusing to write", "trial-000.mcap", "non-finite")
    assert not list(run.glob("trials/*"))
    ledger = RunDir.open(run).ledger
    assert ledger.trials == [] and ledger.stages["collect"].state == "pending"


def test_collect_error_paths(cli, tmp_path):
    run = tmp_path / "R"
    user_error(cli("collect", run, "--random"), "is not a run directory", "pilco init")
    init(cli, run)
    user_error(cli("collect", run), "--random, or --policy III")
    err = user_error(cli("collect", run, "--random", "--policy", 1), "use one of them")
    assert "--random and --policy 1 exclude each other" in err and "say how" not in err
    user_error(cli("collect", run, "--policy", 1), "not available until a policy exists")
    snap = run / "config.toml"
    snap.write_text(snap.read_text().replace("restarts = 2", "restarts = 3"))
    user_error(cli("collect", run, "--random"), "was changed after `pilco init`")
    assert cli("collect", run, "--random", "--trials", 0).exit_code == 2  # typer's range check
