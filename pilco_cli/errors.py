"""The one exception type for errors a user can cause and fix.

A :class:`UserError` (bad config, missing or corrupt artifact, wrong stage order) is printed by
the CLI as a single ``error: ...`` paragraph on stderr with exit code 2 and no traceback
(see :mod:`pilco_cli.app`). Anything else is an internal bug and keeps its traceback.

An :class:`OSError` of the environment (:data:`ENVIRONMENT_ERRNOS`: a full disk, a file-size
limit, a read-only or immutable file or directory) is a user's to fix too: the CLI prints
:func:`os_error_message` the same way. Writers attach the path they were writing to such an
error (:func:`name_path`) where the operating system gives none (``write``, ``flush``).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

__all__ = [
    "ENVIRONMENT_ERRNOS",
    "EXIT_USER_ERROR",
    "UserError",
    "environment_error",
    "name_path",
    "os_error_message",
]

#: The errnos of :class:`OSError` that the environment causes and a user fixes.
ENVIRONMENT_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS}
)

#: Exit status of a command that stopped on a :class:`UserError`.
EXIT_USER_ERROR = 2


class UserError(Exception):
    """An error the user can fix; its message says what is wrong and how to fix it."""


def environment_error(exc: BaseException) -> OSError | None:
    """``exc`` if it is an :class:`OSError` of :data:`ENVIRONMENT_ERRNOS`, else None."""
    if isinstance(exc, OSError) and exc.errno in ENVIRONMENT_ERRNOS:
        return exc
    return None


def name_path(exc: BaseException, path: str | Path) -> None:
    """Name ``path`` in an environment :class:`OSError` (``filename``) where it names none.

    A write or flush that fails (a full disk, a file-size limit) raises an OSError without a
    file name; the writer that knows the path calls this before the error propagates.
    """
    if environment_error(exc) is not None and exc.filename is None:
        exc.filename = str(path)


def os_error_message(exc: OSError) -> str:
    """The one-paragraph message of an environment :class:`OSError`: path, meaning, fix.

    Steps
    -----
    1. The path: the error's ``filename2`` (a rename's target) or ``filename``; for a
       temporary file of :func:`pilco_cli.rundir.atomic_open`, its directory.
    2. What to do, by errno: free space (ENOSPC, EDQUOT), raise the file-size limit (EFBIG),
       remount (EROFS), make the path writable (EACCES, EPERM).
    """
    # 1) which path
    name = exc.filename2 if exc.filename2 is not None else exc.filename
    path = Path(os.fsdecode(name)) if name is not None else None
    meaning = os.strerror(exc.errno)
    if path is None:
        where, target, folder = "", "the run directory", "the run directory"
    else:
        where = f"{path}: "
        folder = str(path if path.is_dir() else path.parent)
        target = f"{path} and {path.parent}" if path.exists() and not path.is_dir() else folder
    # 2) the fix
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        fix = (
            f"free space on the disk holding {folder} (or raise your disk quota) and run the "
            "command again"
        )
    elif exc.errno == errno.EFBIG:
        fix = (
            f"the file grew past the file-size limit of this process (`ulimit -f`) or of the "
            f"file system holding {folder}; raise the limit (`ulimit -f unlimited`) or move the "
            "run to another disk, and run the command again"
        )
    elif exc.errno == errno.EROFS:
        fix = (
            f"the file system holding {folder} is mounted read-only; remount it read-write or "
            "copy the run directory to a writable disk, and run the command again"
        )
    else:
        fix = (
            f"make {target} writable (`chmod u+w`, and `chattr -i` if immutable) or run as "
            "its owner, and run the command again"
        )
    return f"{where}{meaning} ({errno.errorcode.get(exc.errno, exc.errno)}); {fix}"
