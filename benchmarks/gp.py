"""Median wall-clock times of GP training and moment matching (issue 3's benchmark).

Problem: n = 250 training points, D = 6 inputs, E = 4 outputs, float64. Inputs q ~ U(-2, 2)^6
(fixed seed) and targets from smooth nonlinear functions plus N(0, 0.02²) noise:

    y1 = sin(q1) + 0.3 q2
    y2 = cos(q2 + 0.5 q3) exp(-q4² / 8)
    y3 = tanh(q5) q1 / 2
    y4 = 0.2 q6² - 0.5 sin(q3 q4 / 2)

so every output has relevant and irrelevant inputs, as the cart-pole deltas do.

Training (:func:`core.gp.fit`) is timed for the whole model (all 4 outputs, K̃⁻¹ and β
included) with ``restarts`` = 2 (the default: 3 L-BFGS-B runs per output), 1 (2 runs per
output, the analogue of GPflow-PILCO's ``restarts=1``, which optimises once and restarts once)
and 0 (a single run), each as the median of ``REPEATS_FIT`` fits with the same data and
generator seed. One call of the moment-matching block (:class:`core.gp.GPBlock`) at a Gaussian
input is timed without and with derivatives (median of many calls); the mean and linearisation
modes are shown for comparison. The final negative log marginal likelihood per output is
printed for each restart setting.

Run: ``.venv/bin/python benchmarks/gp.py``
"""

from __future__ import annotations

import time

import numpy as np

from core.gp import MODES, GPBlock, fit

REPEATS_FIT = 5


def data(rng: np.random.Generator, n: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """The benchmark's training set: X of shape (n, 6), Y of shape (n, 4)."""
    q = rng.uniform(-2.0, 2.0, size=(n, 6))
    f = np.column_stack(
        [
            np.sin(q[:, 0]) + 0.3 * q[:, 1],
            np.cos(q[:, 1] + 0.5 * q[:, 2]) * np.exp(-(q[:, 3] ** 2) / 8),
            np.tanh(q[:, 4]) * q[:, 0] / 2,
            0.2 * q[:, 5] ** 2 - 0.5 * np.sin(q[:, 2] * q[:, 3] / 2),
        ]
    )
    return q, f + 0.02 * rng.normal(size=f.shape)


def _median_s(f, repeats: int, warmup: bool = True) -> float:
    if warmup:
        f()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    """Print the median times and the final likelihoods."""
    X, Y = data(np.random.default_rng(0))
    n, D = X.shape
    E = Y.shape[1]
    print(f"GP training, n={n}, D={D}, E={E}, median of {REPEATS_FIT} fits (total, all outputs)")
    gps = {}
    for restarts in (2, 1, 0):
        results = []

        def run(restarts=restarts, results=results):
            results.append(fit(X, Y, rng=np.random.default_rng(1), restarts=restarts))

        t = _median_s(run, REPEATS_FIT)
        gp, info = results[-1]
        gps[restarts] = gp
        nll = " ".join(f"{v:9.3f}" for v in info.nlml)
        print(
            f"  restarts={restarts} ({restarts + 1} runs/output): {t:7.3f} s   "
            f"evals/output {info.n_evals.tolist()}   NLL per output [{nll}]"
        )
    gp = gps[2]
    rng = np.random.default_rng(2)
    A = rng.normal(size=(D, D)) * 0.2
    m, s = rng.uniform(-1, 1, size=D), A @ A.T + 0.01 * np.eye(D)
    print(f"GPBlock call at N(m, s), n={n}, D={D}, E={E}, median of runs")
    for mode in MODES:
        block = GPBlock(gp, mode)
        t0 = _median_s(lambda block=block: block(m, s), 100)
        t1 = _median_s(lambda block=block: block(m, s, grad=True), 30)
        print(
            f"  {mode:16s} no derivatives {1e3 * t0:8.3f} ms   with derivatives {1e3 * t1:8.3f} ms"
        )


if __name__ == "__main__":
    main()
