"""Tests of core.kernels: SE-kernel expectations under a Gaussian input.

See docs/maths.md §moment-matching, §separable-evaluation.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.kernels import se_kernel, se_moments
from tests.blockcheck import (
    assert_psd,
    fd_block_5pt,
    fd_params_5pt,
    mc_check,
    random_gaussian,
)

TOL = 1e-6


def _kern(x: np.ndarray, X: np.ndarray, log_ell: np.ndarray, sf2: float) -> np.ndarray:
    """SE kernel k(x_r, X_i) written out by broadcasting (independent of core.kernels)."""
    d = (x[:, None, :] - X[None, :, :]) / np.exp(log_ell)
    return sf2 * np.exp(-0.5 * (d * d).sum(-1))


def _problem(rng: np.random.Generator, n: int, D: int, E: int, sn2: float = 0.05):
    """A random GP-like problem: inputs, weights beta = iK y, iK of the noisy Gram matrix."""
    X = rng.normal(size=(n, D))
    log_ell = np.log(rng.uniform(0.8, 1.6, size=(E, D)))
    sf2 = rng.uniform(0.5, 1.5, size=E)
    iK = np.stack(
        [np.linalg.inv(_kern(X, X, log_ell[a], sf2[a]) + sn2 * np.eye(n)) for a in range(E)]
    )
    Y = rng.normal(size=(E, n))
    beta = np.einsum("eij,ej->ei", iK, Y)
    m, s = random_gaussian(rng, D, scale=0.4)
    m = 0.5 * m
    return X, beta, log_ell, sf2, iK, m, s


def _gp_mean_var(x, X, beta, log_ell, sf2, iK):
    """GP posterior mean and latent variance at deterministic inputs x (N, D) -> (N, E) each."""
    means, vars_ = [], []
    for a in range(beta.shape[0]):
        k = _kern(x, X, log_ell[a], sf2[a])  # (N, n)
        means.append(k @ beta[a])
        vars_.append(sf2[a] - np.einsum("ri,ij,rj->r", k, iK[a], k))
    return np.stack(means, 1), np.stack(vars_, 1)


def _reference(X, beta, log_ell, sf2, m, s, iK=None):
    """M, S, C straight from the formulas (n x n x D arrays; small problems only).

    See docs/maths.md §moment-matching.
    """
    n, D = X.shape
    E = beta.shape[0]
    nu = X - m
    Lam = [np.diag(np.exp(2 * log_ell[a])) for a in range(E)]
    M = np.zeros(E)
    C = np.zeros((D, E))
    for a in range(E):
        Pa = np.linalg.inv(s + Lam[a])
        r = (
            sf2[a]
            / np.sqrt(np.linalg.det(s @ np.linalg.inv(Lam[a]) + np.eye(D)))
            * np.exp(-0.5 * np.einsum("ni,ij,nj->n", nu, Pa, nu))
        )
        M[a] = beta[a] @ r
        C[:, a] = np.linalg.solve(s, s @ Pa @ (nu.T @ (beta[a] * r)))
    S = np.zeros((E, E))
    for a in range(E):
        for b in range(E):
            iLa, iLb = np.linalg.inv(Lam[a]), np.linalg.inv(Lam[b])
            R = s @ (iLa + iLb) + np.eye(D)
            ka = sf2[a] * np.exp(-0.5 * np.einsum("ni,ij,nj->n", nu, iLa, nu))
            kb = sf2[b] * np.exp(-0.5 * np.einsum("ni,ij,nj->n", nu, iLb, nu))
            z = (nu @ iLa)[:, None, :] + (nu @ iLb)[None, :, :]  # (n, n, D)
            RS = np.linalg.solve(R, s)
            Q = (
                ka[:, None]
                * kb[None, :]
                / np.sqrt(np.linalg.det(R))
                * np.exp(0.5 * np.einsum("ijk,kl,ijl->ij", z, RS, z))
            )
            S[a, b] = beta[a] @ Q @ beta[b] - M[a] * M[b]
            if iK is not None and a == b:
                S[a, a] += sf2[a] - np.trace(iK[a] @ Q)
    return M, S, C


CASES = [  # (n, D, E, seed)
    (15, 3, 2, 0),
    (15, 3, 1, 1),
    (12, 1, 2, 2),
    (10, 1, 1, 3),
    (9, 2, 3, 4),
]


@pytest.mark.parametrize("with_iK", [False, True])
@pytest.mark.parametrize("n, D, E, seed", CASES)
def test_input_derivatives_fd(n, D, E, seed, with_iK):
    rng = np.random.default_rng(seed)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, n, D, E)
    iK = iK if with_iK else None
    mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, grad=True)
    assert mom.d.dMdp is None
    err = fd_block_5pt(lambda a, b: se_moments(X, beta, log_ell, sf2, a, b, iK=iK), m, s, mom.d)
    assert max(err.values()) <= TOL, err
    for G in (mom.d.dMds, mom.d.dSds, mom.d.dCds):  # symmetric convention
        np.testing.assert_allclose(G, np.swapaxes(G, -1, -2), rtol=0, atol=1e-13)


@pytest.mark.parametrize("with_iK", [False, True])
@pytest.mark.parametrize("n, D, E, seed", CASES)
def test_param_derivatives_fd(n, D, E, seed, with_iK):
    """p = concat(X.ravel(), beta.ravel(), log_ell.ravel()); iK is held fixed."""
    rng = np.random.default_rng(100 + seed)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, n, D, E)
    iK = iK if with_iK else None
    mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, param_grad=True)
    P = n * D + E * n + E * D
    assert mom.d.dMdp.shape == (E, P)
    assert mom.d.dSdp.shape == (E, E, P)
    assert mom.d.dCdp.shape == (D, E, P)

    def f(p):
        Xp = p[: n * D].reshape(n, D)
        bp = p[n * D : n * D + E * n].reshape(E, n)
        lp = p[n * D + E * n :].reshape(E, D)
        return se_moments(Xp, bp, lp, sf2, m, s, iK=iK)

    p = np.concatenate([X.ravel(), beta.ravel(), log_ell.ravel()])
    err = fd_params_5pt(f, p, mom.d)
    assert max(err.values()) <= TOL, err
    # the input derivatives of the param_grad call are those of the grad call (up to the
    # rounding of W^T 1, computed by a different product there)
    ref = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, grad=True).d
    for name in ("dMdm", "dMds", "dSdm", "dSds", "dCdm", "dCds"):
        a, b = getattr(mom.d, name), getattr(ref, name)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())


@pytest.mark.parametrize("with_iK", [False, True])
@pytest.mark.parametrize("n, D, E, seed", CASES)
def test_matches_direct_formulas(n, D, E, seed, with_iK):
    """The separable log-space evaluation equals the moment-matching formulas written naively.

    See docs/maths.md §moment-matching and §separable-evaluation.
    """
    rng = np.random.default_rng(200 + seed)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, n, D, E)
    iK = iK if with_iK else None
    M, S, C = _reference(X, beta, log_ell, sf2, m, s, iK)
    for kw in ({}, {"grad": True}, {"param_grad": True}):
        mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, **kw)
        np.testing.assert_allclose(mom.M, M, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(mom.S, S, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(mom.C, C, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("n, D, E, seed", [(15, 3, 2, 10), (12, 1, 1, 11), (10, 2, 3, 12)])
def test_gp_moments_mc(n, D, E, seed):
    """With iK: M ≈ mean m(q), S ≈ cov m(q) + diag(mean v(q)), s C ≈ cov[q, m(q)]."""
    rng = np.random.default_rng(seed)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, n, D, E)
    mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK)
    assert_psd(mom.S)

    def mean(x):
        return _gp_mean_var(x, X, beta, log_ell, sf2, iK)[0]

    def var(x):
        return _gp_mean_var(x, X, beta, log_ell, sf2, iK)[1]

    mc_check(mom, m, s, mean, rng, n=100_000, extra_var=var)


@pytest.mark.parametrize("n, D, E, seed", [(15, 3, 2, 20), (8, 1, 2, 21)])
def test_function_moments_mc(n, D, E, seed):
    """Without iK: the moments of the deterministic function sum_i beta_ai k_a(x_i, .)."""
    rng = np.random.default_rng(seed)
    X, beta, log_ell, sf2, _, m, s = _problem(rng, n, D, E)
    mom = se_moments(X, beta, log_ell, sf2, m, s)
    assert_psd(mom.S)

    def f(x):
        return np.stack([_kern(x, X, log_ell[a], sf2[a]) @ beta[a] for a in range(E)], 1)

    mc_check(mom, m, s, f, rng, n=100_000)


@pytest.mark.parametrize("seed", range(5))
def test_covariance_symmetric_psd(seed):
    rng = np.random.default_rng(300 + seed)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, 20, 4, 4)
    s = 3.0 * s  # wide input: strong correlations between the outputs
    for K in (None, iK):
        mom = se_moments(X, beta, log_ell, sf2, m, s, iK=K)
        np.testing.assert_array_equal(mom.S, mom.S.T)
        assert_psd(mom.S)


def test_singular_input_covariance():
    """A rank-deficient s (e.g. an input that is a deterministic function of another): s is
    never inverted, the derivatives still match finite differences and the moments Monte
    Carlo."""
    rng = np.random.default_rng(30)
    n, D, E = 12, 3, 2
    X, beta, log_ell, sf2, iK, m, _ = _problem(rng, n, D, E)
    v = rng.normal(size=(D, 2)) * 0.5
    s = v @ v.T  # rank 2
    mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, param_grad=True)
    err = fd_block_5pt(lambda a, b: se_moments(X, beta, log_ell, sf2, a, b, iK=iK), m, s, mom.d)
    assert max(err.values()) <= TOL, err
    assert_psd(mom.S)

    def mean(x):
        return _gp_mean_var(x, X, beta, log_ell, sf2, iK)[0]

    def var(x):
        return _gp_mean_var(x, X, beta, log_ell, sf2, iK)[1]

    mc_check(mom, m, s, mean, rng, n=100_000, extra_var=var)


def test_deterministic_input_limit():
    """s = 0: M = f(m), C = df/dm, S = 0 without iK and diag(v(m)) with iK (GP at a point)."""
    rng = np.random.default_rng(7)
    n, D, E = 12, 3, 2
    X, beta, log_ell, sf2, iK, m, _ = _problem(rng, n, D, E)
    s = np.zeros((D, D))
    mean, var = _gp_mean_var(m[None], X, beta, log_ell, sf2, iK)
    grad_f = np.stack(
        [
            ((X - m) * np.exp(-2 * log_ell[a])).T
            @ (beta[a] * _kern(m[None], X, log_ell[a], sf2[a])[0])
            for a in range(E)
        ],
        1,
    )
    mom = se_moments(X, beta, log_ell, sf2, m, s)
    np.testing.assert_allclose(mom.M, mean[0], rtol=1e-12)
    np.testing.assert_allclose(mom.S, 0.0, atol=1e-12)
    np.testing.assert_allclose(mom.C, grad_f, rtol=1e-11, atol=1e-13)
    mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK)
    np.testing.assert_allclose(mom.S, np.diag(var[0]), rtol=1e-8, atol=1e-12)


def test_far_from_data_is_finite():
    """Far from every training input: M -> 0, S -> diag(alpha^2) with iK, no overflow."""
    rng = np.random.default_rng(8)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, 15, 3, 2)
    m = m + 60.0
    mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, param_grad=True)
    for a in (mom.M, mom.S, mom.C, mom.d.dSds, mom.d.dSdp, mom.d.dCdp):
        assert np.all(np.isfinite(a))
    np.testing.assert_allclose(mom.M, 0.0, atol=1e-300)
    np.testing.assert_allclose(mom.S, np.diag(sf2), rtol=1e-14)


def test_se_kernel_matches_broadcast_formula():
    rng = np.random.default_rng(9)
    x, X = rng.normal(size=(7, 4)), rng.normal(size=(5, 4))
    log_ell = rng.normal(size=4) * 0.3
    np.testing.assert_allclose(se_kernel(x, X, log_ell, 1.7), _kern(x, X, log_ell, 1.7), rtol=1e-12)


def test_shape_errors():
    rng = np.random.default_rng(10)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, 6, 2, 2)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        se_moments(X, beta[:, :-1], log_ell, sf2, m, s)
    with pytest.raises(ValueError, match="do not match"):
        se_moments(X, beta, log_ell, sf2, np.zeros(3), s)
    with pytest.raises(ValueError, match="iK"):
        se_moments(X, beta, log_ell, sf2, m, s, iK=iK[:1])


@pytest.mark.parametrize("kw", [{"grad": True}, {"param_grad": True}])
def test_the_moments_with_derivatives_are_those_without_bit_for_bit(kw):
    # J alone takes the same products as J with derivatives (what GPBlock and the policy
    # ask), so M, S and C agree exactly, not to a tolerance
    rng = np.random.default_rng(11)
    X, beta, log_ell, sf2, iK, m, s = _problem(rng, 30, 5, 3)
    for K in (iK, None):
        a = se_moments(X, beta, log_ell, sf2, m, s, iK=K, **kw)
        plain = se_moments(X, beta, log_ell, sf2, m, s, iK=K)
        for name in ("M", "S", "C"):
            assert np.array_equal(getattr(a, name), getattr(plain, name)), name


def _reference_longdouble(X, beta, log_ell, sf2, m, s, iK=None):
    """S and dS_ab/dbeta_a from the formulas of docs/maths.md §moment-matching in long double
    (D = 2: closed-form 2 x 2 inverses and determinants), the inputs taken as exact."""
    LD = np.longdouble

    def inv_det(A):
        a, b, c, d = A[0, 0], A[0, 1], A[1, 0], A[1, 1]
        det = a * d - b * c
        return np.array([[d, -b], [-c, a]], dtype=LD) / det, det

    X, beta, log_ell, sf2, m, s = (np.asarray(v, LD) for v in (X, beta, log_ell, sf2, m, s))
    n, D = X.shape
    assert D == 2
    E = beta.shape[0]
    eye = np.eye(2, dtype=LD)
    nu = X - m
    lam = np.exp(-2 * log_ell)
    r = np.empty((E, n), LD)
    for a in range(E):
        P = inv_det(s + np.diag(1 / lam[a]))[0]
        r[a] = (
            sf2[a]
            / np.sqrt(inv_det(s * lam[a][None, :] + eye)[1])
            * np.exp(-0.5 * np.einsum("ni,ij,nj->n", nu, P, nu))
        )
    M = np.einsum("en,en->e", beta, r)
    S = np.empty((E, E), LD)
    dSdbeta = np.empty((E, E, n), LD)  # dS_ab / dbeta_a (doubled for a = b)
    for a in range(E):
        for b in range(E):
            Rinv, detR = inv_det(s @ np.diag(lam[a] + lam[b]) + eye)
            za, zb = nu * lam[a], nu * lam[b]
            z = za[:, None, :] + zb[None, :, :]
            Q = (
                sf2[a]
                * sf2[b]
                / np.sqrt(detR)
                * np.exp(
                    -0.5 * (nu * za).sum(1)[:, None]
                    - 0.5 * (nu * zb).sum(1)[None, :]
                    + 0.5 * np.einsum("ijk,kl,ijl->ij", z, Rinv @ s, z)
                )
            )
            S[a, b] = beta[a] @ Q @ beta[b] - M[a] * M[b]
            dSdbeta[a, b] = (2 if a == b else 1) * (Q @ beta[b] - M[b] * r[a])
            if iK is not None and a == b:
                S[a, a] += sf2[a] - np.sum(np.asarray(iK[a], LD) * Q)
    return np.asarray(S, float), np.asarray(dSdbeta, float)


def _ill_conditioned(rng, E, with_iK):
    """Weights of 1e4 against targets below 1 (40 overlapping points, noise 1e-4, as an RBF
    policy's pseudo-targets or a GP's nearly noise-free data make them) at a narrow input."""
    n = 40
    X = rng.uniform(-0.5, 0.5, (n, 2))
    log_ell = np.log(rng.uniform(0.6, 1.0, (E, 2)))
    sf2 = rng.uniform(0.5, 1.5, E)
    iK = np.stack(
        [np.linalg.inv(_kern(X, X, log_ell[a], sf2[a]) + 1e-4 * np.eye(n)) for a in range(E)]
    )
    beta = np.einsum("eij,ej->ei", iK, rng.uniform(-1, 1, (E, n)))
    m = 0.1 * rng.normal(size=2)
    v = rng.normal(size=(2, 2))
    s = 1e-4 * (v @ v.T + 0.1 * np.eye(2))
    return X, beta, log_ell, sf2, m, s, (iK if with_iK else None)


@pytest.mark.parametrize("seed", [0, 2, 3])
@pytest.mark.parametrize("E, with_iK", [(1, False), (2, True)])
def test_centred_covariance_keeps_its_digits(seed, E, with_iK):
    """Large weights at a narrow input: S = beta^T Q beta - M^2 cancels to a few digits in the
    textbook form (1.4e-4 to 5.5e-4 relative error here, dS/dbeta 2e-8 to 1e-7); the centred
    evaluation keeps S within 1e-5 (2e-6 at worst) and dS/dbeta within 1e-9 (1e-10) of a
    long-double evaluation of the formulas.

    See docs/maths.md §centred-evaluation.
    """
    rng = np.random.default_rng(600 + seed)
    X, beta, log_ell, sf2, m, s, iK = _ill_conditioned(rng, E, with_iK)
    assert np.abs(beta).max() > 5e3  # the regime the test is about
    S_ref, dSdbeta_ref = _reference_longdouble(X, beta, log_ell, sf2, m, s, iK)
    scale = np.sqrt(np.outer(np.diag(S_ref), np.diag(S_ref)))
    n = X.shape[0]
    for kw in ({}, {"grad": True}, {"param_grad": True}):
        mom = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, **kw)
        assert np.max(np.abs(mom.S - S_ref) / scale) <= 1e-5, kw
    dSdp = mom.d.dSdp[:, :, X.size : X.size + E * n]  # the beta block
    got = np.stack([[dSdp[a, b, a * n : (a + 1) * n] for b in range(E)] for a in range(E)])
    assert np.abs(got - dSdbeta_ref).max() <= 1e-9 * np.abs(dSdbeta_ref).max()
