"""Commands in messages: every path in a hint is quoted for a POSIX shell.

A hint such as ``run `pilco fit RUN` first`` is meant to be copied and pasted; a run directory
with a space or a quote in its name must come out as one shell word (``'my runs/a'``).
"""

from __future__ import annotations

import shlex
from pathlib import Path

__all__ = ["arg"]


def arg(path: str | Path) -> str:
    """``path`` as one POSIX shell word (:func:`shlex.quote`; plain names stay unquoted)."""
    return shlex.quote(str(path))
