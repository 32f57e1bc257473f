"""Cost blocks: the immediate cost ``c(v)`` of a Gaussian input, exactly (docs/maths.md §costs).

A cost block reads the entries ``v`` of the joint Gaussian that the cost depends on (for the
tip costs: the augmented state entries ``[x, sin theta, cos theta]``), ``v ~ N(m, s)`` of
dimension D, and returns the moments of the scalar cost (E = 1): ``M = E[c]``,
``S = var[c]`` (1, 1) and ``C = s^{-1} cov[v, c]`` (D, 1), with all input derivatives in the
symmetric convention of :mod:`core.moments`. Every cost also has a deterministic
``evaluate(v)`` for actual trajectories.

Saturating cost and the Gaussian integral behind it
---------------------------------------------------
For a symmetric positive semi-definite ``B`` and ``d = v - z``, ``dm = m - z``:

    L(B) = E[exp(-1/2 d^T B d)] = |I + s B|^{-1/2} exp(-1/2 dm^T T dm),
    T = B (I + s B)^{-1}  (symmetric),
    cov[v, exp(-1/2 d^T B d)] = -L s T dm,
    dL/dm = -L T dm,   dL/ds = L (1/2 t t^T - 1/2 T),   t = T dm.

With ``c = 1 - exp(-1/2 d^T W d)``: ``E[c] = 1 - L(W)``, ``var[c] = L(2W) - L(W)^2`` (the
docs/maths.md §costs formula ``E[exp(-d^T W d)] = L(2W)``) and ``C = L(W) T dm``. A scale mixture of
widths ``sigma_k`` (``W_k = W / sigma_k^2``, costs averaged, as the MATLAB loss allows) uses
``L(W_k)`` and ``L(W_k + W_l)``; one width is the mixture with K = 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from core.moments import Derivatives, Moments, symmetrize

__all__ = [
    "QuadraticCost",
    "SaturatingCost",
    "cartpole_tip_cost",
    "embed",
    "links_tip_cost",
    "pendulum_tip_cost",
]


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def _check_input(m: np.ndarray, s: np.ndarray, D: int, name: str):
    m = np.asarray(m, dtype=float)
    s = np.asarray(s, dtype=float)
    if m.shape != (D,) or s.shape != (D, D):
        raise ValueError(f"{name} expects m ({D},), s ({D}, {D}); got {m.shape}, {s.shape}")
    return m, s


def _check_weights(W: np.ndarray, z: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    W = np.asarray(W, dtype=float)
    z = np.asarray(z, dtype=float).reshape(-1)
    D = z.size
    if W.shape != (D, D):
        raise ValueError(f"{name}: W must be of shape ({D}, {D}) to match z, got {W.shape}")
    if not np.allclose(W, W.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(W).max())):
        raise ValueError(f"{name}: W must be symmetric")
    if np.linalg.eigvalsh(W).min() < -1e-12 * max(1.0, np.abs(W).max()):
        raise ValueError(f"{name}: W must be positive semi-definite")
    return _frozen(symmetrize(W)), _frozen(z)


def _gauss_exp(B: np.ndarray, dm: np.ndarray, s: np.ndarray, grad: bool):
    """``L(B) = E[exp(-1/2 (v-z)^T B (v-z))]`` for ``v ~ N(m, s)``, ``dm = m - z``.

    Parameters
    ----------
    B : ndarray of shape (D, D), symmetric positive semi-definite
    dm : ndarray of shape (D,)
    s : ndarray of shape (D, D)
    grad : bool

    Returns
    -------
    L : float
    t : ndarray of shape (D,)
        ``T dm`` with ``T = B (I + s B)^{-1}``.
    T : ndarray of shape (D, D)
    dLdm : ndarray of shape (D,) or None
    dLds : ndarray of shape (D, D) or None (symmetric convention)

    Steps
    -----
    1) ``T = B (I + s B)^{-1}`` as the solve ``(I + B s) T = B`` (symmetrised);
    2) ``L = |I + s B|^{-1/2} exp(-1/2 dm^T T dm)`` (module docstring);
    3) (grad) ``dL/dm = -L t``, ``dL/ds = L (t t^T - T) / 2``.
    """
    D = dm.size
    # 1) T = B (I + s B)^{-1} = (I + B s)^{-1} B
    T = symmetrize(np.linalg.solve(np.eye(D) + B @ s, B))
    t = T @ dm
    # 2) L
    _, logdet = np.linalg.slogdet(np.eye(D) + s @ B)
    L = float(np.exp(-0.5 * logdet - 0.5 * dm @ t))
    if not grad:
        return L, t, T, None, None
    # 3) derivatives
    return L, t, T, -L * t, 0.5 * L * (np.outer(t, t) - T)


@dataclass(frozen=True, eq=False)
class SaturatingCost:
    """Saturating cost ``c(v) = 1 - exp(-1/2 (v - z)^T W (v - z))`` (docs/maths.md §costs).

    With several ``widths`` sigma_k it is the scale mixture
    ``c(v) = 1 - mean_k exp(-1/2 (v - z)^T (W / sigma_k^2) (v - z))``; ``widths=None`` means
    the single width 1 (``W`` used as given).

    Parameters
    ----------
    W : ndarray of shape (D, D)
        Symmetric positive semi-definite weight matrix (e.g. ``C^T C``, or
        ``C^T C / sigma_c^2`` without widths).
    z : ndarray of shape (D,)
        Target.
    widths : sequence of float, optional
        Positive widths sigma_k of the mixture.
    """

    W: np.ndarray
    z: np.ndarray
    widths: np.ndarray | Sequence[float] | None = None
    n_params: ClassVar[int] = 0
    _Wk: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        W, z = _check_weights(self.W, self.z, "SaturatingCost")
        widths = np.ones(1) if self.widths is None else np.asarray(self.widths, float).ravel()
        if widths.size == 0 or np.any(~np.isfinite(widths)) or np.any(widths <= 0):
            raise ValueError(f"SaturatingCost: widths must be positive, got {widths}")
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "widths", _frozen(widths))
        object.__setattr__(self, "_Wk", _frozen(W[None] / widths[:, None, None] ** 2))

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> Moments:
        """Moments of the cost for ``v ~ N(m, s)``.

        Parameters
        ----------
        m : ndarray of shape (D,)
        s : ndarray of shape (D, D)
        grad : bool

        Returns
        -------
        Moments
            ``M`` (1,) = E[c], ``S`` (1, 1) = var[c], ``C`` (D, 1) = s^{-1} cov[v, c];
            derivatives as in :class:`core.moments.Derivatives` when ``grad``.

        Steps
        -----
        1) per width: ``L_k = L(W_k)``; ``E[c] = 1 - mean_k L_k``,
           ``C = mean_k L_k T_k dm`` (module docstring);
        2) per pair of widths: ``E[e_k e_l] = L(W_k + W_l)``;
           ``var[c] = mean_kl (L(W_k + W_l) - L_k L_l)``;
        3) (grad) chain ``dL``; ``d(L t)/dm = L (T - t t^T)``,
           ``d(L t)_a/ds_pq = L (t_a (t_p t_q - T_pq) / 2 - (T_ap t_q + T_aq t_p) / 2)``.
        """
        m, s = _check_input(m, s, self.z.size, "SaturatingCost")
        dm = m - self.z
        K = self.widths.size
        # 1) single widths
        single = [_gauss_exp(Wk, dm, s, grad) for Wk in self._Wk]
        L = np.array([r[0] for r in single])
        t = np.array([r[1] for r in single])  # (K, D)
        T = np.array([r[2] for r in single])  # (K, D, D)
        M = np.array([1.0 - L.mean()])
        C = (L[:, None] * t).mean(0)[:, None]
        # 2) pairs of widths (symmetric in k, l)
        pair = [
            [_gauss_exp(self._Wk[k] + self._Wk[j], dm, s, grad) for j in range(K)] for k in range(K)
        ]
        L2 = np.array([[r[0] for r in row] for row in pair])
        S = np.array([[(L2 - np.outer(L, L)).mean()]])
        if not grad:
            return Moments(M, S, C)
        # 3) derivatives
        dLdm = np.array([r[3] for r in single])  # (K, D)
        dLds = np.array([r[4] for r in single])  # (K, D, D)
        dL2dm = np.array([[r[3] for r in row] for row in pair])  # (K, K, D)
        dL2ds = np.array([[r[4] for r in row] for row in pair])  # (K, K, D, D)
        dMdm = -dLdm.mean(0)[None]
        dMds = -dLds.mean(0)[None]
        # d(L_k L_l) summed over k, l = 2 K mean(L) sum_k dL_k
        dSdm = (dL2dm.mean((0, 1)) - 2.0 * L.mean() * dLdm.mean(0))[None, None]
        dSds = (dL2ds.mean((0, 1)) - 2.0 * L.mean() * dLds.mean(0))[None, None]
        tt = t[:, :, None] * t[:, None, :]  # (K, D, D)
        dLt_dm = L[:, None, None] * (T - tt)  # (K, D, D): [k, a, i]
        Tt = T[:, :, :, None] * t[:, None, None, :]  # (K, a, p, q) = T_ap t_q
        dLt_ds = L[:, None, None, None] * (
            0.5 * t[:, :, None, None] * (tt - T)[:, None] - 0.5 * (Tt + Tt.transpose(0, 1, 3, 2))
        )
        dCdm = dLt_dm.mean(0)[:, None, :]
        dCds = dLt_ds.mean(0)[:, None, :, :]
        return Moments(M, S, C, Derivatives(dMdm, dMds, dSdm, dSds, dCdm, dCds))

    def evaluate(self, v: np.ndarray) -> np.ndarray:
        """Cost of deterministic inputs: ``v`` of shape (N, D) -> ``c`` of shape (N,)."""
        d = np.asarray(v, dtype=float) - self.z
        q = np.einsum("ni,kij,nj->nk", d, self._Wk, d)
        return 1.0 - np.exp(-0.5 * q).mean(1)


@dataclass(frozen=True, eq=False)
class QuadraticCost:
    """Quadratic cost ``c(v) = (v - z)^T W (v - z)``, exact moments.

    For ``v ~ N(m, s)``, ``dm = m - z``: ``E[c] = tr(W s) + dm^T W dm``,
    ``var[c] = 2 tr(W s W s) + 4 dm^T W s W dm``, ``cov[v, c] = 2 s W dm`` so ``C = 2 W dm``.

    Parameters
    ----------
    W : ndarray of shape (D, D)
        Symmetric positive semi-definite weight matrix.
    z : ndarray of shape (D,)
        Target.
    """

    W: np.ndarray
    z: np.ndarray
    n_params: ClassVar[int] = 0

    def __post_init__(self) -> None:
        W, z = _check_weights(self.W, self.z, "QuadraticCost")
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "z", z)

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> Moments:
        """Moments of the cost for ``v ~ N(m, s)``.

        Parameters
        ----------
        m : ndarray of shape (D,)
        s : ndarray of shape (D, D)
        grad : bool

        Returns
        -------
        Moments
            ``M`` (1,), ``S`` (1, 1), ``C`` (D, 1); derivatives when ``grad``.

        Steps
        -----
        1) ``w = W dm``, ``WsW``; moments from the class docstring;
        2) (grad) ``dM/dm = 2 w``, ``dM/ds = W``, ``dS/dm = 8 WsW dm``,
           ``dS/ds = 4 WsW + 4 w w^T``, ``dC/dm = 2 W``, ``dC/ds = 0``.
        """
        m, s = _check_input(m, s, self.z.size, "QuadraticCost")
        W = self.W
        D = m.size
        # 1) moments
        dm = m - self.z
        w = W @ dm
        WsW = symmetrize(W @ s @ W)
        M = np.array([np.sum(W * s) + dm @ w])
        S = np.array([[2.0 * np.sum(WsW * s) + 4.0 * dm @ WsW @ dm]])
        C = 2.0 * w[:, None]
        if not grad:
            return Moments(M, S, C)
        # 2) derivatives
        dMdm = 2.0 * w[None]
        dMds = W[None].copy()
        dSdm = (8.0 * WsW @ dm)[None, None]
        dSds = (4.0 * WsW + 4.0 * np.outer(w, w))[None, None]
        dCdm = 2.0 * W[:, None, :]
        dCds = np.zeros((D, 1, D, D))
        return Moments(M, S, C, Derivatives(dMdm, dMds, dSdm, dSds, dCdm, dCds))

    def evaluate(self, v: np.ndarray) -> np.ndarray:
        """Cost of deterministic inputs: ``v`` of shape (N, D) -> ``c`` of shape (N,)."""
        d = np.asarray(v, dtype=float) - self.z
        return np.einsum("ni,ij,nj->n", d, self.W, d)


def embed(
    cost: SaturatingCost | QuadraticCost, idx: Sequence[int], D: int
) -> SaturatingCost | QuadraticCost:
    """The same cost acting on a longer vector of which it reads the entries ``idx``.

    ``W`` and ``z`` are zero-padded, so the cost of ``v`` (D,) equals the original cost of
    ``v[idx]``, and its moments equal the original moments on the marginal of ``v[idx]``
    (``C`` is zero on the entries not read). Use it to hand, e.g., the cart-pole tip cost on
    ``[x, sin theta, cos theta]`` the whole augmented state ``[x, dx, dtheta, sin, cos]``
    (``embed(cartpole_tip_cost(l, w), [0, 3, 4], 5)``).

    Parameters
    ----------
    cost : SaturatingCost or QuadraticCost
        Cost on d = ``len(idx)`` entries.
    idx : sequence of int, of length d
        Distinct positions of the cost's inputs in the longer vector.
    D : int
        Length of the longer vector.

    Returns
    -------
    SaturatingCost or QuadraticCost
        Of the same type (and widths), on D entries.
    """
    idx = np.asarray(idx, dtype=int).reshape(-1)
    if (
        idx.size != cost.z.size
        or np.unique(idx).size != idx.size
        or idx.min() < 0
        or idx.max() >= D
    ):
        raise ValueError(f"embed: idx must be {cost.z.size} distinct positions in range({D})")
    W = np.zeros((D, D))
    W[np.ix_(idx, idx)] = cost.W
    z = np.zeros(D)
    z[idx] = cost.z
    if isinstance(cost, SaturatingCost):
        return SaturatingCost(W, z, cost.widths)
    return QuadraticCost(W, z)


def _widths(width: float | Sequence[float]) -> np.ndarray:
    return np.atleast_1d(np.asarray(width, dtype=float)).ravel()


def cartpole_tip_cost(length: float, width: float | Sequence[float]) -> SaturatingCost:
    """Saturating tip-distance cost of the cart-pole on ``v = [x, sin theta, cos theta]``.

    docs/maths.md §costs: theta = 0 hangs down, theta = pi is upright; the tip is at
    ``(x + l sin theta, -l cos theta)`` and the target tip at ``(0, l)``, so with
    ``z = [0, 0, -1]`` and ``C = [[1, l, 0], [0, 0, l]]`` the squared tip distance is
    ``|C (v - z)|^2`` and ``c = 1 - exp(-d^2 / (2 width^2))``.

    Parameters
    ----------
    length : float
        Pendulum length l (pivot to tip).
    width : float or sequence of float
        Cost width sigma_c (0.25 in the published setting); several widths give the scale
        mixture (costs averaged).

    Returns
    -------
    SaturatingCost
        With ``W = C^T C`` and ``widths = width`` (i.e. ``W_k = C^T C / width_k^2``).
    """
    l = float(length)
    C = np.array([[1.0, l, 0.0], [0.0, 0.0, l]])
    return SaturatingCost(C.T @ C, np.array([0.0, 0.0, -1.0]), _widths(width))


def pendulum_tip_cost(length: float, width: float | Sequence[float]) -> SaturatingCost:
    """Saturating tip-distance cost of the pendulum on ``v = [sin theta, cos theta]``.

    Tip ``(l sin theta, -l cos theta)``, target ``(0, l)``: ``z = [0, -1]``,
    ``C = [[l, 0], [0, l]]``, ``c = 1 - exp(-|C (v - z)|^2 / (2 width^2))`` (docs/maths.md §costs).

    Parameters
    ----------
    length : float
        Pendulum length l.
    width : float or sequence of float
        Cost width(s); several give the scale mixture.

    Returns
    -------
    SaturatingCost
        With ``W = C^T C`` and ``widths = width``.
    """
    l = float(length)
    C = np.array([[l, 0.0], [0.0, l]])
    return SaturatingCost(C.T @ C, np.array([0.0, -1.0]), _widths(width))


def links_tip_cost(
    lengths: Sequence[float], width: float | Sequence[float], *, cart: bool = False
) -> SaturatingCost:
    """Saturating distance of the outer tip of a chain of links from its upright target.

    For links of lengths ``l_1 .. l_K`` with ABSOLUTE angles ``theta_k`` (each against the
    vertical, 0 hanging down, pi upright) on a fixed pivot, or on a cart at ``x``
    (``cart=True``), the outer tip is at
    ``(x + sum_k l_k sin theta_k, -sum_k l_k cos theta_k)`` (x = 0 without a cart), which is
    linear in ``v = [x, sin theta_1, cos theta_1, ..., sin theta_K, cos theta_K]`` (``x``
    only with a cart). The target is the tip with every link upright, ``(0, sum_k l_k)``: with
    ``z = [0, 0, -1, ..., 0, -1]`` and ``C = [[1, l_1, 0, ..., l_K, 0], [0, 0, l_1, ..., 0,
    l_K]]`` (the first column only with a cart) the squared distance is ``|C (v - z)|^2``
    and ``c = 1 - exp(-d^2 / (2 width^2))`` (the reference's loss_dp.m, loss_pendubot.m,
    loss_cdp.m in our angle convention). One link is :func:`pendulum_tip_cost`
    (:func:`cartpole_tip_cost` with a cart).

    Parameters
    ----------
    lengths : sequence of float, of length K >= 1
        Link lengths, m, from the pivot outwards.
    width : float or sequence of float
        Cost width(s) sigma_c, m; several give the scale mixture (costs averaged).
    cart : bool
        Whether ``v`` starts with the cart position ``x``.

    Returns
    -------
    SaturatingCost
        On ``v`` of dimension ``2 K`` (``2 K + 1`` with a cart), with ``W = C^T C`` and
        ``widths = width``.
    """
    l = np.asarray(lengths, dtype=float).ravel()
    if l.size == 0 or np.any(~np.isfinite(l)) or np.any(l <= 0):
        raise ValueError(f"links_tip_cost: lengths must be positive, got {l}")
    K, c0 = l.size, int(cart)
    C = np.zeros((2, c0 + 2 * K))
    if cart:
        C[0, 0] = 1.0
    C[0, c0 + 2 * np.arange(K)] = l  # horizontal: sum l_k sin theta_k
    C[1, c0 + 2 * np.arange(K) + 1] = l  # vertical (down): sum l_k cos theta_k
    z = np.zeros(c0 + 2 * K)
    z[c0 + 2 * np.arange(K) + 1] = -1.0
    return SaturatingCost(C.T @ C, z, _widths(width))
