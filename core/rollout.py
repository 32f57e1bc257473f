"""Running a policy, or random controls, on a system for one trial (seed, Alg. 1, line 8)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.dataset import augment
from core.squash import SinSquash
from core.systems.base import System

__all__ = ["SafeTrial", "policy_controller", "random_controller", "run_safe_trial", "run_trial"]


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


@dataclass(frozen=True)
class SafeTrial:
    """A trial run with a safe box and, optionally, the online guard.

    Attributes
    ----------
    states : ndarray of shape (T'+1, D)
        Measured states; T' < T when the trial was stopped at a violation.
    controls : ndarray of shape (T', F)
    violation_step : int or None
        The first step t whose measured state x_t is outside the box (None: none).
    guard_step : int or None
        The step at which the backup controller took over (its control is the first
        applied), None if it never did.
    guard_probability : float or None
        The predicted violation probability that triggered the takeover.
    stopped : bool
        Whether the trial ended at ``violation_step`` (an end-stop).
    """

    states: np.ndarray
    controls: np.ndarray
    violation_step: int | None
    guard_step: int | None
    guard_probability: float | None
    stopped: bool


def run_safe_trial(
    system: System,
    controller: Callable[[np.ndarray], np.ndarray],
    T: int,
    rng: np.random.Generator,
    *,
    inside: Callable[[np.ndarray], bool],
    stop: bool,
    guard: Callable[[np.ndarray, np.ndarray], tuple[bool, float]] | None = None,
    backup: Callable[[np.ndarray], np.ndarray] | None = None,
) -> SafeTrial:
    """:func:`run_trial` with a safe box (an end-stop) and an online guard.

    Parameters
    ----------
    system, controller, T, rng
        As :func:`run_trial`.
    inside : callable
        Measured state (D,) -> whether it is inside the safe box.
    stop : bool
        End the trial at the first measured state outside the box (as a real end-stop); an
        initial state outside is flagged (``violation_step = 0``) but does not stop it.
    guard : callable, optional
        ``guard(x, u) -> (unsafe, probability)`` for the control about to be applied
        (:meth:`core.safety.OnlineGuard.unsafe`); once it says unsafe, ``backup`` gives every
        control for the rest of the trial.
    backup : callable, optional
        The backup controller, state -> control (needed with ``guard``).

    Returns
    -------
    SafeTrial

    Steps
    -----
    For t = 0..T-1:
    1) the controller's control (clipped); unless the backup has taken over, ask the guard,
       and on "unsafe" switch to the backup from this step on;
    2) apply it; check the new measured state against the box; stop there if asked.
    """
    if guard is not None and backup is None:
        raise ValueError("run_safe_trial: a guard needs a backup controller")
    u_max = np.asarray(system.u_max, dtype=float)
    x = np.asarray(system.reset(rng), dtype=float)
    states = np.empty((T + 1, x.size))
    controls = np.empty((T, u_max.size))
    states[0] = x
    violation = None if inside(x) else 0
    guard_step = guard_p = None
    n = T
    for t in range(T):
        if stop and violation is not None and violation > 0:
            n = t
            break
        # 1) control, guard
        u = np.clip(np.asarray(controller(states[t]), dtype=float).reshape(-1), -u_max, u_max)
        if guard is not None and guard_step is None:
            unsafe, p = guard(states[t], u)
            if unsafe:
                guard_step, guard_p = t, p
        if guard_step is not None:
            u = np.clip(np.asarray(backup(states[t]), dtype=float).reshape(-1), -u_max, u_max)
        # 2) apply, check
        controls[t] = u
        states[t + 1] = system.step(u)
        if violation is None and not inside(states[t + 1]):
            violation = t + 1
    return SafeTrial(
        states[: n + 1].copy(),
        controls[:n].copy(),
        violation,
        guard_step,
        guard_p,
        bool(stop and violation is not None and violation > 0),
    )
