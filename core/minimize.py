"""Line-search conjugate gradients (or BFGS) in the style of Rasmussen's ``minimize.m``.

The MATLAB PILCO reference optimises policies (and GP hyperparameters) with Carl Rasmussen's
``minimize``: Polak-Ribière conjugate directions, and along each direction a line search that
brackets a point satisfying the strong Wolfe-Powell conditions by cubic extrapolation, then
narrows the bracket by cubic or quadratic interpolation, all under a budget of function
evaluations or of line searches. This module is our own implementation from that description
(the constants are those of the classic ``minimize.m``):

* sufficient decrease ``f(x + a s) <= f(x) + rho a f'(0)`` with ``rho = 0.01``;
* curvature ``|f'(a)| <= -sigma f'(0)`` with ``sigma = 0.5``;
* extrapolation by at most ``ext = 3`` times the current step, interpolation at least
  ``int_ = 0.1`` of the bracket away from its ends;
* at most ``max_per_search = 20`` evaluations per line search;
* the first step of a line search is the previous one scaled by the ratio of the slopes, at
  most ``ratio = 100``;
* a failed line search is retried once along the steepest descent; two failures in a row stop.

With BFGS directions the inverse Hessian of the end can be handed to the next minimisation of
a nearby function (``Hinv0``, the policy of the next PILCO iteration on its refitted model), which
then starts with a quasi-Newton step instead of the steepest descent (README "The policy
optimiser").

``f'(a)`` is the directional derivative ``grad f(x + a s) · s``. Nothing here prints, keeps
state between calls or draws random numbers: the same ``fun`` and ``x0`` give the same
iterates bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.moments import symmetrize

__all__ = ["MinimizeResult", "minimize_cg"]

#: Stopping reasons of :func:`minimize_cg`.
REASONS = (
    "line-search budget reached",
    "evaluation budget reached",
    "two line searches in a row failed",
    "zero gradient",
    "interrupted",
)


@dataclass(frozen=True, slots=True)
class MinimizeResult:
    """Outcome of :func:`minimize_cg`.

    Attributes
    ----------
    x : ndarray of shape (P,)
        The best point evaluated (lowest finite f).
    f : float
        f at ``x``.
    history : list of (int, float)
        ``(evaluations so far, f)`` at the start and after each accepted line search; f
        decreases strictly along it.
    n_evals : int
        Evaluations of ``fun`` (each gives f and its gradient).
    n_line_searches : int
        Line searches started (accepted or not).
    reason : str
        Why it stopped (one of :data:`REASONS`).
    Hinv : ndarray of shape (P, P) or None
        BFGS directions: the last inverse-Hessian approximation an update made (symmetric
        positive definite; a reset to the identity after it, on a failed line search, does
        not discard it; ``Hinv0`` or the identity when no update was made); None with CG
        directions.
    """

    x: np.ndarray
    f: float
    history: list[tuple[int, float]] = field(default_factory=list)
    n_evals: int = 0
    n_line_searches: int = 0
    reason: str = ""
    Hinv: np.ndarray | None = None


class _Budget(Exception):
    """Raised internally when the evaluation budget is spent."""


class _Counter:
    """Evaluates ``fun``, counts evaluations against the budget and keeps the best point."""

    def __init__(self, fun, max_evals: int) -> None:
        self.fun = fun
        self.max_evals = max_evals
        self.n = 0
        self.best_f = np.inf
        self.best_x: np.ndarray | None = None

    def left(self) -> int:
        return self.max_evals - self.n

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """f and its gradient at ``x``; a non-finite value or gradient comes back as f = inf."""
        if self.n >= self.max_evals:
            raise _Budget
        f, g = self.fun(x.copy())
        self.n += 1
        f = float(f)
        g = np.array(g, dtype=float).reshape(x.shape)
        if not (np.isfinite(f) and np.all(np.isfinite(g))):
            return np.inf, np.full_like(x, np.nan)
        if f < self.best_f:
            self.best_f, self.best_x = f, x.copy()
        return f, g


def _extrapolate(x1, f1, d1, x2, f2, d2, ext, int_):
    """Next trial step beyond ``x2`` from the cubic through (x1, f1, d1) and (x2, f2, d2)."""
    h = x2 - x1
    A = 6.0 * (f1 - f2) + 3.0 * (d2 + d1) * h
    B = 3.0 * (f2 - f1) - (2.0 * d1 + d2) * h
    disc = B * B - A * d1 * h * h
    with np.errstate(all="ignore"):
        den = B + np.sqrt(disc) if disc >= 0 else np.nan
        x3 = x1 - d1 * h * h / den if den != 0 else np.nan
    if not np.isfinite(x3) or x3 < 0 or x3 > x2 * ext:
        return x2 * ext  # no usable minimum ahead: extrapolate as far as allowed
    return max(x3, x2 + int_ * h)  # at least a little beyond x2


def _interpolate(x2, f2, d2, x4, f4, d4, f0, int_):
    """Next trial step inside the bracket [x2, x4] (quadratic when f4 > f0, else cubic)."""
    h = x4 - x2
    with np.errstate(all="ignore"):
        if f4 > f0:
            x3 = x2 - 0.5 * d2 * h * h / (f4 - f2 - d2 * h)
        else:
            A = 6.0 * (f2 - f4) / h + 3.0 * (d4 + d2)
            B = 3.0 * (f4 - f2) - (2.0 * d2 + d4) * h
            x3 = x2 + (np.sqrt(B * B - A * d2 * h * h) - B) / A
    if not np.isfinite(x3):
        x3 = 0.5 * (x2 + x4)  # bisect
    return min(max(x3, x2 + int_ * h), x4 - int_ * h)


def minimize_cg(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    length: int,
    *,
    max_evals: int | None = None,
    rho: float = 0.01,
    sigma: float = 0.5,
    ext: float = 3.0,
    int_: float = 0.1,
    max_per_search: int = 20,
    ratio: float = 100.0,
    callback: Callable[[int, int, float], None] | None = None,
    directions: str = "cg",
    Hinv0: np.ndarray | None = None,
) -> MinimizeResult:
    """Minimise a smooth function by Polak-Ribière CG with a Wolfe-Powell line search.

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (f, grad)`` with ``grad`` of the shape of ``x``. A non-finite f or
        gradient counts as an evaluation and as a point far too high. A ``KeyboardInterrupt``
        raised inside it (Ctrl-C) stops the minimisation, which returns the best point so far
        with reason ``"interrupted"`` (re-raised when no evaluation has finished).
    x0 : ndarray of shape (P,)
    length : int
        The budget as in ``minimize.m``: positive, the number of line searches; negative,
        minus the number of evaluations.
    max_evals : int, optional
        A second limit on evaluations, applied with a positive ``length`` (both budgets then
        hold; the stricter one stops). Never exceeded.
    rho, sigma : float
        Wolfe-Powell constants (sufficient decrease, curvature), ``0 < rho < sigma < 1``.
    ext, int_ : float
        Extrapolation limit (times the current step) and the interpolation margin (fraction of
        the bracket).
    max_per_search : int
        Evaluations per line search at most.
    ratio : float
        Largest growth of the first step from one line search to the next.
    callback : callable, optional
        Called after each line search with (line searches so far, evaluations so far, best f
        so far); for traces and benchmarks.
    directions : {"cg", "bfgs"}
        ``"cg"``: Polak-Ribière conjugate directions, the first step of a line search from
        the slope ratio. ``"bfgs"``: quasi-Newton directions ``-H grad`` from the full BFGS
        update of the inverse Hessian H (start and reset: the identity, scaled by
        ``t·y / y·y`` at its first update; an update is skipped when the curvature ``t·y`` is
        not positive), first step 1; the method the reference's PILCO settings get from the
        newer ``minimize.m`` for fewer than 1000 parameters.
    Hinv0 : ndarray of shape (P, P), optional
        BFGS only: the inverse Hessian to start from (a warm start, e.g. ``Hinv`` of an
        earlier result), symmetric positive definite. The first direction is then
        ``-Hinv0 grad`` with a first step of 1, and the updates continue from it; a reset (a
        failed line search, an ascent direction) still goes back to the identity. None: the
        identity and the steepest descent, as ``minimize.m``.

    Returns
    -------
    MinimizeResult

    Raises
    ------
    ValueError
        A zero ``length``, a non-positive ``max_evals``, constants out of range, a
        ``Hinv0`` that is not a symmetric positive definite (P, P) matrix or comes with CG
        directions, or a non-finite f at ``x0``.
    KeyboardInterrupt
        Raised inside ``fun`` before its first evaluation finished.

    Steps
    -----
    1) evaluate at x0; the first direction is the steepest descent, the first step
       ``1 / (1 + |grad|²)`` (a unit reduction of f expected); with ``Hinv0``, the
       quasi-Newton direction ``-Hinv0 grad`` and a first step of 1;
    2) per line search: extrapolate (cubic, at most ``ext`` times the step) until the slope
       is no longer steep or f no longer sufficiently lower; then interpolate inside the
       bracket until the strong Wolfe-Powell conditions hold or the search's evaluations
       run out;
    3) accepted: move there, Polak-Ribière (or BFGS) direction (steepest descent when it is
       not a descent direction), next first step from the slope ratio (BFGS: 1); failed: go
       back to the best point of the search and try the steepest descent once (BFGS: with H
       reset), or stop after a second failure;
    4) return the best point evaluated.
    """
    length = int(length)
    if length == 0:
        raise ValueError("length must be positive (line searches) or negative (evaluations)")
    if max_evals is not None and max_evals < 1:
        raise ValueError(f"max_evals must be positive, got {max_evals}")
    if not (0.0 < rho < sigma < 1.0) or ext <= 1.0 or not (0.0 < int_ < 0.5):
        raise ValueError("need 0 < rho < sigma < 1, ext > 1 and 0 < int_ < 0.5")
    if directions not in ("cg", "bfgs"):
        raise ValueError(f"directions must be 'cg' or 'bfgs', not {directions!r}")
    evals_cap = -length if length < 0 else (max_evals if max_evals is not None else 2**62)
    if length < 0 and max_evals is not None:
        evals_cap = min(evals_cap, max_evals)
    searches_cap = length if length > 0 else 2**62
    x = np.array(x0, dtype=float).reshape(-1)
    if Hinv0 is not None:
        if directions != "bfgs":
            raise ValueError("Hinv0 (a warm inverse Hessian) needs directions='bfgs'")
        Hinv0 = np.array(Hinv0, dtype=float)
        if Hinv0.shape != (x.size, x.size):
            raise ValueError(f"Hinv0 has shape {Hinv0.shape}, expected {(x.size, x.size)}")
        if not np.all(np.isfinite(Hinv0)) or not np.array_equal(Hinv0, Hinv0.T):
            raise ValueError("Hinv0 must be finite and symmetric")
        try:
            np.linalg.cholesky(Hinv0)
        except np.linalg.LinAlgError:
            raise ValueError("Hinv0 must be positive definite") from None
    f = _Counter(fun, evals_cap)
    history: list[tuple[int, float]] = []
    n_ls = 0
    reason = ""

    Hinv = np.eye(x.size) if directions == "bfgs" else None
    fresh_H = True
    H_end = Hinv  # the result's: the last updated (or the start's) inverse Hessian

    def result(why: str) -> MinimizeResult:
        H = None if H_end is None else symmetrize(H_end)
        return MinimizeResult(f.best_x.copy(), float(f.best_f), history, f.n, n_ls, why, H)

    def steepest(df: np.ndarray) -> tuple[np.ndarray, float]:
        """The steepest-descent direction and its slope; BFGS forgets its curvature."""
        nonlocal Hinv, fresh_H
        if Hinv is not None:
            Hinv, fresh_H = np.eye(x.size), True
        return -df, float(-(df @ df))

    # 1) the start
    f0, df0 = f(x)
    if not np.isfinite(f0):
        raise ValueError("f (or its gradient) is not finite at x0")
    history.append((f.n, f0))
    s, d0 = steepest(df0)
    if d0 == 0.0:
        return result("zero gradient")
    x3 = 1.0 / (1.0 - d0)
    if Hinv0 is not None:  # the warm curvature: a quasi-Newton first step
        s_warm = -Hinv0 @ df0
        d_warm = float(df0 @ s_warm)
        if d_warm < 0:  # always, for a positive definite Hinv0 and a non-zero gradient
            Hinv, fresh_H, s, d0, x3 = Hinv0, False, s_warm, d_warm, 1.0
            H_end = Hinv
    failed = False
    try:
        while n_ls < searches_cap and f.left() > 0:
            n_ls += 1
            # 2) line search along s from x (f0, df0, slope d0); X0 the best point of it
            X0, F0, dF0 = x.copy(), f0, df0.copy()
            M = min(max_per_search, f.left())
            x2, f2, d2 = 0.0, f0, d0
            f3, df3, d3 = f0, df0, d0
            # extrapolation
            while True:
                ok = False
                while not ok and M > 0:
                    M -= 1
                    f3, df3 = f(x + x3 * s)
                    if np.isfinite(f3):
                        ok = True
                    else:
                        x3 = 0.5 * (x2 + x3)  # bisect back towards the last good step
                if ok and f3 < F0:
                    X0, F0, dF0 = x + x3 * s, f3, df3.copy()
                d3 = float(df3 @ s) if ok else np.inf
                if not ok or d3 > sigma * d0 or f3 > f0 + x3 * rho * d0 or M == 0:
                    break
                x1, f1, d1 = x2, f2, d2
                x2, f2, d2 = x3, f3, d3
                x3 = _extrapolate(x1, f1, d1, x2, f2, d2, ext, int_)
            # interpolation
            x4, f4, d4 = x3, f3, d3
            while (abs(d3) > -sigma * d0 or f3 > f0 + x3 * rho * d0) and M > 0:
                if d3 > 0 or f3 > f0 + x3 * rho * d0:
                    x4, f4, d4 = x3, f3, d3  # a new upper end of the bracket
                else:
                    x2, f2, d2 = x3, f3, d3  # a new lower end
                x3 = _interpolate(x2, f2, d2, x4, f4, d4, f0, int_)
                M -= 1
                f3, df3 = f(x + x3 * s)
                d3 = float(df3 @ s) if np.isfinite(f3) else np.inf
                if f3 < F0:
                    X0, F0, dF0 = x + x3 * s, f3, df3.copy()
            # 3) accept, or fall back to the best point and the steepest descent
            if np.isfinite(f3) and abs(d3) < -sigma * d0 and f3 < f0 + x3 * rho * d0:
                x = x + x3 * s
                f0 = f3
                history.append((f.n, f0))
                if callback is not None:
                    callback(n_ls, f.n, f.best_f)
                if Hinv is None:  # Polak-Ribière
                    beta = (df3 @ df3 - df0 @ df3) / (df0 @ df0)
                    s = beta * s - df3
                else:  # BFGS update of the inverse Hessian with t = step, y = change of grad
                    t, y = x3 * s, df3 - df0
                    ty = float(t @ y)
                    if ty > 0:
                        if fresh_H:  # scale the identity to the curvature seen along t
                            Hinv = (ty / float(y @ y)) * np.eye(x.size)
                            fresh_H = False
                        Hy = Hinv @ y
                        Hinv = Hinv + ((ty + y @ Hy) / ty**2) * np.outer(t, t)
                        Hinv = Hinv - (np.outer(Hy, t) + np.outer(t, Hy)) / ty
                        H_end = Hinv
                    s = -Hinv @ df3
                df0 = df3
                d_prev = d0
                d0 = float(df0 @ s)
                if d0 >= 0:  # not a descent direction: steepest descent
                    s, d0 = steepest(df0)
                if d0 == 0.0:
                    return result("zero gradient")
                if Hinv is None:
                    x3 = x3 * min(ratio, d_prev / (d0 - np.finfo(float).tiny))
                else:
                    x3 = 1.0
                failed = False
            else:
                x, f0, df0 = X0, F0, dF0
                if F0 < history[-1][1]:
                    history.append((f.n, F0))
                if callback is not None:
                    callback(n_ls, f.n, f.best_f)
                if failed:
                    return result("two line searches in a row failed")
                s, d0 = steepest(df0)
                if d0 == 0.0:
                    return result("zero gradient")
                x3 = 1.0 / (1.0 - d0)
                failed = True
    except _Budget:  # only when the cap is hit mid-search, which M prevents; kept as a guard
        pass
    except KeyboardInterrupt:
        return result("interrupted")
    # 4) out of budget
    reason = "evaluation budget reached" if f.left() <= 0 else "line-search budget reached"
    return result(reason)
