"""The "physical world" of PILCO: the system protocol and the packaged MuJoCo scenarios.

``SCENARIOS`` maps a scenario name to its :class:`~core.systems.mujoco_system.ScenarioSpec`
(MJCF file, state in PILCO order mapped onto qpos / qvel, control names, angle indices,
default control period); :func:`make_system` builds a :class:`MujocoSystem` from it.

Conventions shared by both models (see the comments in the MJCF files): world x is
horizontal (the rail), world z is up, the motion is planar in x-z; θ = 0 hangs down, θ = π
is upright and positive θ swings the tip towards +x, so the ``tip`` site is at
``(x + l sin θ, -l cos θ)`` (cart-pole) or ``(l sin θ, -l cos θ)`` (pendulum) in (x, z),
as the cost of docs/maths.md §costs assumes.
"""

from __future__ import annotations

from types import MappingProxyType

from core.systems.base import System
from core.systems.mujoco_system import MujocoSystem, ScenarioSpec, StateSlot

__all__ = ["SCENARIOS", "MujocoSystem", "ScenarioSpec", "StateSlot", "System", "make_system"]

SCENARIOS: MappingProxyType[str, ScenarioSpec] = MappingProxyType(
    {
        # state [x, x_dot, theta_dot, theta] (PILCO order): x (m) cart position,
        # x_dot (m/s), theta_dot (rad/s), theta (rad) pole angle, 0 down, pi up.
        "cartpole": ScenarioSpec(
            name="cartpole",
            xml="cartpole.xml",
            state=(
                StateSlot("x", "cart_slider", "qpos"),
                StateSlot("x_dot", "cart_slider", "qvel"),
                StateSlot("theta_dot", "pole_hinge", "qvel"),
                StateSlot("theta", "pole_hinge", "qpos"),
            ),
            control_names=("force",),  # N, horizontal force on the cart, |u| <= 10
            angle_indices=(3,),
            dt=0.1,
        ),
        # state [theta_dot, theta]: theta_dot (rad/s), theta (rad) angle, 0 down, pi up.
        "pendulum": ScenarioSpec(
            name="pendulum",
            xml="pendulum.xml",
            state=(
                StateSlot("theta_dot", "pole_hinge", "qvel"),
                StateSlot("theta", "pole_hinge", "qpos"),
            ),
            control_names=("torque",),  # N m, torque at the pivot, |u| <= 2.5
            angle_indices=(1,),
            dt=0.1,
        ),
    }
)


def make_system(
    name: str,
    *,
    dt: float | None = None,
    init_mean=None,
    init_std=0.0,
    noise_std=0.0,
) -> MujocoSystem:
    """Build the packaged MuJoCo system ``name``.

    Parameters
    ----------
    name : str
        One of ``SCENARIOS`` (``"cartpole"``, ``"pendulum"``).
    dt : float, optional
        Control period in seconds (default: the scenario's, 0.1 s); an integer multiple of
        the model's 0.01 s physics timestep.
    init_mean : array_like of shape (D,), optional
        Mean of the initial state (default zeros, i.e. hanging down at rest).
    init_std : float or array_like of shape (D,), optional
        Initial-state standard deviations (default 0).
    noise_std : float or array_like of shape (D,), optional
        Measurement-noise standard deviations (default 0).

    Returns
    -------
    MujocoSystem

    Raises
    ------
    ValueError
        For an unknown name (the message lists the allowed ones), a bad ``dt`` or vectors of
        the wrong length.
    """
    if name not in SCENARIOS:
        allowed = ", ".join(repr(n) for n in SCENARIOS)
        raise ValueError(f"unknown system {name!r}; allowed: {allowed}")
    return MujocoSystem(
        SCENARIOS[name], dt=dt, init_mean=init_mean, init_std=init_std, noise_std=noise_std
    )
