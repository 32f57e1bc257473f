"""Tests of core.trig: sin/cos of Gaussian angles (docs/maths.md §trig-augmentation)."""

from __future__ import annotations

import numpy as np
import pytest

from core.trig import TrigBlock, sinusoid_moments
from tests.blockcheck import assert_psd, fd_block, mc_check, random_gaussian


def _features(x: np.ndarray) -> np.ndarray:
    """Exact features [sin θ1, cos θ1, sin θ2, ...] of samples (n, k) -> (n, 2k)."""
    return np.stack([np.sin(x), np.cos(x)], axis=2).reshape(x.shape[0], -1)


@pytest.mark.parametrize("k, seed", [(1, 0), (1, 1), (2, 2), (2, 3)])
def test_trig_derivatives_fd(k, seed):
    rng = np.random.default_rng(seed)
    m, s = random_gaussian(rng, k, scale=0.5)
    block = TrigBlock()
    mom = block(m, s, grad=True)
    err = fd_block(lambda a, b: block(a, b), m, s, mom.d)
    assert max(err.values()) <= 1e-6, err
    assert mom.d.dMdp is None and block.n_params == 0


@pytest.mark.parametrize("k, seed", [(1, 10), (2, 11), (2, 12)])
def test_trig_moments_mc(k, seed):
    rng = np.random.default_rng(seed)
    m, s = random_gaussian(rng, k, scale=0.6)
    mom = TrigBlock()(m, s)
    assert mom.M.shape == (2 * k,) and mom.S.shape == (2 * k, 2 * k) and mom.C.shape == (k, 2 * k)
    assert_psd(mom.S)
    mc_check(mom, m, s, _features, rng)


def test_trig_matches_closed_forms_one_angle():
    """The docs/maths.md §trig-augmentation formulas for one angle, written out independently."""
    m, v = 0.7, 0.3
    mom = TrigBlock()(np.array([m]), np.array([[v]]))
    Es, Ec = np.exp(-v / 2) * np.sin(m), np.exp(-v / 2) * np.cos(m)
    np.testing.assert_allclose(mom.M, [Es, Ec], rtol=1e-14)
    vs = 0.5 * (1 - np.exp(-2 * v) * np.cos(2 * m)) - Es**2
    vc = 0.5 * (1 + np.exp(-2 * v) * np.cos(2 * m)) - Ec**2
    csc = 0.5 * np.exp(-2 * v) * np.sin(2 * m) - Es * Ec
    np.testing.assert_allclose(mom.S, [[vs, csc], [csc, vc]], rtol=1e-12)
    # cov[θ, sin θ] = v e^{-v/2} cos m, cov[θ, cos θ] = -v e^{-v/2} sin m
    np.testing.assert_allclose(v * mom.C, [[v * Ec, -v * Es]], rtol=1e-14)


def test_trig_cross_terms_between_angles():
    """Correlated angles: E[sin θ1 cos θ2] from the characteristic function."""
    m = np.array([0.4, -1.1])
    s = np.array([[0.2, 0.15], [0.15, 0.5]])
    mom = TrigBlock()(m, s)
    # sin a cos b = (sin(a + b) + sin(a - b)) / 2, E[sin(w.x)] = exp(-w s w / 2) sin(w.m)
    w1, w2 = np.array([1.0, 1.0]), np.array([1.0, -1.0])
    E = 0.5 * (
        np.exp(-0.5 * w1 @ s @ w1) * np.sin(w1 @ m) + np.exp(-0.5 * w2 @ s @ w2) * np.sin(w2 @ m)
    )
    np.testing.assert_allclose(mom.S[0, 3], E - mom.M[0] * mom.M[3], rtol=1e-12)
    assert abs(mom.S[0, 3]) > 1e-3


def test_trig_grad_path_same_moments():
    rng = np.random.default_rng(5)
    m, s = random_gaussian(rng, 2)
    a, b = TrigBlock()(m, s), TrigBlock()(m, s, grad=True)
    for key in "MSC":
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert a.d is None and b.d is not None


def test_sinusoid_moments_general_features():
    """A general frequency/phase/weight combination against Monte Carlo and FD."""
    rng = np.random.default_rng(7)
    Wf = rng.normal(size=(3, 2))
    phi = rng.uniform(-np.pi, np.pi, size=3)
    A = rng.normal(size=(2, 3))
    m, s = random_gaussian(rng, 2, scale=0.4)
    mom = sinusoid_moments(Wf, phi, A, m, s, grad=True)
    err = fd_block(lambda a, b: sinusoid_moments(Wf, phi, A, a, b), m, s, mom.d)
    assert max(err.values()) <= 1e-6, err
    assert_psd(mom.S)
    mc_check(mom, m, s, lambda x: np.sin(x @ Wf.T + phi) @ A.T, rng)
