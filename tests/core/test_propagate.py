"""Long-term prediction: J(θ) and dJ/dθ over the whole horizon against finite differences.

Every combination the issue names is covered: linear and RBF policies, the cart-pole and
pendulum tip costs, and the three propagation modes of the GP. The problems are small (a GP
on one short trial, 4 basis functions) so the full 40-step horizon stays cheap; the cost
widths are wider than the published ones so that the gradient is not saturated to zero.

How the gradient is compared: J is a sum over 40 steps of moment matching and carries
rounding noise of about 1e-12 relative, so a finite difference cannot resolve a component
that is a thousandth of the largest to 1e-6 of itself. The whole-horizon check is therefore
the norm-wise relative error ||g - g_fd|| / ||g_fd|| <= 1e-6 (the measure of MATLAB PILCO's
checkgrad), together with every component within 1e-4 relative (absolute floor 1e-6 of the
largest). The blocks themselves are checked component-wise to 1e-6 in their own tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.chain import Joint, append, linear
from core.cost import cartpole_tip_cost, embed, pendulum_tip_cost
from core.dataset import InputMap, training_data
from core.gp import GP, MODES, GPBlock
from core.policy import LinearPolicy, init_rbf_policy
from core.propagate import predict_trajectory
from core.rollout import random_controller, run_trial
from core.squash import SinSquash
from core.systems import make_system
from core.trig import TrigBlock
from tests.blockcheck import assert_psd, max_rel_err

H = 40


def _check_gradient(g: np.ndarray, g_fd: np.ndarray) -> None:
    """Norm-wise relative error <= 1e-6 and component-wise <= 1e-4 (module docstring)."""
    assert np.linalg.norm(g - g_fd) <= 1e-6 * np.linalg.norm(g_fd), (g, g_fd)
    assert max_rel_err(g, g_fd) <= 1e-4, (g, g_fd)


def _fd5(J, p: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """Five-point central differences of a scalar function (truncation error O(h^4))."""
    return np.array(
        [
            (8 * (J(p + e) - J(p - e)) - (J(p + 2 * e) - J(p - 2 * e))) / (12 * h)
            for e in h * np.eye(p.size)
        ]
    )


def _problem(name: str, policy_kind: str, seed: int = 0):
    """A GP trained (fixed, plausible hyperparameters) on one random trial, and a policy."""
    rng = np.random.default_rng(seed)
    system = make_system(name, dt=0.1, init_std=0.1, noise_std=0.01)
    D, F = len(system.state_names), len(system.control_names)
    imap = InputMap(D, F, system.angle_indices)
    trial = run_trial(system, random_controller(rng, system.u_max), 30, rng)
    X, Y = training_data([trial], system.angle_indices, tuple(range(D)))
    log_ell = np.log(np.std(X, 0) * 2.0 + 0.3)[None, :].repeat(D, 0)
    gp = GP(X, Y, log_ell, np.log(np.std(Y, 0) + 0.1), np.log(np.std(Y, 0) * 0.05 + 1e-3))
    mu0 = np.zeros(D)
    S0 = 0.1**2 * np.eye(D)
    if name == "cartpole":
        cost = embed(cartpole_tip_cost(0.5, 1.0), [0, 3, 4], imap.D_aug)
    else:
        cost = embed(pendulum_tip_cost(1.0, 2.0), [1, 2], imap.D_aug)
    if policy_kind == "rbf":
        m_aug = np.r_[np.zeros(D - 1), 0.0, 1.0]
        # centres spread by 0.3: with 0.1 the GP-mean policy's K + sn2 I has a condition
        # number ~3e3 (weights ~3e2) and the 40-step finite differences lose the 1e-6
        s_aug = 0.3**2 * np.eye(imap.D_aug)
        policy = init_rbf_policy(
            rng, m_aug, s_aug, 4, F, np.log(np.full(imap.D_aug, 0.8)), target_std=0.5
        )
    else:
        policy = LinearPolicy(0.3 * rng.standard_normal((F, imap.D_aug)), 0.1 * np.ones(F))
    return system, imap, gp, cost, policy, mu0, S0


CASES = [
    (name, kind, mode)
    for name in ("cartpole", "pendulum")
    for kind in ("rbf", "linear")
    for mode in MODES
]


@pytest.mark.parametrize("name, kind, mode", CASES)
def test_dJdp_matches_finite_differences_over_40_steps(name, kind, mode):
    system, imap, gp, cost, policy, mu0, S0 = _problem(name, kind)
    dyn = GPBlock(gp, mode)

    def J(p):
        return predict_trajectory(
            policy.with_params(p), system.u_max, dyn, cost, imap, mu0, S0, H
        ).J

    p = policy.params
    pred = predict_trajectory(policy, system.u_max, dyn, cost, imap, mu0, S0, H, grad=True)
    # the same J with and without derivatives, bit for bit: both paths take the same products
    # for the values (core.kernels.se_moments computes S from the same sums either way)
    assert pred.J == J(p)
    _check_gradient(pred.dJdp, _fd5(J, p))


def test_exploration_term_gradient():
    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=1)
    dyn = GPBlock(gp, "moment_matching")
    b = -0.2

    def J(p):
        return predict_trajectory(
            policy.with_params(p), system.u_max, dyn, cost, imap, mu0, S0, 10, exploration=b
        ).J

    pred = predict_trajectory(
        policy, system.u_max, dyn, cost, imap, mu0, S0, 10, exploration=b, grad=True
    )
    base = predict_trajectory(policy, system.u_max, dyn, cost, imap, mu0, S0, 10)
    assert pred.J == pytest.approx(base.J + b * np.sqrt(base.cost_var[1:]).sum(), rel=1e-12)
    _check_gradient(pred.dJdp, _fd5(J, policy.params))


def test_one_step_equals_blocks_composed_by_hand():
    """The first predicted step equals one step of the prediction assembled from the blocks.

    See docs/maths.md §long-term-prediction.
    """
    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=2)
    dyn = GPBlock(gp, "moment_matching")
    pred = predict_trajectory(policy, system.u_max, dyn, cost, imap, mu0, S0, 1)
    joint = Joint.start(mu0, S0)
    joint, _ = append(joint, TrigBlock(), np.array([3]))
    aug = np.array([0, 1, 2, 4, 5])
    joint, _ = append(joint, policy, aug)
    joint, _ = append(joint, SinSquash(system.u_max), np.array([6]))
    joint, delta = append(joint, dyn, np.r_[aug, 7])
    # Σ_{t+1} = Σ_t + S_Δ + cov[x, Δ] + cov[Δ, x], with cov[x, Δ] read off the joint
    cov_x_delta = joint.s[:4, 8:12]
    assert np.allclose(pred.mu[1], mu0 + delta.M, atol=1e-13)
    assert np.allclose(pred.Sigma[1], S0 + delta.S + cov_x_delta + cov_x_delta.T, atol=1e-13)
    nxt = linear(joint, np.hstack([np.eye(4), np.zeros((4, 4)), np.eye(4)]))
    assert np.allclose(pred.Sigma[1], nxt.s, atol=1e-13)


@pytest.mark.parametrize("mode", MODES)
def test_reverse_mode_gradient_equals_forward_mode_composed_from_the_blocks(mode):
    """dJ/dθ of the backward sweep equals forward mode (core.chain.append / linear carrying
    dm, ds through every step, docs/maths.md §forward-mode-gradient) on the same blocks, to
    rounding, with the exploration term's variance derivative.
    """
    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=3)
    dyn, b, T = GPBlock(gp, mode), -0.2, 6
    pred = predict_trajectory(
        policy, system.u_max, dyn, cost, imap, mu0, S0, T, exploration=b, grad=True
    )
    P, D = policy.n_params, imap.D
    joint, dJ = Joint.start(mu0, S0, P), np.zeros(P)
    for t in range(T + 1):
        joint, _ = append(joint, TrigBlock(), np.array([3]), grad=True)
        aug = np.array([0, 1, 2, 4, 5])
        joint, _ = append(joint, cost, aug, grad=True)
        if t > 0:  # J += E[c] + b std[c]
            c = joint.N - 1
            dJ += joint.dm[c] + b / (2 * np.sqrt(joint.s[c, c])) * joint.ds[c, c]
        if t == T:
            break
        joint, _ = append(joint, policy, aug, grad=True, param_slice=slice(0, P))
        joint, _ = append(joint, SinSquash(system.u_max), np.array([joint.N - 1]), grad=True)
        joint, _ = append(joint, dyn, np.r_[aug, joint.N - 1], grad=True)
        A = np.zeros((D, joint.N))
        A[:, :D] = np.eye(D)
        A[np.arange(D), np.arange(joint.N - D, joint.N)] = 1.0
        joint = linear(joint, A)
        np.testing.assert_allclose(joint.m, pred.mu[t + 1], rtol=1e-13, atol=1e-15)
    assert np.abs(dJ).max() > 1e-2
    np.testing.assert_allclose(pred.dJdp, dJ, rtol=1e-9, atol=1e-12 * np.abs(dJ).max())


@pytest.mark.parametrize("mode", MODES)
def test_predicted_covariances_are_psd(mode):
    system, imap, gp, cost, policy, mu0, S0 = _problem("pendulum", "rbf", seed=3)
    pred = predict_trajectory(policy, system.u_max, GPBlock(gp, mode), cost, imap, mu0, S0, H)
    assert pred.mu.shape == (H + 1, 2) and pred.Sigma.shape == (H + 1, 2, 2)
    for S in pred.Sigma:
        assert_psd(S)
    assert np.all((pred.cost_mean >= 0) & (pred.cost_mean <= 1))
    assert pred.J == pytest.approx(pred.cost_mean[1:].sum(), rel=1e-12)


def test_prediction_tracks_monte_carlo_through_the_true_model_on_one_step():
    """Sanity against sampling: one step of the chain, policy + squash + GP mean, by MC."""
    system, imap, gp, cost, policy, mu0, S0 = _problem("pendulum", "rbf", seed=4)
    pred = predict_trajectory(policy, system.u_max, GPBlock(gp, "mean"), cost, imap, mu0, S0, 1)
    rng = np.random.default_rng(5)
    x = rng.multivariate_normal(mu0, S0, size=200_000)
    from core.dataset import augment
    from core.gp import predict

    xa = augment(x, system.angle_indices)
    u = SinSquash(system.u_max).evaluate(policy.evaluate(xa))
    x1 = x + predict(gp, np.hstack([xa, u])).mean
    # the joint (x, u) is not Gaussian, so the chain is approximate: agreement to a few %
    assert np.allclose(pred.mu[1], x1.mean(0), atol=0.02 * np.abs(x1).max())
    assert np.allclose(pred.Sigma[1], np.cov(x1.T), rtol=0.1, atol=1e-4)


def test_squash_option_changes_the_prediction_and_keeps_the_gradient():
    """``squash=SineSquash``: the pure sine, with dJ/dθ still exact; None is SinSquash."""
    from core.squash import SineSquash

    system, imap, gp, cost, policy, mu0, S0 = _problem("pendulum", "rbf")
    dyn = GPBlock(gp, "moment_matching")
    args = (system.u_max, dyn, cost, imap, mu0, S0, H)
    default = predict_trajectory(policy, *args)
    explicit = predict_trajectory(policy, *args, squash=SinSquash(system.u_max))
    assert default.J == explicit.J
    sine = SineSquash(system.u_max)
    pred = predict_trajectory(policy, *args, grad=True, squash=sine)
    assert abs(pred.J - default.J) > 1e-6

    def J(p):
        return predict_trajectory(policy.with_params(p), *args, squash=sine).J

    # h = 3e-4: with h = 1e-4, J's rounding noise (about 1e-12 relative, module docstring)
    # put the smallest components (1/340 of the largest) 1.1-1.3e-4 off; measured on this
    # problem, the largest component-wise error was 1.2e-4 at h = 3e-5, 1.1e-4 at 1e-4,
    # 7e-6 at 3e-4 and 3e-5 at 1e-3 (the stencil's truncation error from there on)
    _check_gradient(pred.dJdp, _fd5(J, policy.params, h=3e-4))
