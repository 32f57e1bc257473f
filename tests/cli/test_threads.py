"""--threads of `pilco optimize` and `pilco run` (and PILCO_THREADS): validation, same results."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.parallel import default_threads
from pilco_cli.errors import UserError
from pilco_cli.resources import (
    AUTO_MIN_SUPPORT,
    MAX_THREADS,
    auto_jobs,
    auto_threads,
    optimize_estimate,
    parse_threads,
)
from tests.cli.conftest import PYTHON_SYSTEM, user_error
from tests.cli.test_resources import ok, pendulum_run

BAD = ("0", "-1", "two", "1.5", "", str(MAX_THREADS + 1))


def test_parse_threads():
    assert parse_threads("1") == 1 and parse_threads(" 3 ") == 3
    assert parse_threads("all") == parse_threads("ALL") == default_threads() >= 1
    assert parse_threads(None) is None and parse_threads("auto") is None  # auto_threads decides
    for bad in BAD:
        with pytest.raises(UserError, match="--threads"):
            parse_threads(bad)


def test_auto_threads_use_every_core_only_for_large_models():
    assert auto_threads(None, AUTO_MIN_SUPPORT - 1) == 1
    assert auto_threads(None, AUTO_MIN_SUPPORT) == default_threads()
    assert auto_threads(None, 10**6) == default_threads()
    for given in (1, 2, 3):  # a given number is kept, whatever the size
        assert auto_threads(given, 10) == auto_threads(given, 10**6, 4, 2) == given


def test_auto_threads_leave_the_cores_to_the_processes_of_the_optimisations(monkeypatch):
    """Processes first: with a restart and --jobs unset, each optimisation gets a core."""
    monkeypatch.setattr("core.parallel.default_threads", lambda: 4)
    n = AUTO_MIN_SUPPORT
    assert auto_threads(None, n, 1) == 4
    assert auto_threads(None, n, 2) == 2 and auto_jobs(None, 2, 2) == 2
    assert auto_threads(None, n, 3) == 1 and auto_jobs(None, 3, 1) == 3
    assert auto_threads(None, n, 9) == 1 and auto_jobs(None, 9, 1) == 4
    assert auto_threads(None, n, 2, jobs=1) == 4 and auto_jobs(1, 2, 4) == 1  # --jobs 1
    assert auto_threads(None, n, 1, jobs=3) == 1  # --jobs 3 (of one optimisation)
    assert auto_threads(None, n - 1, 1) == 1  # small: one thread whatever the cores


def test_optimize_without_threads_chooses_by_the_model_size(cli, write, tmp_path, monkeypatch):
    """Unset (or auto): one thread for a small model, every core from AUTO_MIN_SUPPORT on."""
    run = pendulum_run(cli, write, tmp_path, 10, 1, "optimizer.max_iter=1", "optimizer.max_evals=2")
    ok(cli("fit", run, "--max-memory", "none"))
    monkeypatch.delenv("PILCO_THREADS", raising=False)
    for args in ((), ("--threads", "auto")):
        result = cli("optimize", run, "--force", "--max-memory", "none", *args)
        ok(result)
        assert "restart(s), 1 thread(s)" in result.stderr
    monkeypatch.setattr("pilco_cli.resources.AUTO_MIN_SUPPORT", 5)  # the model's n = 9 or 10
    result = cli("optimize", run, "--force", "--max-memory", "none")
    ok(result)
    assert f"restart(s), {default_threads()} thread(s)" in result.stderr


@pytest.mark.parametrize("option, noun", [("--threads", "threads"), ("--jobs", "processes")])
def test_bad_threads_and_jobs_values_are_one_error_line(cli, write, tmp_path, option, noun):
    run = pendulum_run(cli, write, tmp_path, 10, 1)
    ok(cli("fit", run, "--max-memory", "none"))
    config = write("fake.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    for args in (("optimize", run), ("run", run), ("run", config, "--run", tmp_path / "new")):
        for bad in BAD:
            # refused as the command line is read, before anything is done
            err = user_error(cli(*args, option, bad), f"{option} {bad!r}", noun, "all")
            assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "new").exists()
    assert not (run / "iter-001" / "policy.npz").exists()


def test_the_environment_sets_the_threads(cli, write, tmp_path, monkeypatch):
    run = pendulum_run(cli, write, tmp_path, 10, 1)
    ok(cli("fit", run, "--max-memory", "none"))
    monkeypatch.setenv("PILCO_THREADS", "many")
    err = user_error(cli("optimize", run), "--threads 'many'")
    assert len(err.strip().splitlines()) == 1
    monkeypatch.setenv("PILCO_THREADS", "2")
    ok(cli("optimize", run, "--max-memory", "none"))


def test_optimize_gives_the_same_policy_for_1_2_3_threads(cli, write, tmp_path):
    """The policy, its prediction and every J of the trace are identical whatever --threads."""
    run = pendulum_run(
        cli,
        write,
        tmp_path,
        20,
        2,
        "policy.n_basis=20",  # P = 20 * 3 + 20 + 3 = 83: the chain rule is cut in two
        "cost.width=3.0",  # wide: a gradient far from the upright target
        "optimizer.max_iter=3",
        "optimizer.max_evals=8",
    )
    ok(cli("fit", run, "--max-memory", "none"))
    outputs = []
    for threads in ("1", "2", "3"):
        result = cli("optimize", run, "--force", "--threads", threads, "--max-memory", "none")
        ok(result)
        assert f"0 restart(s), {threads} thread(s)" in result.stderr  # the stage's start line
        it = run / "iter-001"
        with np.load(it / "policy.npz") as pol, np.load(it / "prediction.npz") as pred:
            arrays = {f"policy/{k}": pol[k] for k in pol.files}
            arrays |= {f"prediction/{k}": pred[k] for k in pred.files}
        trace = [json.loads(line) for line in (it / "optimize.jsonl").read_text().splitlines()]
        outputs.append((arrays, [(e["eval"], e["J"], e["grad_norm"]) for e in trace]))
    ref_arrays, ref_trace = outputs[0]
    for arrays, trace in outputs[1:]:
        assert arrays.keys() == ref_arrays.keys()
        for k in ref_arrays:
            assert np.array_equal(arrays[k], ref_arrays[k]), k
        assert trace == ref_trace and len(trace) > 1


def test_the_memory_estimate_counts_each_threads_matrices():
    kw = dict(n=400, D=4, A=1, F=1, policy_kind="rbf", n_basis=50, H=40)
    one = optimize_estimate(propagation="moment_matching", **kw).bytes
    # (up to 2 threads the model's build from model.npz, before the optimisation, dominates)
    assert optimize_estimate(propagation="moment_matching", threads=2, **kw).bytes == one
    four = optimize_estimate(propagation="moment_matching", threads=4, **kw).bytes
    assert four > one
    # the mean mode holds no iK ∘ Q: fewer n x n matrices per thread
    assert optimize_estimate(propagation="mean", threads=4, **kw).bytes < four
