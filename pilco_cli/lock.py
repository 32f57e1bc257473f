"""One pilco process at a time per run directory.

The lock is an exclusive ``fcntl.flock`` on the run directory itself (opened read-only as a
directory): unlike a lock file, the directory cannot be deleted or replaced while the run
exists, so deleting or replacing any file in it lets no second process in. After locking, the
path is checked to still name the locked directory (a directory moved away and another put in
its place is locked afresh). The operating system drops a ``flock`` when its process ends in
any way (exit, Ctrl-C, ``kill -9``, a crash), so a lock can never outlive its holder.

``RUN/.lock`` is only a note: the holder's pid (one line), written (re-created if missing)
after locking and emptied on release. A refused command names the holder's pid, found from
the kernel's table of locks (``/proc/locks``), else from the note. A note that names a process
which is no longer running was left by a killed process; the next command takes over (and
says so).

Taking the lock also removes the partial files an interrupted pilco process left
(:data:`PARTIAL_GLOBS`: the temporary names of :func:`pilco_cli.rundir.atomic_open` and the
optimiser's streaming trace). Each such name carries its writer's pid
(``.NAME.PID.TOKEN.tmp``, ``optimize.jsonl.PID.partial``, see :func:`partial_owner`), and only
files whose writer is no longer running are removed: a live process may own a file even while
the lock is ours (``view`` and ``report`` write their own files without the lock). A file of
our own pid is from an earlier process that had the same pid (no file of this process is open
when it takes the lock), so it is removed too; a name without a pid (written by an older
pilco) is removed as before.

Every command that changes a run takes the lock (``init --force``, ``collect``, ``fit``,
``optimize``, ``rollout``, ``run``); a second one exits with code 2 naming the holder's pid.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import typer

from pilco_cli.errors import UserError
from pilco_cli.rundir import RunDir

__all__ = [
    "LOCK_FILE",
    "PARTIAL_GLOBS",
    "RunLock",
    "lock_holder",
    "partial_owner",
    "pid_alive",
    "run_lock",
]

#: Name of the pid note in a run directory.
LOCK_FILE = ".lock"
#: Partial files of an interrupted process, relative to the run directory.
PARTIAL_GLOBS = (".*.tmp", "trials/.*.tmp", "iter-*/.*.tmp", "iter-*/*.partial")
#: The writer's pid in a temporary name: ``.NAME.PID.TOKEN.tmp`` or ``NAME.PID.partial``.
_OWNER = (re.compile(r"^\..+\.(\d+)\.[0-9a-f]+\.tmp$"), re.compile(r"^.+\.(\d+)\.partial$"))
#: How often to lock again when the path names another directory after locking.
_ATTEMPTS = 5
_PROC_LOCKS = Path("/proc/locks")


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


def partial_owner(name: str) -> int | None:
    """The pid of the process that writes the partial file ``name``, or None if not marked.

    Examples: ``.run.json.4242.0a1b2c3d.tmp`` and ``optimize.jsonl.4242.partial`` give 4242;
    ``optimize.jsonl.partial`` (an older pilco's name) gives None.
    """
    for pattern in _OWNER:
        m = pattern.match(name)
        if m:
            return int(m.group(1))
    return None


def _flock_holders(path: Path) -> list[int] | None:
    """Pids holding a ``flock`` on ``path``'s inode per ``/proc/locks``; None if unreadable."""
    try:
        st = os.stat(path)
        lines = _PROC_LOCKS.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError):
        return None
    dev = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    pids = []
    for line in lines:
        fields = line.split()
        # "1: FLOCK  ADVISORY  WRITE 1234 fe:00:260072 0 EOF" (waiters have "->" after "1:")
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == dev:
            with suppress(ValueError):
                pids.append(int(fields[4]))
    return pids


def lock_holder(run_path: str | Path) -> int | None:
    """The pid of the live process holding the lock of ``run_path``, or None if it is free.

    Read-only (it takes no lock): from ``/proc/locks`` where it lists the lock, else the pid
    note if it names a running process (a file system whose locks the table does not show).
    """
    lock = RunLock(run_path)
    pid = next((p for p in _flock_holders(lock.run_path) or () if p > 0), None)
    if pid is not None:
        return pid
    note = lock.holder()
    return note if note is not None and pid_alive(note) else None


class RunLock:
    """The lock of one run directory (see the module docstring).

    Parameters
    ----------
    run_path : path-like
        The run directory (must exist).

    Attributes
    ----------
    path : Path
        ``RUN/.lock``, the pid note.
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
        """The pid written in the pid note, or None (no file, empty or unreadable)."""
        try:
            text = self.path.read_text(encoding="ascii").strip()
            return int(text) if text else None
        except (OSError, ValueError, UnicodeDecodeError):
            return None

    def acquire(self) -> RunLock:
        """Take the lock or raise :class:`UserError` naming the holder.

        Steps
        -----
        1. Open the run directory and try a non-blocking exclusive ``flock`` on it.
        2. Held by another process: raise, naming its pid (``/proc/locks``, else the note).
        3. Got it: check the path still names the locked directory, else lock again.
        4. Note a stale pid left by a dead holder, write our pid to the note, and remove the
           partial files of processes that are no longer running.
        """
        if self.held:
            raise RuntimeError(f"{self.run_path} is already locked by this RunLock")
        for _ in range(_ATTEMPTS):
            # 1) open and try
            fd = os.open(self.run_path, os.O_RDONLY | os.O_DIRECTORY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                # 2) someone else holds it
                raise UserError(self._refusal()) from None
            # 3) the directory at the path now is the one locked
            with suppress(OSError):
                st, locked = os.stat(self.run_path), os.fstat(fd)
                if (st.st_dev, st.st_ino) == (locked.st_dev, locked.st_ino):
                    break
            os.close(fd)  # another directory took its place: lock that one
        else:
            raise UserError(
                f"{self.run_path} was replaced by another directory each time it was locked; "
                "leave the run directory in place and run the command again"
            )
        # 4) ours: take over a stale pid, write our own, remove debris
        try:
            previous = self.holder()
            self.stale_pid = previous if previous not in (None, os.getpid()) else None
            self._write_note(f"{os.getpid()}\n")
            self.removed = self._remove_partial_files()
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def _refusal(self) -> str:
        pids = _flock_holders(self.run_path)
        pid = next((p for p in pids if p > 0), None) if pids else None
        pid = pid if pid is not None else self.holder()
        who = f"process {pid}" if pid is not None else "another process (pid not yet written)"
        return (
            f"{self.run_path} is in use by {who} (it holds the run directory's lock; pid note "
            f"{self.path}); wait for it to finish or stop it, then run the command again"
        )

    def _write_note(self, text: str) -> None:
        """Write ``text`` to the pid note (re-created if missing; a symlink is not followed)."""
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o666)
        except IsADirectoryError:
            raise UserError(
                f"{self.path} is a directory, not pilco's pid note; remove it and run the "
                "command again"
            ) from None
        try:
            os.write(fd, text.encode("ascii"))
            os.fsync(fd)
        finally:
            os.close(fd)

    def release(self) -> None:
        """Empty the pid note (if still ours) and drop the lock."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if self.holder() == os.getpid():
                with suppress(OSError):
                    self._write_note("")
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def _remove_partial_files(self) -> list[str]:
        """Remove the partial files whose writer is not running (see the module docstring)."""
        removed = []
        for pattern in PARTIAL_GLOBS:
            for p in sorted(self.run_path.glob(pattern)):
                owner = partial_owner(p.name)
                if owner is not None and owner != os.getpid() and pid_alive(owner):
                    continue  # a live process writes it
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
    ``quiet``. A path that is not a run directory (neither ``run.json`` nor its last-good
    copy, which ``pilco repair --ledger`` restores under the lock) is not locked and gets no
    pid note: no other command can work on it, and the command's own check then reports
    that it is not a run directory.

    Raises
    ------
    UserError
        If another process holds the lock (its pid in the message).
    """
    path = Path(run_path)
    if not (path / RunDir.LEDGER).is_file() and not (path / RunDir.LAST_GOOD).is_file():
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
