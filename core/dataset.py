"""The one definition of "the GP's input": trig augmentation of states and training pairs.

The augmented state (docs/maths.md §gp-model and §trig-augmentation) is ``[non-angle
states in state order, sin θ_1, cos θ_1, sin θ_2, cos θ_2, ...]`` for the angle states θ_k
in state order; the policy sees the augmented state and the GP sees
``[augmented state, u]``. For the cart-pole state ``[x, ẋ, θ̇, θ]`` that is
``[x, ẋ, θ̇, sin θ, cos θ]`` and, for the GP, ``[..., u]``.

:func:`augment` maps deterministic states, :func:`training_data` turns trials into the GP's
training pairs, and :class:`InputMap` gives the same index sets to the long-term prediction,
which builds the augmented state inside its joint Gaussian (:mod:`core.propagate`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["InputMap", "augment", "training_data"]


def _check_angles(angle_indices: Sequence[int], D: int) -> tuple[int, ...]:
    """Validate angle indices against the state dimension ``D``; return them as a tuple."""
    angles = tuple(int(i) for i in angle_indices)
    if any(i < 0 or i >= D for i in angles):
        raise ValueError(f"angle indices {angles} out of range for a state of dimension {D}")
    if len(set(angles)) != len(angles):
        raise ValueError(f"angle indices {angles} contain duplicates")
    return angles


@dataclass(frozen=True, slots=True)
class InputMap:
    """Index sets of the state, its trig augmentation and the controls.

    Parameters
    ----------
    D : int
        State dimension.
    F : int
        Control dimension.
    angle_indices : tuple of int
        State indices that are angles (each replaced by its sine and cosine).

    Attributes
    ----------
    nonangle_indices : tuple of int
        State indices that are not angles, in state order (the first entries of the
        augmented state).
    D_aug : int
        Dimension of the augmented state, ``len(nonangle_indices) + 2 * len(angle_indices)``.
    policy_dim : int
        Input dimension of the policy (``D_aug``).
    gp_dim : int
        Input dimension of the GP (``D_aug + F``).

    Notes
    -----
    In a joint Gaussian over ``[x (D), sin/cos pairs (2 per angle), ..., u (F)]`` the
    augmented state is ``nonangle_indices`` followed by the sin/cos entries, and the GP input
    is that followed by the control entries (see :meth:`gp_input_indices`).
    """

    D: int
    F: int
    angle_indices: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if int(self.D) < 1 or int(self.F) < 0:
            raise ValueError(f"InputMap needs D >= 1 and F >= 0, got D={self.D}, F={self.F}")
        object.__setattr__(self, "D", int(self.D))
        object.__setattr__(self, "F", int(self.F))
        object.__setattr__(self, "angle_indices", _check_angles(self.angle_indices, self.D))

    @property
    def nonangle_indices(self) -> tuple[int, ...]:
        return tuple(i for i in range(self.D) if i not in self.angle_indices)

    @property
    def D_aug(self) -> int:
        return self.D + len(self.angle_indices)

    @property
    def policy_dim(self) -> int:
        return self.D_aug

    @property
    def gp_dim(self) -> int:
        return self.D_aug + self.F

    def policy_input_indices(self, trig_start: int) -> np.ndarray:
        """Indices of the augmented state in a joint vector whose first D entries are ``x``.

        Parameters
        ----------
        trig_start : int
            Position of ``sin θ_1`` in the joint vector (the sin/cos pairs are contiguous).

        Returns
        -------
        ndarray of int of shape (D_aug,)
        """
        trig = np.arange(trig_start, trig_start + 2 * len(self.angle_indices))
        return np.concatenate([np.asarray(self.nonangle_indices, dtype=int), trig])

    def gp_input_indices(self, trig_start: int, u_start: int) -> np.ndarray:
        """Indices of the GP input ``[augmented state, u]`` in such a joint vector.

        Parameters
        ----------
        trig_start : int
            Position of ``sin θ_1``.
        u_start : int
            Position of the first control entry (the F controls are contiguous).

        Returns
        -------
        ndarray of int of shape (gp_dim,)
        """
        u = np.arange(u_start, u_start + self.F)
        return np.concatenate([self.policy_input_indices(trig_start), u])


def augment(x: np.ndarray, angle_indices: Sequence[int]) -> np.ndarray:
    """Replace each angle by its (sin, cos) pair, after the non-angle states.

    See docs/maths.md §trig-augmentation.

    Parameters
    ----------
    x : ndarray of shape (..., D)
        States.
    angle_indices : sequence of int
        Indices of the angle states.

    Returns
    -------
    ndarray of shape (..., D_aug)
        ``[x[..., non-angle], sin x[..., θ_1], cos x[..., θ_1], ...]`` with
        ``D_aug = D + len(angle_indices)``.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim < 1:
        raise ValueError("augment needs states of shape (..., D)")
    imap = InputMap(x.shape[-1], 0, tuple(angle_indices))
    theta = x[..., list(imap.angle_indices)]
    trig = np.stack([np.sin(theta), np.cos(theta)], axis=-1).reshape(x.shape[:-1] + (-1,))
    return np.concatenate([x[..., list(imap.nonangle_indices)], trig], axis=-1)


def training_data(
    trials: Sequence[tuple[np.ndarray, np.ndarray]],
    angle_indices: Sequence[int],
    target_indices: Sequence[int],
) -> tuple[np.ndarray, np.ndarray]:
    """GP training pairs from trials: inputs ``[augment(x_t), u_t]``, targets Δ.

    See docs/maths.md §gp-model.

    Parameters
    ----------
    trials : sequence of (states, controls)
        ``states`` of shape (T+1, D) and ``controls`` of shape (T, F) per trial; T may differ
        between trials, D and F may not.
    angle_indices : sequence of int
        Indices of the angle states.
    target_indices : sequence of int
        State indices whose changes the GP predicts (E of them).

    Returns
    -------
    X : ndarray of shape (n, D_aug + F)
        ``[augment(x_t), u_t]`` for every step of every trial, trials in order.
    Y : ndarray of shape (n, E)
        ``x_{t+1}[targets] - x_t[targets]``.

    Raises
    ------
    ValueError
        No trials, inconsistent shapes, non-finite values or bad indices; the message names
        the trial.

    Steps
    -----
    1) validate every trial's shapes against the first one;
    2) stack ``[augment(x_t), u_t]`` and the target differences, trial by trial.
    """
    if len(trials) == 0:
        raise ValueError("training_data needs at least one trial")
    targets = tuple(int(i) for i in target_indices)
    if len(targets) == 0:
        raise ValueError("training_data needs at least one target index")
    X_parts, Y_parts = [], []
    D = F = None
    for k, trial in enumerate(trials):
        # 1) shapes
        if len(trial) != 2:
            raise ValueError(f"trial {k}: expected a pair (states, controls)")
        x = np.asarray(trial[0], dtype=float)
        u = np.asarray(trial[1], dtype=float)
        if x.ndim != 2 or u.ndim != 2:
            raise ValueError(
                f"trial {k}: states must be (T+1, D) and controls (T, F), got shapes "
                f"{x.shape} and {u.shape}"
            )
        if x.shape[0] != u.shape[0] + 1:
            raise ValueError(
                f"trial {k}: {x.shape[0]} states need {x.shape[0] - 1} controls, got {u.shape[0]}"
            )
        if u.shape[0] == 0:
            raise ValueError(f"trial {k}: no transitions (a single state)")
        if D is None:
            D, F = x.shape[1], u.shape[1]
            _check_angles(angle_indices, D)
            if any(i < 0 or i >= D for i in targets):
                raise ValueError(f"target indices {targets} out of range for D = {D}")
        elif (x.shape[1], u.shape[1]) != (D, F):
            raise ValueError(
                f"trial {k}: state/control dimensions {(x.shape[1], u.shape[1])} differ from "
                f"trial 0's {(D, F)}"
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            raise ValueError(f"trial {k}: states or controls contain non-finite values")
        # 2) pairs
        X_parts.append(np.concatenate([augment(x[:-1], angle_indices), u], axis=1))
        Y_parts.append(x[1:, targets] - x[:-1, targets])
    return np.concatenate(X_parts, axis=0), np.concatenate(Y_parts, axis=0)
