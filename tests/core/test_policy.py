"""Tests of core.policy: linear and RBF-network policies as blocks (MATH.md §3)."""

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


def _rbf_exact(x: np.ndarray, centres, weights, log_ell) -> np.ndarray:
    """sum_i w_i exp(-1/2 (x - c_i)^T Lambda^{-1} (x - c_i)) by broadcasting, (N, D) -> (N, F)."""
    d = (x[:, None, :] - centres[None]) / np.exp(log_ell)
    return np.exp(-0.5 * (d * d).sum(-1)) @ weights


def _rbf(rng: np.random.Generator, n_b: int, D: int, F: int) -> RBFPolicy:
    return RBFPolicy(
        centres=rng.normal(size=(n_b, D)),
        weights=rng.normal(size=(n_b, F)),
        log_ell=np.log(rng.uniform(0.7, 1.5, size=D)),
    )


def _linear(rng: np.random.Generator, D: int, F: int) -> LinearPolicy:
    return LinearPolicy(A=rng.normal(size=(F, D)), b=rng.normal(size=F))


def _check_fd(policy, m, s):
    mom = policy(m, s, grad=True)
    err = fd_block_5pt(lambda a, b: policy(a, b), m, s, mom.d)
    assert max(err.values()) <= TOL, err
    err = fd_params_5pt(lambda p: policy.with_params(p)(m, s), policy.params, mom.d)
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
    assert isinstance(pol, Block)


@pytest.mark.parametrize(
    "n_b, D, F, seed", [(8, 3, 1, 1), (8, 3, 2, 2), (6, 1, 1, 3), (5, 2, 3, 4), (50, 5, 1, 5)]
)
def test_rbf_derivatives_fd(n_b, D, F, seed):
    rng = np.random.default_rng(seed)
    pol = _rbf(rng, n_b, D, F)
    m, s = random_gaussian(rng, D, scale=0.4)
    _check_fd(pol, m, s)


@pytest.mark.parametrize("n_b, D, F, seed", [(10, 3, 1, 10), (10, 3, 2, 11), (6, 1, 2, 12)])
def test_rbf_moments_mc(n_b, D, F, seed):
    rng = np.random.default_rng(seed)
    pol = _rbf(rng, n_b, D, F)
    m, s = random_gaussian(rng, D, scale=0.5)
    mom = pol(m, s)
    assert mom.M.shape == (F,) and mom.S.shape == (F, F) and mom.C.shape == (D, F)
    assert_psd(mom.S)
    mc_check(mom, m, s, lambda x: _rbf_exact(x, pol.centres, pol.weights, pol.log_ell), rng)


def test_rbf_evaluate():
    rng = np.random.default_rng(20)
    pol = _rbf(rng, 7, 3, 2)
    x = rng.normal(size=(9, 3))
    y = pol.evaluate(x)
    assert y.shape == (9, 2)
    np.testing.assert_allclose(y, _rbf_exact(x, pol.centres, pol.weights, pol.log_ell), rtol=1e-12)
    np.testing.assert_allclose(pol.evaluate(x[0]), y[0], rtol=1e-14)
    assert pol.evaluate(x[0]).shape == (2,)
    with pytest.raises(ValueError, match="policy input"):
        pol.evaluate(np.zeros(4))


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
    pol = _rbf(rng, 4, 3, 2)
    p = pol.params
    n_b, D, F = 4, 3, 2
    np.testing.assert_array_equal(p[: n_b * D], pol.centres.ravel())
    np.testing.assert_array_equal(p[n_b * D : n_b * D + n_b * F], pol.weights.ravel())
    np.testing.assert_array_equal(p[n_b * D + n_b * F :], pol.log_ell)
    q = p + 0.1
    new = pol.with_params(q)
    np.testing.assert_array_equal(new.params, q)
    np.testing.assert_array_equal(pol.params, p)  # the old block is unchanged
    with pytest.raises(ValueError):
        pol.centres[0, 0] = 1.0
    with pytest.raises(ValueError, match="expected"):
        pol.with_params(p[:-1])
    with pytest.raises(ValueError, match="weights"):
        RBFPolicy(np.zeros((3, 2)), np.zeros((4, 1)), np.zeros(2))


def test_init_rbf_policy():
    m0 = np.array([0.0, 0.0, 0.0, 0.0, -1.0])
    A = np.diag([0.1, 0.1, 0.1, 0.05, 0.01])
    s0 = A @ A.T
    log_ell = np.log([1.0, 1.0, 1.0, 0.7, 0.7])
    pol = init_rbf_policy(np.random.default_rng(5), m0, s0, 50, 1, log_ell)
    assert pol.n_params == 305 and pol.weights.shape == (50, 1) and pol.centres.shape == (50, 5)
    np.testing.assert_array_equal(pol.log_ell, log_ell)
    same = init_rbf_policy(np.random.default_rng(5), m0, s0, 50, 1, log_ell)
    np.testing.assert_array_equal(same.params, pol.params)  # only the generator decides
    # the draws follow N(m0, s0) and target_std * N(0, 1) (large sample, 4 standard errors)
    big = init_rbf_policy(np.random.default_rng(6), m0, s0, 20_000, 2, log_ell, target_std=0.3)
    N = 20_000
    sd = np.sqrt(np.diag(s0))
    assert np.all(np.abs(big.centres.mean(0) - m0) <= 4 * sd / np.sqrt(N))
    assert np.all(np.abs(big.centres.std(0) / sd - 1) <= 4 / np.sqrt(2 * N))
    assert abs(big.weights.mean()) <= 4 * 0.3 / np.sqrt(2 * N)
    assert abs(big.weights.std() / 0.3 - 1) <= 4 / np.sqrt(4 * N)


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
