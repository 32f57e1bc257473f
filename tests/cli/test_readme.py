"""The README's two set-up commands, and .ci/run running the test command verbatim."""

from __future__ import annotations

import re
import shlex

from tests.cli.conftest import REPO


def readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    return [b.strip() for b in re.findall(r"```sh\n(.*?)```", text, flags=re.S)][:2]


def test_two_single_line_setup_commands():
    main_job, tests = readme_commands()
    for cmd in (main_job, tests):
        assert "\n" not in cmd and cmd.startswith("python3 -m venv .venv && ")
        assert "pip install -e " in cmd
    assert tests.endswith(".venv/bin/pytest -q")
    words = shlex.split(main_job)
    assert "configs/cartpole.toml" in words and (REPO / "configs" / "cartpole.toml").is_file()
    assert words[-3:] == [".venv/bin/pilco", "run", "configs/cartpole.toml"]


def test_ci_runs_the_readme_test_command_and_ruff():
    ci = REPO / ".ci" / "run"
    assert ci.stat().st_mode & 0o111, ".ci/run must be executable"
    lines = ci.read_text().splitlines()
    _, tests = readme_commands()
    assert any(line.startswith(tests + " ") or line == tests for line in lines)
    assert ".venv/bin/ruff check ." in lines
