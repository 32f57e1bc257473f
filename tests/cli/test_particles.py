"""``model.propagation = "particles"`` through the CLI: a tiny pendulum run end to end (full and
sparse GP), resuming it, the report and the recording, and the error without JAX."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from pilco_cli.artifacts import load_policy, load_prediction
from pilco_cli.rundir import RunDir
from tests.cli.conftest import PENDULUM, user_error
from tests.cli.test_run import assert_same_run, env, ok, tiny

#: The tiny pendulum of tests/cli/test_run.py (1 s trials, 2 iterations) with 30 particles.
PARTICLES = ("model.propagation=particles", "model.particles=30", "optimizer.restarts=0")
#: ``python -c MAIN ARGS...`` runs ``pilco ARGS...``; with BLOCK_JAX set, where JAX cannot be
#: imported.
MAIN = (
    "import os, sys\n"
    "if os.environ.get('BLOCK_JAX'): sys.modules['jax'] = None\n"
    "from pilco_cli.app import main\n"
    "sys.argv = ['pilco', *sys.argv[1:]]\n"
    "main()\n"
)


def test_run_with_particles_end_to_end_and_resumed(cli, tmp_path, monkeypatch):
    ref, run = tmp_path / "ref", tmp_path / "R"
    out = ok(cli("run", PENDULUM, "--run", ref, *tiny(*PARTICLES)))
    assert "stopped after 2 iteration(s)" in out
    ledger = RunDir.open(ref).ledger
    H, D = 10, 2
    for it in (1, 2):
        assert ledger.iterations[it].stages["optimize"].state == "done"
        arrays, doc = load_prediction(ref / f"iter-00{it}" / "prediction.npz")
        assert arrays["mu"].shape == (H + 1, D) and arrays["Sigma"].shape == (H + 1, D, D)
        assert doc["propagation"] == "particles" and doc["particles"] == 30
        # the per-step covariance of a cloud: symmetric, positive semi-definite
        S = arrays["Sigma"]
        assert np.allclose(S, np.swapaxes(S, 1, 2))
        assert np.linalg.eigvalsh(S).min() >= -1e-12
        _, pdoc = load_policy(ref / f"iter-00{it}" / "policy.npz")
        assert pdoc["propagation"] == "particles" and pdoc["particles"] == 30
        assert pdoc["particle_noise"] is False
        assert pdoc["J"] <= pdoc["J0"]
    # stopped after one iteration (in another process) and resumed: the same run, bit for bit
    args = ["run", str(PENDULUM), "--run", str(run), *tiny(*PARTICLES), "--iterations", "1"]
    r = subprocess.run(
        [sys.executable, "-c", MAIN, *args], env=env(), capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert sorted(RunDir.open(run).ledger.iterations) == [1]
    ok(cli("run", run, "--iterations", 2))
    assert_same_run(run, ref, (1, 2))
    # optimising again rewrites the same policy (J(θ) is a deterministic function)
    before = (ref / "iter-002" / "policy.npz").read_bytes()
    ok(cli("optimize", ref, "--iteration", 2, "--force"))
    _, a = load_policy(ref / "iter-002" / "policy.npz")
    assert (ref / "iter-002" / "policy.npz").read_bytes() == before, a
    # the report and the recording work unchanged
    ok(cli("report", ref))
    assert (ref / "report" / "index.html").is_file()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    ok(cli("view", ref))
    assert (ref / "recording.rrd").is_file()


def test_run_with_particles_on_the_sparse_gp_and_a_wider_start(cli, tmp_path):
    run = tmp_path / "S"
    sparse = ("model.kind=sparse", "model.inducing=6", "loop.iterations=1")
    wide = ("optimizer.init_std_scale=1.5",)
    ok(cli("run", PENDULUM, "--run", run, *tiny(*PARTICLES, *sparse, *wide)))
    arrays, doc = load_prediction(run / "iter-001" / "prediction.npz")
    assert doc["propagation"] == "particles" and np.all(np.isfinite(arrays["Sigma"]))
    _, pdoc = load_policy(run / "iter-001" / "policy.npz")
    assert pdoc["J"] <= pdoc["J0"]
    # J is optimised for the wider start, the prediction is the trials' own (same numbers)
    assert pdoc["predicted_J"] == float(arrays["J"]) != pdoc["J"]
    assert RunDir.open(run).ledger.iterations[1].stages["fit"].figures.get("M") == 6


def test_refitted_particles_are_recorded_and_reproducible(cli, tmp_path):
    """``model.particle_refit``: the cloud refitted every step (its own draw of normals after
    the particles' z0 and eps); policy.json and prediction.json say so, the prediction
    differs from the free particles' and ``optimize --force`` rewrites it bit for bit."""
    free, refit = tmp_path / "free", tmp_path / "refit"
    one = ("loop.iterations=1",)
    ok(cli("run", PENDULUM, "--run", free, *tiny(*PARTICLES, *one)))
    ok(cli("run", PENDULUM, "--run", refit, *tiny(*PARTICLES, *one, "model.particle_refit=true")))
    a_free, d_free = load_prediction(free / "iter-001" / "prediction.npz")
    a, d = load_prediction(refit / "iter-001" / "prediction.npz")
    assert d["refit"] is True and d_free["refit"] is False
    _, pdoc = load_policy(refit / "iter-001" / "policy.npz")
    assert pdoc["refit"] is True and pdoc["J"] <= pdoc["J0"]
    # the same start: the first particles are the same draw, the later clouds are not
    np.testing.assert_array_equal(a["mu"][0], a_free["mu"][0])
    assert not np.allclose(a["mu"][-1], a_free["mu"][-1])
    before = (refit / "iter-001" / "policy.npz").read_bytes()
    ok(cli("optimize", refit, "--iteration", 1, "--force"))
    assert (refit / "iter-001" / "policy.npz").read_bytes() == before


def test_policy_dropout_is_optimised_on_and_not_predicted_with(cli, tmp_path):
    """``model.particle_dropout``: J optimised with the masks, the prediction without them
    (rebuilt here from the run's files), recorded, and rewritten bit for bit."""
    from pilco_cli.artifacts import load_model
    from pilco_cli.build import particle_numbers, policy_problem
    from pilco_cli.systems import build_system

    run = tmp_path / "D"
    sets = (*PARTICLES, "loop.iterations=1", "model.particle_dropout=0.25")
    ok(cli("run", PENDULUM, "--run", run, *tiny(*sets)))
    policy, pdoc = load_policy(run / "iter-001" / "policy.npz")
    arrays, _ = load_prediction(run / "iter-001" / "prediction.npz")
    assert pdoc["policy_dropout"] == 0.25 and pdoc["J"] <= pdoc["J0"]
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    gp = load_model(run / "iter-001" / "model.npz")
    numbers = particle_numbers(config, system, rd.rng("optimize", 1))
    assert numbers.drop.shape == (10, 30, config.policy.n_basis)
    plain = policy_problem(config, system, gp, numbers=numbers)
    dropped = policy_problem(config, system, gp, numbers=numbers, dropout=True)
    scale = config.optimizer.init_std_scale
    assert pdoc["predicted_J"] == float(arrays["J"]) == plain.predict(policy).J
    wide = policy_problem(config, system, gp, std_scale=scale, numbers=numbers, dropout=True)
    assert pdoc["J"] == wide.predict(policy).J != plain.predict(policy).J
    assert dropped.predict(policy).J != plain.predict(policy).J
    before = (run / "iter-001" / "policy.npz").read_bytes()
    ok(cli("optimize", run, "--iteration", 1, "--force"))
    assert (run / "iter-001" / "policy.npz").read_bytes() == before


def test_adam_on_gp_particles_common_numbers_keeps_the_best_and_is_reproducible(cli, tmp_path):
    """``optimizer.method = "Adam"`` on common random numbers: ``adam_steps + 1`` evaluations
    traced, the best evaluated policy kept (its J is the trace's lowest, never above J0),
    recorded in policy.json, and ``optimize --force`` rewrites it bit for bit."""
    run = tmp_path / "A"
    sets = (*PARTICLES, "loop.iterations=1", "optimizer.method=Adam", "optimizer.adam_steps=12")
    ok(cli("run", PENDULUM, "--run", run, *tiny(*sets)))
    _, pdoc = load_policy(run / "iter-001" / "policy.npz")
    trace = [json.loads(x) for x in (run / "iter-001" / "optimize.jsonl").read_text().splitlines()]
    assert pdoc["n_evals"] == len(trace) == 13
    assert pdoc["J"] == min(t["J"] for t in trace) <= pdoc["J0"] == trace[0]["J"]
    assert pdoc["J"] < pdoc["J0"]  # 12 steps of 0.01 on a smooth J move it
    opt = pdoc["optimizer"]
    assert (opt["method"], opt["steps"], opt["learning_rate"]) == ("Adam", 12, 0.01)
    assert (opt["lr_decay"], opt["resample"], opt["max_iter"]) == ("constant", False, None)
    assert pdoc["message"] == "Adam: 12 steps of learning rate 0.01"
    before = (run / "iter-001" / "policy.npz").read_bytes()
    out = ok(cli("optimize", run, "--iteration", 1, "--force"))
    assert "Adam, 12 steps of learning rate 0.01" in out
    assert (run / "iter-001" / "policy.npz").read_bytes() == before


def test_adam_on_gp_particles_with_resampled_numbers_and_dropout(cli, tmp_path):
    """``optimizer.resample``: each step's gradient on its own draw (MC-PILCO's stochastic
    gradient, with fresh policy-dropout masks), the last iterate kept, J at the start and at
    the end on the stage's own numbers; the per-step problems are those of seed and step
    only, and the stage is reproduced bit for bit."""
    from pilco_cli.artifacts import load_model
    from pilco_cli.build import particle_numbers, policy_problem
    from pilco_cli.stages.optimize import _particle_resample
    from pilco_cli.systems import build_system

    run = tmp_path / "R"
    sets = (
        *PARTICLES,
        "loop.iterations=1",
        "optimizer.method=Adam",
        "optimizer.adam_steps=8",
        "optimizer.resample=true",
        "optimizer.lr_decay=cosine",
        "model.particle_dropout=0.25",
    )
    ok(cli("run", PENDULUM, "--run", run, *tiny(*sets)))
    policy, pdoc = load_policy(run / "iter-001" / "policy.npz")
    trace = [json.loads(x) for x in (run / "iter-001" / "optimize.jsonl").read_text().splitlines()]
    assert len(trace) == pdoc["n_evals"] == 9
    assert pdoc["optimizer"]["resample"] is True and pdoc["optimizer"]["lr_decay"] == "cosine"
    assert "each on its own random numbers" in pdoc["message"]
    # the kept policy is the last iterate: its J on the stage's numbers is the trace's last
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    gp = load_model(run / "iter-001" / "model.npz")
    rng = rd.rng("optimize", 1)
    numbers = particle_numbers(config, system, rng)
    scale = config.optimizer.init_std_scale
    plan = policy_problem(config, system, gp, std_scale=scale, numbers=numbers, dropout=True)
    assert pdoc["J"] == trace[-1]["J"] == plan.predict(policy).J
    # step k's problem: its own particles and masks, a function of the seed and k
    resample = _particle_resample(config, system, plan, int(rng.integers(2**63)))
    p1, p2, again = resample(1), resample(2), resample(1)
    assert not np.array_equal(p1.numbers.eps, p2.numbers.eps)
    assert not np.array_equal(p1.numbers.drop, numbers.drop)
    np.testing.assert_array_equal(p1.numbers.eps, again.numbers.eps)
    np.testing.assert_array_equal(p1.numbers.drop, again.numbers.drop)
    assert p1.predict(policy).J == again.predict(policy).J != plan.predict(policy).J
    before = (run / "iter-001" / "policy.npz").read_bytes()
    ok(cli("optimize", run, "--iteration", 1, "--force"))
    assert (run / "iter-001" / "policy.npz").read_bytes() == before


def test_adam_outside_the_gp_particles_is_refused(cli, tmp_path):
    for extra, needle in (
        ((), "needs model.propagation = 'particles'"),
        (("model.kind=bnn",), "bnn.policy_steps"),
    ):
        args = ["init", PENDULUM, "--run", tmp_path / "X", "--set", "optimizer.method=Adam"]
        for item in extra:
            args += ["--set", item]
        err = user_error(cli(*args), "optimizer.method = 'Adam'", needle)
        assert len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "X").exists()


def test_policy_dropout_without_gp_particles_or_rbf_is_refused(cli, tmp_path):
    for extra, needle in (
        ((), "needs model.propagation = 'particles'"),
        (("model.propagation=particles", "policy.kind=linear"), "policy.kind = 'linear' has none"),
    ):
        args = ["init", PENDULUM, "--run", tmp_path / "X", "--set", "model.particle_dropout=0.2"]
        for item in extra:
            args += ["--set", item]
        err = user_error(cli(*args), "model.particle_dropout = 0.2", needle)
        assert len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "X").exists()


def test_particles_with_safety_is_refused(cli, tmp_path):
    res = cli(
        "init",
        PENDULUM,
        "--run",
        tmp_path / "X",
        "--set",
        "model.propagation=particles",
        "--set",
        "safety.enabled=true",
        "--set",
        "safety.constraints=[{state = 'theta_dot', low = -20.0, high = 20.0}]",
    )
    user_error(res, "safety.enabled = true needs moment matching", "model.propagation")


def test_particles_without_jax_is_one_clear_error(cli, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "jax", None)  # `import jax` now raises ImportError
    res = cli("init", PENDULUM, "--run", tmp_path / "X", "--set", "model.propagation=particles")
    err = user_error(res, "model.propagation = 'particles' needs JAX", "pip install 'pilco[deep]'")
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "X").exists()
    # everything else does not need it
    ok(cli("init", PENDULUM, "--run", tmp_path / "Y"))


def test_moment_matching_never_imports_jax(tmp_path):
    """A whole (tiny) moment-matching run in a process where JAX cannot be imported."""
    args = ["run", str(PENDULUM), "--run", str(tmp_path / "M"), *tiny("loop.iterations=1")]
    r = subprocess.run(
        [sys.executable, "-c", MAIN, *args],
        env=env(BLOCK_JAX="1"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "stopped after 1 iteration(s)" in r.stdout


def test_the_configs_step_size_schedules_are_adams():
    """``LrDecay`` (the config's, named there so that loading a config needs no JAX) lists
    exactly the schedules that :func:`core.deep.learning_rate_at` takes."""
    import typing

    from core.deep import LR_DECAYS
    from pilco_cli.config import LrDecay

    assert typing.get_args(LrDecay) == LR_DECAYS
