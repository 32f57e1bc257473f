"""Small numpy systems implementing the system protocol, for the ``kind = "python"`` tests.

They stand in for a user's own class (``system.entry = "tests.cli.fakesys:Pendulum"``).
"""

from __future__ import annotations

import numpy as np


class Pendulum:
    """A damped pendulum, semi-implicit Euler at 10 substeps: state [theta_dot, theta]."""

    state_names = ("theta_dot", "theta")
    control_names = ("torque",)
    angle_indices = (1,)

    def __init__(self, *, dt, init_mean, init_std, noise_std):
        self.dt = float(dt)
        self.u_max = np.array([2.0])
        self.init_mean, self.init_std = np.asarray(init_mean), np.asarray(init_std)
        self.noise_std = noise_std
        self._rng = None
        self._x = None

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        self._rng = rng
        self._x = self.init_mean + self.init_std * rng.standard_normal(2)
        return self._measure()

    def step(self, u: np.ndarray) -> np.ndarray:
        u = float(np.clip(u, -self.u_max, self.u_max)[0])
        h = self.dt / 10
        for _ in range(10):
            w, th = self._x
            w = w + h * (u - 0.05 * w - 9.81 * np.sin(th))
            self._x = np.array([w, th + h * w])
        return self._measure()

    def _measure(self) -> np.ndarray:
        return self._x + self.noise_std * self._rng.standard_normal(2)


class NaNPendulum(Pendulum):
    """Like :class:`Pendulum` but its measurement breaks down (NaN) after three steps."""

    def reset(self, rng):
        self._k = 0
        return super().reset(rng)

    def step(self, u):
        self._k += 1
        x = super().step(u)
        return np.full(2, np.nan) if self._k > 3 else x


class NumpyAngles(Pendulum):
    """Like :class:`Pendulum`, its angle index a numpy integer (as ``np.flatnonzero`` gives)."""

    angle_indices = tuple(np.flatnonzero([False, True]))


class FloatAngles(Pendulum):
    """Its angle index is a float: not an index."""

    angle_indices = (1.0,)


class NoStep:
    """Lacks ``step``: breaks the protocol."""

    dt = 0.1
    state_names = ("theta_dot", "theta")
    control_names = ("torque",)
    angle_indices = (1,)
    u_max = np.array([1.0])

    def __init__(self, **kwargs):
        pass

    def reset(self, rng):
        return np.zeros(2)


class NoKeywords:
    """Its constructor takes none of the documented keywords."""

    def __init__(self, port: str):
        self.port = port
