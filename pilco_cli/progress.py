"""Progress of the long stages, on stderr: live on a terminal, timestamped lines elsewhere.

Standard output carries each command's own report (and ``pilco run``'s table); progress goes
to standard error, so redirecting stdout keeps its content intact and a log file of both
(``pilco run ... > log 2>&1``) shows what is going on. Two modes, by whether the progress
console is a terminal:

* a terminal: live displays (``pilco run``'s spinner per stage, the optimiser's bar with J,
  evaluations and elapsed time); no lines;
* anything else (a file, a pipe): one line when a stage starts and one when it ends, each
  led by the UTC time (:data:`LINE`), e.g.::

      2026-12-16T11:40:01Z iteration 1 fit: started; n = 40 training points, D = 5 inputs, ...
      2026-12-16T11:40:03Z iteration 1 fit: done in 2.1 s; NLL -37.03 (summed over the outputs)

A stage that fails or is interrupted leaves its ``started`` line without a ``done`` line (the
error message follows on stderr).

The stage functions take the console as a parameter (``progress``; default a new
:func:`progress_console`), so a test can pass a fake terminal (``Console(file=...,
force_terminal=True)``).
"""

from __future__ import annotations

import re
import time
from datetime import UTC, datetime

from rich.console import Console

__all__ = ["LINE", "StageLog", "progress_console", "timestamp"]

#: A progress line: the UTC time, what (the stage), ``started`` or ``done in S s``, details.
LINE = re.compile(
    r"^(?P<time>\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ) (?P<what>[^:]+): "
    r"(?:started|done in (?P<seconds>\d+\.\d) s)(?:; (?P<details>.*))?$"
)


def progress_console(console: Console | None = None) -> Console:
    """The console progress goes to: ``console``, else a new one on standard error."""
    return console if console is not None else Console(stderr=True)


def timestamp() -> str:
    """The current UTC time, e.g. ``2026-12-16T11:40:01Z``."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


class StageLog:
    """The start and end lines of one stage (written only when the console is no terminal).

    Parameters
    ----------
    console : rich.console.Console or None
        Where progress goes (None: :func:`progress_console`).
    what : str
        The stage, e.g. ``"iteration 1 fit"``.
    """

    def __init__(self, console: Console | None, what: str) -> None:
        self.console = progress_console(console)
        self.what = what
        self._t0: float | None = None

    @property
    def live(self) -> bool:
        """Whether the console is a terminal (live displays instead of lines)."""
        return self.console.is_terminal

    def _line(self, text: str) -> None:
        if not self.live:
            self.console.print(
                f"{timestamp()} {self.what}: {text}",
                markup=False,
                highlight=False,
                emoji=False,
                soft_wrap=True,
            )

    def start(self, sizes: str) -> None:
        """The ``started`` line, with the sizes of the work (``n = 40 training points, ...``)."""
        self._t0 = time.perf_counter()
        self._line(f"started; {sizes}" if sizes else "started")

    def end(self, result: str = "") -> None:
        """The ``done in S s`` line, with the result (the seconds since :meth:`start`)."""
        seconds = time.perf_counter() - (self._t0 if self._t0 is not None else time.perf_counter())
        self._line(f"done in {seconds:.1f} s" + (f"; {result}" if result else ""))
