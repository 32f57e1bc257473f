"""Exact moments of sinusoids of a Gaussian: the trig augmentation of angles.

See docs/maths.md §trig-augmentation.

The one piece of maths here is :func:`sinusoid_moments`: the moments of ``y = A g(x)`` with
features ``g_r(x) = sin(w_r^T x + phi_r)`` for ``x ~ N(m, s)``. It rests on the characteristic
function of a Gaussian,

    h(w, phi) = E[cos(w^T x + phi)] = exp(-1/2 w^T s w) cos(w^T m + phi),

which gives every moment (docs/maths.md §sinusoid-moments):

* ``E[g_r] = h(w_r, phi_r - pi/2)``;
* ``E[g_r g_q] = 1/2 (h(w_r - w_q, phi_r - phi_q) - h(w_r + w_q, phi_r + phi_q))``
  (``sin a sin b = 1/2 (cos(a - b) - cos(a + b))``), so cross terms between different angles
  come out exactly;
* ``cov[x, g_r] = s w_r h(w_r, phi_r)`` (Stein's lemma), i.e. ``C_r = w_r h(w_r, phi_r)``;

and its derivatives ``dh/dm = h(w, phi + pi/2) w``, ``dh/ds = -1/2 h(w, phi) w w^T``
(symmetric convention of :mod:`core.moments`).

:class:`TrigBlock` (sin/cos of angles, the MATLAB gTrig) and :class:`core.squash.SinSquash`
(sine squashing, the MATLAB gSat) are both instances of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from core.moments import Derivatives, Moments, symmetrize

__all__ = ["TrigBlock", "sinusoid_moments"]


def _h(w: np.ndarray, phi: np.ndarray, m: np.ndarray, s: np.ndarray):
    """``exp(-1/2 w^T s w)`` times ``cos`` and ``sin`` of ``w^T m + phi``, batched over ``w``.

    Parameters
    ----------
    w : ndarray of shape (..., D)
    phi : ndarray of shape (...)
    m : ndarray of shape (D,)
    s : ndarray of shape (D, D)

    Returns
    -------
    hc, hs : ndarrays of shape (...)
        ``h(w, phi)`` and ``h(w, phi - pi/2) = exp(-1/2 w^T s w) sin(w^T m + phi)``.
    """
    e = np.exp(-0.5 * np.einsum("...i,ij,...j->...", w, s, w))
    a = w @ m + phi
    return e * np.cos(a), e * np.sin(a)


def sinusoid_moments(
    Wf: np.ndarray,
    phi: np.ndarray,
    A: np.ndarray,
    m: np.ndarray,
    s: np.ndarray,
    *,
    grad: bool = False,
) -> Moments:
    """Exact moments of ``y = A g(x)``, ``g_r(x) = sin(Wf_r . x + phi_r)``, ``x ~ N(m, s)``.

    docs/maths.md §sine-squashing and §trig-augmentation; formulas in the module docstring.

    Parameters
    ----------
    Wf : ndarray of shape (R, D)
        Frequency vector of each feature.
    phi : ndarray of shape (R,)
        Phase of each feature (``pi/2`` turns ``sin`` into ``cos``).
    A : ndarray of shape (E, R)
        Output weights.
    m : ndarray of shape (D,)
        Input mean.
    s : ndarray of shape (D, D)
        Input covariance.
    grad : bool
        Also return the derivatives with respect to ``m`` and ``s``.

    Returns
    -------
    Moments
        ``M`` (E,), ``S`` (E, E), ``C = s^{-1} cov[x, y]`` (D, E); with ``grad`` the input
        derivatives (symmetric convention of :mod:`core.moments`), no parameter derivatives.

    Steps
    -----
    1) single features: ``mu_r = E[g_r]`` and ``c_r = E[g_r']`` (``= h(w_r, phi_r)``);
    2) feature pairs: ``Q_rq = E[g_r g_q]`` from ``w_r -+ w_q``; ``cov_g = Q - mu mu^T``;
    3) output moments ``M = A mu``, ``S = A cov_g A^T``, ``C = Wf^T diag(c) A^T``;
    4) (grad) derivatives of ``mu``, ``c``, ``Q`` through ``dh/dm``, ``dh/ds``, mapped by ``A``.
    """
    # 1) single features
    c, mu = _h(Wf, phi, m, s)
    # 2) feature pairs: difference and sum frequencies
    Wm = Wf[:, None, :] - Wf[None, :, :]
    Wp = Wf[:, None, :] + Wf[None, :, :]
    hm_c, hm_s = _h(Wm, phi[:, None] - phi[None, :], m, s)
    hp_c, hp_s = _h(Wp, phi[:, None] + phi[None, :], m, s)
    Q = 0.5 * (hm_c - hp_c)
    cov_g = Q - np.outer(mu, mu)
    # 3) output moments
    M = A @ mu
    S = symmetrize(A @ cov_g @ A.T)
    C = (Wf * c[:, None]).T @ A.T
    if not grad:
        return Moments(M, S, C)
    # 4) derivatives: dh/dm = h(w, phi + pi/2) w = -hs w,  dh/ds = -1/2 hc w w^T
    WW = Wf[:, :, None] * Wf[:, None, :]  # (R, D, D)
    dmu_dm = c[:, None] * Wf
    dmu_ds = -0.5 * mu[:, None, None] * WW
    dc_dm = -mu[:, None] * Wf
    dc_ds = -0.5 * c[:, None, None] * WW
    dQ_dm = 0.5 * (-hm_s[..., None] * Wm + hp_s[..., None] * Wp)
    dQ_ds = -0.25 * (
        hm_c[..., None, None] * Wm[..., :, None] * Wm[..., None, :]
        - hp_c[..., None, None] * Wp[..., :, None] * Wp[..., None, :]
    )
    dcov_dm = dQ_dm - dmu_dm[:, None, :] * mu[None, :, None] - mu[:, None, None] * dmu_dm[None]
    dcov_ds = (
        dQ_ds - dmu_ds[:, None] * mu[None, :, None, None] - mu[:, None, None, None] * dmu_ds[None]
    )
    dMdm = A @ dmu_dm
    dMds = np.einsum("er,rij->eij", A, dmu_ds)
    dSdm = np.einsum("er,rqk,fq->efk", A, dcov_dm, A)
    dSds = np.einsum("er,rqij,fq->efij", A, dcov_ds, A)
    dSdm = 0.5 * (dSdm + dSdm.transpose(1, 0, 2))
    dSds = 0.5 * (dSds + dSds.transpose(1, 0, 2, 3))
    dCdm = np.einsum("rd,er,rk->dek", Wf, A, dc_dm)
    dCds = np.einsum("rd,er,rij->deij", Wf, A, dc_ds)
    d = Derivatives(dMdm, dMds, dSdm, dSds, dCdm, dCds)
    return Moments(M, S, C, d)


@dataclass(frozen=True)
class TrigBlock:
    """Sin and cos of Gaussian angles, exactly (docs/maths.md §trig-augmentation, the MATLAB gTrig).

    Input: ``k`` angles ``theta ~ N(m, s)`` (D = k). Output (E = 2k):
    ``[sin theta_1, cos theta_1, sin theta_2, cos theta_2, ...]`` with the exact mean, the
    exact covariance (cross terms between different angles included) and
    ``C = s^{-1} cov[theta, out]``, from
    ``cov[theta_j, sin theta_i] = s_ji e^{-v_i/2} cos m_i`` and
    ``cov[theta_j, cos theta_i] = -s_ji e^{-v_i/2} sin m_i``. Covariances with other entries
    of a joint Gaussian follow from ``C`` (:func:`core.chain.append`).
    """

    n_params: ClassVar[int] = 0

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> Moments:
        """Moments of the sin/cos features of ``theta ~ N(m, s)``.

        Parameters
        ----------
        m : ndarray of shape (k,)
        s : ndarray of shape (k, k)
        grad : bool

        Returns
        -------
        Moments
            ``M`` (2k,), ``S`` (2k, 2k), ``C`` (k, 2k); derivatives as in
            :class:`core.moments.Derivatives` when ``grad``.

        Steps
        -----
        1) features ``sin(theta_i)`` (phase 0) and ``cos(theta_i)`` (phase pi/2), interleaved;
        2) their exact moments by :func:`sinusoid_moments` with identity output weights.
        """
        m = np.asarray(m, dtype=float)
        s = np.asarray(s, dtype=float)
        k = m.size
        # 1) interleaved sin / cos features
        Wf = np.repeat(np.eye(k), 2, axis=0)
        phi = np.tile([0.0, 0.5 * np.pi], k)
        # 2) exact moments
        return sinusoid_moments(Wf, phi, np.eye(2 * k), m, s, grad=grad)
