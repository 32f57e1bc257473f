"""A system plug-in in plain numpy: a heavy pendulum, for ``system.kind = "python"``.

It shows what a class needs to stand in for the "physical world" (the protocol of
:mod:`core.systems.base`); a class that drives a real machine has the same shape, with
``reset`` and ``step`` talking to the hardware instead of integrating an ODE. Use it with
``examples/heavy_pendulum.toml``::

    PYTHONPATH=. pilco run examples/heavy_pendulum.toml

(``PYTHONPATH=.`` from the repository root makes ``examples.heavy_pendulum`` importable;
a package of your own that is installed needs nothing.)

Model
-----
A point mass m on a massless rod of length l, hinged at a pivot with viscous friction b,
driven by a torque u at the pivot:

    m l² θ̈ = u - b θ̇ - m g l sin θ,

θ = 0 hanging down, θ = π upright, positive θ swinging the tip towards +x, so the tip is at
``(l sin θ, -l cos θ)`` from the pivot (``cost.form = "pendulum_tip"``, ``cost.length = l``).
It is heavier, longer and more damped than the packaged MuJoCo pendulum (a 1 kg, 1 m uniform
rod with friction 0.01 and |u| <= 2.5 N m), and its torque bound (5 N m) is below the m g l =
17.7 N m that holding it horizontal would take, so it must be swung up.

State ``[theta_dot, theta]`` (rad/s, rad), control ``[torque]`` (N m). The control is held
for ``dt``; the ODE is integrated by classical Runge-Kutta (RK4) with :data:`SUBSTEPS` steps
per ``dt``. Measurements add Gaussian noise of standard deviation ``noise_std``.
"""

from __future__ import annotations

import numpy as np

from core.systems.base import ParamError

__all__ = ["PARAMS", "HeavyPendulum"]

#: RK4 steps per control period.
SUBSTEPS = 10


#: The physical parameters: name -> (default, smallest allowed value, unit). A parameter is
#: a finite number; only ``friction`` may be 0.
PARAMS = {
    "mass": (1.5, "positive", "kg"),
    "length": (1.2, "positive", "m"),
    "friction": (0.1, "non-negative", "N m s / rad"),
    "gravity": (9.81, "positive", "m/s²"),
    "u_max": (5.0, "positive", "N m"),
}


def _param(name: str, value) -> float:
    """``value`` as the float of parameter ``name``, or :class:`ParamError` saying why not."""
    _, sign, unit = PARAMS[name]
    ok = isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value)
    if not ok or value < 0 or (sign == "positive" and value == 0):
        raise ParamError(name, f"must be a {sign} number ({unit}), got {value!r}")
    return float(value)


class HeavyPendulum:
    """A damped point-mass pendulum implementing :class:`core.systems.base.System`.

    pilco builds it as ``HeavyPendulum(dt=..., init_mean=..., init_std=..., noise_std=...,
    **params)`` from the config's ``[system]`` section, ``params`` being the
    ``[system.params]`` table (any of mass, length, friction, gravity, u_max; the others keep
    their defaults). ``pole_length`` is ``length``: the tip cost's ``cost.length`` must equal
    it, which pilco checks at ``pilco init``.

    Parameters
    ----------
    dt : float
        Control period, s.
    init_mean : array_like of shape (2,)
        Mean of the initial state [theta_dot, theta].
    init_std : array_like of shape (2,)
        Standard deviation of the initial state.
    noise_std : float or array_like of shape (2,)
        Standard deviation of the measurement noise.
    mass, length, friction, gravity, u_max : float, optional
        m (kg), l (m), b (N m s / rad), g (m/s²) and the torque bound (N m); defaults in
        :data:`PARAMS`.

    Raises
    ------
    ParamError
        For a parameter that is not a finite number of the allowed sign.
    """

    state_names = ("theta_dot", "theta")
    control_names = ("torque",)
    angle_indices = (1,)

    def __init__(
        self,
        *,
        dt,
        init_mean,
        init_std,
        noise_std,
        mass=PARAMS["mass"][0],
        length=PARAMS["length"][0],
        friction=PARAMS["friction"][0],
        gravity=PARAMS["gravity"][0],
        u_max=PARAMS["u_max"][0],
    ):
        self.dt = float(dt)
        self.mass, self.length = _param("mass", mass), _param("length", length)
        self.friction, self.gravity = _param("friction", friction), _param("gravity", gravity)
        self.u_max = np.array([_param("u_max", u_max)])
        self.init_mean = np.asarray(init_mean, dtype=np.float64)
        self.init_std = np.asarray(init_std, dtype=np.float64)
        self.noise_std = np.broadcast_to(np.asarray(noise_std, dtype=np.float64), (2,))
        if self.init_mean.shape != (2,) or self.init_std.shape != (2,):
            raise ValueError("init_mean and init_std need 2 entries: [theta_dot, theta]")
        self._rng: np.random.Generator | None = None
        self._x: np.ndarray | None = None

    @property
    def pole_length(self) -> float:
        """Distance from the pivot to the tip, m (the ``length`` parameter)."""
        return self.length

    def derivative(self, x: np.ndarray, u: float) -> np.ndarray:
        """dx/dt = [θ̈, θ̇] of the state ``x = [θ̇, θ]`` under the torque ``u``.

        Parameters
        ----------
        x : ndarray of shape (2,)
        u : float

        Returns
        -------
        ndarray of shape (2,)
        """
        w, th = x
        m, l, b, g = self.mass, self.length, self.friction, self.gravity
        return np.array([(u - b * w - m * g * l * np.sin(th)) / (m * l**2), w])

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Draw x0 ~ N(init_mean, diag(init_std²)) from ``rng`` and return it measured."""
        self._rng = rng
        self._x = self.init_mean + self.init_std * rng.standard_normal(2)
        return self._measure()

    def step(self, u: np.ndarray) -> np.ndarray:
        """Hold ``u`` (clipped to ±u_max) for ``dt``: :data:`SUBSTEPS` RK4 steps.

        Steps
        -----
        1. Clip the torque.
        2. Integrate with RK4, ``h = dt / SUBSTEPS``.
        3. Return the measured state.
        """
        if self._x is None:
            raise RuntimeError("HeavyPendulum.step before reset")
        # 1) clip
        u = float(np.clip(np.asarray(u, dtype=np.float64).reshape(-1), -self.u_max, self.u_max)[0])
        # 2) RK4
        h, x = self.dt / SUBSTEPS, self._x
        for _ in range(SUBSTEPS):
            k1 = self.derivative(x, u)
            k2 = self.derivative(x + 0.5 * h * k1, u)
            k3 = self.derivative(x + 0.5 * h * k2, u)
            k4 = self.derivative(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        self._x = x
        # 3) measure
        return self._measure()

    def _measure(self) -> np.ndarray:
        return self._x + self.noise_std * self._rng.standard_normal(2)
