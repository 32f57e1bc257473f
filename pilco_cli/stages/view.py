"""``pilco view``: open the run's rerun recording in the rerun viewer.

``pilco view RUN [--iteration I] [--web]``

1. Builds ``RUN/recording.rrd`` (:func:`pilco_cli.recording.build_recording`) when it is
   missing or older than any file it is built from (run.json, config.toml, the trials, the
   iterations' model, prediction and rollout files).
2. Writes ``RUN/recording.rbl``: the recording's default layout with the tab of iteration I
   active (default: the latest iteration with a rollout). The viewer opens a blueprint file
   given beside the recording as the active layout.
3. Opens it:

   * ``--web``: serves the web viewer and the gRPC server it reads from, both bound to
     127.0.0.1 only (``rerun --web-viewer --bind 127.0.0.1``), until Ctrl-C;
   * with a display (``$DISPLAY`` or ``$WAYLAND_DISPLAY`` set, or macOS / Windows): starts
     the native viewer (``rerun --bind 127.0.0.1 RUN/recording.rrd RUN/recording.rbl``) in
     its own session and returns;
   * otherwise (e.g. over ssh): prints the commands that open the file on a machine with a
     display, or with ``--web``, and exits 0.

The viewer is the ``rerun`` executable of the installed rerun-sdk (``RERUN_CLI_PATH``
overrides it, as for rerun itself).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import typer

from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.recording import (
    CONFIG_NOTE,
    RECORDING_FILE,
    build_recording,
    check_iteration,
    load_run_content,
    recording_is_stale,
    save_blueprint,
)

__all__ = ["BLUEPRINT_FILE", "ViewOutcome", "has_display", "rerun_executable", "view"]

#: The blueprint file ``pilco view`` writes beside the recording.
BLUEPRINT_FILE = "recording.rbl"


@dataclass(frozen=True)
class ViewOutcome:
    """What ``pilco view`` did.

    Attributes
    ----------
    recording : Path
        The recording.
    blueprint : Path
        The blueprint file written for the chosen iteration.
    built : bool
        Whether the recording was (re)built.
    opened : str
        ``"native"``, ``"web"`` or ``"printed"`` (no display: the commands were printed).
    argv : list of str
        The viewer command (run, or printed).
    """

    recording: Path
    blueprint: Path
    built: bool
    opened: str
    argv: list[str]


def has_display() -> bool:
    """Whether a native viewer window can open: macOS, Windows, or an X11 / Wayland display."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> str:
    """The ``rerun`` viewer executable: ``$RERUN_CLI_PATH``, rerun-sdk's own, or on PATH.

    Raises
    ------
    UserError
        If there is none.
    """
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli

        bundled = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if bundled.is_file():
            return str(bundled)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise UserError(
            "the rerun viewer is not installed (no `rerun` executable); install it with "
            "`pip install rerun-sdk`"
        )
    return found


def _popen(argv: Sequence[str], **kwargs) -> subprocess.Popen:
    try:
        return subprocess.Popen(list(argv), **kwargs)
    except OSError as e:
        raise UserError(
            f"cannot start the rerun viewer {argv[0]} ({e}); reinstall it with "
            "`pip install --force-reinstall rerun-sdk`, or point RERUN_CLI_PATH at one"
        ) from None


def _spawn(argv: Sequence[str]) -> None:
    """Start the native viewer in its own session, detached from this terminal."""
    _popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _serve(argv: Sequence[str]) -> int:
    """Run the web viewer's server in the foreground until it ends or Ctrl-C."""
    proc = _popen(argv)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        return 0


def _shown(path: Path) -> str:
    """A path as the user typed it (relative paths stay relative), quoted for the shell."""
    return arg(path)


def view(run_path: Path, *, iteration: int | None = None, web: bool = False) -> ViewOutcome:
    """Open the run's recording in the rerun viewer (module docstring).

    Parameters
    ----------
    run_path : Path
        The run directory.
    iteration : int, optional
        The iteration whose tab is active (default: the latest with a rollout).
    web : bool
        Serve the web viewer on 127.0.0.1 instead of starting the native viewer.

    Returns
    -------
    ViewOutcome

    Raises
    ------
    UserError
        Not a run directory, no trials, an unusable artifact, an iteration without a rollout
        trial, or no rerun executable.

    Steps
    -----
    1. Read the run's content; build the recording if it is missing or stale.
    2. Write the blueprint file with the chosen iteration's tab active.
    3. Serve the web viewer (``--web``), start the native viewer (a display), or print how
       to open the recording (no display).
    """
    # 1) content and recording
    content = load_run_content(run_path)
    check_iteration(content, iteration)
    if not content.config_matches:
        typer.echo(CONFIG_NOTE.format(run=run_path), err=True)
    recording = Path(run_path) / RECORDING_FILE
    built = recording_is_stale(run_path, recording)
    if built:
        t0 = time.perf_counter()
        build_recording(run_path, recording, content=content)
        typer.echo(
            f"built {recording} ({len(content.trials)} trials, "
            f"{len(content.rollout_iterations())} iterations) in {time.perf_counter() - t0:.1f} s"
        )
    else:
        typer.echo(f"{recording} is up to date")
    # 2) the blueprint file
    blueprint = Path(run_path) / BLUEPRINT_FILE
    save_blueprint(content, blueprint, iteration)
    shown = f"iteration {iteration}" if iteration is not None else "the latest iteration"
    # 3) open
    if web:
        argv = [rerun_executable(), "--web-viewer", "--bind", "127.0.0.1"]
        argv += [str(recording), str(blueprint)]
        typer.echo(f"serving the web viewer on 127.0.0.1 ({shown}); Ctrl-C stops it")
        _serve(argv)
        return ViewOutcome(recording, blueprint, built, "web", argv)
    if has_display():
        argv = [rerun_executable(), "--bind", "127.0.0.1", str(recording), str(blueprint)]
        _spawn(argv)
        typer.echo(f"opened {recording} in the rerun viewer ({shown})")
        return ViewOutcome(recording, blueprint, built, "native", argv)
    command = f"rerun {_shown(recording)}"
    with_blueprint = f"{command} {_shown(blueprint)}"
    typer.echo(
        f"no display here ($DISPLAY and $WAYLAND_DISPLAY are not set), so no viewer was "
        f"started. To look at the recording:\n"
        f"  on a machine with a display (copy the file there, rerun-sdk installed):\n"
        f"    {command}\n"
        f"  or with {shown}'s tab open:\n"
        f"    {with_blueprint}\n"
        f"  or in a browser through the web viewer (served on 127.0.0.1 only; forward the "
        f"ports 9090 and 9876 over ssh):\n"
        f"    pilco view {_shown(Path(run_path))}"
        f"{f' --iteration {iteration}' if iteration is not None else ''} --web"
    )
    return ViewOutcome(recording, blueprint, built, "printed", ["rerun", str(recording)])
