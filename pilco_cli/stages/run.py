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

A solved run (its last K trials succeeded) stops there: ``pilco run RUN`` says so and how to
continue. An explicit ``--iterations N`` beyond its last iteration continues it: the run keeps
learning to iteration N without the success stop (it says so). The call records what it was
asked in run.json (the run-level stage ``run``: ``running`` while a call works, with
``iterations`` = N and ``continue_to``, the iteration a continuation past a solve goes to), so
that a call killed at any point and started again with the same N makes the same decision: a
killed continuation goes on to N, and a call killed just after the trial that solved the run
stops there, as the uninterrupted calls do. A call with another N decides afresh.

Each completed iteration prints one line of a table (:data:`COLUMNS`) from run.json: the
trials recorded so far, the interaction time so far, the GP's training NLL (summed over the
outputs), the predicted J of the optimised policy, the actual cost of its trial, success, and
the wall time of the iteration's three stages (their recorded ``seconds``). The stages' own
output is hidden unless ``--verbose`` (it is shown when a stage fails).

Progress goes to stderr (:mod:`pilco_cli.progress`), so stdout holds the table alone: on a
terminal a spinner names the stage at work and, while the policy is optimised, a live bar
shows J, the evaluations and the elapsed time; elsewhere (a log file) each stage writes a
timestamped line when it starts (with its sizes: trials, n, D, E, n_basis, H) and when it
ends (seconds, result).

Because every stage is a function of the seed, the config and the files before it, a run that
was killed at any point and resumed ends with the same artifacts as an uninterrupted one.
"""

from __future__ import annotations

import io
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext, redirect_stdout, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from pilco_cli import __code_id__
from pilco_cli.errors import UserError
from pilco_cli.health import refuse_damage
from pilco_cli.hints import arg
from pilco_cli.lock import run_lock
from pilco_cli.progress import progress_console
from pilco_cli.rundir import Ledger, RunDir, now, predicted_J
from pilco_cli.stages.collect import collect
from pilco_cli.stages.fit import fit
from pilco_cli.stages.init import init_run
from pilco_cli.stages.optimize import done, optimize
from pilco_cli.stages.rollout import interaction_seconds, rollout

__all__ = [
    "COLUMNS",
    "RUN_STAGE",
    "IterationRow",
    "RunSummary",
    "iteration_row",
    "last_iteration",
    "run",
    "solved_at",
    "success_streak",
]

#: The run-level stage of run.json that records what the current (or last) call was asked.
RUN_STAGE = "run"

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
        The GP's negative log marginal likelihood after training, summed over the outputs
        (NaN for a model without one, the BNN: printed as ``-``).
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
            f"{self.train_nll:.4g}" if math.isfinite(self.train_nll) else "-",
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
    continued : bool
        Whether this call continued a solved run past its solve (``--iterations``).
    """

    path: Path
    rows: list[IterationRow]
    reason: str
    continued: bool = False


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


def solved_at(ledger: Ledger, K: int) -> int | None:
    """The iteration whose trial made the current success streak reach ``K`` trials.

    None if the streak is shorter than ``K`` or that trial is not a learning iteration's
    (a random or imported trial).
    """
    n = success_streak(ledger)
    if n < K:
        return None
    return ledger.trials[len(ledger.trials) - n + K - 1].iteration


def last_iteration(ledger: Ledger) -> int:
    """The last iteration whose rollout is done (0: none)."""
    return max((i for i in ledger.iterations if done(ledger, "rollout", i)), default=0)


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
                f"{arg(target)} --force --set ...`)"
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


def _stops_solved(ledger: Ledger, K: int, continue_to: int) -> bool:
    """Whether the success stop ends the run now: the last ``K`` trials succeeded and the run
    is not inside a continuation (its last iteration is at least ``continue_to``)."""
    return success_streak(ledger) >= K and last_iteration(ledger) >= continue_to


def _finished(ledger: Ledger, N: int, K: int, n_random: int, continue_to: int = 0) -> str | None:
    """Why the run needs no more work (``"solved"``, ``"iterations"``), or None.

    ``n_random`` is ``loop.initial_random_trials`` (what a run with N = 0 does);
    ``continue_to`` the iteration a continuation past a solve goes to (0: none).
    """
    if _stops_solved(ledger, K, continue_to):
        return "solved"
    if sum(t.source == "random" for t in ledger.trials) < n_random:
        return None
    if all(done(ledger, "rollout", i) for i in range(1, N + 1)):
        return "iterations"
    return None


#: The sources of trials in the ledger, in the order the start line lists them.
_SOURCES = ("random", "policy", "imported")


def _start_line(path: Path, ledger: Ledger, dt: float, goal: str) -> str:
    """The line before the iteration table: the trials so far, by source, and the plan.

    A fresh run has only its random trials; a resumed one also lists its policy (and
    imported) trials, each source with its own interaction time, then the total;
    ``goal`` says how far the call learns.
    """
    steps = {s: [t.steps for t in ledger.trials if t.source == s] for s in _SOURCES}
    shown = ["random", *(s for s in _SOURCES[1:] if steps[s])]
    if len(shown) == 1:
        n, seconds = len(steps["random"]), sum(steps["random"]) * dt
        trials = f"{n} random trial(s), {seconds:.1f} s of interaction"
    else:
        trials = ", ".join(
            f"{len(steps[s])} {s} trial(s) ({sum(steps[s]) * dt:.1f} s)" for s in shown
        )
        trials += f", {interaction_seconds(ledger, dt):.1f} s of interaction in all"
    return f"{path}: {trials}; {goal}"


def _record_call(path: Path, N: int, continue_to: int, state: str) -> None:
    """Record the call in run.json's run-level stage :data:`RUN_STAGE` (a fresh read)."""
    rd = RunDir.open(path)
    rec = rd.stage_record(RUN_STAGE)
    if state == "running":
        rec.started, rec.finished = now(), None
    else:
        rec.finished = now()
    rec.state = state
    rec.figures = {"iterations": N, "continue_to": continue_to}
    rd.save_ledger()


@contextmanager
def _call(path: Path, N: int, continue_to: int) -> Iterator[None]:
    """Record the call as ``running`` for the ``with`` body, then ``done``.

    A call that stops on an error (a :class:`UserError`, a full disk, Ctrl-C) is recorded
    ``pending`` with the same figures, as far as run.json can still be saved, so no stage is
    left ``running`` by an error; a killed call stays ``running``. Either way the next call
    with the same ``--iterations`` resumes its decision (step 3 of :func:`run`). A call that
    stopped before any stage changed the run (e.g. refused by the memory check) leaves
    run.json as it found it.
    """
    before = RunDir.open(path).ledger
    _record_call(path, N, continue_to, "running")
    try:
        yield
    except BaseException:
        with suppress(Exception):  # the disk may still be full: the original error matters
            rd = RunDir.open(path)
            if _but_the_call(rd.ledger) == _but_the_call(before):
                rd.ledger = before
                rd.save_ledger()
            else:
                _record_call(path, N, continue_to, "pending")
        raise
    _record_call(path, N, continue_to, "done")


def _but_the_call(ledger: Ledger) -> dict[str, Any]:
    """The ledger's content without the call's record (:data:`RUN_STAGE`)."""
    out = ledger.model_dump(mode="json")
    out["stages"].pop(RUN_STAGE, None)
    return out


def run(
    target: Path,
    *,
    run_dir: Path | None = None,
    iterations: int | None = None,
    seed: int | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    verbose: bool = False,
    console: Console | None = None,
    max_memory: str | None = None,
    threads: int | None = 1,
    jobs: int | None = 1,
) -> RunSummary:
    """Initialise if needed, collect the random trials, then iterate fit → optimize → rollout.

    ``console`` is where progress goes (default: stderr; see the module docstring): live
    displays on a terminal, timestamped stage lines elsewhere; the table goes to stdout.

    Steps
    -----
    1. Resolve the run: an existing run directory, or ``init`` from a config file.
    2. Take the run's lock for the rest; refuse a run with damaged artifacts, naming them
       (:func:`pilco_cli.health.refuse_damage`; ``pilco repair`` re-creates them).
    3. Decide what this call does: resume the decision of a killed or failed call with the
       same N (run.json's ``run`` stage left ``running`` or ``pending``, :func:`_call`), or
       continue a solved run past its solve when ``--iterations`` asks for more iterations
       than it has.
    4. If the run has already stopped (solved, or N iterations done): show its table, say so
       (for a solved run: how to continue).
    5. Record the call as running (:func:`_call`), with a note when stages done so far were
       made by other code (:data:`pilco_cli.__code_id__`); record the missing random trials.
    6. For III = 1..N until the last K trials succeeded (no success stop inside a
       continuation): fit, optimize, rollout; print the iteration's line. Record the call done.

    ``max_memory`` (``--max-memory``) goes to collect, fit and optimize: each checks its own
    estimated peak memory before it starts (:mod:`pilco_cli.resources`). ``threads``
    (``--threads``) goes to optimize, which runs J and dJ/dθ on that many threads, or for
    None on :func:`pilco_cli.resources.auto_threads`' choice (:mod:`core.parallel`; the
    results do not depend on it), and ``jobs`` (``--jobs``), the processes it shares its
    optimisations out to (None: :func:`pilco_cli.resources.auto_jobs`; nor on it).

    Returns
    -------
    RunSummary

    Raises
    ------
    UserError
        From any stage (its output is shown), or a bad target.
    """
    out: Callable[[str], Any] = typer.echo
    console = progress_console(console)
    # 1) the run
    path = _resolve(Path(target), run_dir, seed, overrides)
    # 2) the lock
    with run_lock(path):
        rd = RunDir.open(path)
        config = rd.load_config()
        refuse_damage(rd, config)  # a damaged artifact is repaired first (`pilco repair`)
        N = config.loop.iterations if iterations is None else iterations
        K = config.loop.success.consecutive
        dt = config.system.dt
        t0 = time.perf_counter()

        def rows_until(n: int) -> list[IterationRow]:
            ledger = RunDir.open(path).ledger
            rows = [iteration_row(ledger, i, dt) for i in range(1, n + 1)]
            return [r for r in rows if r is not None]

        # 3) resume a killed call's decision, or continue a solved run
        ledger = rd.ledger
        last = last_iteration(ledger)
        prev = ledger.stages.get(RUN_STAGE)
        resuming = (
            prev is not None
            and prev.state in ("running", "pending")
            and prev.figures.get("iterations") == N
        )
        continue_to = int(prev.figures.get("continue_to", 0)) if resuming else 0
        solved = solved_at(ledger, K)
        solved_text = (
            f"at iteration {solved}" if solved is not None else f"(its last {K} trial(s) succeeded)"
        )
        continued = resuming and last < continue_to
        if (
            not resuming
            and iterations is not None
            and N > last
            and _stops_solved(ledger, K, continue_to)
        ):
            continue_to, continued = N, True
        # 4) already stopped
        reason = _finished(ledger, N, K, config.loop.initial_random_trials, continue_to)
        if reason is not None:
            rows = rows_until(last)
            if rows:
                out(header())
                for row in rows:
                    out(row.line())
            if reason == "solved":
                why = (
                    f"it was solved {solved_text}: the last {K} trial(s) succeeded; nothing to "
                    f"do; `pilco run {arg(path)} --iterations {last + 1}` (or more) continues "
                    "learning"
                )
                if prev is not None and prev.state in ("running", "pending") and not resuming:
                    n_prev = prev.figures.get("iterations")
                    why += (
                        f"; the interrupted call that was continuing it goes on with "
                        f"`pilco run {arg(path)} --iterations {n_prev}`"
                        if int(prev.figures.get("continue_to", 0)) > last
                        else ""
                    )
            else:
                why = f"all {N} iteration(s) are done (--iterations to go further); nothing to do"
            out(f"{path}: the run has already finished: {why}")
            if resuming:
                _record_call(path, N, continue_to, "done")
            return RunSummary(path, rows, "finished")

        def stage(label: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
            status = console.status(label) if console.is_terminal and not verbose else nullcontext()
            with status, _quiet(verbose):
                return fn(*args, **kwargs)

        # 5) the call (saying so when done stages were made by other code), the random trials
        other = {r.code for r in ledger.stage_records() if r.state == "done" and r.code}
        other.discard(__code_id__)
        if other:
            typer.echo(
                f"note: {path}: stages done so far were made by other code "
                f"({', '.join(sorted(other))}); this pilco is {__code_id__} and makes the rest "
                f"(`pilco status {arg(path)}` shows each stage's)",
                err=True,
            )
        with _call(path, N, continue_to):
            if continued:
                out(
                    f"{path}: the run was solved {solved_text}; continuing to iteration {N} as "
                    f"asked (--iterations {N}), without the success stop"
                )
            stage(
                "collecting the random trials ...",
                collect,
                path,
                random=True,
                progress=console,
                max_memory=max_memory,
            )
            goal = (
                f"learning to iteration {N}"
                if continued
                else f"learning for at most {N} iteration(s), until {K} trial(s) in a row succeed"
            )
            out(_start_line(path, RunDir.open(path).ledger, dt, goal))
            # 6) iterations
            out(header())
            rows: list[IterationRow] = []
            reason = "iterations"
            for it in range(1, N + 1):
                if _stops_solved(RunDir.open(path).ledger, K, continue_to):
                    reason = "solved"
                    break
                for label, fn, limit in (
                    ("fitting the model", fit, {"max_memory": max_memory}),
                    (
                        "optimising the policy",
                        optimize,
                        {"max_memory": max_memory, "threads": threads, "jobs": jobs},
                    ),
                    ("running the policy", rollout, {}),
                ):
                    stage(
                        f"iteration {it}: {label} ...",
                        fn,
                        path,
                        iteration=it,
                        progress=console,
                        **limit,
                    )
                row = iteration_row(RunDir.open(path).ledger, it, dt)
                rows.append(row)
                out(row.line())
            else:
                if not continued and _stops_solved(RunDir.open(path).ledger, K, continue_to):
                    reason = "solved"
        ledger = RunDir.open(path).ledger
        total = interaction_seconds(ledger, dt)
        streak = success_streak(ledger)
        if reason == "solved":
            what = f"solved: the last {K} trial(s) succeeded"
        elif continued:
            what = (
                f"continued to iteration {N} as asked (solved {solved_text}); the last "
                f"{streak} trial(s) in a row succeeded"
            )
        else:
            what = f"stopped after {N} iteration(s) without {K} successful trial(s) in a row"
        out(
            f"{path}: {what}; {len(ledger.trials)} trials, {total:.1f} s of interaction, "
            f"{time.perf_counter() - t0:.1f} s wall time in this call"
        )
        return RunSummary(path, rows, reason, continued)
