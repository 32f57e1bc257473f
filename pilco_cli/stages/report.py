"""``pilco report``: the run's report, ``RUN/report/`` (index.html, *.png, summary.json).

``pilco report RUN`` reads the run directory (run.json, config.toml, the trials and the
iterations' model, prediction and rollout files) and writes, atomically, what
:mod:`pilco_cli.report` describes: a self-contained index.html with the learning curve, the
predictions of the latest and of the first successful iteration against their trials
(mean ± 2σ), the iterations table, the GP hyperparameters and the timings per stage; the
same figures as PNG files and as summary.json. It changes nothing else in the run, so it can
run while ``pilco run`` is working on the same run.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from pilco_cli.recording import CONFIG_NOTE
from pilco_cli.report import Report, write_report

__all__ = ["report"]


def report(run_path: Path) -> Report:
    """Write the run's report and say where it is.

    Steps
    -----
    1. Write the report (:func:`pilco_cli.report.write_report`).
    2. Print the files and what the report shows.

    Raises
    ------
    UserError
        Not a run directory, no trials, or an unusable artifact.
    """
    # 1) the report
    t0 = time.perf_counter()
    rep = write_report(run_path)
    seconds = time.perf_counter() - t0
    if not rep.summary["run"]["config_matches"]:
        typer.echo(CONFIG_NOTE.format(run=run_path), err=True)
    # 2) say so
    s = rep.summary
    shown = [
        f"latest iteration {s['latest_iteration']}" if s["latest_iteration"] is not None else "",
        f"first success in iteration {s['first_success_iteration']}"
        if s["first_success_iteration"] is not None
        else "no successful trial yet",
    ]
    typer.echo(
        f"wrote {rep.directory / 'index.html'} ({len(s['iterations'])} iterations, "
        f"{len(s['trials'])} trials; {', '.join(x for x in shown if x)}) and "
        f"{len(rep.files) - 1} more files in {rep.directory} in {seconds:.1f} s"
    )
    return rep
