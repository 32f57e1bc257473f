"""``pilco status``: the run's ledger as readable tables, its progress and its health.

After the tables: where the run stands (:func:`progress`: solved, finished or in progress,
and the next command) and the health check of every artifact the ledger lists
(:func:`pilco_cli.health.check_run`): one line per damaged artifact with what is wrong and
the command that fixes it, then ``health: healthy`` or ``health: N problem(s)``. With damage
the command ends with one ``error:`` line and exit code 2 (:data:`EXIT_DAMAGED`), so a script
can test a run with ``pilco status RUN``; a damaged run.json is reported the same way.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from pilco_cli import __code_id__
from pilco_cli.config import Config
from pilco_cli.errors import EXIT_USER_ERROR, UserError
from pilco_cli.health import Problem, check_run
from pilco_cli.hints import arg
from pilco_cli.lock import lock_holder
from pilco_cli.rundir import Ledger, RunDir, StageRecord
from pilco_cli.stages.fit import default_iteration
from pilco_cli.stages.optimize import done
from pilco_cli.stages.run import success_streak

__all__ = ["EXIT_DAMAGED", "code_line", "progress", "status"]

#: Exit code of ``pilco status`` when it finds damage (that of every user error).
EXIT_DAMAGED = EXIT_USER_ERROR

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


def code_line(ledger: Ledger) -> str:
    """Which code made the run's stages (:data:`pilco_cli.__code_id__`), against this pilco's.

    One id: ``ID`` (and whether it is this pilco's); several: each id with its stages counted,
    and a warning that a run resumed by other code need not give what an uninterrupted one
    gives; none recorded (a run made before stages recorded it): said so.
    """
    ids = Counter(rec.code for rec in ledger.stage_records() if rec.code)
    if not ids:
        return f"not recorded by the run's stages; this pilco is {__code_id__}"
    if len(ids) == 1:
        (only,) = ids
        return only + (" (this pilco)" if only == __code_id__ else f"; this pilco is {__code_id__}")
    each = ", ".join(f"{k} ({n} stage(s))" for k, n in ids.items())
    return (
        f"the stages were made by {len(ids)} versions of pilco's code: {each}; this pilco is "
        f"{__code_id__}. A run resumed by other code need not give what an uninterrupted one "
        "gives"
    )


#: What a stage recorded as running is, by whether a process holds the run's lock.
_MARKS = ("at work now", "interrupted")


def progress(rd: RunDir, config: Config) -> str:
    """Where the run stands and the next command: solved, finished or in progress.

    * solved: the last ``loop.success.consecutive`` trials succeeded (as ``pilco run`` stops);
    * finished: the rollouts of iterations 1..``loop.iterations`` are done, not solved;
    * in progress: otherwise, naming the next stage to run (``interrupted`` when run.json
      marks it running and no process holds the run's lock, ``at work now`` when one does).
    """
    ledger, path = rd.ledger, arg(rd.path)
    K, N = config.loop.success.consecutive, config.loop.iterations
    look = f"`pilco report {path}` and `pilco view {path}` show it"
    if success_streak(ledger) >= K:
        return (
            f"solved: the last {K} trial(s) succeeded; {look}, `pilco export {path} --out "
            "policy.json` exports the policy"
        )
    n_random = sum(t.source == "random" for t in ledger.trials)
    if n_random >= config.loop.initial_random_trials and all(
        done(ledger, "rollout", i) for i in range(1, N + 1)
    ):
        n = max(i for i in ledger.iterations if done(ledger, "rollout", i)) if N else 0
        return (
            f"finished: {n} iteration(s) done (loop.iterations = {N}) without {K} successful "
            f"trial(s) in a row; `pilco run {path} --iterations {n + 1}` learns further; {look}"
        )
    if n_random < config.loop.initial_random_trials:
        nxt = f"{config.loop.initial_random_trials - n_random} random trial(s)"
    else:
        it = default_iteration(ledger)
        stage = next(s for s in ("fit", "optimize", "rollout") if not done(ledger, s, it))
        rec = ledger.iterations.get(it)
        state = rec.stages[stage].state if rec is not None and stage in rec.stages else ""
        if state == "running":
            state = "at work now" if lock_holder(rd.path) is not None else "interrupted"
        nxt = f"the {stage} of iteration {it}" + (f" ({state})" if state in _MARKS else "")
    return f"in progress: next {nxt}; `pilco run {path}` continues"


def _problems(rd: RunDir) -> tuple[Config | None, list[Problem]]:
    try:
        config = rd.load_config()
    except UserError:
        return None, check_run(rd)  # names the config's problem
    return config, check_run(rd, config)


def status(run_path: Path, console: Console | None = None) -> list[Problem]:
    """Print the run's summary, stages, trials, iterations, progress and health.

    Steps
    -----
    1. Open the run and print its summary (config hash, seed, versions, the code that made
       its stages: :func:`code_line`).
    2. One table of the run-level stages and the per-iteration stages.
    3. One table of the trials, with any key figures recorded for them.
    4. One table of the iterations' key figures, if any.
    5. The progress (:func:`progress`) and the health check, one line per problem.

    Returns
    -------
    list of Problem
        The damaged artifacts (empty: healthy).

    Raises
    ------
    UserError
        A damaged run.json, or not a run directory.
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
        f"  versions {versions}\n"
        f"  code     {escape(code_line(ledger))}",
        soft_wrap=True,
    )
    # 2) stages
    table = Table(title="stages (UTC)", title_justify="left")
    for col in ("stage", "iteration", "state", "started", "finished", "code"):
        table.add_column(col)
    rows = [("", name, rec) for name, rec in ledger.stages.items()] + [
        (str(i), name, rec)
        for i, it in sorted(ledger.iterations.items())
        for name, rec in it.stages.items()
    ]
    busy = lock_holder(rd.path) is not None
    for it, name, rec in rows:
        code = rec.code or ""
        table.add_row(name, it, _state(rec, busy), _time(rec.started), _time(rec.finished), code)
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
    # 5) progress and health
    config, problems = _problems(rd)
    if config is not None:
        console.print(f"[bold]state[/]  {escape(progress(rd, config))}", soft_wrap=True)
    for p in problems:
        console.print(f"[red]damaged[/] {escape(p.line())}", soft_wrap=True)
    console.print(
        f"[bold]health[/] {f'{len(problems)} problem(s)' if problems else 'healthy'}",
        soft_wrap=True,
    )
    return problems
