"""The report helpers of benchmarks/data_efficiency.py and benchmarks/robustness.py, on tiny
pendulum runs whose success is fixed by the threshold: 2.0 lies above every immediate cost
(each trial succeeds), 1e-9 below every one (each fails)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import statistics
import sys
import warnings

import numpy as np
import pytest

from tests.cli.conftest import PENDULUM, REPO
from tests.cli.test_run import TINY as RUN_TINY

TINY = (*RUN_TINY, "optimizer.restarts=0", "loop.success.consecutive=2")  # 2 iterations


def bench(name):
    """benchmarks/NAME.py as a fresh module (the benchmarks are scripts, not a package),
    registered in sys.modules as ``bench_NAME`` while it runs (dataclasses look their module
    up there)."""
    spec = importlib.util.spec_from_file_location(
        f"bench_{name}", REPO / "benchmarks" / f"{name}.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two 2-iteration pendulum runs (seed 3): every trial succeeds / every trial fails."""
    from typer.testing import CliRunner

    from pilco_cli.app import app

    out = {}
    for label, threshold in (("ok", "2.0"), ("fail", "1e-9")):
        run = tmp_path_factory.mktemp("bench") / f"pendulum-seed003-{label}"
        args = ["run", str(PENDULUM), "--run", str(run), "--seed", "3"]
        for item in (*TINY, f"loop.success.threshold={threshold}"):
            args += ["--set", item]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        out[label] = run
    return out


def ledger(run):
    return json.loads((run / "run.json").read_text())


def test_summary_of_a_run_whose_trials_all_succeed(runs):
    de = bench("data_efficiency")
    run = runs["ok"]
    row = de._summarise_seed({"seed": 3, "run": run, "rc": 0, "wall_s": 1.0}, 2.0, 4)
    led = ledger(run)
    # the random trial, then two learned trials that both succeed: solved (2 in a row)
    assert [t["figures"].get("success") for t in led["trials"]] == [None, True, True]
    assert (row["trials"], row["first_success"], row["interaction_s"]) == (3, 2, 2.0)
    assert row["last_success"] and row["solved"]
    assert (row["long_success"], row["long_robust"]) == (True, 4)
    assert (row["failed"], row["false_ok"]) == (0, 0)
    # model bias up to the first success: the first learned trial only
    fig = led["iterations"]["1"]["stages"]["rollout"]["figures"]
    assert row["bias"] == pytest.approx(fig["predicted_J"] / fig["cost_sum"], rel=1e-12)
    assert 0.0 <= row["wall_first_s"] <= 600.0


def test_summary_of_a_run_whose_trials_all_fail(runs):
    de = bench("data_efficiency")
    run = runs["fail"]
    row = de._summarise_seed({"seed": 3, "run": run, "rc": 0, "wall_s": 1.0}, 2.0, 4)
    led = ledger(run)
    assert row["trials"] == 3 and row["first_success"] is None and row["interaction_s"] is None
    assert not row["last_success"] and not row["solved"]
    assert (row["long_success"], row["long_robust"]) == (None, None)  # no success: not run
    # both learned trials failed; the predicted expected cost is never below 1e-9
    assert (row["failed"], row["false_ok"]) == (2, 0)
    ratios = [
        it["stages"]["rollout"]["figures"]["predicted_J"]
        / it["stages"]["rollout"]["figures"]["cost_sum"]
        for it in led["iterations"].values()
    ]
    assert len(ratios) == 2 and row["bias"] == pytest.approx(statistics.median(ratios))
    assert row["wall_first_s"] is None


def test_robustness_rows(runs):
    rb = bench("robustness")
    k, row = rb._seed_row(runs["ok"], 3, 5, 2.0)
    assert k == 2 and row.tolist() == [5, 5, 0, 0]
    k, row = rb._seed_row(runs["fail"], 3, 5, 2.0)
    assert k == 2 and row.tolist() == [0, 0, 5, 0]


def test_gp_mean_states_retrace_a_training_trial(runs):
    """The GP of iteration 2 was trained on trial 1 (policy of iteration 1): its posterior
    mean, simulated under that policy from trial 1's first state, retraces trial 1."""
    from core.rollout import policy_controller
    from pilco_cli.artifacts import load_model, load_policy
    from pilco_cli.trials import read_trial

    rb = bench("robustness")
    run = runs["ok"]
    gp = load_model(run / "iter-002" / "model.npz")
    policy, doc = load_policy(run / "iter-001" / "policy.npz")
    u_max, angles = np.asarray(doc["u_max"]), doc["angle_indices"]
    controller = policy_controller(policy, u_max, angles)
    trial = read_trial(run / "trials" / "trial-001.mcap")
    states = rb._gp_mean_states(gp, controller, trial.states[0], 10, u_max, angles)
    assert states.shape == trial.states.shape and np.array_equal(states[0], trial.states[0])
    # one step from a measured state: within a few noise levels (noise std 0.01)
    assert np.abs(states[1] - trial.states[1]).max() < 0.05
    # and the whole 1 s trial stays close, far closer than the motion itself
    err = np.abs(states - trial.states).max()
    assert err < 0.2 * np.abs(trial.states - trial.states[0]).max()


def test_the_benchmark_reads_its_rows_from_the_sweep_ledger(runs, tmp_path):
    """The wrapper over `pilco sweep`: one row per run of sweep.json that has a run.json."""
    import shutil

    from pilco_cli.sweep import SweepLedger, SweepRun, save_sweep

    de = bench("data_efficiency")
    out = tmp_path / "S"
    shutil.copytree(runs["ok"], out / "base" / "seed-003")
    ledger = SweepLedger(
        created="2026-01-01T00:00:00+00:00",
        config_source="configs/pendulum.toml",
        config_hash="0" * 64,
        seeds=[3, 4],
        runs=[
            SweepRun(id="base/seed-003", seed=3, state="done", rc=0, wall_s=1.5),
            SweepRun(id="base/seed-004", seed=4, state="failed", error="boom"),
        ],
    )
    save_sweep(out, ledger)
    rows = de._rows(out, 2.0, 4)
    assert list(rows) == ["base"] and len(rows["base"]) == 1
    want = de._summarise_seed(
        {"seed": 3, "run": out / "base" / "seed-003", "rc": 0, "wall_s": 1.5}, 2.0, 4
    )
    assert rows["base"][0] == want and want["first_success"] == 2


def test_the_model_free_baselines_environment_is_a_pilco_trial():
    """benchmarks/model_free.py's environment: a Gymnasium env whose episode is the pilco
    trial of the same generator and controls, judged by pilco's success criterion."""
    from gymnasium.utils.env_checker import check_env

    from core.rollout import run_trial
    from pilco_cli.stages.rollout import judge_trial

    mf = bench("model_free")
    env = mf.PilcoEnv(PENDULUM, ("system.horizon=1.0",))
    with warnings.catch_warnings():  # unbounded observations (velocities) are intended
        warnings.filterwarnings("ignore", message=".*Box observation space m")
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=7)
    assert obs.shape == (3,)  # theta_dot, sin theta, cos theta
    steps, rewards, truncated = 0, [], False
    while not truncated:
        obs, reward, terminated, truncated, _ = env.step(np.array([0.5], dtype=np.float32))
        assert not terminated
        rewards.append(reward)
        steps += 1
    assert steps == env.T == 10
    # the same trial through pilco's own rollout: the generator of reset(seed=7)
    rng = np.random.default_rng(7)
    states, controls = run_trial(env.system, lambda x: 0.5 * env.u_max, env.T, rng)
    assert np.array_equal(np.asarray(env.states), states)
    outcome = judge_trial(env.cost, states, 0.1, env.angles, env.config.loop.success)
    assert env.episode_success() == outcome.success
    assert np.allclose(rewards, -outcome.cost[1:])


def test_the_model_free_results_file(tmp_path):
    """benchmarks/model_free.py --json: the settings and one row per seed, read back; the
    file is replaced whole (written after every seed)."""
    import argparse

    mf = bench("model_free")
    args = argparse.Namespace(
        overrides=["system.horizon=1.0"], max_steps=3000, eval_every=1000, eval_episodes=5, need=4
    )
    row = {"seed": 0, "steps": 2000, "interaction_s": 200.0, "evals": [(1000, 1), (2000, 4)]}
    path = tmp_path / "sac.json"
    mf.write_json(path, "SAC (test)", PENDULUM, args, [{**row, "wall_s": 9.5}])
    unsolved = {"seed": 1, "steps": None, "interaction_s": None, "evals": [], "wall_s": 3.0}
    mf.write_json(path, "SAC (test)", PENDULUM, args, [{**row, "wall_s": 9.5}, unsolved])
    doc = json.loads(path.read_text())
    assert doc["format"] == "pilco-model-free-baseline" and doc["format_version"] == 1
    assert doc["method"] == "SAC (test)" and doc["config"] == str(PENDULUM)
    assert (doc["max_steps"], doc["eval_every"], doc["eval_episodes"], doc["need"]) == (
        3000,
        1000,
        5,
        4,
    )
    assert doc["overrides"] == ["system.horizon=1.0"]
    assert (doc["system"], doc["dt"], doc["horizon"]) == ("pendulum", 0.1, 1.0)
    assert doc["seeds"][0]["evals"] == [[1000, 1], [2000, 4]] and doc["seeds"][1] == unsolved
    assert [p.name for p in tmp_path.iterdir()] == ["sac.json"]


def test_reach_finds_the_first_step_at_a_threshold(runs):
    """benchmarks/reach.py on a 2-iteration pendulum run (a random trial, then two learned
    ones of 10 steps): the first step at a threshold per learned trial, from the trial files."""
    from pilco_cli.trials import read_trial

    rb = bench("reach")
    assert rb.first_reach(np.array([0.0, 0.5, 0.2, 0.7]), 0.5, True) == 1
    assert rb.first_reach(np.array([0.0, 0.5]), 0.6, True) is None
    assert rb.first_reach(np.array([0.0, -0.5, -0.9]), -0.6, False) == 2
    run = runs["ok"]
    trials = [read_trial(run / t["file"]) for t in ledger(run)["trials"]]
    theta = [t.states[:, 1] for t in trials[1:]]  # the learned trials' theta
    # a threshold the second learned trial reaches first (or both, the first earlier)
    level = float(max(theta[1]))
    r = rb.reach(run, "theta", level, True, within=2)
    k1 = rb.first_reach(theta[0], level, True)
    assert r["trials"] == [(k1, float(theta[0].max())), (int(np.argmax(theta[1])), level)]
    first = 0 if k1 is not None else 1
    assert r["reached"] and r["interaction"] == pytest.approx(0.1 * 10 * (first + 2))
    assert not rb.reach(run, "theta", level + 10.0, True, within=2)["reached"]
    # within 1: only the first learned trial counts
    assert rb.reach(run, "theta", level, True, within=1)["reached"] == (k1 is not None)
    assert rb.run_dirs([run]) == ([run], 0)


def test_particle_gradient_rows_cut_the_horizon_and_difference_J():
    """benchmarks/particle_gradient.py's rows: the cut problem's J is the first H steps' J, and
    on a smooth problem the autodiff slope equals the central differences."""
    from tests.core.test_particles import _pendulum_problem

    pg = bench("particle_gradient")
    problem, policy = _pendulum_problem(refit=True, H=10)
    v = np.random.default_rng(0).standard_normal(policy.n_params)
    v /= np.linalg.norm(v)
    out = pg.rows(problem, policy, v, [3, 10])
    (H3, J3, g3, gv3, fd3), (H10, J10, _, gv10, fd10) = out
    full = problem.predict(policy)
    assert (H3, H10) == (3, 10) and J10 == pytest.approx(full.J, rel=1e-12)
    assert J3 == pytest.approx(full.cost_mean[1:4].sum(), rel=1e-9)
    assert g3 > 0 and len(fd3) == len(pg.STEPS)
    assert fd10[1] == pytest.approx(gv10, rel=1e-5) and fd3[1] == pytest.approx(gv3, rel=1e-5)


def test_the_safety_benchmark_counts_track_hits_from_the_trials(tmp_path):
    """benchmarks/safety.py's rows: a hit is a learned trial whose states leave the box
    (checked here on the trial files themselves), the arms come from the grid points."""
    from typer.testing import CliRunner

    from pilco_cli.app import app
    from pilco_cli.config import load_config
    from pilco_cli.rundir import RunDir
    from pilco_cli.sweep import SweepLedger, SweepRun, parse_grid, save_sweep
    from pilco_cli.trials import read_trial

    sb = bench("safety")
    names = [name for name, _ in sb.ARMS]
    assert [sb.arm_of(dict(arm)) for _, arm in sb.ARMS] == names
    # the grid: one joint axis; the unconstrained arm explores as plain PILCO, the others as
    # the config says
    config = load_config(REPO / "configs" / "cartpole_track.toml")
    (axis,) = parse_grid([sb.grid(config)], [])
    feedback = [t.model_dump() for t in config.safety.random_feedback]
    trials = config.loop.initial_random_trials
    assert axis.key.split("+") == list(sb.ARMS[0][1])
    assert axis.values == [
        [True, True, feedback, trials],
        [False, False, [], 4],
        [True, False, feedback, trials],
    ]
    assert feedback and trials == 1
    out = tmp_path / "S"
    box = 'safety.constraints=[{state = "theta_dot", low = -0.4, high = 0.4}]'
    runs = []
    for (name, arm), seed in zip(sb.ARMS[:2], (3, 4), strict=True):
        enforce, guard = arm["safety.enforce"], arm["safety.guard.enabled"]
        point = {"safety.enforce": enforce, "safety.guard.enabled": guard}
        run_id = f"{name}/seed-{seed:03d}"
        args = ["run", str(PENDULUM), "--run", str(out / run_id), "--seed", str(seed)]
        for item in (
            *TINY,
            "loop.initial_random_trials=3",
            "safety.enabled=true",
            box,
            f"safety.enforce={str(enforce).lower()}",
            f"safety.guard.enabled={str(guard).lower()}",
            "safety.epsilon=0.5",
        ):
            args += ["--set", item]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        runs.append(SweepRun(id=run_id, point=point, seed=seed, state="done", rc=0, wall_s=1.0))
    save_sweep(
        out,
        SweepLedger(
            created="2026-01-01T00:00:00+00:00",
            config_source="configs/pendulum.toml",
            config_hash="0" * 64,
            seeds=[3, 4],
            runs=runs,
        ),
    )
    per_arm = sb.rows(out)
    assert list(per_arm) == names and per_arm["safepilco"] == []
    for name, seed in (("safepilco+guard", 3), ("unconstrained", 4)):
        (row,) = per_arm[name]
        run = out / f"{name}/seed-{seed:03d}"
        learned = [t for t in RunDir.open(run).ledger.trials if t.source == "policy"]
        hits = 0
        for t in learned:
            theta_dot = read_trial(run / t.file).states[1:, 0]
            hits += bool(np.any(np.abs(theta_dot) > 0.4))
        assert row["seed"] == seed and row["learned"] == len(learned) == row["iterations"]
        assert row["hits"] == hits
    assert per_arm["unconstrained"][0]["hits"] >= 1  # plain PILCO leaves this box
    lines = sb.summary(per_arm)
    assert lines[2] == "safepilco: no run started"
    assert "no track hit after the random trials in " in lines[1] and "solved " in lines[1]
    # a variant swept on its own (no arm grid), reported against the benchmark's baseline
    assert sb.arm_of({}) == "base" and sb.arm_of({"safety.xi": 2.0}) == "safety.xi=2.0"
    variant = tmp_path / "V"
    shutil.copytree(out / "safepilco+guard/seed-003", variant / "base/seed-003")
    save_sweep(
        variant,
        SweepLedger(
            created="2026-01-01T00:00:00+00:00",
            config_source="configs/pendulum.toml",
            config_hash="0" * 64,
            seeds=[3],
            runs=[SweepRun(id="base/seed-003", point={}, seed=3, state="done", rc=0, wall_s=1.0)],
        ),
    )
    both = sb.rows(variant, baseline=out)
    assert both["safepilco+guard"] == [] and both["unconstrained"] == per_arm["unconstrained"]
    assert both["base"] == per_arm["safepilco+guard"]  # the same run, now named by its point
    assert sb.summary(both)[-1].startswith("base: 1 run(s) done of 1 started")
    # arms put together from several sweeps: a sweep without the arm grid gives all its runs,
    # a benchmark's sweep only that arm's; a seed already there is not taken again
    merged = sb.rows(
        None,
        arms=(
            ("safepilco+guard", variant),
            ("unconstrained", out),
            ("unconstrained", out),
            ("safepilco", out),
        ),
    )
    assert list(merged) == names
    assert merged["safepilco+guard"] == per_arm["safepilco+guard"]
    assert merged["unconstrained"] == per_arm["unconstrained"]  # once, not twice
    assert merged["safepilco"] == []  # out has no run of that arm
    with pytest.raises(SystemExit, match="2"):
        sb.main(["--no-run", "--arm", "no-directory"])  # not NAME=DIR: a usage error


def test_the_safety_benchmark_gives_the_interaction_ratio_per_seed_and_of_the_medians():
    """benchmarks/safety.py's summary: the ratios over the seeds both arms succeeded on."""
    sb = bench("safety")

    def row(seed, inter, state="done", hits=0, solved=True):
        return {
            "seed": seed,
            "interaction_s": inter,
            "state": state,
            "hits": hits,
            "solved": solved,
        }

    per_arm = {
        "safepilco+guard": [
            row(0, 30.0),
            row(1, 12.0, hits=1),
            row(2, 20.0),
            row(3, None, solved=False),
        ],
        "unconstrained": [row(0, 10.0), row(1, 12.0), row(2, 16.0), row(3, 8.0)],
        "safepilco": [],
    }
    guard, unconstrained, none = sb.summary(per_arm)
    # ratios 3.0, 1.0, 1.25 on seeds 0-2 (seed 3 did not succeed); medians 20 / 12
    assert guard == (
        "safepilco+guard: 4 run(s) done of 4 started; no track hit after the random trials in "
        "3/4; solved 3/4; interaction to the first success median 20.0 s; / the unconstrained "
        "arm's on the 3 seed(s) both succeeded: per seed median 1.25, worst 3.00, <= 1.5 on "
        "2/3; the medians' ratio 1.67"
    )
    assert unconstrained.startswith("unconstrained: 4 run(s) done") and "ratio" not in unconstrained
    assert none == "safepilco: no run started"


def test_the_jobs_benchmark_times_a_stage_and_checks_it_is_the_same(tmp_path, capsys):
    """benchmarks/jobs.py on a copy of a tiny run with one restart: --jobs 1 and 2 agree."""
    from typer.testing import CliRunner

    from pilco_cli.app import app

    run = tmp_path / "pendulum"
    args = ["run", str(PENDULUM), "--run", str(run), "--seed", "3", "--jobs", "1"]
    for item in (*TINY, "loop.iterations=1", "optimizer.max_evals=6", "optimizer.restarts=1"):
        args += ["--set", item]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    before = (run / "run.json").read_text()
    jobs = bench("jobs")
    jobs.main([str(run), "--iterations", "1", "--jobs", "1,2"])
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] == ["1"]]
    assert [r[1] for r in rows] == ["1", "2"]  # one row per --jobs value
    assert all(r[2] == "1" for r in rows)  # the copy ran its restart
    assert [r[-1] for r in rows] == ["True", "True"]
    assert rows[0][6:9] == rows[1][6:9]  # J0, J, evaluations
    assert (run / "run.json").read_text() == before  # the run itself was not touched
    with pytest.raises(SystemExit, match="not a run directory"):
        jobs.main([str(tmp_path)])


def test_the_guard_replay_finds_each_takeover_and_the_hits_leads(tmp_path, monkeypatch):
    """benchmarks/guard_replay.py: replayed with a run's own guard settings, every learned
    trial's takeover is the step its guard took over at; on an unguarded run whose trials
    leave the box, a guard that fires at any risk warns of every hit with the hit's step as
    its lead, and a guard that never fires warns of none."""
    from typer.testing import CliRunner

    from pilco_cli.app import app
    from pilco_cli.config import load_config
    from pilco_cli.rundir import RunDir
    from pilco_cli.trials import read_trial

    gr = bench("guard_replay")
    made = {}
    for label, box, guard in (
        ("guarded", 5.0, ["safety.guard.enabled=true", "safety.guard.threshold=1e-300"]),
        ("free", 0.4, ["safety.enforce=false"]),
        # every policy unsafe: the rollouts explore with random controls, guarded
        (
            "random",
            0.05,
            [
                "safety.epsilon=0.999",
                "safety.xi_raises=0",
                "safety.guard.enabled=true",
                "safety.guard.threshold=0.5",
                "safety.on_violation=flag",
            ],
        ),
    ):
        run = tmp_path / label
        args = ["run", str(PENDULUM), "--run", str(run), "--seed", "3"]
        items = (
            *TINY,
            "loop.initial_random_trials=2",
            "safety.enabled=true",
            f'safety.constraints=[{{state = "theta_dot", low = -{box}, high = {box}}}]',
            "safety.epsilon=0.5",
            *guard,
        )
        for item in items:
            args += ["--set", item]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        made[label] = run
    # 1) the run's own settings find its own takeovers
    run = made["guarded"]
    config = load_config(run / "config.toml")
    own = (config.safety.guard.threshold, config.safety.guard.lookahead)
    rows = gr.replay(run, config, [own, (1 - 1e-12, 1)])
    learned = [t for t in RunDir.open(run).ledger.trials if t.source == "policy"]
    assert [r["index"] for r in rows] == [t.index for t in learned] and rows
    assert any(r["guard_step"] is not None for r in rows)  # it fires at any risk it can see
    assert [r["takeover"][0] for r in rows] == [r["guard_step"] for r in rows]
    assert all(r["takeover"][1] in (None, r["guard_step"]) for r in rows)
    # 2) an unguarded run's hits, from the trial files
    run = made["free"]
    config = load_config(run / "config.toml")
    rows = gr.replay(run, config, [(1e-300, 1), (1 - 1e-12, 1)])
    hits = []
    for t in RunDir.open(run).ledger.trials:
        if t.source == "policy":
            speed = np.abs(read_trial(run / t.file).states[:, 0])
            hits.append(int(np.argmax(speed > 0.4)) if np.any(speed > 0.4) else None)
    assert [r["hit"] for r in rows] == hits and any(h is not None for h in hits)
    assert all(r["guard_step"] is None for r in rows)
    assert [r["takeover"][0] for r in rows] == [0] * len(rows)  # any risk is over 1e-300
    n_hits = sum(h is not None for h in hits)
    lines = gr.summary(rows, [(1e-300, 1), (1 - 1e-12, 1)])
    leads = ", ".join(str(h) for h in sorted(h for h in hits if h is not None))
    assert (
        f"threshold 1e-300, lookahead 1: warned of {n_hits}/{n_hits} hit(s), leads {leads}"
        in (lines[1])
    )
    assert gr.run_dirs([made["free"]]) == [made["free"]]
    # 3) the guard is asked about the recorded controls up to the trial's own takeover, and
    #    there about the policy's (none for a rollout of random controls)
    from core.rollout import policy_controller
    from core.safety import OnlineGuard
    from pilco_cli.artifacts import load_policy
    from pilco_cli.systems import build_system

    for label in ("guarded", "random"):
        run = made[label]
        config = load_config(run / "config.toml")
        asked = []
        real = OnlineGuard.unsafe

        def spy(self, x, u, asked=asked, real=real):
            asked.append((np.array(x), np.array(u)))
            return real(self, x, u)

        with monkeypatch.context() as m:
            m.setattr(OnlineGuard, "unsafe", spy)
            rows = gr.replay(run, config, [(1.0, 1)])  # never over the threshold
        expected = []
        for r in rows:
            trial = RunDir.open(run).ledger.trials[r["index"]]
            record = read_trial(run / trial.file)
            g = r["guard_step"]
            n = len(record.controls) if g is None else g
            expected += [(record.states[t], record.controls[t]) for t in range(n)]
            if g is not None and not r["random"]:
                policy, doc = load_policy(run / f"iter-{r['iteration']:03d}" / "policy.npz")
                u_max = np.asarray(doc["u_max"])
                angles = tuple(build_system(config).angle_indices)
                u = np.clip(
                    policy_controller(policy, u_max, angles)(record.states[g]), -u_max, u_max
                )
                expected.append((record.states[g], u))
        assert len(asked) == len(expected)
        assert all(
            np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
            for a, b in zip(asked, expected, strict=True)
        )
        assert all(r["takeover"] == [None] for r in rows)
        if label == "random":
            assert all(r["random"] for r in rows) and any(r["guard_step"] is not None for r in rows)
        else:
            assert not any(r["random"] for r in rows)


def test_the_guard_replay_counts_a_takeover_after_the_hit_as_no_warning():
    """benchmarks/guard_replay.py's summary: a trial that went on past its hit (on_violation =
    "flag") and was taken over after it was not warned of; leads are the hit's step minus the
    takeover's."""
    gr = bench("guard_replay")

    def row(hit, own, success, takeover):
        return {"hit": hit, "guard_step": own, "success": success, "takeover": takeover}

    rows = [
        row(10, None, False, [8]),  # warned 2 steps ahead
        row(10, None, False, [12]),  # taken over after the hit: no warning
        row(6, 5, False, [5]),  # its own guard's takeover, 1 step ahead
        row(None, None, True, [3]),  # a successful trial taken over
        row(None, None, False, [None]),
    ]
    head, line = gr.summary(rows, [(0.05, 3)])
    assert head == (
        "5 learned trial(s): 3 hit the box (2 with no guard in control, 1 after their own guard "
        "took over), 2 did not hit it (1 of them succeeded)"
    )
    assert line == (
        "threshold 0.05, lookahead 3: warned of 2/3 hit(s), leads 1, 2 (median 1.5), 1 with "
        "lead 1; takes over 1/2 trial(s) without a hit, 1 of them successful"
    )


#: A small network, short training and few Adam steps (as tests/cli/test_bnn.py's).
BNN_TINY = (
    "bnn.hidden=[16, 16]",
    "bnn.train_steps=100",
    "bnn.batch_size=16",
    "bnn.particles=8",
    "bnn.policy_steps=6",
)


def test_the_bnn_policy_benchmark_scores_the_policy_on_fresh_draws_and_the_system(runs, capsys):
    bp = bench("bnn_policy")
    sets = [
        ("fixed", list(BNN_TINY)),
        ("cosine", [*BNN_TINY, "bnn.resample=true", "bnn.policy_lr_decay=cosine"]),
    ]
    rows = bp.evaluate(runs["ok"], 2, sets, None, 0, 3, 2)
    assert [r["name"] for r in rows] == ["fixed", "cosine"]
    steps = 10  # TINY's 1 s trials at dt = 0.1 s
    for r in rows:
        assert r["n"] == 2 * steps  # the random trial and iteration 1's
        assert len(r["fresh"]) == 3 and len(r["system"]) == 2
        assert all(0.0 <= c <= steps for c in r["system"] + r["system_start"])
        assert all(np.isfinite(r["fresh"])) and len(set(r["fresh"])) == 3  # three draws
    # one draw of one network: the same J0; the fixed draw keeps its best evaluated policy
    assert rows[0]["J0"] == rows[1]["J0"]
    assert rows[0]["J"] <= rows[0]["J0"]
    assert rows[0]["system_start"] == rows[1]["system_start"]
    # seeded throughout: the same rows again
    again = bp.evaluate(runs["ok"], 2, sets[:1], None, 0, 3, 2)[0]
    assert {k: v for k, v in again.items() if k != "seconds"} == {
        k: v for k, v in rows[0].items() if k != "seconds"
    }
    capsys.readouterr()
    args = [str(runs["ok"]), "--iteration", "2", "--fresh", "2", "--trials", "1"]
    bp.main([*args, *[a for s in BNN_TINY for a in ("--set", s)], "--setting", "fixed"])
    out = capsys.readouterr().out
    assert "n = 20 training pairs" in out and out.splitlines()[-1].startswith("fixed ")
    assert bp.parse_setting("cos=bnn.resample=true,bnn.policy_lr_decay=cosine") == (
        "cos",
        ["bnn.resample=true", "bnn.policy_lr_decay=cosine"],
    )
    with pytest.raises(Exception, match="not KEY=VALUE"):
        bp.parse_setting("x=bnn.resample")


@pytest.mark.parametrize("size", ["cartpole", "cdp", "pendubot"])
def test_the_propagation_benchmark_builds_each_size_and_checks_the_threads(
    size, capsys, monkeypatch
):
    """Each problem of benchmarks/propagation.py at 2 steps: J and dJ/dθ finite, identical on
    1 and 2 threads, and the title names the sizes the README's table reports."""
    prop = bench("propagation")
    title, problem, policy = prop.SIZES[size]("moment_matching", 2)
    want = {"cartpole": "305 parameters", "cdp": "1808 parameters", "pendubot": "1406 parameters"}
    assert want[size] in title and "H = 2" in title
    pred = problem.predict(policy, grad=True)
    assert np.isfinite(pred.J) and np.all(np.isfinite(pred.dJdp)) and np.any(pred.dJdp != 0)
    argv = ["propagation.py", "--size", size, "--horizon", "2", "--repeats", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    prop.main()
    out = capsys.readouterr().out
    assert out.count("identical to 1 thread(s): True") == 2, out
    assert f"J = {pred.J:.10g}" in out


def test_the_propagation_benchmark_takes_the_pseudo_inputs_of_a_sparse_size(capsys, monkeypatch):
    """``--inducing M`` builds the sparse sizes with M pseudo-inputs, with random trials enough
    for n > M (the shipped pendubot config's 600: n = 720), and the cart-pole refuses it."""
    prop = bench("propagation")
    title, problem, policy = prop.SIZES["pendubot"]("moment_matching", 2, inducing=600)
    assert "M = 600 pseudo-inputs (n = 720)" in title, title
    assert problem.dynamics.gp.U.shape == (600, 7)  # GP input: 6-D state, 1 control
    title, *_ = prop.SIZES["pendubot"]("moment_matching", 2)
    assert "M = 300 pseudo-inputs (n = 480)" in title, title
    for argv, err in [
        (["--size", "cartpole", "--inducing", "50"], "cartpole's GP is full"),
        (["--size", "pendubot", "--inducing", "0"], "must be a positive number"),
    ]:
        monkeypatch.setattr(sys, "argv", ["propagation.py", *argv])
        with pytest.raises(SystemExit) as exc:
            prop.main()
        assert exc.value.code == 2 and err in capsys.readouterr().err


def test_the_guard_latency_benchmark_times_the_guard_the_track_config_ships(capsys, monkeypatch):
    """benchmarks/guard_latency.py builds the guard of configs/cartpole_track.toml (its box,
    threshold, look-ahead and backup law), ``--lookahead`` replaces the config's, and a config
    without a guard is refused."""
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))  # it imports export_latency
    gl = bench("guard_latency")
    monkeypatch.setattr(gl, "WARMUP", 5)
    monkeypatch.setattr(sys, "argv", ["guard_latency.py", "--calls", "5", "--n-train", "40"])
    gl.main()
    out = capsys.readouterr().out
    assert "box x, threshold 0.05, lookahead 3, backup u = -20 x -5 x_dot" in out, out
    assert "OnlineGuard.unsafe(x, u)  median" in out
    monkeypatch.setattr(sys, "argv", ["guard_latency.py", "--calls", "5", "--lookahead", "1"])
    gl.main()
    assert "lookahead 1," in capsys.readouterr().out
    plain = REPO / "configs" / "cartpole.toml"
    monkeypatch.setattr(sys, "argv", ["guard_latency.py", "--config", str(plain)])
    with pytest.raises(SystemExit, match="safety and safety.guard must be enabled"):
        gl.main()
