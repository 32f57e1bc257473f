"""Shared checks for uncertainty-propagating blocks: finite differences and Monte Carlo.

Every block of :mod:`core` follows the contract of :mod:`core.moments`; these helpers check
that contract once, so each block's test only builds a random problem and calls them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from core.moments import Moments

__all__ = [
    "assert_psd",
    "fd_block",
    "fd_block_5pt",
    "fd_params",
    "fd_params_5pt",
    "max_rel_err",
    "mc_check",
    "random_gaussian",
    "sym_directions",
]


def random_gaussian(rng: np.random.Generator, D: int, scale: float = 0.3):
    """A random well-conditioned Gaussian: mean of shape (D,), covariance of shape (D, D)."""
    m = rng.normal(size=D)
    A = rng.normal(size=(D, D)) * scale
    s = A @ A.T + scale**2 * 0.5 * np.eye(D)
    return m, s


def sym_directions(D: int):
    """Yield (i, j, E) with E the symmetric unit direction (E_ij + E_ji) / 2 (E_ii if i == j)."""
    for i in range(D):
        for j in range(i, D):
            E = np.zeros((D, D))
            E[i, j] += 0.5
            E[j, i] += 0.5
            yield i, j, E


def max_rel_err(analytic: np.ndarray, numeric: np.ndarray, floor: float = 1e-6) -> float:
    """Largest relative error, with an absolute floor relative to the array's scale.

    The denominator is ``max(|numeric|, floor * max|numeric|, 1e-12)`` element-wise, so that
    entries that are analytically zero compare in absolute terms against the array's scale.
    """
    scale = max(np.max(np.abs(numeric)), 1e-12)
    den = np.maximum(np.abs(numeric), floor * scale)
    den = np.maximum(den, 1e-12)
    return float(np.max(np.abs(analytic - numeric) / den))


def _flat(mom: Moments) -> dict[str, np.ndarray]:
    return {"M": mom.M, "S": mom.S, "C": mom.C}


def fd_block(
    f: Callable[[np.ndarray, np.ndarray], Moments],
    m: np.ndarray,
    s: np.ndarray,
    d,
    h: float = 1e-6,
) -> dict[str, float]:
    """Compare a block's input derivatives with central finite differences.

    Parameters
    ----------
    f : callable (m, s) -> Moments
        The block without derivatives.
    m : ndarray of shape (D,)
    s : ndarray of shape (D, D)
    d : Derivatives
        The analytic derivatives at (m, s).
    h : float
        Step of the central differences.

    Returns
    -------
    dict
        Maximum relative error per derivative name (``dMdm``, ``dMds``, ...).
    """
    D = m.size
    base = _flat(f(m, s))
    num = {}
    for key, val in base.items():
        num[f"d{key}dm"] = np.zeros(val.shape + (D,))
        num[f"d{key}ds"] = np.zeros(val.shape + (D, D))
    for k in range(D):
        e = np.zeros(D)
        e[k] = h
        up, dn = _flat(f(m + e, s)), _flat(f(m - e, s))
        for key in base:
            num[f"d{key}dm"][..., k] = (up[key] - dn[key]) / (2 * h)
    for i, j, E in sym_directions(D):
        up, dn = _flat(f(m, s + h * E)), _flat(f(m, s - h * E))
        for key in base:
            g = (up[key] - dn[key]) / (2 * h)
            num[f"d{key}ds"][..., i, j] = g
            num[f"d{key}ds"][..., j, i] = g
    return {name: max_rel_err(getattr(d, name), val) for name, val in num.items()}


def fd_params(
    f: Callable[[np.ndarray], Moments], p: np.ndarray, d, h: float = 1e-6
) -> dict[str, float]:
    """Compare a block's parameter derivatives (dMdp, dSdp, dCdp) with central differences.

    ``f(p)`` evaluates the block (same input) with parameter vector ``p`` of shape (P,).
    """
    base = _flat(f(p))
    num = {f"d{k}dp": np.zeros(v.shape + (p.size,)) for k, v in base.items()}
    for k in range(p.size):
        e = np.zeros(p.size)
        e[k] = h
        up, dn = _flat(f(p + e)), _flat(f(p - e))
        for key in base:
            num[f"d{key}dp"][..., k] = (up[key] - dn[key]) / (2 * h)
    return {name: max_rel_err(getattr(d, name), val) for name, val in num.items()}


def mc_check(
    mom: Moments,
    m: np.ndarray,
    s: np.ndarray,
    g: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator,
    n: int = 100_000,
    extra_var: Callable[[np.ndarray], np.ndarray] | None = None,
    nsig: float = 3.0,
) -> None:
    """Assert M, S and C agree with a Monte-Carlo estimate within ``nsig`` standard errors.

    Parameters
    ----------
    mom : Moments
        Analytic moments at N(m, s).
    g : callable
        The exact function, vectorised: samples of shape (n, D) -> outputs of shape (n, E).
    extra_var : callable, optional
        Per-sample variance of independent output noise, (n, D) -> (n, E) (a GP's posterior
        variance); added to the diagonal of the sample covariance (docs/maths.md §verification).
    """
    x = rng.multivariate_normal(m, s, size=n)
    y = g(x)
    E = y.shape[1]
    yc = y - y.mean(0)
    xc = x - x.mean(0)
    # mean
    se_M = y.std(0) / np.sqrt(n)
    assert np.all(np.abs(mom.M - y.mean(0)) <= nsig * se_M + 1e-12), (mom.M, y.mean(0), se_M)
    # covariance (standard error of each product moment)
    prod = yc[:, :, None] * yc[:, None, :]
    S_mc = prod.mean(0)
    se_S = prod.std(0) / np.sqrt(n)
    if extra_var is not None:
        v = extra_var(x)
        S_mc = S_mc + np.diag(v.mean(0))
        se_S = se_S + np.diag(v.std(0) / np.sqrt(n))
    assert np.all(np.abs(mom.S - S_mc) <= nsig * se_S + 1e-12), (mom.S, S_mc, se_S)
    # input-output covariance, compared as cov[x, y] = s C
    cxy = xc[:, :, None] * yc[:, None, :]
    cov_mc = cxy.mean(0)
    se_c = cxy.std(0) / np.sqrt(n)
    assert np.all(np.abs(s @ mom.C - cov_mc) <= nsig * se_c + 1e-12), (s @ mom.C, cov_mc, se_c)
    assert mom.S.shape == (E, E)


def assert_psd(S: np.ndarray, tol: float = 1e-10) -> None:
    """Assert S is symmetric and positive semi-definite (up to ``tol`` relative)."""
    assert np.allclose(S, S.T, atol=tol * max(1.0, np.abs(S).max()))
    w = np.linalg.eigvalsh(0.5 * (S + S.T))
    assert w.min() >= -tol * max(1.0, np.abs(w).max()), w


def _d5(f: Callable[[float], dict[str, np.ndarray]], h: float) -> dict[str, np.ndarray]:
    """Five-point central difference ``f'(0)`` (error O(h^4)) of each array ``f(t)`` returns.

    Written as ``(8 (f(h) - f(-h)) - (f(2h) - f(-2h))) / (12 h)`` so that an array that does
    not depend on ``t`` gives exactly zero.
    """
    v = {t: f(t) for t in (2 * h, h, -h, -2 * h)}
    return {
        key: (8 * (v[h][key] - v[-h][key]) - (v[2 * h][key] - v[-2 * h][key])) / (12 * h)
        for key in v[h]
    }


def fd_block_5pt(
    f: Callable[[np.ndarray, np.ndarray], Moments],
    m: np.ndarray,
    s: np.ndarray,
    d,
    h: float = 3e-3,
) -> dict[str, float]:
    """Like :func:`fd_block`, with five-point central differences (truncation error O(h^4)).

    Plain central differences carry an O(h^2) truncation error that, for entries much smaller
    than the largest of their array, exceeds a 1e-6 relative tolerance at any step that still
    keeps round-off small; the five-point stencil meets it with ``h ~ 1e-3``.
    """
    D = m.size
    base = _flat(f(m, s))
    num = {}
    for key, val in base.items():
        num[f"d{key}dm"] = np.zeros(val.shape + (D,))
        num[f"d{key}ds"] = np.zeros(val.shape + (D, D))
    for k in range(D):
        e = np.zeros(D)
        e[k] = 1.0
        g = _d5(lambda t, e=e: _flat(f(m + t * e, s)), h)
        for key in base:
            num[f"d{key}dm"][..., k] = g[key]
    for i, j, E in sym_directions(D):
        g = _d5(lambda t, E=E: _flat(f(m, s + t * E)), h)
        for key in base:
            num[f"d{key}ds"][..., i, j] = g[key]
            num[f"d{key}ds"][..., j, i] = g[key]
    return {name: max_rel_err(getattr(d, name), val) for name, val in num.items()}


def fd_params_5pt(
    f: Callable[[np.ndarray], Moments], p: np.ndarray, d, h: float = 3e-3
) -> dict[str, float]:
    """Like :func:`fd_params`, with five-point central differences (see :func:`fd_block_5pt`)."""
    base = _flat(f(p))
    num = {f"d{k}dp": np.zeros(v.shape + (p.size,)) for k, v in base.items()}
    for k in range(p.size):
        e = np.zeros(p.size)
        e[k] = 1.0
        g = _d5(lambda t, e=e: _flat(f(p + t * e)), h)
        for key in base:
            num[f"d{key}dp"][..., k] = g[key]
    return {name: max_rel_err(getattr(d, name), val) for name, val in num.items()}
