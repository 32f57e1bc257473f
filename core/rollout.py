"""Running a policy, or random controls, on a system for one trial (seed, Alg. 1, line 8)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from core.dataset import augment
from core.squash import SinSquash
from core.systems.base import System

__all__ = ["policy_controller", "random_controller", "run_trial"]


def policy_controller(
    policy, u_max: np.ndarray, angle_indices
) -> Callable[[np.ndarray], np.ndarray]:
    """The deterministic controller x ↦ squash(π̃(augment(x))) of a pre-squash policy.

    Parameters
    ----------
    policy : LinearPolicy or RBFPolicy
        Anything with ``evaluate(x_aug) -> (N, F)``.
    u_max : ndarray of shape (F,)
    angle_indices : sequence of int

    Returns
    -------
    callable
        ``controller(x)`` for a state of shape (D,), returning a control of shape (F,).
    """
    squash = SinSquash(np.asarray(u_max, dtype=float))
    angles = tuple(angle_indices)

    def controller(x: np.ndarray) -> np.ndarray:
        y = np.asarray(policy.evaluate(augment(np.asarray(x, float), angles)[None, :]))
        return squash.evaluate(y.reshape(1, -1)).reshape(-1)

    return controller


def random_controller(
    rng: np.random.Generator, u_max: np.ndarray
) -> Callable[[np.ndarray], np.ndarray]:
    """Uniformly random controls in ``[-u_max, u_max]``, one draw per step, from ``rng``."""
    u_max = np.asarray(u_max, dtype=float)

    def controller(x: np.ndarray) -> np.ndarray:
        return rng.uniform(-u_max, u_max)

    return controller


def run_trial(
    system: System,
    controller: Callable[[np.ndarray], np.ndarray],
    T: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Run one trial of ``T`` control steps.

    Parameters
    ----------
    system : System
    controller : callable
        Measured state of shape (D,) → control of shape (F,), held for one ``system.dt``.
    T : int
        Number of control steps.
    rng : numpy.random.Generator
        Passed to ``system.reset``: initial state and measurement noise of this trial.

    Returns
    -------
    states : ndarray of shape (T+1, D)
        Measured states x_0..x_T.
    controls : ndarray of shape (T, F)
        Applied controls (clipped to the bounds), u_t applied from x_t.
    """
    u_max = np.asarray(system.u_max, dtype=float)
    x = np.asarray(system.reset(rng), dtype=float)
    states = np.empty((T + 1, x.size))
    controls = np.empty((T, u_max.size))
    states[0] = x
    for t in range(T):
        u = np.clip(np.asarray(controller(states[t]), dtype=float).reshape(-1), -u_max, u_max)
        controls[t] = u
        states[t + 1] = system.step(u)
    return states, controls
