"""`pilco_cli.child`'s command line and environment: the child runs this process's pilco."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pilco_cli
from pilco_cli.child import exec_argv, python_argv, python_env

ROOT = str(Path(pilco_cli.__file__).resolve().parent.parent)


def test_a_child_started_in_another_checkout_runs_this_pilco(tmp_path):
    """A directory holding another ``pilco_cli`` (a checkout of another version) is the
    child's current directory: the child still imports this process's package (``-m``
    alone would import the other one, which here exits 9)."""
    decoy = tmp_path / "pilco_cli"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("")
    (decoy / "child.py").write_text("raise SystemExit(9)\n")
    argv = exec_argv(["/bin/echo", "this pilco"], signal.SIGTERM)
    r = subprocess.run(
        argv, cwd=tmp_path, env=python_env(), capture_output=True, text=True, timeout=60
    )
    assert (r.returncode, r.stdout) == (0, "this pilco\n"), r.stderr
    assert argv[:4] == python_argv()[:4] and "-P" in argv


def test_python_env_puts_this_pilco_first_once(monkeypatch):
    env = python_env({"PYTHONPATH": os.pathsep.join(["/elsewhere", ROOT]), "X": "1"})
    assert env["X"] == "1"
    parts = env["PYTHONPATH"].split(os.pathsep)
    assert parts == [ROOT, "/elsewhere"]
    assert python_env({})["PYTHONPATH"] == ROOT
    # an installed pilco (its directory a site directory) leaves PYTHONPATH alone
    import site

    monkeypatch.setattr(site, "getsitepackages", lambda: [ROOT])
    assert "PYTHONPATH" not in python_env({})
    assert python_env({"PYTHONPATH": "/elsewhere"})["PYTHONPATH"] == "/elsewhere"
