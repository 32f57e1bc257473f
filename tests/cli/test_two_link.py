"""The two-link scenarios' configs, cost forms and compatibility checks (configs/*.toml)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from core.cost import embed, links_tip_cost
from core.dataset import augment
from pilco_cli.build import build_cost, initial_policy, input_map
from pilco_cli.config import config_hash, load_config, to_toml, validate_config
from pilco_cli.errors import UserError
from pilco_cli.systems import build_system
from tests.cli.conftest import CARTPOLE, REPO

DP = REPO / "configs" / "double_pendulum.toml"
PB = REPO / "configs" / "pendubot.toml"
CDP = REPO / "configs" / "cart_double_pendulum.toml"
L07 = math.log(0.7)


def test_published_double_pendulum_settings():
    c = load_config(DP)
    s = c.system
    assert (s.name, s.dt, s.horizon, s.steps) == ("double_pendulum", 0.1, 3.0, 30)
    assert s.init_mean == [0.0] * 4 and s.init_std == [0.1, 0.1, 0.01, 0.01]
    assert s.noise_std == 0.01
    assert c.policy.n_basis == 100
    assert c.policy.init_log_lengthscales == pytest.approx([0, 0, L07, L07, L07, L07], abs=0)
    assert (c.cost.form, c.cost.width, c.cost.lengths) == ("double_pendulum_tip", 0.5, [0.5, 0.5])
    assert (c.optimizer.max_iter, c.optimizer.max_evals, c.optimizer.init_std_scale) == (
        150,
        None,
        1.0,
    )
    assert (c.loop.initial_random_trials, c.loop.iterations) == (1, 20)


def test_published_pendubot_settings():
    c = load_config(PB)
    s = c.system
    assert (s.name, s.dt, s.horizon, s.steps) == ("pendubot", 0.05, 3.0, 60)
    assert s.init_std == [0.1, 0.1, 0.01, 0.01]
    assert c.policy.n_basis == 200
    assert (c.cost.form, c.cost.width, c.cost.lengths) == ("double_pendulum_tip", 0.25, [0.5, 0.5])
    assert (c.optimizer.max_iter, c.optimizer.max_evals) == (150, 150 * 20)
    # the reference's optimiser and GP training (README: seed 1 learned with them)
    assert c.optimizer.method == "minimize-BFGS" and c.policy.lengthscale_range == []
    assert c.model.restarts == 0 and c.model.inducing == 600  # the README's deviation
    assert c.loop.iterations == 40


def test_published_cart_double_pendulum_settings():
    c = load_config(CDP)
    s = c.system
    assert (s.name, s.dt, s.horizon, s.steps) == ("cart_double_pendulum", 0.05, 5.0, 100)
    assert s.init_std == [0.1, 0.1, 0.1, 0.1, 0.01, 0.01]
    assert c.policy.n_basis == 200
    assert c.policy.init_log_lengthscales == pytest.approx([0] * 4 + [L07] * 4, abs=0)
    assert (c.cost.form, c.cost.width, c.cost.lengths) == (
        "cart_double_pendulum_tip",
        0.5,
        [0.6, 0.6],
    )
    assert c.loop.iterations == 40


@pytest.mark.parametrize("path", [DP, PB, CDP])
def test_every_value_commented_and_snapshot_round_trip(path, tmp_path):
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            assert "#" in line or lines[i - 1].startswith("#"), (path, line)
    c = load_config(path)
    snap = tmp_path / "config.toml"
    snap.write_text(to_toml(c, header="h"))
    c2 = load_config(snap)
    assert c2 == c and config_hash(c2) == config_hash(c)


@pytest.mark.parametrize("path", [DP, PB, CDP])
def test_cost_is_the_outer_tip_distance(path):
    """build_cost on the augmented state = the outer tip's distance from (0, l1 + l2), with the
    tip read from MuJoCo's own site (the physics' geometry, not the cost's)."""
    config = load_config(path)
    system = build_system(config)
    cost = build_cost(config, system)
    rng = np.random.default_rng(0)
    X = rng.uniform(-7.0, 7.0, (50, system.D))
    top = sum(system.link_lengths)
    want = []
    for x in X:
        system.set_state(x)
        tip = system.tip_position()
        d2 = tip[0] ** 2 + (tip[2] - top) ** 2
        want.append(1.0 - math.exp(-d2 / (2 * config.cost.width**2)))
    got = cost.evaluate(augment(X, system.angle_indices))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # and it is links_tip_cost embedded at [x?, sin θ1, cos θ1, sin θ2, cos θ2]
    imap = input_map(system)
    n_free = len(imap.nonangle_indices)
    cart = config.cost.form == "cart_double_pendulum_tip"
    idx = ([0] if cart else []) + list(range(n_free, n_free + 4))
    ref = embed(links_tip_cost(config.cost.lengths, config.cost.width, cart=cart), idx, imap.D_aug)
    np.testing.assert_allclose(cost.W, ref.W, atol=1e-15)
    np.testing.assert_array_equal(cost.z, ref.z)


@pytest.mark.parametrize("path", [DP, PB, CDP])
def test_initial_policy_has_every_output(path):
    config = load_config(path, ["policy.n_basis=7"])
    system = build_system(config)
    policy = initial_policy(config, system, np.random.default_rng(0))
    imap = input_map(system)
    m = np.zeros(imap.D_aug)
    out = policy(m, 0.01 * np.eye(imap.D_aug))
    assert out.M.shape == (imap.F,) and out.S.shape == (imap.F, imap.F)


def test_cost_lengths_must_be_the_links():
    with pytest.raises(UserError, match=r"cost.lengths = \[0.5, 0.6\] m .* set cost.lengths"):
        build_system(load_config(DP, ["cost.lengths=[0.5, 0.6]"]))
    with pytest.raises(UserError, match=r"links are \[0.6, 0.6\] m"):
        build_system(load_config(CDP, ["cost.lengths=[1.0, 1.0]"]))


def _with_cost(path, cost: dict):
    data = tomllib.loads(path.read_text())
    data["cost"] = cost
    return validate_config(data, source=str(path))


def test_two_link_forms_need_two_angles_and_x():
    two = {"form": "double_pendulum_tip", "lengths": [0.5, 0.5], "width": 0.5}
    with pytest.raises(UserError, match="exactly two angle states"):
        build_system(_with_cost(CARTPOLE, two))
    with pytest.raises(UserError, match="state named 'x'"):
        build_system(load_config(DP, ["cost.form=cart_double_pendulum_tip"]))
    with pytest.raises(UserError, match="exactly one angle state"):
        build_system(_with_cost(DP, {"form": "pendulum_tip", "length": 1.0}))


@pytest.mark.parametrize(
    "sets, needle",
    [
        (["cost.lengths=[0.5]"], "needs cost.lengths = [inner, outer]"),
        (["cost.length=0.5"], "cost.length only applies"),
        (["cost.form=pendulum_tip", "cost.length=1.0"], "cost.lengths only applies"),
    ],
)
def test_lengths_key_errors(sets, needle):
    with pytest.raises(UserError, match=needle.replace("[", r"\[").replace(".", r"\.")):
        load_config(DP, sets)
