"""Composing blocks: the chain rule in one place.

See docs/maths.md §long-term-prediction and §chaining-blocks.

One joint Gaussian ``N(m, s)`` is kept over a growing vector ``[x, sin/cos, u, ...]`` of
length N. A block (contract of :mod:`core.moments`) applied to the entries ``I`` of the joint
returns ``(M, S, C)`` with ``C = s_II^{-1} cov[v_I, y]``; since every entry of the joint is
jointly Gaussian with ``v_I`` (moment matching keeps it so), the covariance of any entry
``j`` with the block output is ``s[j, I] C``, and the block is appended as

    m <- [m; M],   s <- [[s, s[:, I] C], [(s[:, I] C)^T, S]].

Derivatives with respect to a global parameter vector ``p`` of length P (the policy's θ)
ride along in forward mode (:class:`Joint` ``dm``, ``ds``). With the block's input
derivatives in the symmetric convention of :mod:`core.moments` (a derivative with respect
to a covariance is a symmetric array ``G`` with ``dF = sum_ij G_ij ds_ij``), the chain rule
through a covariance is a plain contraction over both indices, because ``ds_II/dp_k`` is
itself symmetric:

    dM/dp = dMdm dm_I + dMds : ds_II (+ the block's own dMdp on its slice of p),

likewise for ``S`` and ``C``, and ``d(s[:, I] C)/dp = ds[:, I] C + s[:, I] dC``.

Contract of the arrays
----------------------
* ``Joint.m`` of shape (N,), ``Joint.s`` of shape (N, N), symmetric positive semi-definite.
* ``Joint.dm`` of shape (N, P): ``dm[i, k] = d m_i / d p_k``.
* ``Joint.ds`` of shape (N, N, P): ``ds[i, j, k] = d s_ij / d p_k``, symmetric in its first
  two axes (``ds[i, j] == ds[j, i]``). It is an ordinary derivative of the full matrix
  entries (no symmetric-convention factor is needed: a parameter is a scalar).
* ``dm`` and ``ds`` are both ``None`` (no derivatives carried) or both arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.moments import Block, Moments

__all__ = ["Joint", "append", "linear", "scalar_grad"]


@dataclass(frozen=True, eq=False)
class Joint:
    """A joint Gaussian over a growing vector and its derivatives w.r.t. parameters ``p``.

    Attributes
    ----------
    m : ndarray of shape (N,)
        Joint mean.
    s : ndarray of shape (N, N)
        Joint covariance (symmetric).
    dm : ndarray of shape (N, P) or None
        ``d m / d p``.
    ds : ndarray of shape (N, N, P) or None
        ``d s / d p``, symmetric in the first two axes.
    """

    m: np.ndarray
    s: np.ndarray
    dm: np.ndarray | None = None
    ds: np.ndarray | None = None

    def __post_init__(self) -> None:
        N = self.m.shape[0]
        if self.m.shape != (N,) or self.s.shape != (N, N):
            raise ValueError(f"Joint: m must be (N,), s (N, N); got {self.m.shape}, {self.s.shape}")
        if (self.dm is None) != (self.ds is None):
            raise ValueError("Joint: dm and ds must both be given or both be None")
        if self.dm is not None:
            P = self.dm.shape[-1]
            if self.dm.shape != (N, P) or self.ds.shape != (N, N, P):
                raise ValueError(
                    f"Joint: dm must be ({N}, P), ds ({N}, {N}, P); "
                    f"got {self.dm.shape}, {self.ds.shape}"
                )

    @property
    def N(self) -> int:
        """Length of the joint vector."""
        return self.m.shape[0]

    @property
    def P(self) -> int | None:
        """Number of parameters carried, or None without derivatives."""
        return None if self.dm is None else self.dm.shape[1]

    @classmethod
    def start(cls, m0: np.ndarray, s0: np.ndarray, P: int | None = None) -> Joint:
        """Initial joint: ``N(m0, s0)``, independent of the parameters.

        Parameters
        ----------
        m0 : ndarray of shape (N,)
        s0 : ndarray of shape (N, N)
        P : int, optional
            Number of parameters; with it ``dm`` (N, P) and ``ds`` (N, N, P) are zero arrays,
            without it no derivatives are carried.
        """
        m0 = np.array(m0, dtype=float).reshape(-1)
        s0 = np.array(s0, dtype=float)
        N = m0.size
        if P is None:
            return cls(m0, s0)
        return cls(m0, s0, np.zeros((N, P)), np.zeros((N, N, P)))


def _contract(G: np.ndarray, dx: np.ndarray, nin: int) -> np.ndarray:
    """Contract the last ``nin`` axes of ``G`` with the first ``nin`` axes of ``dx``.

    ``G`` of shape (*A, *K) and ``dx`` of shape (*K, *B) with ``len(K) = nin`` give
    (*A, *B), as one matrix product.
    """
    k = int(np.prod(dx.shape[:nin]))
    out = G.reshape(-1, k) @ dx.reshape(k, -1)
    return out.reshape(G.shape[: G.ndim - nin] + dx.shape[nin:])


def append(
    joint: Joint,
    block: Block,
    idx,
    *,
    grad: bool = False,
    param_slice: slice | np.ndarray | None = None,
) -> tuple[Joint, Moments]:
    """Apply ``block`` to the entries ``idx`` of the joint and append its outputs.

    docs/maths.md §chaining-blocks.

    Parameters
    ----------
    joint : Joint
        Joint over N entries; with ``grad`` it must carry derivatives (P parameters).
    block : Block
        Block with D inputs and E outputs (contract of :mod:`core.moments`).
    idx : array_like of int, of shape (D,)
        Entries of the joint the block reads, in the block's input order.
    grad : bool
        Propagate ``dm``, ``ds`` (the block is called with ``grad=True``). Without it the
        returned joint carries no derivatives.
    param_slice : slice or array of int, optional
        Where the block's own ``n_params`` parameters sit in the global ``p``; the block's
        ``dMdp``, ``dSdp``, ``dCdp`` are added there. ``None``: the block's parameters (if
        any) are constants, not part of ``p``.

    Returns
    -------
    joint : Joint
        Joint over N + E entries ``[old; y]``.
    moments : Moments
        The block's output at ``(m_I, s_II)`` (with its derivatives when ``grad``).

    Steps
    -----
    1) call the block on ``(m[idx], s[idx, idx])``;
    2) cross-covariance ``X = s[:, idx] C`` (N, E) and the enlarged ``m``, ``s``;
    3) (grad) ``dM``, ``dS``, ``dC`` by contraction of the block's input derivatives with
       ``dm_I``, ``ds_II`` (+ its parameter derivatives on ``param_slice``);
       ``dX = ds[:, idx] C + s[:, idx] dC``; ``dS`` symmetrised in its output axes;
    4) the enlarged ``dm``, ``ds``.
    """
    idx = np.asarray(idx, dtype=int).reshape(-1)
    if grad and joint.dm is None:
        raise ValueError("append(grad=True) needs a Joint that carries derivatives (Joint.start P)")
    # 1) the block on the selected marginal
    s_I = joint.s[:, idx]  # (N, D)
    mom = block(joint.m[idx], s_I[idx], grad=grad)
    M, S, C = mom.M, mom.S, mom.C
    N, E = joint.N, M.size
    # 2) enlarged moments
    X = s_I @ C
    m_new = np.concatenate([joint.m, M])
    s_new = np.empty((N + E, N + E))
    s_new[:N, :N] = joint.s
    s_new[:N, N:] = X
    s_new[N:, :N] = X.T
    s_new[N:, N:] = 0.5 * (S + S.T)
    if not grad:
        return Joint(m_new, s_new), mom
    # 3) chain rule
    d = mom.d
    dm_I = joint.dm[idx]  # (D, P)
    ds_I = joint.ds[:, idx]  # (N, D, P)
    ds_II = ds_I[idx]  # (D, D, P)
    dM = d.dMdm @ dm_I + _contract(d.dMds, ds_II, 2)
    dS = _contract(d.dSdm, dm_I, 1) + _contract(d.dSds, ds_II, 2)
    dC = _contract(d.dCdm, dm_I, 1) + _contract(d.dCds, ds_II, 2)
    if param_slice is not None:
        P = joint.P
        n_p = np.arange(P)[param_slice].size
        if n_p != block.n_params or d.dMdp is None:
            raise ValueError(
                f"append: param_slice selects {n_p} of {P} parameters but the block has "
                f"{block.n_params} (and must return parameter derivatives)"
            )
        dM[:, param_slice] += d.dMdp
        dS[:, :, param_slice] += d.dSdp
        dC[:, :, param_slice] += d.dCdp
    dS = 0.5 * (dS + dS.transpose(1, 0, 2))
    dX = np.matmul(ds_I.transpose(0, 2, 1), C).transpose(0, 2, 1) + _contract(s_I, dC, 1)
    # 4) enlarged derivatives
    P = joint.P
    dm_new = np.concatenate([joint.dm, dM])
    ds_new = np.empty((N + E, N + E, P))
    ds_new[:N, :N] = joint.ds
    ds_new[:N, N:] = dX
    ds_new[N:, :N] = dX.transpose(1, 0, 2)
    ds_new[N:, N:] = dS
    return Joint(m_new, s_new, dm_new, ds_new), mom


def linear(joint: Joint, A: np.ndarray, b: np.ndarray | None = None) -> Joint:
    """Map the joint through the affine map ``x' = A x + b`` (e.g. ``x_{t+1} = x_t + Delta``).

    Parameters
    ----------
    joint : Joint
        Joint over N entries.
    A : ndarray of shape (K, N)
    b : ndarray of shape (K,), optional
        Constant offset (independent of ``p``).

    Returns
    -------
    Joint
        Over K entries: ``m' = A m + b``, ``s' = A s A^T``, ``dm' = A dm``,
        ``ds'[:, :, k] = A ds[:, :, k] A^T``; derivatives carried iff ``joint`` carries them.

    Steps
    -----
    1) mean and covariance (symmetrised);
    2) derivatives, one matrix product per side over all parameters.
    """
    A = np.asarray(A, dtype=float)
    K = A.shape[0]
    if A.shape != (K, joint.N):
        raise ValueError(f"linear: A must be of shape (K, {joint.N}), got {A.shape}")
    # 1) moments
    m_new = A @ joint.m
    if b is not None:
        m_new = m_new + np.asarray(b, dtype=float)
    s_new = A @ joint.s @ A.T
    s_new = 0.5 * (s_new + s_new.T)
    if joint.dm is None:
        return Joint(m_new, s_new)
    # 2) derivatives: (A ds) then (. A^T) over the second axis
    AdS = _contract(A, joint.ds, 1)  # (K, N, P)
    ds_new = np.matmul(AdS.transpose(0, 2, 1), A.T).transpose(0, 2, 1)  # (K, K, P)
    ds_new = 0.5 * (ds_new + ds_new.transpose(1, 0, 2))
    return Joint(m_new, s_new, A @ joint.dm, ds_new)


def scalar_grad(joint: Joint, idx, g_m: np.ndarray, g_s: np.ndarray) -> np.ndarray:
    """Chain a scalar function of the marginal moments ``F(m_I, s_II)`` to the parameters.

    For a quantity that is a function of the moments of the entries ``idx`` rather than a
    random output (the risk of :mod:`core.safety`), the chain rule of :func:`append` reduces
    to ``dF/dp = g_m^T dm_I + g_s : ds_II`` with ``g_s`` in the symmetric convention of
    :mod:`core.moments`.

    Parameters
    ----------
    joint : Joint
        Carrying derivatives (P parameters).
    idx : array_like of int, of shape (D,)
    g_m : ndarray of shape (D,)
        ``dF/dm_I``.
    g_s : ndarray of shape (D, D)
        ``dF/ds_II``, symmetric.

    Returns
    -------
    ndarray of shape (P,)
    """
    idx = np.asarray(idx, dtype=int).reshape(-1)
    if joint.dm is None:
        raise ValueError("scalar_grad needs a Joint that carries derivatives (Joint.start P)")
    ds_II = joint.ds[np.ix_(idx, idx)]
    return np.asarray(g_m, float) @ joint.dm[idx] + _contract(np.asarray(g_s, float), ds_II, 2)
