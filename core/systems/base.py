"""The system protocol: what PILCO needs of the "physical world".

A MuJoCo simulation implements it (:mod:`core.systems.mujoco_system`), and so can a user's own
class that talks to a real machine (``system.kind = "python"`` in the config).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["ParamError", "System"]


class ParamError(ValueError):
    """A system class's rejection of one of its parameters (``system.params.NAME``).

    A plug-in system's constructor raises it for a bad keyword from the config's
    ``[system.params]`` table; pilco reports it as ``system.params.NAME = VALUE: REASON``.

    Parameters
    ----------
    name : str
        The parameter (keyword argument) at fault.
    reason : str
        What is wrong and what is allowed, e.g. ``"must be a positive number of kg"``.
    """

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


@runtime_checkable
class System(Protocol):
    """A controlled dynamical system sampled at a fixed control period.

    Attributes
    ----------
    dt : float
        Control period in seconds; the control is held constant over each period.
    state_names : tuple of str
        Names of the D state dimensions, in the order of the state vector.
    control_names : tuple of str
        Names of the F control dimensions.
    angle_indices : tuple of int
        Indices of state dimensions that are angles (augmented with sin/cos by PILCO). Any
        integral type will do (``int``, ``numpy.int64``, ...); pilco keeps them as a tuple of
        int.
    u_max : ndarray of shape (F,)
        Symmetric control bounds: every applied control lies in ``[-u_max, u_max]``.

    A system may also state ``pole_length`` (float, m; optional, not part of the protocol's
    required members): the pivot-to-tip length of its one angle's pole. The tip cost forms
    of the CLI (``cost.form = "cartpole_tip"`` / ``"pendulum_tip"``) then need
    ``cost.length`` equal to it, which ``pilco init`` checks. A two-link system may state
    ``link_lengths`` (two floats, m, inner link first) in the same way for the forms
    ``"double_pendulum_tip"`` / ``"cart_double_pendulum_tip"`` and their ``cost.lengths``.
    """

    dt: float
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    angle_indices: tuple[int, ...]
    u_max: np.ndarray

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start a new trial and return its first measured state, of shape (D,).

        ``rng`` draws the initial state and every measurement noise of this trial; the system
        keeps it until the next ``reset``, so a trial is a function of the generator alone.
        """
        ...

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply control ``u`` (shape (F,), clipped to the bounds) for one period ``dt``;
        return the next measured state, of shape (D,)."""
        ...
