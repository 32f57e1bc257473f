"""Tests of core.jaxblocks and core.particles: the JAX blocks, the particle J and its gradient.

Tolerances (stated once):
* JAX blocks against the numpy implementations at deterministic inputs: 1e-10 (absolute on
  values of order 1; both compute the same formulas, so they differ by round-off only);
* the particle J against the exact J of a linear-Gaussian system: within 3 standard errors
  (the standard deviation over particles of their summed costs over sqrt(P)) at each P;
* the autodiff gradient against central differences with the same random numbers: relative
  error <= 1e-6 per entry (float64; five-point stencil at h = 1e-4: measured errors <= 3e-7,
  where the two-point stencil's round-off alone reaches ~1e-6 on the smallest entries).
"""

from __future__ import annotations

import numpy as np
import pytest

from core import jaxblocks as jb
from core.cost import QuadraticCost, SaturatingCost, cartpole_tip_cost, embed
from core.dataset import augment
from core.gp import GP, predict
from core.policy import LinearPolicy, RBFPolicy, VarianceJitter
from core.sparse import SparseGP
from core.squash import SinSquash

TOL = 1e-10


def _gp(rng, n=30, D=4, E=3):
    X = rng.normal(size=(n, D))
    Y = np.column_stack([np.sin(X @ rng.normal(size=D)) for _ in range(E)])
    Y += 0.05 * rng.normal(size=Y.shape)
    log_ell = np.log(rng.uniform(0.8, 2.0, size=(E, D)))
    return GP(X, Y, log_ell, np.log(rng.uniform(0.7, 1.5, size=E)), np.full(E, np.log(0.1)))


def _sparse(rng, n=30, M=8, D=4, E=3):
    gp = _gp(rng, n, D, E)
    U = rng.normal(size=(M, D))
    return SparseGP(gp.X, gp.Y, U, gp.log_ell, gp.log_sf, gp.log_sn)


# --------------------------------------------------------------------------------------------
# (i) the JAX blocks against numpy
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("angles", [(), (3,), (1, 3)])
def test_augment_matches_numpy(angles):
    x = np.random.default_rng(0).normal(size=(7, 4)) * 3
    np.testing.assert_allclose(np.asarray(jb.augment(x, angles)), augment(x, angles), atol=TOL)


def test_squash_matches_numpy():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(9, 2)) * 2
    u_max = np.array([2.5, 10.0])
    got = np.asarray(jb.squash(y, u_max))
    np.testing.assert_allclose(got, SinSquash(u_max).evaluate(y), atol=TOL)


def test_linear_policy_matches_numpy():
    rng = np.random.default_rng(2)
    pol = LinearPolicy(rng.normal(size=(2, 5)), rng.normal(size=2))
    x = rng.normal(size=(6, 5))
    spec = jb.policy_spec(pol)
    got = np.asarray(jb.apply_policy(spec, pol.params, x))
    np.testing.assert_allclose(got, pol.evaluate(x), atol=TOL)
    # a variance jitter does not change the deterministic policy
    assert jb.policy_spec(VarianceJitter(pol, 1e-6)) == spec


def test_rbf_policy_matches_numpy():
    rng = np.random.default_rng(3)
    pol = RBFPolicy(rng.normal(size=(10, 5)), rng.normal(size=(10, 2)), rng.normal(size=5) * 0.3)
    x = rng.normal(size=(6, 5))
    got = np.asarray(jb.apply_policy(jb.policy_spec(pol), pol.params, x))
    want = pol.evaluate(x)
    assert np.abs(want).max() > 0.1  # not a trivially small output
    np.testing.assert_allclose(got, want, atol=TOL)


def test_policy_spec_refuses_other_blocks():
    with pytest.raises(TypeError, match="no JAX version"):
        jb.policy_spec(SinSquash(np.ones(1)))


@pytest.mark.parametrize(
    "cost",
    [
        embed(cartpole_tip_cost(0.6, [0.25, 0.5]), [0, 3, 4], 5),
        SaturatingCost(np.diag([1.0, 2.0, 0.5, 0.0, 1.0]), np.arange(5.0) / 5),
        QuadraticCost(np.diag([1.0, 2.0, 0.5, 0.0, 1.0]), np.arange(5.0) / 5),
    ],
    ids=["tip-mixture", "saturating", "quadratic"],
)
def test_costs_match_numpy(cost):
    v = np.random.default_rng(4).normal(size=(8, 5))
    got = jb.apply_cost(jb.cost_spec(cost), jb.cost_arrays(cost), v)
    np.testing.assert_allclose(np.asarray(got), cost.evaluate(v), atol=TOL)


@pytest.mark.parametrize("kind", ["full", "sparse"])
def test_gp_predict_matches_numpy(kind):
    rng = np.random.default_rng(5)
    model = _gp(rng) if kind == "full" else _sparse(rng)
    x = np.vstack([rng.normal(size=(6, 4)), model.X[:2]])  # also at training inputs
    mean, var = jb.gp_predict(jb.gp_arrays(model), x)
    want = predict(model, x)
    assert np.abs(want.mean).max() > 0.1 and want.var.min() >= 0.0
    np.testing.assert_allclose(np.asarray(mean), want.mean, atol=TOL)
    np.testing.assert_allclose(np.asarray(var), want.var, atol=TOL)


def test_safe_sqrt_gradient_is_finite_at_zero():
    import jax

    g = jax.grad(lambda v: jb.safe_sqrt(v).sum())(np.array([0.0, -1.0, 4.0]))
    np.testing.assert_allclose(np.asarray(g), [0.0, 0.0, 0.25])


# --------------------------------------------------------------------------------------------
# (ii) the particle J converges to the exact J of a linear-Gaussian system
# --------------------------------------------------------------------------------------------
#
# "The GP in mean mode" is a model without model uncertainty: the particles then move through
# the mean function only and all randomness is in x_0 (v = 0 below). The exact J is available
# when the model's mean is linear, the policy linear and the cost's expectation exact under a
# Gaussian (the saturating cost's is): every x_t is then Gaussian and core's moment matching
# (core.propagate.predict_trajectory with a linear-Gaussian block) is exact -- up to the sine
# squashing, which is kept in its linear range (u_max = 1000, |pre-squash output| ~ 1e-3, so
# u = 1.5 u_max y (1 - y²/2 + ...), a relative bias ~ 1e-6, far below the 3 standard errors
# tested at P = 10000 (~ 1e-2 relative)). With v > 0 the same model has a constant predictive
# variance, the case of a sampled GP.

DT = 0.1
A_LIN = np.array([[0.0, DT, 0.0], [-0.5 * DT, -0.2 * DT, DT]])  # Δ = A [x, v, u] + b
B_LIN = np.array([0.0, 0.01])
U_MAX = np.array([1000.0])
GAIN = np.array([[4.0, 2.0]])  # u = -GAIN x


def _linear_sample(args, q, eps_t):
    """A fake particle model: Δ = A q + b + sqrt(v) ε (linear mean, constant variance)."""
    return q @ args["A"].T + args["b"] + jb.safe_sqrt(args["v"]) * eps_t


class _LinearGaussianBlock:
    """The same model as a moment-matching block: exact moments of a linear-Gaussian map."""

    n_params = 0

    def __init__(self, v):
        self.v = np.asarray(v, dtype=float)

    def __call__(self, m, s, *, grad=False):
        from core.moments import Moments

        assert not grad
        return Moments(A_LIN @ m + B_LIN, A_LIN @ s @ A_LIN.T + np.diag(self.v), A_LIN.T.copy())


def _linear_setup(v, P, *, refit=False, seed=0):
    from core.dataset import InputMap
    from core.particles import ParticleModel, ParticleProblem, draw_numbers

    imap = InputMap(2, 1, ())
    mu0, S0 = np.array([1.0, 0.0]), np.diag([0.1**2, 0.1**2])
    cost = SaturatingCost(np.eye(2), np.zeros(2), [0.5])
    # u = 1.5 u_max y = -GAIN x with y the pre-squash output
    policy = LinearPolicy(-GAIN / (1.5 * U_MAX[0]), np.zeros(1))
    H = 20
    model = ParticleModel(_linear_sample, {"A": A_LIN, "b": B_LIN, "v": np.asarray(v)}, 2, "lin")
    numbers = draw_numbers(np.random.default_rng(seed), P, H, 2, 2, refit=refit)
    problem = ParticleProblem(U_MAX, model, cost, imap, mu0, S0, H, numbers, refit=refit)
    return problem, policy, (imap, mu0, S0, cost, H)


def _exact_J(v, setup):
    from core.propagate import predict_trajectory

    imap, mu0, S0, cost, H = setup
    policy = LinearPolicy(-GAIN / (1.5 * U_MAX[0]), np.zeros(1))
    return predict_trajectory(policy, U_MAX, _LinearGaussianBlock(v), cost, imap, mu0, S0, H)


@pytest.mark.parametrize("v", [[0.0, 0.0], [1e-3, 4e-3]], ids=["mean-mode", "sampled"])
def test_particle_J_converges_to_exact_J(v):
    ses = []
    for P in (100, 1000, 10000):
        problem, policy, setup = _linear_setup(v, P, seed=P)
        exact = _exact_J(v, setup)
        pred = problem.predict(policy)
        _, costs = problem.rollout(policy)
        sums = costs[1:].sum(0)  # Σ_{t=1..H} c(x_t) per particle: P independent draws
        assert pred.J == pytest.approx(sums.mean(), rel=1e-12)
        se = sums.std(ddof=1) / np.sqrt(P)
        assert abs(pred.J - exact.J) <= 3.0 * se, (P, pred.J, exact.J, se)
        ses.append(se)
        if P == 10000:
            assert se < 0.01 * exact.J  # the test has resolution
            # the cloud's per-step moments approach the exact Gaussians too
            sd = np.sqrt(np.diagonal(exact.Sigma, axis1=1, axis2=2))
            assert np.all(np.abs(pred.mu - exact.mu) <= 4.0 * sd / np.sqrt(P) + 1e-12)
    assert ses[-1] < ses[0] / 5  # the standard error shrinks like 1/sqrt(P)


@pytest.mark.parametrize("v", [[0.0, 0.0], [1e-3, 4e-3]], ids=["mean-mode", "sampled"])
def test_refit_particle_J_converges_to_exact_J(v):
    """With the cloud refitted every step (DeepPILCO) the particles of one trajectory are no
    longer independent draws, so the standard error is measured over R = 16 independent sets
    of random numbers instead."""
    R = 16
    for P in (100, 1000, 10000):
        Js = []
        for r in range(R):
            problem, policy, setup = _linear_setup(v, P, refit=True, seed=1000 * P + r)
            Js.append(problem.predict(policy).J)
        exact = _exact_J(v, setup)
        sd = np.std(Js, ddof=1)
        assert abs(Js[0] - exact.J) <= 3.0 * sd, (P, Js[0], exact.J, sd)
        if P == 10000:
            assert sd < 0.01 * exact.J


def test_exact_reference_has_a_working_policy():
    """The reference J depends on the policy (the control is not negligible)."""
    v = [1e-3, 4e-3]
    problem, policy, setup = _linear_setup(v, 100)
    from core.propagate import predict_trajectory

    imap, mu0, S0, cost, H = setup
    idle = LinearPolicy(np.zeros((1, 2)), np.zeros(1))
    J_idle = predict_trajectory(idle, U_MAX, _LinearGaussianBlock(v), cost, imap, mu0, S0, H).J
    assert _exact_J(v, setup).J < 0.8 * J_idle


# --------------------------------------------------------------------------------------------
# (iii) the autodiff gradient against central differences with the same random numbers
# --------------------------------------------------------------------------------------------


def _pendulum_problem(
    kind="full", *, noise=False, exploration=0.0, refit=False, dropout=0.0, P=40, H=10
):
    """A GP of a pendulum-like system (state [θ̇, θ], θ an angle) and an RBF policy."""
    from core.cost import pendulum_tip_cost
    from core.dataset import InputMap
    from core.particles import ParticleProblem, draw_numbers, gp_model

    rng = np.random.default_rng(7)
    imap = InputMap(2, 1, (1,))
    n = 40
    X = np.column_stack(
        [rng.normal(size=n), np.sin(t := rng.uniform(-3, 3, n)), np.cos(t), rng.normal(size=n)]
    )
    Y = np.column_stack([0.3 * X[:, 3] - 0.5 * X[:, 1], 0.1 * X[:, 0] + 0.02 * X[:, 3]])
    Y += 0.01 * rng.normal(size=Y.shape)
    log_ell = np.log(np.full((2, 4), 1.5))
    gp = GP(X, Y, log_ell, np.log([0.5, 0.2]), np.log([0.01, 0.01]))
    if kind == "sparse":
        gp = SparseGP(X, Y, X[::4] + 0.01, log_ell, gp.log_sf, gp.log_sn)
    policy = RBFPolicy(
        rng.normal(size=(5, 3)) * 0.5, 0.5 * rng.normal(size=(5, 1)), np.log([1.0, 0.7, 0.7])
    )
    cost = embed(pendulum_tip_cost(1.0, 0.5), [1, 2], 3)
    numbers = draw_numbers(
        np.random.default_rng(11), P, H, 2, 2, refit=refit, dropout=dropout, n_basis=5
    )
    problem = ParticleProblem(
        np.array([2.5]),
        gp_model(gp, noise=noise),
        cost,
        imap,
        np.array([0.0, 0.0]),
        np.diag([0.1**2, 0.1**2]),
        H,
        numbers,
        exploration=exploration,
        refit=refit,
        policy_dropout=dropout > 0,
    )
    return problem, policy


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"kind": "sparse"},
        {"noise": True},
        {"exploration": 0.5},
        {"refit": True},
        {"dropout": 0.25},
        {"dropout": 0.25, "refit": True},
    ],
    ids=["full", "sparse", "noise", "exploration", "refit", "dropout", "dropout-refit"],
)
def test_gradient_matches_central_differences(kw):
    from tests.blockcheck import max_rel_err

    problem, policy = _pendulum_problem(**kw)
    pred = problem.predict(policy, grad=True)
    p0 = policy.params
    h = 1e-4

    def J(p):
        return problem.predict(policy.with_params(p)).J

    # five-point central differences (truncation O(h⁴)): a two-point stencil at h = 1e-5
    # leaves a round-off of ~ 1e-16 |J| / h ~ 1e-11, near 1e-6 of the smallest entries (~ 1e-5)
    fd = np.array(
        [
            (8 * (J(p0 + h * e) - J(p0 - h * e)) - (J(p0 + 2 * h * e) - J(p0 - 2 * h * e)))
            / (12 * h)
            for e in np.eye(p0.size)
        ]
    )
    assert np.abs(fd).max() > 1e-2  # a gradient worth checking
    assert max_rel_err(pred.dJdp, fd) <= 1e-6
    assert pred.J == J(p0)  # the value with and without the gradient


def test_J_is_deterministic_and_depends_on_the_numbers():
    from dataclasses import replace

    from core.particles import draw_numbers

    problem, policy = _pendulum_problem()
    a, b = problem.predict(policy), problem.predict(policy)
    assert a.J == b.J and np.array_equal(a.mu, b.mu)
    other = replace(problem, numbers=draw_numbers(np.random.default_rng(12), 40, 10, 2, 2))
    assert other.predict(policy).J != a.J


def test_noise_adds_the_observation_variance():
    from core import particles as pt

    rng = np.random.default_rng(3)
    gp = _gp(rng, D=4, E=3)
    q = rng.normal(size=(5, 4))
    eps = rng.normal(size=(5, 3))
    mean, var = jb.gp_predict(jb.gp_arrays(gp), q)
    for noise, extra in ((False, 0.0), (True, gp.sn2)):
        got = pt.gp_sample(pt.gp_model(gp, noise=noise).args, q, eps)
        want = np.asarray(mean) + np.sqrt(np.asarray(var) + extra) * eps
        np.testing.assert_allclose(np.asarray(got), want, atol=TOL)


def test_problem_checks_its_shapes():
    from dataclasses import replace

    from core.particles import draw_numbers

    problem, _ = _pendulum_problem()
    with pytest.raises(ValueError, match="do not fit"):
        replace(problem, H=9)
    with pytest.raises(ValueError, match="refit needs"):
        replace(problem, refit=True)
    with pytest.raises(ValueError, match="P >= 2"):
        draw_numbers(np.random.default_rng(0), 1, 10, 2, 2)


def test_dropout_masks_are_unbiased_and_drawn_after_the_other_numbers():
    from core.particles import draw_numbers

    plain = draw_numbers(np.random.default_rng(5), 30, 4, 2, 2, refit=True)
    p = 0.25
    dropped = draw_numbers(np.random.default_rng(5), 30, 4, 2, 2, refit=True, dropout=p, n_basis=7)
    # the earlier draws are those of the same run without dropout
    for name in ("z0", "eps", "refit"):
        assert np.array_equal(getattr(plain, name), getattr(dropped, name)), name
    assert plain.drop is None and dropped.drop.shape == (4, 30, 7)
    assert set(np.unique(dropped.drop)) == {0.0, 1.0 / (1.0 - p)}
    # E[m] = 1: over many masks, within 3 standard errors (var m = p / (1 - p))
    big = draw_numbers(np.random.default_rng(6), 2, 1, 1, 1, dropout=p, n_basis=200_000).drop
    se = np.sqrt(p / (1 - p) / big.size)
    assert abs(big.mean() - 1.0) < 3 * se
    for bad in ({"dropout": 1.0, "n_basis": 3}, {"dropout": -0.1, "n_basis": 3}, {"dropout": 0.5}):
        with pytest.raises(ValueError, match="dropout"):
            draw_numbers(np.random.default_rng(0), 2, 1, 1, 1, **bad)


def test_dropout_averages_to_the_policy_and_leaves_J_without_it_unchanged():
    """The expected dropped-out policy output is the policy's (Monte Carlo over masks), a
    problem without dropout ignores the masks, and the masks change the J optimised."""
    from dataclasses import replace

    from core.particles import draw_numbers

    problem, policy = _pendulum_problem(dropout=0.25)
    spec = jb.policy_spec(policy)
    prepared = jb.prepare_policy(spec, policy.params)
    x = np.array([[0.3, np.sin(2.0), np.cos(2.0)]])
    want = np.asarray(jb.policy_output(spec, prepared, x))[0, 0]
    masks = draw_numbers(np.random.default_rng(9), 2, 1, 1, 1, dropout=0.25, n_basis=5).drop
    many = draw_numbers(np.random.default_rng(9), 2, 20_000, 1, 1, dropout=0.25, n_basis=5).drop
    outs = np.asarray(jb.policy_output(spec, prepared, x, many[:, 0, :]))[:, 0]
    assert abs(outs.mean() - want) < 3 * outs.std(ddof=1) / np.sqrt(outs.size)
    assert np.asarray(jb.policy_output(spec, prepared, x, masks[0, :1])).shape == (1, 1)
    plain, _ = _pendulum_problem()
    no_drop = replace(problem, policy_dropout=False)  # the same numbers, masks unused
    assert no_drop.predict(policy).J == plain.predict(policy).J
    a, b = problem.predict(policy), problem.predict(policy)
    assert a.J == b.J and a.J != plain.predict(policy).J  # deterministic, and it differs
    with pytest.raises(ValueError, match="RBF policy of 5 basis"):
        problem.predict(LinearPolicy(np.zeros((1, 3)), np.zeros(1)))
    with pytest.raises(ValueError, match="policy_dropout needs"):
        replace(plain, policy_dropout=True)
    with pytest.raises(ValueError, match="RBF policy's basis functions only"):
        jb.policy_output(jb.PolicySpec("linear", 3, 1), np.zeros(4), x, np.ones((1, 5)))
