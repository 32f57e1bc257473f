"""`pilco repair` and the health check beyond the fault suite: old runs without hashes, what
cannot be re-created (imported trials, a real machine), a re-creation that differs, the stages'
own errors on damaged inputs, and `pilco status`'s progress line."""

from __future__ import annotations

import json
import shutil

import pytest

from pilco_cli.rundir import RunDir
from tests.cli.conftest import PENDULUM, PYTHON_SYSTEM, user_error
from tests.cli.test_run import ok, tiny


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny pendulum run with one extra trial of the policy of iteration 1."""
    from typer.testing import CliRunner

    from pilco_cli.app import app

    path = tmp_path_factory.mktemp("repair") / "ref"
    for args in (("run", PENDULUM, "--run", path, *tiny()), ("collect", path, "--policy", 1)):
        r = CliRunner().invoke(app, [str(a) for a in args])
        assert r.exit_code == 0, r.output
    return path


def copy(src, tmp_path):
    run = tmp_path / "R"
    shutil.copytree(src, run)
    return run


def strip_hashes(run):
    """run.json as a run made before hashes and training trials were recorded."""
    doc = json.loads((run / "run.json").read_text())
    for t in doc["trials"]:
        del t["sha256"]
    for it in doc["iterations"].values():
        for rec in it["stages"].values():
            del rec["files"]
            rec["figures"].pop("trials", None)
    for rec in doc["stages"].values():
        del rec["files"]
    (run / "run.json").write_text(json.dumps(doc, indent=2))


def test_old_run_without_hashes_is_checked_for_readability(cli, finished, tmp_path):
    run = copy(finished, tmp_path)
    strip_hashes(run)
    assert "health healthy" in ok(cli("status", run))
    original = (run / "trials" / "trial-001.mcap").read_bytes()
    (run / "trials" / "trial-001.mcap").write_bytes(original[:1000])
    (run / "iter-001" / "policy.json").write_text("{")
    r = cli("status", run)
    user_error(r, "2 damaged artifact(s)")
    assert "damaged trials/trial-001.mcap: unreadable (" in r.stdout
    assert "damaged iter-001/policy.json: unreadable (" in r.stdout
    out = ok(cli("repair", run))
    assert "re-created trials/trial-001.mcap" in out and "redid the optimize of iteration 1" in out
    assert (run / "trials" / "trial-001.mcap").read_bytes() == original
    ledger = RunDir.open(run).ledger
    assert ledger.trials[1].sha256 is not None  # recorded now
    assert ledger.iterations[1].stages["optimize"].files  # the redone stage records them
    # a model whose training trials are not recorded and have changed since (trial 3 came
    # later): refused before anything is trained or written
    model = run / "iter-002" / "model.npz"
    model.write_bytes(b"")
    before = (run / "run.json").read_bytes()
    user_error(
        cli("repair", run), "iter-002/model.npz: cannot remake the model as it was", "--force"
    )
    assert model.read_bytes() == b"" and (run / "run.json").read_bytes() == before


def test_a_recreated_trial_that_differs_is_not_put_in_place(cli, finished, tmp_path):
    run = copy(finished, tmp_path)
    rd = RunDir.open(run)
    rd.ledger.trials[0].sha256 = "0" * 64  # as if recorded by another version of the system
    rd.save_ledger()
    (run / "trials" / "trial-000.mcap").unlink()
    user_error(cli("repair", run), "re-created trial differs from the one recorded", "left as")
    assert not (run / "trials" / "trial-000.mcap").exists()
    assert not list(run.rglob("*.tmp"))


def test_imported_trials_are_not_recreated(cli, finished, tmp_path):
    run = tmp_path / "I"
    ok(cli("init", PENDULUM, "--run", run, *tiny()))
    ok(cli("import", run, finished / "trials" / "trial-000.mcap"))
    (run / "trials" / "trial-000.mcap").unlink()
    r = cli("status", run)
    user_error(r, "1 damaged artifact(s)")
    assert "an imported trial (from trial-000.mcap) cannot be re-created" in r.stdout
    user_error(cli("run", run), "trials/trial-000.mcap (missing", "`pilco status")
    user_error(cli("repair", run), "1 problem(s) pilco cannot repair", "restore")
    assert not (run / "trials" / "trial-000.mcap").exists()


def test_a_real_machine_is_not_run_again(cli, write, tmp_path):
    config = write("mine.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    run = tmp_path / "M"
    ok(cli("init", config, "--run", run))
    ok(cli("collect", run, "--random"))
    (run / "trials" / "trial-000.mcap").write_bytes(b"MCAP")
    r = cli("status", run)
    user_error(r, "1 damaged artifact(s)")
    assert "trials of a real machine (system.kind = 'python') cannot be re-created" in r.stdout
    user_error(cli("repair", run), "cannot be re-created", "restore trials/trial-000.mcap")
    assert (run / "trials" / "trial-000.mcap").read_bytes() == b"MCAP"


def test_stages_name_a_damaged_input_and_its_fix(cli, finished, tmp_path):
    run = copy(finished, tmp_path)
    (run / "iter-002" / "model.npz").write_bytes(b"PK")
    user_error(
        cli("optimize", run, "--iteration", 2, "--force"),
        "iter-002/model.npz: cannot be read: truncated or corrupt",
        f"`pilco fit {run} --iteration 2 --force`",
    )
    (run / "iter-001" / "policy.npz").unlink()
    user_error(
        cli("rollout", run, "--iteration", 1, "--force"),
        "iter-001/policy.npz: missing",
        f"`pilco optimize {run} --iteration 1 --force`",
    )
    (run / "trials" / "trial-000.mcap").unlink()
    user_error(
        cli("fit", run, "--iteration", 1, "--force"),
        "trial-000.mcap not found",
        f"`pilco repair {run}` re-creates it",
    )
    ledger = RunDir.open(run).ledger
    assert all(r.state == "done" for it in ledger.iterations.values() for r in it.stages.values())
    out = ok(cli("repair", run))
    assert "healthy (3 damaged artifact(s) re-created)" in out


def test_status_says_where_the_run_stands(cli, finished, tmp_path):
    run = tmp_path / "P"
    ok(cli("init", PENDULUM, "--run", run, *tiny()))
    out = ok(cli("status", run))
    assert f"state  in progress: next 1 random trial(s); `pilco run {run}` continues" in out
    assert "health healthy" in out
    ok(cli("collect", run, "--random"))
    assert "in progress: next the fit of iteration 1;" in ok(cli("status", run))
    rd = RunDir.open(run)
    rd.stage_record("fit", 1).state = "running"
    rd.save_ledger()
    assert "next the fit of iteration 1 (interrupted)" in ok(cli("status", run))
    # finished: loop.iterations done, not solved
    done = copy(finished, tmp_path)
    out = ok(cli("status", done))
    assert "state  finished: 2 iteration(s) done (loop.iterations = 2) without 3 successful" in out
    assert f"`pilco run {done} --iterations 3` learns further" in out
    assert f"`pilco report {done}` and `pilco view {done}` show it" in out
    # solved: the last loop.success.consecutive trials succeeded (pilco run's rule)
    rd = RunDir.open(done)
    for t in rd.ledger.trials[-3:]:
        t.figures["success"] = True
    rd.save_ledger()
    out = ok(cli("status", done))
    assert "state  solved: the last 3 trial(s) succeeded" in out
    out = ok(cli("run", done))
    assert "already finished: it was solved" in out and "the last 3 trial(s) succeeded" in out
