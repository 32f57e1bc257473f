"""`pilco run`: the loop end to end, stopping rules, and resuming after kill -9 at several points.

The kill test runs ``pilco run`` in subprocesses through :data:`DRIVER`, which pauses the
process at a chosen point (inside the policy optimisation, inside the GP training, or while a
trial file is being written, before the MCAP writer finishes it) and tells the test; the test
then kills it with SIGKILL and carries on from there with the next process. The final
artifacts must equal those of an uninterrupted run with the same seed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pilco_cli.artifacts import load_model, load_policy, load_prediction, load_rollout
from pilco_cli.lock import LOCK_FILE
from pilco_cli.rundir import Ledger, RunDir, TrialRecord, now
from pilco_cli.stages.run import _start_line
from pilco_cli.trials import read_trial
from tests.cli.conftest import PENDULUM, user_error

TINY = (
    "system.horizon=1.0",
    "model.restarts=0",
    "model.max_iter=20",
    "policy.n_basis=5",
    "optimizer.max_iter=5",
    "loop.iterations=2",
)

#: ``python -c DRIVER ARGS...`` runs ``pilco ARGS...`` and, at the PAUSE_AT-th event of the
#: kind PAUSE_ON (``eval``: an evaluation of J and dJ/dθ; ``fit``: one output's GP training;
#: ``trial``: a trial file about to be finished), writes its pid to PAUSE_MARKER and sleeps.
DRIVER = r"""
import os, signal, sys, time
from pathlib import Path

# Ctrl-C as in a terminal's foreground process, even where the test runner was started
# with SIGINT ignored (a shell's `cmd &` without job control does that, and children inherit it)
signal.signal(signal.SIGINT, signal.default_int_handler)

marker, what = Path(os.environ["PAUSE_MARKER"]), os.environ["PAUSE_ON"]
n = int(os.environ["PAUSE_AT"])
count = [0]


def pause():
    count[0] += 1
    if count[0] == n:
        tmp = marker.with_name(marker.name + ".tmp")  # renamed: never seen empty
        tmp.write_text(str(os.getpid()))
        os.replace(tmp, marker)
        time.sleep(120)


if what == "eval":
    import core.learn

    real_predict = core.learn.PolicyProblem.predict

    def predict(self, policy, *, grad=False):
        if grad:
            pause()
        return real_predict(self, policy, grad=grad)

    core.learn.PolicyProblem.predict = predict
elif what == "fit":
    import pilco_cli.stages.fit as fit

    real_fit = fit.gp_fit

    def gp_fit(*args, **kwargs):
        pause()
        return real_fit(*args, **kwargs)

    fit.gp_fit = gp_fit
elif what == "trial":
    import pilco_cli.trials as trials

    class Writer(trials.Writer):
        def finish(self):
            pause()
            super().finish()

    trials.Writer = Writer

from pilco_cli.app import main

sys.argv = ["pilco", *sys.argv[1:]]
main()
"""


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def tiny(*extra):
    out = []
    for item in (*TINY, *extra):
        out += ["--set", item]
    return out


def test_a_run_resumed_by_other_code_says_so(cli, tmp_path):
    """Stages done by another version of the code: the call that makes the rest says so on
    stderr, once; each stage it runs records this code."""
    from pilco_cli import __code_id__

    run = tmp_path / "R"
    first = ok(cli("run", PENDULUM, "--run", run, *tiny(), "--iterations", "1"))
    assert "note:" not in first
    rd = RunDir.open(run)
    rd.ledger.iterations[1].stages["fit"].code = "0123456789abcdef"
    rd.save_ledger()
    result = cli("run", run, "--iterations", "2")
    ok(result)
    (note,) = [x for x in result.stderr.splitlines() if x.startswith("note: ")]
    assert note == (
        f"note: {run}: stages done so far were made by other code (0123456789abcdef); this "
        f"pilco is {__code_id__} and makes the rest (`pilco status {run}` shows each stage's)"
    )
    ledger = RunDir.open(run).ledger
    assert {r.code for r in ledger.iterations[2].stages.values()} == {__code_id__}


def test_run_end_to_end_and_again(cli, tmp_path):
    run = tmp_path / "R"
    out = ok(cli("run", PENDULUM, "--run", run, *tiny()))
    lines = out.splitlines()
    assert lines[0].startswith(f"initialised {run} from")
    assert f"{run}: 1 random trial(s), 1.0 s of interaction; learning for at most 2" in out
    head = next(i for i, line in enumerate(lines) if line.split()[:1] == ["iteration"])
    assert lines[head].split() == [
        "iteration",
        "trials",
        "interaction",
        "s",
        "GP",
        "NLL",
        "predicted",
        "J",
        "trial",
        "cost",
        "success",
        "wall",
        "s",
    ]
    rows = [line.split() for line in lines[head + 1 : head + 3]]
    ledger = RunDir.open(run).ledger
    for it, row in zip((1, 2), rows, strict=True):
        figs = ledger.iterations[it].figures
        trial = ledger.trials[it]
        assert row[:3] == [str(it), str(it + 1), f"{it + 1:.1f}"]
        assert row[3] == f"{figs['train_nll']:.4g}" and row[4] == f"{figs['J']:.4g}"
        assert row[5] == f"{trial.figures['cost_sum']:.4g}"
        assert row[6] == ("yes" if trial.figures["success"] else "no")
        assert all(ledger.iterations[it].stages[s].state == "done" for s in ("fit", "optimize"))
        assert ledger.iterations[it].stages["rollout"].state == "done"
    assert "stopped after 2 iteration(s) without 3 successful trial(s) in a row" in out
    assert [(t.source, t.iteration) for t in ledger.trials] == [
        ("random", None),
        ("policy", 1),
        ("policy", 2),
    ]
    assert "fitting" not in out and "optimising" not in out  # the stages' output is hidden
    # again: finished
    out = ok(cli("run", run))
    assert "the run has already finished: all 2 iteration(s) are done" in out
    assert out.count("\n") == 4  # header, two rows, the message
    # one more iteration continues from where it stopped
    before = (run / "iter-001" / "policy.npz").read_bytes()
    out = ok(cli("run", run, "--iterations", 3, "--verbose"))
    assert (
        f"{run}: 1 random trial(s) (1.0 s), 2 policy trial(s) (2.0 s), 3.0 s of interaction in "
        "all; learning for at most 3" in out
    )
    assert "iteration 3: fitting" in out and "iteration 1: iter-001/model.npz is up to date" in out
    assert (run / "iter-001" / "policy.npz").read_bytes() == before
    assert len(RunDir.open(run).ledger.trials) == 4
    # the same config again initialises nothing
    out = ok(cli("run", PENDULUM, "--run", run, *tiny(), "-n", 3))
    assert "already initialised" in out and "already finished" in out


def test_the_start_line_counts_each_source_of_trials_apart(tmp_path):
    ledger = Ledger(created=now(), config_hash="0" * 64, seed=0, versions={})
    sources = [("random", None), ("random", None), ("policy", 1), ("imported", None)]
    for k, (source, iteration) in enumerate(sources):
        ledger.trials.append(
            TrialRecord(
                index=k,
                file=f"trials/trial-{k:03d}.mcap",
                source=source,
                iteration=iteration,
                steps=10 * (k + 1),
                recorded=now(),
            )
        )
    goal = "learning for at most 5 iteration(s), until 3 trial(s) in a row succeed"
    line = _start_line(tmp_path, ledger, 0.1, goal)
    assert line == (
        f"{tmp_path}: 2 random trial(s) (3.0 s), 1 policy trial(s) (3.0 s), 1 imported trial(s) "
        "(4.0 s), 10.0 s of interaction in all; learning for at most 5 iteration(s), until 3 "
        "trial(s) in a row succeed"
    )
    del ledger.trials[2:]
    assert _start_line(tmp_path, ledger, 0.1, goal).startswith(
        f"{tmp_path}: 2 random trial(s), 3.0 s of interaction; learning"
    )


def test_run_stops_when_the_last_trials_succeed(cli, tmp_path):
    """With a threshold above every saturating cost each trial succeeds: one iteration."""
    run = tmp_path / "R"
    sets = tiny("loop.success.threshold=1.01", "loop.success.consecutive=1")
    out = ok(cli("run", PENDULUM, "--run", run, *sets, "--iterations", 5))
    assert "solved: the last 1 trial(s) succeeded; 2 trials" in out
    ledger = RunDir.open(run).ledger
    assert sorted(ledger.iterations) == [1] and ledger.trials[-1].figures["success"] is True
    # solved: without --iterations (or with one not beyond its last iteration) it stops there
    for args in ((), ("-n", 1)):
        out = ok(cli("run", run, *args))
        assert (
            f"{run}: the run has already finished: it was solved at iteration 1: the last 1 "
            f"trial(s) succeeded; nothing to do; `pilco run {run} --iterations 2` (or more) "
            "continues learning"
        ) in out
    assert sorted(RunDir.open(run).ledger.iterations) == [1]


def test_an_explicit_larger_iterations_continues_a_solved_run(cli, tmp_path):
    run = tmp_path / "R"
    sets = tiny("loop.success.threshold=1.01", "loop.success.consecutive=1")
    ok(cli("run", PENDULUM, "--run", run, *sets, "--iterations", 5))  # solved at iteration 1
    out = ok(cli("run", run, "--iterations", 3))
    assert (
        f"{run}: the run was solved at iteration 1; continuing to iteration 3 as asked "
        "(--iterations 3), without the success stop"
    ) in out
    assert "s of interaction in all; learning to iteration 3\n" in out
    lines = out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.split()[:1] == ["iteration"])
    assert [line.split()[:2] for line in lines[head + 1 : head + 4]] == [
        ["1", "2"],
        ["2", "3"],
        ["3", "4"],
    ]
    assert (
        f"{run}: continued to iteration 3 as asked (solved at iteration 1); the last 3 trial(s) "
        "in a row succeeded; 4 trials"
    ) in out
    ledger = RunDir.open(run).ledger
    assert sorted(ledger.iterations) == [1, 2, 3]
    assert [(t.source, t.iteration) for t in ledger.trials][1:] == [
        ("policy", 1),
        ("policy", 2),
        ("policy", 3),
    ]
    rec = ledger.stages["run"]
    assert rec.state == "done" and rec.figures == {"iterations": 3, "continue_to": 3}
    # done (and still solved): the same command again has nothing to do
    for args in (("-n", 3), ()):
        out = ok(cli("run", run, *args))
        assert "already finished: it was solved at iteration 1" in out
        assert f"`pilco run {run} --iterations 4` (or more) continues learning" in out
    assert sorted(RunDir.open(run).ledger.iterations) == [1, 2, 3]


def test_a_call_killed_after_its_solving_trial_stops_there_when_started_again(cli, tmp_path):
    """Started again with the same --iterations, a call that solved the run and was killed
    before it returned does what it would have done: stop, not continue past the solve."""
    run = tmp_path / "R"
    sets = tiny("loop.success.threshold=1.01", "loop.success.consecutive=1")
    ok(cli("run", PENDULUM, "--run", run, *sets, "--iterations", 5))
    rd = RunDir.open(run)
    assert rd.ledger.stages["run"].figures == {"iterations": 5, "continue_to": 0}
    rd.ledger.stages["run"].state = "running"  # what a kill after the last rollout leaves
    rd.save_ledger()
    out = ok(cli("run", run, "--iterations", 5))
    assert "the run has already finished: it was solved at iteration 1" in out
    ledger = RunDir.open(run).ledger
    assert sorted(ledger.iterations) == [1] and ledger.stages["run"].state == "done"
    # now a new call: the same --iterations continues
    assert "continuing to iteration 5 as asked" in ok(cli("run", run, "--iterations", 5))
    assert sorted(RunDir.open(run).ledger.iterations) == [1, 2, 3, 4, 5]


def test_run_user_errors(cli, tmp_path):
    user_error(cli("run", tmp_path / "none.toml"), "none.toml not found")
    run = tmp_path / "R"
    ok(cli("run", PENDULUM, "--run", run, *tiny("loop.iterations=0")))
    assert len(RunDir.open(run).ledger.trials) == 1 and not list(run.glob("iter-*"))
    user_error(cli("run", run, "--seed", 3), "a run with seed 0; --seed 3 only applies")
    user_error(cli("run", run, "--set", "model.restarts=1"), "--set only applies")
    user_error(cli("run", run, "--run", tmp_path / "other"), "--run only names the directory")
    user_error(cli("run", tmp_path), "is not a run directory")
    user_error(
        cli("run", PENDULUM, "--run", run, "--set", "model.restarts=3"),
        "already holds a run with a different config",
    )


# ----------------------------------------------------------------------------- kill -9


def env(**extra):
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", **extra}


def killed_at(tmp_path, args, on, at, sig=signal.SIGKILL, driver=DRIVER):
    """Run ``pilco ARGS`` until it pauses at the ``at``-th ``on`` event, then send it ``sig``.

    ``driver`` is :data:`DRIVER` or an extension of it with more pause points. Returns the
    pid, the exit status and stderr.
    """
    marker = tmp_path / "paused"
    marker.unlink(missing_ok=True)
    p = subprocess.Popen(
        [sys.executable, "-c", driver, *map(str, args)],
        env=env(PAUSE_MARKER=str(marker), PAUSE_ON=on, PAUSE_AT=str(at)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not marker.exists():
        if p.poll() is not None:
            out, err = p.communicate()
            pytest.fail(f"pilco {args} ended (rc {p.returncode}) before pausing:\n{out}\n{err}")
        assert time.monotonic() < deadline, "the process did not reach its pause"
        time.sleep(0.01)
    assert marker.read_text() == str(p.pid)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    if sig == signal.SIGKILL:
        assert p.returncode == -signal.SIGKILL
    return p.pid, p.returncode, err


def check_intact(run):
    """Every artifact under its final name is complete; partial files only under temp names."""
    ledger = RunDir.open(run).ledger  # run.json itself loads
    for rec in ledger.trials:
        read_trial(run / rec.file)
    for d in sorted(run.glob("iter-*")):
        for loader, name in (
            (load_model, "model.npz"),
            (load_policy, "policy.npz"),
            (load_prediction, "prediction.npz"),
            (load_rollout, "rollout.npz"),
        ):
            if (d / name).exists() or (d / name).with_suffix(".json").exists():
                loader(d / name)
        if (d / "optimize.jsonl").exists():
            [json.loads(line) for line in (d / "optimize.jsonl").read_text().splitlines()]
    return ledger


def npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def stage_state(ledger, it, stage):
    rec = ledger.iterations.get(it)
    return rec.stages[stage].state if rec is not None and stage in rec.stages else None


def assert_same_run(run, ref, iterations):
    """``run`` and ``ref`` hold the same trials, iteration artifacts and stage figures."""
    a, b = check_intact(run), check_intact(ref)
    assert [(t.index, t.file, t.source, t.iteration, t.figures) for t in a.trials] == [
        (t.index, t.file, t.source, t.iteration, t.figures) for t in b.trials
    ]
    for rec in a.trials:
        ta, tb = read_trial(run / rec.file), read_trial(ref / rec.file)
        assert np.array_equal(ta.states, tb.states) and np.array_equal(ta.controls, tb.controls)
    assert sorted(a.iterations) == sorted(b.iterations) == list(iterations)
    for it in iterations:
        for name in ("model.npz", "policy.npz", "prediction.npz", "rollout.npz"):
            x, y = npz(run / f"iter-00{it}" / name), npz(ref / f"iter-00{it}" / name)
            assert x.keys() == y.keys()
            for k in x:
                if x[k].dtype.kind == "f":
                    assert np.max(np.abs(x[k] - y[k]), initial=0.0) <= 1e-12, (it, name, k)
                else:
                    assert np.array_equal(x[k], y[k])
        for stage in ("fit", "optimize", "rollout"):
            assert stage_state(a, it, stage) == "done"
            fa = {k: v for k, v in a.iterations[it].stages[stage].figures.items() if k != "seconds"}
            fb = {k: v for k, v in b.iterations[it].stages[stage].figures.items() if k != "seconds"}
            assert fa == fb, (it, stage)


def test_kill_and_resume_gives_the_uninterrupted_result(cli, tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "K"
    ok(cli("run", PENDULUM, "--run", ref, *tiny()))
    first = ["run", PENDULUM, "--run", run, *tiny()]
    # 1) while the random trial's file is being written
    killed_at(tmp_path, first, "trial", 1)
    ledger = check_intact(run)
    assert ledger.trials == [] and ledger.stages["collect"].state == "running"
    assert list((run / "trials").glob(".trial-000.mcap.*.tmp"))  # the half-written file
    assert not (run / "trials" / "trial-000.mcap").exists()
    # 2) inside the first policy optimisation (its 3rd evaluation)
    pid, _, _ = killed_at(tmp_path, ["run", run], "eval", 3)
    ledger = check_intact(run)
    assert stage_state(ledger, 1, "fit") == "done"
    assert stage_state(ledger, 1, "optimize") == "running"
    partial = run / "iter-001" / f"optimize.jsonl.{pid}.partial"  # the killed writer's
    assert len(partial.read_text().splitlines()) == 2
    assert not (run / "iter-001" / "policy.npz").exists()
    assert (run / LOCK_FILE).read_text().strip() == str(pid)
    # 3) while the rollout trial of iteration 1 is being written
    killed_at(tmp_path, ["run", run], "trial", 1)
    ledger = check_intact(run)
    assert stage_state(ledger, 1, "optimize") == "done"
    assert stage_state(ledger, 1, "rollout") == "running" and len(ledger.trials) == 1
    assert not (run / "trials" / "trial-001.mcap").exists()
    # 4) inside the GP training of iteration 2 (its 2nd output)
    killed_at(tmp_path, ["run", run], "fit", 2)
    ledger = check_intact(run)
    assert stage_state(ledger, 1, "rollout") == "done" and len(ledger.trials) == 2
    assert stage_state(ledger, 2, "fit") == "running"
    # 5) inside the second policy optimisation
    pid, _, _ = killed_at(tmp_path, ["run", run], "eval", 4)
    ledger = check_intact(run)
    assert stage_state(ledger, 2, "optimize") == "running"
    # 6) to the end, in one more process
    r = subprocess.run(
        [sys.executable, "-c", DRIVER, "run", str(run)],
        env=env(PAUSE_MARKER=str(tmp_path / "never"), PAUSE_ON="none", PAUSE_AT="0"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert f"took over the stale lock of process {pid} (no longer running)" in r.stderr
    assert (
        "removed 1 partial file(s) of an interrupted process: iter-002/optimize.jsonl" in r.stderr
    )
    assert "stopped after 2 iteration(s)" in r.stdout
    # the same artifacts as the uninterrupted run
    assert_same_run(run, ref, (1, 2))
    assert not list(run.rglob("*.tmp")) and not list(run.rglob("*.partial"))


def test_ctrl_c_inside_optimisation_in_a_real_process(cli, tmp_path):
    """SIGINT (what Ctrl-C sends) while optimising: exit 130, stage pending, nothing kept."""
    run = tmp_path / "R"
    ok(cli("run", PENDULUM, "--run", run, *tiny(), "--iterations", 0))  # the random trial
    ok(cli("fit", run))
    _, rc, err = killed_at(tmp_path, ["optimize", run], "eval", 3, sig=signal.SIGINT)
    assert rc == 130, err
    assert "interrupted: the optimize stage of iteration 1 is left incomplete" in err
    assert "Traceback" not in err
    assert RunDir.open(run).ledger.iterations[1].stages["optimize"].state == "pending"
    assert sorted(p.name for p in (run / "iter-001").iterdir()) == ["model.json", "model.npz"]
    assert (run / LOCK_FILE).read_text() == ""  # released on the way out


def test_a_killed_continuation_of_a_solved_run_resumes_to_the_same_result(cli, tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "K"
    sets = tiny("loop.success.threshold=1.01", "loop.success.consecutive=1")
    for r in (ref, run):
        ok(cli("run", PENDULUM, "--run", r, *sets, "--iterations", 5))  # solved at iteration 1
    ok(cli("run", ref, "--iterations", 3))
    # killed inside the optimisation of iteration 2 (the continuation's first evaluation)
    killed_at(tmp_path, ["run", run, "--iterations", 3], "eval", 1)
    ledger = check_intact(run)
    assert stage_state(ledger, 2, "optimize") == "running"
    assert ledger.stages["run"].state == "running"
    assert ledger.stages["run"].figures == {"iterations": 3, "continue_to": 3}
    # without --iterations it does not go on by itself, and says how
    out = ok(cli("run", run))
    assert "already finished: it was solved at iteration 1" in out
    assert (
        f"the interrupted call that was continuing it goes on with `pilco run {run} --iterations 3`"
    ) in out
    # started again as asked: it goes on to iteration 3, as the uninterrupted call did
    out = ok(cli("run", run, "--iterations", 3))
    assert "continued to iteration 3 as asked (solved at iteration 1)" in out
    assert_same_run(run, ref, (1, 2, 3))
    assert RunDir.open(run).ledger.stages["run"].state == "done"


def test_a_table_line_without_a_model_nll_shows_a_dash():
    """A BNN run's iterations have no GP NLL: the table prints "-", not "nan"."""
    from pilco_cli.stages.run import COLUMNS, IterationRow

    kw = dict(
        iteration=2,
        trials=3,
        interaction_s=12.0,
        predicted_J=4.5,
        trial_cost=5.25,
        success=False,
        wall_s=1.5,
    )
    gp = IterationRow(train_nll=-123.456, **kw).line().split()
    bnn = IterationRow(train_nll=float("nan"), **kw).line().split()
    assert len(gp) == len(bnn) == len(COLUMNS)
    assert gp[3] == "-123.5" and bnn[3] == "-" and "nan" not in " ".join(bnn)
    assert gp[:3] + gp[4:] == bnn[:3] + bnn[4:]
