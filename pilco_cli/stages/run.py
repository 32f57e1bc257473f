"""``pilco run``: the whole learning loop (seed, Alg. 1), resumable.

``pilco run CONFIG [--run DIR] [--seed S] [--set SECTION.KEY=VALUE ...]`` initialises the
run directory as ``pilco init`` does (nothing to do if it already holds this config);
``pilco run RUN`` continues an existing run. Then, holding the run's lock (:mod:`pilco_cli.lock`):

1. the random trials still missing to reach ``loop.initial_random_trials``
   (``pilco collect RUN --random``);
2. per learning iteration III = 1, 2, ...: ``fit`` → ``optimize`` → ``rollout`` (the stage
   functions themselves, each idempotent: done work is skipped, interrupted work redone from
   its start);
3. stop after iteration N (``--iterations``, default ``loop.iterations``) or as soon as the
   last K = ``loop.success.consecutive`` trials succeeded.

Each completed iteration prints one line of a table (:data:`COLUMNS`) from run.json: the
trials recorded so far, the interaction time so far, the GP's training NLL (summed over the
outputs), the predicted J of the optimised policy, the actual cost of its trial, success, and
the wall time of the iteration's three stages (their recorded ``seconds``). The stages' own
output is hidden unless ``--verbose`` (it is shown when a stage fails).

Because every stage is a function of the seed, the config and the files before it, a run that
was killed at any point and resumed ends with the same artifacts as an uninterrupted one.
"""

from __future__ import annotations

import io
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext, redirect_stdout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from pilco_cli.errors import UserError
from pilco_cli.lock import run_lock
from pilco_cli.rundir import Ledger, RunDir, predicted_J
from pilco_cli.stages.collect import collect
from pilco_cli.stages.fit import fit
from pilco_cli.stages.init import init_run
from pilco_cli.stages.optimize import done, optimize
from pilco_cli.stages.rollout import interaction_seconds, rollout

__all__ = ["COLUMNS", "IterationRow", "RunSummary", "iteration_row", "run", "success_streak"]

#: Columns of the per-iteration table: (header, width).
COLUMNS = (
    ("iteration", 9),
    ("trials", 6),
    ("interaction s", 13),
    ("GP NLL", 10),
    ("predicted J", 11),
    ("trial cost", 10),
    ("success", 7),
    ("wall s", 7),
)


@dataclass(frozen=True)
class IterationRow:
    """One line of the table: a completed iteration, from run.json.

    Attributes
    ----------
    iteration : int
    trials : int
        Trials recorded up to and including the iteration's rollout.
    interaction_s : float
        Duration of those trials, s.
    train_nll : float
        The GP's negative log marginal likelihood after training, summed over the outputs.
    predicted_J : float
        J of the optimised policy under the model.
    trial_cost : float
        Σ_{t=1..T} c(x_t) of the rollout trial.
    success : bool
    wall_s : float
        Recorded seconds of the iteration's fit, optimize and rollout.
    """

    iteration: int
    trials: int
    interaction_s: float
    train_nll: float
    predicted_J: float
    trial_cost: float
    success: bool
    wall_s: float

    def line(self) -> str:
        values = (
            str(self.iteration),
            str(self.trials),
            f"{self.interaction_s:.1f}",
            f"{self.train_nll:.4g}",
            f"{self.predicted_J:.4g}",
            f"{self.trial_cost:.4g}",
            "yes" if self.success else "no",
            f"{self.wall_s:.1f}",
        )
        return "  ".join(v.rjust(w) for v, (_, w) in zip(values, COLUMNS, strict=True))


@dataclass(frozen=True)
class RunSummary:
    """What ``pilco run`` did.

    Attributes
    ----------
    path : Path
        The run directory.
    rows : list of IterationRow
        Every completed iteration up to where the run stopped.
    reason : str
        Why it stopped: ``"solved"``, ``"iterations"`` (N reached) or ``"finished"`` (it
        had stopped before this call).
    """

    path: Path
    rows: list[IterationRow]
    reason: str


def header() -> str:
    """The table's header line."""
    return "  ".join(h.rjust(w) for h, w in COLUMNS)


def success_streak(ledger: Ledger) -> int:
    """How many of the last trials in a row succeeded (``figures["success"]`` true)."""
    n = 0
    for t in reversed(ledger.trials):
        if t.figures.get("success") is not True:
            break
        n += 1
    return n


def iteration_row(ledger: Ledger, iteration: int, dt: float) -> IterationRow | None:
    """The table line of ``iteration`` if its rollout is done (else None)."""
    if not done(ledger, "rollout", iteration):
        return None
    it = ledger.iterations[iteration]
    figs = it.stages["rollout"].figures
    position = next((p for p, t in enumerate(ledger.trials) if t.index == figs.get("trial")), None)
    if position is None:
        return None
    trial = ledger.trials[position]
    wall = sum(float(it.stages[s].figures.get("seconds", 0.0)) for s in it.stages)
    return IterationRow(
        iteration=iteration,
        trials=position + 1,
        interaction_s=interaction_seconds(ledger, dt, position),
        train_nll=float(it.figures.get("train_nll", float("nan"))),
        predicted_J=predicted_J(it.figures),
        trial_cost=float(trial.figures.get("cost_sum", float("nan"))),
        success=bool(trial.figures.get("success", False)),
        wall_s=wall,
    )


def _resolve(
    target: Path, run_dir: Path | None, seed: int | None, overrides: list[str] | tuple[str, ...]
) -> Path:
    """The run directory of ``target``: an existing run, or one initialised from a config."""
    if target.is_dir():
        rd = RunDir.open(target)
        if run_dir is not None and Path(run_dir).resolve() != target.resolve():
            raise UserError(
                f"{target} is a run directory; --run only names the directory of a new run "
                f"made from a config (`pilco run CONFIG --run DIR`)"
            )
        if seed is not None and seed != rd.ledger.seed:
            raise UserError(
                f"{target} is a run with seed {rd.ledger.seed}; --seed {seed} only applies when "
                f"starting from a config (`pilco run CONFIG --run DIR --seed {seed}`)"
            )
        if overrides:
            raise UserError(
                f"{target} is a run directory; --set only applies when starting from a config "
                f"(its config is fixed at `pilco init`; change it with `pilco init CONFIG --run "
                f"{target} --force --set ...`)"
            )
        return rd.path
    if not target.exists():
        raise UserError(f"{target} not found: give a config file or a run directory")
    return init_run(target, run=run_dir, seed=seed, overrides=overrides).path


@contextmanager
def _quiet(verbose: bool) -> Iterator[io.StringIO | None]:
    """Hide the stages' standard output unless ``verbose``; show it if a stage fails."""
    if verbose:
        yield None
        return
    buf = io.StringIO()
    try:
        with redirect_stdout(buf):
            yield buf
    except (typer.Exit, KeyboardInterrupt):
        raise
    except BaseException:
        sys.stdout.write(buf.getvalue())
        raise


def _finished(ledger: Ledger, N: int, K: int, n_random: int) -> str | None:
    """Why the run needs no more work (``"solved"``, ``"iterations"``), or None.

    ``n_random`` is ``loop.initial_random_trials`` (what a run with N = 0 does).
    """
    if success_streak(ledger) >= K:
        return "solved"
    if sum(t.source == "random" for t in ledger.trials) < n_random:
        return None
    if all(done(ledger, "rollout", i) for i in range(1, N + 1)):
        return "iterations"
    return None


def run(
    target: Path,
    *,
    run_dir: Path | None = None,
    iterations: int | None = None,
    seed: int | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    verbose: bool = False,
    max_memory: str | None = None,
) -> RunSummary:
    """Initialise if needed, collect the random trials, then iterate fit → optimize → rollout.

    Steps
    -----
    1. Resolve the run: an existing run directory, or ``init`` from a config file.
    2. Take the run's lock for the rest.
    3. If the run has already stopped (solved, or N iterations done): show its table, say so.
    4. Record the missing random trials.
    5. For III = 1..N until the last K trials succeeded: fit, optimize, rollout; print the
       iteration's line.

    ``max_memory`` (``--max-memory``) goes to collect, fit and optimize: each checks its own
    estimated peak memory before it starts (:mod:`pilco_cli.resources`).

    Returns
    -------
    RunSummary

    Raises
    ------
    UserError
        From any stage (its output is shown), or a bad target.
    """
    out: Callable[[str], Any] = typer.echo
    console = Console(file=sys.stdout)
    # 1) the run
    path = _resolve(Path(target), run_dir, seed, overrides)
    # 2) the lock
    with run_lock(path):
        rd = RunDir.open(path)
        config = rd.load_config()
        N = config.loop.iterations if iterations is None else iterations
        K = config.loop.success.consecutive
        dt = config.system.dt
        t0 = time.perf_counter()

        def rows_until(n: int) -> list[IterationRow]:
            ledger = RunDir.open(path).ledger
            rows = [iteration_row(ledger, i, dt) for i in range(1, n + 1)]
            return [r for r in rows if r is not None]

        # 3) already stopped
        reason = _finished(rd.ledger, N, K, config.loop.initial_random_trials)
        if reason is not None:
            ledger = rd.ledger
            rows = rows_until(
                max((i for i in ledger.iterations if done(ledger, "rollout", i)), default=0)
            )
            if rows:
                out(header())
                for row in rows:
                    out(row.line())
            why = (
                f"the last {K} trial(s) succeeded"
                if reason == "solved"
                else f"all {N} iteration(s) are done (--iterations to go further)"
            )
            out(f"{path}: the run has already finished: {why}; nothing to do")
            return RunSummary(path, rows, "finished")

        def stage(label: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
            status = console.status(label) if console.is_terminal and not verbose else nullcontext()
            with status, _quiet(verbose):
                return fn(*args, **kwargs)

        # 4) random trials
        stage("collecting the random trials ...", collect, path, random=True, max_memory=max_memory)
        ledger = RunDir.open(path).ledger
        n_random = sum(t.source == "random" for t in ledger.trials)
        out(
            f"{path}: {n_random} random trial(s), {interaction_seconds(ledger, dt):.1f} s of "
            f"interaction; learning for at most {N} iteration(s), until {K} trial(s) in a row "
            "succeed"
        )
        # 5) iterations
        out(header())
        rows: list[IterationRow] = []
        reason = "iterations"
        for it in range(1, N + 1):
            if success_streak(RunDir.open(path).ledger) >= K:
                reason = "solved"
                break
            stage(
                f"iteration {it}: fitting the model ...",
                fit,
                path,
                iteration=it,
                max_memory=max_memory,
            )
            stage(
                f"iteration {it}: optimising the policy ...",
                optimize,
                path,
                iteration=it,
                max_memory=max_memory,
            )
            stage(f"iteration {it}: running the policy ...", rollout, path, iteration=it)
            row = iteration_row(RunDir.open(path).ledger, it, dt)
            rows.append(row)
            out(row.line())
        else:
            if success_streak(RunDir.open(path).ledger) >= K:
                reason = "solved"
        ledger = RunDir.open(path).ledger
        total = interaction_seconds(ledger, dt)
        if reason == "solved":
            what = f"solved: the last {K} trial(s) succeeded"
        else:
            what = f"stopped after {N} iteration(s) without {K} successful trial(s) in a row"
        out(
            f"{path}: {what}; {len(ledger.trials)} trials, {total:.1f} s of interaction, "
            f"{time.perf_counter() - t0:.1f} s wall time in this call"
        )
        return RunSummary(path, rows, reason)
