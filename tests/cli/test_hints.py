"""Hints that print a command quote its paths for the shell (a run directory with spaces)."""

from __future__ import annotations

import re
import shlex

from pilco_cli.hints import arg
from tests.cli.conftest import PYTHON_SYSTEM, user_error

_COMMAND = re.compile(r"`(pilco [^`]*)`")


def commands(message: str) -> list[list[str]]:
    """The shell words of every backticked ``pilco ...`` command in ``message``."""
    return [shlex.split(c) for c in _COMMAND.findall(message)]


def test_arg_quotes_only_what_needs_it():
    assert arg("runs/cartpole") == "runs/cartpole"
    assert shlex.split(arg("my runs/it's here")) == ["my runs/it's here"]


def test_hints_with_a_run_path_paste_as_one_word(cli, write, tmp_path):
    run = tmp_path / "my runs" / "it's a run"
    config = write("fake.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    assert cli("init", config, "--run", run).exit_code == 0
    errors = [
        user_error(cli("fit", run), "has no trials"),
        user_error(cli("optimize", run), "no model"),
        user_error(cli("rollout", run), "no policy"),
        user_error(cli("export", run, "--out", tmp_path / "p.json"), "no policy"),
        user_error(cli("fit", tmp_path / "no such dir"), "not a run directory"),
    ]
    for err in errors:
        found = commands(err)
        assert found, err
        for words in found:
            paths = [w for w in words if w.startswith(str(tmp_path))]
            assert paths and all(w in (str(run), str(tmp_path / "no such dir")) for w in paths), (
                words,
                err,
            )
