"""`pilco status` and the app itself (version, help, user errors)."""

from __future__ import annotations

from pilco_cli import __code_id__, code_id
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


def test_status_says_which_code_made_the_stages(cli, tmp_path):
    """Each stage records the code id of the process that ran it; status shows it per stage
    and warns when a run's stages were made by more than one version of the code."""
    run = tmp_path / "R"
    cli("init", CARTPOLE, "--run", run)
    cli("collect", run, "--random")
    rd = RunDir.open(run)
    assert [rec.code for rec in rd.ledger.stages.values()] == [__code_id__] * 2
    out = cli("status", run).stdout
    assert f"code     {__code_id__} (this pilco)" in out
    assert out.count(__code_id__) == 3  # the summary line and the two stages' rows
    # a stage resumed by other code
    rd.ledger.stages["collect"].code = "0123456789abcdef"
    rd.save_ledger()
    out = cli("status", run).stdout
    assert (
        "the stages were made by 2 versions of pilco's code: "
        f"{__code_id__} (1 stage(s)), 0123456789abcdef (1 stage(s)); this pilco is {__code_id__}"
    ) in out.replace("\n", " ")
    # a run made before stages recorded it
    for rec in rd.ledger.stages.values():
        rec.code = None
    rd.save_ledger()
    out = cli("status", run).stdout
    assert f"not recorded by the run's stages; this pilco is {__code_id__}" in out


def test_code_id_follows_the_code_files(tmp_path):
    """The fingerprint changes with a .py or .xml file's bytes, a new or renamed file, and
    not with anything else (bytecode caches, data files)."""
    root = tmp_path / "pkg"
    (root / "sub").mkdir(parents=True)
    (root / "a.py").write_text("x = 1\n")
    (root / "sub" / "m.xml").write_text("<mujoco/>")
    first = code_id([root])
    assert len(first) == 16 and int(first, 16) >= 0
    assert code_id([root]) == first
    (root / "sub" / "c.pyc").write_bytes(b"\0cache")
    (root / "notes.txt").write_text("not code")
    assert code_id([root]) == first
    (root / "a.py").write_text("x = 2\n")
    assert code_id([root]) != first
    (root / "a.py").write_text("x = 1\n")
    assert code_id([root]) == first
    (root / "sub" / "m.xml").rename(root / "sub" / "n.xml")
    assert code_id([root]) != first
    (root / "sub" / "n.xml").rename(root / "sub" / "m.xml")
    (root / "b.py").write_text("")
    assert code_id([root]) != first
    assert __code_id__ == code_id()  # the tests run the code on disk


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
