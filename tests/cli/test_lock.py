"""The run lock: one process per run directory, stale locks taken over, partial files removed."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pilco_cli.errors import UserError
from pilco_cli.lock import LOCK_FILE, RunLock, lock_holder, partial_owner, pid_alive
from tests.cli.conftest import CARTPOLE, user_error

FAST = ("system.horizon=1.0", "model.restarts=0", "model.max_iter=20", "policy.n_basis=5")

#: A process that takes the lock of sys.argv[1], says so and waits to be killed.
HOLDER = """
import sys, time
from pilco_cli.lock import RunLock
RunLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(60)
"""


def env():
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1"}


def make_run(cli, tmp_path):
    run = tmp_path / "R"
    args = ["init", CARTPOLE, "--run", run]
    for item in FAST:
        args += ["--set", item]
    assert cli(*args).exit_code == 0
    return run


def dead_pid():
    """The pid of a process that has finished (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    assert not pid_alive(p.pid)
    return p.pid


def test_acquire_release_and_a_second_holder(tmp_path):
    lock = RunLock(tmp_path).acquire()
    assert lock.held and (tmp_path / LOCK_FILE).read_text() == f"{os.getpid()}\n"
    with pytest.raises(UserError, match=f"in use by process {os.getpid()}"):
        RunLock(tmp_path).acquire()  # another open file description: refused, even here
    lock.release()
    assert not lock.held and (tmp_path / LOCK_FILE).read_text() == ""
    with RunLock(tmp_path) as again:
        assert again.held and again.stale_pid is None
    assert not again.held


def test_stale_lock_is_taken_over(tmp_path):
    pid = dead_pid()
    (tmp_path / LOCK_FILE).write_text(f"{pid}\n")
    with RunLock(tmp_path) as lock:
        assert lock.stale_pid == pid
        assert (tmp_path / LOCK_FILE).read_text() == f"{os.getpid()}\n"


def test_partial_files_are_removed_when_locking(tmp_path):
    """Partial files of dead writers (and unmarked ones of an older pilco) are debris."""
    dead = dead_pid()
    (tmp_path / "trials").mkdir()
    (tmp_path / "iter-001").mkdir()
    partial = [
        tmp_path / f".run.json.{dead}.abcd.tmp",
        tmp_path / "trials" / f".trial-001.mcap.{dead}.abcd.tmp",
        tmp_path / "iter-001" / f".policy.npz.{os.getpid()}.abcd.tmp",  # an earlier us
        tmp_path / "iter-001" / f"optimize.jsonl.{dead}.partial",
        tmp_path / "iter-001" / "optimize.jsonl.partial",
    ]
    kept = [tmp_path / "notes.txt", tmp_path / "iter-001" / "policy.npz"]
    for p in partial + kept:
        p.write_text("x")
    with RunLock(tmp_path) as lock:
        assert sorted(lock.removed) == sorted(p.relative_to(tmp_path).as_posix() for p in partial)
    assert not any(p.exists() for p in partial) and all(p.exists() for p in kept)


def test_partial_files_of_a_live_process_are_kept(tmp_path):
    """A live writer's files stay, even when the lock is free (view and report take none)."""
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "iter-001").mkdir()
        live = [
            tmp_path / f".recording.rrd.{p.pid}.abcd.tmp",
            tmp_path / "iter-001" / f"optimize.jsonl.{p.pid}.partial",
        ]
        for f in live:
            f.write_text("x")
        with RunLock(tmp_path) as lock:
            assert lock.removed == []
        assert all(f.exists() for f in live)
    finally:
        p.kill()
        p.wait()


def test_partial_owner():
    assert partial_owner(".run.json.4242.0a1b2c3d.tmp") == 4242
    assert partial_owner(".trial-000.mcap.17.ff.tmp") == 17
    assert partial_owner("optimize.jsonl.4242.partial") == 4242
    assert partial_owner("optimize.jsonl.partial") is None
    assert partial_owner(".x.tmp") is None


def holder(run):
    """A subprocess holding the lock of ``run``."""
    p = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(run)], stdout=subprocess.PIPE, text=True, env=env()
    )
    assert p.stdout.readline().strip() == "locked"
    return p


def test_every_mutating_command_refuses_a_locked_run(cli, tmp_path):
    run = make_run(cli, tmp_path)
    p = holder(run)
    try:
        for args in (
            ("init", CARTPOLE, "--run", run, "--force"),
            ("collect", run, "--random"),
            ("fit", run),
            ("optimize", run),
            ("rollout", run),
            ("run", run),
        ):
            user_error(cli(*args), f"{run} is in use by process {p.pid}", "pid note")
        assert cli("status", run).exit_code == 0  # reading needs no lock
        assert not (run / "trials").exists()
    finally:
        p.kill()
        p.wait()
    # the killed holder left its pid: the next command takes the stale lock over
    assert (run / LOCK_FILE).read_text().strip() == str(p.pid)
    r = cli("collect", run, "--random")
    assert r.exit_code == 0, r.output
    assert f"took over the stale lock of process {p.pid} (no longer running)" in r.stderr
    assert (run / "trials" / "trial-000.mcap").is_file()
    assert (run / LOCK_FILE).read_text() == ""


def test_the_lock_is_released_on_errors(cli, tmp_path):
    run = make_run(cli, tmp_path)
    user_error(cli("fit", run), "has no trials")
    with RunLock(run) as lock:  # free again
        assert lock.stale_pid is None


def test_lock_holder_message_from_a_live_process(cli, tmp_path):
    """The pid named is the live holder's, read from the lock file."""
    run = make_run(cli, tmp_path)
    p = holder(run)
    try:
        t0 = time.perf_counter()
        err = user_error(cli("fit", run))
        assert time.perf_counter() - t0 < 5  # no waiting for the lock
        assert str(p.pid) in err and pid_alive(p.pid)
    finally:
        p.kill()
        p.wait()


def test_no_lock_file_outside_run_directories(cli, tmp_path):
    """A command on a plain directory leaves it as it was, so `init` still accepts it."""
    plain = tmp_path / "plain"
    plain.mkdir()
    user_error(cli("collect", plain, "--random"), "is not a run directory")
    assert list(plain.iterdir()) == []
    assert cli("init", CARTPOLE, "--run", plain).exit_code == 0


#: A process that takes the lock of sys.argv[1], starts writing a trial (a temporary file of
#: atomic_open) and the optimiser's streaming trace, prints their paths and waits to be killed.
WRITER = """
import sys, time
from pathlib import Path
from pilco_cli.lock import RunLock
from pilco_cli.rundir import atomic_open
from pilco_cli.stages.optimize import _Trace
run = Path(sys.argv[1])
RunLock(run).acquire()
trace = _Trace(run / "iter-001")
with atomic_open(run / "trials" / "trial-000.mcap") as f:
    f.write(b"half a trial")
    f.flush()
    tmp = [p for p in (run / "trials").iterdir() if p.name.endswith(".tmp")]
    print(trace.partial, tmp[0], sep="\\n", flush=True)
    time.sleep(60)
"""


def test_deleting_or_replacing_the_lock_file_lets_no_second_writer_in(cli, tmp_path):
    """The issue's scenario: `rm RUN/.lock` (then a new file in its place) under a live holder.

    Each time a second RunLock and a `pilco collect` are refused naming the holder's pid, and
    the holder's partial files (its trace and its half-written trial) survive.
    """
    run = make_run(cli, tmp_path)
    p = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(run)], stdout=subprocess.PIPE, text=True, env=env()
    )
    try:
        partial = [Path(p.stdout.readline().strip()) for _ in range(2)]
        assert all(f.is_file() for f in partial), partial
        for damage in ("delete", "replace"):
            lock_file = run / LOCK_FILE
            if damage == "delete":
                lock_file.unlink()
            else:
                lock_file.unlink(missing_ok=True)
                lock_file.write_text("not a pid\n")
            with pytest.raises(UserError, match=f"in use by process {p.pid}"):
                RunLock(run).acquire()
            user_error(cli("collect", run, "--random"), f"{run} is in use by process {p.pid}")
            assert all(f.is_file() for f in partial), (damage, partial)
            assert not (run / "trials" / "trial-000.mcap").exists()
            assert pid_alive(p.pid) and p.poll() is None
            assert lock_holder(run) == p.pid
    finally:
        p.kill()
        p.wait()
    assert lock_holder(run) is None
    # the holder is gone: its partial files are debris now, removed by the next command
    with RunLock(run) as lock:
        assert sorted(lock.removed) == sorted(f.relative_to(run).as_posix() for f in partial)


def test_a_directory_replaced_while_locking_is_locked_afresh(tmp_path, monkeypatch):
    """After the flock the path names another directory (moved, a new one in its place):
    that one is locked instead, and a run that keeps being replaced is refused."""
    import pilco_cli.lock as lock_module

    real, calls = os.stat, []

    def stat(path, *args, **kwargs):
        st = real(path, *args, **kwargs)
        if Path(path) == tmp_path:
            calls.append(1)
            if len(calls) == 1:  # the first check: another inode at the path
                return os.stat_result((st.st_mode, st.st_ino + 1, *tuple(st)[2:]))
        return st

    monkeypatch.setattr(lock_module.os, "stat", stat)
    with RunLock(tmp_path) as lock:
        assert lock.held and len(calls) >= 2
    monkeypatch.setattr(
        lock_module.os,
        "stat",
        lambda p, *a, **k: (
            os.stat_result((0, -1, *tuple(real(p))[2:])) if Path(p) == tmp_path else real(p)
        ),
    )
    with pytest.raises(UserError, match="was replaced by another directory"):
        RunLock(tmp_path).acquire()
    monkeypatch.undo()
    with RunLock(tmp_path) as lock:  # and nothing was left locked
        assert lock.held
