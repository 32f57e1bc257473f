"""The ``pilco`` command line: option parsing only; each command's work is in pilco_cli.stages.

Errors a user can cause raise :class:`~pilco_cli.errors.UserError`; the command group catches
it around every command and prints ``error: <message>`` on stderr with exit code 2, without a
traceback. So does an :class:`OSError` of the environment (a full disk, a file-size limit, a
read-only or immutable file or directory: :data:`pilco_cli.errors.ENVIRONMENT_ERRNOS`), as
:func:`pilco_cli.errors.os_error_message` (the path, the errno's meaning, the fix); the stage
it stopped is left pending (or ``running`` if even that could not be saved, which the next
command treats as interrupted) and no partial file is kept. A :class:`MemoryError` (more
memory than the stage's estimate allowed for, :mod:`pilco_cli.resources`) is one such message
too. Ctrl-C ends a command with exit code 130 and one message (the interrupted stage is left
incomplete, to be redone). Any other exception is a bug and keeps its traceback.

Every command that changes a run directory holds its lock (:mod:`pilco_cli.lock`) while it
works: ``init --force``, ``collect``, ``import``, ``fit``, ``optimize``, ``rollout``, ``run``
and ``repair``
(``rollout --dry-run`` and ``export`` change nothing there and take no lock; nor do ``view``
and ``report``, which only write their own files, recording.rrd / recording.rbl and report/,
atomically).
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any, get_args

import typer
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

from pilco_cli import __version__
from pilco_cli.errors import EXIT_USER_ERROR, UserError, environment_error, os_error_message
from pilco_cli.resources import AUTO_MIN_SUPPORT

#: Exit status after Ctrl-C (128 + SIGINT).
EXIT_INTERRUPTED = 130

__all__ = ["app", "main"]


def _reflow(text: str | None) -> str | None:
    """Join the lines of each paragraph of a docstring, so the help wraps them at its width.

    Typer keeps the line breaks of every paragraph but the first, which cuts sentences in
    the help; paragraphs are separated by blank lines, and one that starts with ``\\b``
    (click's "keep as is" mark) is left alone.
    """
    if text is None:
        return None
    paragraphs = text.split("\n\n")
    return "\n\n".join(p if p.startswith("\b") else " ".join(p.split()) for p in paragraphs)


class _Argument(TyperArgument):
    """A positional argument shown as ``NAME`` (``NAME...`` if repeatable) in the usage line,
    ``[NAME]`` if optional, with its element type (``<path>``, not ``<list[Path]>``)."""

    @property
    def display_name_raw(self) -> str:
        return self.metavar if self.metavar is not None else self.name.upper()

    def _usage_display_name(self) -> str:
        name = self.display_name_raw
        if self.nargs != 1 and not name.endswith("..."):
            name += "..."
        return name if self.required else f"[{name}]"

    def display_type_rich(self, ctx: Any) -> str | None:
        desc = self.type_descriptor
        if desc.is_list:
            return f"<{self._bare_type(get_args(desc.annotation)[0]).lower()}>"
        return super().display_type_rich(ctx)


class _Option(TyperOption):
    """An option shown without a type when it is a flag (no ``<bool>``), and ``<int>`` rather
    than ``<int range>`` beside its range."""

    def display_type_rich(self, ctx: Any) -> str | None:
        if self.is_flag:
            return None
        if self.metavar is None and self.type_descriptor.is_ranged:
            return f"<{self.type_descriptor.ranged_type_name}>"
        return super().display_type_rich(ctx)


def _plain(param: Any) -> Any:
    """The same parameter with the help display of :class:`_Argument` / :class:`_Option`.

    Only the class changes (the subclasses add no state, they override display methods), so
    parsing is typer's own.
    """
    if type(param) is TyperArgument:
        param.__class__ = _Argument
    elif type(param) is TyperOption:
        param.__class__ = _Option
    return param


class _Command(TyperCommand):
    """Every command: its docstring reflowed (:func:`_reflow`), its parameters displayed as
    :func:`_plain` makes them."""

    def __init__(self, *args: Any, help: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, help=_reflow(help), **kwargs)
        self.params = [_plain(p) for p in self.params]

    def get_help_option(self, ctx: Any) -> Any:
        option = super().get_help_option(ctx)
        return None if option is None else _plain(option)


class _Typer(typer.Typer):
    """The app: its commands are :class:`_Command` unless a command names its own class."""

    def command(self, *args: Any, cls: Any = None, **kwargs: Any) -> Any:
        return super().command(*args, cls=cls or _Command, **kwargs)


class _Group(TyperGroup):
    """The command group: a :class:`UserError` or environment OSError → one message, exit 2.

    Its help is shown as :class:`_Command` shows a command's.
    """

    def __init__(self, *args: Any, help: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, help=_reflow(help), **kwargs)
        self.params = [_plain(p) for p in self.params]

    def get_help_option(self, ctx: Any) -> Any:
        option = super().get_help_option(ctx)
        return None if option is None else _plain(option)

    def resolve_command(self, ctx: Any, args: list[str]) -> Any:
        """``pilco sweep report DIR ...`` is ``pilco sweep-report DIR ...``: ``sweep`` takes one
        CONFIG|DIR, so a second argument after ``report`` can only mean the report (a sweep
        directory named ``report`` is still resumed by ``pilco sweep report``)."""
        if args[:2] == ["sweep", "report"] and (
            (len(args) > 2 and not args[2].startswith("-")) or not Path("report").exists()
        ):
            args = ["sweep-report", *args[2:]]
        return super().resolve_command(ctx, args)

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except UserError as e:
            typer.echo(f"error: {e}", err=True)
            ctx.exit(EXIT_USER_ERROR)
        except OSError as e:
            if environment_error(e) is None:
                raise  # a bug: keep the traceback
            typer.echo(f"error: {os_error_message(e)}", err=True)
            ctx.exit(EXIT_USER_ERROR)
        except MemoryError:
            typer.echo(
                "error: out of memory: the machine could not give the memory the stage asked "
                "for (more than the estimate the memory check allowed); the stage that was "
                "running is left incomplete and nothing half-written was kept; lower the sizes "
                "(policy.n_basis, fewer or shorter trials, model.kind = 'sparse') or free memory, "
                "and run the command again",
                err=True,
            )
            ctx.exit(EXIT_USER_ERROR)
        except KeyboardInterrupt:
            typer.echo(
                "interrupted (Ctrl-C): the stage that was running is left incomplete and "
                "nothing half-written was kept; run the command again to redo it from its start",
                err=True,
            )
            ctx.exit(EXIT_INTERRUPTED)


app = _Typer(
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


def _threads(value: str | None) -> str | None:
    """Check a ``--threads`` value when the command line is read (:func:`parse_threads`)."""
    from pilco_cli.resources import parse_threads

    parse_threads(value)
    return value


ThreadsOpt = Annotated[
    str | None,
    typer.Option(
        "--threads",
        callback=_threads,
        metavar="N",
        envvar="PILCO_THREADS",
        help="Threads for one evaluation of J and dJ/dθ (the GP's output pairs): a number, "
        "all (every core of this machine) or auto (the default: for a model of "
        f"{AUTO_MIN_SUPPORT} or more support points, where they pay, the cores that the "
        "processes of --jobs leave, else 1). The results are the same for any N.",
    ),
]


def _jobs(value: str | None) -> str | None:
    """Check a ``--jobs`` value when the command line is read (:func:`parse_jobs`)."""
    from pilco_cli.resources import parse_jobs

    parse_jobs(value)
    return value


JobsOpt = Annotated[
    str | None,
    typer.Option(
        "--jobs",
        callback=_jobs,
        metavar="N",
        envvar="PILCO_JOBS",
        help="Processes for the optimize stage's optimisations (the start policy's and each "
        "restart's, which are independent): a number, all (every core) or auto (the default: "
        "one per optimisation, at most the cores that --threads leaves). The results are the "
        "same for any N.",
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
    threads: ThreadsOpt = None,
    jobs: JobsOpt = None,
) -> None:
    """Optimise the policy under the model: RUN/iter-III/policy.npz, prediction.npz, optimize.jsonl.

    Warm-starts from the previous iteration's policy (the first from the config's initial
    policy). Skips when the policy is up to date with its model and start (use --force).
    Ctrl-C leaves the stage incomplete (exit code 130); running it again starts it afresh.
    """
    from pilco_cli.lock import run_lock
    from pilco_cli.resources import parse_jobs, parse_threads
    from pilco_cli.stages.optimize import optimize as optimize_policy

    with run_lock(run):
        optimize_policy(
            run,
            iteration=iteration,
            force=force,
            max_memory=max_memory,
            threads=parse_threads(threads),
            jobs=parse_jobs(jobs),
        )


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
    accept_risk: Annotated[
        bool,
        typer.Option(
            "--accept-risk",
            help="With [safety] on: run a policy whose predicted probability Q of staying in "
            "the safe box is at most safety.epsilon (refused without it).",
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
        run_rollout(
            run,
            iteration=iteration,
            force=force,
            confirm=confirm,
            dry_run=dry_run,
            accept_risk=accept_risk,
        )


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
    guard: Annotated[
        bool | None,
        typer.Option(
            "--guard/--no-guard",
            help="Include the online guard (the iteration's GP model, the safe box, threshold, "
            "look-ahead and backup) for the robot's computer; default: where the config "
            "enables safety.guard.",
            show_default=False,
        ),
    ] = None,
    accept_risk: Annotated[
        bool,
        typer.Option(
            "--accept-risk",
            help="With safety on: export a policy predicted unsafe (Q <= safety.epsilon) or "
            "not applied by the optimize stage, which is refused otherwise.",
        ),
    ] = False,
) -> None:
    """Write the iteration's policy as one self-contained JSON file for a robot's computer.

    The file holds the policy's parameters (RBF weights precomputed), input augmentation,
    squashing, control bounds, names and dt, and with --guard the online guard;
    core/export.py evaluates it with numpy alone (`load_policy_file(FILE)(x)`, or
    `.guarded()` for a trial under the guard). The run directory is not changed.
    """
    from pilco_cli.stages.export import export as export_policy

    export_policy(run, out=out, iteration=iteration, guard=guard, accept_risk=accept_risk)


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
            help="Learning iterations at most (default: loop.iterations); beyond the last "
            "iteration of a solved run, it continues the run to that iteration.",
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
    threads: ThreadsOpt = None,
    jobs: JobsOpt = None,
) -> None:
    """The learning loop: init if needed, random trials, then fit → optimize → rollout.

    Stops after --iterations iterations or once loop.success.consecutive trials in a row
    succeeded; one table line per iteration. Resumable: run it again after an interruption
    and it continues where it stopped, with the same results as an uninterrupted run.
    """
    from pilco_cli.resources import parse_jobs, parse_threads
    from pilco_cli.stages.run import run as run_loop

    run_loop(
        target,
        run_dir=run,
        iterations=iterations,
        seed=seed,
        overrides=set_ or [],
        verbose=verbose,
        max_memory=max_memory,
        threads=parse_threads(threads),
        jobs=parse_jobs(jobs),
    )


@app.command()
def status(run: RunArg) -> None:
    """Show the run's ledger: stages, trials and key figures; its progress and health.

    Checks every artifact the ledger lists; with damage it names each with its fix and exits
    with code 2.
    """
    from pilco_cli.hints import arg
    from pilco_cli.stages.status import status as show_status

    problems = show_status(run)
    if problems:
        raise UserError(
            f"{run}: {len(problems)} damaged artifact(s) (listed above with their fixes); "
            f"`pilco repair {arg(run)}` re-creates what pilco can"
        )


@app.command()
def repair(
    run: RunArg,
    ledger: Annotated[
        bool,
        typer.Option(
            "--ledger",
            help="First restore a damaged or missing run.json from run.json.last-good (the "
            "damaged file is kept as run.json.damaged).",
        ),
    ] = False,
) -> None:
    """Re-create the run's damaged or lost artifacts, bit-identically, from the seed.

    Random and policy trials of a simulated system are run again from their generators (the
    same bytes); a damaged model, policy, prediction or rollout redoes its stage. Imported
    trials and trials of a real machine cannot be re-created: restore them from a copy.
    """
    from pilco_cli.lock import run_lock
    from pilco_cli.stages.repair import repair as repair_run

    with run_lock(run):
        repair_run(run, ledger=ledger)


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
        typer.Option(
            "--web", help="Serve the web viewer on 127.0.0.1 and print its address (until Ctrl-C)."
        ),
    ] = False,
    port: Annotated[
        int,
        typer.Option(
            "--port",
            metavar="PORT",
            min=1,
            max=65535,
            help="With --web: the port of the recording's gRPC server.",
        ),
    ] = 9876,
    web_port: Annotated[
        int,
        typer.Option(
            "--web-port",
            metavar="PORT",
            min=1,
            max=65535,
            help="With --web: the port of the web viewer's page.",
        ),
    ] = 9090,
) -> None:
    """Open the run's rerun recording (RUN/recording.rrd) in the rerun viewer.

    Builds the recording first if it is missing or older than the run's files. Without a
    display (no $DISPLAY / $WAYLAND_DISPLAY) and without --web it prints how to open it.
    A port in use is an error; the viewer's analytics are off (PILCO_RERUN_ANALYTICS=1 opts in).
    """
    from pilco_cli.stages.view import view as open_view

    open_view(run, iteration=iteration, web=web, port=port, web_port=web_port)


@app.command()
def report(run: RunArg) -> None:
    """Write the run's report: RUN/report/index.html, *.png and summary.json.

    The learning curve, predicted versus actual (mean ± 2σ) for the latest and the first
    successful trial, the iterations, the GP hyperparameters and the timings per stage.
    """
    from pilco_cli.stages.report import report as write_report

    write_report(run)


@app.command()
def sweep(
    target: Annotated[
        Path,
        typer.Argument(
            metavar="CONFIG|DIR",
            help="A scenario config (a new sweep, with --seeds and --out) or a sweep directory "
            "(resumed; with --seeds, the seeds it lacks are added).",
        ),
    ],
    seeds: Annotated[
        str | None,
        typer.Option(
            "--seeds",
            metavar="SEEDS",
            help="Seeds of a new sweep: 0-19, 3, 0,2,5 or 0-4,10-12; of an existing one: all "
            "of its seeds and the new ones.",
        ),
    ] = None,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            metavar="SECTION.KEY=V1,V2",
            help="One axis of the grid: a config key and its values (TOML values, else "
            "strings; commas inside [...] stay), or keys that change together, each value a "
            "list: a.k1+b.k2=[x1, y1],[x2, y2]; every combination is one grid point; "
            "repeatable.",
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="SECTION.KEY=VALUE",
            help="Override one config value of every run (as for `pilco init`); repeatable.",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", metavar="DIR", help="The sweep directory of a new sweep."),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers",
            min=1,
            help="Worker processes of the local Dask cluster, one thread each (default: the "
            "number of cores).",
        ),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            metavar="ADDRESS",
            help="A running Dask scheduler, e.g. tcp://host:8786, instead of a local cluster "
            "(DIR must be at the same path on its workers).",
        ),
    ] = None,
    retries: Annotated[
        int,
        typer.Option(
            "--retries", min=0, help="Times a run whose process crashed (a signal) is retried."
        ),
    ] = 2,
) -> None:
    """Run `pilco run` for every grid point × seed on Dask: DIR/<point>/seed-SSS, DIR/sweep.json.

    Each run is an ordinary run directory (`pilco status/report/view` work on it). Resumable:
    `pilco sweep DIR` skips the done runs and resumes the others from their own files. One
    progress line per change on stderr; a table per grid point at the end. `pilco
    sweep-report DIR` writes the report.
    """
    from pilco_cli.stages.sweep import sweep as run_sweep

    if workers is not None and scheduler is not None:
        raise UserError("--workers and --scheduler exclude each other: give one of them")
    run_sweep(
        target,
        seeds=seeds,
        grid=grid or [],
        sets=set_ or [],
        out=out,
        workers=workers,
        scheduler=scheduler,
        retries=retries,
    )


@app.command("sweep-report")
def sweep_report(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="The sweep directory.")],
    long_s: Annotated[
        float,
        typer.Option(
            "--long-s",
            metavar="S",
            min=0.0,
            help="Also run each successful run's final policy for a trial of S seconds on the "
            "system (0: off; the report then only reads files).",
        ),
    ] = 0.0,
    long_draws: Annotated[
        int,
        typer.Option(
            "--long-draws", min=0, help="With --long-s: more such trials from fresh initial states."
        ),
    ] = 0,
    baseline: Annotated[
        list[Path] | None,
        typer.Option(
            "--baseline",
            metavar="FILE",
            help="A model-free baseline's results (benchmarks/model_free.py --json) of the "
            "same system, shown beside the grid points; repeatable.",
        ),
    ] = None,
) -> None:
    """Write the sweep's report: DIR/report.html, DIR/summary.json, DIR/solved_curve.png.

    Per grid point the success rate, the interaction time to the first success (median,
    quartiles, worst), the runs solved by the stopping rule and the wall time; the fraction
    of runs solved against interaction time, one line per grid point; a table per seed.
    With --baseline, a model-free baseline's figures and its ratio to each grid point.
    """
    from pilco_cli.stages.sweep_report import sweep_report as write

    write(directory, long_s=long_s, draws=long_draws, baselines=baseline or [])


def main() -> None:
    """Entry point of the ``pilco`` console script."""
    app()


if __name__ == "__main__":
    main()
