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
from tests.cli.conftest import CARTPOLE, REPO, user_error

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


def one_iteration(tmp_path_factory, name, config, sets):
    """A run of ``config`` with the ``sets`` after one learning iteration (random trial, fit,
    optimize, rollout)."""
    path = tmp_path_factory.mktemp(name) / "R"
    args = ["init", config, "--run", path]
    for item in sets:
        args += ["--set", item]
    ok(invoke(*args))
    ok(invoke("run", path, "--iterations", "1"))
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A cart-pole run after one learning iteration."""
    return one_iteration(tmp_path_factory, "export", CARTPOLE, FAST)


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
        1,  # no guard: the version earlier evaluators read
        "rbf",
    )
    assert "guard" not in doc and FORMAT_VERSION == 2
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


# ----------------------------------------------------------------------------- the guard

#: configs/cartpole_track.toml made tiny, with a track of ±0.2 m on which the guard takes over
#: from the first learned policy at its 4th step (measured), and a low epsilon so that the
#: policy is applied rather than replaced.
TRACK = REPO / "configs" / "cartpole_track.toml"
TRACK_SETS = (
    *FAST,
    "safety.epsilon=1e-6",
    'safety.constraints=[{state = "x", low = -0.2, high = 0.2}]',
)


@pytest.fixture(scope="module")
def guarded_run(tmp_path_factory):
    """A track-limited cart-pole run after one iteration whose trial the guard took over."""
    return one_iteration(tmp_path_factory, "export-guard", TRACK, TRACK_SETS)


def test_guarded_export_replays_the_guarded_trial(guarded_run, tmp_path):
    """The exported policy under its exported guard gives the controls the rollout applied,
    the policy's up to the takeover and the backup's from it, at the same step."""
    before = snapshot(guarded_run)
    out = ok(invoke("export", guarded_run, "--out", tmp_path / "policy.json"))
    assert snapshot(guarded_run) == before
    assert "with the online guard (GP of 10 support points, box on [x], threshold 0.05" in out
    assert "backup u = -20 x - 5 x_dot" in out and ".guarded()" in out
    rd = RunDir.open(guarded_run)
    figures = rd.ledger.iterations[1].stages["rollout"].figures
    assert figures["guarded"] and figures["guard_step"] > 0  # the data make it so
    exported = load_policy_file(tmp_path / "policy.json")
    assert exported.guard is not None and exported.guard.lookahead == 3
    record = next(t for t in rd.ledger.trials if t.source == "policy" and t.iteration == 1)
    trial = read_trial(guarded_run / record.file)
    controller = exported.guarded()
    u = np.array([controller(x) for x in trial.states[: len(trial.controls)]])
    assert np.array_equal(u, trial.controls)
    assert controller.takeover[0] == figures["guard_step"]
    # the policy would have done otherwise after the takeover: the backup was replayed
    step = figures["guard_step"]
    assert not np.array_equal(exported(trial.states[step]), trial.controls[step])


def test_guarded_export_of_a_sparse_model(tmp_path_factory, tmp_path):
    """A sparse model (M = 6 pseudo-inputs of n = 10 points): the guard of the rollout and the
    exported one expand the kernel over the pseudo-inputs, and the replay matches."""
    path = one_iteration(
        tmp_path_factory,
        "export-sparse",
        TRACK,
        (*TRACK_SETS, "model.kind=sparse", "model.inducing=6"),
    )
    out = ok(invoke("export", path, "--out", tmp_path / "policy.json"))
    assert "with the online guard (sparse GP of 6 support points" in out
    exported = load_policy_file(tmp_path / "policy.json")
    rd = RunDir.open(path)
    record = next(t for t in rd.ledger.trials if t.source == "policy" and t.iteration == 1)
    trial = read_trial(path / record.file)
    controller = exported.guarded()
    u = np.array([controller(x) for x in trial.states[: len(trial.controls)]])
    assert np.array_equal(u, trial.controls)
    figures = rd.ledger.iterations[1].stages["rollout"].figures
    step = controller.takeover[0] if controller.takeover else None
    assert step == figures["guard_step"]


def test_no_guard_and_guard_options(guarded_run, run, tmp_path):
    ok(invoke("export", guarded_run, "--no-guard", "--out", tmp_path / "plain.json"))
    doc = json.loads((tmp_path / "plain.json").read_text(encoding="utf-8"))
    assert doc["format_version"] == 1 and "guard" not in doc
    ok(invoke("export", guarded_run, "--guard", "--out", tmp_path / "g.json"))
    assert json.loads((tmp_path / "g.json").read_text(encoding="utf-8"))["format_version"] == 2
    user_error(
        invoke("export", run, "--guard", "--out", tmp_path / "x.json"),
        "--guard: the run's config has no online guard (safety.enabled = false)",
        "export without --guard",
    )
    assert not (tmp_path / "x.json").exists()
