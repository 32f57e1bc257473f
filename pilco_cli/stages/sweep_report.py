"""``pilco sweep-report``: the sweep's report, DIR/report.html, DIR/summary.json, the curve.

``pilco sweep-report DIR`` reads the sweep directory (sweep.json and each run's run.json,
config.toml and rollouts) and writes what :mod:`pilco_cli.sweepreport` describes. It changes
nothing else, so it can run while ``pilco sweep DIR`` is working: runs not yet done are
shown with their state. ``--long-s S`` also runs each successful run's final policy for
trials of S seconds on the system (``--long-draws`` of them from fresh initial states).
``--baseline FILE`` (repeatable) adds a model-free baseline's results
(``benchmarks/model_free.py --json``) to the page, the summary and the curve.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from pilco_cli.sweepreport import (
    SweepReport,
    code_warning,
    interrupted_note,
    write_sweep_report,
)

__all__ = ["sweep_report"]


def sweep_report(
    directory: Path,
    *,
    long_s: float = 0.0,
    draws: int = 0,
    baselines: list[Path] | tuple[Path, ...] = (),
) -> SweepReport:
    """Write the sweep's report and say where it is and what it found.

    Steps
    -----
    1. Write the report (:func:`pilco_cli.sweepreport.write_sweep_report`).
    2. Print one line per grid point (success rate, median interaction to the first success),
       a warning if the runs were made by more than one version of pilco's code
       (:func:`pilco_cli.sweepreport.code_warning`), a note on interrupted runs
       (:func:`pilco_cli.sweepreport.interrupted_note`), and the files.

    Raises
    ------
    UserError
        Not a sweep directory, a damaged sweep.json or run, no run started yet, or a bad
        baseline file (:func:`pilco_cli.sweepreport.load_baseline`).
    """
    # 1) the report
    t0 = time.perf_counter()
    rep = write_sweep_report(directory, long_s=long_s, draws=draws, baselines=baselines)
    # 2) say so
    for p in rep.summary["points"]:
        med = p["interaction_s"]["median"]
        typer.echo(
            f"{p['slug']}: {p['successes']}/{p['done']} done run(s) with a successful trial"
            + (f", median {med:.1f} s of interaction to the first" if med is not None else "")
            + f"; solved {p['solved']}/{p['done']}"
            + (f"; {p['not_done']} of {p['runs']} run(s) not done" if p["not_done"] else "")
        )
    if (warning := code_warning(rep.summary)) is not None:
        typer.echo(f"warning: {warning}", err=True)
    if (note := interrupted_note(rep.summary)) is not None:
        typer.echo(f"note: {note}")
    for b in rep.summary["baselines"]:
        med = b["interaction_s"]["median"]
        typer.echo(
            f"{b['method']}: {b['successes']}/{b['runs']} seed(s) solved"
            + (f", median {med:.0f} s of interaction" if med is not None else "")
        )
    typer.echo(
        f"wrote {rep.files[-1]} (and {', '.join(f.name for f in rep.files[:-1])}) in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return rep
