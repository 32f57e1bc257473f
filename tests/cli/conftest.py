"""Fixtures of the CLI tests: a CliRunner wrapper, config files, a tiny run, no telemetry."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from pilco_cli.app import app
from pilco_cli.progress import LINE

REPO = Path(__file__).resolve().parents[2]
CARTPOLE = REPO / "configs" / "cartpole.toml"
PENDULUM = REPO / "configs" / "pendulum.toml"

#: A minimal config of the numpy pendulum in tests/cli/fakesys.py.
PYTHON_SYSTEM = """
[system]
kind = "python"
entry = "tests.cli.fakesys:{cls}"
dt = 0.1
horizon = 1.0
init_mean = [0.0, 0.0]
init_std = [0.1, 0.1]

[cost]
form = "pendulum_tip"
length = 1.0
"""


@pytest.fixture
def cli():
    """``cli(*args)`` runs the pilco app and returns the click Result."""
    runner = CliRunner()

    def invoke(*args):
        return runner.invoke(app, [str(a) for a in args])

    return invoke


@pytest.fixture
def write(tmp_path):
    """``write(name, text)`` writes a file under tmp_path and returns its path."""

    def _write(name: str, text: str) -> Path:
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        return path

    return _write


#: ``pilco run`` options of a tiny real cart-pole run (1 s trials, 2 iterations, ~2 s).
TINY_RUN = (
    "--iterations",
    "2",
    "--set",
    "system.horizon=1.0",
    "--set",
    "policy.n_basis=5",
    "--set",
    "model.restarts=0",
    "--set",
    "optimizer.max_iter=5",
)


@pytest.fixture(autouse=True, scope="session")
def _no_rerun_telemetry(tmp_path_factory):
    """No analytics or usage data from rerun in the tests.

    rerun's analytics switch off when the ``CI`` variable is set (unless
    ``FORCE_RERUN_ANALYTICS`` is); its config and data directories ($XDG_CONFIG_HOME/rerun,
    $XDG_DATA_HOME/rerun) go to a throw-away place, so nothing is written to the home
    directory either. Subprocesses (the ``rerun`` CLI, a viewer) inherit the environment.
    """
    mp = pytest.MonkeyPatch()
    home = tmp_path_factory.mktemp("rerun-home")
    mp.setenv("CI", "1")
    mp.delenv("FORCE_RERUN_ANALYTICS", raising=False)
    mp.setenv("XDG_CONFIG_HOME", str(home / "config"))
    mp.setenv("XDG_DATA_HOME", str(home / "data"))
    yield
    mp.undo()


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """A finished tiny cart-pole run (:data:`TINY_RUN`), made once per session.

    Copy it (``shutil.copytree`` keeps the files' times) before changing anything in it.
    """
    path = tmp_path_factory.mktemp("tiny") / "cartpole"
    result = CliRunner().invoke(app, ["run", str(CARTPOLE), "--run", str(path), *TINY_RUN])
    assert result.exit_code == 0, (result.output, result.exception)
    return path


def user_error(result, *needles: str) -> str:
    """Assert ``result`` is a user error (exit 2, one ``error:`` message, no traceback).

    Progress lines (:data:`pilco_cli.progress.LINE`, on stderr off a terminal) of the stages
    that ran before the error are left out of the message returned.
    """
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    err = "".join(
        line for line in result.stderr.splitlines(keepends=True) if not LINE.match(line.rstrip())
    )
    assert err.startswith("error: "), err
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in err, (needle, err)
    return err
