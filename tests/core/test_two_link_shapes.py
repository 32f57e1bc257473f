"""The blocks and the whole J(θ), dJ/dθ at the two-link systems' shapes.

Double pendulum: D = 4 states with 2 angles (augmented state of 6), F = 2 controls with their
own bounds; pendubot: the same state, F = 1; cart-double-pendulum: D = 6 with 2 angles
(augmented 8), F = 1. Finite differences and Monte Carlo as in test_trig.py, test_policy.py
and test_propagate.py (the comparison measures are the same; see their docstrings).
"""

from __future__ import annotations

import numpy as np
import pytest

from core.chain import Joint, append
from core.cost import embed, links_tip_cost
from core.dataset import InputMap, augment, training_data
from core.gp import GP, MODES, GPBlock
from core.learn import augmented_gaussian
from core.policy import LinearPolicy, RBFPolicy, init_rbf_policy
from core.propagate import predict_trajectory
from core.rollout import random_controller, run_trial
from core.squash import SinSquash
from core.systems import make_system
from core.trig import TrigBlock
from tests.blockcheck import assert_psd, fd_block, mc_check, random_gaussian
from tests.core.test_policy import _check_fd, _rbf, _rbf_exact
from tests.core.test_propagate import _check_gradient, _fd5

SHAPES = {  # name: (D, angle indices, F)
    "double_pendulum": (4, (2, 3), 2),
    "pendubot": (4, (2, 3), 1),
    "cart_double_pendulum": (6, (4, 5), 1),
}


def _state_gaussian(rng, D, angles, spread=0.8):
    """A correlated Gaussian over the state, the angles wide (several radians of spread)."""
    m, s = random_gaussian(rng, D, scale=spread)
    m[list(angles)] = rng.uniform(-np.pi, np.pi, len(angles))
    return m, s


# ----------------------------------------------------------------------------- trig augmentation
@pytest.mark.parametrize("name", list(SHAPES))
def test_augmented_state_moments_mc(name):
    """The whole joint of [x, sin θ1, cos θ1, sin θ2, cos θ2] against Monte Carlo: every cross
    moment (between the two angles' sines and cosines and with the other states) is exact."""
    D, angles, _ = SHAPES[name]
    rng = np.random.default_rng(list(SHAPES).index(name))
    m, s = _state_gaussian(rng, D, angles)
    joint, mom = append(Joint.start(m, s), TrigBlock(), np.asarray(angles))
    # the appended block's own moments (E = 4 outputs of 2 correlated angles)
    a = list(angles)
    mc_check(mom, m[a], s[np.ix_(a, a)], lambda th: augment(th, (0, 1)), rng)
    # and the whole joint, state and features together
    x = rng.multivariate_normal(m, s, size=200_000)
    v = np.column_stack([x, augment(x[:, a], (0, 1))])
    n = len(v)
    se_m = v.std(0) / np.sqrt(n)
    assert np.all(np.abs(joint.m - v.mean(0)) <= 4 * se_m + 1e-12)
    vc = v - v.mean(0)
    prod = vc[:, :, None] * vc[:, None, :]
    se_s = prod.std(0) / np.sqrt(n)
    assert np.all(np.abs(joint.s - prod.mean(0)) <= 4 * se_s + 1e-9)
    assert_psd(joint.s)


@pytest.mark.parametrize("seed", [0, 1])
def test_trig_of_two_angles_fd_at_wide_correlated_angles(seed):
    rng = np.random.default_rng(30 + seed)
    m, s = random_gaussian(rng, 2, scale=1.2)
    s[0, 1] = s[1, 0] = 0.9 * np.sqrt(s[0, 0] * s[1, 1])  # strongly correlated links
    block = TrigBlock()
    err = fd_block(lambda a, b: block(a, b), m, s, block(m, s, grad=True).d)
    assert max(err.values()) <= 1e-6, err


def test_augmented_gaussian_order_and_start():
    """The policy input of the double pendulum: [θ̇1, θ̇2, sin θ1, cos θ1, sin θ2, cos θ2]; at the
    hanging start cos θ ≈ 1 and the velocities keep their variance."""
    imap = InputMap(4, 2, (2, 3))
    mu0 = np.zeros(4)
    S0 = np.diag([0.1, 0.1, 0.01, 0.01]) ** 2
    m, s = augmented_gaussian(mu0, S0, imap)
    assert m.shape == (6,) and s.shape == (6, 6)
    np.testing.assert_allclose(m, [0, 0, 0, np.exp(-0.5e-4), 0, np.exp(-0.5e-4)], atol=1e-15)
    np.testing.assert_allclose(np.diag(s)[:2], [0.01, 0.01], atol=1e-15)


# ----------------------------------------------------------------------------- policies
@pytest.mark.parametrize("n_b, D, F, seed", [(8, 6, 2, 40), (8, 8, 1, 41), (6, 6, 1, 42)])
def test_rbf_policy_at_two_link_shapes_fd_and_mc(n_b, D, F, seed):
    rng = np.random.default_rng(seed)
    pol = _rbf(rng, n_b, D, F)
    m, s = random_gaussian(rng, D, scale=0.4)
    _check_fd(pol, m, s, h_params=1.5e-3)
    mom = pol(m, s)
    assert mom.M.shape == (F,) and mom.C.shape == (D, F)
    mc_check(mom, m, s, lambda x: _rbf_exact(x, pol.centres, pol.targets, pol.log_ell), rng)


def test_squash_with_two_different_bounds_fd_and_mc():
    """The double pendulum's two torques, each squashed onto its own bound (here 2 and 0.5)."""
    rng = np.random.default_rng(43)
    sq = SinSquash(np.array([2.0, 0.5]))
    m, s = random_gaussian(rng, 2, scale=0.7)
    err = fd_block(lambda a, b: sq(a, b), m, s, sq(m, s, grad=True).d)
    assert max(err.values()) <= 1e-6, err
    u_max = np.array([2.0, 0.5])
    mc_check(sq(m, s), m, s, lambda y: u_max * (9 * np.sin(y) + np.sin(3 * y)) / 8, rng)
    # every control stays within its own bound whatever the input
    y = rng.normal(0, 10, size=(1000, 2))
    u = u_max * (9 * np.sin(y) + np.sin(3 * y)) / 8
    assert np.all(np.abs(u) <= u_max + 1e-15)


# ----------------------------------------------------------------------------- whole J and dJ/dθ
def _problem(name: str, policy_kind: str, seed: int = 0):
    """A GP (fixed, plausible hyperparameters) on one random trial of the system, its tip
    cost (widened so the gradient is not saturated), and a small policy."""
    rng = np.random.default_rng(seed)
    system = make_system(name, init_std=0.1, noise_std=0.01)
    D, F = system.D, system.F
    imap = InputMap(D, F, system.angle_indices)
    trial = run_trial(system, random_controller(rng, system.u_max), 20, rng)
    X, Y = training_data([trial], system.angle_indices, tuple(range(D)))
    log_ell = np.log(np.std(X, 0) * 2.0 + 0.3)[None, :].repeat(D, 0)
    gp = GP(X, Y, log_ell, np.log(np.std(Y, 0) + 0.1), np.log(np.std(Y, 0) * 0.05 + 1e-3))
    n_free = len(imap.nonangle_indices)
    cart = name == "cart_double_pendulum"
    idx = ([0] if cart else []) + list(range(n_free, n_free + 4))
    cost = embed(links_tip_cost(system.link_lengths, 1.5, cart=cart), idx, imap.D_aug)
    mu0, S0 = np.zeros(D), 0.1**2 * np.eye(D)
    if policy_kind == "rbf":
        m_aug, _ = augmented_gaussian(mu0, S0, imap)
        policy = init_rbf_policy(
            rng, m_aug, 0.3**2 * np.eye(imap.D_aug), 3, F, np.log(np.full(imap.D_aug, 0.8)), 0.5
        )
    else:
        policy = LinearPolicy(0.3 * rng.standard_normal((F, imap.D_aug)), 0.1 * np.ones(F))
    return system, imap, gp, cost, policy, mu0, S0


CASES = [("double_pendulum", kind, mode) for kind in ("rbf", "linear") for mode in MODES] + [
    ("pendubot", "rbf", "moment_matching"),
    ("cart_double_pendulum", "rbf", "moment_matching"),
    ("cart_double_pendulum", "linear", "linearization"),
]


@pytest.mark.parametrize("name, kind, mode", CASES)
def test_dJdp_matches_finite_differences_at_two_link_shapes(name, kind, mode):
    """Whole J and dJ/dθ over 8 steps (4 states / 2 angles / 2 controls for the double
    pendulum) against five-point finite differences."""
    H = 8
    system, imap, gp, cost, policy, mu0, S0 = _problem(name, kind)
    dyn = GPBlock(gp, mode)

    def J(p):
        return predict_trajectory(
            policy.with_params(p), system.u_max, dyn, cost, imap, mu0, S0, H
        ).J

    pred = predict_trajectory(policy, system.u_max, dyn, cost, imap, mu0, S0, H, grad=True)
    assert pred.mu.shape == (H + 1, system.D) and pred.Sigma.shape == (H + 1, system.D, system.D)
    assert pred.dJdp.shape == (policy.n_params,)
    assert pred.J == pytest.approx(J(policy.params), rel=1e-12)
    assert 0.0 < pred.J < H
    for t in range(H + 1):
        assert_psd(pred.Sigma[t])
    _check_gradient(pred.dJdp, _fd5(J, policy.params))


def test_rbf_policy_outputs_are_used_separately():
    """With two controls, each output's pseudo-targets move only that control's mean."""
    system, imap, gp, cost, policy, mu0, S0 = _problem("double_pendulum", "rbf")
    assert isinstance(policy, RBFPolicy) and policy.F == 2
    m, s = augmented_gaussian(mu0, S0, imap)
    base = policy(m, s).M
    targets = policy.targets.copy()
    targets[:, 1] += 0.5
    moved = RBFPolicy(policy.centres, targets, policy.log_ell)(m, s).M
    assert moved[0] == pytest.approx(base[0], abs=1e-12) and moved[1] != pytest.approx(base[1])
