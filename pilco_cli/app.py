"""The ``pilco`` command line: option parsing only; each command's work is in pilco_cli.stages.

Errors a user can cause raise :class:`~pilco_cli.errors.UserError`; the command group catches
it around every command and prints ``error: <message>`` on stderr with exit code 2, without a
traceback. Ctrl-C ends a command with exit code 130 and one message (the interrupted stage is
left incomplete, to be redone). Any other exception is a bug and keeps its traceback.

Every command that changes a run directory holds its lock (:mod:`pilco_cli.lock`) while it
works: ``init --force``, ``collect``, ``import``, ``fit``, ``optimize``, ``rollout`` and ``run``
(``rollout --dry-run`` and ``export`` change nothing there and take no lock; nor do ``view``
and ``report``, which only write their own files, recording.rrd / recording.rbl and report/,
atomically).
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from pilco_cli import __version__
from pilco_cli.errors import EXIT_USER_ERROR, UserError

#: Exit status after Ctrl-C (128 + SIGINT).
EXIT_INTERRUPTED = 130

__all__ = ["app", "main"]


class _Group(TyperGroup):
    """The command group: turns a :class:`UserError` into one message and exit code 2."""

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except UserError as e:
            typer.echo(f"error: {e}", err=True)
            ctx.exit(EXIT_USER_ERROR)
        except KeyboardInterrupt:
            typer.echo(
                "interrupted (Ctrl-C): the stage that was running is left incomplete and "
                "nothing half-written was kept; run the command again to redo it from its start",
                err=True,
            )
            ctx.exit(EXIT_INTERRUPTED)


app = typer.Typer(
    cls=_Group,
    name="pilco",
    help="PILCO: learn a controller from a few trials with a Gaussian-process dynamics model. "
    "Each stage reads and writes a run directory.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)

RunArg = Annotated[Path, typer.Argument(help="The run directory (made by `pilco init`).")]


def _max_memory(value: str | None) -> str | None:
    """Check a ``--max-memory`` value when the command line is read (:func:`parse_size`)."""
    from pilco_cli.resources import parse_size

    parse_size(value)
    return value


MaxMemoryOpt = Annotated[
    str | None,
    typer.Option(
        "--max-memory",
        callback=_max_memory,
        metavar="SIZE",
        envvar="PILCO_MAX_MEMORY",
        help="Memory the stage may use, e.g. 8G or 512M (default: what is available, from "
        "/proc/meminfo and a cgroup limit); a stage whose estimated peak is larger is refused. "
        "none skips the check.",
    ),
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pilco {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """PILCO experiment orchestrator."""


@app.command()
def init(
    config: Annotated[Path, typer.Argument(help="Scenario config, e.g. configs/cartpole.toml.")],
    run: Annotated[
        Path | None,
        typer.Option("--run", help="Run directory to create (default: runs/<config stem>)."),
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", min=0, help="Run seed (same as --set run.seed=N).")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="SECTION.KEY=VALUE",
            help="Override one config value (a TOML value, else a string); repeatable.",
        ),
    ] = None,
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Re-initialise, deleting the run's previous trials and results."
        ),
    ] = False,
) -> None:
    """Create a run directory: the validated config snapshot and the run.json ledger.

    Re-running with the same config does nothing; a different config is refused (use --force).
    """
    from pilco_cli.lock import run_lock
    from pilco_cli.stages.init import default_run_path, init_run

    target = run if run is not None else default_run_path(config)
    with run_lock(target) if force else nullcontext():
        init_run(config, run=run, seed=seed, overrides=set_ or [], force=force)


@app.command()
def collect(
    run: RunArg,
    random: Annotated[
        bool, typer.Option("--random", help="Uniformly random controls, held for each dt.")
    ] = False,
    policy: Annotated[
        int | None,
        typer.Option("--policy", metavar="III", min=1, help="Use the policy of iteration III."),
    ] = None,
    trials: Annotated[
        int | None,
        typer.Option(
            "--trials",
            min=1,
            help="Number of trials (default with --random: as many as are missing to reach "
            "loop.initial_random_trials; with --policy: 1).",
        ),
    ] = None,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """Run trials on the system and record them as RUN/trials/trial-KKK.mcap."""
    from pilco_cli.lock import run_lock
    from pilco_cli.stages.collect import collect as collect_trials

    with run_lock(run):
        collect_trials(run, random=random, policy=policy, trials=trials, max_memory=max_memory)


@app.command("import")
def import_(
    run: RunArg,
    files: Annotated[
        list[Path],
        typer.Argument(
            metavar="FILE...",
            help="Trials recorded elsewhere: CSV (header t, the states, the controls) or pilco "
            "MCAP (.mcap).",
        ),
    ],
    dt_tol: Annotated[
        float,
        typer.Option(
            "--dt-tol",
            metavar="REL",
            min=0.0,
            help="Relative tolerance of every time step against system.dt.",
        ),
    ] = 1e-3,
    iteration: Annotated[
        int | None,
        typer.Option(
            "--iteration",
            metavar="III",
            min=1,
            help="The files are trials of the policy of iteration III, run on the machine.",
        ),
    ] = None,
    split: Annotated[
        bool,
        typer.Option(
            "--split",
            help="Cut a file longer than the run's trial length (system.horizon) into trials "
            "of that length; a remainder shorter than half of it is dropped.",
        ),
    ] = False,
    allow_long: Annotated[
        bool,
        typer.Option(
            "--allow-long",
            help="Import a file of more than twice the trial length whole (refused otherwise).",
        ),
    ] = False,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """Add trials recorded elsewhere (a real machine) to the run, as source = imported.

    Every file is checked first (names, time step = system.dt, finite values, control
    bounds); if any is rejected nothing is imported. CSV: one row per step, the last row's
    control cells empty.
    """
    from pilco_cli.lock import run_lock
    from pilco_cli.stages.importer import import_trials

    with run_lock(run):
        import_trials(
            run,
            files,
            dt_rtol=dt_tol,
            iteration=iteration,
            split=split,
            allow_long=allow_long,
            max_memory=max_memory,
        )


@app.command()
def fit(
    run: RunArg,
    iteration: Annotated[
        int | None,
        typer.Option(
            "--iteration",
            metavar="III",
            min=1,
            help="Learning iteration to fit (default: the current one, 1 + the last completed "
            "rollout).",
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Refit even if the model is up to date.")
    ] = False,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """Train the GP dynamics model on the run's trials: RUN/iter-III/model.npz (+ model.json).

    Skips when the model is up to date with the trials (use --force to refit).
    """
    from pilco_cli.lock import run_lock
    from pilco_cli.stages.fit import fit as fit_model

    with run_lock(run):
        fit_model(run, iteration=iteration, force=force, max_memory=max_memory)


@app.command()
def optimize(
    run: RunArg,
    iteration: Annotated[
        int | None,
        typer.Option(
            "--iteration",
            metavar="III",
            min=1,
            help="Learning iteration (default: the current one, 1 + the last completed "
            "rollout); its model must be fitted.",
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Optimise again even if the policy is up to date.")
    ] = False,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """Optimise the policy under the model: RUN/iter-III/policy.npz, prediction.npz, optimize.jsonl.

    Warm-starts from the previous iteration's policy (the first from the config's initial
    policy). Skips when the policy is up to date with its model and start (use --force).
    Ctrl-C leaves the stage incomplete (exit code 130); running it again starts it afresh.
    """
    from pilco_cli.lock import run_lock
    from pilco_cli.stages.optimize import optimize as optimize_policy

    with run_lock(run):
        optimize_policy(run, iteration=iteration, force=force, max_memory=max_memory)


@app.command()
def rollout(
    run: RunArg,
    iteration: Annotated[
        int | None,
        typer.Option(
            "--iteration",
            metavar="III",
            min=1,
            help="Learning iteration whose policy to run (default: the last optimised one).",
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Run the trial again (it replaces the old one).")
    ] = False,
    confirm: Annotated[
        bool,
        typer.Option(
            "--confirm",
            help="Show the model's predicted trajectory and ask before the trial starts "
            "(answering no runs and records nothing).",
        ),
    ] = False,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run",
            help="Only print the predicted trajectory and the controls the policy would apply "
            "along its mean; the system and the run directory are not touched.",
        ),
    ] = False,
) -> None:
    """Run the iteration's policy on the system for one trial and judge it.

    Writes RUN/trials/trial-KKK.mcap and RUN/iter-III/rollout.npz (actual cost per step
    beside the model's prediction) and records the cost and success in run.json.
    """
    from pilco_cli.lock import run_lock
    from pilco_cli.stages.rollout import rollout as run_rollout

    with nullcontext() if dry_run else run_lock(run):
        run_rollout(run, iteration=iteration, force=force, confirm=confirm, dry_run=dry_run)


@app.command()
def export(
    run: RunArg,
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            metavar="FILE",
            help="The file to write, e.g. policy.json (its directory must exist).",
        ),
    ],
    iteration: Annotated[
        int | None,
        typer.Option(
            "--iteration",
            metavar="III",
            min=1,
            help="Learning iteration whose policy to export (default: the last optimised one).",
        ),
    ] = None,
) -> None:
    """Write the iteration's policy as one self-contained JSON file for a robot's computer.

    The file holds the policy's parameters (RBF weights precomputed), input augmentation,
    squashing, control bounds, names and dt; core/export.py evaluates it with numpy alone
    (`load_policy_file(FILE)(x)`). The run directory is not changed.
    """
    from pilco_cli.stages.export import export as export_policy

    export_policy(run, out=out, iteration=iteration)


@app.command("run")
def run_(
    target: Annotated[
        Path,
        typer.Argument(
            metavar="CONFIG|RUN",
            help="A scenario config (a new run is initialised from it) or a run directory.",
        ),
    ],
    run: Annotated[
        Path | None,
        typer.Option(
            "--run", help="Run directory to create from CONFIG (default: runs/<config stem>)."
        ),
    ] = None,
    iterations: Annotated[
        int | None,
        typer.Option(
            "--iterations",
            "-n",
            min=0,
            help="Learning iterations at most (default: loop.iterations).",
        ),
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", min=0, help="Run seed of a new run (run.seed).")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="SECTION.KEY=VALUE",
            help="Override one config value of a new run (as for `pilco init`); repeatable.",
        ),
    ] = None,
    verbose: Annotated[
        bool, typer.Option("--verbose", "-v", help="Show every stage's own output.")
    ] = False,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """The learning loop: init if needed, random trials, then fit → optimize → rollout.

    Stops after --iterations iterations or once loop.success.consecutive trials in a row
    succeeded; one table line per iteration. Resumable: run it again after an interruption
    and it continues where it stopped, with the same results as an uninterrupted run.
    """
    from pilco_cli.stages.run import run as run_loop

    run_loop(
        target,
        run_dir=run,
        iterations=iterations,
        seed=seed,
        overrides=set_ or [],
        verbose=verbose,
        max_memory=max_memory,
    )


@app.command()
def status(run: RunArg) -> None:
    """Show the run's ledger: stages, trials and key figures."""
    from pilco_cli.stages.status import status as show_status

    show_status(run)


@app.command()
def view(
    run: RunArg,
    iteration: Annotated[
        int | None,
        typer.Option(
            "--iteration",
            metavar="III",
            min=1,
            help="Iteration whose tab opens (default: the latest with a rollout).",
        ),
    ] = None,
    web: Annotated[
        bool,
        typer.Option("--web", help="Serve the web viewer on 127.0.0.1 (until Ctrl-C)."),
    ] = False,
) -> None:
    """Open the run's rerun recording (RUN/recording.rrd) in the rerun viewer.

    Builds the recording first if it is missing or older than the run's files. Without a
    display (no $DISPLAY / $WAYLAND_DISPLAY) and without --web it prints how to open it.
    """
    from pilco_cli.stages.view import view as open_view

    open_view(run, iteration=iteration, web=web)


@app.command()
def report(run: RunArg) -> None:
    """Write the run's report: RUN/report/index.html, *.png and summary.json.

    The learning curve, predicted versus actual (mean ± 2σ) for the latest and the first
    successful trial, the iterations, the GP hyperparameters and the timings per stage.
    """
    from pilco_cli.stages.report import report as write_report

    write_report(run)


def main() -> None:
    """Entry point of the ``pilco`` console script."""
    app()


if __name__ == "__main__":
    main()
