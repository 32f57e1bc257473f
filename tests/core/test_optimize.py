"""Policy optimiser wrapper: best point kept, trace recorded, both methods, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import rosen, rosen_der

from core.optimize import minimize_policy


def _rosen(p):
    return rosen(p), rosen_der(p)


@pytest.mark.parametrize("method", ["L-BFGS-B", "CG"])
def test_minimises_rosenbrock_and_records_every_evaluation(method):
    seen = []
    res = minimize_policy(
        _rosen, np.array([-1.2, 1.0]), method=method, max_iter=500, tol=1e-12, callback=seen.append
    )
    assert res.J < 1e-8 and np.allclose(res.p, [1.0, 1.0], atol=1e-3)
    assert res.J0 == pytest.approx(rosen([-1.2, 1.0]))
    assert res.n_evals == len(res.trace) == len(seen)
    assert [e.index for e in res.trace] == list(range(res.n_evals))
    assert res.J == min(e.J for e in res.trace)


def test_returns_best_evaluated_point_not_last_iterate():
    """An objective whose last evaluations get worse: the best one is what comes back."""
    calls = []

    def f(p):
        calls.append(p.copy())
        J, g = _rosen(p)
        if len(calls) > 3:
            J += 1e3  # from the 4th evaluation on, every point looks far worse
        return J, g

    p0 = np.array([-1.2, 1.0])
    res = minimize_policy(f, p0, max_iter=20)
    best = min(range(len(res.trace)), key=lambda k: res.trace[k].J)
    assert best < 3
    assert np.array_equal(res.p, calls[best]) and res.J <= res.J0


def test_non_finite_objective_is_treated_as_very_bad():
    def f(p):
        if p[0] > 0.5:
            return np.nan, np.full_like(p, np.nan)
        return _rosen(p)

    res = minimize_policy(f, np.array([-1.2, 1.0]), max_iter=50)
    assert np.isfinite(res.J) and res.p[0] <= 0.5


def test_rejects_unknown_method():
    with pytest.raises(ValueError, match="allowed"):
        minimize_policy(_rosen, np.zeros(2), method="BFGS")
