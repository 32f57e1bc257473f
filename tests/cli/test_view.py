"""``pilco view``: the recording built when stale, then a viewer or instructions (never a real
viewer or server in the tests: the no-display path is real, the starts are mocked)."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

import pilco_cli.stages.view as view_stage
from pilco_cli.recording import APP_ID, RECORDING_FILE
from pilco_cli.stages.view import BLUEPRINT_FILE, has_display, rerun_executable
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
    monkeypatch.setattr(view_stage, "_serve", refuse)


@pytest.fixture
def started(monkeypatch):
    """A display; records the viewer commands instead of running them."""
    calls = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(view_stage, "_spawn", lambda argv: calls.append(("spawn", list(argv))))
    monkeypatch.setattr(view_stage, "_serve", lambda argv: calls.append(("serve", list(argv))))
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
    assert argv[4:] == [str(run / RECORDING_FILE), str(run / BLUEPRINT_FILE)]
    assert "127.0.0.1" in result.output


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
