"""`pilco sweep`: a grid × seeds of tiny pendulum runs on Dask, killed workers, a killed and
resumed sweep, bad input.

The reference sweep (2 grid points × 2 seeds) runs once per module, in-process, on a Dask
LocalCluster of 2 worker processes that the test starts on 127.0.0.1 (``--scheduler``). The
disturbed sweeps run ``pilco sweep --workers 2`` (its own LocalCluster) in a subprocess: one
has a worker process SIGKILLed while it runs a run, the other has the ``pilco sweep`` process
itself SIGKILLed and is then resumed. Their run directories must hold the same artifacts as
the reference's: trial files byte for byte, the npz arrays, the ledgers' figures.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from datetime import datetime

import numpy as np
import psutil
import pytest

from pilco_cli.lock import RunLock, lock_holder
from pilco_cli.rundir import RunDir
from pilco_cli.sweep import load_sweep, save_sweep
from tests.cli.conftest import PENDULUM, user_error
from tests.cli.test_run import TINY, assert_same_run

GRID = ("--grid", "loop.success.threshold=2.0,1e-9")
SEEDS = ("--seeds", "0-1")
POINTS = ("threshold-2.0", "threshold-1e-09")
RUNS = [f"{p}/seed-{s:03d}" for p in POINTS for s in (0, 1)]


def sweep_args(out, *extra):
    args = ["sweep", str(PENDULUM), *SEEDS, *GRID, "--out", str(out), *extra]
    for item in TINY:
        args += ["--set", item]
    return args


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The undisturbed sweep, through ``--scheduler`` on a LocalCluster of the test's."""
    from distributed import LocalCluster
    from typer.testing import CliRunner

    from pilco_cli.app import app

    out = tmp_path_factory.mktemp("sweep") / "ref"
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",  # the HTTP server always starts: no fixed port
    ) as cluster:
        result = CliRunner().invoke(app, sweep_args(out, "--scheduler", cluster.scheduler_address))
    ok(result)
    return out, result


def same_runs(sweep, ref):
    """Every run of ``sweep`` holds the artifacts of the same run of ``ref``."""
    for rid in RUNS:
        run, other = sweep / rid, ref / rid
        for f in sorted((other / "trials").iterdir()):
            assert (run / "trials" / f.name).read_bytes() == f.read_bytes(), (rid, f.name)
        for f in sorted(other.glob("iter-*/*.npz")):
            assert (run / f.relative_to(other)).read_bytes() == f.read_bytes(), (rid, f)
        assert_same_run(run, other, (1, 2))


def test_the_reference_sweep(reference):
    out, result = reference
    ledger = load_sweep(out)
    assert [r.id for r in ledger.runs] == RUNS
    assert all(r.state == "done" and r.attempts == 1 and r.error is None for r in ledger.runs)
    assert ledger.seeds == [0, 1] and ledger.grid[0].key == "loop.success.threshold"
    for r in ledger.runs:
        rd = RunDir.open(out / r.id)
        config = rd.load_config()
        assert config.loop.success.threshold == r.point["loop.success.threshold"]
        assert config.run.seed == r.seed and config.system.horizon == 1.0
        assert r.figures["trials"] == len(rd.ledger.trials) == 3
        # threshold 2.0: every judged trial succeeds, the first after 2 s (2 of 3 in a row:
        # not solved); 1e-9: none does
        ok = r.point["loop.success.threshold"] == 2.0
        want = (2, 2.0) if ok else (None, None)
        assert (r.figures["first_success"], r.figures["interaction_s"]) == want
        assert r.figures["solved"] is False
        assert (out / f"{r.id}.log").read_text().startswith("--- ")
    # progress: one line per start and per end, then the table and the last line on stdout
    started = [x for x in result.stderr.splitlines() if " started (attempt 1); " in x]
    assert len(started) == 4 and all(" running, " in x for x in started)
    lines = result.stdout.splitlines()
    assert lines[0].split()[:2] == ["grid", "point"]
    assert [x.split()[0] for x in lines[1:3]] == list(POINTS)
    assert lines[-1] == f"{out}: all 4 run(s) done; `pilco sweep-report {out}`"
    assert result.stderr.splitlines()[-1].endswith(
        "4/4 done, 0 running, 0 failed, 0 pending; interaction time to the first success: best "
        "2.0 s, median 2.0 s (2 of 4 done run(s) succeeded)"
    )


def test_each_run_is_an_ordinary_run(cli, reference):
    out, _ = reference
    result = cli("status", out / RUNS[0])
    assert result.exit_code == 0, result.output


def test_the_same_sweep_again_does_nothing(cli, reference, tmp_path):
    out, _ = reference
    result = ok(cli(*sweep_args(out)))
    assert "4 run(s), 4 done already, 0 to run" in result.stderr
    assert "started" not in result.stderr
    result = ok(cli("sweep", out))
    assert "4 done already" in result.stderr


def test_the_same_sweep_under_other_defaults_is_still_the_same(cli, reference, tmp_path):
    """After an upgrade that changed a default (simulated: sweep.json's config_hash is not
    this version's hash of the same config), `pilco sweep CONFIG ... --out DIR` with the same
    CONFIG and items knows its sweep by the values they set; another value is still another
    sweep, and a sweep made before the values hash was recorded cannot tell the two apart."""
    ref, _ = reference
    out = tmp_path / "S"
    shutil.copytree(ref, out)
    data = json.loads((out / "sweep.json").read_text())
    assert len(data["config_values_hash"]) == 64
    data["config_hash"] = "f" * 64
    (out / "sweep.json").write_text(json.dumps(data))
    result = ok(cli(*sweep_args(out)))
    assert "4 run(s), 4 done already, 0 to run" in result.stderr
    err = user_error(cli(*sweep_args(out), "--set", "model.max_iter=21"), "holds another sweep")
    assert "config (with --set) differ" in err
    del data["config_values_hash"]
    (out / "sweep.json").write_text(json.dumps(data))
    user_error(cli(*sweep_args(out)), "holds another sweep")
    assert json.loads((out / "sweep.json").read_text()) == data


def _popen(args, tmp_path, name):
    err = open(tmp_path / f"{name}.stderr", "w")
    return subprocess.Popen(
        [sys.executable, "-m", "pilco_cli.app", *args],
        stdout=subprocess.DEVNULL,
        stderr=err,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
    )


def _running_run(out, proc, timeout=120.0):
    """A run of the sweep in ``out`` whose process is mid-run: (run id, its pid)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the sweep ended before a run could be caught"
        for rid in RUNS:
            run = out / rid
            if not (run / "trials" / "trial-001.mcap").exists():
                continue  # not yet past its first learned trial
            pid = lock_holder(run)
            if pid is not None and not (run / "iter-002" / "rollout.npz").exists():
                return rid, pid
        time.sleep(0.02)
    pytest.fail("no run was caught mid-run")


def test_a_worker_killed_mid_run_is_retried_to_the_same_result(reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "K"
    proc = _popen(sweep_args(out, "--workers", "2"), tmp_path, "kill")
    rid, pid = _running_run(out, proc)
    worker = psutil.Process(pid).ppid()
    assert worker != proc.pid  # the run's parent is a worker process, not the sweep itself
    assert psutil.Process(worker).ppid() == proc.pid  # ... of the sweep's LocalCluster
    os.kill(worker, signal.SIGKILL)
    assert proc.wait(timeout=240) == 0, (tmp_path / "kill.stderr").read_text()
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    ledger = load_sweep(out)
    attempts = {r.id: r.attempts for r in ledger.runs}
    assert attempts[rid] == 2 and all(r.state == "done" for r in ledger.runs), attempts
    assert (out / f"{rid}.log").read_text().count("--- ") == 2  # the killed attempt's, the retry's
    same_runs(out, ref)


def test_a_killed_sweep_resumes_to_the_same_result(cli, reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "R"
    proc = _popen(sweep_args(out, "--workers", "2"), tmp_path, "resume")
    # 1) kill the sweep once a run is done and another is mid-run
    deadline = time.monotonic() + 120
    while not (out / "sweep.json").exists() or all(r.state != "done" for r in load_sweep(out).runs):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    rid, pid = _running_run(out, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    # 2) its workers and their runs end with it: no process holds a run's lock
    deadline = time.monotonic() + 30
    while any(lock_holder(out / r) is not None for r in RUNS if (out / r).is_dir()):
        assert time.monotonic() < deadline, "a run outlived the killed sweep"
        time.sleep(0.1)
    ledger = load_sweep(out)
    states = {r.id: r.state for r in ledger.runs}
    assert states[rid] == "running" and "done" in states.values(), states
    done_before = {r.id for r in ledger.runs if r.state == "done"}
    # 3) resume
    result = cli("sweep", out, "--workers", 2)
    assert result.exit_code == 0, (result.output, result.exception)
    assert f"{len(done_before)} done already, {4 - len(done_before)} to run" in result.stderr
    ledger = load_sweep(out)
    assert all(r.state == "done" for r in ledger.runs)
    assert all(r.attempts == 1 for r in ledger.runs if r.id in done_before)
    same_runs(out, ref)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--seeds", "0-"), "--seeds '0-': expected seeds as N, A-B"),
        (("--seeds", "3-1"), "the range 3-1 is reversed"),
        (("--seeds", "1,1"), "seed(s) [1] appear more than once"),
        (("--seeds", "0", "--grid", "model.propagation"), "expected section.key=v1,v2"),
        (("--seeds", "0", "--grid", "model.propagation=mean,"), "no empty value"),
        (("--seeds", "0", "--grid", "model.nope=1,2"), "model.nope"),
        (("--seeds", "0", "--grid", "model.propagation=mean,bogus"), "propagation-bogus"),
        (("--seeds", "0", "--grid", "run.seed=1,2"), "the seeds are given by --seeds"),
        (("--seeds", "0", "--grid", "model.restarts=1,1"), "a value appears more than once"),
        (("--seeds", "0", "--grid", "model.restarts=1,2", "--set", "model.restarts=0"), "also"),
        (("--grid", "model.restarts=1,2"), "--seeds is needed"),
        # keys that change together: one list per value, one element per key
        (("--seeds", "0", "--grid", "model.restarts+model.max_iter=1,2"), "a list of 2 values"),
        (("--seeds", "0", "--grid", "model.restarts+model.max_iter=[1, 2, 3]"), "list of 2"),
        (("--seeds", "0", "--grid", "model.restarts+model.restarts=[1, 2]"), "also given"),
        (("--seeds", "0", "--grid", "run.seed+model.restarts=[1, 2]"), "given by --seeds"),
        (
            (
                "--seeds",
                "0",
                "--grid",
                "model.restarts=1,2",
                "--grid",
                "model.max_iter+model.restarts=[9, 1]",
            ),
            "model.restarts is also given",
        ),
        (("--seeds", "0", "--grid", "model.restarts+model.nope=[1, 2]"), "model.nope"),
    ],
)
def test_bad_options_are_one_error_line(cli, tmp_path, args, needle):
    err = user_error(cli("sweep", PENDULUM, "--out", tmp_path / "S", *args), needle)
    assert err.count("\n") == 1
    assert not (tmp_path / "S").exists()  # nothing written


def test_a_mismatched_or_damaged_sweep_directory_is_refused(cli, reference, tmp_path):
    ref, _ = reference
    before = (ref / "sweep.json").read_bytes()
    err = user_error(cli(*sweep_args(ref), "--set", "model.max_iter=21"), "holds another sweep")
    assert "config (with --set) differ" in err
    args = ["sweep", PENDULUM, "--seeds", "0-1", "--grid", "loop.success.threshold=2.0"]
    for item in TINY:
        args += ["--set", item]
    assert "its grid differ" in user_error(cli(*args, "--out", ref), "holds another sweep")
    user_error(cli("sweep", ref, "--set", "model.max_iter=21"), "only apply to a new sweep")
    user_error(cli("sweep", PENDULUM, "--seeds", "0"), "--out DIR is needed")
    user_error(cli("sweep", ref, "--workers", 1, "--scheduler", "tcp://127.0.0.1:1"), "exclude")
    # one `pilco sweep` at a time per sweep directory
    with RunLock(ref):
        err = user_error(cli("sweep", ref), "is in use by another `pilco sweep`")
        assert f"(process {os.getpid()})" in err
    assert (ref / "sweep.json").read_bytes() == before
    # an --out that holds other files; a sweep directory whose ledger is damaged
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    user_error(cli("sweep", PENDULUM, "--seeds", "0", "--out", other), "is not a sweep directory")
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "sweep.json").write_text(json.dumps({"format_version": 1, "seeds": "x"}))
    err = user_error(cli("sweep", damaged), "is not a valid sweep ledger")
    assert "seeds" in err and "created: required field missing" in err
    (damaged / "sweep.json").write_text("{")
    user_error(cli("sweep", damaged), "is damaged (not JSON")
    user_error(cli("sweep", tmp_path / "nowhere"), "not found")


def test_seeds_added_to_a_sweep_run_and_the_old_runs_stay(cli, reference, tmp_path):
    """`pilco sweep DIR --seeds 0-2` and `pilco sweep CONFIG ... --seeds 0-2 --out DIR` add
    seed 2 to both grid points of a done 2-seed sweep: only the two new runs run, the same
    ones both ways; the old runs keep their records and files; seeds only grow."""
    ref, _ = reference
    before = load_sweep(ref)
    a, b = tmp_path / "A", tmp_path / "B"
    shutil.copytree(ref, a)
    shutil.copytree(ref, b)
    # 1) a seed left out: refused, nothing changed
    err = user_error(cli("sweep", a, "--seeds", "1-2"), "already has seed(s) 0, which --seeds")
    assert "a sweep's seeds can only grow" in err and "--seeds 0-2" in err
    args = ["sweep", PENDULUM, "--seeds", "1", *GRID, "--out", b]
    for item in TINY:
        args += ["--set", item]
    user_error(cli(*args), "already has seed(s) 0, which --seeds leaves out")
    assert load_sweep(a).model_dump() == load_sweep(b).model_dump() == before.model_dump()
    # 2) seed 2 added, from the directory and from the config
    result = ok(cli("sweep", a, "--seeds", "0-2", "--workers", 2))
    assert "6 run(s), 4 done already, 2 to run" in result.stderr
    assert result.stdout.splitlines()[-1].startswith(f"{a}: all 6 run(s) done")
    args = ["sweep", PENDULUM, "--seeds", "0-2", *GRID, "--out", b, "--workers", 2]
    for item in TINY:
        args += ["--set", item]
    assert "6 run(s), 4 done already, 2 to run" in ok(cli(*args)).stderr
    for out in (a, b):
        ledger = load_sweep(out)
        assert ledger.seeds == [0, 1, 2]
        new_ids = [f"{p}/seed-002" for p in POINTS]
        assert [r.id for r in ledger.runs] == [
            f"{p}/seed-{s:03d}" for p in POINTS for s in (0, 1, 2)
        ]
        old = {r.id: r for r in before.runs}
        for r in ledger.runs:
            if r.id in old:  # untouched: the same record
                assert r.model_dump() == old[r.id].model_dump()
            else:
                assert r.id in new_ids and r.state == "done" and r.attempts == 1
                assert r.point == old[r.id.replace("seed-002", "seed-000")].point
                assert RunDir.open(out / r.id).load_config().run.seed == 2
        for rid in RUNS:  # the old runs' files too
            for f in sorted((ref / rid / "trials").iterdir()):
                assert (out / rid / "trials" / f.name).read_bytes() == f.read_bytes()
    for rid in (f"{p}/seed-002" for p in POINTS):  # the same new runs both ways
        for f in sorted((a / rid / "trials").iterdir()):
            assert (b / rid / "trials" / f.name).read_bytes() == f.read_bytes()
        assert_same_run(b / rid, a / rid, (1, 2))
    # 3) the same seeds again: a resume that runs nothing
    assert "6 done already, 0 to run" in ok(cli("sweep", a, "--seeds", "0-2")).stderr


def test_a_run_that_fails_with_a_user_error_is_failed_with_its_message(cli, reference, tmp_path):
    """A run directory taken by other files: `pilco init` refuses, the run is ``failed`` with
    that message (not retried), the sweep ends with one error line; the other runs stay done."""
    ref, _ = reference
    out = tmp_path / "F"
    shutil.copytree(ref, out)
    ledger = load_sweep(out)
    ledger.runs[1].state = "pending"
    save_sweep(out, ledger)
    shutil.rmtree(out / RUNS[1])
    (out / RUNS[1]).mkdir()
    (out / RUNS[1] / "mine.txt").write_text("not a run")
    result = cli("sweep", out, "--workers", 1)
    assert result.exit_code == 2 and "Traceback" not in result.output
    # the progress lines, then one error line
    lines = result.stderr.splitlines()
    assert all(x.startswith(f"{x[:20]} sweep {out}: ") for x in lines[:-1])
    err = lines[-1]
    assert err.startswith(f"error: 1 of 4 run(s) failed, the first {RUNS[1]}: ")
    assert "exists and is not a pilco run directory" in err
    run = load_sweep(out).runs[1]
    assert run.state == "failed" and run.attempts == 2  # the reference's attempt, this one
    assert run.error.startswith(f"{out / RUNS[1]} exists and is not a pilco run directory")
    assert [r.state for r in load_sweep(out).runs] == ["done", "failed", "done", "done"]
    assert (out / RUNS[1] / "mine.txt").read_text() == "not a run"


def test_a_worker_with_other_code_than_the_client_fails_the_run_before_it_starts(
    reference, tmp_path
):
    from pilco_cli import __code_id__
    from pilco_cli.stages.sweep import run_task

    ref, _ = reference
    out = tmp_path / "W"
    shutil.copytree(ref, out)
    shutil.rmtree(out / RUNS[0])
    res = run_task(str(out), RUNS[0], 0, point_items_of(out, 0), "0123456789abcdef")
    assert res["state"] == "failed" and res["rc"] is None and res["figures"] == {}
    assert res["error"] == (
        f"this worker runs pilco code {__code_id__}, the sweep's client 0123456789abcdef: give "
        "every worker the client's pilco (the same version and checkout), restart the workers, "
        "and `pilco sweep` again"
    )
    assert not (out / RUNS[0]).exists()  # nothing was started


def test_a_run_gets_one_blas_thread_and_not_the_nannys_malloc_trim_threshold(
    reference, tmp_path, monkeypatch
):
    """Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in its workers; the run's process must
    not inherit it (every numpy temporary of 128 KiB or more would be mapped afresh)."""
    import subprocess

    import pilco_cli.stages.sweep as sweep_stage

    ref, _ = reference
    out = tmp_path / "E"
    shutil.copytree(ref, out)
    seen = {}

    def fake_run(cmd, **kw):
        seen.update(kw["env"])
        return subprocess.CompletedProcess(cmd, 1)

    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    monkeypatch.setenv("PILCO_SWEEP_TEST_KEPT", "yes")
    monkeypatch.setattr(sweep_stage.subprocess, "run", fake_run)
    res = sweep_stage.run_task(str(out), RUNS[0], 0, point_items_of(out, 0))
    assert res["state"] == "failed" and res["rc"] == 1
    assert "MALLOC_TRIM_THRESHOLD_" not in seen
    assert seen["PILCO_SWEEP_TEST_KEPT"] == "yes"  # the rest of the environment is passed on
    assert all(seen[k] == v for k, v in sweep_stage.BLAS_ENV.items())


def test_a_run_made_by_other_code_than_the_workers_is_failed_saying_so(
    reference, tmp_path, monkeypatch
):
    """The code changed under a running sweep: the run (here, made by the code on disk) is
    not read by the worker's older code but failed with why; its files stay, and the sweep
    with one code reads it as done."""
    import pilco_cli.stages.sweep as sweep_stage
    from pilco_cli import __code_id__

    ref, _ = reference
    out = tmp_path / "M"
    shutil.copytree(ref, out)
    before = (out / RUNS[0] / "run.json").read_bytes()
    monkeypatch.setattr(sweep_stage, "__code_id__", "0123456789abcdef")  # the worker's code
    res = sweep_stage.run_task(str(out), RUNS[0], 0, point_items_of(out, 0))
    assert res["rc"] == 0 and res["state"] == "failed" and res["figures"] == {}
    assert res["error"] == (
        f"{out / RUNS[0]} was made (in part) by pilco code {__code_id__}, but this sweep's "
        "worker runs code 0123456789abcdef: the code changed under the running sweep, or the "
        "workers do not run the pilco of the runs; `pilco sweep` again with one code "
        "(restarting the workers) reads the run's figures or finishes it"
    )
    assert (out / RUNS[0] / "run.json").read_bytes() == before  # a done run: nothing redone
    monkeypatch.undo()
    res = sweep_stage.run_task(str(out), RUNS[0], 0, point_items_of(out, 0), __code_id__)
    assert res["state"] == "done" and res["figures"] == load_sweep(ref).runs[0].figures


def point_items_of(sweep_dir, k):
    """The ``--set`` items of the sweep's k-th run."""
    from pilco_cli.sweep import point_items

    return point_items(load_sweep(sweep_dir).runs[k].point)


def test_resuming_a_sweep_whose_done_runs_other_code_made_says_so(cli, reference, tmp_path):
    """Done runs made by other code: the call that runs the rest notes how many, once."""
    from pilco_cli import __code_id__

    ref, _ = reference
    out = tmp_path / "O"
    shutil.copytree(ref, out)
    led = json.loads((out / RUNS[0] / "run.json").read_text())
    led["iterations"]["1"]["stages"]["fit"]["code"] = "0123456789abcdef"
    (out / RUNS[0] / "run.json").write_text(json.dumps(led))
    ledger = load_sweep(out)
    ledger.runs[3].state = "pending"  # a run to do, which fails at once (a taken directory)
    save_sweep(out, ledger)
    shutil.rmtree(out / RUNS[3])
    (out / RUNS[3]).mkdir()
    (out / RUNS[3] / "mine.txt").write_text("not a run")
    result = cli("sweep", out, "--workers", 1)
    assert result.exit_code == 2
    notes = [x for x in result.stderr.splitlines() if ": note: " in x]
    assert len(notes) == 1 and notes[0].endswith(
        f"note: 1 of the 3 done run(s) were made by other code than this pilco's ({__code_id__}), "
        f"which makes the rest; `pilco sweep-report {out}` names them"
    )


# ----------------------------------------------------------------------------- the report


@pytest.fixture(scope="module")
def report(reference, tmp_path_factory):
    """``pilco sweep-report`` of a copy of the reference sweep: (click result, directory)."""
    from typer.testing import CliRunner

    from pilco_cli.app import app

    ref, _ = reference
    out = tmp_path_factory.mktemp("sweep-report") / "ref"
    shutil.copytree(ref, out)
    result = CliRunner().invoke(
        app, ["sweep-report", str(out), "--long-s", "2", "--long-draws", "3"]
    )
    ok(result)
    return result, out


def test_sweep_report_is_also_spelled_as_two_words(report, tmp_path, monkeypatch):
    """``pilco sweep report DIR`` writes the same summary as ``pilco sweep-report DIR``."""
    from typer.testing import CliRunner

    from pilco_cli.app import app

    _, ref = report
    out = tmp_path / "copy"
    shutil.copytree(ref, out)
    (out / "summary.json").unlink()
    monkeypatch.chdir(tmp_path)  # no ./report here
    ok(CliRunner().invoke(app, ["sweep", "report", str(out)]))
    a, b = (json.loads((d / "summary.json").read_text()) for d in (ref, out))
    assert a["points"] == b["points"] and a["sweep"]["counts"] == b["sweep"]["counts"]
    # without DIR: the report's own message about the missing argument
    result = CliRunner().invoke(app, ["sweep", "report"])
    assert result.exit_code == 2 and "DIR" in result.output


def test_report_figures(report):
    result, out = report
    assert result.stdout.splitlines()[:2] == [
        "threshold-2.0: 2/2 done run(s) with a successful trial, median 2.0 s of interaction "
        "to the first; solved 0/2",
        "threshold-1e-09: 0/2 done run(s) with a successful trial; solved 0/2",
    ]
    s = json.loads((out / "summary.json").read_text())
    assert s["format_version"] == 1 and s["sweep"]["seeds"] == [0, 1]
    assert s["sweep"]["counts"] == {
        "pending": 0,
        "running": 0,
        "interrupted": 0,
        "done": 4,
        "failed": 0,
    }
    good, bad = s["points"]
    assert (good["slug"], good["successes"], good["success_rate"], good["solved"]) == (
        "threshold-2.0",
        2,
        1.0,
        0,
    )
    assert good["interaction_s"] == dict.fromkeys(("median", "q1", "q3", "best", "worst"), 2.0)
    assert good["curve"] == {"interaction_s": [2.0, 2.0], "fraction_solved": [0.5, 1.0]}
    assert good["not_done"] == bad["not_done"] == 0
    stage = [r["stage_s"] for r in s["runs"] if r["slug"] == "threshold-2.0"]
    assert good["stage_s_median"] == pytest.approx(float(np.median(stage)))
    assert (bad["successes"], bad["success_rate"], bad["interaction_s"]["median"]) == (0, 0.0, None)
    assert bad["curve"] == {"interaction_s": [], "fraction_solved": []}
    ledger = load_sweep(out)
    for row, r in zip(s["runs"], ledger.runs, strict=True):
        assert (row["id"], row["seed"], row["state"], row["wall_s"]) == (
            r.id,
            r.seed,
            r.state,
            r.wall_s,
        )
        assert row["trials"] == 3 and row["first_success"] == r.figures["first_success"]
        # stage time: the run's stage records (init, collect, 2 x fit/optimize/rollout)
        led = json.loads((out / r.id / "run.json").read_text())
        recs = [v for k, v in led["stages"].items() if k != "run"]
        recs += [v for it in led["iterations"].values() for v in it["stages"].values()]
        assert len(recs) == 8
        dur = [
            (datetime.fromisoformat(v["finished"]) - datetime.fromisoformat(v["started"]))
            for v in recs
        ]
        assert row["stage_s"] == pytest.approx(sum(d.total_seconds() for d in dur), abs=1e-9)
        assert 0.0 <= row["stage_s"] <= 600.0
        # the longer trials ran for the successful runs only (judged by their own threshold)
        assert (row["long_success"], row["long_robust"]) == (
            (True, 3) if r.point["loop.success.threshold"] == 2.0 else (None, None)
        )
    for name in ("report.html", "summary.json", "solved_curve.png"):
        assert (out / name).is_file()
    assert not list(out.glob(".*.tmp"))


def test_report_of_a_sweep_under_way_judges_the_done_runs(cli, reference, tmp_path):
    """A run still pending (its directory half made) is not a failure: the success rate, the
    solved count and the curve are of the done runs, and the runs not done are said."""
    ref, _ = reference
    out = tmp_path / "U"
    shutil.copytree(ref, out)
    ledger = load_sweep(out)
    ledger.runs[0].state = "pending"  # threshold-2.0/seed-000, a success when done
    ledger.runs[0].wall_s = None
    save_sweep(out, ledger)
    result = ok(cli("sweep-report", out))
    assert result.stdout.splitlines()[0] == (
        "threshold-2.0: 1/1 done run(s) with a successful trial, median 2.0 s of interaction "
        "to the first; solved 0/1; 1 of 2 run(s) not done"
    )
    good = json.loads((out / "summary.json").read_text())["points"][0]
    assert (good["runs"], good["done"], good["not_done"], good["successes"]) == (2, 1, 1, 1)
    assert good["success_rate"] == 1.0
    assert good["curve"] == {"interaction_s": [2.0], "fraction_solved": [1.0]}
    from tests.cli.test_report import _parse

    rows = _parse(out / "report.html").rows
    (row,) = [r for r in rows if r and r[0] == "threshold-2.0"]
    assert row[:5] == ["threshold-2.0", "2", "1", "0", "1/1"] and row[10] == "0/1"


def test_report_says_interrupted_for_a_running_run_no_sweep_is_running(cli, reference, tmp_path):
    """A run that sweep.json marks running while no `pilco sweep` holds the directory (a
    killed call left it so) is reported interrupted, with a note on how to resume; while a
    process holds the directory's lock it is running."""
    from pilco_cli.lock import RunLock

    ref, _ = reference
    out = tmp_path / "K"
    shutil.copytree(ref, out)
    ledger = load_sweep(out)
    ledger.runs[0].state = "running"
    save_sweep(out, ledger)
    result = ok(cli("sweep-report", out))
    note = (
        f"note: 1 run(s) that sweep.json marks running have no `pilco sweep` behind them (the "
        f"call that ran them was killed); `pilco sweep {out}` resumes them"
    )
    assert note in result.stdout.splitlines()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"][0]["state"] == "interrupted"
    assert summary["sweep"]["counts"] == {
        "pending": 0,
        "running": 0,
        "interrupted": 1,
        "done": 3,
        "failed": 0,
    }
    assert "1 interrupted" in (out / "report.html").read_text()
    # held by a live process: running, no note
    lock = RunLock(out)
    lock.acquire()
    try:
        result = ok(cli("sweep-report", out))
    finally:
        lock.release()
    assert not [line for line in result.stdout.splitlines() if line.startswith("note:")]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"][0]["state"] == "running"
    assert summary["sweep"]["counts"]["running"] == 1
    assert summary["sweep"]["counts"]["interrupted"] == 0


def test_report_warns_when_the_runs_were_made_by_different_code(cli, reference, tmp_path):
    """One run resumed by other code (a stage's recorded code id differs): the summary lists
    the runs per id, and the command and the page warn once; one code: no warning."""
    from pilco_cli import __code_id__
    from tests.cli.test_report import _parse

    ref, _ = reference
    out = tmp_path / "C"
    shutil.copytree(ref, out)
    result = ok(cli("sweep-report", out))
    assert "warning" not in result.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["sweep"]["code"] == {__code_id__: RUNS}
    assert all(row["code"] == [__code_id__] for row in s["runs"])
    led = json.loads((out / RUNS[2] / "run.json").read_text())
    led["iterations"]["2"]["stages"]["optimize"]["code"] = "0123456789abcdef"
    (out / RUNS[2] / "run.json").write_text(json.dumps(led))
    result = ok(cli("sweep-report", out))
    s = json.loads((out / "summary.json").read_text())
    assert s["sweep"]["code"] == {"0123456789abcdef": [RUNS[2]], __code_id__: RUNS}
    assert s["runs"][2]["code"] == sorted(["0123456789abcdef", __code_id__])
    (line,) = [x for x in result.stderr.splitlines() if x.startswith("warning: ")]
    assert line.startswith("warning: the runs were made by 2 versions of pilco's code (")
    assert f"0123456789abcdef: 1 run(s), the first {RUNS[2]}" in line
    page = (out / "report.html").read_text()
    assert page.count("<b>Warning</b>: the runs were made by 2 versions") == 1
    assert _parse(out / "report.html").errors == []


def test_report_page_has_the_curve_and_the_tables(report):
    from PIL import Image

    from tests.cli.test_report import _parse

    _, out = report
    page = _parse(out / "report.html")
    assert page.errors == [] and page.stack == [] and page.scripts == 0 and page.links == []
    (img,) = page.images
    prefix = "data:image/png;base64,"
    data = base64.b64decode(img["src"][len(prefix) :], validate=True)
    assert data == (out / "solved_curve.png").read_bytes()
    with Image.open(io.BytesIO(data)) as im:
        assert im.format == "PNG" and im.size[0] > 500
        assert np.unique(np.asarray(im.convert("L"))).size > 10
    rows = page.rows
    point_rows = [r for r in rows if r and r[0] in POINTS]
    assert [r[:5] for r in point_rows] == [
        ["threshold-2.0", "2", "2", "0", "2/2"],
        ["threshold-1e-09", "2", "2", "0", "0/2"],
    ]
    assert point_rows[0][5:10] == ["2", "2", "2", "2", "2"] and point_rows[0][10] == "0/2"
    seed_rows = [r for r in rows if r and r[0] in ("0", "1") and r[1] == "done"]
    assert len(seed_rows) == 4  # one table per grid point, a row per seed
    assert [r[3] for r in seed_rows] == ["2", "2", "", ""]  # the first successful trial


def test_report_renders_in_headless_chromium(report, tmp_path):
    from tests.cli.test_report import REQUIRE_CHROMIUM, _chromium, render_page

    _, out = report
    browser = _chromium()
    if browser is None:
        assert not REQUIRE_CHROMIUM, "PILCO_REQUIRE_CHROMIUM=1 but no chromium on PATH"
        warnings.warn(
            "no Chromium on PATH: the sweep report was only validated as HTML "
            "(test_report_page_has_the_curve_and_the_tables); install it to render it",
            stacklevel=1,
        )
        return
    grey = render_page(browser, out / "report.html", tmp_path, (1280, 1600))
    assert grey.std() > 10 and (grey < 128).mean() > 0.01


def _baseline(path, **changes):
    """A baseline file of the pendulum (the sweep's system): seeds 0 and 2 solved after 300
    and 500 s, seed 1 not within its 10000 steps."""
    doc = {
        "format": "pilco-model-free-baseline",
        "format_version": 1,
        "method": "SAC (test)",
        "config": str(PENDULUM),
        "overrides": [],
        "system": "pendulum",
        "dt": 0.1,
        "horizon": 3.0,
        "max_steps": 10000,
        "eval_every": 1000,
        "eval_episodes": 5,
        "need": 4,
        "seeds": [
            {"seed": 0, "steps": 3000, "interaction_s": 300.0, "wall_s": 10.0, "evals": []},
            {"seed": 1, "steps": None, "interaction_s": None, "wall_s": 30.0, "evals": []},
            {"seed": 2, "steps": 5000, "interaction_s": 500.0, "wall_s": 20.0, "evals": []},
        ],
    }
    doc.update(changes)
    path.write_text(json.dumps(doc))
    return path


def test_report_with_a_model_free_baseline(cli, reference, tmp_path):
    """--baseline: the baseline's figures and its ratio to each grid point in summary.json, its
    table on the page, its line on the curve (a log time axis)."""
    from tests.cli.test_report import _parse

    ref, _ = reference
    out = tmp_path / "S"
    shutil.copytree(ref, out)
    plain = ok(cli("sweep-report", out))
    curve_plain = (out / "solved_curve.png").read_bytes()
    result = ok(cli("sweep-report", out, "--baseline", _baseline(tmp_path / "sac.json")))
    assert result.stdout.splitlines()[:2] == plain.stdout.splitlines()[:2]
    assert "SAC (test): 2/3 seed(s) solved, median 400 s of interaction" in result.stdout
    (b,) = json.loads((out / "summary.json").read_text())["baselines"]
    assert (b["method"], b["runs"], b["successes"], b["seeds"]) == ("SAC (test)", 3, 2, [0, 1, 2])
    assert b["interaction_s"] == {
        "median": 400.0,
        "q1": 350.0,
        "q3": 450.0,
        "best": 300.0,
        "worst": 500.0,
    }
    assert b["wall_s_median"] == 20.0 and b["budget_s"] == 1000.0
    # the grid point solved after 2 s, the other never
    assert b["ratio_to_points"] == {"threshold-2.0": 200.0, "threshold-1e-09": None}
    assert b["curve"] == {"interaction_s": [300.0, 500.0], "fraction_solved": [1 / 3, 2 / 3]}
    assert (out / "solved_curve.png").read_bytes() != curve_plain
    page = _parse(out / "report.html")
    assert page.errors == [] and page.stack == []
    (row,) = [r for r in page.rows if r and r[0] == "SAC (test)"]
    assert row == ["SAC (test)", "sac.json", "3", "3", "2/3", "400", "300", "500", "20", "200×", ""]
    # a baseline faster than a grid point: its ratio below 1 is still shown
    fast = [{"seed": 0, "steps": 10, "interaction_s": 1.0, "wall_s": 1.0, "evals": []}]
    ok(cli("sweep-report", out, "--baseline", _baseline(tmp_path / "fast.json", seeds=fast)))
    (row,) = [r for r in _parse(out / "report.html").rows if r and r[0] == "SAC (test)"]
    assert row[-2:] == ["0.5×", ""]


def test_report_refuses_a_bad_baseline(cli, reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "S"
    shutil.copytree(ref, out)
    ok(cli("sweep-report", out))
    before = {f.name: f.read_bytes() for f in out.iterdir() if f.is_file()}
    bad = tmp_path / "bad.json"
    cases = [
        (tmp_path / "none.json", "no such file"),
        (bad, "cannot be read as JSON"),
        (_baseline(tmp_path / "other.json", format="something"), "not a model-free baseline"),
        (_baseline(tmp_path / "v2.json", format_version=2), "format version 2"),
        (_baseline(tmp_path / "seeds.json", seeds=[]), "seeds: List should have at least 1"),
        (_baseline(tmp_path / "neg.json", dt=-1.0), "dt: Input should be greater than 0"),
        (
            _baseline(tmp_path / "cp.json", system="cartpole"),
            "its system cartpole (dt 0.1 s) is not the sweep's pendulum (dt 0.1 s)",
        ),
        (_baseline(tmp_path / "dt.json", dt=0.05), "(dt 0.05 s) is not the sweep's pendulum"),
    ]
    bad.write_text("{")
    for path, needle in cases:
        err = user_error(cli("sweep-report", out, "--baseline", path), needle)
        assert err.count("\n") == 1 and f"--baseline {path}" in err
    # nothing of the report was rewritten
    assert {f.name: f.read_bytes() for f in out.iterdir() if f.is_file()} == before


def test_report_errors(cli, tmp_path, reference):
    user_error(cli("sweep-report", tmp_path), "is not a sweep directory")
    ref, _ = reference
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    ledger = load_sweep(ref)
    for r in ledger.runs:
        r.state = "pending"
    save_sweep(fresh, ledger)
    user_error(cli("sweep-report", fresh), "no run of the sweep has started yet")


# ----------------------------------------------------------------------------- parsing


def test_seeds_grid_values_and_slugs():
    from pilco_cli.sweep import grid_points, parse_grid, parse_seeds, point_items, point_slug

    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("5") == [5]
    assert parse_seeds("0-1, 7 ,10-11") == [0, 1, 7, 10, 11]
    grid = parse_grid(["system.init_std=[0.1, 0.1],[0.2,0.2]", "model.propagation=mean,'a,b'"], [])
    assert grid[0].values == [[0.1, 0.1], [0.2, 0.2]] and grid[1].values == ["mean", "a,b"]
    points = grid_points(grid)
    assert len(points) == 4 and points[1] == {
        "system.init_std": [0.1, 0.1],
        "model.propagation": "a,b",
    }
    assert point_items(points[0]) == ["system.init_std=[0.1, 0.1]", 'model.propagation="mean"']
    assert point_slug(points[0]) == "init_std-0.1-0.1_propagation-mean"
    # a value whose characters are replaced gets a hash, so distinct points stay distinct
    odd = [point_slug({"k.v": "a/b"}), point_slug({"k.v": "a b"})]
    assert odd[0].startswith("v-a-b-") and odd[0] != odd[1]
    assert point_slug({}) == "base"
    assert parse_grid(["model.propagation=mean"], []) == [
        grid[1].__class__(key="model.propagation", values=["mean"])
    ]


def test_a_joint_grid_axis_sets_its_keys_together():
    """``a+b=[x1, y1],[x2, y2]``: one axis, each point sets both keys; crossed with the others."""
    from pilco_cli.sweep import axis_keys, grid_points, parse_grid, point_items, point_slug

    grid = parse_grid(
        [
            "model.propagation=moment_matching,mean",
            "system.horizon + optimizer.restarts=[2.5, 0],[4.0, 1]",
        ],
        ["optimizer.init_std_scale=1.0"],
    )
    assert [a.key for a in grid] == ["model.propagation", "system.horizon+optimizer.restarts"]
    assert axis_keys(grid[1]) == ["system.horizon", "optimizer.restarts"]
    assert grid[1].values == [[2.5, 0], [4.0, 1]]
    points = grid_points(grid)
    assert points == [
        {"model.propagation": p, "system.horizon": h, "optimizer.restarts": r}
        for p in ("moment_matching", "mean")
        for h, r in ((2.5, 0), (4.0, 1))
    ]
    assert point_items(points[1]) == [
        'model.propagation="moment_matching"',
        "system.horizon=4.0",
        "optimizer.restarts=1",
    ]
    assert point_slug(points[1]) == "propagation-moment_matching_horizon-4.0_restarts-1"
    assert len({point_slug(p) for p in points}) == 4


def test_grid_values_with_inline_tables_are_set_as_tables():
    """A list of inline tables (``safety.random_feedback``) in a grid point goes to the run's
    ``--set`` as TOML tables, which read back as the same value (not as a string)."""
    from pilco_cli.config import parse_override
    from pilco_cli.sweep import grid_points, parse_grid, point_items

    feedback = '[{state = "x", gain = 20.0}, {state = "x_dot", gain = 5.0}]'
    grid = parse_grid(
        [f"safety.random_feedback+loop.initial_random_trials=[{feedback}, 1],[[], 4]"], []
    )
    for point in grid_points(grid):
        items = point_items(point)
        assert dict(parse_override(item) for item in items) == {
            tuple(k.split(".")): v for k, v in point.items()
        }
    assert point_items(grid_points(grid)[0])[0] == f"safety.random_feedback={feedback}"
