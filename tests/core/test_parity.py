"""Parity with the MATLAB reference: the policy's output-variance jitter (docs/parity.md).

The reference adds 1e-6 to the diagonal of the RBF policy's pre-squash output covariance (in
its gp2/gp2d, before the sine squashing of conCat/gSat); ``policy.variance_jitter`` lets a
user do the same (:class:`core.policy.VarianceJitter`, default 0: not added). These tests
check the block, its derivatives, and J on a fixed one-step problem against a value computed
here from the closed-form scalar moments, independently of the blocks.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.dataset import InputMap
from core.gp import GPBlock
from core.learn import PolicyProblem
from core.policy import LinearPolicy, RBFPolicy, VarianceJitter
from core.propagate import predict_trajectory
from tests.blockcheck import fd_block_5pt, fd_params_5pt, random_gaussian
from tests.core.test_propagate import _check_gradient, _fd5, _problem

REFERENCE_JITTER = 1e-6


def test_variance_jitter_adds_a_constant_to_the_output_variance_only():
    """S + j I; M, C and every derivative are those of the bare policy (j is a constant)."""
    rng = np.random.default_rng(0)
    pol = RBFPolicy(rng.normal(size=(6, 3)), rng.normal(size=(6, 2)), np.log([0.8, 1.0, 0.7]))
    m, s = random_gaussian(rng, 3, scale=0.4)
    bare = pol(m, s, grad=True)
    jit = VarianceJitter(pol, REFERENCE_JITTER)(m, s, grad=True)
    assert np.array_equal(jit.S, bare.S + REFERENCE_JITTER * np.eye(2))
    assert np.array_equal(jit.M, bare.M) and np.array_equal(jit.C, bare.C)
    for name in ("dMdm", "dMds", "dSdm", "dSds", "dCdm", "dCds", "dMdp", "dSdp", "dCdp"):
        assert np.array_equal(getattr(jit.d, name), getattr(bare.d, name)), name
    # without derivatives the bare policy's plain moments + j I; the parameters are the policy's
    plain = VarianceJitter(pol, REFERENCE_JITTER)(m, s)
    assert np.array_equal(plain.S, pol(m, s).S + REFERENCE_JITTER * np.eye(2)) and plain.d is None
    wrapped = VarianceJitter(pol, REFERENCE_JITTER)
    assert wrapped.n_params == pol.n_params and np.array_equal(wrapped.params, pol.params)
    p = pol.params + 0.01
    assert np.array_equal(wrapped.with_params(p)(m, s).M, pol.with_params(p)(m, s).M)
    assert wrapped.with_params(p).jitter == REFERENCE_JITTER


@pytest.mark.parametrize("jitter", [-1e-6, np.inf, np.nan])
def test_variance_jitter_must_be_finite_and_not_negative(jitter):
    pol = LinearPolicy(np.ones((1, 2)), np.zeros(1))
    with pytest.raises(ValueError, match="jitter"):
        VarianceJitter(pol, jitter)


def test_variance_jitter_derivatives_fd():
    """Input and parameter derivatives of the jittered RBF policy against 5-point FD."""
    rng = np.random.default_rng(3)
    pol = VarianceJitter(
        RBFPolicy(1.5 * rng.normal(size=(8, 3)), rng.normal(size=(8, 2)), np.log([0.7, 0.9, 1.0])),
        REFERENCE_JITTER,
    )
    m, s = random_gaussian(rng, 3, scale=0.4)
    mom = pol(m, s, grad=True)
    err = fd_block_5pt(lambda a, b: pol(a, b), m, s, mom.d)
    assert max(err.values()) <= 1e-6, err
    err = fd_params_5pt(lambda p: pol.with_params(p)(m, s), pol.params, mom.d, h=1.5e-3)
    assert max(err.values()) <= 1e-6, err


def test_dJdp_with_the_reference_jitter_matches_finite_differences():
    """dJ/dθ over 10 steps of the cart-pole with the jitter on, against 5-point FD."""
    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=4)
    problem = PolicyProblem(
        system.u_max, GPBlock(gp), cost, imap, mu0, S0, 10, variance_jitter=REFERENCE_JITTER
    )
    pred = problem.predict(policy, grad=True)
    assert pred.J != problem_without_jitter(problem).predict(policy).J
    g_fd = _fd5(lambda p: problem.predict(policy.with_params(p)).J, policy.params)
    _check_gradient(pred.dJdp, g_fd)


def problem_without_jitter(problem: PolicyProblem) -> PolicyProblem:
    """The same problem with ``variance_jitter = 0``."""
    return PolicyProblem(
        problem.u_max,
        problem.dynamics,
        problem.cost,
        problem.imap,
        problem.mu0,
        problem.Sigma0,
        problem.H,
        problem.exploration,
    )


# --- J of a fixed one-step problem, computed by hand ---------------------------------------

# one state x (no angle), one control; x0 ~ N(M0, V0)
M0, V0 = 0.3, 0.2**2
C_POL, Y_POL, ELL = -0.4, 1.2, 0.9  # one basis function: centre, pseudo-target, length scale
SN2 = 1e-4  # the policy's fixed noise variance (sf2 = 1)
U_MAX = 2.0
A_DYN, B_DYN = -0.3, 0.25  # a linear "model": Δ = A_DYN x + B_DYN u
Z_COST, W_COST = 0.5, 1.0 / 0.6**2  # saturating cost 1 - exp(-W (x - z)^2 / 2)


def _closed_form_J(jitter: float) -> float:
    """E[c(x_1)] from the scalar closed forms (docs/maths.md §rbf-policy, §sine-squashing, §costs).

    Steps
    -----
    1) policy output y = β k(x, c) with β = y_c / (1 + sn2): its mean, variance (+ jitter)
       and cov[x, y] from the Gaussian integrals of one SE basis function;
    2) u = u_max (9 sin y + sin 3y) / 8: mean, variance and cov[y, u] (Stein's lemma), and
       cov[x, u] = cov[x, y] cov[y, u] / var[y] (x and y jointly Gaussian);
    3) x_1 = (1 + A) x + B u: mean and variance;
    4) E[c(x_1)] = 1 - (1 + v W)^{-1/2} exp(-W (m - z)^2 / (2 (1 + v W))).
    """
    # 1) policy output
    beta = Y_POL / (1.0 + SN2)
    l2, d = ELL**2, M0 - C_POL
    my = beta / np.sqrt(1 + V0 / l2) * np.exp(-(d**2) / (2 * (V0 + l2)))
    Ey2 = beta**2 / np.sqrt(1 + 2 * V0 / l2) * np.exp(-(d**2) / (2 * V0 + l2))
    vy = Ey2 - my**2 + jitter
    cxy = my * V0 * (C_POL - M0) / (V0 + l2)

    # 2) squashing: E[sin(k y)] = e^{-k^2 v/2} sin(k m), E[cos(k y)] = e^{-k^2 v/2} cos(k m)
    def es(k):
        return np.exp(-(k**2) * vy / 2) * np.sin(k * my)

    def ec(k):
        return np.exp(-(k**2) * vy / 2) * np.cos(k * my)

    a, b = 9 * U_MAX / 8, U_MAX / 8
    mu = a * es(1) + b * es(3)
    # sin p sin q = (cos(p - q) - cos(p + q)) / 2
    Eu2 = a**2 * (1 - ec(2)) / 2 + b**2 * (1 - ec(6)) / 2 + 2 * a * b * (ec(2) - ec(4)) / 2
    vu = Eu2 - mu**2
    cyu = vy * (a * ec(1) + 3 * b * ec(3))
    cxu = cxy * cyu / vy
    # 3) next state
    m1 = (1 + A_DYN) * M0 + B_DYN * mu
    v1 = (1 + A_DYN) ** 2 * V0 + B_DYN**2 * vu + 2 * (1 + A_DYN) * B_DYN * cxu
    # 4) expected cost
    return 1 - np.exp(-W_COST * (m1 - Z_COST) ** 2 / (2 * (1 + v1 * W_COST))) / np.sqrt(
        1 + v1 * W_COST
    )


def _one_step_problem(jitter: float) -> tuple[PolicyProblem, RBFPolicy]:
    from core.cost import SaturatingCost

    policy = RBFPolicy(np.array([[C_POL]]), np.array([[Y_POL]]), np.log([ELL]), sn2=SN2)
    dynamics = LinearPolicy(np.array([[A_DYN, B_DYN]]), np.zeros(1))  # a linear block on [x, u]
    cost = SaturatingCost(np.array([[W_COST]]), np.array([Z_COST]))
    problem = PolicyProblem(
        np.array([U_MAX]),
        dynamics,
        cost,
        InputMap(1, 1, ()),
        np.array([M0]),
        np.array([[V0]]),
        1,
        variance_jitter=jitter,
    )
    return problem, policy


def test_J_with_the_reference_jitter_equals_the_hand_computed_value():
    """J (H = 1) with 1e-6 and with 0 equals the closed form, and so does their difference."""
    J = {}
    for jitter in (0.0, REFERENCE_JITTER):
        problem, policy = _one_step_problem(jitter)
        J[jitter] = problem.predict(policy).J
        assert J[jitter] == pytest.approx(_closed_form_J(jitter), rel=1e-13, abs=1e-15)
    expected = _closed_form_J(REFERENCE_JITTER) - _closed_form_J(0.0)
    assert abs(expected) > 1e-9  # the jitter is visible in J
    assert J[REFERENCE_JITTER] - J[0.0] == pytest.approx(expected, rel=1e-6)
    # the same through predict_trajectory with the wrapped policy
    problem, policy = _one_step_problem(0.0)
    direct = predict_trajectory(
        VarianceJitter(policy, REFERENCE_JITTER),
        problem.u_max,
        problem.dynamics,
        problem.cost,
        problem.imap,
        problem.mu0,
        problem.Sigma0,
        1,
    )
    assert direct.J == J[REFERENCE_JITTER]
