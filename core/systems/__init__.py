"""The "physical world" of PILCO: the system protocol and the packaged MuJoCo scenarios.

``SCENARIOS`` maps a scenario name to its :class:`~core.systems.mujoco_system.ScenarioSpec`
(MJCF file, state in PILCO order mapped onto qpos / qvel, control names, angle indices,
default control period); :func:`make_system` builds a :class:`MujocoSystem` from it.

Conventions shared by all models (see the comments in the MJCF files): world x is
horizontal (the rail), world z is up, the motion is planar in x-z; θ = 0 hangs down, θ = π
is upright and positive θ swings the tip towards +x, so the ``tip`` site is at
``(x + l sin θ, -l cos θ)`` (cart-pole) or ``(l sin θ, -l cos θ)`` (pendulum) in (x, z),
as the cost of docs/maths.md §costs assumes. The two-link systems (double pendulum, pendubot,
cart-double-pendulum) state each link's absolute angle, so their tip is
``(x + l1 sin θ1 + l2 sin θ2, -l1 cos θ1 - l2 cos θ2)`` (x = 0 without a cart).
"""

from __future__ import annotations

from types import MappingProxyType

from core.systems.base import System
from core.systems.mujoco_system import MujocoSystem, ScenarioSpec, StateSlot

__all__ = ["SCENARIOS", "MujocoSystem", "ScenarioSpec", "StateSlot", "System", "make_system"]

#: The state of the double pendulum and the pendubot, ``[theta1_dot, theta2_dot, theta1,
#: theta2]``: the links' ABSOLUTE angles, theta2 = q_shoulder + q_elbow of the MuJoCo hinges.
_TWO_LINK_STATE = (
    StateSlot("theta1_dot", "shoulder", "qvel"),
    StateSlot("theta2_dot", ("shoulder", "elbow"), "qvel"),
    StateSlot("theta1", "shoulder", "qpos"),
    StateSlot("theta2", ("shoulder", "elbow"), "qpos"),
)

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
        # state [theta1_dot, theta2_dot, theta1, theta2] (the reference's order): angular
        # velocities (rad/s) and ABSOLUTE angles (rad, 0 down, pi up) of the inner and outer
        # link; theta2 = q_shoulder + q_elbow of the relative MuJoCo hinges.
        "double_pendulum": ScenarioSpec(
            name="double_pendulum",
            xml="double_pendulum.xml",
            state=_TWO_LINK_STATE,
            # N m, generalised forces on theta1 and theta2, |u| <= 2 each
            control_names=("torque1", "torque2"),
            angle_indices=(2, 3),
            dt=0.1,
        ),
        # the double pendulum with a torque at the shoulder only (N m, |u| <= 3.5)
        "pendubot": ScenarioSpec(
            name="pendubot",
            xml="pendubot.xml",
            state=_TWO_LINK_STATE,
            control_names=("torque",),
            angle_indices=(2, 3),
            dt=0.05,
        ),
        # state [x, x_dot, theta1_dot, theta2_dot, theta1, theta2] (the reference's order):
        # cart position (m) and velocity (m/s), the links' angular velocities (rad/s) and
        # ABSOLUTE angles (rad, 0 down, pi up); control: force on the cart (N, |u| <= 20).
        "cart_double_pendulum": ScenarioSpec(
            name="cart_double_pendulum",
            xml="cart_double_pendulum.xml",
            state=(
                StateSlot("x", "cart_slider", "qpos"),
                StateSlot("x_dot", "cart_slider", "qvel"),
                StateSlot("theta1_dot", "hinge1", "qvel"),
                StateSlot("theta2_dot", ("hinge1", "hinge2"), "qvel"),
                StateSlot("theta1", "hinge1", "qpos"),
                StateSlot("theta2", ("hinge1", "hinge2"), "qpos"),
            ),
            control_names=("force",),
            angle_indices=(4, 5),
            dt=0.05,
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
        One of ``SCENARIOS`` (``"cartpole"``, ``"pendulum"``, ``"double_pendulum"``,
        ``"pendubot"``, ``"cart_double_pendulum"``).
    dt : float, optional
        Control period in seconds (default: the scenario's, 0.1 s, or 0.05 s for the pendubot
        and the cart-double-pendulum); an integer multiple of the model's physics timestep
        (a tenth of the default period).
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
