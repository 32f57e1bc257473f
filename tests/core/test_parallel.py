"""Threads (core/parallel.py): the same J and dJ/dθ, bit for bit, for 1, 2 and 3 threads.

The suite runs with one BLAS thread (tests/conftest.py), the setting the CLI uses, under which
the module promises bit-identical results: every comparison here is exact (``==`` /
``np.array_equal``), not a tolerance. Shapes: the cart-pole (E = 4, full GP), the
cart-double-pendulum (E = 6) on a sparse GP, the double pendulum's two controls, with the
exploration term and box constraints (every kind of entry the backward sweep reads).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from core.cost import cartpole_tip_cost, embed, links_tip_cost
from core.dataset import InputMap, training_data
from core.gp import GP, MODES, GPBlock
from core.kernels import se_moments
from core.learn import PolicyProblem, augmented_gaussian
from core.parallel import Workers, run_tasks, run_tasks_alongside
from core.policy import LinearPolicy, init_rbf_policy
from core.rollout import random_controller, run_trial
from core.safety import BoxConstraints
from core.sparse import SparseGP, initial_inducing
from core.systems import make_system

THREADS = (1, 2, 3)


# --------------------------------------------------------------------------------------------
# the pool
# --------------------------------------------------------------------------------------------


def test_workers_map_keeps_order_and_uses_threads():
    seen = set()

    def f(k):
        seen.add(threading.get_ident())
        return k * k

    with Workers(3) as w:
        assert w.map(f, range(20)) == [k * k for k in range(20)]
    assert w.map(f, range(3)) == [0, 1, 4]  # closed: runs in the caller
    assert threading.get_ident() in seen
    with Workers(1) as w1:
        seen.clear()
        assert w1.map(f, range(5)) == [0, 1, 4, 9, 16]
        assert seen == {threading.get_ident()}  # one thread: no pool at all
    assert run_tasks(None, f, [2, 3]) == [4, 9]


def test_map_alongside_runs_other_in_the_caller_and_keeps_order():
    where = {}

    def other():
        where["other"] = threading.get_ident()
        return "done"

    for th in (1, 2, 3):
        with Workers(th) as w:
            for items in (range(7), range(1), []):
                where.clear()
                res, extra = w.map_alongside(lambda k: 2 * k, items, other)
                assert res == [2 * k for k in items] and extra == "done"
                assert where["other"] == threading.get_ident()
            assert w.map_alongside(lambda k: k, range(3), None) == ([0, 1, 2], None)
    assert run_tasks_alongside(None, lambda k: -k, [1, 2], lambda: 5) == ([-1, -2], 5)


def test_an_error_alongside_is_raised_after_the_groups_finish():
    finished = []

    def task(k):
        finished.append(k)
        return k

    def other():
        raise KeyError("alongside")

    with Workers(2) as w, pytest.raises(KeyError, match="alongside"):
        w.map_alongside(task, range(6), other)
    assert sorted(finished) == [0, 2, 4]  # the pool's group ran to its end; the caller's not


def test_workers_raise_task_errors_and_reject_bad_counts():
    def f(k):
        if k == 2:
            raise ZeroDivisionError("task 2")
        return k

    with Workers(2) as w, pytest.raises(ZeroDivisionError, match="task 2"):
        w.map(f, range(4))
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="positive integer"):
            Workers(bad)
    w = Workers(2)
    w.close()
    w.close()  # idempotent


# --------------------------------------------------------------------------------------------
# the kernel expectations, one task per output pair
# --------------------------------------------------------------------------------------------


def _same_moments(a, b):
    assert np.array_equal(a.M, b.M) and np.array_equal(a.S, b.S) and np.array_equal(a.C, b.C)
    if a.d is None:
        assert b.d is None
        return
    for name in ("dMdm", "dMds", "dSdm", "dSds", "dCdm", "dCds", "dMdp", "dSdp", "dCdp"):
        x, y = getattr(a.d, name), getattr(b.d, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert np.array_equal(x, y), name


@pytest.mark.parametrize("E", [1, 2, 4, 6])
@pytest.mark.parametrize("kw", [{}, {"grad": True}, {"param_grad": True}])
def test_se_moments_identical_for_any_thread_count(E, kw):
    rng = np.random.default_rng(E)
    n, D = 40, 5
    X = rng.standard_normal((n, D))
    beta = rng.standard_normal((E, n))
    log_ell = np.log(0.7 + rng.random((E, D)))
    sf2 = 0.5 + rng.random(E)
    A = rng.standard_normal((D, D))
    m, s = 0.3 * rng.standard_normal(D), 0.1 * A @ A.T
    Kinv = rng.standard_normal((E, n, n)) * 1e-3
    iK = Kinv + np.swapaxes(Kinv, 1, 2)
    ref = se_moments(X, beta, log_ell, sf2, m, s, iK=iK, **kw)
    for th in THREADS:
        with Workers(th) as w:
            _same_moments(ref, se_moments(X, beta, log_ell, sf2, m, s, iK=iK, workers=w, **kw))


# --------------------------------------------------------------------------------------------
# the whole prediction
# --------------------------------------------------------------------------------------------


def _problem(name: str, *, sparse: bool, policy: str, n_basis: int, mode: str, seed: int = 0):
    """A GP (fixed hyperparameters) on two random trials, the tip cost and a policy."""
    rng = np.random.default_rng(seed)
    system = make_system(name, init_std=0.1, noise_std=0.01)
    D, F = system.D, system.F
    imap = InputMap(D, F, system.angle_indices)
    trials = [run_trial(system, random_controller(rng, system.u_max), 20, rng) for _ in range(2)]
    X, Y = training_data(trials, system.angle_indices, tuple(range(D)))
    log_ell = np.log(np.std(X, 0) * 2.0 + 0.3)[None, :].repeat(D, 0)
    hyp = (log_ell, np.log(np.std(Y, 0) + 0.1), np.log(np.std(Y, 0) * 0.05 + 1e-3))
    if sparse:
        gp = SparseGP(X, Y, initial_inducing(X, 25, rng), *hyp)
    else:
        gp = GP(X, Y, *hyp)
    n_free = len(imap.nonangle_indices)
    if name == "cartpole":
        cost = embed(cartpole_tip_cost(0.5, 1.0), [0, n_free, n_free + 1], imap.D_aug)
    else:
        cart = name == "cart_double_pendulum"
        idx = ([0] if cart else []) + list(range(n_free, n_free + 4))
        cost = embed(links_tip_cost(system.link_lengths, 1.5, cart=cart), idx, imap.D_aug)
    mu0, S0 = np.zeros(D), 0.1**2 * np.eye(D)
    if policy == "rbf":
        m_aug, _ = augmented_gaussian(mu0, S0, imap)
        pol = init_rbf_policy(
            rng, m_aug, 0.3**2 * np.eye(imap.D_aug), n_basis, F, np.zeros(imap.D_aug), 0.5
        )
    else:
        pol = LinearPolicy(0.3 * rng.standard_normal((F, imap.D_aug)), 0.1 * np.ones(F))
    return system, imap, gp, cost, pol, mu0, S0


CASES = [
    # name, sparse, policy, n_basis, mode, exploration, risk
    ("cartpole", False, "rbf", 30, "moment_matching", 0.0, False),  # E = 4, P = 185
    ("cartpole", False, "rbf", 30, "mean", -0.2, True),
    ("cart_double_pendulum", True, "rbf", 12, "moment_matching", 0.0, False),  # E = 6, P = 116
    ("cart_double_pendulum", True, "rbf", 12, "moment_matching", 0.1, True),
    ("double_pendulum", False, "rbf", 16, "moment_matching", 0.0, True),  # F = 2, P = 134
    ("double_pendulum", True, "linear", 0, "linearization", 0.0, False),  # P = 14: one block
]


@pytest.mark.parametrize("name, sparse, policy, n_basis, mode, expl, risky", CASES)
def test_J_and_gradient_identical_for_1_2_3_threads(
    name, sparse, policy, n_basis, mode, expl, risky
):
    assert mode in MODES
    system, imap, gp, cost, pol, mu0, S0 = _problem(
        name, sparse=sparse, policy=policy, n_basis=n_basis, mode=mode
    )
    risk = None
    if risky:  # the first state within +-1 (a bound the prediction comes near)
        N = imap.D + 2 * len(imap.angle_indices)
        risk = BoxConstraints(np.eye(N)[:1], np.array([-1.0]), np.array([1.0]))
    H = 6

    def predict(workers, grad=True):
        problem = PolicyProblem(
            system.u_max,
            GPBlock(gp, mode, workers=workers),
            cost,
            imap,
            mu0,
            S0,
            H,
            exploration=expl,
            risk=risk,
            xi=1.0 if risky else 0.0,
        )
        return problem.predict(pol, grad=grad)

    ref, ref_value = predict(None), predict(None, grad=False)
    assert np.isfinite(ref.J) and np.all(np.isfinite(ref.dJdp)) and np.any(ref.dJdp != 0)
    for th in THREADS:
        with Workers(th) as w:
            got = predict(w)
            value_only = predict(w, grad=False)
        # (J alone sums the same terms in another order than J with dJ/dθ: compared apart)
        assert got.J == ref.J and value_only.J == ref_value.J
        assert np.array_equal(value_only.Sigma, ref_value.Sigma)
        assert np.array_equal(got.dJdp, ref.dJdp)
        assert np.array_equal(got.mu, ref.mu) and np.array_equal(got.Sigma, ref.Sigma)
        assert np.array_equal(got.cost_var, ref.cost_var)
        if risky:
            assert got.log_q == ref.log_q and np.array_equal(got.dlogq_dp, ref.dlogq_dp)
