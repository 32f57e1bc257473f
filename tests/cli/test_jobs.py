"""--jobs of `pilco optimize` and `pilco run` (and PILCO_JOBS): the restarts in other processes.

The optimisations of one optimize stage (the start policy's and each restart's) are
independent; with --jobs N they run in N processes. What must hold: the same policy,
prediction and trace as in one process, bit for bit; one error line for a bad value; the
memory check counting every process; and Ctrl-C leaving no process behind and the stage
pending.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time

import numpy as np
import pytest

from core.parallel import default_threads
from pilco_cli.errors import UserError
from pilco_cli.resources import MAX_THREADS, auto_jobs, parse_jobs
from pilco_cli.stages import optimize as optimize_stage
from tests.cli.conftest import PYTHON_SYSTEM, user_error
from tests.cli.test_resources import ok, pendulum_run

BAD = ("0", "-1", "two", "1.5", "", str(MAX_THREADS + 1))


def test_parse_jobs():
    assert parse_jobs("1") == 1 and parse_jobs(" 3 ") == 3
    assert parse_jobs("all") == default_threads() >= 1
    assert parse_jobs(None) is None and parse_jobs("auto") is None  # auto_jobs decides
    for bad in BAD:
        with pytest.raises(UserError, match="--jobs .*processes"):
            parse_jobs(bad)


def test_auto_jobs_is_one_process_per_optimisation_within_the_cores():
    cores = default_threads()
    assert auto_jobs(None, 1, 1) == 1  # no restart: nothing to share out
    assert auto_jobs(None, 2, 1) == min(cores, 2)
    assert auto_jobs(None, 100, 1) == cores
    assert auto_jobs(None, 100, cores) == 1  # the threads already take every core
    assert auto_jobs(4, 2, 1) == 2 and auto_jobs(1, 5, 1) == 1  # never more than optimisations


def _outputs(run):
    it = run / "iter-001"
    with np.load(it / "policy.npz") as pol, np.load(it / "prediction.npz") as pred:
        arrays = {f"policy/{k}": pol[k] for k in pol.files}
        arrays |= {f"prediction/{k}": pred[k] for k in pred.files}
    trace = [json.loads(line) for line in (it / "optimize.jsonl").read_text().splitlines()]
    doc = json.loads((it / "policy.json").read_text())
    return arrays, [(e["eval"], e["start"], e["J"], e["grad_norm"]) for e in trace], doc


@pytest.fixture
def restart_run(cli, write, tmp_path):
    """A fitted fake-pendulum run whose optimize stage runs the start and 2 restarts."""
    run = pendulum_run(
        cli,
        write,
        tmp_path,
        20,
        2,
        "policy.n_basis=10",
        "cost.width=3.0",  # wide: a gradient far from the upright target
        "optimizer.max_iter=4",
        "optimizer.max_evals=10",
        "optimizer.restarts=2",
    )
    ok(cli("fit", run, "--max-memory", "none"))
    return run


def test_optimize_gives_the_same_policy_and_trace_for_1_2_3_processes(cli, restart_run):
    outputs = []
    for jobs in ("1", "2", "3"):
        result = cli("optimize", restart_run, "--force", "--jobs", jobs, "--max-memory", "none")
        ok(result)
        assert f"2 restart(s), 1 thread(s), {jobs} process(es)" in result.stderr
        if jobs != "1":
            assert f"in parallel on {jobs} processes" in result.stdout
        outputs.append(_outputs(restart_run))
    ref_arrays, ref_trace, ref_doc = outputs[0]
    assert {start for _, start, _, _ in ref_trace} == {0, 1, 2}
    for arrays, trace, doc in outputs[1:]:
        assert arrays.keys() == ref_arrays.keys()
        for k in ref_arrays:
            assert np.array_equal(arrays[k], ref_arrays[k]), k
        # every evaluation of every start, in the same order, with the same J and gradient
        assert trace == ref_trace
        for key in ("J0", "J", "n_evals", "message"):
            assert doc[key] == ref_doc[key], key
        assert doc["optimizer"]["restart_J"] == ref_doc["optimizer"]["restart_J"]


def test_pilco_run_passes_the_jobs_on(cli, write, tmp_path, monkeypatch):
    """`pilco run --jobs 2` (and PILCO_JOBS) reach the optimize stage; unset is auto."""
    config = write("fake.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    sets = ["model.restarts=0", "model.max_iter=5", "optimizer.max_iter=1"]
    sets += ["optimizer.max_evals=3", "optimizer.restarts=1", "loop.initial_random_trials=1"]
    args = ["run", config, "--iterations", "1", "--verbose"]
    for item in sets:
        args += ["--set", item]
    result = cli(*args, "--run", tmp_path / "A", "--jobs", "2")
    ok(result)
    assert "1 restart(s), 1 thread(s), 2 process(es)" in result.stderr
    monkeypatch.setenv("PILCO_JOBS", "1")
    result = cli(*args, "--run", tmp_path / "B")
    ok(result)
    assert "1 restart(s), 1 thread(s), 1 process(es)" in result.stderr
    monkeypatch.delenv("PILCO_JOBS")
    result = cli(*args, "--run", tmp_path / "C")
    ok(result)
    assert f"1 thread(s), {min(2, default_threads())} process(es)" in result.stderr
    a, b = (tmp_path / n / "iter-001" / "policy.npz" for n in "AB")
    with np.load(a) as pa, np.load(b) as pb:
        assert all(np.array_equal(pa[k], pb[k]) for k in pa.files)


def test_the_environment_sets_the_jobs(cli, write, tmp_path, monkeypatch):
    """PILCO_JOBS is --jobs' default (bad values of either: tests/cli/test_threads.py)."""
    run = pendulum_run(cli, write, tmp_path, 10, 1)
    ok(cli("fit", run, "--max-memory", "none"))
    monkeypatch.setenv("PILCO_JOBS", "many")
    err = user_error(cli("optimize", run), "--jobs 'many'")
    assert len(err.strip().splitlines()) == 1
    assert not (run / "iter-001" / "policy.npz").exists()
    monkeypatch.setenv("PILCO_JOBS", "2")
    ok(cli("optimize", run, "--max-memory", "none"))


def test_the_memory_check_counts_every_process(cli, restart_run):
    """The estimate is per process: a limit that one process fits is refused for three."""
    before = sorted(p.name for p in (restart_run / "iter-001").iterdir())
    err = user_error(
        cli("optimize", restart_run, "--jobs", "3", "--max-memory", "1M"),
        "in each of 3 processes",
    )
    assert "nothing was done" in err
    assert sorted(p.name for p in (restart_run / "iter-001").iterdir()) == before


def _sleep(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def test_the_pool_stops_its_processes_when_left_by_an_exception():
    with pytest.raises(RuntimeError), optimize_stage._RestartPool(2) as pool:
        pending = [pool.submit(_sleep, 60.0) for _ in range(2)]
        time.sleep(0.5)
        raise RuntimeError("the stage failed")
    assert not pending[0].ready()  # terminated, not finished
    assert multiprocessing.active_children() == []
    with optimize_stage._RestartPool(1) as pool:  # a normal exit waits for the results
        res = pool.submit(_sleep, 0.1)
    assert res.get() != os.getpid()
    assert multiprocessing.active_children() == []


def test_ctrl_c_during_the_start_stops_the_restarts_and_writes_nothing(
    cli, restart_run, monkeypatch
):
    """Ctrl-C while this process optimises the start and the others the restarts."""
    real = optimize_stage.improve_policy

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optimize_stage, "improve_policy", interrupted)
    before = sorted(p.name for p in (restart_run / "iter-001").iterdir())
    result = cli("optimize", restart_run, "--jobs", "3", "--max-memory", "none")
    assert result.exit_code == 130, result.output
    assert "interrupted" in result.stderr
    assert multiprocessing.active_children() == []
    assert sorted(p.name for p in (restart_run / "iter-001").iterdir()) == before
    ledger = json.loads((restart_run / "run.json").read_text())
    assert ledger["iterations"]["1"]["stages"]["optimize"]["state"] != "done"
    # the next call redoes the stage: the same result as an uninterrupted stage
    monkeypatch.setattr(optimize_stage, "improve_policy", real)
    ok(cli("optimize", restart_run, "--jobs", "3", "--max-memory", "none"))
    arrays, trace, _ = _outputs(restart_run)
    ok(cli("optimize", restart_run, "--force", "--jobs", "1", "--max-memory", "none"))
    ref_arrays, ref_trace, _ = _outputs(restart_run)
    assert trace == ref_trace
    assert all(np.array_equal(arrays[k], ref_arrays[k]) for k in ref_arrays)
