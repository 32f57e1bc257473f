"""Policy optimisation: minimise J(θ) with its analytic gradient (seed, Alg. 1, line 5)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from core.minimize import minimize_cg

__all__ = ["METHODS", "Evaluation", "OptimizeResult", "minimize_policy"]

#: The optimisers: scipy's L-BFGS-B and CG, and our line-search CG (or BFGS) in the style of
#: the MATLAB reference's ``minimize.m`` (:func:`core.minimize.minimize_cg`).
METHODS = ("L-BFGS-B", "CG", "minimize-CG", "minimize-BFGS")


@dataclass(frozen=True, slots=True)
class Evaluation:
    """One evaluation of the objective inside the optimiser.

    Attributes
    ----------
    index : int
        Evaluation counter, from 0.
    J : float
        Expected long-term cost at this evaluation.
    grad_norm : float
        Euclidean norm of dJ/dθ.
    seconds : float
        Wall time of this evaluation.
    """

    index: int
    J: float
    grad_norm: float
    seconds: float


@dataclass(frozen=True, slots=True)
class OptimizeResult:
    """Outcome of :func:`minimize_policy`.

    Attributes
    ----------
    p : ndarray of shape (P,)
        The best parameters evaluated (lowest J).
    J : float
        J at ``p``.
    J0 : float
        J at the starting parameters.
    n_evals : int
    message : str
        The optimiser's own stopping message.
    trace : list of Evaluation
    Hinv : ndarray of shape (P, P) or None
        "minimize-BFGS": the optimiser's inverse-Hessian approximation at its end (the warm
        curvature of a next optimisation); None with the other methods.
    """

    p: np.ndarray
    J: float
    J0: float
    n_evals: int
    message: str
    trace: list[Evaluation] = field(default_factory=list)
    Hinv: np.ndarray | None = None


def minimize_policy(
    objective: Callable[[np.ndarray], tuple[float, np.ndarray]],
    p0: np.ndarray,
    *,
    method: str = "L-BFGS-B",
    max_iter: int = 150,
    max_evals: int | None = None,
    tol: float = 1e-9,
    bounds: np.ndarray | None = None,
    callback: Callable[[Evaluation], None] | None = None,
    Hinv0: np.ndarray | None = None,
) -> OptimizeResult:
    """Minimise J(θ) with scipy's L-BFGS-B (or CG, or :func:`core.minimize.minimize_cg`).

    Parameters
    ----------
    objective : callable
        ``objective(p) -> (J, dJdp)`` with ``dJdp`` of shape (P,).
    p0 : ndarray of shape (P,)
        Starting parameters (the previous iteration's policy for a warm start).
    method : {"L-BFGS-B", "CG", "minimize-CG", "minimize-BFGS"}
    max_iter : int
        Iteration limit of the optimiser (line searches).
    max_evals : int, optional
        Limit on objective evaluations (L-BFGS-B's ``maxfun``, which its last line search may
        overrun; never exceeded by "minimize-CG" and "minimize-BFGS"; not passed to scipy's
        CG); default
        2 · max_iter + 20.
    tol : float
        Relative tolerance on J (L-BFGS-B's ``ftol``; CG's ``gtol`` on the gradient norm;
        the minimize methods have none: they stop on their budgets or after two failed line
        searches).
    bounds : ndarray of shape (P, 2), optional
        Lower and upper bound per parameter (``±inf`` for none); L-BFGS-B only.
    callback : callable, optional
        Called with each :class:`Evaluation` (progress bars, traces).
    Hinv0 : ndarray of shape (P, P), optional
        "minimize-BFGS" only: the inverse Hessian to start from (warm curvature, e.g. the
        previous iteration's ``OptimizeResult.Hinv``; :func:`core.minimize.minimize_cg`).

    Returns
    -------
    OptimizeResult
        The best evaluated parameters, which is never worse than ``p0``.

    Raises
    ------
    ValueError
        An unknown method, bounds with a method other than "L-BFGS-B", ``Hinv0`` with a
        method other than "minimize-BFGS" (or not a symmetric positive definite (P, P)
        matrix).
    KeyboardInterrupt
        Ctrl-C inside the objective, with every method (``minimize_cg`` itself stops cleanly
        and keeps its best point; here it is re-raised so that every method behaves alike).

    Steps
    -----
    1) wrap the objective to record every evaluation and keep the best one;
    2) run the optimiser;
    3) return the best evaluated point (the optimiser's last iterate can be worse after a
       failed line search).
    """
    if method not in METHODS:
        allowed = ", ".join(repr(m) for m in METHODS)
        raise ValueError(f"unknown optimiser {method!r}; allowed: {allowed}")
    p0 = np.array(p0, dtype=float)
    if bounds is not None:
        if method != "L-BFGS-B":
            raise ValueError("parameter bounds need method 'L-BFGS-B'")
        bounds = np.asarray(bounds, dtype=float)
        if bounds.shape != (p0.size, 2) or np.any(bounds[:, 0] > bounds[:, 1]):
            raise ValueError(f"bounds must be of shape ({p0.size}, 2) with lower <= upper")
        p0 = np.clip(p0, bounds[:, 0], bounds[:, 1])
    if Hinv0 is not None and method != "minimize-BFGS":
        raise ValueError(
            f"a warm inverse Hessian (Hinv0) needs method 'minimize-BFGS', not {method!r}"
        )
    trace: list[Evaluation] = []
    best = {"J": np.inf, "p": p0.copy()}

    # 1) record evaluations, keep the best
    def fun(p: np.ndarray) -> tuple[float, np.ndarray]:
        t0 = time.perf_counter()
        J, g = objective(p)
        J = float(J)
        if not np.isfinite(J) or not np.all(np.isfinite(g)):
            J, g = 1e10, np.zeros_like(p)
        ev = Evaluation(len(trace), J, float(np.linalg.norm(g)), time.perf_counter() - t0)
        trace.append(ev)
        if J < best["J"]:
            best["J"], best["p"] = J, np.array(p, dtype=float)
        if callback is not None:
            callback(ev)
        return J, g

    # 2) optimise
    if max_evals is None:
        max_evals = 2 * max_iter + 20
    if method in ("minimize-CG", "minimize-BFGS"):
        directions = "cg" if method == "minimize-CG" else "bfgs"
        res = minimize_cg(
            fun, p0, max_iter, max_evals=max_evals, directions=directions, Hinv0=Hinv0
        )
        if res.reason == "interrupted":
            raise KeyboardInterrupt
        message, Hinv = res.reason, res.Hinv
    else:
        Hinv = None
        if method == "L-BFGS-B":
            options = {"maxiter": max_iter, "maxfun": max_evals, "ftol": tol, "gtol": 1e-10}
        else:
            options = {"maxiter": max_iter, "gtol": tol}
        message = minimize(fun, p0, jac=True, method=method, options=options, bounds=bounds).message
    # 3) best evaluated point
    return OptimizeResult(
        p=best["p"],
        J=float(best["J"]),
        J0=trace[0].J,
        n_evals=len(trace),
        message=str(message),
        trace=trace,
        Hinv=Hinv,
    )
