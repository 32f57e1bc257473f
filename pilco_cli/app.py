"""The ``pilco`` command line: option parsing only; each command's work is in pilco_cli.stages.

Errors a user can cause raise :class:`~pilco_cli.errors.UserError`; the command group catches
it around every command and prints ``error: <message>`` on stderr with exit code 2, without a
traceback. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from pilco_cli import __version__
from pilco_cli.errors import EXIT_USER_ERROR, UserError

__all__ = ["app", "main"]


class _Group(TyperGroup):
    """The command group: turns a :class:`UserError` into one message and exit code 2."""

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except UserError as e:
            typer.echo(f"error: {e}", err=True)
            ctx.exit(EXIT_USER_ERROR)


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
    from pilco_cli.stages.init import init_run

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
            "loop.initial_random_trials).",
        ),
    ] = None,
) -> None:
    """Run trials on the system and record them as RUN/trials/trial-KKK.mcap."""
    from pilco_cli.stages.collect import collect as collect_trials

    collect_trials(run, random=random, policy=policy, trials=trials)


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
) -> None:
    """Train the GP dynamics model on the run's trials: RUN/iter-III/model.npz (+ model.json).

    Skips when the model is up to date with the trials (use --force to refit).
    """
    from pilco_cli.stages.fit import fit as fit_model

    fit_model(run, iteration=iteration, force=force)


@app.command()
def status(run: RunArg) -> None:
    """Show the run's ledger: stages, trials and key figures."""
    from pilco_cli.stages.status import status as show_status

    show_status(run)


def main() -> None:
    """Entry point of the ``pilco`` console script."""
    app()
