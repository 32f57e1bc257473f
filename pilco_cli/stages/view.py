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
     127.0.0.1 only (``rerun --web-viewer --bind 127.0.0.1 --port P --web-viewer-port W``,
     ``--port`` / ``--web-port``, default 9876 and 9090), in the foreground until Ctrl-C or
     SIGTERM (:func:`serve_web`). A port already in use is an error (checked before the
     server starts, and a server that ends with an error is one too); the address to open
     (:func:`web_url`) is printed once both ports are listening. SIGINT, SIGTERM and SIGHUP
     stop the server before pilco ends (on Linux the server also gets SIGTERM if pilco itself
     is killed), so it never outlives pilco holding the ports;
   * with a display (``$DISPLAY`` or ``$WAYLAND_DISPLAY`` set, or macOS / Windows): starts
     the native viewer (``rerun --bind 127.0.0.1 RUN/recording.rrd RUN/recording.rbl``) in
     its own session and returns;
   * otherwise (e.g. over ssh): prints the commands that open the file on a machine with a
     display, or with ``--web``, and exits 0.

The viewer is the ``rerun`` executable of the installed rerun-sdk (``RERUN_CLI_PATH``
overrides it, as for rerun itself).

Analytics: rerun's viewer sends anonymous usage data unless told not to. What pilco starts runs
with ``CI=1`` and without ``FORCE_RERUN_ANALYTICS`` (rerun-sdk's viewer turns its analytics
off on CI unless that variable forces them on, and then writes no analytics files either);
``PILCO_RERUN_ANALYTICS=1`` opts in: the viewer then gets pilco's environment unchanged, and
rerun's own setting (``rerun analytics enable`` / ``disable``) decides (:func:`viewer_env`).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import typer

from pilco_cli.child import exec_argv, python_env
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

__all__ = [
    "ANALYTICS_OPT_IN",
    "BLUEPRINT_FILE",
    "GRPC_PORT",
    "HOST",
    "WEB_PORT",
    "ViewOutcome",
    "has_display",
    "rerun_executable",
    "serve_web",
    "view",
    "viewer_env",
    "web_url",
]

#: The blueprint file ``pilco view`` writes beside the recording.
BLUEPRINT_FILE = "recording.rbl"
#: The only address the viewer's servers listen on.
HOST = "127.0.0.1"
#: Default ports of ``pilco view --web``: the gRPC server (``--port``), the web viewer
#: (``--web-port``); rerun's own defaults.
GRPC_PORT = 9876
WEB_PORT = 9090
#: Set to 1 to let rerun's analytics decide for themselves in the viewer pilco starts.
ANALYTICS_OPT_IN = "PILCO_RERUN_ANALYTICS"
#: How long ``--web`` waits for both ports to listen before printing the address anyway, s.
READY_TIMEOUT_S = 30.0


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


def viewer_env(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a viewer pilco starts: rerun's analytics off unless opted in.

    ``environ`` (default ``os.environ``) with ``CI=1`` and without ``FORCE_RERUN_ANALYTICS``;
    unchanged when ``PILCO_RERUN_ANALYTICS=1`` (:data:`ANALYTICS_OPT_IN`). ``RUST_LOG``
    defaults to ``warn``, so that rerun's own start-up lines do not hide pilco's.
    """
    env = dict(os.environ if environ is None else environ)
    env.setdefault("RUST_LOG", "warn")
    if env.get(ANALYTICS_OPT_IN) == "1":
        return env
    env["CI"] = "1"
    env.pop("FORCE_RERUN_ANALYTICS", None)
    return env


def web_url(web_port: int, grpc_port: int) -> str:
    """The address to open: the web viewer, reading the recording from the gRPC server."""
    return f"http://{HOST}:{web_port}/?url=rerun%2Bhttp%3A%2F%2F{HOST}%3A{grpc_port}%2Fproxy"


def _cannot_start(program: str, why: object) -> UserError:
    return UserError(
        f"cannot start the rerun viewer {program} ({why}); reinstall it with "
        "`pip install --force-reinstall rerun-sdk`, or point RERUN_CLI_PATH at one"
    )


def _popen(argv: Sequence[str], env: dict[str, str] | None = None, **kwargs) -> subprocess.Popen:
    try:
        return subprocess.Popen(list(argv), env=viewer_env() if env is None else env, **kwargs)
    except OSError as e:
        raise _cannot_start(argv[0], e) from None


def _spawn(argv: Sequence[str]) -> None:
    """Start the native viewer in its own session, detached from this terminal."""
    _popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _port_in_use(port: int) -> bool:
    """Whether ``port`` on :data:`HOST` cannot be bound (a listening socket holds it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        if os.name != "nt":  # as rerun's listeners do: a port in TIME_WAIT is free
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, port))
        except OSError:
            return True
    return False


def _listening(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.2):
            return True
    except OSError:
        return False


class _Stop(Exception):
    """A stop signal (SIGTERM, SIGHUP) received while serving."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _end(proc: subprocess.Popen) -> None:
    """Stop the server: SIGTERM, then SIGKILL after 10 s; reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _busy(port: int, option: str) -> UserError:
    return UserError(
        f"port {port} on {HOST} is already in use, so the web viewer cannot listen on it "
        f"(another `pilco view --web` or rerun viewer may be running); stop that program, or "
        f"choose a free port with `{option} PORT`"
    )


def serve_web(argv: Sequence[str], grpc_port: int, web_port: int) -> int:
    """Run the web viewer's servers in the foreground until they end, Ctrl-C or a signal.

    Steps
    -----
    1. Refuse ports already in use (naming the option that changes each).
    2. Stop signals (SIGTERM, SIGHUP) raise in this process while the server runs; start it
       (:func:`viewer_env`; on Linux it dies with pilco).
    3. Wait until both ports listen (a server that ends first is an error), print the address.
    4. Wait for the server; an error exit is an error. Ctrl-C, SIGTERM, SIGHUP: stop it
       (SIGTERM, then SIGKILL after 10 s), restore the handlers.

    Returns
    -------
    int
        0 after Ctrl-C or a clean end; 128 + the signal number after SIGTERM / SIGHUP.

    Raises
    ------
    UserError
        A port in use, a server that cannot start or ends with an error.
    """
    # 1) the ports
    for port, option in ((grpc_port, "--port"), (web_port, "--web-port")):
        if _port_in_use(port):
            raise _busy(port, option)
    # 2) handlers, then the server
    stops = tuple(s for s in (signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None)

    def stop(signum: int, frame: object) -> None:
        raise _Stop(signum)

    try:
        old = {s: signal.signal(s, stop) for s in stops}
    except ValueError:  # not the main thread: no handlers
        old = {}
    proc: subprocess.Popen | None = None
    try:
        if shutil.which(argv[0]) is None:  # the trampoline would only fail after starting
            raise _cannot_start(argv[0], "not found or not executable")
        proc = _popen(exec_argv(list(argv), signal.SIGTERM), env=python_env(viewer_env()))
        # 3) ready: both ports listen
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not (_listening(grpc_port) and _listening(web_port)):
            if proc.poll() is not None:
                break
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
        if proc.poll() is None:
            typer.echo(
                f"the web viewer is ready: open {web_url(web_port, grpc_port)} in a browser "
                f"(listening on {HOST} only; from another machine forward both ports, e.g. "
                f"`ssh -L {web_port}:{HOST}:{web_port} -L {grpc_port}:{HOST}:{grpc_port} "
                "HOST`); Ctrl-C stops it"
            )
        # 4) until it ends
        rc = proc.wait()
        if rc == -signal.SIGINT:  # Ctrl-C reached the server first
            raise KeyboardInterrupt
        if rc != 0:
            taken = [p for p in (grpc_port, web_port) if _port_in_use(p)]
            why = f"; port {taken[0]} is in use" if taken else ""
            ended = (
                f"was ended by {signal.Signals(-rc).name}"
                if rc < 0
                else f"ended with exit code {rc}"
            )
            raise UserError(
                f"the rerun web viewer {ended} (its message is above){why}; "
                "free the ports or choose others with --port / --web-port, and check that "
                "`rerun --version` works (reinstall with `pip install --force-reinstall "
                "rerun-sdk`)"
            )
        return 0
    except KeyboardInterrupt:
        typer.echo("stopped the web viewer (Ctrl-C)", err=True)
        return 0
    except _Stop as e:
        typer.echo(f"stopped the web viewer ({signal.Signals(e.signum).name})", err=True)
        return 128 + e.signum
    finally:
        # no second signal may cut the clean-up short; then the handlers as they were
        if old:
            old[signal.SIGINT] = signal.signal(signal.SIGINT, signal.SIG_IGN)
            for s in stops:
                signal.signal(s, signal.SIG_IGN)
        try:
            if proc is not None:
                _end(proc)
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)


def _shown(path: Path) -> str:
    """A path as the user typed it (relative paths stay relative), quoted for the shell."""
    return arg(path)


def view(
    run_path: Path,
    *,
    iteration: int | None = None,
    web: bool = False,
    port: int = GRPC_PORT,
    web_port: int = WEB_PORT,
) -> ViewOutcome:
    """Open the run's recording in the rerun viewer (module docstring).

    Parameters
    ----------
    run_path : Path
        The run directory.
    iteration : int, optional
        The iteration whose tab is active (default: the latest with a rollout).
    web : bool
        Serve the web viewer on 127.0.0.1 instead of starting the native viewer.
    port, web_port : int
        With ``web``: the ports of the gRPC server and of the web viewer.

    Returns
    -------
    ViewOutcome

    Raises
    ------
    UserError
        Not a run directory, no trials, an unusable artifact, an iteration without a rollout
        trial, no rerun executable, or (``web``) a port in use or a server that failed.
    typer.Exit
        With 128 + the signal number when a SIGTERM or SIGHUP stopped the web viewer.

    Steps
    -----
    1. Read the run's content; build the recording if it is missing or stale.
    2. Write the blueprint file with the chosen iteration's tab active.
    3. Serve the web viewer (``--web``, :func:`serve_web`), start the native viewer (a
       display), or print how to open the recording (no display).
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
        argv = [rerun_executable(), "--web-viewer", "--bind", HOST]
        argv += ["--port", str(port), "--web-viewer-port", str(web_port)]
        argv += [str(recording), str(blueprint)]
        typer.echo(
            f"serving the web viewer on {HOST} ports {web_port} (web) and {port} (gRPC), {shown}"
        )
        code = serve_web(argv, port, web_port)
        if code:
            raise typer.Exit(code)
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
