"""Tests of core.cost: saturating and quadratic costs of a Gaussian input (docs/maths.md §costs)."""

from __future__ import annotations

import numpy as np
import pytest

from core.cost import (
    QuadraticCost,
    SaturatingCost,
    cartpole_tip_cost,
    embed,
    links_tip_cost,
    pendulum_tip_cost,
)
from tests.blockcheck import assert_psd, fd_block, mc_check, random_gaussian


def _random_W(rng: np.random.Generator, D: int, rank: int) -> np.ndarray:
    B = rng.normal(size=(rank, D))
    return B.T @ B


def _costs(rng: np.random.Generator):
    """Every cost form on a random problem: (name, block)."""
    return [
        ("saturating", SaturatingCost(_random_W(rng, 3, 3), rng.normal(size=3))),
        ("saturating-rank2", SaturatingCost(_random_W(rng, 3, 2), rng.normal(size=3))),
        ("mixture", SaturatingCost(_random_W(rng, 3, 3), rng.normal(size=3), [0.8, 1.5, 3.0])),
        ("quadratic", QuadraticCost(_random_W(rng, 3, 3), rng.normal(size=3))),
        ("cartpole", cartpole_tip_cost(0.5, 0.25)),
        ("cartpole-mixture", cartpole_tip_cost(0.6, [0.25, 0.5])),
        ("pendulum", pendulum_tip_cost(1.0, 0.5)),
        ("pendulum-mixture", pendulum_tip_cost(0.8, (0.3, 0.6, 1.2))),
        ("double-pendulum", links_tip_cost([0.5, 0.5], 0.5)),
        ("pendubot", links_tip_cost([0.5, 0.5], 0.25)),
        ("cart-double-pendulum", links_tip_cost([0.6, 0.6], 0.5, cart=True)),
        ("cart-double-pendulum-mixture", links_tip_cost([0.6, 0.4], [0.25, 0.5], cart=True)),
    ]


N_COSTS = len(_costs(np.random.default_rng(0)))


@pytest.mark.parametrize("which", range(N_COSTS))
def test_cost_derivatives_fd(which):
    rng = np.random.default_rng(100 + which)
    name, cost = _costs(rng)[which]
    m, s = random_gaussian(rng, cost.z.size, scale=0.3)
    m = cost.z + 0.3 * m  # near the target, where the saturating cost is not flat
    mom = cost(m, s, grad=True)
    err = fd_block(lambda a, b: cost(a, b), m, s, mom.d)
    assert max(err.values()) <= 1e-6, (name, err)


@pytest.mark.parametrize("which", range(N_COSTS))
def test_cost_moments_mc(which):
    rng = np.random.default_rng(200 + which)
    name, cost = _costs(rng)[which]
    D = cost.z.size
    m, s = random_gaussian(rng, D, scale=0.3)
    m = cost.z + 0.3 * m
    mom = cost(m, s)
    assert mom.M.shape == (1,) and mom.S.shape == (1, 1) and mom.C.shape == (D, 1), name
    assert_psd(mom.S)
    assert mom.S[0, 0] > 0
    mc_check(mom, m, s, lambda v: cost.evaluate(v)[:, None], rng)


def _tip_cost_direct(x, theta, l, widths):
    """1 - mean_k exp(-d^2 / (2 σ_k^2)), d from the tip (x + l sin θ, -l cos θ) to (0, l)."""
    d2 = (x + l * np.sin(theta)) ** 2 + (-l * np.cos(theta) - l) ** 2
    return 1.0 - np.mean(np.exp(-d2[:, None] / (2.0 * np.asarray(widths) ** 2)), axis=1)


@pytest.mark.parametrize("widths", [0.25, [0.25, 0.7]])
def test_cartpole_tip_cost_geometry(widths):
    rng = np.random.default_rng(3)
    l = 0.5
    cost = cartpole_tip_cost(l, widths)
    x = rng.normal(size=200)
    theta = rng.uniform(-2 * np.pi, 2 * np.pi, size=200)
    v = np.stack([x, np.sin(theta), np.cos(theta)], axis=1)
    np.testing.assert_allclose(cost.evaluate(v), _tip_cost_direct(x, theta, l, widths), atol=1e-14)
    # upright at the origin costs 0; hanging at the origin: d^2 = 4 l^2
    assert abs(cost.evaluate(np.array([[0.0, 0.0, -1.0]]))[0]) < 1e-15
    hanging = _tip_cost_direct(np.zeros(1), np.zeros(1), l, widths)
    np.testing.assert_allclose(cost.evaluate(np.array([[0.0, 0.0, 1.0]])), hanging)
    sig = np.atleast_1d(widths)
    np.testing.assert_allclose(hanging, 1 - np.mean(np.exp(-4 * l**2 / (2 * sig**2))))


@pytest.mark.parametrize("widths", [0.5, [0.3, 1.0]])
def test_pendulum_tip_cost_geometry(widths):
    rng = np.random.default_rng(4)
    l = 0.8
    cost = pendulum_tip_cost(l, widths)
    theta = rng.uniform(-2 * np.pi, 2 * np.pi, size=200)
    v = np.stack([np.sin(theta), np.cos(theta)], axis=1)
    direct = _tip_cost_direct(np.zeros(200), theta, l, widths)
    np.testing.assert_allclose(cost.evaluate(v), direct, atol=1e-14)
    assert abs(cost.evaluate(np.array([[0.0, -1.0]]))[0]) < 1e-15


def test_saturating_mean_and_variance_formulas():
    """docs/maths.md §costs written with (I + S W)^{-1} directly, against the block."""
    rng = np.random.default_rng(5)
    W = _random_W(rng, 3, 2) / 0.25**2
    z = rng.normal(size=3)
    m, S = random_gaussian(rng, 3, scale=0.2)
    m = z + 0.2 * m
    mom = SaturatingCost(W, z)(m, S)
    I = np.eye(3)
    dm = m - z
    E1 = np.linalg.det(I + S @ W) ** -0.5 * np.exp(-0.5 * dm @ W @ np.linalg.inv(I + S @ W) @ dm)
    E2 = np.linalg.det(I + 2 * S @ W) ** -0.5 * np.exp(-dm @ W @ np.linalg.inv(I + 2 * S @ W) @ dm)
    np.testing.assert_allclose(mom.M, [1 - E1], rtol=1e-12)
    np.testing.assert_allclose(mom.S, [[E2 - E1**2]], rtol=1e-10)


def test_single_width_mixture_equals_scaled_weight():
    rng = np.random.default_rng(6)
    W, z = _random_W(rng, 3, 3), rng.normal(size=3)
    m, s = random_gaussian(rng, 3)
    a = SaturatingCost(W, z, [0.4])(m, s, grad=True)
    b = SaturatingCost(W / 0.4**2, z)(m, s, grad=True)
    for key in "MSC":
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), rtol=1e-12)
    np.testing.assert_allclose(a.d.dSds, b.d.dSds, rtol=1e-10)


def test_quadratic_closed_form():
    rng = np.random.default_rng(7)
    W, z = _random_W(rng, 2, 2), rng.normal(size=2)
    m, s = random_gaussian(rng, 2)
    mom = QuadraticCost(W, z)(m, s)
    dm = m - z
    np.testing.assert_allclose(mom.M, [np.trace(W @ s) + dm @ W @ dm], rtol=1e-13)
    var = 2 * np.trace(W @ s @ W @ s) + 4 * dm @ W @ s @ W @ dm
    np.testing.assert_allclose(mom.S, [[var]], rtol=1e-12)


def test_grad_path_same_moments():
    rng = np.random.default_rng(8)
    for _, cost in _costs(rng):
        m, s = random_gaussian(rng, cost.z.size)
        a, b = cost(m, s), cost(m, s, grad=True)
        for key in "MSC":
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


@pytest.mark.parametrize(
    "cost",
    [cartpole_tip_cost(0.5, [0.25, 0.5]), QuadraticCost(np.diag([1.0, 2.0, 3.0]), np.ones(3))],
)
def test_embed_equals_cost_on_marginal(cost):
    """The cart-pole cost on the full augmented state [x, dx, dθ, sin θ, cos θ]."""
    rng = np.random.default_rng(9)
    idx = [0, 3, 4]
    big = embed(cost, idx, 5)
    assert type(big) is type(cost)
    m, s = random_gaussian(rng, 5, scale=0.3)
    a, b = big(m, s, grad=True), cost(m[idx], s[np.ix_(idx, idx)])
    np.testing.assert_allclose(a.M, b.M, rtol=1e-12)
    np.testing.assert_allclose(a.S, b.S, rtol=1e-11)
    # cov[v, c] of the full vector is s[:, idx] C of the marginal cost (the chain's rule)
    np.testing.assert_allclose(s @ a.C, s[:, idx] @ b.C, rtol=1e-10, atol=1e-15)
    err = fd_block(lambda p, q: big(p, q), m, s, a.d)
    assert max(err.values()) <= 1e-6, err
    v = rng.normal(size=(50, 5))
    np.testing.assert_allclose(big.evaluate(v), cost.evaluate(v[:, idx]), rtol=1e-13)
    with pytest.raises(ValueError):
        embed(cost, [0, 0, 4], 5)


def test_cost_rejects_bad_input():
    with pytest.raises(ValueError):
        SaturatingCost(np.eye(2), np.zeros(3))
    with pytest.raises(ValueError):
        SaturatingCost(np.array([[1.0, 2.0], [0.0, 1.0]]), np.zeros(2))
    with pytest.raises(ValueError):
        QuadraticCost(-np.eye(2), np.zeros(2))
    with pytest.raises(ValueError):
        SaturatingCost(np.eye(2), np.zeros(2), widths=[0.0])
    with pytest.raises(ValueError):
        cartpole_tip_cost(0.5, 0.25)(np.zeros(2), np.eye(2))


@pytest.mark.parametrize("cart", [False, True])
@pytest.mark.parametrize("widths", [0.5, [0.25, 0.7]])
def test_links_tip_cost_geometry(cart, widths):
    """The two-link cost is 1 - mean exp(-d^2 / 2σ²) of the outer tip's distance from
    (0, l1 + l2), written out from the geometry (absolute angles, 0 hanging down)."""
    rng = np.random.default_rng(5)
    l1, l2 = 0.6, 0.4
    cost = links_tip_cost([l1, l2], widths, cart=cart)
    n = 200
    x = rng.normal(0, 0.5, n) if cart else np.zeros(n)
    th1, th2 = rng.uniform(-np.pi, np.pi, (2, n))
    trig = np.column_stack([np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2)])
    v = np.column_stack([x, trig]) if cart else trig
    tip_x = x + l1 * np.sin(th1) + l2 * np.sin(th2)
    tip_z = -l1 * np.cos(th1) - l2 * np.cos(th2)
    d2 = tip_x**2 + (tip_z - (l1 + l2)) ** 2
    want = 1.0 - np.mean(np.exp(-d2[:, None] / (2.0 * np.asarray(widths, float) ** 2)), axis=1)
    np.testing.assert_allclose(cost.evaluate(v), want, rtol=0, atol=1e-12)
    # both links upright costs nothing; hanging straight down is the farthest point
    up = [0.0, 0.0, -1.0, 0.0, -1.0] if cart else [0.0, -1.0, 0.0, -1.0]
    assert cost.evaluate(np.array([up]))[0] == pytest.approx(0.0, abs=1e-15)


def test_links_tip_cost_with_one_link_is_the_pole_cost():
    for a, b in [
        (links_tip_cost([0.7], [0.3, 0.5]), pendulum_tip_cost(0.7, [0.3, 0.5])),
        (links_tip_cost([0.5], 0.25, cart=True), cartpole_tip_cost(0.5, 0.25)),
    ]:
        np.testing.assert_allclose(a.W, b.W, atol=1e-15)
        np.testing.assert_array_equal(a.z, b.z)
        np.testing.assert_array_equal(a.widths, b.widths)
    with pytest.raises(ValueError, match="lengths must be positive"):
        links_tip_cost([0.5, -0.1], 0.5)
