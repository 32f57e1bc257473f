"""GymSystem: observation maps, angle continuity, Pendulum-v1 conventions, determinism, errors."""

from __future__ import annotations

import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces

from core.systems.base import System
from core.systems.gym_system import (
    OBSERVATION_MAPS,
    GymSystem,
    ObservationMap,
    ObsSlot,
    make_env,
    wrap_angle,
)
from tests.cli.conftest import REPO


def pendulum(**kwargs) -> GymSystem:
    kwargs.setdefault("init", "config")
    return GymSystem("Pendulum-v1", "pendulum_cos_sin_dot", **kwargs)


class FakeEnv:
    """A minimal environment object: x' = x + u (one entry), observation [x, cos x, sin x]."""

    def __init__(self, low=-1.0, high=1.0, dt=0.1, terminate_at=None, action_space=None):
        self.action_space = action_space or spaces.Box(low, high, (1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (3,), dtype=np.float64)
        self.dt, self.terminate_at, self.unwrapped = dt, terminate_at, self
        self.k, self.x = 0, 0.0

    def _obs(self):
        return np.array([self.x, np.cos(self.x), np.sin(self.x)])

    def reset(self, seed=None):
        self.k, self.x = 0, float(np.random.default_rng(seed).uniform(-1, 1))
        return self._obs(), {}

    def step(self, u):
        self.k += 1
        self.x += float(u[0])
        return self._obs(), 0.0, self.k == self.terminate_at, False, {}

    def close(self):
        pass


def test_observation_map_state_and_continuity():
    rng = np.random.default_rng(0)
    omap = ObservationMap(
        (
            ObsSlot("a", obs=3, scale=2.0, offset=-1.0),
            ObsSlot("phi", cos=1, sin=0, offset=0.5),
            ObsSlot("psi", obs=2, angle=True, scale=-1.0),
        )
    )
    assert omap.state_names == ("a", "phi", "psi") and omap.angle_indices == (1, 2)
    assert omap.obs_size == 4
    phi, o = rng.uniform(-3, 3, 5), rng.standard_normal((5, 4))
    o[:, 1], o[:, 0] = 1.7 * np.cos(phi), 1.7 * np.sin(phi)  # atan2 ignores the radius
    x = omap.state(o)
    assert x.shape == (5, 3)
    np.testing.assert_allclose(x[:, 0], 2.0 * o[:, 3] - 1.0, rtol=1e-15)
    np.testing.assert_allclose(x[:, 1], phi + 0.5, rtol=1e-14)
    np.testing.assert_allclose(x[:, 2], -o[:, 2], rtol=1e-15)
    # a continuous angle through several turns, observed as (cos, sin): recovered exactly
    theta = np.cumsum(rng.uniform(-0.3, 2.5, 40))  # steps below pi, several wraps
    trig = ObservationMap((ObsSlot("theta", cos=0, sin=1),))
    prev = None
    for th in theta:
        prev = trig.continuous(trig.state(np.array([np.cos(th), np.sin(th)])), prev)
        if th == theta[0]:
            np.testing.assert_allclose(prev, wrap_angle([th]), atol=1e-12)
            prev = prev - wrap_angle([th]) + th  # continue from the true start
    np.testing.assert_allclose(prev, [theta[-1]], atol=1e-10)
    assert np.all(wrap_angle([-np.pi, np.pi, 3 * np.pi + 0.1]) < np.pi)
    assert np.all(wrap_angle([-np.pi, np.pi, 3 * np.pi + 0.1]) >= -np.pi)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(cos=0), "both cos and sin"),
        (dict(obs=1, cos=0, sin=2), "either obs"),
        (dict(), "either obs"),
        (dict(obs=-1), ">= 0"),
        (dict(obs=0, scale=0.0), "non-zero"),
    ],
)
def test_bad_slots(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ObsSlot("x", **kwargs)


def test_pendulum_v1_attributes_and_convention():
    sys_ = pendulum(init_mean=[0.3, 0.2], init_std=[0.0, 0.0])
    assert isinstance(sys_, System)
    assert sys_.dt == sys_.env.unwrapped.dt == 0.05
    np.testing.assert_array_equal(sys_.u_max, [2.0])
    assert sys_.state_names == ("theta_dot", "theta") and sys_.angle_indices == (1,)
    assert sys_.control_names == ("torque",)
    x0 = sys_.reset(np.random.default_rng(1))
    np.testing.assert_allclose(x0, [0.3, 0.2])
    # pilco theta = 0 hangs down, which is Pendulum-v1's theta = pi
    th_g, w_g = sys_.env.unwrapped.state
    assert (th_g, w_g) == pytest.approx((0.2 - np.pi, 0.3))


def test_pendulum_v1_follows_its_equations_in_pilco_coordinates():
    """With θ = θ_g + π, Pendulum-v1 is θ̈ = -(3g / 2l) sin θ + 3u / (m l²) (θ = 0 down)."""
    g, m, l, dt = 10.0, 1.0, 1.0, 0.05
    sys_ = pendulum(init_mean=[6.0, 2.5], init_std=[0.0, 0.0])
    rng = np.random.default_rng(3)
    x = sys_.reset(rng)
    w, th = x
    for _ in range(80):  # 4 s spinning (mostly pushed on): passes upright, several turns
        u = rng.uniform(-1.0, 2.5)
        x = sys_.step(np.array([u]))
        uc = np.clip(u, -2.0, 2.0)
        w = np.clip(w + (-3 * g / (2 * l) * np.sin(th) + 3.0 / (m * l**2) * uc) * dt, -8, 8)
        th = th + w * dt
        np.testing.assert_allclose(x, [w, th], atol=2e-5)  # float32 observations
    assert abs(th - 2.5) > 2 * np.pi  # it did wrap, and the state stayed continuous


def test_same_generator_same_trial_and_noise():
    def trial(seed, init):
        sys_ = pendulum(init=init, init_mean=[0.0, 0.0], init_std=[0.2, 0.2], noise_std=0.01)
        rng = np.random.default_rng(seed)
        states = [sys_.reset(rng)]
        states += [sys_.step(np.array([u])) for u in np.linspace(-2, 2, 15)]
        return np.array(states)

    for init in ("config", "env"):
        a, b, c = trial(7, init), trial(7, init), trial(8, init)
        np.testing.assert_array_equal(a, b)
        assert np.abs(a - c).max() > 1e-3


def test_init_env_keeps_the_environment_reset():
    sys_ = pendulum(init="env", noise_std=0.0)
    for seed in range(5):
        x0 = sys_.reset(np.random.default_rng(seed))
        th_g, w_g = sys_.env.unwrapped.state
        assert x0 == pytest.approx([w_g, wrap_angle(th_g + np.pi)], abs=1e-6)
        assert -np.pi <= x0[1] < np.pi


def test_termination_is_recorded_and_ignored():
    sys_ = GymSystem(
        FakeEnv(terminate_at=3),
        ObservationMap((ObsSlot("x", obs=0), ObsSlot("phi", cos=1, sin=2))),
        noise_std=0.0,
    )
    assert sys_.control_names == ("u",) and sys_.dt == 0.1
    x = sys_.reset(np.random.default_rng(0))
    for k in range(6):
        x_next = sys_.step(np.array([0.9]))
        assert x_next[0] == pytest.approx(x[0] + 0.9) and x_next[1] == pytest.approx(x[1] + 0.9)
        x = x_next
        assert sys_.terminated_at == (None if k < 2 else 3)
    np.testing.assert_array_equal(sys_.step(np.array([5.0])) - x, [1.0, 1.0])  # clipped
    sys_.reset(np.random.default_rng(0))
    assert sys_.terminated_at is None


@pytest.mark.parametrize(
    "env, kwargs, message",
    [
        (FakeEnv(low=-1.0, high=2.0), {}, "symmetric"),
        (FakeEnv(low=-np.inf, high=np.inf), {}, "bounded"),
        (FakeEnv(action_space=spaces.Discrete(3)), {}, "one-dimensional Box"),
        (FakeEnv(dt=0.1), dict(dt=0.05), "dt = 0.05 s but the environment steps dt = 0.1"),
        (FakeEnv(dt=None), {}, "does not state its dt"),
        (FakeEnv(), dict(init="config"), "init = 'config'"),
        (FakeEnv(), dict(control_names=("a", "b")), "2 control names"),
        (FakeEnv(), dict(init_mean=[0.0]), "init_mean"),
    ],
)
def test_bad_environments(env, kwargs, message):
    omap = ObservationMap((ObsSlot("x", obs=0), ObsSlot("phi", cos=1, sin=2)))
    with pytest.raises(ValueError, match=message):
        GymSystem(env, omap, **kwargs)


def test_bad_ids_and_maps():
    with pytest.raises(ValueError, match="unknown observation map 'nope'.*pendulum_cos_sin_dot"):
        GymSystem(FakeEnv(), "nope")
    with pytest.raises(ValueError, match="reads index 4 but the environment observes 3"):
        GymSystem(FakeEnv(), ObservationMap((ObsSlot("x", obs=4),)))
    with pytest.raises(ValueError, match="cannot make the environment 'NoSuchEnv-v0'"):
        make_env("NoSuchEnv-v0")
    with pytest.raises(ValueError, match="not distinct"):
        ObservationMap((ObsSlot("x", obs=0), ObsSlot("x", obs=1)))
    assert set(OBSERVATION_MAPS) == {"pendulum_cos_sin_dot"}


def test_core_imports_without_gymnasium(monkeypatch):
    # importing core (and this module) does not import gymnasium
    code = (
        "import sys, core, core.systems, core.systems.gym_system; "
        "assert 'gymnasium' not in sys.modules, 'gymnasium imported'"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)
    # without the package, making an environment says how to install the extra
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[gym\]'"):
        make_env("Pendulum-v1")
    monkeypatch.undo()
    assert gymnasium.make  # still usable afterwards
