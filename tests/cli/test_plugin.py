"""The plug-in example examples/heavy_pendulum.py (``system.kind = "python"``) through the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.systems.base import System
from examples.heavy_pendulum import HeavyPendulum
from pilco_cli.config import load_config
from pilco_cli.rundir import RunDir
from pilco_cli.systems import build_system
from pilco_cli.trials import read_trial
from tests.cli import fakesys
from tests.cli.conftest import PYTHON_SYSTEM, REPO, user_error

EXAMPLE = REPO / "examples" / "heavy_pendulum.toml"
TINY = (
    "system.horizon=1.0",
    "model.restarts=0",
    "model.max_iter=20",
    "policy.n_basis=5",
    "optimizer.max_iter=5",
)


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def sets(*items):
    out = []
    for item in items:
        out += ["--set", item]
    return out


def test_rk4_matches_a_tight_ode_solution():
    p = HeavyPendulum(dt=0.1, init_mean=[0.5, 2.0], init_std=[0.0, 0.0], noise_std=0.0)
    x = p.reset(np.random.default_rng(0))
    controls = np.random.default_rng(1).uniform(-6, 6, 30)  # beyond the bound: clipped to ±5
    for u in controls:
        uc = float(np.clip(u, -5.0, 5.0))
        ref = solve_ivp(
            lambda t, y, uc=uc: p.derivative(y, uc), (0.0, 0.1), x, rtol=1e-12, atol=1e-12
        ).y[:, -1]
        x = p.step(np.array([u]))
        np.testing.assert_allclose(x, ref, rtol=0, atol=1e-8)
    # the model itself: m l² θ̈ = u - b θ̇ - m g l sin θ, at a few points
    m, l, b, g = 1.5, 1.2, 0.1, 9.81
    for w, th, u in [(0.0, 0.0, 1.0), (1.0, np.pi / 2, 0.0), (-2.0, 3.0, -5.0)]:
        acc = (u - b * w - m * g * l * np.sin(th)) / (m * l**2)
        np.testing.assert_allclose(p.derivative(np.array([w, th]), u), [acc, w], rtol=1e-14)


def test_the_example_config_builds_the_plugin():
    config = load_config(EXAMPLE)
    assert (config.system.kind, config.system.entry) == (
        "python",
        "examples.heavy_pendulum:HeavyPendulum",
    )
    system = build_system(config, source=str(EXAMPLE))
    assert isinstance(system, HeavyPendulum) and isinstance(system, System)
    assert config.cost.length == system.length  # the cost's tip is the plug-in's tip
    # reset and noise come from the generator alone
    a, b = (system.reset(np.random.default_rng(3)) for _ in range(2))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a).max() < 0.5


def test_plugin_through_init_collect_fit_and_run(cli, tmp_path):
    run = tmp_path / "R"
    out = ok(cli("init", EXAMPLE, "--run", run, *sets(*TINY)))
    assert "initialised" in out
    ok(cli("collect", run, "--random"))
    ok(cli("fit", run))
    trial = read_trial(run / "trials" / "trial-000.mcap")
    assert trial.info.scenario == "examples.heavy_pendulum:HeavyPendulum"
    assert trial.steps == 10 and np.all(np.abs(trial.controls) <= 5.0)
    # the whole loop, one iteration: init, the random trial, fit, optimize, rollout
    loop = tmp_path / "L"
    out = ok(cli("run", EXAMPLE, "--run", loop, "-n", "1", *sets(*TINY)))
    assert "stopped after 1 iteration(s)" in out
    ledger = RunDir.open(loop).ledger
    assert [(t.source, t.iteration) for t in ledger.trials] == [("random", None), ("policy", 1)]
    assert all(ledger.iterations[1].stages[s].state == "done" for s in ("fit", "optimize"))
    assert (loop / "iter-001" / "policy.npz").is_file()
    # the loop's random trial is the one `pilco collect` recorded with the same seed
    np.testing.assert_array_equal(
        read_trial(loop / "trials" / "trial-000.mcap").states, trial.states
    )


def test_angle_indices_of_any_integral_type(cli, write, tmp_path):
    config = write("np.toml", PYTHON_SYSTEM.format(cls="NumpyAngles"))
    system = build_system(load_config(config))
    assert system.angle_indices == (1,) and type(system.angle_indices[0]) is int
    run = tmp_path / "R"
    ok(cli("init", config, "--run", run))
    ok(cli("collect", run, "--random"))
    ok(cli("fit", run))  # writes angle_indices into model.json
    bad = write("float.toml", PYTHON_SYSTEM.format(cls="FloatAngles"))
    err = user_error(cli("init", bad, "--run", tmp_path / "F"), "breaks the system protocol")
    assert "integer state indices" in err and "1.0 of type float" in err


def test_system_params_reach_the_class(tmp_path):
    default = build_system(load_config(EXAMPLE))
    assert (default.mass, default.length, default.friction) == (1.5, 1.2, 0.1)
    heavy = build_system(load_config(EXAMPLE, ["system.params.mass=3", "system.params.u_max=4.0"]))
    assert (heavy.mass, float(heavy.u_max[0]), heavy.length) == (3.0, 4.0, 1.2)
    u = np.array([2.0])
    a, b = (s.reset(np.random.default_rng(0)) for s in (default, heavy))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(default.step(u), heavy.step(u))  # the heavier one swings less


def one_line_error(result, *needles):
    err = user_error(result, *needles)
    assert err.count("\n") == 1, err
    return err


def test_bad_system_params_are_one_line_errors_naming_the_key(cli, tmp_path):
    run = tmp_path / "R"
    for items, needles in [
        (["system.params.mass=-1"], ["system.params.mass = -1: must be a positive number (kg)"]),
        (["system.params.length=0"], ["system.params.length = 0: must be a positive"]),
        (['system.params.mass="heavy"'], ["system.params.mass = 'heavy'"]),
        (["system.params.mas=2"], ["system.params.mas: HeavyPendulum takes no parameter 'mas'"]),
        (["system.params.dt=0.2"], ["--set system.params.dt=0.2", "set it there"]),
    ]:
        one_line_error(cli("init", EXAMPLE, "--run", run, *sets(*items)), *needles)
        assert not run.exists()
    mujoco = REPO / "configs" / "pendulum.toml"
    one_line_error(
        cli("init", mujoco, "--run", run, *sets("system.params.mass=2")),
        "system.params only applies to kind = 'python'",
    )


@pytest.mark.parametrize(
    "config, items, needles",
    [
        (
            REPO / "configs" / "pendulum.toml",
            ["cost.form=cartpole_tip"],
            ["the cost does not fit the system", "state named 'x'"],
        ),
        (
            REPO / "configs" / "cartpole.toml",
            ["cost.length=0.6"],
            ["cost.length = 0.6 m but the system's pole is 0.5 m long", "set cost.length = 0.5"],
        ),
        (
            EXAMPLE,
            ["system.params.length=1.0"],
            ["cost.length = 1.2 m but the system's pole is 1 m long", "set cost.length = 1"],
        ),
    ],
)
def test_cost_and_system_are_checked_at_init_and_run(cli, tmp_path, config, items, needles):
    for command in ("init", "run"):
        run = tmp_path / command
        one_line_error(cli(command, config, "--run", run, *sets(*items)), *needles)
        assert not run.exists()  # no run directory, no trial on the machine


def test_collect_checks_the_cost_before_the_first_trial(cli, write, tmp_path, monkeypatch):
    """A run whose class changed since init (or made before the check) is refused by collect."""
    run = tmp_path / "R"
    ok(cli("init", write("fake.toml", PYTHON_SYSTEM.format(cls="Pendulum")), "--run", run))
    monkeypatch.setattr(fakesys.Pendulum, "pole_length", 0.5, raising=False)
    one_line_error(cli("collect", run, "--random"), "cost.length = 1 m but the system's pole")
    one_line_error(cli("run", run), "cost.length = 1 m but the system's pole")
    assert RunDir.open(run).ledger.trials == [] and not list(run.glob("trials/*.mcap"))
    monkeypatch.undo()
    ok(cli("collect", run, "--random"))


def test_the_packaged_and_example_configs_fit_their_systems():
    for path in (REPO / "configs" / "cartpole.toml", REPO / "configs" / "pendulum.toml", EXAMPLE):
        config = load_config(path)
        system = build_system(config, source=str(path))
        assert np.isclose(config.cost.length, system.pole_length, rtol=1e-9)
