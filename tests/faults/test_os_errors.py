"""Faults of the machine while pilco writes: a file-size limit (EFBIG), a directory not
writable (EACCES), a full disk (ENOSPC).

Each fault is provoked in a ``pilco`` subprocess (:data:`CHILD`): EFBIG with ``RLIMIT_FSIZE``
(SIGXFSZ ignored, so the write fails instead of killing the process) at sizes that make
different files fail first; EACCES with a directory of mode 0o555, the child running without
the capabilities that let root write anyway (``CAP_DAC_OVERRIDE``, ...: dropped from its
bounding set before it executes itself again, see :data:`CHILD`) when the tests run as root;
ENOSPC on a tiny tmpfs where this process may mount one. Each time: exit code 2, no traceback,
exactly one ``error:`` line naming the path, the errno and the fix, no stage left ``running``
in run.json (unless run.json itself could not be saved: then the error names run.json and
``pilco status`` shows the stage as ``interrupted``), no partial file; then, with the fault
removed, ``pilco run`` finishes with the trials (bytes) and arrays of an uninterrupted run
made once per module.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pilco_cli.app import app
from pilco_cli.lock import RunLock
from pilco_cli.progress import LINE
from pilco_cli.rundir import RunDir
from tests.cli.conftest import PENDULUM
from tests.cli.test_run import npz, tiny

REPO = Path(__file__).resolve().parents[2]

#: ``python -c CHILD ARGS...`` runs ``pilco ARGS...`` with the file-size limit FAULT_FSIZE;
#: with FAULT_UNPRIVILEGED=1 (and root) it first drops root's power over file modes
#: (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, CAP_FOWNER) from its bounding set and executes
#: itself again, so that mode 0o555 means read-only: the bounding set limits what the next
#: program gets (no ``preexec_fn``: that would run Python in a fork of the test process,
#: which has JAX's threads).
CHILD = r"""
import faulthandler, os, resource, signal, sys
if os.environ.get("FAULT_UNPRIVILEGED") == "1" and os.geteuid() == 0:
    import ctypes
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2, 3):  # PR_CAPBSET_DROP = 24
        if libc.prctl(24, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")
    os.environ["FAULT_UNPRIVILEGED"] = "dropped"
    os.execv(sys.executable, sys.orig_argv)
faulthandler.dump_traceback_later(90, exit=True)  # a hang shows where
n = os.environ.get("FAULT_FSIZE")
if n:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the process is killed
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(n), int(n)))
from pilco_cli.app import main
sys.argv = ["pilco", *sys.argv[1:]]
main()
"""


def pilco(*args, fsize: int | None = None, unprivileged: bool = False):
    """Run ``pilco ARGS`` in a subprocess, with a file-size limit or without DAC power."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    env.pop("FAULT_FSIZE", None)
    env.pop("FAULT_UNPRIVILEGED", None)
    if fsize is not None:
        env["FAULT_FSIZE"] = str(fsize)
    if unprivileged:
        env["FAULT_UNPRIVILEGED"] = "1"
    return subprocess.run(
        [sys.executable, "-c", CHILD, *map(str, args)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def cli(*args):
    """Run ``pilco ARGS`` in this process (no fault); assert it succeeds."""
    r = CliRunner().invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, (r.output, r.exception)
    return r


def run_args(run):
    return ["run", PENDULUM, "--run", run, *tiny()]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted tiny pendulum run."""
    ref = tmp_path_factory.mktemp("ref") / "R"
    cli(*run_args(ref))
    return ref


def running_stages(run):
    """``(iteration, stage)`` of every stage run.json records as running."""
    if not (run / RunDir.LEDGER).is_file():
        return []
    ledger = json.loads((run / RunDir.LEDGER).read_text())
    out = [(None, k) for k, v in ledger["stages"].items() if v["state"] == "running"]
    for i, it in ledger["iterations"].items():
        out += [(int(i), k) for k, v in it["stages"].items() if v["state"] == "running"]
    return out


def partial_files(run):
    return sorted(p for p in run.rglob("*") if p.name.endswith((".tmp", ".partial")))


def assert_fault(r, run, code: str, names: Path) -> str:
    """One clean error: exit 2, no traceback, one ``error:`` line naming ``names`` and ``code``.

    Also: no partial file, and no stage left running unless run.json could not be saved.
    """
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, r.stderr
    line = errors[0]
    assert f"error: {names}" in line and f"({code})" in line, line
    assert os.strerror(getattr(errno, code)) in line and "run the command again" in line, line
    assert partial_files(run) == []
    running = running_stages(run)
    if running:  # the ledger itself could not be saved: status calls the stage interrupted
        assert f"error: {run / RunDir.LEDGER}" in line, (running, line)
        status = cli("status", run).stdout
        assert "interrupted" in status and "running" not in status, status
    return line


def assert_same_as(run, ref):
    """The trials' bytes and every iteration's arrays equal those of ``ref``."""
    a, b = RunDir.open(run).ledger, RunDir.open(ref).ledger
    assert [t.file for t in a.trials] == [t.file for t in b.trials]
    for t in b.trials:
        assert (run / t.file).read_bytes() == (ref / t.file).read_bytes(), t.file
    for it in b.iterations:
        for name in ("model.npz", "policy.npz", "prediction.npz", "rollout.npz"):
            x, y = npz(run / f"iter-{it:03d}" / name), npz(ref / f"iter-{it:03d}" / name)
            assert x.keys() == y.keys()
            assert all(np.array_equal(x[k], y[k]) for k in x), (it, name)
    assert running_stages(run) == [] and partial_files(run) == []


# --------------------------------------------------------------------------- EFBIG


def _prep_none(run):
    pass


def _prep_init(run):
    cli("init", PENDULUM, "--run", run, *tiny())


def _prep_random(run):
    cli(*run_args(run), "--iterations", 0)


def _prep_fitted(run):
    _prep_random(run)
    cli("fit", run)


def _prep_iteration(run):
    cli(*run_args(run), "--iterations", 1)


#: (what fails, preparation, file-size limit or a function of the run giving it, the path
#: the error must name, relative to the run directory, and whether to try again unchanged).
EFBIG_CASES = {
    "init: config.toml": (_prep_none, 1000, "config.toml", False),
    "collect: the trial file (MCAP writer)": (_prep_init, 3000, "trials/trial-000.mcap", True),
    # (the streaming trace of this tiny run is smaller than run.json, so a file-size limit
    # always stops run.json first: test_a_full_disk_while_streaming_the_trace covers it)
    "run.json grows past the limit": (
        _prep_iteration,
        lambda run: (run / RunDir.LEDGER).stat().st_size + 150,
        "run.json",
        True,
    ),
}


@pytest.mark.parametrize("case", list(EFBIG_CASES))
def test_file_size_limit_during_run(case, tmp_path, reference):
    prep, limit, names, again = EFBIG_CASES[case]
    run = tmp_path / "R"
    prep(run)
    n = limit(run) if callable(limit) else limit
    r = pilco(*run_args(run), fsize=n)
    assert_fault(r, run, "EFBIG", run / names)
    if again:  # the limit still there: the same error again, nothing lost
        assert_fault(pilco(*run_args(run), fsize=n), run, "EFBIG", run / names)
    cli(*run_args(run))  # the limit lifted: the run finishes as if never stopped
    assert_same_as(run, reference)


def test_file_size_limit_writing_the_recording(tmp_path, reference):
    """rerun's file writer fails (it names no errno): the error names the recording."""
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    r = pilco("view", run, fsize=20_000)
    assert_fault(r, run, "EFBIG", run / "recording.rrd")
    assert not (run / "recording.rrd").exists()
    cli("view", run)
    assert (run / "recording.rrd").stat().st_size > 20_000


# --------------------------------------------------------------------------- EACCES


def _readonly_dir(run, rel):
    d = run / rel
    d.mkdir(exist_ok=True)
    d.chmod(0o555)
    return d


#: (the directory made read-only, preparation, the path the error must name, again?).
EACCES_CASES = {
    "the run directory": (".", _prep_random, "run.json", False),
    "trials/": ("trials", _prep_init, "trials/trial-000.mcap", False),
    "iter-001/": ("iter-001", _prep_random, "iter-001/model.npz", True),
}


@pytest.mark.parametrize("case", list(EACCES_CASES))
def test_directory_not_writable_during_run(case, tmp_path, reference):
    rel, prep, names, again = EACCES_CASES[case]
    run = tmp_path / "R"
    prep(run)
    d = _readonly_dir(run, rel)
    try:
        line = assert_fault(pilco(*run_args(run), unprivileged=True), run, "EACCES", run / names)
        assert f"{d} writable" in line, line
        if again:
            assert_fault(pilco(*run_args(run), unprivileged=True), run, "EACCES", run / names)
    finally:
        d.chmod(0o755)
    cli(*run_args(run))
    assert_same_as(run, reference)


def test_report_directory_not_writable(tmp_path, reference):
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    shutil.rmtree(run / "report", ignore_errors=True)
    d = _readonly_dir(run, "report")
    try:
        r = pilco("report", run, unprivileged=True)
        line = assert_fault(r, run, "EACCES", run / "report")
        assert f"make {d} writable" in line, line
        assert list(d.iterdir()) == []
    finally:
        d.chmod(0o755)
    cli("report", run)
    assert (d / "index.html").is_file() and partial_files(run) == []


# --------------------------------------------------------------------------- ENOSPC


@contextmanager
def _tmpfs(where: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``where`` for the block, unmounted after; the test is
    skipped where this process may not mount one (EFBIG covers the failing writes there)."""
    where.mkdir()
    if (
        shutil.which("mount") is None
        or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True
        ).returncode
    ):
        pytest.skip("cannot mount a tmpfs here (EFBIG covers the failing writes)")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], capture_output=True)


def _fill(disk: Path, leave: int) -> Path:
    """Fill ``disk`` with one file so that ``leave`` bytes stay free; the file."""
    st = os.statvfs(disk)
    filler = disk / "filler"
    filler.write_bytes(b"\0" * (st.f_bavail * st.f_frsize - leave))
    return filler


def test_full_disk_during_run(tmp_path, reference):
    """A disk that fills up (a 1 MiB tmpfs, filled but 4 KiB): the error and the resume."""
    with _tmpfs(tmp_path / "disk", "1m") as disk:
        run = disk / "R"
        _prep_random(run)
        filler = _fill(disk, 4096)
        r = pilco(*run_args(run))
        line = assert_fault(r, run, "ENOSPC", run)
        assert "free space on the disk holding" in line, line
        assert_fault(pilco(*run_args(run)), run, "ENOSPC", run)  # still full: the same
        filler.unlink()
        cli(*run_args(run))
        assert_same_as(run, reference)


# ------------------------------------------------------------- every command, in this process


def _full_disk_at_fsync(monkeypatch, target: Path):
    """``os.fsync`` of the files written to ``target`` fails as on a full disk (ENOSPC).

    ``target``: a file (its temporary names ``.NAME.*``) or a directory (every file in it).
    """
    real = os.fsync

    def fsync(fd):
        path = Path(os.readlink(f"/proc/self/fd/{fd}"))
        if path.parent == target or path.name.startswith(f".{target.name}."):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


#: Every command that writes, on a copy of the reference run, and the path its error names.
COMMANDS = {
    "init --force": (("init", PENDULUM, "--run", "{run}", "--force", *tiny()), "config.toml"),
    "collect": (("collect", "{run}", "--random", "--trials", "1"), "trials/trial-003.mcap"),
    "collect: run.json": (("collect", "{run}", "--random", "--trials", "1"), "run.json"),
    "import": (("import", "{run}", "{ref}/trials/trial-001.mcap"), "trials/trial-003.mcap"),
    "fit": (("fit", "{run}", "--iteration", "2", "--force"), "iter-002/model.npz"),
    "optimize": (("optimize", "{run}", "--iteration", "2", "--force"), "iter-002/"),
    "rollout": (("rollout", "{run}", "--iteration", "2", "--force"), "trials/trial-002.mcap"),
    "report": (("report", "{run}"), "report/"),
    "view (recording)": (("view", "{run}"), "recording.rrd"),
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_command_on_a_full_disk(command, tmp_path, reference, monkeypatch):
    """ENOSPC at the first fsync of an artifact: one error naming it, the stage pending."""
    args, names = COMMANDS[command]
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    argv = [str(a).format(run=run, ref=reference) for a in args]
    with monkeypatch.context() as m:
        _full_disk_at_fsync(m, (run / names).resolve())
        r = CliRunner().invoke(app, argv)
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    assert "Traceback" not in r.output
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith(f"error: {run / names}"), r.stderr
    assert "No space left on device (ENOSPC); free space on the disk holding" in errors[0]
    assert running_stages(run) == [] and partial_files(run) == []
    if command != "init --force":  # the fault gone, the same command succeeds
        assert CliRunner().invoke(app, argv).exit_code == 0


class _FullAfter:
    """A text file whose writes fail as on a full disk once ``room`` characters are written."""

    def __init__(self, f, room: int) -> None:
        self._f, self.room = f, room

    def write(self, text: str) -> int:
        self.room -= len(text)
        if self.room < 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(text)

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_a_full_disk_while_streaming_the_trace(tmp_path, reference, monkeypatch):
    """ENOSPC in the middle of the optimiser's trace: the error names optimize.jsonl."""
    import pilco_cli.stages.optimize as optimize_stage

    run = tmp_path / "R"
    shutil.copytree(reference, run)
    argv = ["optimize", str(run), "--iteration", "2", "--force"]
    with monkeypatch.context() as m:
        full = lambda *a, **k: _FullAfter(open(*a, **k), 300)  # noqa: E731
        m.setattr(optimize_stage, "open", full, raising=False)
        r = CliRunner().invoke(app, argv)
    assert r.exit_code == 2 and "Traceback" not in r.output, (r.output, r.exception)
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    trace = run / "iter-002" / "optimize.jsonl"
    assert len(errors) == 1 and errors[0].startswith(f"error: {trace}: No space left"), r.stderr
    assert running_stages(run) == [] and partial_files(run) == []
    assert CliRunner().invoke(app, argv).exit_code == 0  # the fault gone, it succeeds
    assert_same_as(run, reference)


def test_internal_os_errors_keep_their_traceback(tmp_path, reference, monkeypatch):
    """An OSError that is no fault of the machine (here EBADF) is a bug: not a user error."""
    run = tmp_path / "R"
    shutil.copytree(reference, run)

    def fsync(fd):
        raise OSError(errno.EBADF, os.strerror(errno.EBADF))

    monkeypatch.setattr(os, "fsync", fsync)
    r = CliRunner().invoke(app, ["collect", str(run), "--random", "--trials", "1"])
    assert r.exit_code == 1 and isinstance(r.exception, OSError), r.output
    assert r.exception.errno == errno.EBADF and "error:" not in r.stderr


def test_a_ledger_that_cannot_be_saved_leaves_the_stage_interrupted(
    tmp_path, reference, monkeypatch
):
    """The disk still full when the stage's ``pending`` is saved: run.json keeps ``running``.

    The stage's own error is raised (not the ledger's); ``pilco status`` shows the stage as
    ``interrupted`` while no process holds the lock (``running`` while one does), and the next
    command redoes it: the run finishes as if never stopped.
    """
    run = tmp_path / "R"
    _prep_iteration(run)
    rd = RunDir.open(run)
    real, saves = RunDir.save_ledger, []

    def save_ledger(self):
        saves.append(1)
        if len(saves) > 1:  # the disk fills up after the stage was marked running
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.ledger_path))
        real(self)

    monkeypatch.setattr(RunDir, "save_ledger", save_ledger)
    with pytest.raises(OSError) as e, rd.stage("fit", 2):
        raise OSError(errno.EFBIG, os.strerror(errno.EFBIG), str(rd.iter_dir(2) / "model.npz"))
    assert e.value.errno == errno.EFBIG and len(saves) == 2
    monkeypatch.undo()
    assert running_stages(run) == [(2, "fit")]
    status = cli("status", run).stdout
    assert "interrupted" in status and "running" not in status
    with RunLock(run):  # a live holder: the stage may really be running
        status = cli("status", run).stdout
    assert "running" in status and "interrupted" not in status
    cli(*run_args(run))
    assert_same_as(run, reference)


def test_an_immutable_ledger(tmp_path, reference):
    """``chattr +i run.json`` (root too is refused): EPERM naming run.json, chattr -i as fix."""
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    ledger = run / RunDir.LEDGER
    if subprocess.run(["chattr", "+i", str(ledger)], capture_output=True).returncode != 0:
        pytest.skip("this file system has no immutable flag (chattr +i)")
    try:
        r = CliRunner().invoke(app, ["collect", str(run), "--random", "--trials", "1"])
        assert r.exit_code == 2 and "Traceback" not in r.output, (r.output, r.exception)
        # progress lines (timestamped, one per stage start) may come before the error
        line = next(x for x in r.stderr.splitlines() if not LINE.match(x))
        assert r.stderr.count("error:") == 1 and line.startswith(f"error: {ledger}: "), line
        assert "(EPERM)" in line and f"make {ledger} and {run} writable" in line, line
        assert "chattr -i" in line, line
    finally:
        subprocess.run(["chattr", "-i", str(ledger)], check=True)
    assert partial_files(run) == [] and running_stages(run) == []
    cli("collect", run, "--random", "--trials", "1")


@pytest.mark.parametrize(
    ("code", "fix"),
    [
        ("ENOSPC", "free space on the disk holding {d} (or raise your disk quota)"),
        ("EDQUOT", "free space on the disk holding {d} (or raise your disk quota)"),
        ("EFBIG", "raise the limit (`ulimit -f unlimited`)"),
        ("EROFS", "the file system holding {d} is mounted read-only; remount it read-write"),
        ("EACCES", "make {d} writable (`chmod u+w`, and `chattr -i` if immutable)"),
        ("EPERM", "make {d} writable (`chmod u+w`, and `chattr -i` if immutable)"),
    ],
)
def test_os_error_message(code, fix, tmp_path):
    from pilco_cli.errors import environment_error, os_error_message

    n = getattr(errno, code)
    e = OSError(n, os.strerror(n), str(tmp_path / "new.npz"))
    assert environment_error(e) is e
    msg = os_error_message(e)
    assert msg.startswith(f"{tmp_path / 'new.npz'}: {os.strerror(n)} ({code}); "), msg
    assert fix.format(d=tmp_path) in msg and msg.endswith("and run the command again"), msg
    assert environment_error(OSError(errno.ENOENT, "x")) is None
    assert environment_error(ValueError("x")) is None


def test_file_size_limit_writing_the_blueprint(tmp_path, reference):
    """rerun's blueprint writer fails too (a RuntimeError): the error names the .rbl file."""
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    cli("view", run)  # the recording, up to date: the next view writes the blueprint only
    size = (run / "recording.rbl").stat().st_size
    (run / "recording.rbl").unlink()
    r = pilco("view", run, fsize=size // 2)  # (rerun alone would leave half a file)
    assert_fault(r, run, "EFBIG", run / "recording.rbl")
    assert not (run / "recording.rbl").exists()
    cli("view", run)
    assert (run / "recording.rbl").stat().st_size > size // 2


def test_full_disk_writing_the_blueprint(tmp_path, reference):
    """A disk with no room for the blueprint: one error naming it, no half-written file."""
    with _tmpfs(tmp_path / "disk", "16m") as disk:
        run = disk / "R"
        shutil.copytree(reference, run)
        cli("view", run)
        size = (run / "recording.rbl").stat().st_size
        (run / "recording.rbl").unlink()
        filler = _fill(disk, size // 2)
        # (rerun writing the file itself would hang here for good)
        assert_fault(pilco("view", run), run, "ENOSPC", run / "recording.rbl")
        assert not (run / "recording.rbl").exists()
        filler.unlink()
        cli("view", run)
        assert (run / "recording.rbl").stat().st_size > size // 2
