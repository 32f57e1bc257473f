"""`pilco init` through the CLI: snapshot, ledger, re-init, --force, and its error paths."""

from __future__ import annotations

import json

from pilco_cli.config import config_hash, config_values_hash, load_config
from pilco_cli.rundir import RunDir
from tests.cli.conftest import CARTPOLE, PYTHON_SYSTEM, user_error


def test_init_writes_snapshot_and_ledger(cli, tmp_path):
    run = tmp_path / "R"
    r = cli("init", CARTPOLE, "--run", run)
    assert r.exit_code == 0, r.output
    assert "initialised" in r.stdout
    snap = load_config(run / "config.toml")
    assert snap == load_config(CARTPOLE)
    ledger = json.loads((run / "run.json").read_text())
    assert ledger["config_hash"] == config_hash(snap)
    assert ledger["config_values_hash"] == config_values_hash(snap)
    assert ledger["seed"] == 0
    assert ledger["stages"]["init"]["state"] == "done"
    assert ledger["stages"]["collect"]["state"] == "pending"
    assert ledger["versions"]["mujoco"] and ledger["versions"]["pilco"]
    assert ledger["trials"] == [] and ledger["iterations"] == {}


def test_default_run_dir_is_runs_stem_under_cwd(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli("init", CARTPOLE).exit_code == 0
    assert RunDir.open(tmp_path / "runs" / "cartpole").ledger.seed == 0


def test_seed_and_set(cli, tmp_path):
    run = tmp_path / "R"
    r = cli(
        "init",
        CARTPOLE,
        "--run",
        run,
        "--seed",
        7,
        "--set",
        "model.restarts=5",
        "--set",
        "loop.success.window_s=0.5",
    )
    assert r.exit_code == 0, r.output
    snap = load_config(run / "config.toml")
    assert (snap.run.seed, snap.model.restarts, snap.loop.success.window_s) == (7, 5, 0.5)
    assert RunDir.open(run).ledger.seed == 7


def test_same_config_is_a_no_op(cli, tmp_path):
    run = tmp_path / "R"
    cli("init", CARTPOLE, "--run", run)
    before = (run / "run.json").read_bytes()
    r = cli("init", CARTPOLE, "--run", run)
    assert r.exit_code == 0 and "nothing to do" in r.stdout
    assert (run / "run.json").read_bytes() == before


def test_different_config_refused_unless_force(cli, tmp_path):
    run = tmp_path / "R"
    cli("init", CARTPOLE, "--run", run)
    assert cli("collect", run, "--random").exit_code == 0
    user_error(cli("init", CARTPOLE, "--run", run, "--seed", 1), "different config", "--force")
    assert RunDir.open(run).ledger.seed == 0 and len(RunDir.open(run).ledger.trials) == 1
    (run / "mine.txt").write_text("kept")
    r = cli("init", CARTPOLE, "--run", run, "--seed", 1, "--force")
    assert r.exit_code == 0, r.output
    assert "removed" in r.stdout
    ledger = RunDir.open(run).ledger
    assert ledger.seed == 1 and ledger.trials == []
    assert not (run / "trials").exists() and (run / "mine.txt").read_text() == "kept"


def test_non_run_directory_refused(cli, tmp_path):
    (tmp_path / "R").mkdir()
    (tmp_path / "R" / "data.csv").write_text("1,2")
    user_error(cli("init", CARTPOLE, "--run", tmp_path / "R"), "not a pilco run directory")


def test_init_killed_before_run_json_is_redone(cli, tmp_path):
    """An init killed between its config snapshot and run.json left only the snapshot (and
    perhaps a temporary file): the next init completes it instead of refusing."""
    run = tmp_path / "R"
    run.mkdir()
    (run / "config.toml").write_text("# half of an interrupted init\n")
    (run / ".run.json.123.abcd.tmp").write_text("{")
    r = cli("init", CARTPOLE, "--run", run)
    assert r.exit_code == 0, r.output
    assert load_config(run / "config.toml") == load_config(CARTPOLE)
    assert RunDir.open(run).ledger.config_hash == config_hash(load_config(CARTPOLE))
    # anything else in the directory still makes it "not a run directory"
    other = tmp_path / "S"
    other.mkdir()
    (other / "config.toml").write_text("")
    (other / "notes.txt").write_text("mine")
    assert "not a pilco run directory" in user_error(cli("init", CARTPOLE, "--run", other))


def test_misspelled_key_exit_2_names_key_and_suggestion(cli, write, tmp_path):
    bad = write("bad.toml", CARTPOLE.read_text().replace("restarts = 2", "restrats = 2"))
    err = user_error(
        cli("init", bad, "--run", tmp_path / "R"),
        str(bad),
        "model.restrats",
        "did you mean model.restarts?",
    )
    assert err.count("\n") == 1  # one message
    assert not (tmp_path / "R").exists()


def test_bad_value_type_and_bad_set(cli, write, tmp_path):
    bad = write("bad.toml", CARTPOLE.read_text().replace("dt = 0.1 ", 'dt = "fast" '))
    user_error(cli("init", bad), "system.dt", '"fast"', "valid number")
    user_error(
        cli("init", CARTPOLE, "--set", "model.restarts=many"),
        "--set model.restarts=many",
        "valid integer",
    )
    user_error(cli("init", CARTPOLE, "--set", "restarts"), "expected section.key=value")
    user_error(cli("init", tmp_path / "none.toml"), "none.toml not found")


def test_vector_lengths_checked_against_the_system(cli, write, tmp_path):
    text = CARTPOLE.read_text().replace("init_mean = [0.0, 0.0, 0.0, 0.0]", "init_mean = [0, 0]")
    text = text.replace("init_std = [0.1, 0.1, 0.1, 0.1]", "init_std = [0.1, 0.1]")
    user_error(cli("init", write("short.toml", text), "--run", tmp_path / "R"), "short.toml")
    user_error(
        cli("init", CARTPOLE, "--set", "policy.init_log_lengthscales=[0, 0]"),
        "policy.init_log_lengthscales has 2 entries",
        "policy input has 5",
    )
    user_error(
        cli("init", CARTPOLE, "--set", 'model.targets=["x", "phi"]'),
        "model.targets names unknown states ['phi']",
    )
    user_error(
        cli("init", CARTPOLE, "--set", "system.dt=0.015", "--set", "system.horizon=0.3"),
        "MuJoCo system 'cartpole' rejects",
    )


def test_python_system(cli, write, tmp_path):
    ok = write("p.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    assert cli("init", ok, "--run", tmp_path / "R").exit_code == 0
    for cls, needle in [
        ("NoStep", "lacks step"),
        ("NoKeywords", "cannot be called as NoKeywords(dt=..."),
        ("Missing", "has no 'Missing'"),
    ]:
        path = write(f"{cls}.toml", PYTHON_SYSTEM.format(cls=cls))
        user_error(cli("init", path, "--run", tmp_path / cls), needle)
    path = write("m.toml", PYTHON_SYSTEM.format(cls="X").replace("tests.cli.fakesys", "no_mod"))
    user_error(cli("init", path), "cannot import module 'no_mod'")


def _recorded_by_other_defaults(run, values_hash: bool = True, code: str | None = None):
    """Make run.json look written by a pilco with other defaults: its config_hash is not this
    version's hash of the (unedited) snapshot, as after a default changed; without
    ``values_hash`` also as a run made before the values hash was recorded."""
    data = json.loads((run / "run.json").read_text())
    data["config_hash"] = "f" * 64
    if not values_hash:
        del data["config_values_hash"]
    if code is not None:
        data["stages"]["init"]["code"] = code
    (run / "run.json").write_text(json.dumps(data))


def test_a_run_made_under_other_defaults_goes_on(cli, tmp_path):
    """After an upgrade that changed a default, a run's unedited snapshot (which holds the
    run's own values) is still its config: stages run, re-init is a no-op, nothing is
    damaged; an edited snapshot is still refused."""
    run = tmp_path / "R"
    assert cli("init", CARTPOLE, "--run", run).exit_code == 0
    _recorded_by_other_defaults(run)
    r = cli("init", CARTPOLE, "--run", run)
    assert r.exit_code == 0 and "nothing to do" in r.stdout, r.output
    assert cli("collect", run, "--random").exit_code == 0
    r = cli("status", run)
    assert r.exit_code == 0 and "healthy" in r.stdout, r.output
    user_error(cli("init", CARTPOLE, "--run", run, "--seed", 1), "different config")
    snap = run / "config.toml"
    snap.write_text(snap.read_text().replace("restarts = 2", "restarts = 3"))
    err = user_error(cli("collect", run, "--random"), "was changed after `pilco init`")
    assert "another version of pilco" not in err
    user_error(cli("init", CARTPOLE, "--run", run), "different config")


def test_a_run_without_values_hash_names_the_other_version(cli, tmp_path):
    """A run made before the values hash was recorded cannot tell an edit from changed
    defaults: refused, naming both causes and the code that made it."""
    run = tmp_path / "R"
    assert cli("init", CARTPOLE, "--run", run).exit_code == 0
    _recorded_by_other_defaults(run, values_hash=False, code="0123456789abcdef")
    err = user_error(cli("collect", run, "--random"), "was changed after `pilco init`")
    assert "another version of pilco (code 0123456789abcdef" in err
    user_error(cli("init", CARTPOLE, "--run", run), "different config")
