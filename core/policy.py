"""Pre-squash policies as uncertainty-propagating blocks (MATH.md §3).

Two policies ``pi~(x)`` on the augmented state ``x`` (of dimension D) with F outputs, both
following the block contract of :mod:`core.moments` with parameters:

* :class:`LinearPolicy` -- ``pi~(x) = A x + b``;
* :class:`RBFPolicy` -- ``pi~(x) = sum_i w_i phi_i(x)``, ``phi_i(x) = exp(-1/2 (x - c_i)^T
  Lambda^{-1} (x - c_i))`` (the seed's eq. 22-23), whose moments at a Gaussian input are those
  of :func:`core.kernels.se_moments` with unit amplitude, ``beta = w^T`` and no model variance.

The sine squashing to the control bounds is a separate block (:mod:`core.squash`). Both
policies are immutable; ``with_params(p)`` returns a new one. ``evaluate`` is the
deterministic policy (real-system rollouts, Monte-Carlo tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.kernels import se_kernel, se_moments
from core.moments import Derivatives, Moments, symmetrize

__all__ = ["LinearPolicy", "RBFPolicy", "init_rbf_policy"]


def _frozen(a, shape: tuple[int, ...] | None, name: str) -> np.ndarray:
    """A read-only float64 copy of ``a``, checked against ``shape`` (None: any)."""
    out = np.array(a, dtype=float)
    if shape is not None and out.shape != shape:
        raise ValueError(f"{name} has shape {out.shape}, expected {shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains non-finite values")
    out.setflags(write=False)
    return out


def _rows(x: np.ndarray, D: int) -> tuple[np.ndarray, bool]:
    """``x`` as an (N, D) float array, and whether it was a single point of shape (D,)."""
    x = np.asarray(x, dtype=float)
    single = x.ndim == 1
    x2 = np.atleast_2d(x)
    if x2.ndim != 2 or x2.shape[1] != D:
        raise ValueError(f"policy input has shape {x.shape}, expected (D,) or (N, D), D = {D}")
    return x2, single


@dataclass(frozen=True, eq=False)
class LinearPolicy:
    """Linear policy ``pi~(x) = A x + b`` (MATH.md §3).

    Parameters
    ----------
    A : ndarray of shape (F, D)
    b : ndarray of shape (F,)

    The parameter vector is ``p = concat(A.ravel(), b)`` of length ``F D + F``.
    """

    A: np.ndarray
    b: np.ndarray

    def __post_init__(self) -> None:
        A = _frozen(self.A, None, "A")
        if A.ndim != 2:
            raise ValueError(f"A has shape {A.shape}, expected (F, D)")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "b", _frozen(self.b, (A.shape[0],), "b"))

    @property
    def D(self) -> int:
        """Input dimension."""
        return self.A.shape[1]

    @property
    def F(self) -> int:
        """Output dimension."""
        return self.A.shape[0]

    @property
    def n_params(self) -> int:
        """Length of the parameter vector, ``F D + F``."""
        return self.A.size + self.b.size

    @property
    def params(self) -> np.ndarray:
        """Flat parameter vector ``concat(A.ravel(), b)``, of shape (F D + F,)."""
        return np.concatenate([self.A.ravel(), self.b])

    def with_params(self, p: np.ndarray) -> LinearPolicy:
        """A new policy with parameter vector ``p`` of shape (n_params,)."""
        p = np.asarray(p, dtype=float)
        if p.shape != (self.n_params,):
            raise ValueError(f"p has shape {p.shape}, expected ({self.n_params},)")
        FD = self.A.size
        return LinearPolicy(p[:FD].reshape(self.A.shape), p[FD:])

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """Deterministic output ``A x + b``.

        Parameters
        ----------
        x : ndarray of shape (D,) or (N, D)

        Returns
        -------
        ndarray of shape (F,) for a single point, (N, F) otherwise
        """
        x2, single = _rows(x, self.D)
        y = x2 @ self.A.T + self.b
        return y[0] if single else y

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> Moments:
        """Exact moments at ``x ~ N(m, s)``: ``M = A m + b``, ``S = A s A^T``, ``C = A^T``.

        Parameters
        ----------
        m : ndarray of shape (D,)
        s : ndarray of shape (D, D)
        grad : bool
            Also return input and parameter derivatives (see :mod:`core.moments`).

        Returns
        -------
        Moments

        Steps
        -----
        1) moments;
        2) (grad) input derivatives: ``dM/dm = A``, ``dS/ds = sym(A_f A_g^T)``, others zero;
        3) (grad) parameter derivatives: ``dM_f/dA_hi = delta_fh m_i``, ``dM/db = I``,
           ``dS_fg/dA_hi = delta_fh (A s)_gi + delta_gh (A s)_fi``,
           ``dC_if/dA_hj = delta_fh delta_ij``.
        """
        m = np.asarray(m, dtype=float)
        s = np.asarray(s, dtype=float)
        A, F, D = self.A, self.F, self.D
        # 1) moments
        M = A @ m + self.b
        S = symmetrize(A @ s @ A.T)
        C = A.T.copy()
        if not grad:
            return Moments(M=M, S=S, C=C)
        # 2) input derivatives
        dSds = symmetrize(np.einsum("fi,gj->fgij", A, A))
        # 3) parameter derivatives, p = [A (F D), b (F)]
        P = self.n_params
        As = A @ s  # (F, D)
        dMdp = np.zeros((F, P))
        dSdp = np.zeros((F, F, P))
        dCdp = np.zeros((D, F, P))
        for f in range(F):
            blk = slice(f * D, (f + 1) * D)
            dMdp[f, blk] = m
            dMdp[f, F * D + f] = 1.0
            dSdp[f, :, blk] += As
            dSdp[:, f, blk] += As
            dCdp[np.arange(D), f, f * D + np.arange(D)] = 1.0
        d = Derivatives(
            dMdm=A.copy(),
            dMds=np.zeros((F, D, D)),
            dSdm=np.zeros((F, F, D)),
            dSds=dSds,
            dCdm=np.zeros((D, F, D)),
            dCds=np.zeros((D, F, D, D)),
            dMdp=dMdp,
            dSdp=dSdp,
            dCdp=dCdp,
        )
        return Moments(M=M, S=S, C=C, d=d)


@dataclass(frozen=True, eq=False)
class RBFPolicy:
    """RBF-network policy ``pi~(x) = sum_i w_i phi_i(x)`` (MATH.md §3, seed eq. 22-23).

    ``phi_i(x) = exp(-1/2 (x - c_i)^T Lambda^{-1} (x - c_i))``, ``Lambda = diag(ell^2)`` with
    one length-scale vector shared by all F outputs, unit amplitude and direct weights.

    Parameters
    ----------
    centres : ndarray of shape (n_b, D)
        Basis-function centres ``c_i``.
    weights : ndarray of shape (n_b, F)
        Weights ``w_i`` (one column per output).
    log_ell : ndarray of shape (D,)
        Log length scales.

    The parameter vector is ``p = concat(centres.ravel(), weights.ravel(), log_ell)`` of
    length ``n_b D + n_b F + D`` (305 for n_b = 50, D = 5, F = 1).
    """

    centres: np.ndarray
    weights: np.ndarray
    log_ell: np.ndarray

    def __post_init__(self) -> None:
        c = _frozen(self.centres, None, "centres")
        if c.ndim != 2:
            raise ValueError(f"centres has shape {c.shape}, expected (n_b, D)")
        w = _frozen(self.weights, None, "weights")
        if w.ndim != 2 or w.shape[0] != c.shape[0]:
            raise ValueError(f"weights has shape {w.shape}, expected ({c.shape[0]}, F)")
        object.__setattr__(self, "centres", c)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "log_ell", _frozen(self.log_ell, (c.shape[1],), "log_ell"))

    @property
    def D(self) -> int:
        """Input dimension."""
        return self.centres.shape[1]

    @property
    def F(self) -> int:
        """Output dimension."""
        return self.weights.shape[1]

    @property
    def n_basis(self) -> int:
        """Number of basis functions ``n_b``."""
        return self.centres.shape[0]

    @property
    def n_params(self) -> int:
        """Length of the parameter vector, ``n_b D + n_b F + D``."""
        return self.centres.size + self.weights.size + self.log_ell.size

    @property
    def params(self) -> np.ndarray:
        """Flat parameter vector ``concat(centres.ravel(), weights.ravel(), log_ell)``."""
        return np.concatenate([self.centres.ravel(), self.weights.ravel(), self.log_ell])

    def with_params(self, p: np.ndarray) -> RBFPolicy:
        """A new policy with parameter vector ``p`` of shape (n_params,)."""
        p = np.asarray(p, dtype=float)
        if p.shape != (self.n_params,):
            raise ValueError(f"p has shape {p.shape}, expected ({self.n_params},)")
        nc, nw = self.centres.size, self.weights.size
        return RBFPolicy(
            p[:nc].reshape(self.centres.shape),
            p[nc : nc + nw].reshape(self.weights.shape),
            p[nc + nw :],
        )

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """Deterministic output ``sum_i w_i phi_i(x)``.

        Parameters
        ----------
        x : ndarray of shape (D,) or (N, D)

        Returns
        -------
        ndarray of shape (F,) for a single point, (N, F) otherwise
        """
        x2, single = _rows(x, self.D)
        y = se_kernel(x2, self.centres, self.log_ell) @ self.weights
        return y[0] if single else y

    def _to_policy_params(self, g: np.ndarray) -> np.ndarray:
        """Map derivatives along se_moments' ``[X, beta, log_ell (F, D)]`` (last axis) onto
        ``[centres, weights, log_ell (D)]``: ``beta = weights^T``, shared ``log_ell`` summed
        over the outputs."""
        n_b, D, F = self.n_basis, self.D, self.F
        lead = g.shape[:-1]
        gX = g[..., : n_b * D]
        gB = g[..., n_b * D : n_b * D + F * n_b].reshape(lead + (F, n_b))
        gL = g[..., n_b * D + F * n_b :].reshape(lead + (F, D)).sum(-2)
        gW = np.swapaxes(gB, -1, -2).reshape(lead + (n_b * F,))
        return np.concatenate([gX, gW, gL], axis=-1)

    def __call__(self, m: np.ndarray, s: np.ndarray, *, grad: bool = False) -> Moments:
        """Exact moments of the RBF network output at ``x ~ N(m, s)`` (MATH.md §2-3).

        Parameters
        ----------
        m : ndarray of shape (D,)
        s : ndarray of shape (D, D)
        grad : bool
            Also return input and parameter derivatives (see :mod:`core.moments`).

        Returns
        -------
        Moments

        Steps
        -----
        1) :func:`core.kernels.se_moments` with ``X = centres``, ``beta = weights^T``,
           ``log_ell`` repeated for the F outputs, ``alpha^2 = 1`` and no ``iK``;
        2) (grad) map its parameter derivatives onto this policy's parameter vector.
        """
        F = self.F
        # 1) kernel expectations
        mom = se_moments(
            self.centres,
            self.weights.T,
            np.broadcast_to(self.log_ell, (F, self.D)),
            np.ones(F),
            m,
            s,
            param_grad=grad,
        )
        if not grad:
            return mom
        # 2) parameter derivatives in this policy's order
        d = mom.d
        return Moments(
            M=mom.M,
            S=mom.S,
            C=mom.C,
            d=Derivatives(
                dMdm=d.dMdm,
                dMds=d.dMds,
                dSdm=d.dSdm,
                dSds=d.dSds,
                dCdm=d.dCdm,
                dCds=d.dCds,
                dMdp=self._to_policy_params(d.dMdp),
                dSdp=self._to_policy_params(d.dSdp),
                dCdp=self._to_policy_params(d.dCdp),
            ),
        )


def init_rbf_policy(
    rng: np.random.Generator,
    m0_aug: np.ndarray,
    s0_aug: np.ndarray,
    n_basis: int,
    F: int,
    log_ell: np.ndarray,
    target_std: float = 0.1,
) -> RBFPolicy:
    """PILCO's initial RBF policy (MATH.md "Published settings").

    Parameters
    ----------
    rng : numpy.random.Generator
    m0_aug : ndarray of shape (D,)
        Mean of the trig-augmented initial state distribution.
    s0_aug : ndarray of shape (D, D)
        Its covariance (positive semi-definite).
    n_basis : int
        Number of basis functions ``n_b``.
    F : int
        Number of outputs (controls).
    log_ell : ndarray of shape (D,)
        Log length scales.
    target_std : float
        Standard deviation of the initial weights.

    Returns
    -------
    RBFPolicy

    Steps
    -----
    1) centres drawn from ``N(m0_aug, s0_aug)``;
    2) weights ``target_std * N(0, 1)``.
    """
    m0_aug = np.asarray(m0_aug, dtype=float)
    # 1) centres
    centres = rng.multivariate_normal(m0_aug, np.asarray(s0_aug, dtype=float), size=n_basis)
    # 2) weights
    weights = target_std * rng.standard_normal((n_basis, F))
    return RBFPolicy(centres, weights, np.asarray(log_ell, dtype=float))
