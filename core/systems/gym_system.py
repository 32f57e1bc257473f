"""Gymnasium environments as PILCO systems (optional extra: ``pip install -e '.[gym]'``).

:class:`GymSystem` wraps an environment with a continuous (``Box``) action space so that it
implements :class:`core.systems.base.System`. Gymnasium is imported only when an environment
is made from its id (:func:`make_env`), so ``core`` imports and works without the extra.

Observation → state
-------------------
PILCO wants a state whose changes the GP can learn; Gymnasium environments often observe an
angle as ``(cos θ, sin θ)``. An :class:`ObservationMap` turns the observation vector ``o`` into
the PILCO state ``x``, one :class:`ObsSlot` per state dimension:

* a plain slot ``x_i = scale · o[obs] + offset``;
* an angle slot ``x_i = scale · atan2(o[sin], o[cos]) + offset`` (or ``o[obs]`` with
  ``angle=True``), made continuous along the trial: the first state's angles are wrapped into
  [-π, π), every later one is the previous angle plus the wrapped difference, so the GP's
  targets Δθ are the true per-step changes (this assumes |Δθ| < π per control step).

Named maps are in :data:`OBSERVATION_MAPS`. ``"pendulum_cos_sin_dot"`` is for ``Pendulum-v1``
(observation ``(cos θ_g, sin θ_g, θ̇)``, θ_g = 0 upright): state ``[theta_dot, theta]`` with
``theta = θ_g + π`` so that, as in the rest of pilco, θ = 0 hangs down and θ = ±π is upright;
``theta_dot`` is unchanged (adding a constant keeps the sense of rotation). The pole tip is
then at ``(l sin θ, -l cos θ)`` relative to the pivot up to a mirror image, which leaves the
distance from the upright target unchanged, so ``cost.form = "pendulum_tip"`` with
``length = 1.0`` (the environment's l) is the right cost.

Initial state
-------------
``init="env"`` keeps the environment's own reset distribution (``Pendulum-v1``: θ_g uniform
in [-π, π], θ̇ uniform in [-1, 1]); the caller's ``init_mean`` / ``init_std`` should then
describe it, because the planner assumes x0 ~ N(init_mean, diag(init_std²)).
``init="config"`` draws x0 from that Gaussian and writes it into the environment's state; it
needs a map with ``env_state`` (the named maps for classic-control environments whose
``env.unwrapped.state`` holds the physical state).

Episode ends
------------
A trial lasts as long as the caller steps it: the environment's truncation (time limit) and
termination flags are ignored and the environment keeps being stepped (its physics keeps
integrating; ``Pendulum-v1`` never terminates). The step of the first termination of the
current trial is kept in :attr:`GymSystem.terminated_at` so that a caller can check.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

__all__ = ["OBSERVATION_MAPS", "GymSystem", "ObsSlot", "ObservationMap", "make_env", "wrap_angle"]

#: The install hint of the optional dependency.
INSTALL_HINT = "install the extra: pip install -e '.[gym]' (or pip install 'gymnasium>=0.29')"
#: Relative tolerance between a requested dt and the environment's own.
_DT_RTOL = 1e-9
#: Relative tolerance of the action space's symmetry, |low + high| <= tol · high.
_SYM_RTOL = 1e-6


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-π, π), elementwise."""
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class ObsSlot:
    """Where one PILCO state dimension comes from in the observation vector ``o``.

    Attributes
    ----------
    name : str
        The state's name.
    obs : int or None
        Index of a plain observation entry (``x = scale · o[obs] + offset``).
    cos, sin : int or None
        Indices of the cosine and sine of an angle (``x = scale · atan2(o[sin], o[cos]) +
        offset``); both or neither, and not together with ``obs``.
    angle : bool
        Whether the state is an angle (implied by ``cos`` / ``sin``; set it for an angle
        observed directly through ``obs``).
    scale, offset : float
        Affine map to the state's unit and origin (e.g. ``offset = π`` moves θ = 0 from upright
        to hanging down).
    """

    name: str
    obs: int | None = None
    cos: int | None = None
    sin: int | None = None
    angle: bool = False
    scale: float = 1.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        trig = (self.cos is not None, self.sin is not None)
        if trig[0] != trig[1]:
            raise ValueError(f"state {self.name!r}: give both cos and sin indices, or neither")
        if trig[0] == (self.obs is not None):
            raise ValueError(
                f"state {self.name!r}: give either obs (a plain entry) or cos and sin (an angle)"
            )
        if any(i is not None and i < 0 for i in (self.obs, self.cos, self.sin)):
            raise ValueError(f"state {self.name!r}: observation indices must be >= 0")
        if not (math.isfinite(self.scale) and self.scale != 0 and math.isfinite(self.offset)):
            raise ValueError(
                f"state {self.name!r}: scale must be finite and non-zero, offset finite"
            )
        if trig[0]:
            object.__setattr__(self, "angle", True)

    @property
    def indices(self) -> tuple[int, ...]:
        """The observation indices this slot reads."""
        return tuple(i for i in (self.obs, self.cos, self.sin) if i is not None)


@dataclass(frozen=True)
class ObservationMap:
    """Observation vector → PILCO state, one :class:`ObsSlot` per state dimension.

    Attributes
    ----------
    slots : tuple of ObsSlot
        The D state dimensions in PILCO order.
    control_names : tuple of str or None
        Names of the F controls (None: ``u`` for one control, ``u0, u1, ...`` otherwise).
    env_state : callable or None
        State x of shape (D,) → the environment's ``unwrapped.state`` (for ``init="config"``).
    """

    slots: tuple[ObsSlot, ...]
    control_names: tuple[str, ...] | None = None
    env_state: Callable[[np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "slots", tuple(self.slots))
        names = self.state_names
        if not names:
            raise ValueError("an observation map needs at least one state")
        if len(set(names)) != len(names):
            raise ValueError(f"state names {names} are not distinct")

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.slots)

    @property
    def angle_indices(self) -> tuple[int, ...]:
        return tuple(i for i, s in enumerate(self.slots) if s.angle)

    @property
    def obs_size(self) -> int:
        """The smallest observation size the map can read (largest index + 1)."""
        return 1 + max(i for s in self.slots for i in s.indices)

    def state(self, o: np.ndarray) -> np.ndarray:
        """The state of observations ``o`` (angles as observed, not yet made continuous).

        Parameters
        ----------
        o : ndarray of shape (..., n_obs)

        Returns
        -------
        ndarray of shape (..., D)

        Steps
        -----
        1. Gather the plain entries and the atan2 of every (sin, cos) pair.
        2. Pick per slot, then apply ``scale`` and ``offset``.
        """
        o = np.asarray(o, dtype=np.float64)
        # 1) gather (index 0 stands in where a slot does not read that kind of entry)
        plain = o[..., [s.obs if s.obs is not None else 0 for s in self.slots]]
        trig = np.arctan2(
            o[..., [s.sin if s.sin is not None else 0 for s in self.slots]],
            o[..., [s.cos if s.cos is not None else 0 for s in self.slots]],
        )
        # 2) pick, scale, offset
        is_trig = np.array([s.cos is not None for s in self.slots])
        scale = np.array([s.scale for s in self.slots])
        offset = np.array([s.offset for s in self.slots])
        return scale * np.where(is_trig, trig, plain) + offset

    def continuous(self, x: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        """Make the angles of state ``x`` continuous with ``prev`` (or wrap them if None).

        Parameters
        ----------
        x : ndarray of shape (D,)
        prev : ndarray of shape (D,) or None
            The previous (continuous) state of the trial; None for its first state.

        Returns
        -------
        ndarray of shape (D,)
            ``x`` with each angle replaced by ``prev + wrap(x - prev)`` (or ``wrap(x)``).
        """
        x = np.array(x, dtype=np.float64)
        a = list(self.angle_indices)
        x[a] = wrap_angle(x[a]) if prev is None else prev[a] + wrap_angle(x[a] - prev[a])
        return x


def _pendulum_env_state(x: np.ndarray) -> np.ndarray:
    """[theta_dot, theta] → Pendulum-v1's ``unwrapped.state`` [θ_g, θ̇] with θ_g = θ - π."""
    return np.array([x[1] - np.pi, x[0]], dtype=np.float64)


#: Named observation maps (``system.observation`` in the config).
OBSERVATION_MAPS: Mapping[str, ObservationMap] = MappingProxyType(
    {
        # Pendulum-v1: o = (cos θ_g, sin θ_g, θ̇), θ_g = 0 upright → [theta_dot, theta],
        # theta = θ_g + π (0 hanging down, ±π upright); torque (N m), |u| <= 2.
        "pendulum_cos_sin_dot": ObservationMap(
            slots=(
                ObsSlot("theta_dot", obs=2),
                ObsSlot("theta", cos=0, sin=1, offset=math.pi),
            ),
            control_names=("torque",),
            env_state=_pendulum_env_state,
        ),
    }
)


def make_env(env_id: str, **kwargs: Any) -> Any:
    """``gymnasium.make(env_id, **kwargs)``, importing gymnasium only now.

    Raises
    ------
    ImportError
        If gymnasium is not installed (the message says how to install the extra).
    ValueError
        If gymnasium cannot make the environment (unknown id, missing dependency, ...).
    """
    try:
        import gymnasium
    except ImportError:
        raise ImportError(
            f"the Gymnasium environment {env_id!r} needs the gymnasium package, which is not "
            f"installed; {INSTALL_HINT}"
        ) from None
    try:
        return gymnasium.make(env_id, **kwargs)
    except gymnasium.error.Error as e:
        raise ValueError(f"gymnasium cannot make the environment {env_id!r}: {e}") from None


def _box(space: Any, what: str) -> tuple[np.ndarray, np.ndarray]:
    """The (low, high) bounds of a one-dimensional Box space, else ValueError."""
    low, high, shape = (getattr(space, k, None) for k in ("low", "high", "shape"))
    if low is None or high is None or shape is None or len(shape) != 1:
        raise ValueError(
            f"the {what} space must be a one-dimensional Box (continuous), got {space!r}"
        )
    return np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)


class GymSystem:
    """A Gymnasium environment with a ``Box`` action space as a :class:`System`.

    Parameters
    ----------
    env : str or gymnasium.Env
        An environment id (made by :func:`make_env`) or an environment object.
    observation : str or ObservationMap
        A name in :data:`OBSERVATION_MAPS` or a map of your own.
    dt : float, optional
        The control period, s. The environment's own ``unwrapped.dt`` (or ``dt``) is used when
        it has one, and a given ``dt`` must equal it; otherwise ``dt`` is required.
    init_mean : array_like of shape (D,), optional
        Mean of x0 (default zeros); used to draw x0 for ``init="config"``.
    init_std : float or array_like of shape (D,), optional
        Standard deviation of x0 (default 0); used for ``init="config"``.
    noise_std : float or array_like of shape (D,), optional
        Standard deviation of the Gaussian measurement noise added to every returned state.
    init : {"env", "config"}
        How a trial starts (see the module docstring).
    control_names : sequence of str, optional
        Names of the F controls (default: the map's, else ``u`` / ``u0, u1, ...``).

    Attributes
    ----------
    env : gymnasium.Env
    observation : ObservationMap
    dt, state_names, control_names, angle_indices, u_max
        As in :class:`core.systems.base.System`; ``u_max`` is the action space's ``high``.
    terminated_at : int or None
        The step (1-based) at which the environment first reported termination in the current
        trial, None if it has not.

    Raises
    ------
    ValueError
        A non-Box or asymmetric or unbounded action space, an observation space too small for
        the map, a ``dt`` that differs from the environment's (or none at all), vectors of the
        wrong length, or ``init="config"`` with a map without ``env_state``.
    """

    def __init__(
        self,
        env: Any,
        observation: str | ObservationMap,
        *,
        dt: float | None = None,
        init_mean=None,
        init_std=0.0,
        noise_std=0.0,
        init: Literal["env", "config"] = "env",
        control_names=None,
    ) -> None:
        # 1) environment and observation map
        self.env = make_env(env) if isinstance(env, str) else env
        if isinstance(observation, str):
            if observation not in OBSERVATION_MAPS:
                allowed = ", ".join(repr(n) for n in OBSERVATION_MAPS)
                raise ValueError(f"unknown observation map {observation!r}; named maps: {allowed}")
            observation = OBSERVATION_MAPS[observation]
        self.observation = observation
        self.state_names = observation.state_names
        self.angle_indices = observation.angle_indices
        D = len(self.state_names)
        # 2) spaces: observation large enough, actions bounded and symmetric
        _, obs_high = _box(self.env.observation_space, "observation")
        if obs_high.size < observation.obs_size:
            raise ValueError(
                f"the observation map reads index {observation.obs_size - 1} but the "
                f"environment observes {obs_high.size} numbers"
            )
        low, high = _box(self.env.action_space, "action")
        if not (np.all(np.isfinite(high)) and np.all(high > 0)):
            raise ValueError(f"the action space must be bounded, got high = {high.tolist()}")
        if np.any(np.abs(low + high) > _SYM_RTOL * high):
            raise ValueError(
                f"the action space must be symmetric (low = -high) for PILCO's squashing, got "
                f"low = {low.tolist()}, high = {high.tolist()}"
            )
        self.u_max = high
        F = high.size
        names = control_names or observation.control_names
        names = tuple(names) if names else (("u",) if F == 1 else tuple(f"u{i}" for i in range(F)))
        if len(names) != F:
            raise ValueError(f"{len(names)} control names {names} for {F} actions")
        self.control_names = names
        # 3) dt
        env_dt = getattr(self.env.unwrapped, "dt", None)
        env_dt = getattr(self.env, "dt", None) if env_dt is None else env_dt
        if env_dt is not None and dt is not None and not math.isclose(dt, env_dt, rel_tol=_DT_RTOL):
            raise ValueError(f"dt = {dt} s but the environment steps dt = {env_dt} s")
        if env_dt is None and dt is None:
            raise ValueError("the environment does not state its dt: give dt (s)")
        self.dt = float(env_dt if env_dt is not None else dt)
        # 4) initial state and noise
        self.init_mean = np.zeros(D) if init_mean is None else np.asarray(init_mean, float)
        self.init_std = np.broadcast_to(np.asarray(init_std, float), (D,)).copy()
        self.noise_std = np.broadcast_to(np.asarray(noise_std, float), (D,)).copy()
        if self.init_mean.shape != (D,):
            raise ValueError(f"init_mean has shape {self.init_mean.shape}, the state has {D} dims")
        if init not in ("env", "config"):
            raise ValueError(f"init must be 'env' or 'config', got {init!r}")
        if init == "config" and observation.env_state is None:
            named = [n for n, m in OBSERVATION_MAPS.items() if m.env_state is not None]
            raise ValueError(
                "init = 'config' writes x0 into the environment's state, which needs an "
                f"observation map that knows that state (named maps that do: "
                f"{', '.join(named)}); use init = 'env'"
            )
        self.init = init
        self.terminated_at: int | None = None
        self._rng: np.random.Generator | None = None
        self._x: np.ndarray | None = None
        self._k = 0

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start a trial: seed the environment from ``rng`` and return the measured x0.

        Steps
        -----
        1. ``env.reset(seed=int(rng.integers(2**31)))``.
        2. ``init="config"``: x0 = init_mean + init_std · N(0, I) from ``rng``, written into
           the environment's state; ``init="env"``: x0 from the observation, angles wrapped.
        3. Return x0 + noise_std · N(0, I) (from ``rng``, which the trial keeps).
        """
        self._rng, self._k, self.terminated_at = rng, 0, None
        # 1) seed
        obs, _ = self.env.reset(seed=int(rng.integers(2**31)))
        # 2) initial state
        if self.init == "config":
            if not hasattr(self.env.unwrapped, "state"):
                raise RuntimeError(
                    f"init = 'config': {self.env.unwrapped!r} has no attribute 'state' to "
                    "write x0 into; use init = 'env'"
                )
            x0 = self.init_mean + self.init_std * rng.standard_normal(self.init_mean.size)
            self.env.unwrapped.state = self.observation.env_state(x0)
            self._x = x0
        else:
            self._x = self.observation.continuous(self.observation.state(obs), None)
        # 3) measurement
        return self._measure()

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply ``u`` (clipped to ±u_max) for one step; return the measured next state.

        Steps
        -----
        1. Clip and cast to the action space's dtype; ``env.step``.
        2. Map the observation, its angles continuous with the previous state; note a
           termination (and otherwise ignore it and any truncation).
        3. Return it plus measurement noise.
        """
        if self._x is None:
            raise RuntimeError("GymSystem.step before reset")
        # 1) step
        u = np.clip(np.asarray(u, dtype=np.float64).reshape(-1), -self.u_max, self.u_max)
        dtype = getattr(self.env.action_space, "dtype", None) or np.float64
        obs, _, terminated, _, _ = self.env.step(u.astype(dtype))
        self._k += 1
        # 2) state
        self._x = self.observation.continuous(self.observation.state(obs), self._x)
        if terminated and self.terminated_at is None:
            self.terminated_at = self._k
        # 3) measurement
        return self._measure()

    def close(self) -> None:
        """Close the environment."""
        self.env.close()

    def _measure(self) -> np.ndarray:
        return self._x + self.noise_std * self._rng.standard_normal(self._x.size)
