"""Long-term prediction of the state distribution, the expected cost J(θ) and dJ/dθ.

One step of docs/maths.md §long-term-prediction, composed from blocks by the chain helper
(:mod:`core.chain`): the joint Gaussian over ``x_t`` grows by the trig features, the
pre-squash policy output, the squashed control and the GP's predicted state change, and the
next state is the affine map
``x_{t+1} = x_t + Δ_t``. The policy gradient comes in reverse mode (docs/maths.md
§reverse-mode-gradient): the forward pass (:func:`core.chain.grow`, the blocks called with
their derivatives) records each block's derivatives on a tape, and one backward sweep
(:func:`core.chain.vjp_append`, :func:`core.chain.vjp_linear`) carries the adjoints of J
(and of log Q) from the last step to the first, adding each policy call's parameter
derivatives on the way. Its cost does not grow with the number of policy parameters beyond
one contraction per step; forward mode (:func:`core.chain.append`) would cost O(N² P) per
block.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.chain import grow, vjp_append, vjp_linear
from core.dataset import InputMap
from core.moments import Block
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


def _backward(tape: list, N: int, P: int, R: int) -> np.ndarray:
    """The backward sweep: the adjoints of θ for J (and log Q) from the prediction's tape.

    docs/maths.md §reverse-mode-gradient. ``tape`` is the record of the value half of every
    step (:func:`predict_trajectory`), in order:

    * ``("append", idx, s_I, mom, n_params, param_slice)`` -- :func:`core.chain.vjp_append`;
    * ``("linear", A)`` -- :func:`core.chain.vjp_linear`;
    * ``("cost", c, w_s)`` -- ``J`` gains ``m[c] + b sqrt(s[c, c])``: its adjoint gains 1 at
      ``m[c]`` and ``w_s = b / (2 std)`` at ``s[c, c]``;
    * ``("risk", ext, g_m, g_s)`` -- ``log Q`` gains ``log P_t``, whose derivatives with
      respect to the moments of the entries ``ext`` are ``g_m``, ``g_s``.

    Parameters
    ----------
    tape : list
    N : int
        Length of the joint after the last entry of the tape.
    P : int
        Number of parameters.
    R : int
        Number of adjoints carried, 2: J and log Q.

    Returns
    -------
    ndarray of shape (P, R)
        ``dJ/dθ`` in column 0, ``d log Q/dθ`` in column 1 (zero without risk entries).
    """
    gm = np.zeros((N, R))
    gs = np.zeros((N, N, R))
    gp = np.zeros((P, R))
    for op in reversed(tape):
        kind = op[0]
        if kind == "append":
            _, idx, s_I, mom, n_params, param_slice = op
            gm, gs = vjp_append(
                gm, gs, idx, s_I, mom, n_params=n_params, param_slice=param_slice, gp=gp
            )
        elif kind == "linear":
            gm, gs = vjp_linear(gm, gs, op[1])
        elif kind == "cost":
            _, c, w_s = op
            gm[c, 0] += 1.0
            gs[c, c, 0] += w_s
        else:  # risk
            _, ext, g_m, g_s = op
            gm[ext, 1] += g_m
            gs[ext[:, None], ext, 1] += g_s
    return gp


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
        Also compute dJ/dθ (reverse mode; the tape holds every step's block derivatives
        until the backward sweep, O(H (N² + D_pol F P)) floats).
    risk : BoxConstraints, optional
        Box constraints on the extended state ``[x, sin/cos of the angles]``
        (:mod:`core.safety`); with them the prediction carries ``log P_t``, ``log Q`` and
        (with ``grad``) ``d log Q / dθ``.
    squash : Block, optional
        The squashing of the policy output to ``[-u_max, u_max]``; default
        ``SinSquash(u_max)``, the reference's ``(9 sin y + sin 3y) / 8``
        (:class:`core.squash.SineSquash` is the pure sine).

    Returns
    -------
    Prediction

    Steps
    -----
    For t = 0..H, on the joint's moments (with ``grad``, recording on the tape what the
    chain rule needs):
    1) append sin/cos of the angles (docs/maths.md §trig-augmentation); (risk) ``log P_t``
       on ``[x_t, sin/cos]``, its derivatives in (m, s) on the tape (log Q's adjoint);
    2) the cost block on the augmented state: E[c(x_t)], var[c(x_t)] and their derivatives;
    3) (t < H) the policy on the augmented state, then the sine squashing
       (docs/maths.md §sine-squashing);
    4) the dynamics block on [augmented state, u] gives Δ_t (docs/maths.md §propagation-modes);
    5) x_{t+1} = x_t + Δ_t: an affine map of the joint, keeping its first D entries;
    6) (grad) the backward sweep over the tape (:func:`_backward`).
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
    dJdp = None
    log_p_safe = None if risk is None else np.empty(H + 1)
    log_q = None if risk is None else 0.0
    dlogq = None
    tape: list = []  # with grad: what the backward sweep needs, in order
    angles = np.asarray(imap.angle_indices, dtype=int)

    def step_append(block, idx, param_slice=None):
        nonlocal m, s
        m, s, mom, s_I = grow(m, s, block, idx, grad=grad)
        if grad:
            tape.append(("append", np.asarray(idx, int), s_I, mom, block.n_params, param_slice))
        return mom

    for t in range(H + 1):
        mu[t], Sigma[t] = m[:D], s[:D, :D]
        # 1) trig features of the angles; the risk on [x_t, sin/cos]
        start = m.size
        if angles.size:
            step_append(TrigBlock(), angles)
        aug = imap.policy_input_indices(start)
        if risk is not None:
            rv = risk(m, s, grad=grad)
            log_p_safe[t] = rv.log_p
            if t > 0:
                log_q += rv.log_p
                if grad:
                    tape.append(("risk", np.arange(m.size), np.asarray(rv.dm, float), rv.ds))
        # 2) immediate cost at x_t
        step_append(cost, aug)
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
                tape.append(("cost", c, w_s))
        if t < H:
            # 3) policy and squashing
            start = m.size
            step_append(policy, aug, param_slice=slice(0, P))
            pre = np.arange(start, m.size)
            start = m.size
            step_append(squash, pre)
            u_idx = np.arange(start, m.size)
            # 4) GP on [augmented state, u]
            start = m.size
            step_append(dynamics, np.concatenate([aug, u_idx]))
            delta = np.arange(start, m.size)
            # 5) x_{t+1} = x_t + Δ_t
            A = np.zeros((D, m.size))
            A[:, :D] = np.eye(D)
            A[np.arange(D), delta] = 1.0  # one GP output per state (docs/maths.md §gp-model)
            m = A @ m
            s = A @ s @ A.T
            s = 0.5 * (s + s.T)
            if grad:
                tape.append(("linear", A))
    # 6) the backward sweep
    if grad:
        # two adjoints always (log Q's zero without constraints), so that dJ/dθ is the same
        # bit for bit with and without box constraints
        g = _backward(tape, m.size, P, 2)
        dJdp = g[:, 0].copy()
        dlogq = None if risk is None else g[:, 1].copy()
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
