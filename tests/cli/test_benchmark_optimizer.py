"""benchmarks/optimizer.py's pieces on a tiny synthetic problem: the map, starts, traces."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.cli.test_benchmarks import bench


@pytest.fixture(scope="module")
def case():
    bo = bench("optimizer")
    c = bo.synthetic_case(n=40)
    return bo, replace(c, n_basis=5, problem=replace(c.problem, H=5))


def test_synthetic_map_is_an_unstable_pole_the_control_pushes():
    bo = bench("optimizer")
    tilt = np.array([[0.0, 0.0, 0.0, 0.1]])
    nxt = bo.cartpole_like_step(tilt, np.zeros((1, 1)))
    assert nxt[0, 3] > 0.1 and nxt[0, 2] > 0  # the pole falls further
    pushed = bo.cartpole_like_step(tilt, np.ones((1, 1)))
    assert pushed[0, 1] > 0 and pushed[0, 2] < nxt[0, 2]  # the cart accelerates under it


@pytest.mark.parametrize("init", ["ours", "peer"])
def test_starts_are_seeded(case, init):
    bo, c = case
    a, b = bo.start_policy(c, 3, init, 1e-4), bo.start_policy(c, 3, init, 1e-4)
    assert np.array_equal(a.params, b.params)
    assert not np.array_equal(a.params, bo.start_policy(c, 4, init, 1e-4).params)
    assert a.n_basis == 5 and a.sn2 == 1e-4


@pytest.mark.parametrize(
    "name", ["lbfgsb", "lbfgsb-m3", "scipy-cg", "minimize-cg", "minimize-bfgs"]
)
def test_every_optimiser_is_traced_from_the_same_start(case, name):
    bo, c = case
    policy = bo.start_policy(c, 0, "ours", 1e-4)
    J0 = c.problem.predict(policy).J
    tr = bo.run_optimizer(name, c.problem, policy, 3, bounds=True)
    assert tr.J[0] == pytest.approx(J0, rel=1e-8) and min(tr.J) < J0
    assert 1 <= len(tr.ends) <= 3 and tr.ends == sorted(tr.ends) and tr.ends[-1] <= len(tr.J)
    assert (
        tr.best_after_searches(1) >= tr.best_after_searches(3) == tr.best_after_evals(tr.ends[-1])
    )
    assert tr.best_after_searches(99) == min(tr.J)


def test_warm_curvature_chain_hands_each_inverse_hessian_to_the_next_iteration(case):
    bo, c = case
    first = bo.start_policy(c, 0, "ours", 1e-4)
    warm = bo.run_optimizer("minimize-bfgs", c.problem, first, 3, bounds=False)
    prev = first.with_params(first.params)  # a stand-in for the run's policy of iteration 1
    cases = {1: c, 2: replace(c, warm=prev)}
    chain = dict(bo.curvature_chain(cases, 2, 3, 1e-4))
    assert sorted(chain) == [1, 2]
    # link 1 is minimize-bfgs from the ours start of seed 0; link 2 starts from its Hinv
    assert chain[1].J == warm.J and chain[1].Hinv.tobytes() == warm.Hinv.tobytes()
    again = bo.run_optimizer("minimize-bfgs", c.problem, prev, 3, False, chain[1].Hinv)
    assert chain[2].J == again.J
    cold = bo.run_optimizer("minimize-bfgs", c.problem, prev, 3, bounds=False)
    assert chain[2].J != cold.J and chain[2].J[0] == cold.J[0]
    with pytest.raises(ValueError, match="minimize-bfgs"):
        bo.run_optimizer("lbfgsb", c.problem, prev, 3, True, chain[1].Hinv)
