"""Median wall-clock time of :func:`core.kernels.se_moments` on a GP-sized problem.

n = 250 training points, D = 6 inputs, E = 4 outputs (the cart-pole GP), float64. Prints one
line per mode: without derivatives, with input derivatives (``grad``), and with parameter
derivatives as well (``param_grad``, shown for completeness on this size); then the RBF
policy's size (n = 50, D = 5, E = 1, no ``iK``).

Run: ``.venv/bin/python benchmarks/kernels.py`` (and compare with ``OPENBLAS_NUM_THREADS=1``:
on a 2-core machine whose other core is busy, OpenBLAS's threaded small products can stall).
"""

from __future__ import annotations

import os
import time

import numpy as np

from core.kernels import se_kernel, se_moments


def _problem(rng: np.random.Generator, n: int = 250, D: int = 6, E: int = 4):
    X = rng.normal(size=(n, D))
    log_ell = np.log(rng.uniform(0.7, 2.0, size=(E, D)))
    sf2 = rng.uniform(0.5, 2.0, size=E)
    iK = np.stack(
        [np.linalg.inv(se_kernel(X, X, log_ell[a], sf2[a]) + 0.01 * np.eye(n)) for a in range(E)]
    )
    beta = np.einsum("enk,ek->en", iK, rng.normal(size=(E, n)))
    A = rng.normal(size=(D, D)) * 0.3
    m, s = rng.normal(size=D) * 0.5, A @ A.T + 0.01 * np.eye(D)
    return X, beta, log_ell, sf2, m, s, iK


def _median_ms(f, repeats: int) -> float:
    f()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> None:
    """Print the median times."""
    rng = np.random.default_rng(0)
    X, beta, log_ell, sf2, m, s, iK = _problem(rng)
    n, D = X.shape
    E = beta.shape[0]
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(
        f"se_moments, n={n}, D={D}, E={E}, with iK (GP moment matching), "
        f"OPENBLAS_NUM_THREADS={threads}, median of runs"
    )
    for label, kw, reps in [
        ("no derivatives", {}, 200),
        ("grad=True", {"grad": True}, 200),
        ("param_grad=True", {"param_grad": True}, 50),
    ]:
        t = _median_ms(lambda kw=kw: se_moments(X, beta, log_ell, sf2, m, s, iK=iK, **kw), reps)
        print(f"  {label:16s} {t:8.3f} ms")
    # the RBF policy's use: n_b = 50 centres, D = 5, one output, no iK, parameter derivatives
    Xp, bp, lp = X[:50, :5], beta[:1, :50], log_ell[:1, :5]
    mp, sp = m[:5], s[:5, :5]
    print("se_moments, n=50, D=5, E=1, no iK (RBF policy), median of runs")
    for label, kw in [("no derivatives", {}), ("param_grad=True", {"param_grad": True})]:
        t = _median_ms(lambda kw=kw: se_moments(Xp, bp, lp, np.ones(1), mp, sp, **kw), 200)
        print(f"  {label:16s} {t:8.3f} ms")


if __name__ == "__main__":
    main()
