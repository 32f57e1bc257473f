"""The line-search CG of core.minimize: descent, budgets, Ctrl-C, determinism, accuracy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import rosen, rosen_der

from core.gp import GPBlock
from core.learn import PolicyProblem, improve_policy
from core.minimize import minimize_cg
from core.optimize import minimize_policy
from tests.core.test_propagate import _problem


class Counted:
    """An objective that records every point it is called at."""

    def __init__(self, fun):
        self.fun = fun
        self.calls: list[tuple[np.ndarray, float]] = []

    def __call__(self, x):
        f, g = self.fun(x)
        self.calls.append((x.copy(), float(f)))
        return f, g


def _rosen(x):
    return rosen(x), rosen_der(x)


def _policy_objective():
    """J and dJ/dθ of a small real problem: an RBF policy on the pendulum, H = 10."""
    system, imap, gp, cost, policy, mu0, S0 = _problem("pendulum", "rbf", seed=1)
    problem = PolicyProblem(system.u_max, GPBlock(gp, "moment_matching"), cost, imap, mu0, S0, 10)

    def objective(p):
        pred = problem.predict(policy.with_params(p), grad=True)
        return pred.J, pred.dJdp

    return problem, policy, objective


def _strictly_decreasing(history):
    fs = [f for _, f in history]
    return all(b < a for a, b in zip(fs, fs[1:], strict=False))


@pytest.mark.parametrize("directions", ["cg", "bfgs"])
def test_rosenbrock_decreases_at_every_accepted_step_and_converges(directions):
    f = Counted(_rosen)
    res = minimize_cg(f, np.array([-1.2, 1.0]), 200, directions=directions)
    assert np.allclose(res.x, [1.0, 1.0], atol=1e-6) and res.f < 1e-12
    assert _strictly_decreasing(res.history) and len(res.history) > 10
    # the history's evaluation counts are increasing, its values are ones f returned
    evals = [k for k, _ in res.history]
    assert evals == sorted(evals) and evals[0] == 1
    assert all(f.calls[k - 1][1] == v for k, v in res.history)
    # the result is the best point evaluated, and the counters are honest
    best = min(range(len(f.calls)), key=lambda k: f.calls[k][1])
    assert np.array_equal(res.x, f.calls[best][0]) and res.f == f.calls[best][1]
    assert res.n_evals == len(f.calls) and 1 <= res.n_line_searches <= 200


@pytest.mark.parametrize("directions", ["cg", "bfgs"])
def test_policy_problem_decreases_at_every_accepted_step(directions):
    _, policy, objective = _policy_objective()
    f = Counted(objective)
    res = minimize_cg(f, policy.params, 15, directions=directions)
    assert _strictly_decreasing(res.history) and len(res.history) >= 5
    assert res.f < f.calls[0][1] - 0.1
    assert res.f == min(v for _, v in f.calls)


@pytest.mark.parametrize("directions", ["cg", "bfgs"])
def test_quadratic_minimum_to_tolerance(directions):
    rng = np.random.default_rng(0)
    Q = rng.standard_normal((30, 30))
    A = Q @ Q.T + 30 * np.eye(30)
    b = rng.standard_normal(30)
    x_star = np.linalg.solve(A, b)
    res = minimize_cg(
        lambda x: (0.5 * x @ A @ x - b @ x, A @ x - b), np.zeros(30), 200, directions=directions
    )
    # a line search on function values resolves x to about sqrt(eps) ~ 1.5e-8 relative (f's
    # change there, ~ eps |f|, is its round-off), so ask for 1e-7; f itself to 1e-12
    assert np.linalg.norm(res.x - x_star) <= 1e-7 * np.linalg.norm(x_star)
    assert res.f == pytest.approx(-0.5 * b @ x_star, rel=1e-12)


@pytest.mark.parametrize("directions", ["cg", "bfgs"])
@pytest.mark.parametrize("n", [1, 2, 7, 23, 60])
def test_negative_length_is_an_exact_evaluation_budget(n, directions):
    f = Counted(_rosen)
    res = minimize_cg(f, np.array([-1.2, 1.0]) * 3, -n, directions=directions)
    assert len(f.calls) == res.n_evals == n
    assert res.reason == "evaluation budget reached"


@pytest.mark.parametrize("max_evals", [5, 18, 41])
def test_max_evals_caps_a_line_search_budget(max_evals):
    f = Counted(_rosen)
    res = minimize_cg(f, np.array([-1.2, 1.0]), 1000, max_evals=max_evals)
    assert len(f.calls) == res.n_evals == max_evals
    assert res.reason == "evaluation budget reached"


@pytest.mark.parametrize("n", [1, 3, 10])
def test_positive_length_is_a_line_search_budget(n):
    res = minimize_cg(_rosen, np.array([-1.2, 1.0]), n)
    assert res.n_line_searches == n and res.reason == "line-search budget reached"
    assert len(res.history) <= n + 1


@pytest.mark.parametrize("directions", ["cg", "bfgs"])
@pytest.mark.parametrize("at", [2, 5, 17])
def test_ctrl_c_inside_f_stops_with_the_best_point_kept(at, directions):
    seen = []

    def f(x):
        if len(seen) == at - 1:
            raise KeyboardInterrupt
        seen.append((x.copy(), rosen(x)))
        return _rosen(x)

    res = minimize_cg(f, np.array([-1.2, 1.0]), 100, directions=directions)
    assert res.reason == "interrupted" and res.n_evals == at - 1
    best = min(range(len(seen)), key=lambda k: seen[k][1])
    assert np.array_equal(res.x, seen[best][0]) and res.f == seen[best][1]


def test_ctrl_c_at_the_first_evaluation_propagates():
    def f(x):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        minimize_cg(f, np.zeros(2), 10)


def test_minimize_policy_reraises_ctrl_c_like_the_scipy_methods():
    calls = []

    def f(p):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return _rosen(p)

    with pytest.raises(KeyboardInterrupt):
        minimize_policy(f, np.array([-1.2, 1.0]), method="minimize-CG", max_iter=50)


@pytest.mark.parametrize("directions", ["cg", "bfgs"])
def test_bit_identical_on_rerun(directions):
    _, policy, objective = _policy_objective()
    a = minimize_cg(objective, policy.params, 8, directions=directions)
    b = minimize_cg(objective, policy.params, 8, directions=directions)
    assert a.x.tobytes() == b.x.tobytes() and a.history == b.history
    assert (a.n_evals, a.n_line_searches, a.reason) == (b.n_evals, b.n_line_searches, b.reason)


def test_non_finite_values_count_as_far_too_high():
    def f(x):
        if x[0] > 0.5:
            return np.nan, np.full_like(x, np.nan)
        return _rosen(x)

    res = minimize_cg(f, np.array([-1.2, 1.0]), 100)
    assert np.isfinite(res.f) and res.x[0] <= 0.5 and res.f < rosen([-1.2, 1.0])


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="length"):
        minimize_cg(_rosen, np.zeros(2), 0)
    with pytest.raises(ValueError, match="max_evals"):
        minimize_cg(_rosen, np.zeros(2), 5, max_evals=0)
    with pytest.raises(ValueError, match="rho"):
        minimize_cg(_rosen, np.zeros(2), 5, rho=0.6, sigma=0.5)
    with pytest.raises(ValueError, match="directions"):
        minimize_cg(_rosen, np.zeros(2), 5, directions="newton")
    with pytest.raises(ValueError, match="not finite"):
        minimize_cg(lambda x: (np.inf, x), np.zeros(2), 5)


@pytest.mark.parametrize("method", ["minimize-CG", "minimize-BFGS"])
def test_improve_policy_with_minimize_respects_both_budgets(method):
    problem, policy, _ = _policy_objective()
    new, res = improve_policy(problem, policy, method=method, max_iter=100, max_evals=12)
    assert res.n_evals == 12 and res.message == "evaluation budget reached"
    assert res.J < res.J0 and np.array_equal(new.params, res.p)
    with pytest.raises(ValueError, match="L-BFGS-B"):
        improve_policy(problem, policy, method=method, lengthscale_range=(0.05, 10.0))


def test_callback_after_every_line_search():
    seen = []
    res = minimize_cg(_rosen, np.array([-1.2, 1.0]), 30, callback=lambda *a: seen.append(a))
    assert [k for k, _, _ in seen] == list(range(1, res.n_line_searches + 1))
    assert [n for _, n, _ in seen] == sorted(n for _, n, _ in seen)
    assert seen[-1][1:] == (res.n_evals, res.f)


# ------------------------------------------------------------------ warm curvature (Hinv0)


def _quadratic(A, b):
    return lambda x: (0.5 * x @ A @ x - b @ x, A @ x - b)


def _spd(rng, P, shift):
    Q = rng.standard_normal((P, P))
    A = Q @ Q.T + shift * np.eye(P)
    return 0.5 * (A + A.T)


def test_the_exact_inverse_hessian_solves_a_quadratic_in_one_line_search():
    rng = np.random.default_rng(3)
    A, b = _spd(rng, 12, 1.0), rng.standard_normal(12)
    Ainv = np.linalg.inv(A)
    x_star = np.linalg.solve(A, b)
    res = minimize_cg(
        _quadratic(A, b), np.zeros(12), 1, directions="bfgs", Hinv0=0.5 * (Ainv + Ainv.T)
    )
    # the Newton step itself: accepted at its first evaluation, the minimum to rounding
    assert res.n_evals == 2 and res.n_line_searches == 1
    assert np.linalg.norm(res.x - x_star) <= 1e-10 * np.linalg.norm(x_star)


def test_the_end_curvature_speeds_up_a_nearby_problem():
    """The inverse Hessian of one minimisation, handed to the next on a nearby quadratic (a
    PILCO iteration's refitted model), reaches its minimum in fewer evaluations than the
    identity start, from the same point."""
    rng = np.random.default_rng(4)
    P = 40
    A = _spd(rng, P, 0.05)  # ill-conditioned: CG/BFGS from the identity need many steps
    b = rng.standard_normal(P)
    first = minimize_cg(_quadratic(A, b), np.zeros(P), 300, directions="bfgs")
    H = first.Hinv
    # it ran into rounding and stopped after a reset to the identity: H is the last update's
    assert first.reason == "two line searches in a row failed"
    assert H.shape == (P, P) and np.array_equal(H, H.T) and not np.allclose(H, np.eye(P))
    assert np.all(np.linalg.eigvalsh(H) > 0)
    A2 = A + 0.02 * _spd(rng, P, 0.0) / P  # the nearby problem
    b2 = b + 0.01 * rng.standard_normal(P)
    f2 = _quadratic(A2, b2)
    f_star = -0.5 * b2 @ np.linalg.solve(A2, b2)

    def evals_to(res):  # evaluations until f is within 1e-8 of the minimum
        return next(k for k, f in res.history if f - f_star <= 1e-8 * abs(f_star))

    cold = minimize_cg(f2, first.x, 300, directions="bfgs")
    warm = minimize_cg(f2, first.x, 300, directions="bfgs", Hinv0=H)
    assert warm.f <= cold.f + 1e-12 * abs(f_star)
    assert evals_to(warm) <= 0.2 * evals_to(cold)  # measured: 4 against 98


def test_hinv_is_returned_with_bfgs_only_and_checked_when_given():
    rng = np.random.default_rng(5)
    A, b = _spd(rng, 6, 1.0), rng.standard_normal(6)
    assert minimize_cg(_quadratic(A, b), np.zeros(6), 5).Hinv is None
    # an identity start with no update yet: the identity
    res = minimize_cg(_quadratic(A, b), np.zeros(6), -1, directions="bfgs")
    assert np.array_equal(res.Hinv, np.eye(6))
    f = _quadratic(A, b)
    with pytest.raises(ValueError, match="needs directions='bfgs'"):
        minimize_cg(f, np.zeros(6), 5, Hinv0=np.eye(6))
    with pytest.raises(ValueError, match="shape"):
        minimize_cg(f, np.zeros(6), 5, directions="bfgs", Hinv0=np.eye(5))
    asym = np.eye(6)
    asym[0, 1] = 0.1
    with pytest.raises(ValueError, match="symmetric"):
        minimize_cg(f, np.zeros(6), 5, directions="bfgs", Hinv0=asym)
    with pytest.raises(ValueError, match="positive definite"):
        minimize_cg(f, np.zeros(6), 5, directions="bfgs", Hinv0=-np.eye(6))
    with pytest.raises(ValueError, match="symmetric"):
        minimize_cg(f, np.zeros(6), 5, directions="bfgs", Hinv0=np.full((6, 6), np.nan))


def test_minimize_policy_passes_the_curvature_in_and_out():
    problem, policy, objective = _policy_objective()
    a = minimize_policy(objective, policy.params, method="minimize-BFGS", max_iter=4)
    assert a.Hinv.shape == (policy.n_params,) * 2
    assert minimize_policy(objective, policy.params, method="L-BFGS-B", max_iter=2).Hinv is None
    with pytest.raises(ValueError, match="needs method 'minimize-BFGS'"):
        minimize_policy(objective, policy.params, method="L-BFGS-B", Hinv0=a.Hinv)
    # warm from a's end (a.p, a.Hinv) is a continuation, not a restart from the identity
    _, warm = improve_policy(
        problem, policy.with_params(a.p), method="minimize-BFGS", max_iter=3, Hinv0=a.Hinv
    )
    _, cold = improve_policy(problem, policy.with_params(a.p), method="minimize-BFGS", max_iter=3)
    assert warm.J < warm.J0 and cold.J < cold.J0
    assert [e.J for e in warm.trace] != [e.J for e in cold.trace]
    again = improve_policy(
        problem, policy.with_params(a.p), method="minimize-BFGS", max_iter=3, Hinv0=a.Hinv
    )[1]
    assert again.p.tobytes() == warm.p.tobytes() and again.Hinv.tobytes() == warm.Hinv.tobytes()
