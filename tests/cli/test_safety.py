"""SafePILCO through the CLI: [safety] config, the xi loop and its fallbacks, the pre-trial
check, the end-stop and the online guard, on the tiny pendulum run of tests/cli/test_run.py."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

import core.learn
import pilco_cli.stages.optimize as optimize_stage
from pilco_cli.artifacts import load_policy
from pilco_cli.config import _prune, load_config
from pilco_cli.rundir import RunDir
from pilco_cli.trials import read_trial
from tests.cli.conftest import CARTPOLE, PENDULUM, user_error
from tests.cli.test_run import DRIVER, TINY, assert_same_run, env, killed_at

#: The safe box of most tests: the pendulum's angular velocity.
BOX = 'safety.constraints=[{state = "theta_dot", low = -0.15, high = 0.15}]'


def sets(*extra):
    out = []
    for item in (*TINY, "safety.enabled=true", *extra):
        out += ["--set", item]
    return out


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def figures(run, it, stage="optimize"):
    return RunDir.open(run).ledger.iterations[it].stages[stage].figures


def init_and_fit(cli, run, *extra, random_trials=1):
    ok(cli("init", PENDULUM, "--run", run, *sets(*extra)))
    ok(cli("collect", run, "--random", "--trials", random_trials))
    ok(cli("fit", run))


# ----------------------------------------------------------------------------- config


def test_safety_is_off_by_default_and_leaves_existing_configs_unchanged():
    c = load_config(CARTPOLE)
    assert not c.safety.enabled and c.safety.constraints == []
    # the config hash leaves defaults out: an existing config hashes as before
    assert "safety" not in _prune(c.model_dump(mode="json", exclude_defaults=True))


@pytest.mark.parametrize(
    "items, needles",
    [
        (["safety.enabled=true"], ["[safety]", "needs safety.constraints"]),
        (
            ['safety.constraints=[{state = "x", tip = "y", low = 0.0}]'],
            ["safety.constraints[0]", "either state"],
        ),
        (
            ['safety.constraints=[{state = "x", low = 0.5, high = 0.4}]'],
            ["safety.constraints[0]", "must be below"],
        ),
        (['safety.constraints=[{state = "x"}]'], ["safety.constraints[0]", "low, high"]),
        (["safety.epsilon=1.5"], ["safety.epsilon"]),
        (["safety.guard.enabled=true"], ["needs safety.enabled = true"]),
        (
            ['safety.guard.backup="damping"'],
            ["[safety.guard]", "needs safety.guard.damping"],
        ),
        (
            ["safety.enabled=true", 'safety.constraints=[{state = "cart", low = -1.0}]'],
            ["safety.constraints[0].state = 'cart'", "not a state"],
        ),
        (
            [
                "safety.enabled=true",
                'safety.constraints=[{state = "x", low = -1.0}]',
                "safety.guard.enabled=true",
                'safety.guard.backup="damping"',
                'safety.guard.damping=[{state = "v", gain = 1.0}]',
            ],
            ["safety.guard.damping[0].state = 'v'", "not a state"],
        ),
        (
            ['safety.random_feedback=[{state = "x", gain = 1.0}]'],
            ["safety.random_feedback needs safety.enabled = true"],
        ),
        (
            [
                "safety.enabled=true",
                'safety.constraints=[{state = "x", low = -1.0}]',
                'safety.random_feedback=[{state = "v", gain = 1.0}]',
            ],
            ["safety.random_feedback[0].state = 'v'", "not a state"],
        ),
    ],
)
def test_config_errors_name_the_key(cli, tmp_path, items, needles):
    args = ["init", CARTPOLE, "--run", tmp_path / "R"]
    for item in items:
        args += ["--set", item]
    user_error(cli(*args), *needles)


def test_a_tip_constraint_needs_a_tip_cost(cli, tmp_path):
    run = tmp_path / "R"
    args = ["init", CARTPOLE, "--run", run, "--set", "cost.form=state", "--set"]
    args += ["cost.target=[0.0, 0.0, 0.0, 3.14]", "--set", "safety.enabled=true", "--set"]
    args += ['safety.constraints=[{tip = "y", low = 0.0}]']
    user_error(cli(*args), "safety.constraints[0].tip = 'y'", "cost.form")


def test_tip_constraint_reads_the_tip_height():
    import tomllib

    from pilco_cli.build import safety_constraints
    from pilco_cli.config import validate_config
    from pilco_cli.systems import build_system

    data = tomllib.loads(CARTPOLE.read_text())
    data["safety"] = {
        "enabled": True,
        "constraints": [{"tip": "y", "low": 0.0}, {"tip": "x", "high": 0.5}],
    }
    config = validate_config(data, source="test")
    box = safety_constraints(config, build_system(config))
    # [x, x_dot, theta_dot, theta, sin theta, cos theta]: tip (x + 0.5 sin, -0.5 cos)
    e = np.array([0.1, 0.0, 0.0, 3.0, np.sin(3.0), np.cos(3.0)])
    y = box.A @ e
    assert y == pytest.approx([-0.5 * np.cos(3.0), 0.1 + 0.5 * np.sin(3.0)])
    assert box.low[0] == 0.0 and box.high[0] == np.inf and box.names == ("tip_y", "tip_x")


# ----------------------------------------------------------------------------- the loop


def test_xi_is_raised_until_the_policy_is_safe(cli, tmp_path):
    run = tmp_path / "R"
    init_and_fit(
        cli, run, BOX, "safety.epsilon=0.99", "safety.xi_raises=2", 'safety.on_violation="flag"'
    )
    out = ok(cli("optimize", run))
    f = figures(run, 1)
    doc = json.loads((run / "iter-001" / "policy.json").read_text())["safety"]
    assert doc["history"][0]["Q"] <= 0.99 < doc["history"][-1]["Q"]  # unsafe, then safe
    assert f["xi_raises"] == len(doc["history"]) - 1 >= 1
    assert f["xi"] == pytest.approx(1.0 * 2.0 ** f["xi_raises"])
    assert f["safe"] and f["applied"] == "optimised" and f["Q"] == doc["history"][-1]["Q"]
    assert f"after {f['xi_raises']} raise(s)" in out and "Q = " in out
    # the re-optimisations are traced as further starts, after the optimiser's restarts
    lines = (run / "iter-001" / "optimize.jsonl").read_text().splitlines()
    starts = sorted({json.loads(line)["start"] for line in lines})
    assert starts == list(range(f["restarts_run"] + f["xi_raises"] + 1))
    # status shows Q and xi
    status = ok(cli("status", run))
    assert " Q " in status.replace("┃", " ") and " xi " in status.replace("┃", " ")


def test_an_unsafe_policy_is_not_applied_and_the_rollout_explores_randomly(cli, tmp_path):
    run = tmp_path / "R"
    tight = 'safety.constraints=[{state = "theta_dot", low = -0.05, high = 0.05}]'
    init_and_fit(cli, run, tight, "safety.epsilon=0.999", "safety.xi_raises=1")
    ok(cli("optimize", run))
    f = figures(run, 1)
    assert not f["safe"] and f["applied"] == "random" and f["xi_raises"] == 1
    assert "not applied" in f["safety_reason"] and "no earlier safe policy" in f["safety_reason"]
    out = ok(cli("rollout", run))  # random controls are not refused
    assert "applied random" in out
    rd = RunDir.open(run)
    trial = rd.ledger.trials[-1]
    assert trial.source == "policy" and figures(run, 1, "rollout")["applied"] == "random"
    controls = read_trial(run / trial.file).controls
    # not the policy's controls: those of rng("rollout-random", 1)
    rng = rd.rng("rollout-random", 1)
    u_max = np.asarray(json.loads((run / "iter-001" / "policy.json").read_text())["u_max"])
    expected = np.array([np.clip(rng.uniform(-u_max, u_max), -u_max, u_max) for _ in controls])
    assert np.array_equal(controls, expected)
    # the policy file (the next iteration's warm start) is not exported for a robot
    msg = user_error(
        cli("export", run, "--out", tmp_path / "p.json"),
        "predicted unsafe",
        "its trial explored with random controls instead; not exported",
    )
    assert "no earlier iteration has a safe policy" in msg and "--accept-risk" in msg


def test_an_unsafe_policy_falls_back_to_the_last_safe_one(cli, tmp_path, monkeypatch):
    run = tmp_path / "R"
    wide = 'safety.constraints=[{state = "theta_dot", low = -5.0, high = 5.0}]'
    init_and_fit(cli, run, wide, "safety.xi_raises=1")
    ok(cli("optimize", run))
    ok(cli("rollout", run))
    assert figures(run, 1)["applied"] == "optimised"
    ok(cli("fit", run))
    safe_params, _ = load_policy(run / "iter-001" / "policy.npz")
    _make_later_policies_unsafe(monkeypatch, safe_params)
    out = ok(cli("optimize", run))
    f = figures(run, 2)
    assert f["applied"] == "fallback" and f["safe"] and f["xi_raises"] == 1
    assert "the policy of iteration 1 is applied instead" in f["safety_reason"]
    assert "applies the policy of iteration 1" in out
    applied, _ = load_policy(run / "iter-002" / "policy.npz")
    assert np.array_equal(applied.params, safe_params.params)
    # the fallback is what the rollout applies, and it is safe: exported without complaint
    assert "iteration 2: wrote" in ok(cli("export", run, "--out", tmp_path / "p.json"))


def test_the_rollout_refuses_an_unsafe_policy_unless_the_risk_is_accepted(cli, tmp_path):
    run = tmp_path / "R"
    tight = 'safety.constraints=[{state = "theta_dot", low = -0.05, high = 0.05}]'
    init_and_fit(
        cli, run, tight, "safety.epsilon=0.999", "safety.xi_raises=0", 'safety.fallback="none"'
    )
    ok(cli("optimize", run))
    f = figures(run, 1)
    assert f["applied"] == "unsafe"
    msg = user_error(cli("rollout", run), "predicted unsafe", "Q = ", "safety.epsilon = 0.999")
    assert "--accept-risk" in msg
    assert len(RunDir.open(run).ledger.trials) == 1  # nothing was run
    # --confirm shows Q and the riskiest steps before refusing
    r = cli("rollout", run, "--confirm")
    assert r.exit_code == 2 and "safety: predicted Q = " in r.stdout
    assert "highest violation probabilities: t = " in r.stdout
    assert "safety: predicted Q = " in ok(cli("rollout", run, "--dry-run"))
    out = ok(cli("rollout", run, "--accept-risk"))
    assert "applied unsafe" in out
    assert figures(run, 1, "rollout")["predicted_Q"] == f["Q"]
    # the export for a robot's computer makes the same check
    out_file = tmp_path / "policy.json"
    msg = user_error(cli("export", run, "--out", out_file), "predicted unsafe", "not exported")
    assert "no earlier iteration has a safe policy" in msg and "--accept-risk" in msg
    assert not out_file.exists()
    assert "wrote" in ok(cli("export", run, "--out", out_file, "--accept-risk"))


def _make_later_policies_unsafe(monkeypatch, safe_params):
    """From here on every policy but ``safe_params`` is predicted unsafe (log Q = -50), and
    the optimiser never returns exactly that one."""
    real = core.learn.PolicyProblem.predict

    def predict(self, policy, *, grad=False):
        pred = real(self, policy, grad=grad)
        if pred.log_q is None or np.array_equal(policy.params, safe_params.params):
            return pred
        return dataclasses.replace(pred, log_q=-50.0)

    real_opt = optimize_stage._Optimizer.__call__

    def run_optimizer(self, *args, **kwargs):
        policy, result = real_opt(self, *args, **kwargs)
        return policy.with_params(policy.params + 0.05), result

    monkeypatch.setattr(core.learn.PolicyProblem, "predict", predict)
    monkeypatch.setattr(optimize_stage._Optimizer, "__call__", run_optimizer)


def test_export_refuses_an_unsafe_policy_and_names_the_latest_safe_one(cli, tmp_path, monkeypatch):
    run = tmp_path / "R"
    wide = 'safety.constraints=[{state = "theta_dot", low = -5.0, high = 5.0}]'
    init_and_fit(cli, run, wide, "safety.xi_raises=0", 'safety.fallback="none"')
    ok(cli("optimize", run))
    ok(cli("rollout", run))
    ok(cli("fit", run))
    safe_params, _ = load_policy(run / "iter-001" / "policy.npz")
    _make_later_policies_unsafe(monkeypatch, safe_params)
    ok(cli("optimize", run))
    assert figures(run, 1)["safe"] and figures(run, 2)["applied"] == "unsafe"
    out_file = tmp_path / "policy.json"
    msg = user_error(
        cli("export", run, "--out", out_file), "policy of iteration 2 is predicted unsafe"
    )
    assert f"`pilco export {run} --iteration 1 ...` exports the latest safe one" in msg
    assert not out_file.exists()
    assert "iteration 1: wrote" in ok(cli("export", run, "--iteration", "1", "--out", out_file))


def test_with_enforce_off_the_box_is_only_recorded_and_end_stops(cli, tmp_path):
    """safety.enforce = false: plain PILCO on a system with limits (the safety benchmark's
    unconstrained arm): xi plays no part, an unsafe policy is applied and run unrefused."""
    box = 'safety.constraints=[{state = "theta_dot", low = -0.4, high = 0.4}]'
    params = []
    for name, xi in (("A", "10.0"), ("B", "0.0")):
        run = tmp_path / name
        init_and_fit(
            cli,
            run,
            box,
            "safety.enforce=false",
            f"safety.xi={xi}",
            "safety.epsilon=0.999999999",
            'safety.fallback="none"',
            random_trials=3,
        )
        out = ok(cli("optimize", run))
        f = figures(run, 1)
        assert f["applied"] == "optimised" and f["xi"] == 0.0 and f["xi_raises"] == 0
        assert not f["safe"] and f["Q"] <= 0.999999999  # predicted unsafe, applied all the same
        assert "safety.enforce = false" in f["safety_reason"] and "Q = " in out
        params.append(load_policy(run / "iter-001" / "policy.npz")[0].params)
        out = ok(cli("rollout", run))  # not refused, and still end-stopped at the box
        rf = figures(run, 1, "rollout")
        assert rf["violation_step"] is not None
        trial = RunDir.open(run).ledger.trials[-1]
        assert trial.figures["violation_step"] == rf["violation_step"]
        assert 0 < rf["violation_step"] == len(read_trial(run / trial.file).controls) < 10
    assert np.array_equal(params[0], params[1])  # xi = 10 and xi = 0: the same policy


# ----------------------------------------------------------------------------- the trial


def test_the_guard_takes_over_and_marks_the_trial(cli, tmp_path):
    run = tmp_path / "R"
    wide = 'safety.constraints=[{state = "theta_dot", low = -5.0, high = 5.0}]'
    init_and_fit(cli, run, wide, "safety.guard.enabled=true", "safety.guard.threshold=1e-300")
    ok(cli("optimize", run))
    out = ok(cli("rollout", run))
    f = figures(run, 1, "rollout")
    g = f["guard_step"]
    assert f["guarded"] and g is not None and f["guard_probability"] > 1e-300
    assert "safety.guard.threshold = 1e-300" in f["guard_reason"]
    assert f"guarded from step {g}" in out
    rd = RunDir.open(run)
    trial = rd.ledger.trials[-1]
    assert trial.figures["guarded"] and trial.figures["guard_step"] == g
    # the zero-force backup gave every control from the takeover on, the policy none of them
    controls = read_trial(run / trial.file).controls
    assert g < 5 and np.all(controls[g:] == 0.0) and np.all(controls[:g] != 0.0)


def test_the_guard_looks_ahead_with_the_backup(cli, tmp_path):
    """safety.guard.lookahead = 3: the recorded takeover probability is the lookahead guard's
    (core.safety.OnlineGuard with the run's model, box, backup and bounds) at that step, not
    the one-step guard's."""
    from core.rollout import policy_controller
    from core.safety import OnlineGuard
    from pilco_cli.artifacts import load_model
    from pilco_cli.build import input_map, safety_constraints
    from pilco_cli.stages.rollout import backup_controller
    from pilco_cli.systems import build_system

    run = tmp_path / "R"
    wide = 'safety.constraints=[{state = "theta_dot", low = -5.0, high = 5.0}]'
    init_and_fit(
        cli,
        run,
        wide,
        "safety.guard.enabled=true",
        "safety.guard.threshold=1e-300",
        'safety.guard.backup="damping"',
        # a backup that speeds the pendulum up: the risk grows along the lookahead
        'safety.guard.damping=[{state = "theta_dot", gain = -2.0}]',
        "safety.guard.lookahead=3",
    )
    ok(cli("optimize", run))
    ok(cli("rollout", run))
    f = figures(run, 1, "rollout")
    g = f["guard_step"]
    assert f["guarded"] and g is not None
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    trial = read_trial(run / rd.ledger.trials[-1].file)
    policy, _ = load_policy(run / "iter-001" / "policy.npz")
    u_max = np.asarray(trial.info.u_max)
    x0 = trial.states[g]  # the policy's control there is what the guard judged
    u0 = policy_controller(policy, u_max, system.angle_indices)(x0)
    args = (load_model(run / "iter-001" / "model.npz"), input_map(system))
    box = safety_constraints(config, system)
    backup = backup_controller(config, system)
    g3 = OnlineGuard(*args, box, 1e-300, lookahead=3, backup=backup, u_max=u_max)
    g1 = OnlineGuard(*args, box, 1e-300)
    assert f["guard_probability"] == g3.violation_probability(x0, u0)
    assert g3.violation_probability(x0, u0) > g1.violation_probability(x0, u0)  # it matters here
    user_error(
        cli("init", PENDULUM, "--run", tmp_path / "B", *sets(wide, "safety.guard.lookahead=0")),
        "safety.guard.lookahead",
    )


def test_a_trial_leaving_the_box_is_end_stopped_and_flagged(cli, tmp_path):
    run = tmp_path / "R"
    box = 'safety.constraints=[{state = "theta_dot", low = -0.4, high = 0.4}]'
    # the random trials are end-stopped too: three of them for enough transitions
    init_and_fit(cli, run, box, "safety.epsilon=0.999999999", "safety.xi_raises=0", random_trials=3)
    ok(cli("optimize", run))
    assert figures(run, 1)["applied"] == "random"  # random controls leave the box
    out = ok(cli("rollout", run))
    f = figures(run, 1, "rollout")
    v = f["violation_step"]
    assert v is not None and f["stopped"] and not f["success"]
    trial = RunDir.open(run).ledger.trials[-1]
    data = read_trial(run / trial.file)
    assert trial.steps == v == data.controls.shape[0] < 10
    assert abs(data.states[v, 0]) > 0.4 and np.all(np.abs(data.states[:v, 0]) <= 0.4)
    assert f"LEFT the safe box at step {v}" in out and "end-stop" in out
    # the report draws the stopped trial against the (longer) prediction and the risk
    ok(cli("report", run))
    summary = json.loads((run / "report" / "summary.json").read_text())
    s = summary["predictions"]["001"]
    assert len(s["t"]) == len(s["predicted_mean"]["theta_dot"]) == v + 1
    assert s["safety"]["violation_step"] == v and len(s["safety"]["p_violation"]) == 11
    assert (run / "report" / "safety-iter-001.png").stat().st_size > 0
    ok(cli("fit", run))  # the shorter trial trains the next model


# ----------------------------------------------------------------------------- kill -9


def test_kill_and_resume_with_safety_on_gives_the_uninterrupted_result(cli, tmp_path):
    extra = (BOX, "safety.epsilon=0.99", "safety.xi_raises=2", "safety.guard.enabled=true")
    extra += ('safety.on_violation="flag"',)
    ref, run = tmp_path / "ref", tmp_path / "K"
    ok(cli("run", PENDULUM, "--run", ref, *sets(*extra)))
    assert figures(ref, 1)["xi_raises"] >= 1  # the kill below lands in a re-optimisation
    n_first = sum(
        1
        for line in (ref / "iter-001" / "optimize.jsonl").read_text().splitlines()
        if json.loads(line)["start"] <= figures(ref, 1)["restarts_run"]
    )
    first = ["run", PENDULUM, "--run", run, *sets(*extra)]
    # 1) inside the first xi raise's re-optimisation of iteration 1
    killed_at(tmp_path, first, "eval", n_first + 2)
    # 2) while the guarded rollout trial of iteration 1 is being written
    killed_at(tmp_path, ["run", run], "trial", 1)
    # 3) to the end
    r = subprocess.run(
        [sys.executable, "-c", DRIVER, "run", str(run)],
        env=env(PAUSE_MARKER=str(tmp_path / "never"), PAUSE_ON="none", PAUSE_AT="0"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert_same_run(run, ref, (1, 2))


def test_the_readme_safety_example_is_a_valid_section(tmp_path):
    import re
    import tomllib

    from pilco_cli.config import validate_config
    from pilco_cli.systems import build_system
    from tests.cli.conftest import REPO

    text = (REPO / "README.md").read_text()
    block = re.search(r"```toml\n(\[safety\]\n.*?)```", text, re.S).group(1)
    data = tomllib.loads(CARTPOLE.read_text())
    data.update(tomllib.loads(block))
    config = validate_config(data, source="README")
    assert config.safety.enabled and config.safety.guard.backup == "damping"
    build_system(config)  # the names fit the cart-pole


def test_the_track_config_is_the_cartpole_with_a_safety_section():
    from tests.cli.conftest import REPO

    track = REPO / "configs" / "cartpole_track.toml"
    a, b = load_config(track), load_config(CARTPOLE)
    assert a.model_copy(update={"safety": b.safety}) == b  # the loop too: one random trial
    assert a.safety.enabled and a.safety.guard.enabled and a.safety.on_violation == "stop"
    # the backup and the random trial's feedback hold the cart near the middle of the track
    for terms in (a.safety.guard.damping, a.safety.random_feedback):
        assert {t.state: t.gain for t in terms} == {"x": 20.0, "x_dot": 5.0}
    assert a.safety.guard.lookahead == 3
    (c,) = a.safety.constraints
    assert (c.state, c.low, c.high) == ("x", -0.5, 0.5)
    lines = track.read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            assert "#" in line or lines[i - 1].startswith("#"), line


def test_repair_recreates_an_end_stopped_guarded_rollout_trial(cli, tmp_path):
    run = tmp_path / "R"
    box = 'safety.constraints=[{state = "theta_dot", low = -0.4, high = 0.4}]'
    init_and_fit(
        cli,
        run,
        box,
        "safety.epsilon=0.999999999",
        "safety.xi_raises=0",
        "safety.guard.enabled=true",
        "safety.guard.threshold=0.3",
        'safety.guard.backup="damping"',
        'safety.guard.damping=[{state = "theta_dot", gain = 1.0}]',
        random_trials=3,
    )
    ok(cli("optimize", run))
    ok(cli("rollout", run))
    f = figures(run, 1, "rollout")
    assert f["applied"] == "random" and (f["guarded"] or f["stopped"])
    trial = RunDir.open(run).ledger.trials[-1]
    before = (run / trial.file).read_bytes()
    (run / trial.file).unlink()
    out = ok(cli("repair", run))
    assert trial.file in out
    assert (run / trial.file).read_bytes() == before


def test_the_random_trials_are_end_stopped_too_and_repair_recreates_them(cli, tmp_path):
    run = tmp_path / "R"
    box = 'safety.constraints=[{state = "theta_dot", low = -0.4, high = 0.4}]'
    ok(cli("init", PENDULUM, "--run", run, *sets(box)))
    out = ok(cli("collect", run, "--random"))
    (trial,) = RunDir.open(run).ledger.trials
    v = trial.figures["violation_step"]
    assert v is not None and trial.steps == v < 10 and "end-stop" in out
    data = read_trial(run / trial.file)
    assert data.controls.shape[0] == v and abs(data.states[v, 0]) > 0.4
    before = (run / trial.file).read_bytes()
    (run / trial.file).unlink()
    ok(cli("repair", run))
    assert (run / trial.file).read_bytes() == before


#: Random exploration with state feedback on the pendulum's rate (its only state fed back).
FEEDBACK = 'safety.random_feedback=[{state = "theta_dot", gain = 2.0}]'


def _feedback_controls(rng, states, u_max, gain=2.0):
    """The controls random exploration with FEEDBACK gives on these measured states."""
    return np.array(
        [np.clip(rng.uniform(-u_max, u_max) - gain * x[0], -u_max, u_max) for x in states]
    )


def test_random_feedback_keeps_the_random_trials_inside_longer_and_repair_recreates_them(
    cli, tmp_path
):
    """|theta_dot| <= 1: pure random controls leave the box before the trial's 10 steps; with
    the feedback u = u_random - 2 theta_dot (clipped) the trial stays inside to its end, its
    controls are exactly that law on the measured states, and repair re-creates it."""
    box = 'safety.constraints=[{state = "theta_dot", low = -1.0, high = 1.0}]'
    steps = {}
    for name, extra in (("plain", ()), ("feedback", (FEEDBACK,))):
        run = tmp_path / name
        ok(cli("init", PENDULUM, "--run", run, *sets(box, *extra)))
        ok(cli("collect", run, "--random"))
        (trial,) = RunDir.open(run).ledger.trials
        steps[name] = trial.steps
    assert steps["plain"] < 10 and steps["feedback"] == 10
    rd = RunDir.open(run)
    data = read_trial(run / trial.file)
    u_max = np.asarray(data.info.u_max)
    T = data.controls.shape[0]
    want = _feedback_controls(rd.rng("collect-random", 0, 1), data.states[:T], u_max)
    assert np.array_equal(data.controls, want)
    before = (run / trial.file).read_bytes()
    (run / trial.file).unlink()
    ok(cli("repair", run))
    assert (run / trial.file).read_bytes() == before


def test_the_random_fallback_of_an_unsafe_policy_uses_the_feedback(cli, tmp_path):
    run = tmp_path / "R"
    tight = 'safety.constraints=[{state = "theta_dot", low = -0.05, high = 0.05}]'
    init_and_fit(cli, run, tight, FEEDBACK, "safety.epsilon=0.999", "safety.xi_raises=0")
    ok(cli("optimize", run))
    assert figures(run, 1)["applied"] == "random"
    ok(cli("rollout", run))
    rd = RunDir.open(run)
    trial = rd.ledger.trials[-1]
    data = read_trial(run / trial.file)
    u_max = np.asarray(data.info.u_max)
    T = data.controls.shape[0]
    want = _feedback_controls(rd.rng("rollout-random", 1), data.states[:T], u_max)
    assert np.array_equal(data.controls, want)


def test_the_log_penalty_is_the_objective_optimised(cli, tmp_path):
    from core.learn import safe_objective
    from pilco_cli.artifacts import load_model
    from pilco_cli.build import policy_problem
    from pilco_cli.systems import build_system

    run = tmp_path / "R"
    init_and_fit(
        cli, run, BOX, 'safety.penalty="-logQ"', "safety.xi_raises=0", 'safety.on_violation="flag"'
    )
    ok(cli("optimize", run))
    rd = RunDir.open(run)
    config = rd.load_config()
    gp = load_model(run / "iter-001" / "model.npz")
    system = build_system(config)
    plan = policy_problem(config, system, gp, std_scale=config.optimizer.init_std_scale)
    assert plan.penalty == "-logQ"
    policy, doc = load_policy(run / "iter-001" / "policy.npz")
    J, _ = safe_objective(plan.predict(policy), config.safety.xi, "-logQ")
    assert doc["J"] == pytest.approx(J, rel=1e-9)  # the saved policy: last-digit noise
    assert J > plan.predict(policy).J  # the penalty is there (Q < 1)
