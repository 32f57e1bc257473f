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
  reference) or of both jointly, by L-BFGS-B.
* :func:`initial_inducing` -- the first pseudo-inputs: a seeded random subset of the training
  inputs or a farthest-point selection among them, or a warm start completed by one.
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
    _readonly,
    _split,
    _validate_se,
    cholesky_jitter,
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
    method : {"random", "farthest"}
        ``random``: a random subset of the training inputs (the reference's start).
        ``farthest``: greedy farthest-point selection in the distance
        ``‖(x - x') / scale‖``: each new pseudo-input is the training input farthest from
        those chosen so far (from the warm rows, if any, else from one input drawn by
        ``rng``), which spreads them over the region the data cover instead of
        concentrating them where the data are dense.
    scale : ndarray of shape (D,), optional
        Length scales of the distance for ``farthest`` (e.g. the smallest length scale of
        each input over the outputs); default: ones.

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
    if method not in ("random", "farthest"):
        raise ValueError(f"method must be 'random' or 'farthest', got {method!r}")
    M = min(M, n)
    # 1) warm rows
    keep = np.zeros((0, D)) if warm is None else np.asarray(warm, dtype=float)[:M]
    if keep.ndim != 2 or keep.shape[1] != D:
        raise ValueError(f"warm pseudo-inputs of shape {keep.shape}, expected (M', {D})")
    rest = M - keep.shape[0]
    if rest == 0:
        return keep.copy()
    # 2) the rest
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


@dataclass(frozen=True, eq=False)
class SparseFitInfo:
    """What :func:`fit_sparse` did.

    Attributes
    ----------
    nll : ndarray of shape (E,)
        FITC negative log marginal likelihood per output of the kept model (no penalty).
    objective_start, objective : float
        The minimised objective (Σ_a FITC nll, plus the hyperparameter penalty when training
        jointly) at the start and at the kept result (``objective <= objective_start``).
    n_evals : int
        Objective evaluations.
    time : float
        Wall-clock seconds.
    joint : bool
        Whether the hyperparameters were trained too.
    """

    nll: np.ndarray
    objective_start: float
    objective: float
    n_evals: int
    time: float
    joint: bool


def fit_sparse(
    X: np.ndarray,
    Y: np.ndarray,
    hyp: np.ndarray,
    U0: np.ndarray,
    *,
    max_iter: int = 50,
    joint: bool = False,
    ridge: float = RIDGE,
    snr_max: float = 500.0,
    ls_max: float = 100.0,
) -> tuple[SparseGP, SparseFitInfo]:
    """Train the pseudo-inputs (and optionally the hyperparameters) by the FITC likelihood.

    The reference's procedure: the hyperparameters come from the full GP (:func:`core.gp.fit`)
    and are held while the shared pseudo-inputs minimise Σ_a FITC nll_a. With ``joint`` the
    hyperparameters are trained too, under the full GP's soft penalty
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
    joint : bool
        Train the hyperparameters jointly with the pseudo-inputs.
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
    1) the parameter vector ``[U (M D)]`` or ``[U (M D), hyp (E (D + 2))]``;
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
    t0 = time.perf_counter()
    x_std = np.std(X, axis=0)
    x_std = np.where(x_std > 1e-12 * (1.0 + np.max(np.abs(X), axis=0)), x_std, 1.0)

    # 1) parameter vector
    def unpack(p):
        U = p[: M * D].reshape(M, D)
        H = p[M * D :].reshape(E, D + 2) if joint else H0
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
                    if joint:
                        pa, gpa = penalty(H[a], x_std, ls_max=ls_max, snr_max=snr_max)
                        f += pa
                        gH[a] += gpa
        except np.linalg.LinAlgError:
            return FAIL_VALUE, np.zeros(p.size)
        g = np.concatenate([gU.ravel(), gH.ravel()]) if joint else gU.ravel()
        if not (np.isfinite(f) and np.all(np.isfinite(g))) or f > FAIL_VALUE:
            return FAIL_VALUE, np.zeros(p.size)
        return f, g

    p0 = np.concatenate([U0.ravel(), H0.ravel()]) if joint else U0.ravel().copy()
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
        joint=joint,
    )
    return gp, info
