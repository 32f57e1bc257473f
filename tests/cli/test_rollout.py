"""`pilco rollout` and `pilco collect --policy` through the CLI; the success criterion."""

from __future__ import annotations

import numpy as np
import pytest

from core.cost import embed, pendulum_tip_cost
from core.dataset import augment
from core.rollout import policy_controller, run_trial
from pilco_cli.artifacts import load_policy, load_prediction, load_rollout
from pilco_cli.build import build_cost
from pilco_cli.config import SuccessConfig
from pilco_cli.rundir import RunDir
from pilco_cli.stages.rollout import judge_trial
from pilco_cli.systems import build_system
from pilco_cli.trials import read_trial
from tests.cli.conftest import PENDULUM, user_error

FAST = (
    "system.horizon=1.0",
    "model.restarts=0",
    "model.max_iter=20",
    "policy.n_basis=5",
    "optimizer.max_iter=5",
)


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def make_run(cli, tmp_path, *sets, name="R"):
    """A pendulum run (10-step trials) with its iteration-1 policy optimised."""
    run = tmp_path / name
    args = ["init", PENDULUM, "--run", run]
    for item in (*FAST, *sets):
        args += ["--set", item]
    ok(cli(*args))
    for cmd in ("collect", "fit", "optimize"):
        ok(cli(cmd, run, *(["--random"] if cmd == "collect" else [])))
    return run


def replay(run, stage, *key):
    """The trial the run's policy of iteration 1 gives with ``rng(stage, *key)``."""
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    policy, doc = load_policy(run / "iter-001" / "policy.npz")
    controller = policy_controller(policy, np.array(doc["u_max"]), (1,))
    return run_trial(system, controller, 10, rd.rng(stage, *key))


def test_rollout_records_the_trial_its_costs_and_success(cli, tmp_path):
    run = make_run(cli, tmp_path)
    out = ok(cli("rollout", run))
    assert "iteration 1: trial 1 (trials/trial-001.mcap, policy of iteration 1): cost sum" in out
    # the trial: the deterministic policy with the system's noise from rng("rollout", 1)
    trial = read_trial(run / "trials" / "trial-001.mcap")
    states, controls = replay(run, "rollout", 1)
    assert np.array_equal(trial.states, states) and np.array_equal(trial.controls, controls)
    assert (trial.info.source, trial.info.iteration) == ("policy", 1)
    # the actual cost per step, beside the prediction
    rd = RunDir.open(run)
    config = rd.load_config()
    cost = build_cost(config, build_system(config))
    c = cost.evaluate(augment(states, (1,)))
    r, rdoc = load_rollout(run / "iter-001" / "rollout.npz")
    assert np.array_equal(r["cost"], c) and np.allclose(r["t"], 0.1 * np.arange(11))
    p, _ = load_prediction(run / "iter-001" / "prediction.npz")
    for name in ("mu", "Sigma", "cost_mean", "cost_var"):
        assert np.array_equal(r[f"predicted_{name}"], p[name]), name
    # the success criterion, evaluated here: every cost of the last 1.0 s below 0.2
    success = bool(np.all(c[np.arange(11) * 0.1 >= 1.0 - 1.0 - 1e-9] < 0.2))
    rec = rd.ledger.trials[1]
    assert (rec.index, rec.source, rec.iteration, rec.steps) == (1, "policy", 1, 10)
    assert rec.figures["cost_sum"] == pytest.approx(c[1:].sum(), rel=1e-12)
    assert rec.figures["success"] is success and isinstance(rec.figures["success"], bool)
    assert rec.figures["interaction_s"] == pytest.approx(2.0)
    assert rdoc["cost_sum"] == rec.figures["cost_sum"] and rdoc["success"] is success
    assert rdoc["predicted_J"] == pytest.approx(float(p["J"]))
    stage = rd.ledger.iterations[1].stages["rollout"]
    assert stage.state == "done" and stage.figures["trial"] == 1
    assert rd.ledger.iterations[1].figures["trial_cost"] == rec.figures["cost_sum"]
    assert rd.ledger.iterations[1].figures["success"] is success


@pytest.mark.parametrize("threshold, expected", [(1.01, True), (1e-9, False)])
def test_success_figure(cli, tmp_path, threshold, expected):
    """A saturating cost is below 1.01 everywhere (success) and not below 1e-9 (failure)."""
    run = make_run(cli, tmp_path, f"loop.success.threshold={threshold}")
    ok(cli("rollout", run))
    ledger = RunDir.open(run).ledger
    assert ledger.trials[-1].figures["success"] is expected
    assert ledger.iterations[1].figures["success"] is expected


def test_judge_trial_window():
    cost = embed(pendulum_tip_cost(1.0, 0.5), [1, 2], 3)  # on [theta_dot, sin, cos]
    crit = SuccessConfig(window_s=0.3, threshold=0.2)
    up = np.array([0.0, np.pi])
    states = np.tile(up, (11, 1))  # 10 steps of 0.1 s, upright throughout: cost 0
    states[:7] = [0.0, 0.0]  # hanging (cost ≈ 1) until t = 0.6, outside the last 0.3 s
    out = judge_trial(cost, states, 0.1, (1,), crit)
    assert out.success and out.window_max == pytest.approx(0.0, abs=1e-12)
    assert out.cost_sum == pytest.approx(6 * (1 - np.exp(-8.0)), rel=1e-12)
    assert np.array_equal(out.t, 0.1 * np.arange(11))
    states[7] = [0.0, 0.0]  # t = 0.7 = 1.0 - 0.3 lies in the window
    out = judge_trial(cost, states, 0.1, (1,), crit)
    assert not out.success and out.window_max > 0.99
    # a window longer than the trial judges every state
    out = judge_trial(cost, np.tile(up, (11, 1)), 0.1, (1,), SuccessConfig(window_s=5.0))
    assert out.success


def test_rollout_idempotent_and_force_replaces_its_trial(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("rollout", run))
    before = (run / "trials" / "trial-001.mcap").read_bytes()
    out = ok(cli("rollout", run))
    assert "iteration 1: the rollout is up to date (trials/trial-001.mcap)" in out
    assert f"the next iteration starts with `pilco fit {run}`" in out
    assert len(RunDir.open(run).ledger.trials) == 2
    out = ok(cli("rollout", run, "--force"))
    assert "running the rollout again (--force)" in out and "trial 1 " in out
    ledger = RunDir.open(run).ledger
    assert [t.index for t in ledger.trials] == [0, 1]
    assert np.array_equal(
        read_trial(run / "trials" / "trial-001.mcap").states,
        read_trial_bytes(tmp_path, before).states,
    )
    # a damaged rollout.npz is redone
    (run / "iter-001" / "rollout.json").unlink()
    out = ok(cli("rollout", run))
    assert "running the rollout again (unusable (" in out
    assert len(RunDir.open(run).ledger.trials) == 2


def read_trial_bytes(tmp_path, data):
    p = tmp_path / "copy.mcap"
    p.write_bytes(data)
    return read_trial(p)


def test_collect_with_a_policy(cli, tmp_path):
    run = make_run(cli, tmp_path)
    out = ok(cli("collect", run, "--policy", 1, "--trials", 2))
    assert "trial 1: trials/trial-001.mcap (10 steps of 0.1 s, policy of iteration 1)" in out
    assert "trial 2: trials/trial-002.mcap" in out
    ledger = RunDir.open(run).ledger
    assert [(t.index, t.source, t.iteration) for t in ledger.trials] == [
        (0, "random", None),
        (1, "policy", 1),
        (2, "policy", 1),
    ]
    for k in (1, 2):
        trial = read_trial(run / "trials" / f"trial-00{k}.mcap")
        states, _ = replay(run, "collect-policy", 1, k)
        assert np.array_equal(trial.states, states)
        assert (trial.info.source, trial.info.iteration) == ("policy", 1)
        figs = ledger.trials[k].figures
        assert isinstance(figs["success"], bool) and figs["interaction_s"] == pytest.approx(
            1.0 * (k + 1)
        )
    # one more trial by default; distinct noise per trial
    ok(cli("collect", run, "--policy", 1))
    assert len(RunDir.open(run).ledger.trials) == 4
    a = read_trial(run / "trials" / "trial-001.mcap").states
    assert not np.array_equal(a, read_trial(run / "trials" / "trial-003.mcap").states)
    user_error(cli("collect", run, "--policy", 2), "not available until a policy exists")
