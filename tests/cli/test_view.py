"""``pilco view``: the recording built when stale, then a viewer or instructions.

No native viewer is started in the tests (the no-display path is real, the start is mocked).
The web viewer is: ``pilco view RUN --web`` runs in a subprocess on free ports, with rerun's
analytics switched off by pilco alone (the test's environment has no ``CI``) and the XDG
directories in tmp, and is stopped with SIGTERM or SIGKILL; the rerun server must go with it.
"""

from __future__ import annotations

import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

import pilco_cli.stages.view as view_stage
from pilco_cli.recording import APP_ID, RECORDING_FILE
from pilco_cli.stages.view import (
    ANALYTICS_OPT_IN,
    BLUEPRINT_FILE,
    has_display,
    rerun_executable,
    viewer_env,
    web_url,
)
from tests.cli.conftest import user_error


@pytest.fixture
def run(tiny_run, tmp_path) -> Path:
    path = tmp_path / "cartpole"
    shutil.copytree(tiny_run, path)
    return path


@pytest.fixture
def no_display(monkeypatch):
    """No display, and any attempt to start a viewer fails the test."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")

    def refuse(argv):
        raise AssertionError(f"a viewer was started: {argv}")

    monkeypatch.setattr(view_stage, "_spawn", refuse)
    monkeypatch.setattr(view_stage, "serve_web", refuse)


@pytest.fixture
def started(monkeypatch):
    """A display; records the viewer commands instead of running them."""
    calls = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(view_stage, "_spawn", lambda argv: calls.append(("spawn", list(argv))))

    def serve(argv, port, web_port):
        calls.append(("serve", list(argv)))
        return 0

    monkeypatch.setattr(view_stage, "serve_web", serve)
    return calls


def _active_tab_name(rbl: Path) -> str:
    """The display name of the active tab in a blueprint file."""
    reader = RrdReader(rbl)
    (store,) = reader.blueprints()
    assert store.application_id == APP_ID
    components: dict[str, dict] = {}
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        entry = components.setdefault(chunk.entity_path, {})
        for f in batch.schema:
            if f.metadata and f.metadata.get(b"rerun:kind") == b"data":
                entry[f.name] = batch.column(f.name).to_pylist()[-1]
    (tabs,) = [e for e in components.values() if "ContainerBlueprint:active_tab" in e]
    active = components["/" + tabs["ContainerBlueprint:active_tab"][0]]
    return active["ContainerBlueprint:display_name"][0]


def test_no_display_prints_how_to_open_the_recording(cli, run, no_display):
    result = cli("view", run)
    assert result.exit_code == 0, (result.output, result.exception)
    rrd = run / RECORDING_FILE
    assert rrd.is_file() and (run / BLUEPRINT_FILE).is_file()
    assert f"built {rrd}" in result.output
    assert f"rerun {rrd}\n" in result.output  # the exact command
    assert f"rerun {rrd} {run / BLUEPRINT_FILE}" in result.output
    assert f"pilco view {run} --web" in result.output
    assert _active_tab_name(run / BLUEPRINT_FILE) == "iteration 2 (trial 2)"
    # a second call finds the recording up to date
    before = rrd.stat().st_mtime_ns
    result = cli("view", run, "--iteration", "1")
    assert result.exit_code == 0
    assert f"{rrd} is up to date" in result.output
    assert f"pilco view {run} --iteration 1 --web" in result.output
    assert rrd.stat().st_mtime_ns == before
    assert _active_tab_name(run / BLUEPRINT_FILE) == "iteration 1 (trial 1)"


def test_a_newer_artifact_rebuilds_the_recording(cli, run, no_display):
    assert cli("view", run).exit_code == 0
    rrd = run / RECORDING_FILE
    os.utime(rrd, ns=(0, 0))  # the recording is now older than every artifact
    result = cli("view", run)
    assert result.exit_code == 0
    assert f"built {rrd}" in result.output
    assert rrd.stat().st_mtime_ns > 0


def test_with_a_display_the_native_viewer_is_started_on_localhost(cli, run, started):
    result = cli("view", run, "--iteration", "1")
    assert result.exit_code == 0, (result.output, result.exception)
    rrd, rbl = run / RECORDING_FILE, run / BLUEPRINT_FILE
    assert started == [("spawn", [rerun_executable(), "--bind", "127.0.0.1", str(rrd), str(rbl)])]
    assert "opened" in result.output and "iteration 1" in result.output
    assert _active_tab_name(rbl) == "iteration 1 (trial 1)"


def test_web_serves_on_localhost_only(cli, run, started):
    result = cli("view", run, "--web")
    assert result.exit_code == 0, (result.output, result.exception)
    ((kind, argv),) = started
    assert kind == "serve"
    assert argv[:4] == [rerun_executable(), "--web-viewer", "--bind", "127.0.0.1"]
    assert argv[4:8] == ["--port", "9876", "--web-viewer-port", "9090"]
    assert argv[8:] == [str(run / RECORDING_FILE), str(run / BLUEPRINT_FILE)]
    assert "127.0.0.1" in result.output
    result = cli("view", run, "--web", "--port", 5001, "--web-port", 5002)
    assert result.exit_code == 0, (result.output, result.exception)
    assert started[1][1][4:8] == ["--port", "5001", "--web-viewer-port", "5002"]


def test_errors(cli, run, tmp_path, no_display):
    user_error(cli("view", run, "--iteration", "5"), "iteration 5 has no rollout trial", "1, 2")
    assert not (run / RECORDING_FILE).exists()  # checked before building anything
    user_error(cli("view", tmp_path / "nowhere"), "is not a run directory")


def test_has_display_and_the_executable(monkeypatch, tmp_path):
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert not has_display()
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    assert has_display()
    monkeypatch.setattr(sys, "platform", "darwin")
    monkeypatch.delenv("WAYLAND_DISPLAY")
    assert has_display()
    assert Path(rerun_executable()).is_file()
    monkeypatch.setenv("RERUN_CLI_PATH", str(tmp_path / "my-rerun"))
    assert rerun_executable() == str(tmp_path / "my-rerun")


# ----------------------------------------------------------------------------- the web viewer


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (a zombie no one reaped yet counts as ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


def web_viewer(run, tmp_path):
    """Start ``pilco view RUN --web`` on two free ports in a subprocess; wait until it prints
    the address. Returns the process, the rerun child's pid, the ports and the XDG dirs."""
    grpc, web = free_port(), free_port()
    xdg = tmp_path / "xdg"
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "FORCE_RERUN_ANALYTICS")}
    env.update(
        XDG_CONFIG_HOME=str(xdg / "config"),
        XDG_DATA_HOME=str(xdg / "data"),
        OPENBLAS_NUM_THREADS="1",
    )
    args = ["view", str(run), "--web", "--port", str(grpc), "--web-port", str(web)]
    # Ctrl-C as in a terminal's foreground process, even where the test runner was started with
    # SIGINT ignored (a shell's `cmd &` without job control does that, and children inherit it)
    driver = (
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "from pilco_cli.app import main; sys.argv = ['pilco', *sys.argv[1:]]; main()"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", driver, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready = f"the web viewer is ready: open {web_url(web, grpc)} in a browser"
    assert web_url(web, grpc) == (
        f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    )
    out, deadline = "", time.monotonic() + 90
    with selectors.DefaultSelector() as sel:
        sel.register(p.stdout, selectors.EVENT_READ)
        while ready not in out:
            assert p.poll() is None, (out, p.stderr.read())
            assert time.monotonic() < deadline, out
            if sel.select(timeout=0.5):
                out += p.stdout.readline()
    (child,) = map(int, Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split())
    return p, child, grpc, web, xdg


@pytest.mark.parametrize(
    ("sig", "code", "name"),
    [(signal.SIGTERM, 128 + signal.SIGTERM, "SIGTERM"), (signal.SIGINT, 0, "Ctrl-C")],
)
def test_web_prints_the_address_and_a_signal_stops_the_server(run, tmp_path, sig, code, name):
    """The signal goes to pilco alone (not its process group): pilco stops the server."""
    p, child, grpc, web, xdg = web_viewer(run, tmp_path)
    try:
        cmd = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        assert b"--web-viewer" in cmd and cmd[cmd.index(b"--bind") + 1] == b"127.0.0.1"
        # the address works: the web viewer's page is served
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as page:
            assert page.status == 200
        # rerun's analytics are off in the server pilco started
        environ = Path(f"/proc/{child}/environ").read_bytes().split(b"\0")
        assert b"CI=1" in environ
        assert not any(e.startswith(b"FORCE_RERUN_ANALYTICS=") for e in environ)
        assert not port_free(grpc) and not port_free(web)
    finally:
        p.send_signal(sig)
        _, err = p.communicate(timeout=30)
    assert p.returncode == code, err
    assert f"stopped the web viewer ({name})" in err and "Traceback" not in err
    assert gone(child)
    assert port_free(grpc) and port_free(web)
    assert not list(xdg.rglob("*analytics*"))  # rerun wrote no analytics config or data


def wait_until(done, seconds: float, message: str) -> None:
    """Poll ``done()`` until it is true; fail with ``message`` after ``seconds``."""
    deadline = time.monotonic() + seconds
    while not done():
        assert time.monotonic() < deadline, message
        time.sleep(0.05)


def test_the_server_does_not_outlive_a_killed_pilco(run, tmp_path):
    p, child, grpc, web, _ = web_viewer(run, tmp_path)
    p.kill()  # SIGKILL: pilco cannot forward it; the kernel tells the server (PDEATHSIG)
    p.communicate(timeout=30)
    wait_until(
        lambda: gone(child) and port_free(grpc) and port_free(web),
        20,
        "the rerun server outlived pilco",
    )


@pytest.fixture
def no_server(monkeypatch):
    """Fail the test if `pilco view` starts a process (the error must come before)."""

    def refuse(argv, **kwargs):
        raise AssertionError(f"a server was started: {argv}")

    monkeypatch.setattr(view_stage, "_popen", refuse)


def test_a_busy_port_is_an_error_before_anything_starts(cli, run, no_server):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy, free = held.getsockname()[1], free_port()
        user_error(
            cli("view", run, "--web", "--port", busy, "--web-port", free),
            f"port {busy} on 127.0.0.1 is already in use",
            "`--port PORT`",
        )
        user_error(
            cli("view", run, "--web", "--port", free, "--web-port", busy),
            f"port {busy} on 127.0.0.1 is already in use",
            "`--web-port PORT`",
        )


def test_a_server_that_fails_is_an_error(cli, run, tmp_path, monkeypatch):
    fake = tmp_path / "rerun"
    fake.write_text("#!/bin/sh\necho 'Error: Address already in use (os error 98)' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    result = cli("view", run, "--web", "--port", free_port(), "--web-port", free_port())
    user_error(result, "the rerun web viewer ended with exit code 1", "--port / --web-port")
    assert "ready" not in result.stdout


def test_the_viewer_environment_turns_rerun_analytics_off_unless_opted_in():
    base = {"PATH": "/bin", "FORCE_RERUN_ANALYTICS": "1"}
    env = viewer_env(base)
    assert env["CI"] == "1" and "FORCE_RERUN_ANALYTICS" not in env and env["PATH"] == "/bin"
    assert viewer_env({**base, "CI": "true"})["CI"] == "1"
    opted = {**base, ANALYTICS_OPT_IN: "1"}
    assert viewer_env(opted) == {**opted, "RUST_LOG": "warn"}  # rerun's own setting decides
    assert viewer_env({"RUST_LOG": "info"})["RUST_LOG"] == "info"
    assert base == {"PATH": "/bin", "FORCE_RERUN_ANALYTICS": "1"}  # not changed in place


def test_the_exec_trampoline_runs_the_program_and_passes_its_exit_status():
    """``python -m pilco_cli.child PID --exec SIG PROGRAM ...``: PROGRAM replaces it (same
    pid), with its arguments and exit status; a program that cannot start is exit 127 with
    one error line."""
    from pilco_cli.child import exec_argv

    argv = exec_argv(["/bin/sh", "-c", 'echo "$0 $1"; exit 3', "a", "b"], signal.SIGTERM)
    r = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    assert (r.returncode, r.stdout, r.stderr) == (3, "a b\n", "")
    r = subprocess.run(
        exec_argv(["/no/such/program"], signal.SIGTERM), capture_output=True, text=True
    )
    assert r.returncode == 127
    assert r.stderr == "error: cannot start /no/such/program: [Errno 2] No such file or directory\n"


def test_the_exec_trampolines_program_ends_with_its_parent(tmp_path):
    """The parent-death signal survives the exec: a parent killed by SIGKILL takes the
    program with it (SIGTERM here), as the rerun server goes with a killed `pilco view`."""
    pidfile = tmp_path / "pid"
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import signal, subprocess, sys, time\n"
            "from pilco_cli.child import exec_argv\n"
            "p = subprocess.Popen(exec_argv(['sleep', '120'], signal.SIGTERM))\n"
            f"open({str(pidfile)!r}, 'w').write(str(p.pid))\n"
            "time.sleep(120)\n",
        ]
    )
    wait_until(lambda: pidfile.exists() and pidfile.read_text(), 30, "no child started")
    child = int(pidfile.read_text())
    cmdline = Path(f"/proc/{child}/cmdline")
    wait_until(lambda: b"sleep" in cmdline.read_bytes(), 30, "the child did not exec")
    parent.kill()
    parent.wait(timeout=30)
    wait_until(lambda: gone(child), 30, "the program outlived its parent")


def test_a_viewer_that_is_not_there_is_an_error_before_anything_starts(
    cli, run, no_server, monkeypatch
):
    monkeypatch.setenv("RERUN_CLI_PATH", "/no/such/rerun")
    result = cli("view", run, "--web", "--port", free_port(), "--web-port", free_port())
    user_error(result, "cannot start the rerun viewer /no/such/rerun", "RERUN_CLI_PATH")
