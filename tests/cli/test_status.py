"""`pilco status` and the app itself (version, help, user errors)."""

from __future__ import annotations

from pilco_cli.app import app
from pilco_cli.errors import UserError
from pilco_cli.rundir import RunDir
from tests.cli.conftest import CARTPOLE, user_error


def test_status_tables(cli, tmp_path):
    run = tmp_path / "R"
    cli("init", CARTPOLE, "--run", run)
    r = cli("status", run)
    assert r.exit_code == 0, r.output
    assert "init" in r.stdout and "pending" in r.stdout and "no trials yet" in r.stdout
    cli("collect", run, "--random")
    rd = RunDir.open(run)
    rd.stage_record("fit", 1).state = "done"
    rd.ledger.iterations[1].figures["train_nll"] = -1.25
    rd.ledger.trials[0].figures["cost"] = 17.5
    rd.save_ledger()
    out = cli("status", run).stdout
    for needle in (
        "trial-000.mcap",
        "random",
        "25",
        "fit",
        "train_nll",
        "-1.25",
        "17.5",
        rd.ledger.config_hash[:12],
        "mujoco",
    ):
        assert needle in out, (needle, out)


def test_status_errors(cli, tmp_path):
    user_error(cli("status", tmp_path / "none"), "is not a run directory")
    run = tmp_path / "R"
    cli("init", CARTPOLE, "--run", run)
    (run / "run.json").write_text("{not json")
    user_error(cli("status", run), "run.json: damaged run ledger: Invalid JSON")


def test_version_and_help(cli):
    r = cli("--version")
    assert r.exit_code == 0 and r.stdout.startswith("pilco ")
    r = cli()
    assert "init" in r.output and "collect" in r.output and "status" in r.output
    assert cli("init", "--help").exit_code == 0


def test_user_errors_have_no_traceback_but_bugs_do(cli, monkeypatch):
    import pilco_cli.stages.status as status_stage

    def boom(*a, **k):
        raise UserError("something the user can fix")

    monkeypatch.setattr(status_stage, "status", boom)
    user_error(cli("status", "x"), "error: something the user can fix")

    def bug(*a, **k):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(status_stage, "status", bug)
    from typer.testing import CliRunner

    r = CliRunner().invoke(app, ["status", "x"])
    assert isinstance(r.exception, ZeroDivisionError)  # not swallowed as a user error
