"""`pilco rollout --confirm` (ask before the trial) and `--dry-run` (print, touch nothing)."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from core.rollout import policy_controller
from pilco_cli.app import app
from pilco_cli.artifacts import load_policy, load_prediction
from pilco_cli.rundir import RunDir
from pilco_cli.trials import read_trial
from tests.cli.conftest import PENDULUM, user_error

FAST = (
    "system.horizon=1.0",
    "model.restarts=0",
    "model.max_iter=20",
    "policy.n_basis=5",
    "optimizer.max_iter=5",
)
PROMPT = "Run this trial on the system? [y/N]"


def invoke(*args, input=None):
    return CliRunner().invoke(app, [str(a) for a in args], input=input)


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A pendulum run (10-step trials) with the policy of iteration 1 optimised, not rolled out."""
    path = tmp_path_factory.mktemp("confirm") / "R"
    args = ["init", PENDULUM, "--run", path]
    for item in FAST:
        args += ["--set", item]
    ok(invoke(*args))
    ok(invoke("collect", path, "--random"))
    ok(invoke("fit", path))
    ok(invoke("optimize", path))
    return path


@pytest.fixture
def run(base, tmp_path):
    """A fresh copy of the base run for one test."""
    path = tmp_path / "R"
    shutil.copytree(base, path)
    return path


def snapshot(path):
    """Every file under ``path`` (hidden ones included) with its bytes."""
    return {p.relative_to(path): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def table_rows(out):
    """The rows of the prediction table: lists of cells split on two or more spaces."""
    lines = out.splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:1] == ["t"])
    header = re.split(r"\s{2,}", lines[start].strip())
    rows = []
    for line in lines[start + 1 :]:
        cells = re.split(r"\s{2,}", line.strip())
        if len(cells) != len(header):
            break
        rows.append(cells)
    return header, rows


def pm(cell):
    mean, spread = cell.split(" ± ")
    return float(mean), float(spread)


def close4(printed, value):
    """``printed`` is ``value`` to 4 significant digits."""
    return abs(printed - value) <= 5e-4 * abs(value) + 1e-300


def check_table(out, run):
    """The printed table against prediction.npz and the policy at the predicted means."""
    p, _ = load_prediction(run / "iter-001" / "prediction.npz")
    policy, doc = load_policy(run / "iter-001" / "policy.npz")
    header, rows = table_rows(out)
    assert header == ["t s", "theta_dot", "theta", "E[cost]", "torque"]
    assert len(rows) == 11
    sd = np.sqrt(np.diagonal(p["Sigma"], axis1=1, axis2=2))
    controller = policy_controller(policy, np.array(doc["u_max"]), (1,))
    for t, cells in enumerate(rows):
        assert close4(float(cells[0]), 0.1 * t)
        for j in range(2):
            m, s2 = pm(cells[1 + j])
            assert close4(m, p["mu"][t, j]) and abs(s2 - 2 * sd[t, j]) <= 5e-3 * 2 * sd[t, j]
        c, _ = pm(cells[3])
        assert close4(c, p["cost_mean"][t])
        if t < 10:
            assert close4(float(cells[4]), controller(p["mu"][t])[0]), (t, cells)
        else:
            assert cells[4] == "—"


def test_confirm_no_runs_and_records_nothing(run):
    before = {k: v for k, v in snapshot(run).items() if k.name != ".lock"}
    result = invoke("rollout", run, "--confirm", input="n\n")
    out = ok(result)
    assert "iteration 1: the model's prediction of the trial (10 steps of 0.1 s" in out
    check_table(out, run)
    assert PROMPT in out
    assert out.index(PROMPT) > out.index("E[cost]")  # the table first, then the question
    assert "not run: nothing was run on the system or recorded" in out
    assert "stays pending" in out
    after = {k: v for k, v in snapshot(run).items() if k.name != ".lock"}
    assert after == before
    ledger = RunDir.open(run).ledger
    assert "rollout" not in ledger.iterations[1].stages and len(ledger.trials) == 1


def test_confirm_without_an_answer_is_no(run):
    """End of input (no terminal) aborts: nothing is run."""
    before = {k: v for k, v in snapshot(run).items() if k.name != ".lock"}
    result = invoke("rollout", run, "--confirm", input="")
    assert result.exit_code != 0 and PROMPT in result.output
    assert {k: v for k, v in snapshot(run).items() if k.name != ".lock"} == before


def test_confirm_yes_runs_the_same_trial_as_a_plain_rollout(run, tmp_path):
    plain = tmp_path / "plain"
    shutil.copytree(run, plain)
    ok(invoke("rollout", plain))
    out = ok(invoke("rollout", run, "--confirm", input="y\n"))
    assert PROMPT in out and "iteration 1: trial 1 (trials/trial-001.mcap" in out
    a, b = (
        read_trial(run / "trials" / "trial-001.mcap"),
        read_trial(plain / "trials/trial-001.mcap"),
    )
    assert np.array_equal(a.states, b.states) and np.array_equal(a.controls, b.controls)
    ledger = RunDir.open(run).ledger
    assert ledger.iterations[1].stages["rollout"].state == "done"
    # up to date: nothing to ask
    out = ok(invoke("rollout", run, "--confirm", input="y\n"))
    assert "the rollout is up to date" in out and PROMPT not in out


def test_dry_run_prints_and_touches_nothing(run, monkeypatch):
    import pilco_cli.stages.rollout as stage

    def no_system(*args, **kwargs):
        raise AssertionError("--dry-run built the system")

    monkeypatch.setattr(stage, "build_system", no_system)
    (run / ".lock").unlink()  # left by the commands that made the run
    before = snapshot(run)
    out = ok(invoke("rollout", run, "--dry-run"))
    check_table(out, run)
    assert PROMPT not in out
    assert (
        "dry run: nothing was run on the system and nothing was written; "
        f"`pilco rollout {run}` runs this trial"
    ) in out
    assert snapshot(run) == before  # not even a lock file


def test_dry_run_of_a_done_rollout_and_errors(run, tmp_path):
    ok(invoke("rollout", run))
    out = ok(invoke("rollout", run, "--dry-run", "--iteration", "1"))
    assert "the rollout of iteration 1 is already done" in out and "--force` runs it again" in out
    user_error(invoke("rollout", run, "--dry-run", "--confirm"), "exclude each other")
    user_error(
        invoke("rollout", run, "--dry-run", "--iteration", "2"),
        "iteration 2 has no policy",
        "pilco optimize",
    )
    fresh = tmp_path / "fresh"
    ok(invoke("init", PENDULUM, "--run", fresh))
    user_error(invoke("rollout", fresh, "--dry-run"), "no policy has been optimised")
