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

:func:`append` is the two halves :func:`grow` (the moments) and :func:`chain_append` (the
derivatives). Likewise :func:`linear` and :func:`chain_linear`.

Reverse mode
------------
:func:`vjp_append` and :func:`vjp_linear` run the same chain rule backwards (docs/maths.md
§reverse-mode-gradient): given the adjoints ``gm`` (N, R), ``gs`` (N, N, R) of R scalar
functions ``F_r`` of the enlarged joint (``dF_r = gm[:, r] . dm + gs[:, :, r] : ds`` for every
symmetric ``ds``, ``gs`` symmetric in its first two axes: the convention of
:mod:`core.moments` once more), they return those of the joint before the block or the map,
and add the block's own parameter derivatives to ``gp`` (P, R). Over a whole horizon this
costs a few block-sized contractions per block instead of forward mode's O(N² P), at the
price of keeping each step's block derivatives until the backward sweep
(:func:`core.propagate.predict_trajectory` does this).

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

import math
from dataclasses import dataclass

import numpy as np

from core.moments import Block, Moments

__all__ = [
    "Joint",
    "append",
    "chain_append",
    "chain_linear",
    "chain_scalar",
    "grow",
    "linear",
    "scalar_grad",
    "vjp_append",
    "vjp_linear",
]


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
    k = math.prod(dx.shape[:nin])
    out = G.reshape(-1, k) @ dx.reshape(k, -1)
    return out.reshape(G.shape[: G.ndim - nin] + dx.shape[nin:])


def grow(
    m: np.ndarray, s: np.ndarray, block: Block, idx, *, grad: bool = False
) -> tuple[np.ndarray, np.ndarray, Moments, np.ndarray]:
    """The value half of :func:`append`: the moments of the enlarged joint, no derivatives.

    Parameters
    ----------
    m : ndarray of shape (N,)
    s : ndarray of shape (N, N)
        The joint's moments.
    block : Block
    idx : array_like of int, of shape (D,)
    grad : bool
        Call the block with ``grad=True`` (its derivatives feed :func:`chain_append`).

    Returns
    -------
    m_new : ndarray of shape (N + E,)
    s_new : ndarray of shape (N + E, N + E)
    moments : Moments
        The block's output at ``(m_I, s_II)``.
    s_I : ndarray of shape (N, D)
        ``s[:, idx]`` (what :func:`chain_append` needs of the old joint).

    Steps
    -----
    1) call the block on ``(m[idx], s[idx, idx])``;
    2) cross-covariance ``X = s[:, idx] C`` (N, E) and the enlarged ``m``, ``s``.
    """
    idx = np.asarray(idx, dtype=int).reshape(-1)
    # 1) the block on the selected marginal
    s_I = s[:, idx]  # (N, D)
    mom = block(m[idx], s_I[idx], grad=grad)
    M, S, C = mom.M, mom.S, mom.C
    N, E = m.shape[0], M.size
    # 2) enlarged moments
    X = s_I @ C
    m_new = np.concatenate([m, M])
    s_new = np.empty((N + E, N + E))
    s_new[:N, :N] = s
    s_new[:N, N:] = X
    s_new[N:, :N] = X.T
    s_new[N:, N:] = 0.5 * (S + S.T)
    return m_new, s_new, mom, s_I


def _global_params(mom: Moments, n_params: int, P: int, param_slice, who: str) -> np.ndarray:
    """The global indices of a block's ``n_params`` parameters (``np.arange(P)[param_slice]``).

    Raises
    ------
    ValueError
        The block returns no parameter derivatives, or ``param_slice`` selects a number of
        parameters other than ``n_params``.
    """
    if mom.d.dMdp is None:
        raise ValueError(
            f"{who}: param_slice given but the block (n_params = {n_params}) returns no "
            "parameter derivatives"
        )
    glob = np.arange(P)[param_slice]
    if glob.size != n_params:
        raise ValueError(
            f"{who}: param_slice selects {glob.size} of {P} parameters but the block has {n_params}"
        )
    return glob


def chain_append(
    dm: np.ndarray,
    ds: np.ndarray,
    idx,
    s_I: np.ndarray,
    mom: Moments,
    *,
    n_params: int = 0,
    param_slice: slice | np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The derivative half of :func:`append` (forward mode).

    Parameters
    ----------
    dm : ndarray of shape (N, P)
    ds : ndarray of shape (N, N, P)
        The joint's derivatives with respect to the P global parameters.
    idx : array_like of int, of shape (D,)
    s_I : ndarray of shape (N, D)
        ``s[:, idx]`` of the old joint (:func:`grow`).
    mom : Moments
        The block's output with its derivatives (:func:`grow` with ``grad=True``).
    n_params : int
        The block's ``n_params`` (checked against ``param_slice``).
    param_slice : slice or array of int, optional
        Where the block's own parameters sit in the global ``p`` (see :func:`append`).

    Returns
    -------
    dm_new : ndarray of shape (N + E, P)
    ds_new : ndarray of shape (N + E, N + E, P)

    Steps
    -----
    1) ``dM``, ``dS``, ``dC`` by contraction of the block's input derivatives with
       ``dm_I``, ``ds_II`` (+ its parameter derivatives on the columns of ``param_slice``);
       ``dX = ds[:, idx] C + s[:, idx] dC``; ``dS`` symmetrised;
    2) the enlarged ``dm``, ``ds``.
    """
    idx = np.asarray(idx, dtype=int).reshape(-1)
    N, K = dm.shape
    d, C = mom.d, mom.C
    E = mom.M.size
    # 1) chain rule
    dm_I = dm[idx]  # (D, K)
    ds_I = ds[:, idx]  # (N, D, K)
    ds_II = ds_I[idx]  # (D, D, K)
    dM = d.dMdm @ dm_I + _contract(d.dMds, ds_II, 2)
    dS = _contract(d.dSdm, dm_I, 1) + _contract(d.dSds, ds_II, 2)
    dC = _contract(d.dCdm, dm_I, 1) + _contract(d.dCds, ds_II, 2)
    if param_slice is not None:
        k = _global_params(mom, n_params, K, param_slice, "append")
        dM[:, k] += d.dMdp
        dS[:, :, k] += d.dSdp
        dC[:, :, k] += d.dCdp
    dS = 0.5 * (dS + dS.transpose(1, 0, 2))
    dX = np.matmul(ds_I.transpose(0, 2, 1), C).transpose(0, 2, 1) + _contract(s_I, dC, 1)
    # 2) enlarged derivatives
    dm_new = np.concatenate([dm, dM])
    ds_new = np.empty((N + E, N + E, K))
    ds_new[:N, :N] = ds
    ds_new[:N, N:] = dX
    ds_new[N:, :N] = dX.transpose(1, 0, 2)
    ds_new[N:, N:] = dS
    return dm_new, ds_new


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
    1) the enlarged moments (:func:`grow`);
    2) (grad) the enlarged ``dm``, ``ds`` (:func:`chain_append` on all columns).
    """
    if grad and joint.dm is None:
        raise ValueError("append(grad=True) needs a Joint that carries derivatives (Joint.start P)")
    # 1) moments
    m_new, s_new, mom, s_I = grow(joint.m, joint.s, block, idx, grad=grad)
    if not grad:
        return Joint(m_new, s_new), mom
    # 2) derivatives
    dm_new, ds_new = chain_append(
        joint.dm, joint.ds, idx, s_I, mom, n_params=block.n_params, param_slice=param_slice
    )
    return Joint(m_new, s_new, dm_new, ds_new), mom


def chain_linear(dm: np.ndarray, ds: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The derivative half of :func:`linear`: ``A dm`` and ``A ds[:, :, k] A^T`` per column.

    Parameters
    ----------
    dm : ndarray of shape (N, K)
    ds : ndarray of shape (N, N, K)
    A : ndarray of shape (L, N)

    Returns
    -------
    dm_new : ndarray of shape (L, K)
    ds_new : ndarray of shape (L, L, K), symmetrised
    """
    AdS = _contract(A, ds, 1)  # (L, N, K)
    ds_new = np.matmul(AdS.transpose(0, 2, 1), A.T).transpose(0, 2, 1)  # (L, L, K)
    ds_new = 0.5 * (ds_new + ds_new.transpose(1, 0, 2))
    return A @ dm, ds_new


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
    2) derivatives, one matrix product per side over all parameters (:func:`chain_linear`).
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
    # 2) derivatives
    dm_new, ds_new = chain_linear(joint.dm, joint.ds, A)
    return Joint(m_new, s_new, dm_new, ds_new)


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
    if joint.dm is None:
        raise ValueError("scalar_grad needs a Joint that carries derivatives (Joint.start P)")
    return chain_scalar(joint.dm, joint.ds, idx, g_m, g_s)


def chain_scalar(
    dm: np.ndarray, ds: np.ndarray, idx, g_m: np.ndarray, g_s: np.ndarray
) -> np.ndarray:
    """The derivative half of :func:`scalar_grad`: ``g_m^T dm_I + g_s : ds_II`` per column.

    Parameters
    ----------
    dm : ndarray of shape (N, K)
    ds : ndarray of shape (N, N, K)
    idx : array_like of int, of shape (D,)
    g_m : ndarray of shape (D,)
    g_s : ndarray of shape (D, D)
        Symmetric.

    Returns
    -------
    ndarray of shape (K,)
    """
    idx = np.asarray(idx, dtype=int).reshape(-1)
    g_s = np.asarray(g_s, float)
    k = g_s.size  # g_s : ds_II as one matrix-vector product over the (i, j) pairs
    return np.asarray(g_m, float) @ dm[idx] + g_s.reshape(k) @ ds[np.ix_(idx, idx)].reshape(k, -1)


def vjp_append(
    gm: np.ndarray,
    gs: np.ndarray,
    idx,
    s_I: np.ndarray,
    mom: Moments,
    *,
    n_params: int = 0,
    param_slice: slice | np.ndarray | None = None,
    gp: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reverse mode of :func:`append`: the adjoints of the joint before the block.

    docs/maths.md §reverse-mode-gradient.

    Parameters
    ----------
    gm : ndarray of shape (N + E, R)
    gs : ndarray of shape (N + E, N + E, R)
        Adjoints of R scalar functions with respect to the enlarged joint's mean and
        covariance, ``gs`` symmetric in its first two axes (module docstring).
    idx : array_like of int, of shape (D,)
        Entries the block read (no repeats).
    s_I : ndarray of shape (N, D)
        ``s[:, idx]`` of the joint before the block (:func:`grow`).
    mom : Moments
        The block's output with its derivatives (:func:`grow` with ``grad=True``).
    n_params : int
        The block's ``n_params`` (checked against ``param_slice``).
    param_slice : slice or array of int, optional
        Where the block's own parameters sit in the global ``p``; their adjoints are added
        to ``gp`` there. ``None``: the block's parameters are constants.
    gp : ndarray of shape (P, R), optional
        Adjoints of the global parameters, updated in place (needed with ``param_slice``).

    Returns
    -------
    gm_old : ndarray of shape (N, R)
    gs_old : ndarray of shape (N, N, R)

    Steps
    -----
    1) split the adjoints: the old joint's, ``gM``, ``gS`` and ``gX = 2 gs[:N, N:]`` of the
       cross-covariance ``X = s[:, idx] C`` (both off-diagonal blocks hold it);
    2) through ``X``: ``gC = s_I^T gX`` and ``gX C^T`` onto the columns ``idx`` of the old
       covariance (symmetrised);
    3) through the block: ``gM``, ``gS``, ``gC`` contracted with its input derivatives onto
       ``(m_I, s_II)``, and with its parameter derivatives onto ``gp[param_slice]``.
    """
    idx = np.asarray(idx, dtype=int).reshape(-1)
    d, C = mom.d, mom.C
    E = mom.M.size
    N, D = s_I.shape
    R = gm.shape[1]
    # 1) split
    gm_old = gm[:N].copy()
    gs_old = gs[:N, :N].copy()
    gM = gm[N:]  # (E, R)
    gS = gs[N:, N:]  # (E, E, R)
    gX = 2.0 * gs[:N, N:]  # (N, E, R)
    # 2) X = s_I C
    Y = np.matmul(gX.transpose(2, 0, 1), C.T).transpose(1, 2, 0)  # (N, D, R): gX C^T
    gs_old[:, idx] += 0.5 * Y
    gs_old[idx, :] += 0.5 * Y.transpose(1, 0, 2)
    gC = _contract(s_I.T, gX, 1)  # (D, E, R)
    # 3) the block's input and parameter derivatives
    gS2, gC2 = gS.reshape(E * E, R), gC.reshape(D * E, R)
    gm_I = d.dMdm.T @ gM + d.dSdm.reshape(E * E, D).T @ gS2 + d.dCdm.reshape(D * E, D).T @ gC2
    gs_II = (
        d.dMds.reshape(E, D * D).T @ gM
        + d.dSds.reshape(E * E, D * D).T @ gS2
        + d.dCds.reshape(D * E, D * D).T @ gC2
    ).reshape(D, D, R)
    gm_old[idx] += gm_I
    gs_old[np.ix_(idx, idx)] += gs_II
    if param_slice is not None:
        if gp is None:
            raise ValueError("vjp_append: param_slice needs gp, the parameters' adjoints")
        glob = _global_params(mom, n_params, gp.shape[0], param_slice, "vjp_append")
        gp[glob] += (
            d.dMdp.T @ gM
            + d.dSdp.reshape(E * E, n_params).T @ gS2
            + d.dCdp.reshape(D * E, n_params).T @ gC2
        )
    return gm_old, gs_old


def vjp_linear(gm: np.ndarray, gs: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reverse mode of :func:`linear`: ``A^T gm`` and ``A^T gs[:, :, r] A`` per function.

    docs/maths.md §reverse-mode-gradient.

    Parameters
    ----------
    gm : ndarray of shape (L, R)
    gs : ndarray of shape (L, L, R)
        Adjoints with respect to the mapped joint (symmetric in the first two axes).
    A : ndarray of shape (L, N)

    Returns
    -------
    gm_old : ndarray of shape (N, R)
    gs_old : ndarray of shape (N, N, R), symmetrised
    """
    AtG = _contract(A.T, gs, 1)  # (N, L, R)
    gs_old = np.matmul(AtG.transpose(2, 0, 1), A).transpose(1, 2, 0)  # (N, N, R)
    gs_old = 0.5 * (gs_old + gs_old.transpose(1, 0, 2))
    return A.T @ gm, gs_old
