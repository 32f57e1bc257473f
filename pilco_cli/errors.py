"""The one exception type for errors a user can cause and fix.

A :class:`UserError` (bad config, missing or corrupt artifact, wrong stage order) is printed by
the CLI as a single ``error: ...`` paragraph on stderr with exit code 2 and no traceback
(see :mod:`pilco_cli.app`). Anything else is an internal bug and keeps its traceback.
"""

from __future__ import annotations

__all__ = ["EXIT_USER_ERROR", "UserError"]

#: Exit status of a command that stopped on a :class:`UserError`.
EXIT_USER_ERROR = 2


class UserError(Exception):
    """An error the user can fix; its message says what is wrong and how to fix it."""
