"""DeepPILCO's propagation (core.deep on core.particles): the autodiff gradient, the
deterministic limit and J's time indexing, the moment-matching resample, Adam."""

from __future__ import annotations

import numpy as np
import pytest

from core import bnn as B
from core import deep
from core.cost import embed, pendulum_tip_cost
from core.dataset import InputMap, augment, training_data
from core.particles import REFIT_JITTER
from core.policy import LinearPolicy
from core.rollout import random_controller, run_trial
from core.systems import make_system

U_MAX = np.array([2.5])
H = 12
IMAP = InputMap(2, 1, (1,))
COST = embed(pendulum_tip_cost(1.0, 0.5), [1, 2], IMAP.D_aug)
POLICY = LinearPolicy(np.array([[0.3, -0.2, 0.1]]), np.array([0.05]))
S0 = np.diag([0.1**2, 0.1**2])


@pytest.fixture(scope="module")
def nets():
    """A relu and a tanh network trained briefly on random pendulum transitions."""
    rng = np.random.default_rng(0)
    system = make_system("pendulum", dt=0.1, init_std=0.1, noise_std=0.01)
    trials = [run_trial(system, random_controller(rng, system.u_max), 40, rng) for _ in range(2)]
    X, Y = training_data(trials, system.angle_indices, (0, 1))
    out = {}
    for act in ("relu", "tanh"):
        net0 = B.init_bnn(X, Y, [32, 32], 0.1, np.random.default_rng(1), activation=act)
        out[act], _ = B.train(
            net0, X, Y, rng, steps=300, batch_size=32, learning_rate=2e-3, weight_decay=1e-4
        )
    return out


def _problem(net, *, refit=True, K=10, exploration=0.0, seed=5, mu0=None, Sigma0=S0, noise=True):
    masks, numbers = deep.draw(np.random.default_rng(seed), K, net, 2, H)
    problem = deep.deep_problem(
        net,
        masks,
        numbers,
        u_max=U_MAX,
        cost=COST,
        imap=IMAP,
        mu0=np.zeros(2) if mu0 is None else mu0,
        Sigma0=Sigma0,
        H=H,
        exploration=exploration,
        refit=refit,
        noise=noise,
    )
    return problem, masks


def _J(problem, p):
    return problem.predict(POLICY.with_params(p)).J


@pytest.mark.parametrize("refit", [True, False])
def test_gradient_matches_central_differences(nets, refit):
    """Same masks and normal draws: dJ/dθ by JAX against central differences, <= 1e-6.

    A tanh network: with ReLU J is only piecewise smooth and differences cross its kinks
    (measured on this problem: a pre-activation 8e-8 from zero along a trajectory, the
    differences converging to the mean of the two one-sided slopes, 5e-5 away, while JAX's
    forward and reverse modes agreed to 1e-16).
    """
    problem, _ = _problem(nets["tanh"], refit=refit, exploration=0.3)
    p = POLICY.params
    pred = problem.predict(POLICY, grad=True)
    h = 1e-6
    fd = np.array([(_J(problem, p + h * e) - _J(problem, p - h * e)) / (2 * h) for e in np.eye(4)])
    assert np.max(np.abs(fd - pred.dJdp)) <= 1e-6 * np.max(np.abs(pred.dJdp)), (fd, pred.dJdp)


def test_common_random_numbers_make_J_deterministic(nets):
    a, b, c = (_problem(nets["relu"], seed=s)[0] for s in (5, 5, 6))
    assert a.predict(POLICY).J == b.predict(POLICY).J != c.predict(POLICY).J


def test_each_particle_keeps_its_mask(nets):
    """Without refit, a particle's trajectory is the network under its own mask only."""
    net = nets["relu"]
    problem, masks = _problem(net, refit=False, noise=False, K=6)
    states, _ = problem.rollout(POLICY)
    x = states[0]
    for t in range(H):
        xa = augment(x, IMAP.angle_indices)
        y = POLICY.evaluate(xa)
        u = U_MAX * (9 * np.sin(y) + np.sin(3 * y)) / 8
        x = x + np.asarray(B.forward(net.params(), net.stats(), np.hstack([xa, u]), masks))
        np.testing.assert_allclose(states[t + 1], x, rtol=1e-10, atol=1e-12)


def test_no_model_uncertainty_is_the_deterministic_simulation(nets):
    """Dropout 0, no noise, a point initial state: every particle follows the network itself,
    and J = Σ_{t=1..H} c(x_t) as in the moment-matching J (x_0's cost reported, not summed)."""
    net = nets["relu"]
    det = B.BNN(
        net.weights, net.biases, net.x_mean, net.x_std, net.y_mean, net.y_std, 0.0, None, "relu"
    )
    mu0 = np.array([0.1, 0.2])
    problem, _ = _problem(det, refit=False, mu0=mu0, Sigma0=np.zeros((2, 2)), K=4)
    pred = problem.predict(POLICY)
    ones = [np.ones((1, h)) for h in det.hidden]
    x, xs = mu0[None, :], [mu0]
    for _ in range(H):
        xa = augment(x, IMAP.angle_indices)
        y = POLICY.evaluate(xa)
        u = U_MAX * (9 * np.sin(y) + np.sin(3 * y)) / 8
        x = x + np.asarray(B.forward(det.params(), det.stats(), np.hstack([xa, u]), ones))
        xs.append(x[0])
    xs = np.array(xs)
    costs = COST.evaluate(augment(xs, IMAP.angle_indices))
    np.testing.assert_allclose(pred.mu, xs, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(pred.cost_mean, costs, rtol=1e-10, atol=1e-12)
    assert pred.J == pytest.approx(costs[1:].sum(), rel=1e-10)


def test_moment_matching_resamples_the_fitted_gaussian(nets):
    """After a step the particles are m + L ζ with the cloud's mean m and L Lᵀ its covariance
    (the paper's moment matching), ζ the step's fixed normals."""
    net = nets["relu"]
    problem, _ = _problem(net, K=50)
    free, _ = _problem(net, K=50, refit=False)
    X1 = problem.rollout(POLICY)[0][1]
    prop = free.rollout(POLICY)[0][1]  # the same first step, not resampled
    zeta = problem.numbers.refit[0]
    A = np.column_stack([np.ones(len(zeta)), zeta])
    coef, *_ = np.linalg.lstsq(A, X1, rcond=None)
    np.testing.assert_allclose(A @ coef, X1, atol=1e-10)  # affine in ζ
    L = coef[1:].T
    assert abs(L[0, 1]) < 1e-12  # lower triangular (the Cholesky factor)
    np.testing.assert_allclose(coef[0], prop.mean(0), rtol=1e-10, atol=1e-12)
    S = np.cov(prop.T)
    jitter = REFIT_JITTER * (np.trace(S) / 2 + 1.0)
    np.testing.assert_allclose(L @ L.T, S + jitter * np.eye(2), rtol=1e-8)


def test_adam_policy_lowers_J_and_keeps_the_best(nets):
    problem, _ = _problem(nets["relu"])
    policy, res = deep.adam_policy(problem, POLICY, steps=30, learning_rate=0.05)
    assert res.n_evals == 31 and res.J0 == pytest.approx(problem.predict(POLICY).J)
    assert res.J < res.J0 and res.J == min(ev.J for ev in res.trace)
    assert problem.predict(policy).J == pytest.approx(res.J, rel=1e-12)


class _Spy:
    """A problem that records the parameters it is asked to predict at."""

    def __init__(self, problem):
        self.problem, self.seen = problem, []

    def predict(self, policy, *, grad=False):
        self.seen.append(np.array(policy.params))
        return self.problem.predict(policy, grad=grad)


def test_adam_policy_resampled_steps_use_their_own_draws(nets):
    """With ``resample`` step k's gradient is on resample(k) (k = 1..steps - 1), J0 and the
    last J on the problem, and the policy returned is the last one."""
    net = nets["relu"]
    problem, _ = _problem(net)
    draws = {}

    def resample(k):
        draws[k] = _Spy(_problem(net, seed=1000 + k)[0])
        return draws[k]

    steps = 30
    policy, res = deep.adam_policy(
        problem, POLICY, steps=steps, learning_rate=0.05, resample=resample
    )
    assert sorted(draws) == list(range(1, steps)) and all(len(d.seen) == 1 for d in draws.values())
    assert res.n_evals == steps + 1 and "own random numbers" in res.message
    assert res.J0 == pytest.approx(problem.predict(POLICY).J, rel=1e-12)
    assert problem.predict(policy).J == pytest.approx(res.J, rel=1e-12)
    assert res.J == res.trace[-1].J and res.J != res.J0
    # step k's J is its own draw's J at θ_k, not the problem's
    theta5 = draws[5].seen[0]
    assert res.trace[5].J == pytest.approx(draws[5].problem.predict(POLICY.with_params(theta5)).J)
    assert res.trace[5].J != pytest.approx(problem.predict(POLICY.with_params(theta5)).J, rel=1e-6)
    # the same draws give the same optimisation
    _, again = deep.adam_policy(problem, POLICY, steps=steps, learning_rate=0.05, resample=resample)
    assert [e.J for e in again.trace] == [e.J for e in res.trace]


def test_resampled_adam_keeps_the_start_when_the_last_J_is_not_finite(nets):
    from dataclasses import replace

    net = nets["relu"]
    problem, _ = _problem(net)

    class LastIsNaN:
        calls = 0

        def predict(self, policy, *, grad=False):
            self.calls += 1
            pred = problem.predict(policy, grad=grad)
            return replace(pred, J=np.nan) if self.calls == 2 else pred

    fixed = LastIsNaN()
    policy, res = deep.adam_policy(
        fixed,
        POLICY,
        steps=5,
        learning_rate=0.05,
        resample=lambda k: _problem(net, seed=3000 + k)[0],
    )
    assert fixed.calls == 2 and res.trace[-1].J == 1e10
    np.testing.assert_array_equal(policy.params, POLICY.params)
    assert res.J == res.J0


def test_resampled_adam_lowers_J_on_fresh_draws(nets):
    """Stochastic gradients on fresh draws lower the J of draws the optimisation never saw."""
    net = nets["relu"]
    problem, _ = _problem(net)
    policy, _ = deep.adam_policy(
        problem,
        POLICY,
        steps=40,
        learning_rate=0.05,
        resample=lambda k: _problem(net, seed=2000 + k)[0],
    )
    unseen = [_problem(net, seed=9000 + i)[0] for i in range(5)]
    before = np.mean([u.predict(POLICY).J for u in unseen])
    after = np.mean([u.predict(policy).J for u in unseen])
    assert after < before


def test_step_numbers_depend_on_seed_and_step_only(nets):
    net = nets["relu"]
    a = deep.step_numbers(7, 3, 10, net, 2, H)
    b = deep.step_numbers(7, 3, 10, net, 2, H)
    c = deep.step_numbers(7, 4, 10, net, 2, H)
    for x, y in zip(a[0], b[0], strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[1].eps, b[1].eps)
    assert not np.array_equal(a[1].eps, c[1].eps) and not np.array_equal(a[1].z0, c[1].z0)
    assert a[1].refit.shape == (H, 10, 2)


def test_masks_and_particles_are_checked(nets):
    net = nets["relu"]
    with pytest.raises(ValueError, match="full-rank"):
        deep.draw(np.random.default_rng(0), 2, net, 2, H)
    with pytest.raises(ValueError, match="masks"):
        deep.bnn_model(net, [np.ones((3, 32))])


def test_learning_rate_at_follows_the_cosine_from_the_rate_to_its_floor():
    steps, lr = 40, 0.02
    const = [deep.learning_rate_at(k, steps, lr) for k in range(steps + 1)]
    assert const == [lr] * (steps + 1)
    cos = np.array([deep.learning_rate_at(k, steps, lr, "cosine") for k in range(steps + 1)])
    assert cos[0] == pytest.approx(lr, rel=1e-15)
    assert cos[-1] == pytest.approx(deep.COSINE_FLOOR * lr, rel=1e-12)
    f = deep.COSINE_FLOOR
    assert cos[steps // 2] == pytest.approx(lr * (f + 0.5 * (1 - f)))
    assert np.all(np.diff(cos) < 0)
    # symmetric about the half-way point, as a cosine is
    np.testing.assert_allclose(cos - cos[-1], (cos[0] - cos)[::-1], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="linear"):
        deep.learning_rate_at(0, steps, lr, "linear")


def test_adam_policy_takes_its_steps_at_the_scheduled_rates(nets, monkeypatch):
    """Each Adam step gets ``learning_rate_at(k)``: the schedule is applied, step by step."""
    net = nets["relu"]
    problem, _ = _problem(net)
    seen = []
    update = B.adam_update

    def spy(params, grads, state, lr):
        seen.append(lr)
        return update(params, grads, state, lr)

    monkeypatch.setattr(B, "adam_update", spy)
    steps = 12
    _, res = deep.adam_policy(problem, POLICY, steps=steps, learning_rate=0.05, decay="cosine")
    assert seen == [deep.learning_rate_at(k, steps, 0.05, "cosine") for k in range(steps)]
    assert "cosine decay" in res.message
    seen.clear()
    _, res_c = deep.adam_policy(problem, POLICY, steps=steps, learning_rate=0.05)
    assert seen == [0.05] * steps and "decay" not in res_c.message
    assert [e.J for e in res.trace] != [e.J for e in res_c.trace]
    with pytest.raises(ValueError, match="step"):
        deep.adam_policy(problem, POLICY, steps=steps, learning_rate=0.05, decay="step")
