"""`pilco export`: the exported evaluator reproduces the run's rollout controls exactly."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from core.export import FORMAT_VERSION, load_policy_file
from pilco_cli.app import app
from pilco_cli.artifacts import load_policy
from pilco_cli.rundir import RunDir
from pilco_cli.trials import read_trial
from tests.cli.conftest import CARTPOLE, user_error

#: A tiny cart-pole run: 10-step trials, 5 basis functions, a short optimisation.
FAST = (
    "system.horizon=1.0",
    "model.restarts=0",
    "model.max_iter=20",
    "policy.n_basis=5",
    "optimizer.max_iter=5",
)


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A cart-pole run after one learning iteration (random trial, fit, optimize, rollout)."""
    path = tmp_path_factory.mktemp("export") / "R"
    args = ["init", CARTPOLE, "--run", path]
    for item in FAST:
        args += ["--set", item]
    ok(invoke(*args))
    ok(invoke("run", path, "--iterations", "1"))
    return path


def snapshot(path):
    return {p.relative_to(path): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_evaluator_reproduces_the_rollout_controls_exactly(run, tmp_path):
    before = snapshot(run)
    out = ok(invoke("export", run, "--out", tmp_path / "policy.json"))
    assert f"iteration 1: wrote {tmp_path / 'policy.json'}" in out
    assert "bit-identical" in out
    assert snapshot(run) == before  # the run directory is not changed (no lock file either)
    policy = load_policy_file(tmp_path / "policy.json")
    # the rollout applied u_t = π(x_t) to the measured x_t; feed the recorded states back
    rd = RunDir.open(run)
    record = next(t for t in rd.ledger.trials if t.source == "policy" and t.iteration == 1)
    trial = read_trial(run / record.file)
    u = np.array([policy(x) for x in trial.states[:-1]])
    assert u.shape == trial.controls.shape == (10, 1)
    assert np.array_equal(u, trial.controls)
    assert len(np.unique(trial.controls)) == 10  # ten different controls, not a constant


def test_file_contents(run, tmp_path):
    ok(invoke("export", run, "--iteration", "1", "--out", tmp_path / "p.json"))
    doc = json.loads((tmp_path / "p.json").read_text(encoding="utf-8"))
    assert (doc["kind"], doc["format_version"], doc["policy_kind"]) == (
        "pilco.policy-export",
        FORMAT_VERSION,
        "rbf",
    )
    policy, pdoc = load_policy(run / "iter-001" / "policy.npz")
    params = doc["parameters"]
    for name in ("centres", "targets", "log_ell"):
        assert np.array_equal(np.array(params[name]), getattr(policy, name)), name
    assert np.array_equal(np.array(params["beta"]), policy.weights)
    assert (params["sf2"], params["sn2"]) == (policy.sf2, policy.sn2)
    assert doc["input"] == {
        "state_names": ["x", "x_dot", "theta_dot", "theta"],
        "angle_indices": [3],
        "input_names": ["x", "x_dot", "theta_dot", "sin(theta)", "cos(theta)"],
    }
    assert doc["squashing"] == {"kind": "sine", "u_max": [10.0]}
    assert doc["bounds"] == {"u_min": [-10.0], "u_max": [10.0]}
    assert doc["control_names"] == ["force"] and doc["dt"] == 0.1
    src = doc["source"]
    assert (src["iteration"], src["policy_file"]) == (1, "iter-001/policy.npz")
    assert src["policy_sha256"] == pdoc["arrays_sha256"]
    assert src["run"] == str(run.resolve()) and src["predicted_J"] == pdoc["predicted_J"]
    assert isinstance(doc["pilco_version"], str) and doc["created"].endswith("+00:00")
    # written atomically: no temporary file is left beside it; a second export replaces it
    ok(invoke("export", run, "--out", tmp_path / "p.json"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json"]


def test_no_policy_yet(tmp_path):
    path = tmp_path / "R"
    ok(invoke("init", CARTPOLE, "--run", path))
    user_error(
        invoke("export", path, "--out", tmp_path / "p.json"),
        "no policy has been optimised yet to export",
        f"`pilco optimize {path}`",
    )
    assert not (tmp_path / "p.json").exists()


def test_bad_arguments(run, tmp_path):
    user_error(
        invoke("export", run, "--iteration", "2", "--out", tmp_path / "p.json"),
        "iteration 2 has no optimised policy",
        f"`pilco optimize {run} --iteration 2`",
    )
    user_error(
        invoke("export", run, "--out", tmp_path / "missing" / "p.json"),
        f"the directory {tmp_path / 'missing'} does not exist",
    )
    user_error(invoke("export", run, "--out", tmp_path), "is a directory; give a file name")
    user_error(invoke("export", tmp_path / "nope", "--out", tmp_path / "p.json"), "not a run")
    assert list(tmp_path.iterdir()) == []
    result = invoke("export", run)
    assert result.exit_code == 2 and "--out" in result.output  # required


def test_damaged_policy_is_a_user_error(run, tmp_path_factory, tmp_path):
    copy = tmp_path_factory.mktemp("damaged") / "R"
    shutil.copytree(run, copy)
    (copy / "iter-001" / "policy.npz").write_bytes(b"not a zip")
    user_error(
        invoke("export", copy, "--out", tmp_path / "p.json"),
        "policy.npz: cannot be read",
        f"pilco optimize {copy} --iteration 1 --force",
    )
