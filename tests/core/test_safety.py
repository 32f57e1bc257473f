"""The risk block (core.safety): log P(state in box), its derivatives, MC, and log Q over a horizon.

Derivatives are compared component-wise with central finite differences (the relative
tolerance 1e-6 of every block, absolute floor relative to the array's scale, tests.blockcheck);
the probabilities with Monte Carlo (within 3 standard errors); ``d log Q/dθ`` and the safe
objective's gradient over a horizon with the norm-wise check of tests/core/test_propagate.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from core.gp import GPBlock
from core.learn import safe_objective
from core.propagate import predict_trajectory
from core.safety import BoxConstraints, log_box_probability
from tests.blockcheck import max_rel_err, random_gaussian, sym_directions
from tests.core.test_propagate import _check_gradient, _fd5, _problem


def _fd_risk(box: BoxConstraints, m: np.ndarray, s: np.ndarray, h: float):
    """Central differences of log P along each mean entry and symmetric covariance direction."""
    N = m.size
    gm = np.zeros(N)
    gs = np.zeros((N, N))
    for k in range(N):
        e = np.zeros(N)
        e[k] = h
        gm[k] = (box(m + e, s).log_p - box(m - e, s).log_p) / (2 * h)
    for i, j, E in sym_directions(N):
        g = (box(m, s + h * E).log_p - box(m, s - h * E).log_p) / (2 * h)
        gs[i, j] = gs[j, i] = g
    return gm, gs


def _boxes(N: int):
    """One-dimensional, one-sided, several-dimensional and linear-functional boxes."""
    e0 = np.eye(N)[0]
    return [
        BoxConstraints(e0[None], [-0.4], [0.4]),
        BoxConstraints(e0[None], [0.0], [np.inf]),
        BoxConstraints(np.eye(N)[:2], [-1.0, -np.inf], [0.5, 0.8]),
        BoxConstraints(np.array([[1.0, 0.5, 0.0], [0.0, 0.0, -0.5]]), [-0.6, -0.2], [0.6, 1.0]),
    ]


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shift", [0.0, 1.5, 12.0, -40.0])
@pytest.mark.parametrize("k", range(4))
def test_derivatives_match_finite_differences(seed, shift, k):
    """Near and far boxes (shift moves the mean up to 40 units, ~100 std, from the box)."""
    rng = np.random.default_rng(seed)
    m, s = random_gaussian(rng, 3, scale=0.4)
    m = m + shift
    box = _boxes(3)[k]
    rv = box(m, s, grad=True)
    assert np.isfinite(rv.log_p) and np.all(np.isfinite(rv.dm)) and np.all(np.isfinite(rv.ds))
    assert np.allclose(rv.ds, rv.ds.T)
    # the step scales with the size of the derivatives so far boxes stay in the linear regime
    h = 1e-6 / max(1.0, np.abs(rv.dm).max() / 10)
    gm, gs = _fd_risk(box, m, s, h)
    assert max_rel_err(rv.dm, gm) <= 1e-6, (rv.dm, gm)
    assert max_rel_err(rv.ds, gs) <= 1e-6, (rv.ds, gs)
    no_grad = box(m, s)
    assert no_grad.log_p == rv.log_p and no_grad.dm is None


def test_one_dimension_is_the_difference_of_normal_cdfs_with_the_standard_deviation():
    """Exact: Φ((b−μ)/σ) − Φ((a−μ)/σ) with σ the standard deviation (not the variance)."""
    box = BoxConstraints([[1.0, 0.0]], [-0.4], [0.4])
    m = np.array([0.1, 3.0])
    s = np.array([[0.09, 0.02], [0.02, 0.5]])
    expected = norm.cdf((0.4 - 0.1) / 0.3) - norm.cdf((-0.4 - 0.1) / 0.3)
    assert np.exp(box(m, s).log_p) == pytest.approx(expected, rel=1e-13)


def test_far_boxes_give_finite_logs_and_no_nan():
    """A box 100 standard deviations away: log P ≈ log Φ(-100) (about -5005), no NaN."""
    box = BoxConstraints([[1.0]], [-0.4], [0.4])
    rv = box(np.array([10.4]), np.array([[0.01]]), grad=True)
    assert rv.log_p == pytest.approx(float(norm.logcdf(-100.0)), rel=1e-10)
    assert np.isfinite(rv.dm).all() and np.isfinite(rv.ds).all()
    # and a box far above and far below the mean, both two-sided and one-sided
    for lo, hi in [(50.0, 60.0), (-60.0, -50.0), (50.0, np.inf), (-np.inf, -50.0)]:
        v = log_box_probability(np.array([lo]), np.array([hi]))
        assert np.isfinite(v).all() and v[0] < -1000
    # a box containing nearly all mass: log P ≈ 0 without cancellation to exactly 0 too early
    v = log_box_probability(np.array([-10.0]), np.array([10.0]))
    assert v[0] == pytest.approx(np.log(norm.cdf(10) - norm.cdf(-10)), rel=1e-6)
    assert v[0] < 0


def test_zero_variance_marginal_is_an_indicator():
    box = BoxConstraints([[1.0, 0.0]], [-0.4], [0.4])
    s = np.diag([0.0, 1.0])
    assert box(np.array([0.0, 0.0]), s).log_p == 0.0
    assert box(np.array([0.5, 0.0]), s).log_p == -np.inf


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_per_constraint_probability_matches_monte_carlo(seed):
    """Each marginal P_k within 3 standard errors of the sampled fraction inside."""
    rng = np.random.default_rng(seed)
    m, s = random_gaussian(rng, 3, scale=0.5)
    box = _boxes(3)[3]
    n = 200_000
    x = rng.multivariate_normal(m, s, size=n)
    inside = box.inside(x)
    pk = np.exp(box(m, s).log_pk)
    frac = inside.mean(0)
    se = np.sqrt(pk * (1 - pk) / n)
    assert np.all(np.abs(frac - pk) <= 3 * se + 1e-12), (frac, pk, se)


def test_product_of_marginals_is_exact_for_independent_marginals():
    rng = np.random.default_rng(7)
    m = np.array([0.2, -0.3, 0.0])
    s = np.diag([0.3, 0.5, 0.2]) ** 2
    box = BoxConstraints(np.eye(3), [-0.4, -0.6, -0.1], [0.4, 0.6, np.inf])
    n = 400_000
    inside = box.inside(rng.multivariate_normal(m, s, size=n)).all(1)
    P = np.exp(box(m, s).log_p)
    assert abs(inside.mean() - P) <= 3 * np.sqrt(P * (1 - P) / n)


def test_product_of_marginals_is_a_lower_bound_for_a_centred_box():
    """Šidák: for a box centred on the mean of a correlated Gaussian, Π P_k <= P(all)."""
    rng = np.random.default_rng(8)
    m = np.array([0.1, -0.2])
    s = np.array([[0.25, 0.2], [0.2, 0.25]])
    box = BoxConstraints(np.eye(2), m - 0.4, m + 0.4)
    n = 400_000
    frac = box.inside(rng.multivariate_normal(m, s, size=n)).all(1).mean()
    P = np.exp(box(m, s).log_p)
    assert P < frac - 3 * np.sqrt(frac * (1 - frac) / n)


def test_invalid_boxes_are_refused():
    with pytest.raises(ValueError, match="low"):
        BoxConstraints([[1.0]], [0.5], [0.4])
    with pytest.raises(ValueError, match="non-zero"):
        BoxConstraints([[0.0]], [0.0], [1.0])


def _cartpole_box(imap, low=-0.3, high=0.3):
    """|x| bound on the cart position plus the tip height -l cos θ >= -0.45 (ext. state)."""
    N = imap.D + 2 * len(imap.angle_indices)
    A = np.zeros((2, N))
    A[0, 0] = 1.0
    A[1, imap.D + 1] = -0.5  # cos θ is the second trig entry
    return BoxConstraints(A, [low, -0.45], [high, np.inf], ("x", "tip_y"))


@pytest.mark.parametrize("mode", ["moment_matching", "linearization"])
def test_dlogQ_and_safe_objective_gradients_over_a_horizon(mode):
    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=3)
    dyn = GPBlock(gp, mode)
    box = _cartpole_box(imap)
    T, xi = 15, 3.0

    def pred(p, grad=False):
        return predict_trajectory(
            policy.with_params(p), system.u_max, dyn, cost, imap, mu0, S0, T, risk=box, grad=grad
        )

    p = policy.params
    full = pred(p, grad=True)
    assert full.log_q == pytest.approx(full.log_p_safe[1:].sum(), rel=1e-14)
    assert 0 < full.Q < 1
    _check_gradient(full.dlogq_dp, _fd5(lambda q: pred(q).log_q, p))
    value, g = safe_objective(full, xi)
    assert value == pytest.approx(full.J + xi * (1 - full.Q), rel=1e-14)
    _check_gradient(g, _fd5(lambda q: safe_objective(pred(q), xi)[0], p))
    value, g = safe_objective(full, xi, "-logQ")
    assert value == pytest.approx(full.J - xi * full.log_q, rel=1e-14)
    _check_gradient(g, _fd5(lambda q: safe_objective(pred(q), xi, "-logQ")[0], p))
    # the risk leaves J and dJ/dθ untouched
    plain = predict_trajectory(policy, system.u_max, dyn, cost, imap, mu0, S0, T, grad=True)
    assert plain.J == full.J and np.array_equal(plain.dJdp, full.dJdp)
    assert plain.log_q is None and safe_objective(plain, xi) == (plain.J, plain.dJdp)


def test_per_step_probability_uses_the_predicted_marginals():
    """log P_t equals the box probability of N(μ_t, Σ_t) on the cart position."""
    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "linear", seed=4)
    dyn = GPBlock(gp, "moment_matching")
    N = imap.D + 2
    box = BoxConstraints(np.eye(N)[:1], [-0.3], [0.3])
    pr = predict_trajectory(policy, system.u_max, dyn, cost, imap, mu0, S0, 8, risk=box)
    sd = np.sqrt(pr.Sigma[:, 0, 0])
    expected = norm.cdf((0.3 - pr.mu[:, 0]) / sd) - norm.cdf((-0.3 - pr.mu[:, 0]) / sd)
    assert np.allclose(np.exp(pr.log_p_safe), expected, rtol=1e-10)


def test_guard_probability_matches_monte_carlo_of_the_model():
    """1 - P(x_{t+1} in box) against samples of the GP's one-step prediction at a point."""
    from core.dataset import augment
    from core.gp import predict
    from core.safety import OnlineGuard, extended_state

    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=5)
    # on the states (x and θ themselves): exact; a tip constraint reads the moment-matched
    # Gaussian of cos θ instead, an approximation (docs/maths.md)
    A = np.zeros((2, imap.D + 2))
    A[0, 0] = A[1, 3] = 1.0
    box = BoxConstraints(A, [-0.05, -np.inf], [0.05, 0.45])
    guard = OnlineGuard(gp, imap, box, 0.5)
    x, u = np.array([0.02, 0.3, 0.5, 0.4]), np.array([3.0])
    p = guard.violation_probability(x, u)
    pr = predict(gp, np.concatenate([augment(x, imap.angle_indices), u]))
    rng = np.random.default_rng(0)
    n = 200_000
    nxt = x + pr.mean + rng.standard_normal((n, 4)) * np.sqrt(pr.var + gp.sn2)
    frac = 1 - box.inside(extended_state(nxt, imap.angle_indices)).all(1).mean()
    # the two constraints read x and θ, independent given the point input: the product of
    # the marginals is exact here
    assert 0.01 < p < 0.99
    assert abs(frac - p) <= 3 * np.sqrt(p * (1 - p) / n), (frac, p)
    assert guard.unsafe(x, u) == (p > 0.5, p)


class _Line:
    """A 1-D point mass: x_{t+1} = x_t + u dt, exactly (no noise)."""

    state_names = ("x",)
    control_names = ("u",)
    angle_indices = ()
    u_max = np.array([1.0])
    dt = 0.1

    def reset(self, rng):
        self.x = np.zeros(1)
        return self.x.copy()

    def step(self, u):
        self.x = self.x + 0.1 * np.asarray(u)
        return self.x.copy()


def test_safe_trial_stops_at_the_first_state_outside():
    from core.rollout import run_safe_trial

    trial = run_safe_trial(
        _Line(),
        lambda x: np.array([1.0]),
        20,
        np.random.default_rng(0),
        inside=lambda x: abs(x[0]) <= 0.35,
        stop=True,
    )
    assert trial.violation_step == 4 and trial.stopped and trial.guard_step is None
    assert trial.states.shape == (5, 1) and trial.controls.shape == (4, 1)
    flagged = run_safe_trial(
        _Line(),
        lambda x: np.array([1.0]),
        20,
        np.random.default_rng(0),
        inside=lambda x: abs(x[0]) <= 0.35,
        stop=False,
    )
    assert flagged.violation_step == 4 and not flagged.stopped
    assert flagged.states.shape == (21, 1)


def test_guard_takeover_hands_the_rest_of_the_trial_to_the_backup():
    from core.rollout import run_safe_trial

    def guard(x, u):  # "unsafe" once the next state would pass 0.25
        return bool(x[0] + 0.1 * u[0] > 0.25), 0.9

    trial = run_safe_trial(
        _Line(),
        lambda x: np.array([1.0]),
        20,
        np.random.default_rng(0),
        inside=lambda x: abs(x[0]) <= 0.35,
        stop=True,
        guard=guard,
        backup=lambda x: np.array([0.0]),
    )
    assert trial.guard_step == 2 and trial.guard_probability == 0.9
    assert trial.violation_step is None and not trial.stopped
    assert np.all(trial.controls[:2] == 1.0) and np.all(trial.controls[2:] == 0.0)
    assert trial.states.shape == (21, 1) and np.allclose(trial.states[2:, 0], 0.2)


def test_guard_lookahead_is_the_largest_one_step_risk_along_the_backups_mean_path():
    """lookahead k: the next state under the control, then k - 1 steps of the backup from the
    mean path, each by its one-step predictive; checked against a loop of core.gp.predict."""
    from core.dataset import augment
    from core.gp import predict
    from core.safety import OnlineGuard

    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=5)
    A = np.zeros((1, imap.D + 2))
    A[0, 0] = 1.0
    box = BoxConstraints(A, [-0.2], [0.2])
    u_max = np.array([10.0])

    def backup(x):
        return np.array([-40.0 * x[1]])  # clipped to 10 N by the guard

    x, u = np.array([0.1, 0.8, 0.2, 0.3]), np.array([6.0])
    one = OnlineGuard(gp, imap, box, 0.05)
    g = OnlineGuard(gp, imap, box, 0.05, lookahead=4, backup=backup, u_max=u_max)
    # the independent loop
    risks, z, uj = [], x, u
    for _ in range(4):
        pr = predict(gp, np.concatenate([augment(z, imap.angle_indices), uj]))
        m, sd = z + pr.mean, np.sqrt(pr.var + gp.sn2)
        risks.append(float(norm.cdf((-0.2 - m[0]) / sd[0]) + norm.sf((0.2 - m[0]) / sd[0])))
        z, uj = m, np.clip(backup(m), -u_max, u_max)
    p = g.violation_probability(x, u)
    assert p == pytest.approx(max(risks), rel=1e-9, abs=1e-15)
    assert one.violation_probability(x, u) == pytest.approx(risks[0], rel=1e-9, abs=1e-15)
    assert p >= one.violation_probability(x, u)
    assert max(risks[1:]) > risks[0]  # the case tested: the risk lies beyond the next step
    # lookahead 1 with a backup given is the one-step guard
    same = OnlineGuard(gp, imap, box, 0.05, lookahead=1, backup=backup, u_max=u_max)
    assert same.violation_probability(x, u) == one.violation_probability(x, u)
    with pytest.raises(ValueError, match="needs the backup controller"):
        OnlineGuard(gp, imap, box, 0.05, lookahead=2)
    with pytest.raises(ValueError, match="integer >= 1"):
        OnlineGuard(gp, imap, box, 0.05, lookahead=0, backup=backup)


@pytest.mark.parametrize("kind", ["full", "sparse"])
def test_guard_point_prediction_equals_the_gp_prediction(kind):
    """The guard's batched point prediction is core.gp.predict's, for a full GP and for a
    sparse one (whose kernel expansion runs over its pseudo-inputs, not its n inputs)."""
    from core.gp import predict
    from core.safety import OnlineGuard
    from core.sparse import SparseGP

    system, imap, gp, cost, policy, mu0, S0 = _problem("cartpole", "rbf", seed=6)
    if kind == "sparse":
        gp = SparseGP(gp.X, gp.Y, gp.X[::3], gp.log_ell, gp.log_sf, gp.log_sn)
        assert len(gp.support) < len(gp.X)
    guard = OnlineGuard(gp, imap, _cartpole_box(imap), 0.1)
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(20, gp.D)):
        mean, var = guard._point(q)
        pr = predict(gp, q)
        assert np.allclose(mean, pr.mean, rtol=1e-10, atol=1e-12)
        assert np.allclose(var, pr.var, rtol=1e-8, atol=1e-12)
