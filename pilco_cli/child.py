"""``python -m pilco_cli.child PARENT_PID ARGS...``: ``pilco ARGS...`` that ends with its parent.

A sweep's worker (:func:`pilco_cli.stages.sweep.run_task`) starts each ``pilco run`` through
this module. On Linux the process asks the kernel for SIGKILL when the thread that started it
ends (``prctl(PR_SET_PDEATHSIG)``), and exits at once if that parent (``PARENT_PID``) is
already gone: so a worker that is killed mid-run takes its run with it, and the retry of the
task on another worker finds the run's lock free (the run resumes from its files, as after
any kill). Elsewhere the run outlives a killed worker; the retry then waits for its lock.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

#: prctl option: the signal the process gets when its parent thread ends.
PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int) -> None:
    """Arrange SIGKILL on the parent's end (Linux); exit now if ``parent`` is gone already."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(128 + signal.SIGKILL)


def main() -> None:
    """Entry point: the parent's pid, then the pilco command line."""
    die_with_parent(int(sys.argv[1]))
    from pilco_cli.app import main as pilco

    sys.argv = ["pilco", *sys.argv[2:]]
    pilco()


if __name__ == "__main__":
    main()
