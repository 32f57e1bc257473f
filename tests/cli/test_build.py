"""pilco_cli.build: config → cost, initial policy and policy problem, against direct formulas."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from core.dataset import augment
from core.gp import GP, GPBlock
from core.learn import augmented_gaussian
from core.policy import LinearPolicy, RBFPolicy, VarianceJitter, init_rbf_policy
from pilco_cli.build import build_cost, initial_policy, input_map, policy_problem
from pilco_cli.config import load_config, validate_config
from pilco_cli.errors import UserError
from pilco_cli.systems import build_system
from tests.cli.conftest import CARTPOLE, PENDULUM


def setup(path, *sets):
    config = load_config(path, list(sets))
    return config, build_system(config)


def random_states(rng, n, D):
    """States spread over several turns of each angle and a metre of the cart."""
    return rng.uniform(-7.0, 7.0, (n, D))


def test_cartpole_tip_cost_is_the_tip_distance():
    config, system = setup(CARTPOLE)
    cost = build_cost(config, system)
    x = random_states(np.random.default_rng(0), 200, 4)
    # tip (x + l sin θ, -l cos θ), target (0, l); l = 0.5, width 0.25 (configs/cartpole.toml)
    l, w = 0.5, 0.25
    d2 = (x[:, 0] + l * np.sin(x[:, 3])) ** 2 + (-l * np.cos(x[:, 3]) - l) ** 2
    want = 1.0 - np.exp(-d2 / (2 * w**2))
    assert np.allclose(cost.evaluate(augment(x, (3,))), want, rtol=1e-12, atol=1e-14)
    # upright at x = 0 costs nothing; hanging costs almost 1
    up, down = np.array([[0.0, 0, 0, np.pi]]), np.array([[0.0, 0, 0, 0]])
    assert cost.evaluate(augment(up, (3,)))[0] == pytest.approx(0.0, abs=1e-15)
    assert cost.evaluate(augment(down, (3,)))[0] > 0.99


def test_pendulum_tip_and_quadratic_kind():
    x = random_states(np.random.default_rng(1), 200, 2)
    l, w = 1.0, 0.5
    d2 = (l * np.sin(x[:, 1])) ** 2 + (-l * np.cos(x[:, 1]) - l) ** 2
    config, system = setup(PENDULUM)
    got = build_cost(config, system).evaluate(augment(x, (1,)))
    assert np.allclose(got, 1.0 - np.exp(-d2 / (2 * w**2)), rtol=1e-12, atol=1e-14)
    config, system = setup(PENDULUM, "cost.kind=quadratic")
    got = build_cost(config, system).evaluate(augment(x, (1,)))
    assert np.allclose(got, d2 / w**2, rtol=1e-12, atol=1e-12)


def test_state_form_on_the_augmented_state():
    """Non-angle states compared directly, angles through (sin, cos) of the target angle."""
    target, weights, w = [0.5, 0.0, 1.0, np.pi], [1.0, 0.5, 0.1, 2.0], 0.3
    # the tip form's length must go: the file's config with [cost] replaced
    data = tomllib.loads(CARTPOLE.read_text())
    data["cost"] = {
        "kind": "saturating",
        "form": "state",
        "width": w,
        "target": target,
        "weights": weights,
    }
    config = validate_config(data, source="test")
    system = build_system(config)
    x = random_states(np.random.default_rng(2), 200, 4)
    t, ww = np.array(target), np.array(weights)
    d2 = (
        ww[0] * (x[:, 0] - t[0]) ** 2
        + ww[1] * (x[:, 1] - t[1]) ** 2
        + ww[2] * (x[:, 2] - t[2]) ** 2
        + ww[3] * ((np.sin(x[:, 3]) - np.sin(t[3])) ** 2 + (np.cos(x[:, 3]) - np.cos(t[3])) ** 2)
    )
    got = build_cost(config, system).evaluate(augment(x, (3,)))
    assert np.allclose(got, 1.0 - np.exp(-d2 / (2 * w**2)), rtol=1e-12, atol=1e-14)
    data["cost"]["kind"] = "quadratic"
    config = validate_config(data, source="test")
    got = build_cost(config, system).evaluate(augment(x, (3,)))
    assert np.allclose(got, d2 / w**2, rtol=1e-12, atol=1e-12)


def test_tip_form_needs_its_states():
    config, system = load_config(PENDULUM, ["cost.form=cartpole_tip"]), setup(PENDULUM)[1]
    with pytest.raises(UserError, match="needs a \\(non-angle\\) state named 'x'"):
        build_cost(config, system)
    # building the system checks it already, naming the file
    with pytest.raises(UserError, match="pendulum.toml: the cost does not fit the system: "):
        build_system(config, source=str(PENDULUM))


def test_initial_rbf_policy_as_published():
    config, system = setup(CARTPOLE, "policy.n_basis=7")
    imap = input_map(system)
    policy = initial_policy(config, system, np.random.default_rng(5))
    assert isinstance(policy, RBFPolicy)
    assert (policy.n_basis, policy.D, policy.F) == (7, 5, 1)
    assert np.array_equal(policy.log_ell, config.policy.init_log_lengthscales)
    mu0, Sigma0 = np.zeros(4), np.diag(np.full(4, 0.1**2))
    ref = init_rbf_policy(
        np.random.default_rng(5),
        *augmented_gaussian(mu0, Sigma0, imap),
        7,
        1,
        np.array(config.policy.init_log_lengthscales),
        0.1,
    )
    assert np.array_equal(policy.params, ref.params)
    # unset log length scales are zeros
    config, system = setup(PENDULUM)
    config = config.model_copy(
        update={"policy": config.policy.model_copy(update={"init_log_lengthscales": None})}
    )
    assert np.array_equal(
        initial_policy(config, system, np.random.default_rng(0)).log_ell, [0.0] * 3
    )


def test_initial_linear_policy():
    config, system = setup(CARTPOLE, "policy.kind=linear", "policy.init_target_std=0.01")
    policy = initial_policy(config, system, np.random.default_rng(3))
    assert isinstance(policy, LinearPolicy) and policy.A.shape == (1, 5)
    assert np.array_equal(policy.b, [0.0]) and 0 < np.abs(policy.A).max() < 0.05
    rng = np.random.default_rng(3)
    assert np.array_equal(policy.A, 0.01 * rng.standard_normal((1, 5)))


def small_gp(rng, D_in, E):
    X = rng.standard_normal((8, D_in))
    Y = rng.standard_normal((8, E))
    return GP(X, Y, np.zeros((E, D_in)), np.zeros(E), np.full(E, -2.0))


def test_policy_problem():
    config, system = setup(CARTPOLE, "model.propagation=linearization", "cost.exploration=-0.2")
    gp = small_gp(np.random.default_rng(0), 6, 4)
    problem = policy_problem(config, system, gp)
    assert problem.H == 40 and problem.exploration == -0.2
    assert np.array_equal(problem.mu0, np.zeros(4))
    assert np.array_equal(problem.Sigma0, np.diag(np.full(4, 0.1**2)))
    assert np.array_equal(problem.u_max, [10.0])
    assert isinstance(problem.dynamics, GPBlock) and problem.dynamics.mode == "linearization"
    assert problem.imap.angle_indices == (3,) and problem.imap.gp_dim == 6
    # J of a policy is finite and the prediction has the horizon's length
    policy = initial_policy(config, system, np.random.default_rng(1))
    pred = problem.predict(policy)
    assert pred.mu.shape == (41, 4) and np.isfinite(pred.J)


def test_policy_variance_jitter_reaches_the_problem():
    """policy.variance_jitter (default 0) is the problem's; with it J is the jittered policy's."""
    config, system = setup(CARTPOLE)
    gp = small_gp(np.random.default_rng(0), 6, 4)
    assert config.policy.variance_jitter == 0.0
    assert policy_problem(config, system, gp).variance_jitter == 0.0
    config_j, _ = setup(CARTPOLE, "policy.variance_jitter=1e-6")
    problem = policy_problem(config_j, system, gp)
    assert problem.variance_jitter == 1e-6
    policy = initial_policy(config, system, np.random.default_rng(1))
    wrapped = policy_problem(config, system, gp).predict(VarianceJitter(policy, 1e-6))
    assert problem.predict(policy).J == wrapped.J


def test_policy_problem_needs_every_state_predicted():
    config, system = setup(CARTPOLE, "model.targets=['x', 'x_dot', 'theta']")
    with pytest.raises(UserError, match="predicting the change of every state"):
        policy_problem(config, system, small_gp(np.random.default_rng(0), 6, 3))
