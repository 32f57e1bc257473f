"""Fixtures of the CLI tests: a CliRunner wrapper and config files."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from pilco_cli.app import app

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


def user_error(result, *needles: str) -> str:
    """Assert ``result`` is a user error (exit 2, one ``error:`` message, no traceback)."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    err = result.stderr
    assert err.startswith("error: "), err
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in err, (needle, err)
    return err
