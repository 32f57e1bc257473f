"""Long-term prediction of the state distribution, the expected cost J(θ) and dJ/dθ.

One step of docs/maths.md §long-term-prediction, composed from blocks by the chain helper
(:mod:`core.chain`): the joint Gaussian over ``x_t`` grows by the trig features, the
pre-squash policy output, the squashed control and the GP's predicted state change, and the
next state is the affine map
``x_{t+1} = x_t + Δ_t``. The policy gradient rides along in forward mode (docs/maths.md
§forward-mode-gradient) because every block returns its derivatives and the chain rule of
:func:`core.chain.append` is applied to them, in two halves per step: the value half
(:func:`core.chain.grow`, the blocks called with their derivatives) and then the derivative
half (:func:`core.chain.chain_append`, :func:`core.chain.chain_linear`) on each block of
parameter columns, one task each on the caller's :class:`core.parallel.Workers`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.chain import chain_append, chain_linear, chain_scalar, grow
from core.dataset import InputMap
from core.moments import Block
from core.parallel import Workers, column_blocks, run_tasks
from core.safety import BoxConstraints
from core.squash import SinSquash
from core.trig import TrigBlock

__all__ = ["Prediction", "predict_trajectory"]


@dataclass(frozen=True, slots=True)
class Prediction:
    """Predicted trajectory distribution and expected cost under a policy.

    Attributes
    ----------
    mu : ndarray of shape (H+1, D)
        State means μ_t, t = 0..H.
    Sigma : ndarray of shape (H+1, D, D)
        State covariances Σ_t.
    cost_mean : ndarray of shape (H+1,)
        E[c(x_t)]; the entry at t = 0 is reported but not part of J.
    cost_var : ndarray of shape (H+1,)
        var[c(x_t)].
    J : float
        Σ_{t=1..H} (E[c(x_t)] + b · std[c(x_t)]) (docs/maths.md §costs, exploration weight b).
    dJdp : ndarray of shape (P,) or None
        Analytic gradient of J with respect to the policy parameters (when asked).
    log_p_safe : ndarray of shape (H+1,) or None
        With box constraints: ``log P_t``, the log-probability that ``x_t`` lies in the box
        (:mod:`core.safety`; the entry at t = 0 is reported but not part of Q).
    log_q : float or None
        ``log Q = Σ_{t=1..H} log P_t`` (docs/maths.md §state-constraints-safepilco).
    dlogq_dp : ndarray of shape (P,) or None
        ``d log Q / dθ`` (with constraints and ``grad``).
    """

    mu: np.ndarray
    Sigma: np.ndarray
    cost_mean: np.ndarray
    cost_var: np.ndarray
    J: float
    dJdp: np.ndarray | None = None
    log_p_safe: np.ndarray | None = None
    log_q: float | None = None
    dlogq_dp: np.ndarray | None = None

    @property
    def Q(self) -> float | None:
        """``Q = exp(log Q)``, the predicted probability of staying in the box (or None)."""
        return None if self.log_q is None else float(np.exp(self.log_q))


@dataclass(slots=True)
class _Tangent:
    """The joint's derivatives along one block of parameter columns (one task's state)."""

    cols: slice
    dm: np.ndarray  # (N, K)
    ds: np.ndarray  # (N, N, K)


def _replay(tan: _Tangent, ops: list, P: int, dJdp: np.ndarray, dlogq: np.ndarray | None) -> None:
    """Carry one step's chain rule on the columns ``tan.cols`` (the derivative half).

    ``ops`` is the step's record of the value half (:func:`predict_trajectory`), in order:

    * ``("append", idx, s_I, mom, n_params, param_slice)`` -- :func:`core.chain.chain_append`;
    * ``("linear", A)`` -- :func:`core.chain.chain_linear`;
    * ``("cost", c, w_s)`` -- ``dJ/dθ += dm[c] + w_s ds[c, c]`` on these columns;
    * ``("risk", ext, g_m, g_s)`` -- ``d log Q/dθ += g_m dm_ext + g_s : ds_ext,ext``
      (:func:`core.chain.chain_scalar`).

    Writes only the columns ``tan.cols`` of ``dJdp`` and ``dlogq``, and ``tan`` itself.
    """
    cols = tan.cols
    for op in ops:
        kind = op[0]
        if kind == "append":
            _, idx, s_I, mom, n_params, param_slice = op
            tan.dm, tan.ds = chain_append(
                tan.dm,
                tan.ds,
                idx,
                s_I,
                mom,
                n_params=n_params,
                param_slice=param_slice,
                P=P,
                cols=cols,
            )
        elif kind == "linear":
            tan.dm, tan.ds = chain_linear(tan.dm, tan.ds, op[1])
        elif kind == "cost":
            _, c, w_s = op
            dJdp[cols] += tan.dm[c]
            if w_s:
                dJdp[cols] += w_s * tan.ds[c, c]
        else:  # risk
            _, ext, g_m, g_s = op
            dlogq[cols] += chain_scalar(tan.dm, tan.ds, ext, g_m, g_s)


def predict_trajectory(
    policy: Block,
    u_max: np.ndarray,
    dynamics: Block,
    cost: Block,
    imap: InputMap,
    mu0: np.ndarray,
    Sigma0: np.ndarray,
    H: int,
    *,
    exploration: float = 0.0,
    grad: bool = False,
    risk: BoxConstraints | None = None,
    workers: Workers | None = None,
    squash: Block | None = None,
) -> Prediction:
    """Predict ``p(x_1), ..., p(x_H)`` and the expected long-term cost.

    See docs/maths.md §long-term-prediction.

    Parameters
    ----------
    policy : Block
        Pre-squash policy on the augmented state (``n_params`` = P parameters θ).
    u_max : ndarray of shape (F,)
        Control bounds of the sine squashing (docs/maths.md §sine-squashing).
    dynamics : Block
        GP block on ``[augmented state, u]`` returning the state change Δ of shape (D,)
        (moment matching, linearisation or mean mode, :class:`core.gp.GPBlock`).
    cost : Block
        Cost block on the augmented state (E = 1).
    imap : InputMap
        The index sets of the state, its augmentation and the controls.
    mu0 : ndarray of shape (D,)
    Sigma0 : ndarray of shape (D, D)
    H : int
        Horizon in steps.
    exploration : float
        Weight b of the exploration term b · std[c] (0 for none).
    grad : bool
        Also compute dJ/dθ in forward mode.
    risk : BoxConstraints, optional
        Box constraints on the extended state ``[x, sin/cos of the angles]``
        (:mod:`core.safety`); with them the prediction carries ``log P_t``, ``log Q`` and
        (with ``grad``) ``d log Q / dθ``.
    workers : core.parallel.Workers, optional
        Threads for the derivative half: the forward-mode chain rule of each step is carried
        on fixed blocks of parameter columns (:func:`core.parallel.column_blocks`), one task
        per block. (The GP block has its own ``workers`` for its output pairs.) The result
        does not depend on it.
    squash : Block, optional
        The squashing of the policy output to ``[-u_max, u_max]``; default
        ``SinSquash(u_max)``, the reference's ``(9 sin y + sin 3y) / 8``
        (:class:`core.squash.SineSquash` is the pure sine).

    Returns
    -------
    Prediction

    Steps
    -----
    For t = 0..H, the value half on the joint's moments (recording what the chain rule
    needs), then, with ``grad``, the derivative half of the step on every block of columns:
    1) append sin/cos of the angles (docs/maths.md §trig-augmentation); (risk) ``log P_t``
       on ``[x_t, sin/cos]`` and its chain to θ (:func:`core.chain.scalar_grad`'s form);
    2) the cost block on the augmented state: E[c(x_t)], var[c(x_t)] and their derivatives;
    3) (t < H) the policy on the augmented state, then the sine squashing
       (docs/maths.md §sine-squashing);
    4) the dynamics block on [augmented state, u] gives Δ_t (docs/maths.md §propagation-modes);
    5) x_{t+1} = x_t + Δ_t: an affine map of the joint, keeping its first D entries;
    6) (grad) the step's chain rule on each block of columns (one task each on ``workers``).
    """
    D = imap.D
    P = policy.n_params
    if squash is None:
        squash = SinSquash(np.asarray(u_max, dtype=float))
    m = np.array(mu0, dtype=float).reshape(-1)
    s = np.array(Sigma0, dtype=float)

    mu = np.empty((H + 1, D))
    Sigma = np.empty((H + 1, D, D))
    cost_mean = np.empty(H + 1)
    cost_var = np.empty(H + 1)
    J = 0.0
    dJdp = np.zeros(P) if grad else None
    log_p_safe = None if risk is None else np.empty(H + 1)
    log_q = None if risk is None else 0.0
    dlogq = np.zeros(P) if (grad and risk is not None) else None
    tangents = []
    if grad:
        tangents = [
            _Tangent(c, np.zeros((D, c.stop - c.start)), np.zeros((D, D, c.stop - c.start)))
            for c in column_blocks(P)
        ]
    angles = np.asarray(imap.angle_indices, dtype=int)

    def step_append(block, idx, ops, param_slice=None):
        nonlocal m, s
        m, s, mom, s_I = grow(m, s, block, idx, grad=grad)
        if grad:
            ops.append(("append", np.asarray(idx, int), s_I, mom, block.n_params, param_slice))
        return mom

    for t in range(H + 1):
        ops: list = []
        mu[t], Sigma[t] = m[:D], s[:D, :D]
        # 1) trig features of the angles; the risk on [x_t, sin/cos]
        start = m.size
        if angles.size:
            step_append(TrigBlock(), angles, ops)
        aug = imap.policy_input_indices(start)
        if risk is not None:
            rv = risk(m, s, grad=grad)
            log_p_safe[t] = rv.log_p
            if t > 0:
                log_q += rv.log_p
                if grad:
                    ops.append(("risk", np.arange(m.size), np.asarray(rv.dm, float), rv.ds))
        # 2) immediate cost at x_t
        step_append(cost, aug, ops)
        c = m.size - 1
        cost_mean[t], cost_var[t] = m[c], max(s[c, c], 0.0)
        if t > 0:
            J += cost_mean[t]
            w_s = 0.0
            if exploration:
                std = np.sqrt(cost_var[t])
                J += exploration * std
                if std > 0:
                    w_s = exploration / (2.0 * std)
            if grad:
                ops.append(("cost", c, w_s))
        if t < H:
            # 3) policy and squashing
            start = m.size
            step_append(policy, aug, ops, param_slice=slice(0, P))
            pre = np.arange(start, m.size)
            start = m.size
            step_append(squash, pre, ops)
            u_idx = np.arange(start, m.size)
            # 4) GP on [augmented state, u]
            start = m.size
            step_append(dynamics, np.concatenate([aug, u_idx]), ops)
            delta = np.arange(start, m.size)
            # 5) x_{t+1} = x_t + Δ_t
            A = np.zeros((D, m.size))
            A[:, :D] = np.eye(D)
            A[np.arange(D), delta] = 1.0  # one GP output per state (docs/maths.md §gp-model)
            m = A @ m
            s = A @ s @ A.T
            s = 0.5 * (s + s.T)
            if grad:
                ops.append(("linear", A))
        # 6) the step's chain rule, one task per block of columns
        if grad:
            run_tasks(workers, lambda tan, ops=ops: _replay(tan, ops, P, dJdp, dlogq), tangents)
    return Prediction(
        mu,
        Sigma,
        cost_mean,
        cost_var,
        float(J),
        dJdp,
        log_p_safe,
        None if log_q is None else float(log_q),
        dlogq,
    )
