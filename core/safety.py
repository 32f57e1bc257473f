"""The risk block: P(Gaussian state in a box) (docs/maths.md §state-constraints-safepilco).

SafePILCO (seed, "Safety and Safe Exploration") scores a policy by ``Q``, the probability that
every predicted state stays in a safe region. Here the safe region is a box on *linear
functionals* of the extended state ``e = [x, sin θ_1, cos θ_1, ...]`` (the state followed by
the trig features the long-term prediction appends anyway): constraint ``k`` reads
``y_k = a_k^T e`` and asks ``low_k <= y_k <= high_k`` (either bound may be infinite). A named
state is ``a_k`` = a unit vector; the cart-pole tip height ``-l cos θ`` and the tip's
horizontal position ``x + l sin θ`` (the tip of :func:`core.cost.cartpole_tip_cost`) are
linear functionals of ``e`` too.

What is computed, exactly
-------------------------
Under ``e ~ N(m, s)`` each ``y_k`` is Gaussian with ``μ_k = a_k^T m`` and
``σ_k^2 = a_k^T s a_k``, so the per-constraint probability

    P_k = Φ(β_k) - Φ(α_k),   α_k = (low_k - μ_k) / σ_k,   β_k = (high_k - μ_k) / σ_k,

is exact (given the Gaussian ``N(m, s)``; with trig features that Gaussian is itself the
moment-matched one). For several constraints this module returns the **product of the
marginals** ``P = Π_k P_k``: exact when the ``y_k`` are independent (one constraint, or a
diagonal covariance over the constrained entries); for boxes centred on the mean it is a lower
bound of the true joint probability (Šidák's inequality); in general it is neither a bound
nor exact. Everything is computed in log space (``scipy.special.log_ndtr``) so a box many
standard deviations from the mean gives a large negative ``log P`` and finite derivatives,
never an underflow to 0 followed by NaN.

Derivatives are with respect to ``(m, s)`` in the symmetric convention of
:mod:`core.moments`; the backward sweep of :func:`core.propagate.predict_trajectory` carries
them to the policy parameters (:func:`core.chain.scalar_grad` in forward mode).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr

from core.dataset import InputMap, augment
from core.export import one_step_risk, point_arrays, point_prediction
from core.gp import GP

__all__ = [
    "BoxConstraints",
    "OnlineGuard",
    "RiskValue",
    "extended_state",
    "log_box_probability",
]

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)


def _log1mexp(x: np.ndarray) -> np.ndarray:
    """``log(1 - exp(x))`` for ``x <= 0``, accurate near 0 and for very negative ``x``."""
    x = np.asarray(x, dtype=float)
    with np.errstate(divide="ignore"):
        return np.where(x > -np.log(2.0), np.log(-np.expm1(x)), np.log1p(-np.exp(x)))


def log_box_probability(alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """``log(Φ(β) - Φ(α))`` element-wise for ``α < β`` (either may be infinite), stably.

    Parameters
    ----------
    alpha, beta : ndarray
        Standardised lower and upper bounds.

    Returns
    -------
    ndarray
        The log-probability; ``-inf`` only where ``α >= β``.

    Steps
    -----
    1) mirror a box above the mean (``α > 0``) to ``[-β, -α]``, so the upper end of the
       interval evaluated is at most where ``Φ`` is not close to 1 in both ends;
    2) ``log Φ(hi) + log(1 - exp(log Φ(lo) - log Φ(hi)))``.
    """
    alpha = np.asarray(alpha, dtype=float)
    beta = np.asarray(beta, dtype=float)
    # 1) mirror
    flip = alpha > 0
    lo = np.where(flip, -beta, alpha)
    hi = np.where(flip, -alpha, beta)
    # 2) difference of CDFs in log space
    lhi = log_ndtr(hi)
    llo = log_ndtr(lo)
    with np.errstate(invalid="ignore"):
        diff = np.where(np.isneginf(llo), -np.inf, llo - lhi)
    out = lhi + _log1mexp(np.minimum(diff, 0.0))
    return np.where(alpha < beta, out, -np.inf)


def _log_phi(x: np.ndarray) -> np.ndarray:
    """Log of the standard normal density (``-inf`` at infinite ``x``)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.where(np.isfinite(x), -0.5 * np.square(x) - _LOG_SQRT_2PI, -np.inf)


@dataclass(frozen=True, slots=True)
class RiskValue:
    """``log P`` of a Gaussian lying in the box, per constraint and in total, with derivatives.

    Attributes
    ----------
    log_p : float
        ``log P = Σ_k log P_k`` (product of the marginals).
    log_pk : ndarray of shape (K,)
        ``log P_k`` per constraint.
    dm : ndarray of shape (N,) or None
        ``d log P / d m``.
    ds : ndarray of shape (N, N) or None
        ``d log P / d s``, symmetric (convention of :mod:`core.moments`).
    """

    log_p: float
    log_pk: np.ndarray
    dm: np.ndarray | None = None
    ds: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class BoxConstraints:
    """Box constraints ``low_k <= a_k^T e <= high_k`` on a Gaussian vector ``e`` (module doc).

    Attributes
    ----------
    A : ndarray of shape (K, N)
        One row ``a_k`` per constraint.
    low, high : ndarray of shape (K,)
        Bounds (``-inf`` / ``inf`` for a one-sided constraint); ``low < high``.
    names : tuple of str
        A label per constraint (for reports).
    """

    A: np.ndarray
    low: np.ndarray
    high: np.ndarray
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        low = np.asarray(self.low, dtype=float).reshape(-1)
        high = np.asarray(self.high, dtype=float).reshape(-1)
        K = A.shape[0]
        if low.shape != (K,) or high.shape != (K,):
            raise ValueError(f"BoxConstraints: low and high must have {K} entries")
        if not np.all(low < high):
            raise ValueError("BoxConstraints: every low must be below its high")
        if not np.all(np.isfinite(A)) or np.any(np.all(A == 0, axis=1)):
            raise ValueError("BoxConstraints: every row of A must be finite and non-zero")
        names = tuple(self.names) or tuple(f"c{k}" for k in range(K))
        if len(names) != K:
            raise ValueError(f"BoxConstraints: {K} names needed, got {len(names)}")
        for name, val in (("A", A), ("low", low), ("high", high)):
            val.flags.writeable = False
            object.__setattr__(self, name, val)
        object.__setattr__(self, "names", names)

    @property
    def K(self) -> int:
        """Number of constraints."""
        return self.A.shape[0]

    @property
    def N(self) -> int:
        """Length of the vector the constraints read."""
        return self.A.shape[1]

    def marginals(self, m: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``μ_k`` and standard deviation ``σ_k`` of each ``y_k = a_k^T e``."""
        mu = self.A @ np.asarray(m, dtype=float)
        var = np.einsum("ki,ij,kj->k", self.A, np.asarray(s, dtype=float), self.A)
        return mu, np.sqrt(np.maximum(var, 0.0))

    def inside(self, e: np.ndarray) -> np.ndarray:
        """Deterministic check: for ``e`` of shape (n, N), a (n, K) boolean array."""
        y = np.atleast_2d(np.asarray(e, dtype=float)) @ self.A.T
        return (y >= self.low) & (y <= self.high)

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> RiskValue:
        """``log P(e in box)`` under ``e ~ N(m, s)`` (product of marginals), derivatives on request.

        Parameters
        ----------
        m : ndarray of shape (N,)
        s : ndarray of shape (N, N)
        grad : bool

        Returns
        -------
        RiskValue

        Steps
        -----
        1) marginal moments μ_k, σ_k and standardised bounds α_k, β_k;
        2) ``log P_k`` by :func:`log_box_probability` (a zero-variance marginal gives 0 or
           ``-inf``, with zero derivatives);
        3) (grad) with ``r_a = φ(α)/P_k``, ``r_b = φ(β)/P_k`` (in log space):
           ``d log P_k/dμ = (r_a - r_b)/σ``, ``d log P_k/dσ = (α r_a - β r_b)/σ``,
           ``dσ/d(σ²) = 1/(2σ)``, ``dμ/dm = a_k``, ``dσ²/ds = a_k a_k^T``.
        """
        m = np.asarray(m, dtype=float)
        s = np.asarray(s, dtype=float)
        if m.shape != (self.N,) or s.shape != (self.N, self.N):
            raise ValueError(
                f"BoxConstraints expects m ({self.N},), s ({self.N}, {self.N}); "
                f"got {m.shape}, {s.shape}"
            )
        # 1) marginals
        mu, sd = self.marginals(m, s)
        pos = sd > 0
        sd_safe = np.where(pos, sd, 1.0)
        alpha = np.where(pos, (self.low - mu) / sd_safe, -1.0)
        beta = np.where(pos, (self.high - mu) / sd_safe, 1.0)
        # 2) log-probabilities
        log_pk = np.where(
            pos,
            log_box_probability(alpha, beta),
            np.where((self.low <= mu) & (mu <= self.high), 0.0, -np.inf),
        )
        log_p = float(np.sum(log_pk))
        if not grad:
            return RiskValue(log_p, log_pk)
        # 3) derivatives
        finite = pos & np.isfinite(log_pk)
        lp = np.where(finite, log_pk, 0.0)
        with np.errstate(over="ignore", invalid="ignore"):
            r_a = np.where(finite, np.exp(_log_phi(alpha) - lp), 0.0)
            r_b = np.where(finite, np.exp(_log_phi(beta) - lp), 0.0)
            a_ra = np.where(np.isfinite(alpha), alpha * r_a, 0.0)
            b_rb = np.where(np.isfinite(beta), beta * r_b, 0.0)
        g_mu = np.where(finite, (r_a - r_b) / sd_safe, 0.0)
        g_sd = np.where(finite, (a_ra - b_rb) / sd_safe, 0.0)
        g_var = g_sd / (2.0 * sd_safe)
        dm = self.A.T @ g_mu
        ds = (self.A.T * g_var) @ self.A
        return RiskValue(log_p, log_pk, dm, 0.5 * (ds + ds.T))


def extended_state(x: np.ndarray, angle_indices) -> np.ndarray:
    """The extended state ``[x, sin θ_1, cos θ_1, ...]`` of deterministic states.

    Parameters
    ----------
    x : ndarray of shape (D,) or (n, D)
    angle_indices : sequence of int

    Returns
    -------
    ndarray of shape (D + 2 A,) or (n, D + 2 A)
    """
    x = np.asarray(x, dtype=float)
    xb = np.atleast_2d(x)
    angles = list(angle_indices)
    trig = np.stack([np.sin(xb[:, angles]), np.cos(xb[:, angles])], axis=2).reshape(len(xb), -1)
    out = np.concatenate([xb, trig], axis=1)
    return out[0] if x.ndim == 1 else out


@dataclass(frozen=True, eq=False)
class OnlineGuard:
    """Risk of a control from a measured state, under the GP model (README "Safety").

    With ``lookahead`` = 1 the risk is that of the next state; with k > 1 also that of the
    k - 1 states after it if the backup controller took over from the next step on: "can the
    backup still keep the system inside after this control?", so that a takeover comes while
    there is room to brake (:meth:`violation_probability`).

    Attributes
    ----------
    gp : GP or SparseGP
        The dynamics model (:class:`core.gp.SEModel`: a full or a sparse GP): inputs
        ``[augmented state, u]``, one output (the change) per state.
    imap : InputMap
    box : BoxConstraints
        On the extended state ``[x, sin/cos]`` (N = D + 2 A).
    threshold : float
        Violation probability above which :meth:`unsafe` says so.
    lookahead : int
        Number of future states checked (>= 1).
    backup : callable, optional
        The backup controller, state (D,) -> control (F,) (needed when ``lookahead`` > 1).
    u_max : ndarray of shape (F,), optional
        Bounds the backup's controls are clipped to, as the trial clips them (None: none).
    """

    gp: GP
    imap: InputMap
    box: BoxConstraints
    threshold: float
    lookahead: int = 1
    backup: Callable[[np.ndarray], np.ndarray] | None = None
    u_max: np.ndarray | None = None

    def __post_init__(self) -> None:
        if int(self.lookahead) != self.lookahead or self.lookahead < 1:
            raise ValueError(f"lookahead must be an integer >= 1, got {self.lookahead}")
        if self.lookahead > 1 and self.backup is None:
            raise ValueError("a lookahead beyond the next state needs the backup controller")
        # derived arrays of the point prediction, computed once per guard (not a cache: a
        # function of the fields alone) on the model's support (the training inputs of a full
        # GP, the pseudo-inputs of a sparse one, as core.gp.predict)
        gp = self.gp
        support = np.asarray(gp.support, dtype=float)  # (n, D); n = M for a sparse GP
        model = {
            key: np.asarray(getattr(gp, key), dtype=float) for key in ("sf2", "sn2", "beta", "iK")
        }
        object.__setattr__(self, "_point_arrays", point_arrays(support, gp.log_ell))
        object.__setattr__(self, "_model", model)

    def _point(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GP mean and latent variance at one input, as :func:`core.gp.predict`, batched
        (:func:`core.export.point_prediction`, which the exported guard calls too)."""
        m = self._model
        return point_prediction(self._point_arrays, m["sf2"], m["beta"], m["iK"], q)

    def _step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        """The mean next state from ``x`` under ``u`` and ``1 - P(next state in box)``.

        :func:`core.export.one_step_risk` (the exported guard's step too):

        Steps
        -----
        1) the GP at the deterministic input ``[augment(x), u]``: the change Δ has mean
           ``μ_a`` and variance ``var_a + σ²_ε,a`` per state, independent across states
           (independent GPs at a deterministic input);
        2) ``x' ~ N(x + μ, diag(var))``; the exact moments of its trig features, in closed
           form for the diagonal covariance (:func:`core.export.extended_moments`);
        3) ``1 - P`` of the box, as the product of the marginals, in log space
           (:func:`core.export.box_risk`).
        """
        q = np.concatenate([augment(x, self.imap.angle_indices), np.asarray(u, float)])
        box = (self.box.A, self.box.low, self.box.high)
        return one_step_risk(self._point_arrays, self._model, box, self.imap.angle_indices, x, q)

    def violation_probability(self, x: np.ndarray, u: np.ndarray) -> float:
        """The risk of applying the control ``u`` at the measured state ``x``.

        ``lookahead`` = 1: ``1 - P(x_{t+1} in box)``, exact under the model's one-step
        predictive at a point. k > 1: the largest of ``1 - P(x_{t+j} in box)``, j = 1..k, where
        ``x_{t+j}`` (j >= 2) is predicted one step from the model's mean path: ``x_{t+1}``'s
        mean, then the mean under the backup's (clipped) control, step after step. Each term
        is a one-step predictive probability: the uncertainty accumulated along the path is
        not propagated (a rollout check, not a k-step risk; README "Safety").

        Steps
        -----
        1) the next state under ``u`` (:meth:`_step`);
        2) j = 2..k: the backup's control at the mean path's state, the next step from it;
           the largest violation probability.
        """
        x = np.asarray(x, dtype=float)
        # 1) the control asked for
        x, p = self._step(x, u)
        # 2) then the backup along the mean path
        for _ in range(self.lookahead - 1):
            ub = np.asarray(self.backup(x), dtype=float).reshape(-1)
            if self.u_max is not None:
                ub = np.clip(ub, -self.u_max, self.u_max)
            x, pj = self._step(x, ub)
            p = max(p, pj)
        return p

    def unsafe(self, x: np.ndarray, u: np.ndarray) -> tuple[bool, float]:
        """Whether the violation probability exceeds the threshold, and that probability."""
        p = self.violation_probability(x, u)
        return p > self.threshold, p
