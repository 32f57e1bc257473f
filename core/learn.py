"""One PILCO policy-improvement step assembled from the core pieces (seed, Alg. 1, lines 4-6).

The CLI stages and the benchmarks both call these functions, so the learning loop that is
benchmarked is the one the tool runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.chain import Joint, append
from core.dataset import InputMap
from core.moments import Block
from core.optimize import Evaluation, OptimizeResult, minimize_policy
from core.policy import RBFPolicy, VarianceJitter
from core.propagate import Prediction, predict_trajectory
from core.safety import BoxConstraints
from core.trig import TrigBlock

__all__ = [
    "PolicyProblem",
    "augmented_gaussian",
    "improve_policy",
    "policy_bounds",
    "safe_objective",
]


def augmented_gaussian(
    mu: np.ndarray, Sigma: np.ndarray, imap: InputMap
) -> tuple[np.ndarray, np.ndarray]:
    """Moments of the augmented state ``[non-angle states, sin θ, cos θ, ...]``.

    See docs/maths.md §trig-augmentation.

    Parameters
    ----------
    mu : ndarray of shape (D,)
    Sigma : ndarray of shape (D, D)
    imap : InputMap

    Returns
    -------
    m_aug : ndarray of shape (D_aug,)
    s_aug : ndarray of shape (D_aug, D_aug)
    """
    joint = Joint.start(np.asarray(mu, float), np.asarray(Sigma, float))
    start = joint.N
    if imap.angle_indices:
        joint, _ = append(joint, TrigBlock(), np.asarray(imap.angle_indices))
    idx = imap.policy_input_indices(start)
    return joint.m[idx], joint.s[np.ix_(idx, idx)]


def policy_bounds(policy: Block, lengthscale_range: tuple[float, float] | None) -> np.ndarray:
    """Bounds of the policy parameters for L-BFGS-B: only the RBF length scales are bounded.

    Parameters
    ----------
    policy : Block
        ``RBFPolicy`` (its last D parameters are log length scales) or any other policy.
    lengthscale_range : (float, float) or None
        Smallest and largest length scale of an RBF policy; None leaves them free.

    Returns
    -------
    ndarray of shape (P, 2)
    """
    bounds = np.tile([-np.inf, np.inf], (policy.n_params, 1))
    if isinstance(policy, RBFPolicy) and lengthscale_range is not None:
        lo, hi = lengthscale_range
        bounds[-policy.D :] = [np.log(lo), np.log(hi)]
    return bounds


@dataclass(frozen=True, slots=True)
class PolicyProblem:
    """Everything J(θ) depends on besides θ (docs/maths.md §long-term-prediction).

    Attributes
    ----------
    u_max : ndarray of shape (F,)
    dynamics : Block
        The GP block in its propagation mode.
    cost : Block
        Cost on the augmented state.
    imap : InputMap
    mu0 : ndarray of shape (D,)
    Sigma0 : ndarray of shape (D, D)
    H : int
        Prediction horizon in steps.
    exploration : float
        Weight b of b · std[c].
    variance_jitter : float
        Constant added to the diagonal of the pre-squash policy output covariance
        (:class:`core.policy.VarianceJitter`; the MATLAB reference's 1e-6); 0 adds nothing.
    risk : BoxConstraints or None
        State constraints (SafePILCO, :mod:`core.safety`); None: none.
    xi : float
        Trade-off ξ of the safe objective ``J + ξ (1 - Q)`` (:func:`safe_objective`).
    penalty : {"1-Q", "-logQ"}
        The safety term: ``ξ (1 - Q)`` (the reference's) or ``-ξ log Q``.
    squash : Block or None
        The squashing of the policy output (:func:`core.propagate.predict_trajectory`);
        None: the reference's ``SinSquash(u_max)``.
    """

    u_max: np.ndarray
    dynamics: Block
    cost: Block
    imap: InputMap
    mu0: np.ndarray
    Sigma0: np.ndarray
    H: int
    exploration: float = 0.0
    variance_jitter: float = 0.0
    risk: BoxConstraints | None = None
    xi: float = 0.0
    penalty: str = "1-Q"
    squash: Block | None = None

    def predict(self, policy: Block, *, grad: bool = False) -> Prediction:
        """The predicted trajectory, J and (when asked) dJ/dθ under ``policy``.

        With a positive ``variance_jitter`` the policy is wrapped in
        :class:`core.policy.VarianceJitter` first.
        """
        if self.variance_jitter:
            policy = VarianceJitter(policy, self.variance_jitter)
        return predict_trajectory(
            policy,
            self.u_max,
            self.dynamics,
            self.cost,
            self.imap,
            self.mu0,
            self.Sigma0,
            self.H,
            exploration=self.exploration,
            grad=grad,
            risk=self.risk,
            squash=self.squash,
        )


def safe_objective(
    pred: Prediction, xi: float, penalty: str = "1-Q"
) -> tuple[float, np.ndarray | None]:
    """The SafePILCO objective ``J + ξ (1 - Q)`` (or ``J - ξ log Q``) and its gradient.

    The seed's form ``ξ Q + Σ E[c]`` (its eq. 24) is the reference's reward-side form with the
    sign of the safety term as written there; minimised, it would reward violations. Ours,
    ``J + ξ (1 - Q)``, equals ``J - ξ Q`` up to the constant ξ (same minimiser, same
    gradient) and is ``J`` itself for a policy with ``Q = 1``.

    With ``penalty = "-logQ"`` the objective is ``J - ξ log Q`` (gradient
    ``dJ/dθ - ξ d log Q/dθ``): also 0 at ``Q = 1``, but its gradient does not vanish where Q
    underflows (a policy far from safe), where ``ξ Q d log Q/dθ`` does.

    Parameters
    ----------
    pred : Prediction
        With ``log_q`` (and ``dlogq_dp`` for a gradient) when ``xi`` is not 0.
    xi : float
    penalty : {"1-Q", "-logQ"}

    Returns
    -------
    value : float
    grad : ndarray of shape (P,) or None
        ``dJ/dθ - ξ Q d log Q/dθ``; None when ``pred`` carries no gradient.
    """
    if not xi or pred.log_q is None:
        return pred.J, pred.dJdp
    if penalty == "-logQ":
        value = pred.J - xi * pred.log_q
        return value, None if pred.dJdp is None else pred.dJdp - xi * pred.dlogq_dp
    if penalty != "1-Q":
        raise ValueError(f"penalty must be '1-Q' or '-logQ', not {penalty!r}")
    Q = float(np.exp(pred.log_q))
    value = pred.J + xi * (1.0 - Q)
    if pred.dJdp is None:
        return value, None
    return value, pred.dJdp - xi * Q * pred.dlogq_dp


def improve_policy(
    problem: PolicyProblem,  # or core.particles.ParticleProblem (imported only with JAX)
    policy: Block,
    *,
    method: str = "L-BFGS-B",
    max_iter: int = 150,
    max_evals: int | None = None,
    tol: float = 1e-9,
    lengthscale_range: tuple[float, float] | None = None,
    callback: Callable[[Evaluation], None] | None = None,
    Hinv0: np.ndarray | None = None,
) -> tuple[Block, OptimizeResult]:
    """Minimise J(θ) (or ``J + ξ (1 - Q)`` with constraints) from ``policy`` (a warm start).

    Parameters
    ----------
    problem : PolicyProblem or core.particles.ParticleProblem
        Moment matching, or particles (the same ``predict``; no constraints).
    policy : Block
        Starting policy; its parameters are the optimiser's start.
    method, max_iter, max_evals, tol
        See :func:`core.optimize.minimize_policy`.
    lengthscale_range : (float, float) or None
        Bounds on an RBF policy's length scales (:func:`policy_bounds`).
    callback : callable, optional
        Called with each evaluation.
    Hinv0 : ndarray of shape (P, P), optional
        "minimize-BFGS": the inverse Hessian to start from (the previous iteration's
        ``result.Hinv``, ``optimizer.warm_curvature``).

    Returns
    -------
    policy : Block
        The policy with the best evaluated parameters.
    result : OptimizeResult
        ``result.Hinv``: the end's inverse Hessian with "minimize-BFGS", else None.
    """

    def objective(p: np.ndarray) -> tuple[float, np.ndarray]:
        pred = problem.predict(policy.with_params(p), grad=True)
        xi = problem.xi if problem.risk is not None else 0.0
        return safe_objective(pred, xi, problem.penalty)

    bounds = None
    if lengthscale_range is not None:
        if method != "L-BFGS-B":
            raise ValueError(f"length-scale bounds need method 'L-BFGS-B', not {method!r}")
        bounds = policy_bounds(policy, lengthscale_range)
    result = minimize_policy(
        objective,
        policy.params,
        method=method,
        max_iter=max_iter,
        max_evals=max_evals,
        tol=tol,
        bounds=bounds,
        callback=callback,
        Hinv0=Hinv0,
    )
    return policy.with_params(result.p), result
