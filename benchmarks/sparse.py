"""Sparse GP (FITC) against the full GP on cart-pole transitions (issue 14's benchmark).

Data: transitions of the MuJoCo cart-pole (dt = 0.1 s) under uniformly random forces, from
trials of 40 steps started at N(0, 0.5² I) (so the pole swings through a range of angles); the
GP input is 6-D ``[x, x_dot, theta_dot, sin(theta), cos(theta), force]`` and the 4 outputs the
state changes, as in ``pilco fit``. The training set of size n is the first n transitions of
trials drawn with seed 0; the held-out set is 1000 transitions of *other* trials (seed 1).

For each n (default 300, 1000, 2000, 4000) and M = 300 it prints:

* training time: the full GP (:func:`core.gp.fit`, all n points; run in a child process and
  given up after ``--full-limit`` = 300 s) and the sparse GP as ``pilco fit`` trains it: the
  full GP's hyperparameters (on a random subset of ``--hyp-subset`` = 1000 points when n is
  larger), then the pseudo-inputs (chosen by ``--inducing-init``, by default ``residual``:
  the greedy selection on the full GP's posterior mean, conditioned on all n points or on
  ``--residual-subset`` of them; or ``farthest``, ``random``) and the FITC likelihood
  (:func:`core.sparse.fit_sparse`: ``--inducing-train`` = hyperparameters with the
  pseudo-inputs held, ``--inducing-max-iter`` = 40 iterations, 0 for none; with M >= n the
  training inputs, untrained), as ``pilco fit``'s defaults; the two phases are shown
  separately;
* one moment-matching call (:class:`core.gp.GPBlock`, ``moment_matching``) at a Gaussian
  input, without and with derivatives (median of repeated calls), and at the end all of them
  again back to back (the machine's load varies over a run);
* peak memory of each training (numpy's allocations, by tracemalloc);
* held-out accuracy per output (``--held-out`` = 1000 transitions): mean squared error of the
  posterior mean, the share of it from the worst held-out trial (the squared errors are heavy
  tailed: a trial that swings the pole fast can hold nearly all of it), and mean negative
  log predictive density ``½ log(2π v) + (y - μ)² / (2 v)`` with ``v`` = latent variance +
  noise variance;
* where the full GP finished: per output, the sparse model's MSE relative to the full GP's on
  all held-out points and on those where the full GP is sure of itself (its latent variance
  at most its ``--sure`` = 99th percentile), and the number of held-out points that carry the
  sparse model's whole excess of squared error (largest excess first): where the excess sits
  in a handful of points that lie beyond the training data, the all-points ratio measures the
  two models' extrapolation there.

Run (one core): ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/sparse.py [--n 300 1000]``
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time
import tracemalloc

import numpy as np

from core.dataset import training_data
from core.gp import GP, GPBlock, fit, predict
from core.rollout import random_controller, run_trial
from core.sparse import SparseGP, fit_sparse, initial_inducing, posterior_mean
from core.systems import make_system

STEPS = 40


def transitions(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The first n cart-pole transitions of random-force trials drawn with ``seed``."""
    rng = np.random.default_rng(seed)
    system = make_system("cartpole", dt=0.1, init_std=0.5, noise_std=0.01)
    trials = [
        run_trial(system, random_controller(rng, system.u_max), STEPS, rng)
        for _ in range(-(-n // STEPS))
    ]
    X, Y = training_data(trials, system.angle_indices, (0, 1, 2, 3))
    return X[:n], Y[:n]


def _traced(f):
    """Run f(); return its result, wall seconds and the peak of numpy's allocations (MB)."""
    tracemalloc.start()
    t0 = time.perf_counter()
    out = f()
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return out, seconds, peak


def _full_child(X, Y, max_iter, restarts, queue) -> None:
    def train():
        gp, info = fit(X, Y, rng=np.random.default_rng(2), restarts=restarts, max_iter=max_iter)
        return gp.hyp_matrix(), info.n_evals.tolist()

    (H, evals), seconds, peak = _traced(train)
    queue.put((H, evals, seconds, peak))


def train_full(X, Y, args):
    """Train the full GP in a child process; None if it runs past ``args.full_limit``."""
    queue = mp.get_context("fork").Queue()
    p = mp.get_context("fork").Process(
        target=_full_child, args=(X, Y, args.max_iter, args.restarts, queue)
    )
    p.start()
    p.join(args.full_limit)
    if p.is_alive():
        p.terminate()
        p.join()
        return None
    H, evals, seconds, peak = queue.get()
    D = X.shape[1]
    return GP(X, Y, H[:, :D], H[:, D], H[:, D + 1]), evals, seconds, peak


def train_sparse(X, Y, args):
    """The two phases of a sparse ``pilco fit``: hyperparameters (subset), pseudo-inputs."""
    rng = np.random.default_rng(3)
    n = X.shape[0]
    if n > args.hyp_subset:
        rows = np.sort(rng.choice(n, size=args.hyp_subset, replace=False))
        Xh, Yh = X[rows], Y[rows]
    else:
        Xh, Yh = X, Y
    (gp_h, _), t_hyp, peak_hyp = _traced(
        lambda: fit(
            Xh, Yh, rng=np.random.default_rng(2), restarts=args.restarts, max_iter=args.max_iter
        )
    )
    H = gp_h.hyp_matrix()
    if args.M >= n:  # as pilco fit: every training input a pseudo-input, untrained
        D = X.shape[1]
        sp, t_u, peak_u = _traced(lambda: SparseGP(X, Y, X, H[:, :D], H[:, D], H[:, D + 1]))
        return sp, 0, t_hyp, t_u, max(peak_hyp, peak_u), Xh.shape[0]
    D = X.shape[1]

    def first():
        values = None
        if args.inducing_init == "residual":  # as pilco fit: the mean on (a subset of) all n
            m = args.residual_subset
            rows = np.sort(rng.choice(n, size=m, replace=False)) if n > m else slice(None)
            (values,) = posterior_mean(X[rows], Y[rows], H, X)
        scale = np.exp(H[:, :D].min(axis=0))
        return initial_inducing(
            X, args.M, rng, method=args.inducing_init, scale=scale, hyp=H, values=values
        )

    U0, t_0, peak_0 = _traced(first)
    if args.inducing_max_iter == 0:  # the first pseudo-inputs, untrained
        sp, t_u, peak_u = _traced(lambda: SparseGP(X, Y, U0, H[:, :D], H[:, D], H[:, D + 1]))
        return sp, 0, t_hyp, t_0 + t_u, max(peak_hyp, peak_0, peak_u), Xh.shape[0]
    (sp, info), t_u, peak_u = _traced(
        lambda: fit_sparse(X, Y, H, U0, max_iter=args.inducing_max_iter, train=args.inducing_train)
    )
    t_u, peak_u = t_0 + t_u, max(peak_0, peak_u)
    return sp, info.n_evals, t_hyp, t_u, max(peak_hyp, peak_u), Xh.shape[0]


def mm_times(model, m, s, repeats):
    block = GPBlock(model, "moment_matching")
    out = []
    for grad in (False, True):
        block(m, s, grad=grad)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            block(m, s, grad=grad)
            times.append(time.perf_counter() - t0)
        out.append(1e3 * statistics.median(times))
    return out


def accuracy(model, Xt, Yt):
    """Held-out MSE and mean NLPD per output, the worst trial's share of the MSE, and more.

    The share is, per output, the fraction of the summed squared error that comes from the
    single held-out trial (``STEPS`` consecutive transitions) with the largest error: where
    it is near 1, the MSE compares the models on that one trial. Also returned: the squared
    errors and the latent variances, both of shape (N, E), for :func:`excess`.
    """
    p = predict(model, Xt)
    v = p.var + model.sn2
    e2 = (Yt - p.mean) ** 2
    mse = np.mean(e2, axis=0)
    nlpd = np.mean(0.5 * np.log(2 * np.pi * v) + e2 / (2 * v), axis=0)
    per_trial = np.add.reduceat(e2, np.arange(0, len(e2), STEPS), axis=0)
    worst = per_trial.max(axis=0) / e2.sum(axis=0)
    return mse, nlpd, worst, e2, p.var


def excess(e2_full, var_full, e2_sparse, sure):
    """Where the sparse model's extra squared error is, per output.

    Parameters
    ----------
    e2_full, e2_sparse : ndarray of shape (N, E)
        Squared errors of the full and the sparse GP at the held-out points.
    var_full : ndarray of shape (N, E)
        The full GP's latent variance there.
    sure : float
        Percentile of ``var_full`` that bounds the "sure" points.

    Returns
    -------
    ratio_all, ratio_sure : ndarray of shape (E,)
        MSE of the sparse model over the full GP's, on all points and on the points with
        ``var_full`` at most its ``sure`` percentile (per output).
    carriers : ndarray of shape (E,)
        The number of points, largest excess ``e2_sparse - e2_full`` first, whose excess sums
        to the whole excess (0 where the sparse model's MSE is not larger).
    """
    ratio_all = e2_sparse.sum(0) / e2_full.sum(0)
    E = e2_full.shape[1]
    ratio_sure, carriers = np.empty(E), np.zeros(E, dtype=int)
    for a in range(E):
        ok = var_full[:, a] <= np.percentile(var_full[:, a], sure)
        ratio_sure[a] = e2_sparse[ok, a].sum() / e2_full[ok, a].sum()
        d = e2_sparse[:, a] - e2_full[:, a]
        if d.sum() > 0:
            carriers[a] = int(np.searchsorted(np.cumsum(np.sort(d)[::-1]), d.sum())) + 1
    return ratio_all, ratio_sure, carriers


def _row(values, fmt="{:10.3g}"):
    return " ".join(fmt.format(v) for v in values)


def _print_accuracy(mse, nlpd, worst, *_) -> None:
    print(f"            held-out MSE  {_row(mse)}")
    print(f"            worst trial's share of the MSE {_row(worst, '{:10.2f}')}")
    print(f"            held-out NLPD {_row(nlpd)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[300, 1000, 2000, 4000])
    ap.add_argument("--M", type=int, default=300)
    ap.add_argument("--full-limit", type=float, default=300.0, help="seconds")
    ap.add_argument("--max-iter", type=int, default=300)
    ap.add_argument("--inducing-max-iter", type=int, default=40)
    ap.add_argument(
        "--inducing-init", choices=("farthest", "random", "residual"), default="residual"
    )
    ap.add_argument(
        "--inducing-train",
        choices=("pseudo_inputs", "hyperparameters", "joint"),
        default="hyperparameters",
    )
    ap.add_argument("--residual-subset", type=int, default=4000)
    ap.add_argument("--hyp-subset", type=int, default=1000)
    ap.add_argument("--restarts", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--held-out", type=int, default=1000, help="held-out transitions")
    ap.add_argument("--sure", type=float, default=99.0, help="percentile of the full GP's variance")
    args = ap.parse_args()

    Xt, Yt = transitions(args.held_out, seed=1)
    rng = np.random.default_rng(4)
    m = Xt[rng.integers(len(Xt))]
    s = np.diag((0.05 * Xt.std(axis=0)) ** 2)
    print(
        f"cart-pole transitions, D = 6 inputs, E = 4 outputs, M = {args.M}, held-out {len(Xt)}; "
        f"restarts = {args.restarts}, max_iter = {args.max_iter}, inducing_max_iter = "
        f"{args.inducing_max_iter}, hyp_subset = {args.hyp_subset}, inducing_init = "
        f"{args.inducing_init}, inducing_train = {args.inducing_train}"
    )
    models = {}
    for n in args.n:
        X, Y = transitions(n, seed=0)
        print(f"\nn = {n}")
        full_accuracy = None
        full = train_full(X, Y, args)
        if full is None:
            print(f"  full GP   training did not finish within {args.full_limit:.0f} s")
        else:
            gp, evals, seconds, peak = full
            models[f"full n={n}"] = gp
            t0, t1 = mm_times(gp, m, s, args.repeats)
            full_accuracy = accuracy(gp, Xt, Yt)
            print(
                f"  full GP   training {seconds:8.2f} s (evals/output {evals}), peak "
                f"{peak:7.1f} MB; moment matching {t0:8.3f} ms, with derivatives {t1:8.3f} ms"
            )
            _print_accuracy(*full_accuracy)
        sp, evals, t_hyp, t_u, peak, n_hyp = train_sparse(X, Y, args)
        models[f"sparse n={n}"] = sp
        t0, t1 = mm_times(sp, m, s, args.repeats)
        sparse_accuracy = accuracy(sp, Xt, Yt)
        print(
            f"  sparse GP training {t_hyp + t_u:8.2f} s = hyperparameters on {n_hyp} points "
            f"{t_hyp:.2f} s + {sp.M} pseudo-inputs {t_u:.2f} s ({evals} evals), peak "
            f"{peak:7.1f} MB; moment matching {t0:8.3f} ms, with derivatives {t1:8.3f} ms"
        )
        _print_accuracy(*sparse_accuracy)
        if full_accuracy is not None:
            ratio_all, ratio_sure, carriers = excess(
                full_accuracy[3], full_accuracy[4], sparse_accuracy[3], args.sure
            )
            print(f"            MSE sparse / full, all points   {_row(ratio_all, '{:10.3f}')}")
            print(
                f"            ... where the full GP is sure ({args.sure:g} % of the points) "
                f"{_row(ratio_sure, '{:10.3f}')}"
            )
            print(f"            points carrying the whole excess {_row(carriers, '{:10d}')}")
    # the moment-matching calls again, back to back (the machine's load varies over a run)
    print("\nmoment matching, re-timed back to back (ms, without / with derivatives):")
    for name, model in models.items():
        t0, t1 = mm_times(model, m, s, args.repeats)
        print(f"  {name:16s} {t0:9.3f} {t1:9.3f}")


if __name__ == "__main__":
    main()
