"""Squared-exponential kernel expectations under a Gaussian input.

See docs/maths.md §moment-matching, §rbf-policy, §separable-evaluation.

One implementation serves the GP dynamics model (full moment matching, with the model
variance term) and the RBF policy (the moments of the deterministic function
``f_a(x) = sum_i beta_ai k_a(x_i, x)``). For output ``a`` the kernel is

    k_a(x, x') = alpha_a^2 exp(-1/2 (x - x')^T Lambda_a^{-1} (x - x')),
    Lambda_a = diag(ell_a^2),

and the input is ``x ~ N(m, s)``. Every covariance derivative follows the symmetric convention
of :mod:`core.moments`.

Numerics
--------
* ``s`` is never inverted (it may be singular, e.g. ``s = 0``). The two small matrices that are
  inverted are written in a scaled symmetric form whose eigenvalues are all >= 1:
  ``B_a = ell_a^{-1} s ell_a^{-1} + I`` (so ``(s + Lambda_a)^{-1} = ell_a^{-1} B_a^{-1}
  ell_a^{-1}`` and ``|s Lambda_a^{-1} + I| = |B_a|``) and, per output pair with
  ``T = Lambda_a^{-1} + Lambda_b^{-1}`` and ``t = T^{1/2}``, ``B_ab = t s t + I`` (so
  ``R = s T + I = t^{-1} B_ab t``, ``R^{-T} = t B_ab^{-1} t^{-1}``, ``R^{-T} T = t B_ab^{-1} t``
  and ``G = R^{-1} s = t^{-1} B_ab^{-1} (t s t) t^{-1}``).
* ``Q^{ab}_ij = r_ai r_bj exp(Delta_ij)`` is evaluated centred (docs/maths.md
  §centred-evaluation): with ``a_i = Lambda_a^{-1} nu_i`` and ``b_j = Lambda_b^{-1} nu_j`` the
  separable form of docs/maths.md §separable-evaluation gives
  ``Delta_ij = kappa^a_i + kappa^b_j + a_i^T G b_j``, i.e. one matrix product of the augmented
  rows ``[G a_i, kappa^a_i, 1]`` and ``[b_j, 1, kappa^b_j]``, whose terms are all of the order
  of ``s``; ``expm1(Delta)`` then gives ``S_ab = w_a^T expm1(Delta) w_b (+ GP variance)``
  without the cancellation of ``beta_a^T Q beta_b - M_a M_b`` (which loses digits in
  proportion to the weights: an RBF policy's reach 1e3-1e4).

Cost per output pair: one n x n product and exponential (expm1) and one or two n x n x (D + 1)
products (the second only for off-diagonal pairs of the policy's parameter derivatives, and
for a diagonal pair of the GP: its variance term weights ``Q^{aa}`` by ``iK_a`` element-wise,
one more n x n pass, and takes the product of that). Nothing of size
n x n x D x D is formed. Everything of size n x D per pair is computed for all pairs at once,
before and after them: only the n x n work is one task per pair (for :mod:`core.parallel`).
"""

from __future__ import annotations

import numpy as np

from core.moments import Derivatives, Moments, symmetrize
from core.parallel import Workers, run_tasks_alongside

__all__ = ["se_kernel", "se_moments"]


def se_kernel(x: np.ndarray, X: np.ndarray, log_ell: np.ndarray, sf2: float = 1.0) -> np.ndarray:
    """Squared-exponential (ARD) kernel matrix ``k(x_r, X_i)`` (docs/maths.md §gp-model).

    Parameters
    ----------
    x : ndarray of shape (N, D)
    X : ndarray of shape (n, D)
    log_ell : ndarray of shape (D,)
        Log length scales.
    sf2 : float
        Signal variance ``alpha^2``.

    Returns
    -------
    ndarray of shape (N, n)
        ``alpha^2 exp(-1/2 (x_r - X_i)^T Lambda^{-1} (x_r - X_i))``.

    Steps
    -----
    1) scale both sets of points by ``1 / ell``;
    2) squared distances by the expansion ``|x|^2 + |X|^2 - 2 x X^T``, clipped at 0;
    3) exponentiate.
    """
    # 1) scaled points
    il = np.exp(-np.asarray(log_ell, dtype=float))
    xs = np.asarray(x, dtype=float) * il
    Xs = np.asarray(X, dtype=float) * il
    # 2) squared scaled distances
    d2 = (xs * xs).sum(1)[:, None] + (Xs * Xs).sum(1)[None, :] - 2.0 * (xs @ Xs.T)
    np.maximum(d2, 0.0, out=d2)
    # 3) kernel
    return sf2 * np.exp(-0.5 * d2)


def _sym_inv_logdet(B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and log-determinant of a stack of symmetric positive-definite matrices.

    Parameters
    ----------
    B : ndarray of shape (K, D, D)
        Symmetric, eigenvalues >= 1 (the scaled forms of the module docstring).

    Returns
    -------
    Binv : ndarray of shape (K, D, D)
    logdet : ndarray of shape (K,)
    """
    L = np.linalg.cholesky(B)
    logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(1)
    eye = np.broadcast_to(np.eye(B.shape[-1]), B.shape)
    Binv = symmetrize(np.linalg.solve(B, eye))
    return Binv, logdet


def se_moments(
    X: np.ndarray,
    beta: np.ndarray,
    log_ell: np.ndarray,
    sf2: np.ndarray,
    m: np.ndarray,
    s: np.ndarray,
    *,
    iK: np.ndarray | None = None,
    grad: bool = False,
    param_grad: bool = False,
    workers: Workers | None = None,
) -> Moments:
    """Moments of ``f_a(x) = sum_i beta_ai k_a(x_i, x)`` (+ GP variance) at ``x ~ N(m, s)``.

    docs/maths.md §moment-matching (mean, covariance, input-output covariance), §rbf-policy
    (no ``iK``) and §separable-evaluation (derivatives, without n x n x D arrays).

    * ``M_a = beta_a^T r_a``, ``r_ai = alpha_a^2 |s Lambda_a^{-1} + I|^{-1/2}
      exp(-1/2 nu_i^T (s + Lambda_a)^{-1} nu_i)``, ``nu_i = x_i - m``;
    * ``S_ab = beta_a^T Q^{ab} beta_b - M_a M_b``, plus, only when ``iK`` is given (GP moment
      matching), ``delta_ab (alpha_a^2 - tr(iK_a Q^{aa}))``;
    * ``C_a = s^{-1} cov[x, f_a] = P_a u_a`` with ``P_a = (s + Lambda_a)^{-1}`` and
      ``u_a = sum_i beta_ai r_ai nu_i``.

    Parameters
    ----------
    X : ndarray of shape (n, D)
        Training inputs (GP) or centres (RBF policy).
    beta : ndarray of shape (E, n)
        Weights per output.
    log_ell : ndarray of shape (E, D)
        Log length scales per output.
    sf2 : ndarray of shape (E,)
        Signal variances ``alpha_a^2``.
    m : ndarray of shape (D,)
        Input mean.
    s : ndarray of shape (D, D)
        Input covariance (symmetric positive semi-definite; may be singular).
    iK : ndarray of shape (E, n, n), optional
        Inverse noisy Gram matrices ``(K_a + sigma_a^2 I)^{-1}``. When given, the GP model
        variance term is included. It is an independent input: parameter derivatives hold it
        fixed.
    grad : bool
        Fill ``dMdm`` (E, D), ``dMds`` (E, D, D), ``dSdm`` (E, E, D), ``dSds`` (E, E, D, D),
        ``dCdm`` (D, E, D), ``dCds`` (D, E, D, D).
    param_grad : bool
        Also fill ``dMdp`` (E, P), ``dSdp`` (E, E, P), ``dCdp`` (D, E, P) for
        ``p = concat(X.ravel(), beta.ravel(), log_ell.ravel())``, ``P = nD + En + ED``.
        Implies ``grad`` (the parameter derivatives reuse the input derivatives).
    workers : core.parallel.Workers, optional
        Threads for the output pairs (one task per pair ``a <= b``); None computes them in
        order here. The result is the same either way (:mod:`core.parallel`).

    Returns
    -------
    Moments
        ``M`` (E,), ``S`` (E, E), ``C`` (D, E) and, when asked, the derivatives.

    Steps
    -----
    1) per output: ``P_a``, ``r_a``, ``w_a = beta_a * r_a``, ``M`` and ``C``; per output pair
       ``a <= b``: ``R = s T + I``, ``G`` and (grad) ``R^{-T}``, ``R^{-T} T`` (the inverses
       and log-determinants of the ``B_a`` and of every ``R`` in one batched call);
    2) for all pairs at once, the separable factors of ``Delta^{ab} = log Q^{ab} - log r_a
       - log r_b`` (the rows ``[G a_i, kappa^a_i, 1]`` and ``[b_j, 1, kappa^b_j]``,
       docs/maths.md §centred-evaluation) and the right-hand factors of the pairs' n x n
       products;
    3) per output pair ``a <= b``, one task each (on ``workers``): ``expm1(Delta^{ab})`` (one
       n x n product and exponential), ``S_ab`` centred and, for derivatives, the row/column sums
       ``W 1``, ``W^T 1`` and the products ``W B``, ``W^T A`` of the weight matrix
       ``W^{ab} = beta_a beta_b^T * Q^{ab} - delta_ab iK_a * Q^{aa}``; alongside them, in the
       calling thread, (grad) the input derivatives of M and C per output
       (docs/maths.md §moment-matching) and (param_grad) their parameter derivatives
       (``nu_i = x_i - m`` so ``d/dx_i`` is ``-d/dm`` restricted to term ``i``, and
       ``Lambda_a`` enters ``M_a``, ``C_a`` only through ``s + Lambda_a`` and ``|Lambda_a|``);
    4) assemble ``S`` and, for all pairs at once, its input derivatives from the sums of
       step 3; (param_grad) its parameter derivatives per pair.
    """
    X = np.asarray(X, dtype=float)
    beta = np.atleast_2d(np.asarray(beta, dtype=float))
    log_ell = np.atleast_2d(np.asarray(log_ell, dtype=float))
    sf2 = np.atleast_1d(np.asarray(sf2, dtype=float))
    m = np.asarray(m, dtype=float)
    s = np.asarray(s, dtype=float)
    n, D = X.shape
    E = beta.shape[0]
    if beta.shape != (E, n) or log_ell.shape != (E, D) or sf2.shape != (E,):
        raise ValueError(
            f"inconsistent shapes: X {X.shape}, beta {beta.shape}, log_ell {log_ell.shape}, "
            f"sf2 {sf2.shape}"
        )
    if m.shape != (D,) or s.shape != (D, D):
        raise ValueError(f"m {m.shape} / s {s.shape} do not match D = {D}")
    if iK is not None:
        iK = np.asarray(iK, dtype=float)
        if iK.shape != (E, n, n):
            raise ValueError(f"iK has shape {iK.shape}, expected {(E, n, n)}")
    grad = grad or param_grad
    eye = np.eye(D)
    log_sf2 = np.log(sf2)

    # 1) per output: P_a = (s + Lambda_a)^{-1}, r_a, w_a, M, C
    nu = X - m  # (n, D)
    il = np.exp(-log_ell)  # (E, D)  1 / ell
    lam = il * il  # (E, D)  diagonal of Lambda^{-1}
    Ba = s[None] * il[:, :, None] * il[:, None, :] + eye
    ia, ib = np.array([(a, b) for a in range(E) for b in range(a, E)]).T  # np.triu_indices(E)
    Np = ia.size
    # every output pair's R = s T + I (steps 2 and 4), factorised with the B_a in one call
    t_p = np.sqrt(lam[ia] + lam[ib])  # (Np, D), t = T^{1/2}, T = Lambda_a^{-1} + Lambda_b^{-1}
    tt_p = t_p[:, :, None] * t_p[:, None, :]
    tst_p = s[None] * tt_p  # (Np, D, D)
    inv_all, logdet_all = _sym_inv_logdet(np.concatenate([Ba, tst_p + eye]))
    Bainv, logdet_Ba = inv_all[:E], logdet_all[:E]  # |B_a| = |s Lambda_a^{-1} + I|
    Rinv_p, logdet_R_p = inv_all[E:], logdet_all[E:]  # R^{-1} (symmetric form), log |R|
    G_p = symmetrize((Rinv_p @ tst_p) / tt_p)  # G = R^{-1} s
    if grad:
        Rt_p = Rinv_p * t_p[:, :, None] / t_p[:, None, :]  # R^{-T}
        RtT_p = Rinv_p * tt_p  # R^{-T} T (symmetric)
    P = Bainv * il[:, :, None] * il[:, None, :]  # (E, D, D)
    nuP = nu[None] @ P  # (E, n, D), rows P_a nu_i
    log_r = (log_sf2 - 0.5 * logdet_Ba)[:, None] - 0.5 * np.einsum("eni,ni->en", nuP, nu)
    r = np.exp(log_r)  # (E, n)
    w = beta * r
    M = w.sum(1)
    wnuP = w[:, :, None] * nuP  # (E, n, D)
    C = wnuP.sum(1).T  # (D, E)  C_a = P_a u_a
    Lnu = nu[None] * lam[:, None, :]  # (E, n, D), rows a_i = Lambda_a^{-1} nu_i

    nD, En = n * D, E * n
    Ptot = nD + En + E * D
    oB, oL = nD, nD + En

    # 2) per output pair a <= b (docs/maths.md §moment-matching, §separable-evaluation and
    #    §centred-evaluation). The separable factors of Delta^{ab} = log Q^{ab} - log r_a
    #    - log r_b for all pairs at once (with R = s T + I and G = R^{-1} s from step 1): rows
    #    [G a_i, kappa^a_i, 1] and [b_j, 1, kappa^b_j], kappa^a_i = c + 1/2 a_i^T (G - G_a) a_i,
    #    kappa^b_j = 1/2 b_j^T (G - G_b) b_j, G_a = Lambda_a (s + Lambda_a)^{-1} s and
    #    c = 1/2 (log |B_a| + log |B_b| - log |R|): every term is of the order of s, so that
    #    Q^{ab} - r_a r_b^T = r_a r_b^T * expm1(Delta) keeps its digits where Q^{ab} and
    #    r_a r_b^T agree to many (a narrow input distribution)
    A_p, B_p = Lnu[ia], Lnu[ib]  # (Np, n, D), rows a_i and b_j
    AG = A_p @ G_p  # (Np, n, D), rows G a_i (G symmetric)
    BG = B_p @ G_p  # rows G b_j
    Gs = symmetrize((1.0 / lam)[:, :, None] * (P @ s))  # (E, D, D), G_a
    c_p = 0.5 * (logdet_Ba[ia] + logdet_Ba[ib] - logdet_R_p)
    kap_a = c_p[:, None] + 0.5 * np.einsum("pni,pni->pn", AG - A_p @ Gs[ia], A_p)
    kap_b = 0.5 * np.einsum("pni,pni->pn", BG - B_p @ Gs[ib], B_p)
    ones = np.ones((Np, n, 1))
    left = np.concatenate([AG, kap_a[:, :, None], ones], axis=2)
    right = np.concatenate([B_p, ones, kap_b[:, :, None]], axis=2)
    # an upper bound of each pair's Delta (Cauchy-Schwarz on a_i^T G b_j): the pairs whose
    # Delta may pass 700 are capped there before the exponential (see pair)
    Delta_max = (
        kap_a.max(1) + kap_b.max(1) + np.sqrt((AG * AG).sum(2).max(1) * (B_p * B_p).sum(2).max(1))
    )
    # the right-hand factors of the n x n products W [1, A] and Q diag(beta_b) [1, B], with
    # Q = r_a r_b^T * (1 + expm1(Delta)) as diag(r_a) (1 + expm1(Delta)) diag(r_b): scaled by
    # r_b here (and the product by r_a after), zero-padded to a multiple of 4 columns
    # (OpenBLAS is faster at such widths); J alone takes the same products as J with
    # derivatives, so that both give the same S bit for bit
    width = -(-(D + 1) // 4) * 4
    A1 = np.zeros((Np, n, width))
    A1[:, :, 0] = 1.0
    A1[:, :, 1 : D + 1] = A_p
    bB1 = np.zeros((Np, n, width))
    bB1[:, :, 0] = beta[ib]
    bB1[:, :, 1 : D + 1] = beta[ib][:, :, None] * B_p
    # diag(r_a) [1, A], for the GP variance term of the diagonal pairs only
    rA1 = r[ia][:, :, None] * A1 if iK is not None else None
    rbB1 = r[ib][:, :, None] * bB1  # diag(r_b) [beta_b, diag(beta_b) B]; column 0 is w_b
    rbB1_sum = rbB1.sum(1)  # (Np, width), r_b^T [beta_b, diag(beta_b) B]; [0] is M_b

    def pair(p: int) -> tuple:
        # one task: the n x n work of pair p, expm1(Delta^{ab}) (one product and
        # exponential), S_ab and the sums of W^{ab} = beta_a beta_b^T * Q^{ab}
        # - delta_ab iK_a * Q^{aa} that its derivatives need
        a, b = int(ia[p]), int(ib[p])
        ra = r[a]
        X = left[p] @ right[p].T  # Delta^{ab}, (n, n)
        if Delta_max[p] > 700.0:
            # Delta > 700 only where r_a,i r_b,j < alpha_a^2 alpha_b^2 e^-700 (Q_ij <= alpha_b^2
            # r_a,i and <= alpha_a^2 r_b,j): the cap changes nothing but keeps exp finite
            np.minimum(X, 700.0, out=X)
        np.expm1(X, out=X)
        Y0 = X @ rbB1[p]  # expm1(Delta) diag(r_b) [beta_b, diag(beta_b) B]
        S_ab = w[a] @ Y0[:, 0]  # beta_a^T Q beta_b - M_a M_b = w_a^T expm1(Delta) w_b
        qc = ra * Y0[:, 0]  # Q beta_b - M_b r_a
        Y = ra[:, None] * (Y0 + rbB1_sum[p])  # [Q beta_b, Q diag(beta_b) B]
        W1 = beta[a] * Y[:, 0]  # W 1 (without the variance term)
        var = a == b and iK is not None
        if var:
            # the GP variance: alpha^2 - tr(iK Q^{aa}) and (iK * Q^{aa}) [1, A], with
            # iK * Q^{aa} = diag(r) ((expm1(Delta) + 1) * iK) diag(r)
            X += 1.0
            X *= iK[a]
            H = X @ rA1[p]
            S_ab = S_ab + sf2[a] - ra @ H[:, 0]
            H *= ra[:, None]  # (iK * Q^{aa}) [1, A]
            W1 = W1 - H[:, 0]
        if not grad:
            return (S_ab, W1)
        WB = beta[a][:, None] * Y[:, 1 : D + 1]  # W B
        if var:
            WB = WB - H[:, 1 : D + 1]
        if a == b:
            return S_ab, W1, W1, WB, qc, qc  # Q^{aa} is symmetric
        rb = r[b]
        if param_grad:
            # [Q^T beta_a, Q^T diag(beta_a) A] = diag(r_b) (expm1(Delta)^T diag(r_a) + 1 r_a^T)
            # [beta_a, diag(beta_a) A]
            bA1 = beta[a][:, None] * A1[p]
            Yt0 = X.T @ (ra[:, None] * bA1)
            Yt = rb[:, None] * (Yt0 + ra @ bA1)
            qt = Yt[:, 0]
            qtc = rb * Yt0[:, 0]  # Q^T beta_a - M_a r_b
            return S_ab, W1, beta[b] * qt, WB, qc, qtc, beta[b][:, None] * Yt[:, 1 : D + 1]
        qt = rb * (X.T @ w[a] + M[a])  # Q^T beta_a
        return S_ab, W1, beta[b] * qt, WB

    def mc_derivatives() -> tuple:
        # input (and parameter) derivatives of M and C, docs/maths.md §moment-matching; run
        # by the caller's thread while the pairs are computed
        if not grad:
            return ()
        # mean: dM/dm = C^T, dM/ds = 1/2 (sum_i w_i (P nu_i)(P nu_i)^T - M P)
        Vw = np.swapaxes(wnuP, 1, 2) @ nuP  # (E, D, D)
        dCdm_e = symmetrize(Vw) - M[:, None, None] * P  # (E, D, D), also 2 dM/ds
        dMdm = C.T.copy()
        dMds = 0.5 * dCdm_e
        dCdm = np.transpose(dCdm_e, (1, 0, 2))
        # input-output covariance: d(C_a)_k/ds_pq
        outer = nuP[:, :, :, None] * nuP[:, :, None, :]  # (E, n, D, D)
        trip = (np.swapaxes(wnuP, 1, 2) @ outer.reshape(E, n, D * D)).reshape(E, D, D, D)
        PC = P[:, :, :, None] * C.T[:, None, None, :]  # P_kp C_q, (E, k, p, q)
        dCds_e = (
            -0.5 * (PC + np.swapaxes(PC, 2, 3))
            + 0.5 * trip
            - 0.5 * C.T[:, :, None, None] * P[:, None, :, :]
        )
        dCds = np.transpose(dCds_e, (1, 0, 2, 3))
        if not param_grad:
            return dMdm, dMds, dCdm, dCds, None
        # (param_grad) parameter derivatives of M and C, p = [X (n D), beta (E n),
        # log_ell (E D)]; nu_i = x_i - m, and Lambda_a enters M_a, C_a only through
        # s + Lambda_a and |Lambda_a|
        ell2 = np.exp(2.0 * log_ell)  # (E, D) diagonal of Lambda
        diag_dMds = np.diagonal(dMds, axis1=1, axis2=2)  # (E, D)
        # mean: dM_a/dx_i = -w_ai P_a nu_i, dM_a/dbeta_ai = r_ai,
        #       dM_a/dlog ell_ad = 2 Lambda_ad (dM_a/ds)_dd + M_a
        dMdX = -wnuP  # (E, n, D)
        dMdl = 2.0 * ell2 * diag_dMds + M[:, None]  # (E, D)
        dMdp = np.zeros((E, Ptot))
        dMdp[:, :nD] = dMdX.reshape(E, nD)
        for a in range(E):
            dMdp[a, oB + a * n : oB + (a + 1) * n] = r[a]
            dMdp[a, oL + a * D : oL + (a + 1) * D] = dMdl[a]
        # input-output covariance: d(C_a)_k/dx_il = w_ai (P_kl - (P nu_i)_k (P nu_i)_l),
        #       d(C_a)_k/dbeta_ai = r_ai (P nu_i)_k,
        #       d(C_a)/dlog ell_ad = 2 Lambda_ad dC_a/ds_dd + C_a
        dCdX = w[:, :, None, None] * P[:, None] - wnuP[:, :, :, None] * nuP[:, :, None, :]
        diag_dCds = np.diagonal(dCds_e, axis1=2, axis2=3)  # (E, k, d)
        dCdl = 2.0 * ell2[:, None, :] * diag_dCds + C.T[:, :, None]  # (E, k, d)
        dCdp = np.zeros((D, E, Ptot))
        dCdp[:, :, :nD] = np.transpose(dCdX, (2, 0, 1, 3)).reshape(D, E, nD)
        for a in range(E):
            dCdp[:, a, oB + a * n : oB + (a + 1) * n] = (r[a][:, None] * nuP[a]).T
            dCdp[:, a, oL + a * D : oL + (a + 1) * D] = dCdl[a]
        return dMdm, dMds, dCdm, dCds, (dMdX, dMdl, dMdp, dCdp)

    # 3) the pairs on the workers; alongside them, in this thread, the derivatives of M and C
    res, dmc = run_tasks_alongside(workers, pair, range(Np), mc_derivatives)
    if grad:
        dMdm, dMds, dCdm, dCds, dp = dmc
        if param_grad:
            dMdX, dMdl, dMdp, dCdp = dp

    # 4) assemble S (and its derivatives) from the pairs
    S_p = np.array([rp[0] for rp in res])  # (Np,), S_ab (docs/maths.md §centred-evaluation)
    S = np.empty((E, E))
    S[ia, ib] = S_p
    S[ib, ia] = S_p
    if not grad:
        return Moments(M=M, S=S, C=C)
    W1 = np.stack([rp[1] for rp in res])  # (Np, n), W 1
    sumW = W1.sum(1)
    Wt1 = np.stack([rp[2] for rp in res])  # W^T 1
    WB = np.stack([rp[3] for rp in res])  # (Np, n, D), W B
    # input derivatives of S_ab, all pairs at once: sum_ij W_ij z_ij and
    # Z = sum_ij W_ij z_ij z_ij^T with z_ij = a_i + b_j
    zsum = np.einsum("pn,pni->pi", W1, A_p) + np.einsum("pn,pni->pi", Wt1, B_p)
    AWB = np.swapaxes(A_p, 1, 2) @ WB
    Z = (
        np.swapaxes(A_p * W1[:, :, None], 1, 2) @ A_p
        + np.swapaxes(B_p * Wt1[:, :, None], 1, 2) @ B_p
        + AWB
        + np.swapaxes(AWB, 1, 2)
    )
    Mb, Ma = M[ib][:, None], M[ia][:, None]
    dSdm_p = np.einsum("pij,pj->pi", Rt_p, zsum) - Mb * dMdm[ia] - Ma * dMdm[ib]  # (Np, D)
    dSds_p = symmetrize(
        0.5 * (Rt_p @ Z @ np.swapaxes(Rt_p, 1, 2))
        - 0.5 * sumW[:, None, None] * RtT_p
        - Mb[:, :, None] * dMds[ia]
        - Ma[:, :, None] * dMds[ib]
    )  # (Np, D, D)
    dSdm = np.empty((E, E, D))
    dSds = np.empty((E, E, D, D))
    dSdm[ia, ib], dSdm[ib, ia] = dSdm_p, dSdm_p
    dSds[ia, ib], dSds[ib, ia] = dSds_p, dSds_p
    if not param_grad:
        return Moments(
            M=M,
            S=S,
            C=C,
            d=Derivatives(dMdm=dMdm, dMds=dMds, dSdm=dSdm, dSds=dSds, dCdm=dCdm, dCds=dCds),
        )
    # parameter derivatives of S_ab, per pair:
    #   d log Q_ij / d nu_i = -lam_a (ea_i - G b_j),  ea_i = nu_i - G a_i,
    #   d log Q_ij / d nu_j = -lam_b (eb_j - G a_i),  eb_j = nu_j - G b_j,
    #   d log Q_ij / d log ell_ad = lam_ad ((ea_i - G b_j)_d^2 + G_dd), same for b
    dSdp = np.empty((E, E, Ptot))
    for p, rp in enumerate(res):
        a, b = int(ia[p]), int(ib[p])
        qc, qtc = rp[4], rp[5]  # Q beta_b - M_b r_a and Q^T beta_a - M_a r_b
        WtA = WB[p] if a == b else rp[6]  # W^T A (W^{aa} symmetric)
        G = G_p[p]
        AGp, BGp = AG[p], BG[p]
        ea = nu - AGp
        eb = nu - BGp
        WBG = WB[p] @ G  # rows (W G B)_i = sum_j W_ij G b_j
        WtAG = WtA @ G  # rows sum_i W_ij G a_i
        dSX = -lam[a] * (W1[p][:, None] * ea - WBG) - lam[b] * (Wt1[p][:, None] * eb - WtAG)
        diagG = np.diagonal(G)
        dSla = lam[a] * (
            W1[p] @ (ea * ea) + Wt1[p] @ (BGp * BGp) - 2.0 * (ea * WBG).sum(0) + sumW[p] * diagG
        )
        dSlb = lam[b] * (
            Wt1[p] @ (eb * eb) + W1[p] @ (AGp * AGp) - 2.0 * (eb * WtAG).sum(0) + sumW[p] * diagG
        )
        g = np.zeros(Ptot)
        g[:nD] = (dSX - M[b] * dMdX[a] - M[a] * dMdX[b]).ravel()
        g[oB + a * n : oB + (a + 1) * n] += qc
        g[oB + b * n : oB + (b + 1) * n] += qtc
        g[oL + a * D : oL + (a + 1) * D] += dSla - M[b] * dMdl[a]
        g[oL + b * D : oL + (b + 1) * D] += dSlb - M[a] * dMdl[b]
        dSdp[a, b] = g
        dSdp[b, a] = g
    return Moments(
        M=M,
        S=S,
        C=C,
        d=Derivatives(
            dMdm=dMdm,
            dMds=dMds,
            dSdm=dSdm,
            dSds=dSds,
            dCdm=dCdm,
            dCds=dCds,
            dMdp=dMdp,
            dSdp=dSdp,
            dCdp=dCdp,
        ),
    )
