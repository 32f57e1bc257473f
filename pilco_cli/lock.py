"""One pilco process at a time per run directory: ``RUN/.lock``.

The lock is an exclusive ``fcntl.flock`` on the file ``RUN/.lock``, which holds the holder's
pid (one line) while it is held. The operating system drops a ``flock`` when its process ends
in any way (exit, Ctrl-C, ``kill -9``, a crash), so a lock can never outlive its holder; a
``.lock`` file that names a process which is no longer running is a stale lock left by a
killed process, and the next command takes it over (and says so).

Taking the lock also removes the partial files an interrupted pilco process may have left
(:data:`PARTIAL_GLOBS`: the temporary names of :func:`pilco_cli.rundir.atomic_open` and the
optimiser's streaming trace): while the lock is held no other pilco process writes to the run,
so such files are debris, never work in progress.

Every command that changes a run takes the lock (``init --force``, ``collect``, ``fit``,
``optimize``, ``rollout``, ``run``); a second one exits with code 2 naming the holder's pid.
"""

from __future__ import annotations

import errno
import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import typer

from pilco_cli.errors import UserError
from pilco_cli.rundir import RunDir

__all__ = ["LOCK_FILE", "PARTIAL_GLOBS", "RunLock", "pid_alive", "run_lock"]

#: Name of the lock file in a run directory.
LOCK_FILE = ".lock"
#: Partial files of an interrupted process, relative to the run directory.
PARTIAL_GLOBS = (".*.tmp", "trials/.*.tmp", "iter-*/.*.tmp", "iter-*/*.partial")


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class RunLock:
    """The lock of one run directory.

    Parameters
    ----------
    run_path : path-like
        The run directory (must exist).

    Attributes
    ----------
    path : Path
        ``RUN/.lock``.
    stale_pid : int or None
        After :meth:`acquire`: the pid of a dead previous holder whose lock was taken over.
    removed : list of str
        After :meth:`acquire`: the partial files removed (relative to the run directory).
    """

    def __init__(self, run_path: str | Path) -> None:
        self.run_path = Path(run_path)
        self.path = self.run_path / LOCK_FILE
        self.stale_pid: int | None = None
        self.removed: list[str] = []
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def holder(self) -> int | None:
        """The pid written in the lock file, or None (no file, empty or unreadable)."""
        try:
            text = self.path.read_text(encoding="ascii").strip()
            return int(text) if text else None
        except (OSError, ValueError, UnicodeDecodeError):
            return None

    def acquire(self) -> RunLock:
        """Take the lock or raise :class:`UserError` naming the holder.

        Steps
        -----
        1. Open (create) ``RUN/.lock`` and try a non-blocking exclusive ``flock``.
        2. Held by another process: raise, naming the pid in the file.
        3. Got it: note a stale pid left in the file by a dead holder, write our pid, and
           remove the partial files of interrupted processes.
        """
        if self.held:
            raise RuntimeError(f"{self.path} is already held by this RunLock")
        # 1) open and try
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            # 2) someone else holds it
            pid = self.holder()
            who = f"process {pid}" if pid is not None else "another process (pid not yet written)"
            raise UserError(
                f"{self.run_path} is in use by {who} (lock file {self.path}); wait for it to "
                "finish or stop it, then run the command again"
            ) from None
        # 3) ours: take over a stale pid, write our own
        previous = self.holder()
        self.stale_pid = previous if previous not in (None, os.getpid()) else None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        os.fsync(fd)
        self._fd = fd
        self.removed = self._remove_partial_files()
        return self

    def release(self) -> None:
        """Empty the lock file and drop the lock (the file stays, see the module docstring)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            with suppress(OSError):
                os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def _remove_partial_files(self) -> list[str]:
        removed = []
        for pattern in PARTIAL_GLOBS:
            for p in sorted(self.run_path.glob(pattern)):
                if p.is_file() and not p.is_symlink():
                    with suppress(FileNotFoundError):
                        p.unlink()
                        removed.append(p.relative_to(self.run_path).as_posix())
        return removed

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


@contextmanager
def run_lock(run_path: str | Path, *, quiet: bool = False) -> Iterator[RunLock]:
    """Hold the lock of ``run_path`` for the ``with`` body (see :class:`RunLock`).

    A taken-over stale lock and removed partial files are reported on stderr unless
    ``quiet``. A path that is not a run directory (no ``run.json``) is not locked and gets no
    lock file: no other command can work on it, and the command's own check then reports
    that it is not a run directory.

    Raises
    ------
    UserError
        If another process holds the lock (its pid in the message).
    """
    path = Path(run_path)
    if not (path / RunDir.LEDGER).is_file():
        yield RunLock(path)
        return
    with RunLock(path) as lock:
        if not quiet:
            if lock.stale_pid is not None:
                typer.echo(
                    f"{path}: took over the stale lock of process {lock.stale_pid} (no longer "
                    "running)"
                    if not pid_alive(lock.stale_pid)
                    else f"{path}: took over the lock left by process {lock.stale_pid}",
                    err=True,
                )
            if lock.removed:
                typer.echo(
                    f"{path}: removed {len(lock.removed)} partial file(s) of an interrupted "
                    f"process: {', '.join(lock.removed)}",
                    err=True,
                )
        yield lock
