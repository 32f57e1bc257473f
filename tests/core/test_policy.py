"""Tests of core.policy: linear and RBF-network policies as blocks (docs/maths.md §policies)."""

from __future__ import annotations

import numpy as np
import pytest

from core.moments import Block
from core.policy import LinearPolicy, RBFPolicy, init_rbf_policy
from tests.blockcheck import (
    assert_psd,
    fd_block_5pt,
    fd_params_5pt,
    mc_check,
    random_gaussian,
)

TOL = 1e-6


def _rbf_exact(x: np.ndarray, centres, targets, log_ell, sf2=1.0, sn2=1e-4) -> np.ndarray:
    """k(x, C) (K + sn2 I)^{-1} y written out by broadcasting, (N, D) -> (N, F)."""

    def k(a, b):
        d = (a[:, None, :] - b[None]) / np.exp(log_ell)
        return sf2 * np.exp(-0.5 * (d * d).sum(-1))

    K = k(centres, centres)
    return k(x, centres) @ np.linalg.solve(K + sn2 * np.eye(len(centres)), targets)


def _rbf(rng: np.random.Generator, n_b: int, D: int, F: int, **kw) -> RBFPolicy:
    """A well-conditioned random policy: centres spread with std 1.5, length scales 0.6-1."""
    return RBFPolicy(
        centres=1.5 * rng.normal(size=(n_b, D)),
        targets=rng.normal(size=(n_b, F)),
        log_ell=np.log(rng.uniform(0.6, 1.0, size=D)),
        **kw,
    )


def _linear(rng: np.random.Generator, D: int, F: int) -> LinearPolicy:
    return LinearPolicy(A=rng.normal(size=(F, D)), b=rng.normal(size=F))


def _check_fd(policy, m, s, h_params=3e-3):
    mom = policy(m, s, grad=True)
    err = fd_block_5pt(lambda a, b: policy(a, b), m, s, mom.d)
    assert max(err.values()) <= TOL, err
    err = fd_params_5pt(lambda p: policy.with_params(p)(m, s), policy.params, mom.d, h=h_params)
    assert max(err.values()) <= TOL, err
    P = policy.n_params
    E, D = mom.M.size, m.size
    assert mom.d.dMdp.shape == (E, P) and mom.d.dSdp.shape == (E, E, P)
    assert mom.d.dCdp.shape == (D, E, P)


# --- RBF policy ----------------------------------------------------------------------------


def test_rbf_n_params_cartpole():
    rng = np.random.default_rng(0)
    pol = _rbf(rng, 50, 5, 1)
    assert pol.n_params == 305 == pol.params.size
    assert pol.n_basis == 50 and pol.D == 5 and pol.F == 1
    assert pol.weights.shape == (50, 1)
    assert isinstance(pol, Block)


@pytest.mark.parametrize(
    "n_b, D, F, seed, kw",
    [
        (8, 3, 1, 1, {}),
        (8, 3, 2, 2, {}),
        (4, 1, 1, 3, {}),
        (5, 2, 3, 4, {}),
        (10, 5, 2, 6, {}),
        (6, 2, 2, 7, {"sf2": 2.0, "sn2": 1e-2}),
        (50, 5, 1, 5, {}),
    ],
)
def test_rbf_derivatives_fd(n_b, D, F, seed, kw):
    """Input and parameter derivatives (through beta = (K + sn2 I)^{-1} y) against 5-point FD."""
    rng = np.random.default_rng(seed)
    pol = _rbf(rng, n_b, D, F, **kw)
    m, s = random_gaussian(rng, D, scale=0.4)
    _check_fd(pol, m, s, h_params=1.5e-3)


def test_rbf_derivatives_fd_at_tight_centres():
    """The initial cart-pole policy (50 centres from N(m0, 0.1^2 I), 305 parameters).

    K + sn2 I has a condition number ~5e5 and weights ~1e3, so S = beta^T Q beta - M^2 cancels
    about eight digits (measured: S moves by ~1e-7 relative under 1e-15 relative parameter
    changes). Finite differences then resolve dS/dp only to ~3e-5 of its largest entry (an
    error that scales as 1/h: round-off, not truncation), so the comparison is scale-relative
    (max |analytic - numeric| / max |numeric|): 1e-6 for M and C, 1e-4 for S.
    """
    rng = np.random.default_rng(8)
    m0 = np.array([0.0, 0.0, 0.0, 0.0, -1.0])
    pol = init_rbf_policy(rng, m0, 0.1**2 * np.eye(5), 50, 1, np.log([1, 1, 1, 0.7, 0.7]))
    assert np.linalg.cond(pol.gram + pol.sn2 * np.eye(50)) > 1e5
    m, s = m0 + 0.05 * rng.normal(size=5), 0.1**2 * np.eye(5)
    d = pol(m, s, grad=True).d
    h, p0 = 1.5e-3, pol.params
    num = {"dMdp": [], "dSdp": [], "dCdp": []}
    for k in range(p0.size):
        e = np.zeros(p0.size)
        e[k] = h
        v = {t: pol.with_params(p0 + t * e)(m, s) for t in (2, 1, -1, -2)}
        for key, attr in (("dMdp", "M"), ("dSdp", "S"), ("dCdp", "C")):
            g = [getattr(v[t], attr) for t in (2, 1, -1, -2)]
            num[key].append((8 * (g[1] - g[2]) - (g[0] - g[3])) / (12 * h))
    for key, tol in (("dMdp", 1e-6), ("dSdp", 1e-4), ("dCdp", 1e-6)):
        numeric = np.stack(num[key], axis=-1)
        err = np.max(np.abs(getattr(d, key) - numeric)) / np.max(np.abs(numeric))
        assert err <= tol, (key, err)


@pytest.mark.parametrize("n_b, D, F, seed", [(10, 3, 1, 10), (10, 3, 2, 11), (6, 1, 2, 12)])
def test_rbf_moments_mc(n_b, D, F, seed):
    rng = np.random.default_rng(seed)
    pol = _rbf(rng, n_b, D, F)
    m, s = random_gaussian(rng, D, scale=0.5)
    mom = pol(m, s)
    assert mom.M.shape == (F,) and mom.S.shape == (F, F) and mom.C.shape == (D, F)
    assert_psd(mom.S)
    mc_check(mom, m, s, lambda x: _rbf_exact(x, pol.centres, pol.targets, pol.log_ell), rng)


def test_rbf_evaluate():
    """evaluate is k(x, C) (K + sn2 I)^{-1} y, also for sf2 != 1 and another sn2."""
    rng = np.random.default_rng(20)
    for kw in ({}, {"sf2": 0.5, "sn2": 1e-3}):
        pol = _rbf(rng, 7, 3, 2, **kw)
        x = rng.normal(size=(9, 3))
        y = pol.evaluate(x)
        assert y.shape == (9, 2)
        ref = _rbf_exact(x, pol.centres, pol.targets, pol.log_ell, **kw)
        np.testing.assert_allclose(y, ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(pol.evaluate(x[0]), y[0], rtol=1e-12)
        assert pol.evaluate(x[0]).shape == (2,)
    with pytest.raises(ValueError, match="policy input"):
        pol.evaluate(np.zeros(4))


def test_rbf_weights_and_interpolation():
    """weights solve (K + sn2 I) beta = y, and pi~(c_i) = y_i - sn2 beta_i: for well-separated
    centres (3 length scales apart) the policy interpolates its pseudo-targets to ~sn2 |y|."""
    rng = np.random.default_rng(23)
    grid = 3.0 * np.stack(np.meshgrid(np.arange(4), np.arange(3)), -1).reshape(-1, 2)
    y = rng.normal(size=(12, 2))
    pol = RBFPolicy(grid + 0.1 * rng.normal(size=grid.shape), y, np.zeros(2))
    K = pol.gram
    np.testing.assert_allclose((K + 1e-4 * np.eye(12)) @ pol.weights, y, rtol=1e-12, atol=1e-12)
    at_c = pol.evaluate(pol.centres)
    np.testing.assert_allclose(at_c, y - 1e-4 * pol.weights, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(at_c - y)) <= 2e-4 * np.max(np.abs(y))
    assert pol.weights.flags.writeable is False


@pytest.mark.parametrize("eps", [0.0, 1e-10])
def test_rbf_deterministic_limit(eps):
    """s -> 0: M equals the deterministic policy, S vanishes, C is its gradient."""
    rng = np.random.default_rng(21)
    pol = _rbf(rng, 9, 4, 2)
    m = rng.normal(size=4) * 0.5
    mom = pol(m, eps * np.eye(4))
    np.testing.assert_allclose(mom.M, pol.evaluate(m), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(mom.S, 0.0, atol=1e-8)
    h = 1e-6
    J = np.stack(
        [(pol.evaluate(m + h * e) - pol.evaluate(m - h * e)) / (2 * h) for e in np.eye(4)]
    )  # (D, F)
    np.testing.assert_allclose(mom.C, J, rtol=1e-6, atol=1e-9)


def test_rbf_params_roundtrip_and_immutability():
    rng = np.random.default_rng(22)
    pol = _rbf(rng, 4, 3, 2, sf2=1.5, sn2=1e-3)
    p = pol.params
    n_b, D, F = 4, 3, 2
    np.testing.assert_array_equal(p[: n_b * D], pol.centres.ravel())
    np.testing.assert_array_equal(p[n_b * D : n_b * D + n_b * F], pol.targets.ravel())
    np.testing.assert_array_equal(p[n_b * D + n_b * F :], pol.log_ell)
    q = p + 0.1
    new = pol.with_params(q)
    np.testing.assert_array_equal(new.params, q)
    assert new.sf2 == 1.5 and new.sn2 == 1e-3  # fixed constants carry over, not parameters
    np.testing.assert_array_equal(pol.params, p)  # the old block is unchanged
    for arr in (pol.centres, pol.targets, pol.weights, pol.gram, pol.chol):
        with pytest.raises(ValueError):
            arr[0, 0] = 1.0
    with pytest.raises(ValueError, match="expected"):
        pol.with_params(p[:-1])
    with pytest.raises(ValueError, match="targets"):
        RBFPolicy(np.zeros((3, 2)), np.zeros((4, 1)), np.zeros(2))
    with pytest.raises(ValueError, match="sf2"):
        RBFPolicy(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros(2), sf2=0.0)


def test_rbf_singular_gram_raises():
    """Coinciding centres without noise: K + sn2 I is singular, a clear ValueError."""
    with pytest.raises(ValueError, match="positive definite"):
        RBFPolicy(np.zeros((3, 2)), np.ones((3, 1)), np.zeros(2), sn2=0.0)
    # the default sn2 = 1e-4 regularises the same centres
    pol = RBFPolicy(np.zeros((3, 2)), np.ones((3, 1)), np.zeros(2))
    np.testing.assert_allclose(pol.weights, 1.0 / (3.0 + 1e-4), rtol=1e-9)  # cond ~ 3e4


def test_init_rbf_policy():
    m0 = np.array([0.0, 0.0, 0.0, 0.0, -1.0])
    A = np.diag([0.1, 0.1, 0.1, 0.05, 0.01])
    s0 = A @ A.T
    log_ell = np.log([1.0, 1.0, 1.0, 0.7, 0.7])
    pol = init_rbf_policy(np.random.default_rng(5), m0, s0, 50, 1, log_ell)
    assert pol.n_params == 305 and pol.targets.shape == (50, 1) and pol.centres.shape == (50, 5)
    assert pol.sf2 == 1.0 and pol.sn2 == 1e-4
    assert np.all(np.isfinite(pol.weights))
    np.testing.assert_array_equal(pol.log_ell, log_ell)
    same = init_rbf_policy(np.random.default_rng(5), m0, s0, 50, 1, log_ell)
    np.testing.assert_array_equal(same.params, pol.params)  # only the generator decides
    np.testing.assert_array_equal(same.weights, pol.weights)
    # the draws follow N(m0, s0) and target_std * N(0, 1) (large sample, 4 standard errors);
    # the pseudo-targets are drawn independently of the centres, so a small set of basis
    # functions with the same generator state checks their distribution cheaply
    N = 2_000
    big = init_rbf_policy(np.random.default_rng(6), m0, s0, N, 2, log_ell, target_std=0.3)
    sd = np.sqrt(np.diag(s0))
    assert np.all(np.abs(big.centres.mean(0) - m0) <= 4 * sd / np.sqrt(N))
    assert np.all(np.abs(big.centres.std(0) / sd - 1) <= 4 / np.sqrt(2 * N))
    assert abs(big.targets.mean()) <= 4 * 0.3 / np.sqrt(2 * N)
    assert abs(big.targets.std() / 0.3 - 1) <= 4 / np.sqrt(4 * N)


# --- linear policy -------------------------------------------------------------------------


@pytest.mark.parametrize("D, F, seed", [(3, 1, 30), (4, 2, 31), (1, 1, 32)])
def test_linear_derivatives_fd(D, F, seed):
    rng = np.random.default_rng(seed)
    pol = _linear(rng, D, F)
    m, s = random_gaussian(rng, D, scale=0.5)
    assert pol.n_params == F * D + F
    _check_fd(pol, m, s)


@pytest.mark.parametrize("D, F, seed", [(3, 1, 40), (4, 2, 41)])
def test_linear_moments_mc(D, F, seed):
    rng = np.random.default_rng(seed)
    pol = _linear(rng, D, F)
    m, s = random_gaussian(rng, D, scale=0.5)
    mom = pol(m, s)
    assert_psd(mom.S)
    mc_check(mom, m, s, lambda x: x @ pol.A.T + pol.b, rng)


def test_linear_evaluate_and_deterministic_limit():
    rng = np.random.default_rng(42)
    pol = _linear(rng, 3, 2)
    x = rng.normal(size=(5, 3))
    np.testing.assert_allclose(pol.evaluate(x), x @ pol.A.T + pol.b, rtol=1e-14)
    assert pol.evaluate(x[0]).shape == (2,)
    mom = pol(x[0], np.zeros((3, 3)))
    np.testing.assert_allclose(mom.M, pol.evaluate(x[0]), rtol=1e-14)
    np.testing.assert_array_equal(mom.S, 0.0)
    new = pol.with_params(pol.params * 2)
    np.testing.assert_allclose(new.A, 2 * pol.A)
    np.testing.assert_allclose(new.b, 2 * pol.b)
