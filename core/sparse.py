"""Sparse GP dynamics model: FITC pseudo-inputs (Snelson & Ghahramani 2006).

Equations: docs/maths.md §sparse-gp.

The same SE-ARD GPs per output as :mod:`core.gp` (same hyperparameters, same training inputs
and targets from :func:`core.dataset.training_data`), with the FITC approximation built on M
pseudo-inputs ``U`` (M, D) *shared by all outputs*. Per output a (the index a dropped):

    Kmm = k(U, U) + ρ α² I,   Kmn = k(U, X),   Q = Knm Kmm⁻¹ Kmn,
    Λ = diag(Knn - Q) + σ_ε² I   (diagonal, n),   B = Kmm + Kmn Λ⁻¹ Knm,
    y ~ N(0, Q + Λ)   (the FITC marginal likelihood).

ρ = :data:`RIDGE` is a fixed *relative* jitter (the reference adds an absolute 1e-6): part of
the model's definition, so that the likelihood and its gradient are smooth in ``U`` even where
two pseudo-inputs meet. It is the one difference between the sparse model with ``U = X`` and
the full GP: with ρ → 0 and ``M = n``, ``U = X`` the FITC model is the full GP exactly
(Q = K, Λ = σ_ε² I).

The FITC predictive at a deterministic input x has the full GP's form with the pseudo-inputs
in place of the training inputs (docs/maths.md §sparse-gp):

    mean(x) = k(x, U)ᵀ β,                 β = B⁻¹ Kmn Λ⁻¹ y,
    var(x)  = α² - k(x, U)ᵀ iK k(x, U),   iK = Kmm⁻¹ - B⁻¹,

so :class:`SparseGP` exposes ``support = U``, ``beta`` and ``iK`` and everything downstream --
:func:`core.gp.predict`, :class:`core.gp.GPBlock` in all three propagation modes and so
:func:`core.kernels.se_moments`, the one implementation of the kernel expectations -- works on
it unchanged. Moment matching then costs O(E² M² D) whatever n is.

Numerics: with ``Kmm = Lm Lmᵀ``, ``V = Lm⁻¹ Kmn`` and ``A = I + V Λ⁻¹ Vᵀ`` (eigenvalues ≥ 1),
``B = Lm A Lmᵀ``, ``β = Lm⁻ᵀ A⁻¹ V Λ⁻¹ y``, ``iK = Lm⁻ᵀ (I - A⁻¹) Lm⁻¹`` and
``(Q + Λ)⁻¹ = Λ⁻¹ - Λ⁻¹ Vᵀ A⁻¹ V Λ⁻¹``, ``log|Q + Λ| = log|Λ| + log|A|``; nothing n × n is formed
and one likelihood evaluation costs O(n M²).

Contents
--------
* :class:`SparseGP` -- the trained sparse model (frozen).
* :func:`fitc_nll` -- FITC negative log marginal likelihood of one output, with its gradient
  with respect to the pseudo-inputs and the hyperparameters.
* :func:`fit_sparse` -- training of the pseudo-inputs (hyperparameters held, as the
  reference), of the hyperparameters (pseudo-inputs held) or of both jointly, by L-BFGS-B.
* :func:`initial_inducing` -- the first pseudo-inputs: a seeded random subset of the training
  inputs, a farthest-point selection among them, or a greedy selection by the residual of a
  posterior mean (:func:`residual_inducing`), or a warm start completed by one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack, solve_triangular
from scipy.optimize import minimize

from core.gp import (
    _LOG_2PI,
    FAIL_VALUE,
    GPError,
    SEModel,
    _chol,
    _chol_inverse,
    _chol_solve,
    _readonly,
    _split,
    _validate_se,
    cholesky_jitter,
    noisy_gram_factor,
    penalty,
)
from core.kernels import se_kernel
from core.moments import symmetrize

__all__ = [
    "RIDGE",
    "SparseFitInfo",
    "SparseGP",
    "fit_sparse",
    "fitc_nll",
    "initial_inducing",
    "posterior_mean",
    "residual_inducing",
]

#: Relative jitter ρ of Kmm (times α²), part of the sparse model's definition.
RIDGE = 1e-6


def _fitc_factors(
    Uc: np.ndarray, Xc: np.ndarray, hyp_a: np.ndarray, ridge: float, extra: float = 0.0
) -> dict:
    """The factors of one output's FITC model on centred U and X.

    Returns a dict with ``Kmm0`` (k(U, U), no ridge), ``Kmm``, ``Kmn``, ``Lm``, ``iLm`` (Lm⁻¹),
    ``V``, ``lam``
    (diagonal of Λ), ``La`` (Cholesky factor of A) and the hyperparameters; raises
    numpy.linalg.LinAlgError where Kmm or A cannot be factorised or Λ is not positive.
    ``extra`` is an absolute jitter added to Kmm on top of the ridge (model construction).
    """
    D = Xc.shape[1]
    log_ell, log_sf, log_sn = _split(hyp_a, D)
    sf2, sn2 = np.exp(2.0 * log_sf), np.exp(2.0 * log_sn)
    M = Uc.shape[0]
    Kmm0 = se_kernel(Uc, Uc, log_ell, sf2)
    Kmm = Kmm0 + (ridge * sf2 + extra) * np.eye(M)
    Kmn = se_kernel(Uc, Xc, log_ell, sf2)
    Lm = _chol(Kmm)
    if Lm is None:
        raise np.linalg.LinAlgError("Kmm is not positive definite")
    # Lm⁻¹ explicitly (O(M³)): a product by it is ~3x faster than a triangular solve with n
    # right-hand sides, and Lm is well conditioned (Kmm carries the ridge)
    iLm, info = lapack.dtrtri(Lm, lower=1)
    if info != 0:  # pragma: no cover - Lm comes from a successful potrf
        raise np.linalg.LinAlgError("Kmm's Cholesky factor cannot be inverted")
    V = iLm @ Kmn
    lam = sf2 - np.einsum("mn,mn->n", V, V) + sn2
    if not np.all(lam > 0.0):
        raise np.linalg.LinAlgError("the FITC diagonal Λ is not positive")
    Vs = V / np.sqrt(lam)
    A = Vs @ Vs.T
    A[np.diag_indices(M)] += 1.0
    La = _chol(A)
    if La is None:
        raise np.linalg.LinAlgError("A = I + V Λ⁻¹ Vᵀ is not positive definite")
    return {
        "log_ell": log_ell,
        "sf2": sf2,
        "sn2": sn2,
        "Kmm0": Kmm0,
        "Kmm": Kmm,
        "Kmn": Kmn,
        "Lm": Lm,
        "iLm": iLm,
        "V": V,
        "Vs": Vs,
        "lam": lam,
        "La": La,
    }


def fitc_nll(
    U: np.ndarray,
    hyp_a: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    *,
    ridge: float = RIDGE,
    jitter: float = 0.0,
    grad: bool = True,
) -> tuple[float, np.ndarray | None, np.ndarray | None]:
    """FITC negative log marginal likelihood of one output and its gradient.

    ``nll = ½ yᵀ (Q + Λ)⁻¹ y + ½ log|Q + Λ| + n/2 log 2π`` (module docstring), evaluated in
    O(n M²) without n × n arrays.

    Parameters
    ----------
    U : ndarray of shape (M, D)
        Pseudo-inputs.
    hyp_a : ndarray of shape (D + 2,)
        ``[log ℓ (D), log α, log σ_ε]``.
    X : ndarray of shape (n, D)
    y : ndarray of shape (n,)
    ridge : float
        Relative jitter ρ of Kmm (:data:`RIDGE`); the gradient includes its α² factor.
    jitter : float
        Absolute jitter added to Kmm beyond the ridge (a model built with it,
        :attr:`SparseGP.jitter`); the gradient treats it as a constant.
    grad : bool
        Also return the gradients.

    Returns
    -------
    nll : float
    dU : ndarray of shape (M, D) or None
        ∂nll/∂U.
    dhyp : ndarray of shape (D + 2,) or None
        ∂nll/∂hyp_a.

    Raises
    ------
    numpy.linalg.LinAlgError
        Where Kmm or A cannot be factorised (no growing jitter here; the training objective
        turns this into :data:`core.gp.FAIL_VALUE`).

    Steps
    -----
    1) centre X and U by the mean of X; the factors Lm, V, Λ, A (:func:`_fitc_factors`);
    2) nll from ``ỹ = Λ^{-½} y`` and ``c = La⁻¹ V Λ^{-½} ỹ``: ½ (ỹᵀỹ - cᵀc) + Σ log diag La
       + ½ Σ log Λ + n/2 log 2π;
    3) (grad) with Σ = Q + Λ, α = Σ⁻¹ y, W = Σ⁻¹ - ααᵀ, w = diag W, W̃ = W - diag w and
       R = Kmm⁻¹ Kmn, ``dnll = tr(P1 dKnm) - ½ tr(P2 dKmm) + ½ wᵀ diag dKnn + ½ Σw dσ_ε²``
       with ``P1 = R W̃`` (M × n) and ``P2 = R W̃ Rᵀ`` (M × M), computed from
       ``R = Lm⁻ᵀ V``, ``R Σ⁻¹ = Lm⁻ᵀ A⁻¹ V Λ⁻¹`` and ``R Σ⁻¹ Rᵀ = iK`` (five M × M by M × n
       products in all); then the kernels' derivatives in U, log ℓ, log α through
       F = P1 ∘ Kmn and G = P2 ∘ k(U, U).
    """
    U = np.asarray(U, dtype=float)
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    n, D = X.shape
    M = U.shape[0]
    # 1) factors
    centre = X.mean(axis=0)
    Xc, Uc = X - centre, U - centre
    f = _fitc_factors(Uc, Xc, hyp_a, ridge, extra=jitter)
    V, lam, La, iLm = f["V"], f["lam"], f["La"], f["iLm"]
    # 2) nll
    ys = y / np.sqrt(lam)
    c = solve_triangular(La, f["Vs"] @ ys, lower=True, check_finite=False)
    nll = (
        0.5 * float(ys @ ys - c @ c)
        + float(np.sum(np.log(np.diagonal(La))))
        + 0.5 * float(np.sum(np.log(lam)))
        + 0.5 * n * _LOG_2PI
    )
    if not grad:
        return nll, None, None
    # 3) gradient
    sf2, sn2 = f["sf2"], f["sn2"]
    iA = _chol_inverse(La)
    Z = iA @ V  # A⁻¹ V
    alpha = (y - Z.T @ (V @ (y / lam))) / lam  # Σ⁻¹ y
    w = 1.0 / lam - np.einsum("mn,mn->n", Z, V) / lam**2 - alpha**2
    Va = V @ alpha  # Lm Kmm⁻¹ Kmn α
    # P1 = R W̃ = Lm⁻ᵀ (A⁻¹ V Λ⁻¹ - (V α) αᵀ - V diag w), one M × M by M × n product
    T = Z / lam
    T -= np.outer(Va, alpha)
    T -= V * w
    P1 = iLm.T @ T
    # P2 = R W̃ Rᵀ = iK - (R α)(R α)ᵀ - R diag(w) Rᵀ = Lm⁻ᵀ (I - A⁻¹ - Va Vaᵀ - V diag(w) Vᵀ) Lm⁻¹
    core = -iA - np.outer(Va, Va) - (V * w) @ V.T
    core[np.diag_indices(M)] += 1.0
    P2 = symmetrize(iLm.T @ core @ iLm)
    F = P1 * f["Kmn"]
    G = P2 * f["Kmm0"]
    il2 = np.exp(-2.0 * f["log_ell"])
    F1, Ft1, G1 = F.sum(1), F.sum(0), G.sum(1)
    dU = (-(Uc * F1[:, None] - F @ Xc) + (Uc * G1[:, None] - G @ Uc)) * il2
    dh = np.empty(D + 2)
    dh[:D] = (
        F1 @ Uc**2
        - 2.0 * np.einsum("md,md->d", Uc, F @ Xc)
        + Ft1 @ Xc**2
        - (G1 @ Uc**2 - np.einsum("md,md->d", Uc, G @ Uc))
    ) * il2
    dh[D] = 2.0 * F.sum() - float(np.sum(P2 * f["Kmm"])) + sf2 * w.sum()
    dh[D + 1] = sn2 * w.sum()
    return nll, dU, dh


@dataclass(frozen=True, eq=False)
class SparseGP(SEModel):
    """One FITC sparse GP per output on shared pseudo-inputs U (module docstring).

    Parameters
    ----------
    X : ndarray of shape (n, D)
        Training inputs (the same as the full GP's).
    Y : ndarray of shape (n, E)
        Training targets.
    U : ndarray of shape (M, D)
        Pseudo-inputs, shared by the outputs.
    log_ell : ndarray of shape (E, D)
    log_sf : ndarray of shape (E,)
    log_sn : ndarray of shape (E,)
    ridge : float
        Relative jitter ρ of Kmm (:data:`RIDGE`).

    Attributes
    ----------
    beta : ndarray of shape (E, M)
        β_a = B_a⁻¹ Kmn Λ_a⁻¹ y_a.
    iK : ndarray of shape (E, M, M)
        Kmm_a⁻¹ - B_a⁻¹, in place of the full GP's K̃⁻¹.
    jitter : ndarray of shape (E,)
        Absolute jitter added to Kmm_a beyond the ridge (0 unless Kmm_a needed more).

    Raises
    ------
    ValueError
        Inconsistent shapes, non-finite values or a negative ridge.
    GPError
        Kmm_a not positive definite even with jitter.

    Steps (construction)
    --------------------
    1) validate (as :class:`core.gp.GP`) plus U (M, D) and ρ >= 0, store read-only copies;
    2) per output: the FITC factors on U and X centred by the mean of X, with growing jitter
       on Kmm if needed (:func:`core.gp.cholesky_jitter`); β and iK from them.
    """

    X: np.ndarray
    Y: np.ndarray
    U: np.ndarray
    log_ell: np.ndarray
    log_sf: np.ndarray
    log_sn: np.ndarray
    ridge: float = RIDGE
    iK: np.ndarray = field(init=False, repr=False)
    beta: np.ndarray = field(init=False, repr=False)
    jitter: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # 1) validate and freeze
        X, Y, log_ell, log_sf, log_sn = _validate_se(self, "SparseGP")
        U = _readonly(self.U)
        D, E = X.shape[1], Y.shape[1]
        if U.ndim != 2 or U.shape[1] != D or U.shape[0] == 0:
            raise ValueError(f"SparseGP needs pseudo-inputs U (M, {D}), got {U.shape}")
        if not np.all(np.isfinite(U)):
            raise ValueError("SparseGP: U contains non-finite values")
        if not (np.isfinite(self.ridge) and self.ridge >= 0.0):
            raise ValueError(f"SparseGP: ridge must be >= 0, got {self.ridge}")
        object.__setattr__(self, "U", U)
        object.__setattr__(self, "ridge", float(self.ridge))
        # 2) per output: factors, β, iK
        M = U.shape[0]
        centre = X.mean(axis=0)
        Xc, Uc = X - centre, U - centre
        H = self.hyp_matrix()
        beta, iK, jitter = np.empty((E, M)), np.empty((E, M, M)), np.zeros(E)
        for a in range(E):
            with np.errstate(over="ignore", invalid="ignore"):
                try:
                    f = _fitc_factors(Uc, Xc, H[a], self.ridge)
                except np.linalg.LinAlgError:
                    Kmm = se_kernel(Uc, Uc, log_ell[a], self.sf2[a])
                    Kmm[np.diag_indices(M)] += self.ridge * self.sf2[a]
                    _, jitter[a] = cholesky_jitter(
                        Kmm, what=f"sparse GP output {a}: the pseudo-inputs' Gram matrix Kmm"
                    )
                    try:
                        f = _fitc_factors(Uc, Xc, H[a], self.ridge, extra=jitter[a])
                    except np.linalg.LinAlgError as e:
                        raise GPError(f"sparse GP output {a}: {e}") from None
            La, iLm = f["La"], f["iLm"]
            iA = _chol_inverse(La)
            beta[a] = iLm.T @ (iA @ (f["V"] @ (Y[:, a] / f["lam"])))
            iK[a] = symmetrize(iLm.T @ (np.eye(M) - iA) @ iLm)
        object.__setattr__(self, "iK", _readonly(iK))
        object.__setattr__(self, "beta", _readonly(beta))
        object.__setattr__(self, "jitter", _readonly(jitter))

    @property
    def support(self) -> np.ndarray:
        """The inputs of the predictive's kernel expansion: the pseudo-inputs U, (M, D)."""
        return self.U

    @property
    def M(self) -> int:
        """Number of pseudo-inputs."""
        return self.U.shape[0]

    def _title(self) -> str:
        return (
            f"sparse GP (FITC) with n = {self.n} training points, M = {self.M} pseudo-inputs, "
            f"D = {self.D} inputs, E = {self.E}"
        )

    def neg_log_likelihoods(self) -> np.ndarray:
        """FITC negative log marginal likelihood per output (:func:`fitc_nll`), shape (E,)."""
        H = self.hyp_matrix()
        return np.array(
            [
                fitc_nll(
                    self.U,
                    H[a],
                    self.X,
                    self.Y[:, a],
                    ridge=self.ridge,
                    jitter=self.jitter[a],
                    grad=False,
                )[0]
                for a in range(self.E)
            ]
        )


def initial_inducing(
    X: np.ndarray,
    M: int,
    rng: np.random.Generator,
    warm: np.ndarray | None = None,
    *,
    method: str = "random",
    scale: np.ndarray | None = None,
    hyp: np.ndarray | None = None,
    values: np.ndarray | None = None,
    warm_values: np.ndarray | None = None,
) -> np.ndarray:
    """The first pseudo-inputs of a training, of shape (min(M, n), D).

    Parameters
    ----------
    X : ndarray of shape (n, D)
        Training inputs.
    M : int
        Number of pseudo-inputs wanted (>= 1); at most n are used.
    rng : numpy.random.Generator
        Draws the random subset, or the first point of the farthest-point selection (the
        stage's seeded generator).
    warm : ndarray of shape (M', D), optional
        The previous model's pseudo-inputs: its first min(M', M) rows are kept and the rest
        are chosen from X.
    method : {"random", "farthest", "residual"}
        ``random``: a random subset of the training inputs (the reference's start).
        ``farthest``: greedy farthest-point selection in the distance
        ``‖(x - x') / scale‖``: each new pseudo-input is the training input farthest from
        those chosen so far (from the warm rows, if any, else from one input drawn by
        ``rng``), which spreads them over the region the data cover instead of
        concentrating them where the data are dense.
        ``residual``: :func:`residual_inducing` on ``values`` (deterministic; ``rng`` unused):
        each new pseudo-input is the training input where the kernel interpolant of the
        mean on those chosen so far is furthest from it, which puts them where the
        function the model has learned changes, not only where the data are.
    scale : ndarray of shape (D,), optional
        Length scales of the distance for ``farthest`` (e.g. the smallest length scale of
        each input over the outputs); default: ones.
    hyp : ndarray of shape (E, D + 2), optional
        ``residual`` only (required where rows remain to be chosen): the hyperparameters of
        each output's kernel.
    values : ndarray of shape (n, E), optional
        ``residual`` only (required as ``hyp``): the function whose residual drives the
        selection, at X (the posterior mean of a GP, :func:`posterior_mean`).
    warm_values : ndarray of shape (M', E), optional
        ``residual`` with ``warm`` only (required as ``hyp``): the function at the warm rows.

    Returns
    -------
    ndarray of shape (min(M, n), D)

    Steps
    -----
    1) the rows kept from ``warm``;
    2) the remaining rows: a random subset of the training inputs, without replacement, or
       the farthest-point selection.
    """
    X = np.asarray(X, dtype=float)
    n, D = X.shape
    if M < 1:
        raise ValueError(f"need at least one pseudo-input, got M = {M}")
    if method not in ("random", "farthest", "residual"):
        raise ValueError(f"method must be 'random', 'farthest' or 'residual', got {method!r}")
    M = min(M, n)
    # 1) warm rows
    keep = np.zeros((0, D)) if warm is None else np.asarray(warm, dtype=float)[:M]
    if keep.ndim != 2 or keep.shape[1] != D:
        raise ValueError(f"warm pseudo-inputs of shape {keep.shape}, expected (M', {D})")
    rest = M - keep.shape[0]
    if rest == 0:
        return keep.copy()
    # 2) the rest
    if method == "residual":
        if hyp is None or values is None or (keep.shape[0] and warm_values is None):
            raise ValueError("method 'residual' needs hyp, values and (with warm rows) warm_values")
        F_keep = None if keep.shape[0] == 0 else np.asarray(warm_values, dtype=float)[:M]
        return residual_inducing(X, values, hyp, M, keep, F_keep)
    if method == "random":
        idx = np.sort(rng.choice(n, size=rest, replace=False))
        return np.vstack([keep, X[idx]])
    scale = np.ones(D) if scale is None else np.asarray(scale, dtype=float)
    if scale.shape != (D,) or not np.all(scale > 0):
        raise ValueError(f"scale must be {D} positive length scales, got {scale}")
    Z = X / scale
    chosen: list[int] = []
    if keep.shape[0]:
        Zk = keep / scale
        d2 = np.min(((Z[:, None, :] - Zk[None, :, :]) ** 2).sum(-1), axis=1)
    else:
        first = int(rng.integers(n))
        chosen.append(first)
        d2 = ((Z - Z[first]) ** 2).sum(-1)
    while len(chosen) < rest:
        i = int(np.argmax(d2))
        chosen.append(i)
        d2 = np.minimum(d2, ((Z - Z[i]) ** 2).sum(-1))
    return np.vstack([keep, X[np.sort(chosen)]])


def posterior_mean(
    X: np.ndarray, Y: np.ndarray, hyp: np.ndarray, *Z: np.ndarray
) -> list[np.ndarray]:
    """The full GP's posterior mean ``k(z, X) K̃⁻¹ y`` per output at each array of inputs.

    The mean of :class:`core.gp.GP` (docs/maths.md §gp-model) without its E n × n inverses:
    one Cholesky factorisation of K̃_a at a time (with the same growing jitter), so the
    memory is two n × n arrays whatever E is.

    Parameters
    ----------
    X : ndarray of shape (n, D)
    Y : ndarray of shape (n, E)
    hyp : ndarray of shape (E, D + 2)
    *Z : ndarray of shape (k_i, D)
        The inputs to predict at.

    Returns
    -------
    list of ndarray of shape (k_i, E)

    Raises
    ------
    core.gp.GPError
        Where K̃_a cannot be factorised even with jitter.
    """
    X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    H = np.asarray(hyp, dtype=float)
    D = X.shape[1]
    centre = X.mean(axis=0)
    Xc = X - centre
    out = [np.empty((np.shape(z)[0], Y.shape[1])) for z in Z]
    for a in range(Y.shape[1]):
        log_ell, log_sf, log_sn = _split(H[a], D)
        L, _ = noisy_gram_factor(Xc, log_ell, log_sf, log_sn, a)
        beta = _chol_solve(L, Y[:, a])
        del L
        sf2 = np.exp(2.0 * log_sf)
        for z, o in zip(Z, out, strict=True):
            o[:, a] = se_kernel(np.asarray(z, dtype=float) - centre, Xc, log_ell, sf2) @ beta
    return out


#: Conditional variances below this fraction of α² mark a point as already represented by
#: an output's kernel: a pivot there updates nothing for that output, and a candidate so
#: represented for every output (a duplicate of a chosen one) is not chosen.
_PIVOT_TOL = 1e-8


def residual_inducing(
    X: np.ndarray,
    F: np.ndarray,
    hyp: np.ndarray,
    M: int,
    warm: np.ndarray | None = None,
    F_warm: np.ndarray | None = None,
) -> np.ndarray:
    """Pseudo-inputs chosen greedily where the kernel interpolant of F is worst.

    The f-greedy selection of kernel interpolation, summed over the outputs: with S the
    points chosen so far and, per output a, its kernel k_a (hyperparameters ``hyp[a]``), the
    interpolant of F on S is ``k_a(x, S) k_a(S, S)⁻¹ F_a(S)`` and its residual at the
    training inputs

        r_a = F_a(X) - k_a(X, S) k_a(S, S)⁻¹ F_a(S);

    the next point is the training input of largest ``Σ_a r_a² / α_a²``. With F the posterior
    mean of a GP trained on (X, Y), the pseudo-inputs go where the mean they must reproduce
    changes (a fast swing of the pole, say), where a selection by the inputs alone spreads
    them evenly. Deterministic: ties go to the lowest index.

    Parameters
    ----------
    X : ndarray of shape (n, D)
        Training inputs (the candidates).
    F : ndarray of shape (n, E)
        The function's values at X.
    hyp : ndarray of shape (E, D + 2)
        ``[log ℓ (D), log α, log σ_ε]`` per output (σ_ε unused).
    M : int
        Number of pseudo-inputs wanted, warm rows included (at most ``len(warm) + n`` are
        returned).
    warm : ndarray of shape (k, D), optional
        Rows chosen before the greedy ones (the previous model's pseudo-inputs), in order.
    F_warm : ndarray of shape (k, E), optional
        The function's values at ``warm`` (required with it).

    Returns
    -------
    ndarray of shape (min(M, k + n), D)
        The warm rows, then the chosen training inputs in the order of X.

    Steps
    -----
    1) per output, a pivoted partial Cholesky factor G_a of k_a on [warm; X], with the
       residual r_a and the conditional variance v_a = k_a(x, x) - Σ_j G_a(x, j)² kept up
       to date (O(E (k + n) j) for the j-th pivot);
    2) the warm rows as the first pivots (a row with v_a ≤ tol α_a² updates nothing);
    3) each further pivot the candidate of largest Σ_a r_a² / α_a² among those not chosen
       with v_a > tol α_a² for some a (where none is left: the remaining candidates in
       order, which duplicate chosen ones; a candidate an output's smooth kernel already
       represents stays a candidate for the others).
    """
    X = np.asarray(X, dtype=float)
    F = np.asarray(F, dtype=float)
    n, D = X.shape
    H = np.asarray(hyp, dtype=float)
    E = H.shape[0]
    if F.shape != (n, E) or H.shape != (E, D + 2):
        raise ValueError(
            f"residual_inducing needs F of shape ({n}, E) and hyp of shape (E, {D + 2}), "
            f"got {F.shape} and {H.shape}"
        )
    Wr = np.zeros((0, D)) if warm is None else np.asarray(warm, dtype=float)
    k = Wr.shape[0]
    Fw = np.zeros((0, E)) if k == 0 else np.asarray(F_warm, dtype=float)
    if Wr.shape != (k, D) or Fw.shape != (k, E):
        raise ValueError(f"warm rows of shape {Wr.shape} need F_warm of shape ({k}, {E})")
    M = min(M, k + n)
    Z = np.vstack([Wr, X])
    ell, sf2 = np.exp(H[:, :D]), np.exp(2.0 * H[:, D])
    # 1) factors, residuals and conditional variances on all k + n points
    G = np.zeros((E, k + n, max(M, 1)))
    r = np.vstack([Fw, F]).T.copy()  # (E, k + n)
    v = np.repeat(sf2[:, None], k + n, axis=1)
    tol = _PIVOT_TOL * sf2

    def pivot(i: int, j: int) -> None:
        for a in range(E):
            if v[a, i] <= tol[a]:
                continue  # already represented: G[a, :, j] stays 0
            kz = sf2[a] * np.exp(-0.5 * (((Z - Z[i]) / ell[a]) ** 2).sum(axis=1))
            g = (kz - G[a, :, :j] @ G[a, i, :j]) / np.sqrt(v[a, i])
            G[a, :, j] = g
            r[a] -= g * (r[a, i] / g[i])
            v[a] -= g**2
            v[a, i] = 0.0  # exactly represented now (not left to round-off)
            r[a, i] = 0.0

    # 2) the warm rows first
    for j in range(min(k, M)):
        pivot(j, j)
    # 3) greedy pivots among the training inputs
    free = np.ones(k + n, dtype=bool)
    free[:k] = False
    chosen: list[int] = []
    for j in range(min(k, M), M):
        ok = free & np.any(v > tol[:, None], axis=0)
        if not ok.any():  # every remaining candidate duplicates a chosen point
            chosen.extend(np.flatnonzero(free)[: M - j].tolist())
            break
        score = np.where(ok, (r**2 / sf2[:, None]).sum(axis=0), -np.inf)
        i = int(np.argmax(score))
        chosen.append(i)
        free[i] = False
        pivot(i, j)
    return np.vstack([Wr[:M], Z[np.sort(np.asarray(chosen, dtype=int))]])


@dataclass(frozen=True, eq=False)
class SparseFitInfo:
    """What :func:`fit_sparse` did.

    Attributes
    ----------
    nll : ndarray of shape (E,)
        FITC negative log marginal likelihood per output of the kept model (no penalty).
    objective_start, objective : float
        The minimised objective (Σ_a FITC nll, plus the hyperparameter penalty where the
        hyperparameters are trained) at the start and at the kept result
        (``objective <= objective_start``).
    n_evals : int
        Objective evaluations.
    time : float
        Wall-clock seconds.
    train : {"pseudo_inputs", "hyperparameters", "joint"}
        What was trained (:func:`fit_sparse`), or ``"none"`` for an untrained model.
    """

    nll: np.ndarray
    objective_start: float
    objective: float
    n_evals: int
    time: float
    train: str


def fit_sparse(
    X: np.ndarray,
    Y: np.ndarray,
    hyp: np.ndarray,
    U0: np.ndarray,
    *,
    max_iter: int = 50,
    train: str = "pseudo_inputs",
    ridge: float = RIDGE,
    snr_max: float = 500.0,
    ls_max: float = 100.0,
) -> tuple[SparseGP, SparseFitInfo]:
    """Train the pseudo-inputs, the hyperparameters or both by the FITC likelihood.

    The reference's procedure (``train = "pseudo_inputs"``): the hyperparameters come from the
    full GP (:func:`core.gp.fit`) and are held while the shared pseudo-inputs minimise
    Σ_a FITC nll_a. ``"hyperparameters"`` holds the pseudo-inputs and trains the
    hyperparameters on all n points instead (where the full GP's were trained on a subset),
    ``"joint"`` trains both; these two add the full GP's soft penalty
    (:func:`core.gp.penalty`, relative to the spread of X).

    Parameters
    ----------
    X : ndarray of shape (n, D)
    Y : ndarray of shape (n, E)
    hyp : ndarray of shape (E, D + 2)
        Hyperparameters (held, or the start of the joint training).
    U0 : ndarray of shape (M, D)
        First pseudo-inputs (:func:`initial_inducing`).
    max_iter : int
        L-BFGS-B iterations (at most 3 · max_iter evaluations).
    train : {"pseudo_inputs", "hyperparameters", "joint"}
        What the likelihood trains.
    ridge : float
        Relative jitter of Kmm (:data:`RIDGE`).
    snr_max, ls_max : float
        The penalty's ranges (joint training only).

    Returns
    -------
    gp : SparseGP
    info : SparseFitInfo

    Steps
    -----
    1) the parameter vector ``[U (M D)]``, ``[hyp (E (D + 2))]`` or both;
    2) L-BFGS-B on the objective (:data:`core.gp.FAIL_VALUE` where a factorisation fails);
       a run ending above its start keeps the start;
    3) build the :class:`SparseGP`.
    """
    X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    U0 = np.asarray(U0, dtype=float)
    n, D = X.shape
    E = Y.shape[1]
    H0 = np.asarray(hyp, dtype=float).reshape(E, D + 2)
    M = U0.shape[0]
    if U0.shape != (M, D) or M < 1:
        raise ValueError(f"fit_sparse needs U0 of shape (M, {D}), got {U0.shape}")
    if max_iter < 1:
        raise ValueError("fit_sparse needs max_iter >= 1")
    if train not in ("pseudo_inputs", "hyperparameters", "joint"):
        raise ValueError(
            f"train must be 'pseudo_inputs', 'hyperparameters' or 'joint', got {train!r}"
        )
    train_U, train_H = train != "hyperparameters", train != "pseudo_inputs"
    t0 = time.perf_counter()
    x_std = np.std(X, axis=0)
    x_std = np.where(x_std > 1e-12 * (1.0 + np.max(np.abs(X), axis=0)), x_std, 1.0)

    # 1) parameter vector
    nU = M * D if train_U else 0

    def unpack(p):
        U = p[:nU].reshape(M, D) if train_U else U0
        H = p[nU:].reshape(E, D + 2) if train_H else H0
        return U, H

    def objective(p):
        U, H = unpack(p)
        f, gU, gH = 0.0, np.zeros((M, D)), np.zeros((E, D + 2))
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                for a in range(E):
                    fa, dU, dh = fitc_nll(U, H[a], X, Y[:, a], ridge=ridge)
                    f += fa
                    gU += dU
                    gH[a] = dh
                    if train_H:
                        pa, gpa = penalty(H[a], x_std, ls_max=ls_max, snr_max=snr_max)
                        f += pa
                        gH[a] += gpa
        except np.linalg.LinAlgError:
            return FAIL_VALUE, np.zeros(p.size)
        g = np.concatenate(([gU.ravel()] if train_U else []) + ([gH.ravel()] if train_H else []))
        if not (np.isfinite(f) and np.all(np.isfinite(g))) or f > FAIL_VALUE:
            return FAIL_VALUE, np.zeros(p.size)
        return f, g

    p0 = np.concatenate(([U0.ravel()] if train_U else []) + ([H0.ravel()] if train_H else []))
    # 2) L-BFGS-B, never worse than the start
    f_start = objective(p0)[0]
    res = minimize(
        objective,
        p0,
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": max_iter, "maxfun": 3 * max_iter},
    )
    if np.isfinite(res.fun) and res.fun <= f_start:
        p, f_end = res.x, float(res.fun)
    else:
        p, f_end = p0, float(f_start)
    # 3) the model
    U, H = unpack(p)
    gp = SparseGP(X, Y, U, H[:, :D], H[:, D], H[:, D + 1], ridge=ridge)
    info = SparseFitInfo(
        nll=gp.neg_log_likelihoods(),
        objective_start=float(f_start),
        objective=f_end,
        n_evals=int(res.nfev) + 1,
        time=time.perf_counter() - t0,
        train=train,
    )
    return gp, info
