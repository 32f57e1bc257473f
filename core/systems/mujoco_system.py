"""A thin wrapper that turns a packaged MJCF model into a PILCO :class:`~core.systems.base.System`.

The wrapper owns one ``mujoco.MjModel`` / ``mujoco.MjData`` pair and adds what PILCO needs on
top of the physics:

* a state vector in PILCO's order (e.g. cart-pole ``[x, x_dot, theta_dot, theta]``), mapped
  explicitly and by name onto MuJoCo's ``qpos`` / ``qvel`` (:class:`StateSlot`); a slot may
  sum several joints, so that a link's absolute angle on a chain of relative hinges
  (double pendulum: ``theta2 = q_shoulder + q_elbow``) is one state;
* a control period ``dt`` that is an integer number of physics timesteps, with the control
  held constant (zero-order hold) over those substeps;
* control clipping to the actuator ``ctrlrange`` (the MJCF also sets ``ctrllimited``);
* a random initial state ``x0 ~ N(init_mean, diag(init_std^2))`` and additive measurement
  noise ``N(0, diag(noise_std^2))`` on every returned state, both drawn from the generator
  given to :meth:`MujocoSystem.reset`, which is kept for the whole trial.

The noise-free state is kept by the physics and exposed as :attr:`MujocoSystem.true_state`.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from typing import Literal

import mujoco
import numpy as np

__all__ = ["MujocoSystem", "ScenarioSpec", "StateSlot"]

# Relative tolerance on dt / timestep being an integer.
_SUBSTEP_RTOL = 1e-9


@dataclass(frozen=True, slots=True)
class StateSlot:
    """Where one PILCO state dimension lives in MuJoCo.

    Attributes
    ----------
    name : str
        Name of the state dimension (e.g. ``"theta_dot"``).
    joint : str or tuple of str
        Name of the MJCF joint (one degree of freedom: slide or hinge), or several joints
        whose positions (velocities) are summed: a link's absolute angle is the sum of the
        relative hinge angles from the base to it.
    field : {"qpos", "qvel"}
        ``"qpos"`` for the joint's position (m or rad), ``"qvel"`` for its velocity.
    """

    name: str
    joint: str | tuple[str, ...]
    field: Literal["qpos", "qvel"]

    @property
    def joints(self) -> tuple[str, ...]:
        """The summed joints (one for a plain slot), base first."""
        return (self.joint,) if isinstance(self.joint, str) else tuple(self.joint)


@dataclass(frozen=True, slots=True)
class ScenarioSpec:
    """Static description of one packaged MuJoCo scenario.

    Attributes
    ----------
    name : str
        Scenario name (``"cartpole"``, ``"pendulum"``).
    xml : str
        File name of the MJCF model inside the ``core.systems`` package.
    state : tuple of StateSlot
        The D state dimensions in PILCO order, each mapped onto a joint's qpos or qvel.
    control_names : tuple of str
        The F controls, each the name of an MJCF actuator, in control-vector order.
    angle_indices : tuple of int
        Indices into the state of the angle dimensions (augmented with sin/cos by PILCO).
    dt : float
        Default control period in seconds.
    tip_site : str
        Name of the MJCF site at the end of the pole, the point the cost looks at.
    """

    name: str
    xml: str
    state: tuple[StateSlot, ...]
    control_names: tuple[str, ...]
    angle_indices: tuple[int, ...]
    dt: float
    tip_site: str = "tip"

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the D state dimensions, in state order."""
        return tuple(slot.name for slot in self.state)


def _as_vector(value, D: int, what: str) -> np.ndarray:
    """A float64 vector of shape (D,) from a scalar (broadcast) or a length-D sequence."""
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        v = np.full(D, float(v))
    if v.shape != (D,):
        raise ValueError(f"{what} must be a scalar or have length {D}, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be finite, got {v.tolist()}")
    return v.copy()


def _name_to_id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, what: str) -> int:
    idx = mujoco.mj_name2id(model, obj, name)
    if idx < 0:
        raise ValueError(f"the MJCF model has no {what} named {name!r}")
    return idx


class MujocoSystem:
    """A packaged MuJoCo scenario as a PILCO system (implements :class:`core.systems.base.System`).

    Parameters
    ----------
    spec : ScenarioSpec
        Which model to load and how its state and controls are named and ordered.
    dt : float, optional
        Control period in seconds (default ``spec.dt``). Must be an integer multiple
        ``n_substeps`` of the model's physics timestep; ``self.dt`` is then exactly
        ``n_substeps * timestep``.
    init_mean : array_like of shape (D,), optional
        Mean of the initial state (default zeros).
    init_std : float or array_like of shape (D,), optional
        Standard deviations of the initial state, independent per dimension (default 0).
    noise_std : float or array_like of shape (D,), optional
        Standard deviations of the additive measurement noise on every returned state
        (default 0: the returned state is the true state).

    Attributes
    ----------
    spec : ScenarioSpec
    dt : float
        Control period in seconds.
    n_substeps : int
        Physics steps per control period.
    state_names, control_names : tuple of str
    angle_indices : tuple of int
    u_max : ndarray of shape (F,)
        Control bounds, read from the actuators' ``ctrlrange``.
    init_mean, init_std, noise_std : ndarray of shape (D,)

    Raises
    ------
    ValueError
        If ``dt`` is not a positive integer multiple of the timestep, a vector has the wrong
        length, a standard deviation is negative, or the spec names something the model lacks.
    """

    def __init__(
        self,
        spec: ScenarioSpec,
        *,
        dt: float | None = None,
        init_mean=None,
        init_std=0.0,
        noise_std=0.0,
    ) -> None:
        # 1) load the packaged model
        self.spec = spec
        xml = resources.files("core.systems").joinpath(spec.xml).read_text(encoding="utf-8")
        self._model = mujoco.MjModel.from_xml_string(xml)
        self._data = mujoco.MjData(self._model)

        # 2) control period = integer number of physics timesteps
        timestep = float(self._model.opt.timestep)
        dt = spec.dt if dt is None else float(dt)
        n_substeps = round(dt / timestep) if np.isfinite(dt) else 0
        if n_substeps < 1 or abs(n_substeps * timestep - dt) > _SUBSTEP_RTOL * dt:
            raise ValueError(
                f"dt = {dt} s must be a positive integer multiple of the physics timestep "
                f"{timestep} s of {spec.xml} (e.g. {10 * timestep:g})"
            )
        self.n_substeps = int(n_substeps)
        self.dt = self.n_substeps * timestep

        # 3) names, and the explicit state <-> (qpos, qvel) map
        self.state_names = spec.state_names
        self.control_names = tuple(spec.control_names)
        self.angle_indices = tuple(int(i) for i in spec.angle_indices)
        D = len(spec.state)
        # each field is x[states] = P q with an integer matrix P (a permutation, or sums of
        # relative hinges), inverted exactly: q = P^{-1} x[states]
        self._qpos_state, self._qvel_state = [], []  # state indices of each field
        rows = {"qpos": [], "qvel": []}
        for i, slot in enumerate(spec.state):
            if slot.field not in rows:
                raise ValueError(f"state slot {slot.name!r}: field must be 'qpos' or 'qvel'")
            n = self._model.nq if slot.field == "qpos" else self._model.nv
            row = np.zeros(n)
            for name in slot.joints:
                j = _name_to_id(self._model, mujoco.mjtObj.mjOBJ_JOINT, name, "joint")
                adr = self._model.jnt_qposadr if slot.field == "qpos" else self._model.jnt_dofadr
                row[int(adr[j])] += 1.0
            rows[slot.field].append(row)
            (self._qpos_state if slot.field == "qpos" else self._qvel_state).append(i)
        self._P, self._P_inv = {}, {}
        for f, n in (("qpos", self._model.nq), ("qvel", self._model.nv)):
            P = np.array(rows[f]).reshape(-1, n)
            P_inv = np.linalg.inv(P) if P.shape == (n, n) and abs(np.linalg.det(P)) > 0.5 else None
            if P_inv is not None:
                P_inv = np.round(P_inv)
            if P_inv is None or not np.array_equal(P @ P_inv, np.eye(n)):
                raise ValueError(
                    f"the state of {spec.name!r} must determine every {f} exactly once (one "
                    "slot per joint, or sums of joints that can be undone)"
                )
            self._P[f], self._P_inv[f] = P, P_inv
        if any(not 0 <= i < D for i in self.angle_indices):
            raise ValueError(f"angle indices {self.angle_indices} out of range for D = {D}")

        # 4) actuators and their bounds (single source: the MJCF ctrlrange)
        self._actuator_ids = np.array(
            [
                _name_to_id(self._model, mujoco.mjtObj.mjOBJ_ACTUATOR, name, "actuator")
                for name in self.control_names
            ]
        )
        if len(self._actuator_ids) != self._model.nu:
            raise ValueError(f"the controls of {spec.name!r} must cover every actuator once")
        ctrlrange = self._model.actuator_ctrlrange[self._actuator_ids]
        if not np.allclose(ctrlrange[:, 0], -ctrlrange[:, 1]) or np.any(ctrlrange[:, 1] <= 0):
            raise ValueError(f"the actuators of {spec.xml} need symmetric ctrlrange bounds")
        self.u_max = ctrlrange[:, 1].astype(np.float64).copy()
        self._tip_id = _name_to_id(self._model, mujoco.mjtObj.mjOBJ_SITE, spec.tip_site, "site")

        # 5) initial-state distribution and measurement noise
        self.init_mean = _as_vector(np.zeros(D) if init_mean is None else init_mean, D, "init_mean")
        self.init_std = _as_vector(init_std, D, "init_std")
        self.noise_std = _as_vector(noise_std, D, "noise_std")
        for what, v in (("init_std", self.init_std), ("noise_std", self.noise_std)):
            if np.any(v < 0):
                raise ValueError(f"{what} must be non-negative, got {v.tolist()}")

        self._rng: np.random.Generator | None = None
        self._measured: np.ndarray | None = None
        self.set_state(self.init_mean)

    # ------------------------------------------------------------------ accessors
    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model (read it, e.g. geom sizes for a replay; do not edit it)."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data of the current simulation state."""
        return self._data

    @property
    def D(self) -> int:
        """State dimension."""
        return len(self.state_names)

    @property
    def F(self) -> int:
        """Control dimension."""
        return len(self.control_names)

    @property
    def time(self) -> float:
        """Simulated time since the last reset / set_state, in seconds."""
        return float(self._data.time)

    @property
    def true_state(self) -> np.ndarray:
        """The noise-free state, of shape (D,), in PILCO order (read from qpos / qvel)."""
        x = np.empty(self.D)
        x[self._qpos_state] = self._P["qpos"] @ self._data.qpos
        x[self._qvel_state] = self._P["qvel"] @ self._data.qvel
        return x

    @property
    def measured_state(self) -> np.ndarray | None:
        """The last state returned by :meth:`reset` / :meth:`step` (with noise), or None."""
        return None if self._measured is None else self._measured.copy()

    def tip_position(self) -> np.ndarray:
        """World position of the ``tip`` site, of shape (3,).

        World x is PILCO's horizontal axis, world z is up and y is always 0, so PILCO's tip
        ``(x + l sin θ, -l cos θ)`` (cart-pole) or ``(l sin θ, -l cos θ)`` (pendulum) is
        ``tip_position()[[0, 2]]``.
        """
        return self._data.site_xpos[self._tip_id].copy()

    @property
    def pole_length(self) -> float | None:
        """Distance from the angle's hinge to the ``tip`` site, m (None unless one angle).

        The ``l`` of the tip cost forms (``cost.length``), read from the model: the tip site's
        distance from the hinge joint's anchor in the model's reference pose (the distance
        does not depend on the pose).
        """
        if len(self.angle_indices) != 1:
            return None
        return self.link_lengths[0]

    @property
    def link_lengths(self) -> tuple[float, ...]:
        """Length of each angle's link, m, in angle order (hinge to next hinge, or to the tip).

        Read from the model's reference pose: link k runs from the anchor of the last joint of
        angle k's slot (its own hinge) to the next angle's hinge, the last link to the ``tip``
        site. The ``cost.lengths`` of the multi-link tip forms must equal them.
        """
        data = mujoco.MjData(self._model)  # the reference pose, not the running simulation
        mujoco.mj_forward(self._model, data)
        points = []
        for i in self.angle_indices:
            name = self.spec.state[i].joints[-1]
            joint = _name_to_id(self._model, mujoco.mjtObj.mjOBJ_JOINT, name, "joint")
            points.append(data.xanchor[joint].copy())
        points.append(data.site_xpos[self._tip_id].copy())
        pairs = zip(points[:-1], points[1:], strict=True)
        return tuple(float(np.linalg.norm(b - a)) for a, b in pairs)

    # ------------------------------------------------------------------ dynamics
    def set_state(self, x) -> None:
        """Set the true state ``x`` (shape (D,), PILCO order) and recompute positions.

        Resets the simulated time to 0 and leaves the trial's generator as it is.
        """
        x = _as_vector(x, self.D, "state")
        mujoco.mj_resetData(self._model, self._data)
        self._data.qpos[:] = self._P_inv["qpos"] @ x[self._qpos_state]
        self._data.qvel[:] = self._P_inv["qvel"] @ x[self._qvel_state]
        mujoco.mj_forward(self._model, self._data)

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start a trial: draw ``x0 ~ N(init_mean, diag(init_std^2))``, return it measured.

        Parameters
        ----------
        rng : numpy.random.Generator
            Draws the initial state and every measurement noise of this trial (kept until
            the next reset).

        Returns
        -------
        ndarray of shape (D,)
            ``x0 + noise``, noise ~ N(0, diag(noise_std^2)).

        Steps
        -----
        1) keep the generator for the trial;
        2) draw the initial state and set it;
        3) return the measured state.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"reset needs a numpy.random.Generator, got {type(rng).__name__}")
        # 1) keep the generator
        self._rng = rng
        # 2) x0 ~ N(init_mean, diag(init_std^2))
        self.set_state(self.init_mean + self.init_std * rng.standard_normal(self.D))
        # 3) measure
        return self._measure()

    def step(self, u) -> np.ndarray:
        """Apply control ``u`` for one period ``dt``; return the measured next state.

        Parameters
        ----------
        u : array_like of shape (F,)
            Control; clipped to ``[-u_max, u_max]`` and held constant over the
            ``n_substeps`` physics steps (zero-order hold).

        Returns
        -------
        ndarray of shape (D,)
            Next true state plus measurement noise ~ N(0, diag(noise_std^2)).

        Steps
        -----
        1) validate and clip the control;
        2) hold it over ``n_substeps`` physics steps, then recompute the positions;
        3) return the measured state.
        """
        if self._rng is None:
            raise RuntimeError("call reset(rng) before step(u): the trial has no generator")
        # 1) validate and clip
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.F,):
            raise ValueError(f"control must have shape ({self.F},), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"control must be finite, got {u.tolist()}")
        u = np.clip(u, -self.u_max, self.u_max)
        # 2) zero-order hold
        self._data.ctrl[self._actuator_ids] = u
        for _ in range(self.n_substeps):
            mujoco.mj_step(self._model, self._data)
        mujoco.mj_forward(self._model, self._data)  # positions (tip site) of the new state
        # 3) measure
        return self._measure()

    def _measure(self) -> np.ndarray:
        """True state plus N(0, diag(noise_std^2)), drawn from the trial's generator."""
        y = self.true_state + self.noise_std * self._rng.standard_normal(self.D)
        self._measured = y
        return y.copy()

    def __repr__(self) -> str:
        return (
            f"MujocoSystem({self.spec.name!r}, dt={self.dt}, n_substeps={self.n_substeps}, "
            f"u_max={self.u_max.tolist()})"
        )
