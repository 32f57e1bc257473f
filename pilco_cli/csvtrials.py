"""Trials recorded elsewhere: reading CSV files and the checks every imported trial passes.

CSV format
----------
Comma-separated, UTF-8 (a byte-order mark is allowed), one header row, then one row per time
step k = 0..T::

    t,theta_dot,theta,torque
    0.0,0.01,0.02,1.5
    0.1,0.30,0.04,-0.7
    0.2,0.12,0.06,

* The header names the time column ``t`` (s) and every state and control of the run's system
  by its name, in any order, each once; no other columns.
* ``t`` is the time of the row's state. Rows are evenly spaced by the run's ``system.dt``
  (within :data:`DT_RTOL` of dt, per step); the first row's ``t`` may be any number (the
  trial is shifted to start at 0).
* The control cells of row k hold the control applied from ``t[k]`` to ``t[k+1]``, so those
  of the last row (the final state) are empty, and only those.
* Every other cell is a finite number; controls lie within the system's bounds ±u_max
  (within :data:`U_RTOL`; values that exceed a bound by less are put on it).
* At least 2 rows (one transition). Blank lines at the end are ignored.

Rows are numbered as a spreadsheet shows them: the header is row 1, the first step row 2.
A file that breaks a rule raises :class:`BadTrialFile` naming the first row or column (or
field) that breaks it and the rule; :func:`check_trial` holds the checks shared with
imported MCAP files.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "DT_RTOL",
    "TIME_COLUMN",
    "U_RTOL",
    "BadTrialFile",
    "TrialSpec",
    "check_trial",
    "count_lines",
    "read_csv_trial",
]

#: Name of the time column.
TIME_COLUMN = "t"
#: Default relative tolerance of every time step against dt: |Δt - dt| <= DT_RTOL · dt.
DT_RTOL = 1e-3
#: Relative tolerance of the control bounds: |u| <= u_max · (1 + U_RTOL).
U_RTOL = 1e-6


class BadTrialFile(Exception):
    """A trial file that breaks one rule.

    Parameters
    ----------
    where : str
        The row and column (``"row 5, column theta"``) or field (``"header"``, ``"field
        dt"``) that breaks it.
    rule : str
        The rule broken, with the offending value.
    """

    def __init__(self, where: str, rule: str) -> None:
        super().__init__(f"{where}: {rule}")
        self.where, self.rule = where, rule


@dataclass(frozen=True)
class TrialSpec:
    """What an imported trial must look like: the run's system and tolerances.

    Attributes
    ----------
    state_names, control_names : tuple of str
        The D states and F controls of the run's system.
    dt : float
        The run's control period, s.
    u_max : tuple of float
        The F control bounds.
    dt_rtol : float
        Relative tolerance of each time step (default :data:`DT_RTOL`).
    """

    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    dt: float
    u_max: tuple[float, ...]
    dt_rtol: float = DT_RTOL

    def columns(self) -> str:
        """The expected header, e.g. ``t,theta_dot,theta,torque``."""
        return ",".join((TIME_COLUMN, *self.state_names, *self.control_names))


def _names(names: Sequence[str]) -> str:
    return ", ".join(names)


def _header(cells: list[str], spec: TrialSpec) -> list[str]:
    """Check the header row; return its stripped column names."""
    names = [c.strip() for c in cells]
    if len(names) == 1 and any(sep in names[0] for sep in ";\t"):
        raise BadTrialFile(
            "header (row 1)",
            f"the file must be comma-separated, got {names[0]!r:.60}; expected the columns "
            f"{spec.columns()}",
        )
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise BadTrialFile("header (row 1)", f"column(s) {_names(dupes)} appear more than once")
    wanted = (TIME_COLUMN, *spec.state_names, *spec.control_names)
    missing = [n for n in wanted if n not in names]
    extra = [n if n else "(empty name)" for n in names if n not in wanted]
    if missing or extra:
        parts = ([f"missing column(s) {_names(missing)}"] if missing else []) + (
            [f"unknown column(s) {_names(extra)}"] if extra else []
        )
        raise BadTrialFile(
            "header (row 1)",
            f"{'; '.join(parts)}: the run's system needs exactly the columns {spec.columns()} "
            f"(time {TIME_COLUMN} in s, states [{_names(spec.state_names)}], controls "
            f"[{_names(spec.control_names)}]; any order)",
        )
    return names


def _number(cell: str, where: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise BadTrialFile(where, f"{cell.strip()!r:.40} is not a number") from None
    if not math.isfinite(value):
        raise BadTrialFile(where, f"{cell.strip()!r} is not a finite number")
    return value


def count_lines(path: str | Path) -> int:
    """An upper bound of the number of lines (CSV rows) of a file, read in 1 MiB chunks.

    Line breaks are ``\\n``, ``\\r\\n`` or ``\\r`` (as the csv module reads them); a
    ``\\r\\n`` split between two chunks counts twice, so the bound may exceed the count.
    """
    n = 0
    with open(path, "rb") as f:
        while chunk := f.read(2**20):
            n += chunk.count(b"\n") + chunk.count(b"\r") - chunk.count(b"\r\n")
    return n + 1


def read_csv_trial(path: str | Path, spec: TrialSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read and check one CSV trial (format in the module docstring), row by row.

    The file is streamed: its rows are counted (:func:`count_lines`), the arrays allocated
    once and filled as the csv module reads each row, so the memory needed is that of the
    arrays (8 bytes a cell, against the text's usual 10-20) and never the whole text.

    Parameters
    ----------
    path : path-like
    spec : TrialSpec

    Returns
    -------
    states : ndarray of shape (T+1, D)
    controls : ndarray of shape (T, F)
        Within ±u_max.
    t : ndarray of shape (T+1,)
        Time since the first row, s.

    Raises
    ------
    BadTrialFile
        At the first broken rule (the file's row or column, and the rule).
    OSError
        If the file cannot be read.

    Steps
    -----
    1. Count the rows, allocate the arrays, open the text (UTF-8, a BOM allowed) for the csv
       module (row numbers as a spreadsheet shows them).
    2. Check the header's column names.
    3. Parse every row's cells, one row behind the reader (a row's control cells must be
       empty if and only if it is the last row): numbers, empty control cells in the last row
       only; blank lines at the end are ignored.
    4. The shared checks (:func:`check_trial`): time step, control bounds.
    """
    # 1) arrays for at most every line, then the rows one by one
    R = count_lines(path)
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            reader = csv.reader(f)
            t, states, controls, line = _parse_rows(reader, spec, R)
    except UnicodeDecodeError as e:
        raise BadTrialFile(
            "file", f"not UTF-8 text (byte 0x{e.object[e.start]:02x}: {e.reason})"
        ) from None
    # 4) shared checks
    return check_trial(states, controls, t, spec, lambda k, name: f"row {line[k]}, column {name}")


def _blank(cells: list[str]) -> bool:
    return not any(c.strip() for c in cells)


def _parse_rows(reader, spec: TrialSpec, R: int):
    """Steps 2 and 3 of :func:`read_csv_trial`: arrays of R rows at most, trimmed to T + 1."""
    # 2) header (the first row, even if blank: then the file is empty if nothing follows)
    header = next(reader, None)
    if header is None or (_blank(header) and all(_blank(c) for c in reader)):
        raise BadTrialFile("file", f"empty; expected a header {spec.columns()} and rows")
    names = _header(header, spec)
    col = {n: i for i, n in enumerate(names)}
    state_cols = [(n, col[n]) for n in spec.state_names]
    control_cols = [(n, col[n]) for n in spec.control_names]
    t = np.empty(R)
    states = np.empty((R, len(spec.state_names)))
    controls = np.empty((R, len(spec.control_names)))
    line = np.empty(R, dtype=np.int64)  # spreadsheet row of each step

    def parse(k: int, row: int, cells: list[str], last: bool) -> None:
        line[k] = row
        if len(cells) != len(names):
            what = "empty" if _blank(cells) else f"{len(cells)} cells"
            raise BadTrialFile(f"row {row}", f"{what}, but the header has {len(names)} columns")
        for name, i in ((TIME_COLUMN, col[TIME_COLUMN]), *state_cols):
            if not cells[i].strip():
                raise BadTrialFile(
                    f"row {row}, column {name}", "empty cell (every row needs t and every state)"
                )
        t[k] = _number(cells[col[TIME_COLUMN]], f"row {row}, column {TIME_COLUMN}")
        states[k] = [_number(cells[i], f"row {row}, column {n}") for n, i in state_cols]
        for n, i in control_cols:
            empty = not cells[i].strip()
            if not last and empty:
                raise BadTrialFile(
                    f"row {row}, column {n}",
                    "empty control cell: only the last row (the final state) has no control",
                )
            if last and not empty:
                raise BadTrialFile(
                    f"row {row}, column {n}",
                    f"the last row (the final state) must leave its control cells empty, got "
                    f"{cells[i].strip()!r:.40}: the control of a row is applied from its t to "
                    "the next row's",
                )
        if not last:
            controls[k] = [_number(cells[i], f"row {row}, column {n}") for n, i in control_cols]

    # 3) cells, one row behind the reader; blank rows count only if a row follows them
    k, pending, blanks = 0, None, []
    for cells in reader:
        row = reader.line_num
        if _blank(cells):
            blanks.append((row, cells))
            continue
        for item in ([pending] if pending is not None else []) + blanks:
            parse(k, *item, last=False)
            k += 1
        pending, blanks = (row, cells), []
    n_rows = k + (pending is not None)
    if n_rows < 2:
        raise BadTrialFile(
            "file",
            f"{n_rows} row(s) after the header; a trial needs at least 2 (one transition)",
        )
    parse(k, *pending, last=True)
    T = k
    return t[: T + 1], states[: T + 1], controls[:T], line[: T + 1]


def check_trial(
    states: np.ndarray,
    controls: np.ndarray,
    t: np.ndarray,
    spec: TrialSpec,
    label: Callable[[int, str], str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The checks of every imported trial on its arrays (CSV or MCAP).

    Parameters
    ----------
    states : ndarray of shape (T+1, D)
    controls : ndarray of shape (T, F)
    t : ndarray of shape (T+1,)
    spec : TrialSpec
    label : callable
        (step index k, column name) → where that is in the file (``"row 7, column theta"``,
        ``"message 5, theta"``).

    Returns
    -------
    states, controls, t
        ``controls`` with values within the tolerance outside a bound put on it, ``t`` shifted
        to start at 0.

    Raises
    ------
    BadTrialFile
        The first step that breaks a rule: shapes, finiteness, time step, control bounds.

    Steps
    -----
    1. Shapes against the spec, at least one transition, finite values.
    2. Every time step within ``dt_rtol · dt`` of dt.
    3. Every control within ±u_max (tolerance :data:`U_RTOL`), then clipped onto the bounds.
    """
    D, F = len(spec.state_names), len(spec.control_names)
    T = controls.shape[0]
    # 1) shapes, finiteness
    if states.shape != (T + 1, D) or controls.shape != (T, F) or t.shape != (T + 1,):
        raise BadTrialFile(
            "file",
            f"{states.shape[-1]} states and {controls.shape[-1]} controls, the run's system "
            f"has {D} and {F}",
        )
    if T < 1:
        raise BadTrialFile("file", "a single step; a trial needs at least 2 (one transition)")
    for name, a, names in (
        ("t", t[:, None], (TIME_COLUMN,)),
        ("state", states, spec.state_names),
        ("control", controls, spec.control_names),
    ):
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            k, i = bad[0]
            raise BadTrialFile(label(k, names[i]), f"{a[k, i]} is not a finite {name}")
    # 2) time step
    dts = np.diff(t)
    bad = np.flatnonzero(np.abs(dts - spec.dt) > spec.dt_rtol * spec.dt)
    if bad.size:
        k = bad[0]
        raise BadTrialFile(
            label(k + 1, TIME_COLUMN),
            f"time step {t[k + 1]:.9g} - {t[k]:.9g} = {dts[k]:.6g} s is not the run's "
            f"system.dt = {spec.dt:g} s (tolerance {spec.dt_rtol:g} · dt): steps must be "
            f"evenly spaced, with no gaps ({bad.size} bad step(s) in all)",
        )
    # 3) control bounds
    u_max = np.asarray(spec.u_max, dtype=np.float64)
    over = np.argwhere(np.abs(controls) > u_max * (1 + U_RTOL))
    if over.size:
        k, i = over[0]
        raise BadTrialFile(
            label(k, spec.control_names[i]),
            f"control {controls[k, i]:.9g} is outside the bounds ±{u_max[i]:g} of the run's "
            f"system ({len(over)} value(s) out of bounds in all)",
        )
    return states, np.clip(controls, -u_max, u_max), t - t[0]
