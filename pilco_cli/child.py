"""``python -m pilco_cli.child PARENT_PID ARGS...``: ``pilco ARGS...`` that ends with its parent.

A sweep's worker (:func:`pilco_cli.stages.sweep.run_task`) starts each ``pilco run`` through
this module. On Linux the process asks the kernel for SIGKILL when the thread that started it
ends (``prctl(PR_SET_PDEATHSIG)``), and exits at once if that parent (``PARENT_PID``) is
already gone: so a worker that is killed mid-run takes its run with it, and the retry of the
task on another worker finds the run's lock free (the run resumes from its files, as after
any kill). Elsewhere the run outlives a killed worker; the retry then waits for its lock.

``python -m pilco_cli.child PARENT_PID --exec SIGNAL PROGRAM ARGS...`` does the same for any
program: it asks for SIGNAL (a number) on the parent's end, then replaces itself with
PROGRAM (``os.execvp``; the request survives the exec). ``pilco view`` starts the rerun
server this way (:func:`exec_argv`), instead of a ``preexec_fn``, which would run Python in
the forked child of a process that may have threads (JAX's).

Either way the child runs the pilco of the process that starts it: :func:`python_argv` starts
Python with ``-P`` (``-m`` alone would put the current directory first on the child's import
path, so a checkout of another pilco there would run instead) and :func:`python_env` puts
the directory this process imported ``pilco_cli`` from first on ``PYTHONPATH`` unless it is an
installed package's site directory.
"""

from __future__ import annotations

import ctypes
import os
import signal
import site
import sys
from collections.abc import Mapping
from pathlib import Path

#: prctl option: the signal the process gets when its parent thread ends.
PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int, sig: int = signal.SIGKILL) -> None:
    """Arrange ``sig`` on the parent's end (Linux); exit now if ``parent`` is gone already."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(128 + int(sig))


def python_argv(*args: str) -> list[str]:
    """``python -P -m pilco_cli.child ARGS...``: no current directory on the child's path."""
    return [sys.executable, "-P", "-m", "pilco_cli.child", *args]


def python_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default this process's) for a :func:`python_argv` child: ``PYTHONPATH`` led by
    the directory holding this process's ``pilco_cli`` (a checkout, or wherever it was
    imported from), unless that is a site directory, where the child finds it anyway."""
    env = dict(os.environ if env is None else env)
    root = str(Path(__file__).resolve().parent.parent)
    sites = {str(Path(p).resolve()) for p in [*site.getsitepackages(), site.getusersitepackages()]}
    if root not in sites:
        rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != root]
        env["PYTHONPATH"] = os.pathsep.join([root, *rest])
    return env


def exec_argv(argv: list[str], sig: int) -> list[str]:
    """The command line that runs ``argv`` as a program ending with this process (by ``sig``)
    on Linux; ``argv`` itself elsewhere (no parent-death signal there). Start it with
    :func:`python_env`'s environment."""
    if not sys.platform.startswith("linux"):
        return list(argv)
    return [*python_argv(str(os.getpid()), "--exec", str(int(sig))), *argv]


def main() -> None:
    """Entry point: the parent's pid, then the pilco command line (or ``--exec``)."""
    parent = int(sys.argv[1])
    if sys.argv[2:3] == ["--exec"]:
        sig, argv = int(sys.argv[3]), sys.argv[4:]
        die_with_parent(parent, sig)
        try:
            os.execvp(argv[0], argv)
        except OSError as e:
            sys.stderr.write(f"error: cannot start {argv[0]}: {e}\n")
            os._exit(127)
    die_with_parent(parent)
    from pilco_cli.app import main as pilco

    sys.argv = ["pilco", *sys.argv[2:]]
    pilco()


if __name__ == "__main__":
    main()
