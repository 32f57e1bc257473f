"""``pilco status``: the run's ledger as readable tables."""

from __future__ import annotations

import json
from pathlib import Path

from rich.console import Console
from rich.table import Table

from pilco_cli.lock import lock_holder
from pilco_cli.rundir import RunDir, StageRecord

__all__ = ["status"]

_PIPE_WIDTH = 160
_STATE_STYLE = {"done": "green", "running": "yellow", "pending": "dim", "interrupted": "red"}


def _state(rec: StageRecord, busy: bool = True) -> str:
    """The stage's state; ``running`` while no process holds the run's lock is interrupted."""
    state = "interrupted" if rec.state == "running" and not busy else rec.state
    return f"[{_STATE_STYLE[state]}]{state}[/]"


def _time(stamp: str | None) -> str:
    """An ISO time stamp as ``YYYY-MM-DD HH:MM:SS`` (UTC), or empty."""
    return stamp.replace("T", " ")[:19] if stamp else ""


def _figure(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return value if isinstance(value, str) else json.dumps(value)


def status(run_path: Path, console: Console | None = None) -> None:
    """Print the run's summary, stages, trials and iterations.

    Steps
    -----
    1. Open the run and print its summary (config hash, seed, versions).
    2. One table of the run-level stages and the per-iteration stages.
    3. One table of the trials, with any key figures recorded for them.
    4. One table of the iterations' key figures, if any.
    """
    if console is None:
        console = Console()
        if not console.is_terminal:  # piped or captured: do not squeeze tables into 80 columns
            console = Console(width=_PIPE_WIDTH)
    # 1) summary
    rd = RunDir.open(run_path)
    ledger = rd.ledger
    versions = ", ".join(f"{k} {v}" for k, v in ledger.versions.items())
    console.print(
        f"[bold]run[/] {rd.path}\n"
        f"  config   {rd.config_path.name} from {ledger.config_source}, "
        f"sha256 {ledger.config_hash[:12]}\n"
        f"  seed     {ledger.seed}\n"
        f"  created  {_time(ledger.created)} UTC\n"
        f"  versions {versions}",
        soft_wrap=True,
    )
    # 2) stages
    table = Table(title="stages (UTC)", title_justify="left")
    for col in ("stage", "iteration", "state", "started", "finished"):
        table.add_column(col)
    rows = [("", name, rec) for name, rec in ledger.stages.items()] + [
        (str(i), name, rec)
        for i, it in sorted(ledger.iterations.items())
        for name, rec in it.stages.items()
    ]
    busy = lock_holder(rd.path) is not None
    for it, name, rec in rows:
        table.add_row(name, it, _state(rec, busy), _time(rec.started), _time(rec.finished))
    console.print(table)
    # 3) trials
    if not ledger.trials:
        console.print("no trials yet: record some with `pilco collect RUN --random`")
    else:
        keys = sorted({k for t in ledger.trials for k in t.figures})
        table = Table(title="trials (UTC)", title_justify="left")
        for col in ("#", "file", "source", "iteration", "steps", "recorded", *keys):
            table.add_column(
                col,
                justify="left" if col in ("file", "source") else "right",
                no_wrap=col in ("file", "recorded"),
            )
        for t in ledger.trials:
            table.add_row(
                str(t.index),
                t.file,
                t.source,
                "" if t.iteration is None else str(t.iteration),
                str(t.steps),
                _time(t.recorded),
                *(_figure(t.figures.get(k, "")) for k in keys),
            )
        console.print(table)
    # 4) iterations
    keys = sorted({k for it in ledger.iterations.values() for k in it.figures})
    if keys:
        table = Table(title="iterations", title_justify="left")
        for col in ("iteration", *keys):
            table.add_column(col, justify="right")
        for i, it in sorted(ledger.iterations.items()):
            table.add_row(str(i), *(_figure(it.figures.get(k, "")) for k in keys))
        console.print(table)
