"""GP dynamics model: training, deterministic prediction and propagation blocks.

See docs/maths.md §gp-model, §moment-matching, §propagation-modes.

One independent GP per output a = 1..E with the squared-exponential ARD kernel

    k_a(q, q') = α_a² exp(-½ (q - q')ᵀ Λ_a⁻¹ (q - q')),   Λ_a = diag(ℓ_a1², …, ℓ_aD²),

zero prior mean and Gaussian observation noise σ_ε,a², so ``K̃_a = K_a + σ_ε,a² I``.

Hyperparameters live in log space. The *hyperparameter vector* of one output is
``h_a = [log ℓ_a1, …, log ℓ_aD, log α_a, log σ_ε,a]`` (length D + 2); the vector of the
whole model (:meth:`GP.hyp_vector`) is ``[h_1, …, h_E]`` (length E (D + 2)).

Contents
--------
* :class:`GP` -- the trained model (frozen); ``iK`` = K̃⁻¹ and ``beta`` = K̃⁻¹ y are derived once
  at construction by a Cholesky factorisation with growing jitter (:func:`cholesky_jitter`).
* :func:`neg_log_likelihood`, :func:`penalty` and :func:`fit` -- training by L-BFGS-B on the
  negative log marginal likelihood plus a soft penalty, with restarts.
* :func:`predict` -- posterior mean and variance at deterministic inputs, with input
  derivatives.
* :class:`GPBlock` -- the model as a block of :mod:`core.moments` at a Gaussian input, in one
  of three propagation modes (``moment_matching``, ``linearization``, ``mean``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack
from scipy.optimize import minimize

from core.kernels import se_kernel, se_moments
from core.moments import Derivatives, Moments, symmetrize
from core.parallel import Workers

__all__ = [
    "FAIL_VALUE",
    "FitInfo",
    "GP",
    "GPBlock",
    "GPError",
    "MODES",
    "Prediction",
    "SEModel",
    "cholesky_jitter",
    "data_scaled_start",
    "fit",
    "neg_log_likelihood",
    "noisy_gram_factor",
    "objective",
    "penalty",
    "predict",
]

#: Propagation modes of :class:`GPBlock`.
MODES = ("moment_matching", "linearization", "mean")

#: Value the training objective returns where K̃ cannot be factorised (it never raises).
FAIL_VALUE = 1e10

#: Relative jitters (times the mean of diag K̃) tried in turn by :func:`cholesky_jitter`.
JITTERS = (0.0, 1e-12, 1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6)

#: Exponent of the soft penalty (even, so that both sides of the range are penalised).
PENALTY_POWER = 30

_LOG_2PI = float(np.log(2.0 * np.pi))


class GPError(ValueError):
    """A GP's noisy Gram matrix cannot be factorised, even with jitter."""


# --------------------------------------------------------------------------------------------
# linear algebra
# --------------------------------------------------------------------------------------------


def _chol(A: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor of A (upper triangle zero), or None when A is not PD/finite."""
    L, info = lapack.dpotrf(A, lower=1, clean=1)
    if info != 0 or not np.all(np.isfinite(np.diagonal(L))):
        return None
    return L


def _chol_inverse(L: np.ndarray) -> np.ndarray:
    """A⁻¹ of shape (n, n) from the lower Cholesky factor L of A (LAPACK potri), symmetric."""
    Ainv, info = lapack.dpotri(L, lower=1)
    if info != 0:  # pragma: no cover - L comes from a successful potrf
        raise np.linalg.LinAlgError(f"potri failed with info {info}")
    # potri fills the lower triangle; the upper one holds the zeros of the clean factor
    Ainv += Ainv.T
    Ainv[np.diag_indices_from(Ainv)] *= 0.5
    return Ainv


def _chol_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A⁻¹ b from the lower Cholesky factor L of A."""
    x, info = lapack.dpotrs(L, b, lower=1)
    if info != 0:  # pragma: no cover
        raise np.linalg.LinAlgError(f"potrs failed with info {info}")
    return x


def cholesky_jitter(A: np.ndarray, what: str = "matrix") -> tuple[np.ndarray, float]:
    """Cholesky factor of a symmetric matrix, adding growing jitter on failure.

    See docs/maths.md §gp-model.

    Parameters
    ----------
    A : ndarray of shape (n, n)
        Symmetric, meant to be positive definite (a noisy Gram matrix K̃).
    what : str
        Name of the matrix in the error message (e.g. ``"GP output 2: K̃"``).

    Returns
    -------
    L : ndarray of shape (n, n)
        Lower triangular with ``L Lᵀ = A + jitter · I``.
    jitter : float
        The absolute jitter that was needed (0.0 when none).

    Raises
    ------
    GPError
        When ``A`` has non-finite entries, or is not positive definite even with the largest
        jitter (1e-6 times the mean of its diagonal); the message gives the condition number
        and the smallest eigenvalue.

    Steps
    -----
    1) try ``A + j · mean(diag A) · I`` for j in :data:`JITTERS` (0, 1e-12, ..., 1e-6);
    2) on failure, diagnose: non-finite entries, or eigenvalues and the condition number.
    """
    A = np.asarray(A, dtype=float)
    # 1) growing jitter
    if np.all(np.isfinite(A)):
        scale = float(np.mean(np.diagonal(A)))
        n = A.shape[0]
        for j in JITTERS:
            jitter = j * max(scale, 0.0)
            L = _chol(A + jitter * np.eye(n) if jitter else A)
            if L is not None:
                return L, jitter
    # 2) diagnose
    if not np.all(np.isfinite(A)):
        raise GPError(f"{what} has non-finite entries; check the hyperparameters and the data")
    w = np.linalg.eigvalsh(0.5 * (A + A.T))
    cond = float(np.abs(w).max() / w.min()) if w.min() > 0 else float("inf")
    raise GPError(
        f"{what} is not positive definite even with jitter "
        f"{JITTERS[-1]:.0e} x mean(diag): condition number {cond:.3e}, "
        f"smallest eigenvalue {w.min():.3e}, largest {w.max():.3e}"
    )


# --------------------------------------------------------------------------------------------
# kernel
# --------------------------------------------------------------------------------------------


def noisy_gram_factor(
    Xc: np.ndarray, log_ell: np.ndarray, log_sf: float, log_sn: float, a: int = 0
) -> tuple[np.ndarray, float]:
    """Cholesky factor of one output's noisy Gram matrix K̃ = K + σ_ε² I, with its jitter.

    docs/maths.md §gp-model; shared by :class:`GP` and :func:`core.sparse.posterior_mean`.

    Parameters
    ----------
    Xc : ndarray of shape (n, D)
        Training inputs, centred (the kernel's distance expansion then loses nothing).
    log_ell : ndarray of shape (D,)
    log_sf, log_sn : float
    a : int
        The output's index (for the error message).

    Returns
    -------
    L : ndarray of shape (n, n)
    jitter : float
        What :func:`cholesky_jitter` added to the diagonal.
    """
    n = Xc.shape[0]
    with np.errstate(over="ignore", invalid="ignore"):
        Kt = se_kernel(Xc, Xc, log_ell, np.exp(2.0 * log_sf))
        Kt[np.diag_indices(n)] += np.exp(2.0 * log_sn)
    return cholesky_jitter(Kt, what=f"GP output {a}: the noisy Gram matrix K̃")


def _split(hyp_a: np.ndarray, D: int) -> tuple[np.ndarray, float, float]:
    """(log ℓ of shape (D,), log α, log σ_ε) from one output's hyperparameter vector."""
    hyp_a = np.asarray(hyp_a, dtype=float)
    if hyp_a.shape != (D + 2,):
        raise ValueError(f"hyperparameter vector of shape {hyp_a.shape}, expected ({D + 2},)")
    return hyp_a[:D], float(hyp_a[D]), float(hyp_a[D + 1])


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------


def _readonly(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _validate_se(model, what: str) -> tuple[np.ndarray, ...]:
    """Check and freeze X, Y, log_ell, log_sf, log_sn of an SE model (read-only copies set on it).

    Raises
    ------
    ValueError
        Inconsistent shapes or non-finite values.
    """
    X, Y = _readonly(model.X), _readonly(model.Y)
    log_ell, log_sf, log_sn = (
        _readonly(model.log_ell),
        _readonly(model.log_sf),
        _readonly(model.log_sn),
    )
    if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0] or X.shape[0] == 0:
        raise ValueError(f"{what} needs X (n, D) and Y (n, E), got {X.shape} and {Y.shape}")
    n, D = X.shape
    E = Y.shape[1]
    if log_ell.shape != (E, D) or log_sf.shape != (E,) or log_sn.shape != (E,):
        raise ValueError(
            f"{what} hyperparameters need log_ell ({E}, {D}), log_sf ({E},), log_sn ({E},); "
            f"got {log_ell.shape}, {log_sf.shape}, {log_sn.shape}"
        )
    arrays = {"X": X, "Y": Y, "log_ell": log_ell, "log_sf": log_sf, "log_sn": log_sn}
    for name, arr in arrays.items():
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{what}: {name} contains non-finite values")
    for name, arr in arrays.items():
        object.__setattr__(model, name, arr)
    return X, Y, log_ell, log_sf, log_sn


class SEModel:
    """Views shared by the SE-ARD models (:class:`GP`, :class:`core.sparse.SparseGP`).

    A subclass has the attributes ``X`` (n, D) and ``Y`` (n, E) (the training set),
    ``log_ell`` (E, D), ``log_sf`` (E,), ``log_sn`` (E,) and ``jitter`` (E,), and the triple that
    prediction and moment matching consume: ``support`` (the inputs of the predictive's kernel
    expansion), ``beta`` (E, len(support)) and ``iK`` (E, len(support), len(support)), so that

        mean_a(x) = k_a(x, support)ᵀ β_a,   var_a(x) = α_a² - k_a(x, support)ᵀ iK_a k_a(x, support).
    """

    X: np.ndarray
    Y: np.ndarray
    log_ell: np.ndarray
    log_sf: np.ndarray
    log_sn: np.ndarray
    jitter: np.ndarray

    def _title(self) -> str:
        return f"GP with n = {self.n} training points, D = {self.D} inputs, E = {self.E}"

    # shapes and derived hyperparameters ------------------------------------------------------
    @property
    def n(self) -> int:
        return self.X.shape[0]

    @property
    def D(self) -> int:
        return self.X.shape[1]

    @property
    def E(self) -> int:
        return self.Y.shape[1]

    @property
    def sf2(self) -> np.ndarray:
        """Signal variances α_a², of shape (E,)."""
        return np.exp(2.0 * self.log_sf)

    @property
    def sn2(self) -> np.ndarray:
        """Noise variances σ_ε,a², of shape (E,)."""
        return np.exp(2.0 * self.log_sn)

    @property
    def snr(self) -> np.ndarray:
        """Signal-to-noise ratios α_a / σ_ε,a, of shape (E,)."""
        return np.exp(self.log_sf - self.log_sn)

    # hyperparameter vector --------------------------------------------------------------------
    def hyp_matrix(self) -> np.ndarray:
        """Hyperparameters as rows ``h_a = [log ℓ_a, log α_a, log σ_ε,a]``, shape (E, D + 2)."""
        return np.column_stack([self.log_ell, self.log_sf, self.log_sn])

    def hyp_vector(self) -> np.ndarray:
        """The flat log-space hyperparameter vector ``[h_1, …, h_E]`` of shape (E (D + 2),)."""
        return self.hyp_matrix().ravel()

    def hyp_names(self, input_names=None, output_names=None) -> list[str]:
        """Names of the entries of :meth:`hyp_vector`.

        Parameters
        ----------
        input_names : sequence of str of length D, optional
            Defaults to ``q0, q1, …``.
        output_names : sequence of str of length E, optional
            Defaults to ``y0, y1, …``.

        Returns
        -------
        list of str of length E (D + 2)
            ``"<output>/log_ell/<input>"``, ``"<output>/log_sf"``, ``"<output>/log_sn"``.
        """
        inp, out = self._names(input_names, output_names)
        names = []
        for o in out:
            names += [f"{o}/log_ell/{i}" for i in inp] + [f"{o}/log_sf", f"{o}/log_sn"]
        return names

    def _names(self, input_names, output_names) -> tuple[list[str], list[str]]:
        inp = list(input_names) if input_names is not None else [f"q{d}" for d in range(self.D)]
        out = list(output_names) if output_names is not None else [f"y{a}" for a in range(self.E)]
        if len(inp) != self.D or len(out) != self.E:
            raise ValueError(
                f"need {self.D} input and {self.E} output names, got {len(inp)} and {len(out)}"
            )
        return inp, out

    def summary(self, input_names=None, output_names=None) -> dict:
        """Hyperparameters in natural units, per output (JSON-serialisable).

        Returns
        -------
        dict
            ``{output: {"length_scales": {input: ℓ}, "signal_std": α, "noise_std": σ_ε,
            "snr": α / σ_ε, "jitter": float}}``.
        """
        inp, out = self._names(input_names, output_names)
        return {
            o: {
                "length_scales": {i: float(np.exp(self.log_ell[a, d])) for d, i in enumerate(inp)},
                "signal_std": float(np.exp(self.log_sf[a])),
                "noise_std": float(np.exp(self.log_sn[a])),
                "snr": float(self.snr[a]),
                "jitter": float(self.jitter[a]),
            }
            for a, o in enumerate(out)
        }

    def format_summary(self, input_names=None, output_names=None) -> str:
        """:meth:`summary` as a text table: one row per output, one column per input."""
        inp, out = self._names(input_names, output_names)
        w = max([len(s) for s in inp + out] + [9])
        head = "output".ljust(w) + "".join(f"  ℓ[{i}]".rjust(w + 5) for i in inp)
        head += "  signal std".rjust(13) + "  noise std".rjust(12) + "      SNR"
        rows = [self._title(), head]
        for a, o in enumerate(out):
            row = o.ljust(w) + "".join(f"{np.exp(v):.4g}".rjust(w + 5) for v in self.log_ell[a])
            row += f"{np.exp(self.log_sf[a]):.4g}".rjust(13)
            row += f"{np.exp(self.log_sn[a]):.4g}".rjust(12) + f"{self.snr[a]:.4g}".rjust(9)
            rows.append(row)
        return "\n".join(rows)


@dataclass(frozen=True, eq=False)
class GP(SEModel):
    """One independent SE-ARD GP per output, with derived K̃⁻¹ and β (docs/maths.md §gp-model).

    Parameters
    ----------
    X : ndarray of shape (n, D)
        Training inputs q_i.
    Y : ndarray of shape (n, E)
        Training targets (state differences Δ).
    log_ell : ndarray of shape (E, D)
        Log length scales log ℓ_ad.
    log_sf : ndarray of shape (E,)
        Log signal standard deviations log α_a.
    log_sn : ndarray of shape (E,)
        Log noise standard deviations log σ_ε,a.

    Attributes
    ----------
    iK : ndarray of shape (E, n, n)
        K̃_a⁻¹ (including any jitter that the factorisation needed).
    beta : ndarray of shape (E, n)
        β_a = K̃_a⁻¹ y_a.
    jitter : ndarray of shape (E,)
        Absolute jitter added to the diagonal of each K̃_a (0 when none was needed).

    Raises
    ------
    ValueError
        Inconsistent shapes or non-finite values.
    GPError
        K̃_a not positive definite even with jitter; names the output and the condition.

    Notes
    -----
    All arrays are read-only copies; the model is immutable. Construction costs one
    Cholesky factorisation and one inverse per output, O(E n³).

    Steps (construction)
    --------------------
    1) validate shapes and finiteness, store read-only copies;
    2) per output: K̃_a = K_a + σ_ε,a² I on centred inputs, its Cholesky factor with growing
       jitter (:func:`cholesky_jitter`), K̃_a⁻¹ from the factor and β_a = K̃_a⁻¹ y_a.
    """

    X: np.ndarray
    Y: np.ndarray
    log_ell: np.ndarray
    log_sf: np.ndarray
    log_sn: np.ndarray
    iK: np.ndarray = field(init=False, repr=False)
    beta: np.ndarray = field(init=False, repr=False)
    jitter: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # 1) validate and freeze the inputs
        X, Y, log_ell, log_sf, log_sn = _validate_se(self, "GP")
        n, D = X.shape
        E = Y.shape[1]
        # 2) per output: K̃_a, its Cholesky factor with jitter, K̃_a⁻¹ and β_a
        iK = np.empty((E, n, n))
        beta = np.empty((E, n))
        jitter = np.empty(E)
        Xc = X - X.mean(axis=0)  # centred: the kernel's distance expansion loses nothing
        for a in range(E):
            L, jitter[a] = noisy_gram_factor(Xc, log_ell[a], log_sf[a], log_sn[a], a)
            iK[a] = _chol_inverse(L)
            beta[a] = _chol_solve(L, Y[:, a])
        object.__setattr__(self, "iK", _readonly(iK))
        object.__setattr__(self, "beta", _readonly(beta))
        object.__setattr__(self, "jitter", _readonly(jitter))

    @property
    def support(self) -> np.ndarray:
        """The inputs of the predictive's kernel expansion: the training inputs X, (n, D)."""
        return self.X

    @classmethod
    def from_hyp_vector(cls, X: np.ndarray, Y: np.ndarray, hyp: np.ndarray) -> GP:
        """Build a GP from data and a hyperparameter vector (or matrix) as of :meth:`hyp_vector`.

        Parameters
        ----------
        X : ndarray of shape (n, D)
        Y : ndarray of shape (n, E)
        hyp : ndarray of shape (E (D + 2),) or (E, D + 2)
        """
        X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
        if X.ndim != 2 or Y.ndim != 2:
            raise ValueError(f"GP needs X (n, D) and Y (n, E), got {X.shape} and {Y.shape}")
        D, E = X.shape[1], Y.shape[1]
        hyp = np.asarray(hyp, dtype=float)
        if hyp.size != E * (D + 2):
            raise ValueError(
                f"hyperparameter vector of size {hyp.size}, expected E (D + 2) = {E * (D + 2)}"
            )
        H = hyp.reshape(E, D + 2)
        return cls(X, Y, H[:, :D], H[:, D], H[:, D + 1])

    def neg_log_likelihoods(self) -> np.ndarray:
        """Negative log marginal likelihood per output (no penalty; with the model's jitter).

        Returns
        -------
        ndarray of shape (E,)
        """
        H = self.hyp_matrix()
        return np.array(
            [
                neg_log_likelihood(H[a], self.X, self.Y[:, a], grad=False, jitter=self.jitter[a])[0]
                for a in range(self.E)
            ]
        )


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------


def neg_log_likelihood(
    hyp_a: np.ndarray, X: np.ndarray, y: np.ndarray, *, grad: bool = True, jitter: float = 0.0
) -> tuple[float, np.ndarray | None]:
    """Negative log marginal likelihood of one output and its gradient.

    See docs/maths.md §training-objective.

    ``nlml = ½ yᵀ K̃⁻¹ y + ½ log|K̃| + n/2 log 2π``;
    ``∂nlml/∂θ = ½ tr((K̃⁻¹ - ββᵀ) ∂K̃/∂θ)`` with ``β = K̃⁻¹ y``.

    Parameters
    ----------
    hyp_a : ndarray of shape (D + 2,)
        ``[log ℓ (D), log α, log σ_ε]``.
    X : ndarray of shape (n, D)
    y : ndarray of shape (n,)
    grad : bool
        Also return the gradient.
    jitter : float
        Constant added to the diagonal of K̃ (a model built with jitter, :attr:`GP.jitter`);
        the gradient treats it as a constant.

    Returns
    -------
    nlml : float
    dnlml : ndarray of shape (D + 2,) or None

    Raises
    ------
    numpy.linalg.LinAlgError
        When K̃ is not numerically positive definite (no growing jitter here: the objective
        of :func:`fit` turns this into :data:`FAIL_VALUE`).

    Steps
    -----
    1) scaled inputs z_i = Λ^{-½}(q_i - q̄), K = α² exp(-½|z_i - z_j|²), K̃ = K + σ_ε² I;
    2) one Cholesky factorisation, β = K̃⁻¹ y, nlml;
    3) W = K̃⁻¹ - ββᵀ (K̃⁻¹ from the factor) and the gradient without n×n×D arrays:
       ∂K/∂log ℓ_d = K ∘ (z_id - z_jd)², so with V = W ∘ K and r = V 1,
       ∂nlml/∂log ℓ_d = Σ_i z_id² r_i - z_dᵀ V z_d; ∂nlml/∂log α = Σ_ij V_ij;
       ∂nlml/∂log σ_ε = σ_ε² tr W.
    """
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    n, D = X.shape
    log_ell, log_sf, log_sn = _split(hyp_a, D)
    # 1) Gram matrix
    Xc = X - X.mean(axis=0)
    Z = Xc * np.exp(-log_ell)
    K = se_kernel(Xc, Xc, log_ell, np.exp(2.0 * log_sf))
    sn2 = np.exp(2.0 * log_sn)
    Kt = K.copy()
    Kt[np.diag_indices(n)] += sn2 + jitter
    # 2) Cholesky, β, nlml
    L = _chol(Kt)
    if L is None:
        raise np.linalg.LinAlgError("K̃ is not positive definite")
    beta = _chol_solve(L, y)
    nlml = 0.5 * float(y @ beta) + float(np.sum(np.log(np.diagonal(L)))) + 0.5 * n * _LOG_2PI
    if not grad:
        return nlml, None
    # 3) gradient
    W = _chol_inverse(L)
    W -= np.outer(beta, beta)
    V = W * K
    r = V.sum(axis=1)
    dnlml = np.empty(D + 2)
    dnlml[:D] = (Z * Z).T @ r - np.einsum("id,id->d", Z, V @ Z)
    dnlml[D] = r.sum()
    dnlml[D + 1] = sn2 * np.trace(W)
    return nlml, dnlml


def penalty(
    hyp_a: np.ndarray,
    x_std: np.ndarray,
    *,
    ls_max: float = 100.0,
    snr_max: float = 500.0,
    power: int = PENALTY_POWER,
) -> tuple[float, np.ndarray]:
    """Soft penalty on length scales and signal-to-noise ratio.

    See docs/maths.md §training-objective, MATLAB "hypCurb".

    ``P(h) = Σ_d ((log ℓ_d - log std_d) / log ls_max)^p + ((log α - log σ_ε) / log snr_max)^p``

    with the even power p = 30. Each term is ≈ 1 at the edge of its range (ℓ_d = ls_max·std_d,
    α/σ_ε = snr_max), below 1e-9 at half the log-distance (ℓ_d = 10·std_d for ls_max = 100,
    SNR ≈ 22 for snr_max = 500) and grows like a wall beyond it, so the penalty leaves the
    likelihood alone inside the range and keeps K̃ well conditioned. Being even it is
    two-sided: it equally keeps ℓ_d above std_d / ls_max and the SNR above 1 / snr_max.

    Parameters
    ----------
    hyp_a : ndarray of shape (D + 2,)
        ``[log ℓ (D), log α, log σ_ε]``.
    x_std : ndarray of shape (D,)
        Spread (standard deviation) of each training input dimension, positive.
    ls_max : float
        Allowed ratio of a length scale to its input's spread (> 1).
    snr_max : float
        Allowed signal-to-noise ratio α / σ_ε (> 1).
    power : int
        Even exponent p.

    Returns
    -------
    value : float
    grad : ndarray of shape (D + 2,)
    """
    D = np.asarray(x_std).size
    log_ell, log_sf, log_sn = _split(hyp_a, D)
    if ls_max <= 1.0 or snr_max <= 1.0 or power % 2:
        raise ValueError("penalty needs ls_max > 1, snr_max > 1 and an even power")
    a_ell, a_snr = np.log(ls_max), np.log(snr_max)
    u = (log_ell - np.log(x_std)) / a_ell
    v = (log_sf - log_sn) / a_snr
    value = float(np.sum(u**power) + v**power)
    g = np.empty(D + 2)
    g[:D] = power * u ** (power - 1) / a_ell
    g[D] = power * v ** (power - 1) / a_snr
    g[D + 1] = -g[D]
    return value, g


def objective(
    hyp_a: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    x_std: np.ndarray,
    *,
    ls_max: float = 100.0,
    snr_max: float = 500.0,
) -> tuple[float, np.ndarray]:
    """The training objective of one output: nlml + penalty, and its gradient.

    Never raises for a K̃ that cannot be factorised (or a non-finite value): it returns
    (:data:`FAIL_VALUE`, zero gradient) so that the line search of L-BFGS-B backs off.

    Parameters
    ----------
    hyp_a : ndarray of shape (D + 2,)
    X : ndarray of shape (n, D)
    y : ndarray of shape (n,)
    x_std : ndarray of shape (D,)
    ls_max, snr_max : float
        See :func:`penalty`.

    Returns
    -------
    f : float
    grad : ndarray of shape (D + 2,)
    """
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            f, g = neg_log_likelihood(hyp_a, X, y)
    except np.linalg.LinAlgError:
        return FAIL_VALUE, np.zeros(np.size(hyp_a))
    p, gp = penalty(hyp_a, x_std, ls_max=ls_max, snr_max=snr_max)
    f, g = f + p, g + gp
    if not (np.isfinite(f) and np.all(np.isfinite(g))) or f > FAIL_VALUE:
        return FAIL_VALUE, np.zeros(np.size(hyp_a))
    return f, g


@dataclass(frozen=True, eq=False)
class FitInfo:
    """What :func:`fit` did, per output a.

    Attributes
    ----------
    nlml : ndarray of shape (E,)
        Negative log marginal likelihood of the kept hyperparameters (no penalty).
    objective : ndarray of shape (E,)
        nlml + penalty of the kept hyperparameters (what was minimised).
    snr : ndarray of shape (E,)
        Signal-to-noise ratio α_a / σ_ε,a of the kept hyperparameters.
    n_evals : ndarray of int of shape (E,)
        Objective evaluations over all starts.
    time : ndarray of shape (E,)
        Wall-clock seconds spent on each output.
    starts : tuple of E tuples of (f_start, f_end)
        Objective at each start (the first is the data-scaled or warm start, the others
        perturbed) and at the hyperparameters kept from that start; ``f_end <= f_start``.
    best_start : ndarray of int of shape (E,)
        Index of the start whose result was kept (the lowest ``f_end``).
    """

    nlml: np.ndarray
    objective: np.ndarray
    snr: np.ndarray
    n_evals: np.ndarray
    time: np.ndarray
    starts: tuple
    best_start: np.ndarray


def _spread(a: np.ndarray) -> np.ndarray:
    """Standard deviation along axis 0, with 1.0 where a column is (numerically) constant."""
    std = np.std(a, axis=0)
    tiny = 1e-12 * (1.0 + np.max(np.abs(a), axis=0))
    return np.where(std > tiny, std, 1.0)


def data_scaled_start(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """The default initial hyperparameters, of shape (E, D + 2).

    ``log ℓ_a = log std(X)``, ``log α_a = log std(y_a)``, ``log σ_ε,a = log(std(y_a) / 10)``
    (a constant column counts as std 1).
    """
    X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    log_x = np.log(_spread(X))
    log_y = np.log(_spread(Y))
    E = Y.shape[1]
    return np.column_stack([np.tile(log_x, (E, 1)), log_y, log_y - np.log(10.0)])


def fit(
    X: np.ndarray,
    Y: np.ndarray,
    *,
    rng: np.random.Generator,
    restarts: int = 2,
    max_iter: int = 300,
    snr_max: float = 500.0,
    ls_max: float = 100.0,
    init: GP | np.ndarray | None = None,
    perturbation: float = 0.5,
) -> tuple[GP, FitInfo]:
    """Train the hyperparameters of each output by L-BFGS-B with restarts.

    See docs/maths.md §training-objective.

    Parameters
    ----------
    X : ndarray of shape (n, D)
        Training inputs.
    Y : ndarray of shape (n, E)
        Training targets.
    rng : numpy.random.Generator
        Draws the perturbed starts.
    restarts : int
        Perturbed starts per output in addition to the first start (0 for a single run).
    max_iter : int
        L-BFGS-B iterations per start (at most 3 · max_iter objective evaluations).
    snr_max, ls_max : float
        Ranges of the soft penalty (:func:`penalty`); the length-scale range is relative to
        the per-dimension standard deviation of X.
    init : GP or ndarray of shape (E, D + 2) or (E (D + 2),), optional
        Warm start (e.g. the previous model's hyperparameters); default the data-scaled
        start of :func:`data_scaled_start`.
    perturbation : float
        Standard deviation (in log space) of the Gaussian perturbation of the first start
        that gives each further start.

    Returns
    -------
    gp : GP
        The model with the best hyperparameters per output (lowest nlml + penalty).
    info : FitInfo

    Steps
    -----
    Per output a:
    1) the first start h⁰ (warm or data-scaled) and ``restarts`` starts h⁰ + N(0, σ² I);
    2) L-BFGS-B on :func:`objective` from each; a run that ends above its start keeps the
       start (so no start ever yields a worse objective than it began with);
    3) keep the lowest objective over the starts.
    Then build the GP (K̃⁻¹ and β with jitter if needed).
    """
    X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0] or X.shape[0] < 2:
        raise ValueError(f"fit needs X (n, D) and Y (n, E) with n >= 2, got {X.shape}, {Y.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise ValueError("fit: X or Y contains non-finite values")
    if restarts < 0 or max_iter < 1:
        raise ValueError("fit needs restarts >= 0 and max_iter >= 1")
    n, D = X.shape
    E = Y.shape[1]
    if init is None:
        H0 = data_scaled_start(X, Y)
    else:
        H0 = init.hyp_matrix() if isinstance(init, GP) else np.asarray(init, dtype=float)
        if H0.size != E * (D + 2):
            raise ValueError(f"init has {H0.size} hyperparameters, expected {E * (D + 2)}")
        H0 = H0.reshape(E, D + 2)
    x_std = _spread(X)
    Xc = X - X.mean(axis=0)
    H = np.empty((E, D + 2))
    obj, n_evals, times, best = np.empty(E), np.zeros(E, int), np.empty(E), np.zeros(E, int)
    starts = []
    for a in range(E):
        t0 = time.perf_counter()
        y = Y[:, a]

        def f(h, y=y):
            return objective(h, Xc, y, x_std, ls_max=ls_max, snr_max=snr_max)

        # 1) starts
        hs = [H0[a]] + [H0[a] + perturbation * rng.normal(size=D + 2) for _ in range(restarts)]
        runs, results = [], []
        for h_start in hs:
            # 2) one L-BFGS-B run, never worse than its start
            f_start = f(h_start)[0]
            res = minimize(
                f,
                h_start,
                jac=True,
                method="L-BFGS-B",
                options={"maxiter": max_iter, "maxfun": 3 * max_iter},
            )
            n_evals[a] += res.nfev + 1
            if np.isfinite(res.fun) and res.fun <= f_start:
                h_end, f_end = res.x, float(res.fun)
            else:
                h_end, f_end = h_start, float(f_start)
            runs.append((float(f_start), f_end))
            results.append(h_end)
        # 3) best over the starts
        best[a] = int(np.argmin([r[1] for r in runs]))
        H[a] = results[best[a]]
        obj[a] = runs[best[a]][1]
        starts.append(tuple(runs))
        times[a] = time.perf_counter() - t0
    gp = GP(X, Y, H[:, :D], H[:, D], H[:, D + 1])
    info = FitInfo(
        gp.neg_log_likelihoods(), obj, gp.snr.copy(), n_evals, times, tuple(starts), best
    )
    return gp, info


# --------------------------------------------------------------------------------------------
# prediction at deterministic inputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Prediction:
    """Posterior of the latent functions at deterministic input(s).

    Attributes
    ----------
    mean : ndarray of shape (E,) or (N, E)
    var : ndarray of shape (E,) or (N, E)
        Latent posterior variance (no observation noise), clipped at 0.
    dmean : ndarray of shape (E, D) or None
        ∂mean/∂x (single input with ``grad=True`` only).
    dvar : ndarray of shape (E, D) or None
        ∂var/∂x.
    d2mean : ndarray of shape (E, D, D) or None
        ∂²mean/∂x∂x (symmetric).
    """

    mean: np.ndarray
    var: np.ndarray
    dmean: np.ndarray | None = None
    dvar: np.ndarray | None = None
    d2mean: np.ndarray | None = None


def predict(gp: SEModel, x: np.ndarray, *, grad: bool = False) -> Prediction:
    """Posterior mean and latent variance at deterministic inputs, with input derivatives.

    ``mean_a(x) = k_a(x)ᵀ β_a``, ``var_a(x) = α_a² - k_a(x)ᵀ K̃_a⁻¹ k_a(x)`` with
    ``k_a(x)_i = k_a(x, q_i)``, the q_i being the model's ``support`` (the training inputs of
    a :class:`GP`; the pseudo-inputs of a :class:`core.sparse.SparseGP`, whose β and ``iK``
    take the place of K̃⁻¹ y and K̃⁻¹).

    Parameters
    ----------
    gp : GP or core.sparse.SparseGP
    x : ndarray of shape (D,) or (N, D)
    grad : bool
        Also return the derivatives (single input of shape (D,) only).

    Returns
    -------
    Prediction

    Steps
    -----
    1) k of shape (N, n) from scaled squared distances (no (N, n, D) array);
    2) mean = k β, var = α² - Σ (k K̃⁻¹) ∘ k;
    3) (grad) with v_i = Λ⁻¹ (x - q_i) and w_i = β_i k_i:
       ∂k_i/∂x = -k_i v_i, ∂mean/∂x = -Σ_i w_i v_i,
       ∂²mean/∂x² = Σ_i w_i v_i v_iᵀ - (Σ_i w_i) Λ⁻¹, ∂var/∂x = 2 Σ_i (K̃⁻¹k)_i k_i v_i.
    """
    x = np.asarray(x, dtype=float)
    single = x.ndim == 1
    xb = np.atleast_2d(x)
    if xb.ndim != 2 or xb.shape[1] != gp.D:
        raise ValueError(f"predict needs x of shape ({gp.D},) or (N, {gp.D}), got {x.shape}")
    if grad and not single:
        raise ValueError("predict: derivatives only for a single input of shape (D,)")
    N, E, D = xb.shape[0], gp.E, gp.D
    mean, var = np.empty((N, E)), np.empty((N, E))
    if grad:
        dmean, dvar, d2mean = np.empty((E, D)), np.empty((E, D)), np.empty((E, D, D))
    centre = gp.support.mean(axis=0)
    Xc, xc = gp.support - centre, xb - centre
    for a in range(E):
        # 1) kernel vector(s)
        inv_ell = np.exp(-gp.log_ell[a])
        k = se_kernel(xc, Xc, gp.log_ell[a], gp.sf2[a])
        # 2) mean and variance
        mean[:, a] = k @ gp.beta[a]
        ik = k @ gp.iK[a]
        var[:, a] = gp.sf2[a] - np.sum(ik * k, axis=1)
        # 3) derivatives
        if grad:
            v = (xc[0] - Xc) * inv_ell**2  # (n, D)
            w = gp.beta[a] * k[0]
            dmean[a] = -(w @ v)
            d2mean[a] = symmetrize((v * w[:, None]).T @ v) - w.sum() * np.diag(inv_ell**2)
            dvar[a] = 2.0 * ((ik[0] * k[0]) @ v)
    var = np.maximum(var, 0.0)
    if single:
        mean, var = mean[0], var[0]
    if not grad:
        return Prediction(mean, var)
    return Prediction(mean, var, dmean, dvar, d2mean)


# --------------------------------------------------------------------------------------------
# propagation at a Gaussian input
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GPBlock:
    """The GP as a block of :mod:`core.moments`: Δ ~ GP(q) for q ~ N(m, s).

    Parameters
    ----------
    gp : GP or core.sparse.SparseGP
        The model; a sparse one propagates through the same kernel expectations
        (:func:`core.kernels.se_moments` of its pseudo-inputs, β and ``iK``).
    mode : {"moment_matching", "linearization", "mean"}
        * ``moment_matching`` (default): exact moments of the GP prediction at a Gaussian
          input (docs/maths.md §moment-matching), incl. the model uncertainty
          δ_ab(α_a² - tr(K̃_a⁻¹ Q^aa));
        * ``linearization`` (docs/maths.md §propagation-modes): the posterior mean linearised at m,
          ``M = mean(m)``, ``S = J s Jᵀ + diag(var(m))``, ``C = Jᵀ`` with J = ∂mean/∂q at m;
        * ``mean``: a deterministic model without model uncertainty, the exact moments of the
          posterior mean function ``Σ_i β_ai k_a(q_i, ·)`` at N(m, s) (no variance term; this
          differs from a linearised model's "S = J s Jᵀ" (docs/maths.md §propagation-modes)
          in that the mean function's nonlinearity is propagated exactly).
    workers : core.parallel.Workers, optional
        Threads for the output pairs of the kernel expectations (moment matching and mean
        modes); None: none. It changes the speed only, never the result (:mod:`core.parallel`).

    Attributes
    ----------
    n_params : int
        0 (no parameters).
    params : ndarray of shape (0,)
    """

    gp: SEModel
    mode: str = "moment_matching"
    workers: Workers | None = field(default=None, compare=False, repr=False)
    n_params: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"GPBlock mode {self.mode!r} is not one of {MODES}")

    @property
    def params(self) -> np.ndarray:
        return np.zeros(0)

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> Moments:
        """Moments of the GP output at the input N(m, s).

        Parameters
        ----------
        m : ndarray of shape (D,)
        s : ndarray of shape (D, D)
        grad : bool
            Also fill ``Moments.d`` (input derivatives; ``dMdp`` etc. stay None).

        Returns
        -------
        Moments
            M of shape (E,), S of shape (E, E), C of shape (D, E).
        """
        gp = self.gp
        m, s = np.asarray(m, dtype=float), np.asarray(s, dtype=float)
        if m.shape != (gp.D,) or s.shape != (gp.D, gp.D):
            raise ValueError(
                f"GPBlock needs m ({gp.D},) and s ({gp.D}, {gp.D}), got {m.shape}, {s.shape}"
            )
        if self.mode == "linearization":
            return _linearized(gp, m, s, grad)
        iK = gp.iK if self.mode == "moment_matching" else None
        return se_moments(
            gp.support,
            gp.beta,
            gp.log_ell,
            gp.sf2,
            m,
            s,
            iK=iK,
            grad=grad,
            workers=self.workers,
        )


def _linearized(gp: SEModel, m: np.ndarray, s: np.ndarray, grad: bool) -> Moments:
    """Moments of the GP linearised at m (docs/maths.md §propagation-modes).

    Steps
    -----
    1) mean, variance, J = ∂mean/∂q, ∂var/∂q and the Hessian H_a = ∂²mean_a/∂q² at m;
    2) M = mean(m), S = J s Jᵀ + diag(var(m)), C = Jᵀ (cov[q, Δ] = s Jᵀ);
    3) (grad) ∂M/∂m = J, ∂M/∂s = 0;
       ∂S_ab/∂m_k = (H_a[:, k])ᵀ s J_b + J_aᵀ s H_b[:, k] + δ_ab ∂var_a/∂m_k;
       ∂S_ab/∂s = sym(J_a J_bᵀ); ∂C_da/∂m_k = H_a[d, k]; ∂C/∂s = 0.
    """
    # 1) deterministic prediction with derivatives
    p = predict(gp, m, grad=True)
    J, H = p.dmean, p.d2mean
    E, D = J.shape
    # 2) moments
    M = p.mean
    S = symmetrize(J @ s @ J.T) + np.diag(p.var)
    C = J.T.copy()
    if not grad:
        return Moments(M, S, C)
    # 3) derivatives
    dMdm = J.copy()
    dMds = np.zeros((E, D, D))
    HsJ = np.einsum("aik,ij,bj->abk", H, s, J)
    dSdm = HsJ + HsJ.transpose(1, 0, 2)
    dSdm[np.arange(E), np.arange(E)] += p.dvar
    dSds = symmetrize(np.einsum("ai,bj->abij", J, J))
    dCdm = H.transpose(1, 0, 2).copy()
    dCds = np.zeros((D, E, D, D))
    return Moments(M, S, C, Derivatives(dMdm, dMds, dSdm, dSds, dCdm, dCds))
