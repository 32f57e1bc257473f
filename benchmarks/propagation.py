"""Benchmark of J and J + dJ/dθ at the cart-pole and the cart-double-pendulum sizes.

Sizes:

* ``cartpole`` (issue "Core: policies, costs, long-term prediction"): 4-D state, 1 control,
  n = 250 GP training points (10 random trials of 25 steps on the MuJoCo cart-pole, GP
  trained; ``--cartpole-trials K`` takes K trials, n = 25 K), an RBF policy with 50 basis
  functions (305 parameters), horizon H = 40;
* ``cdp`` (issue 16, the cart-double-pendulum): 6-D state (2 angles), 1 control, E = 6 GP
  outputs on a sparse GP of M = 400 pseudo-inputs (5 random trials of 100 steps, n = 500; the
  data-scaled hyperparameters and farthest-point pseudo-inputs, untrained: the cost of an
  evaluation does not depend on their values), an RBF policy with 200 basis functions (1808
  parameters), H = 100 (``--horizon`` shortens it; the cost per step is what matters);
* ``pendubot`` (issue 16): 4-D state (2 angles), 1 control, E = 4 on a sparse GP of M = 300
  pseudo-inputs (8 random trials of 60 steps, n = 480; set up as for ``cdp``), an RBF policy
  with 200 basis functions (1406 parameters), H = 60. ``configs/pendubot.toml`` ships
  M = 600: ``--inducing 600`` times that (with 12 random trials, n = 720, as many points as
  the shipped runs' models have when they turn sparse).

``--inducing M`` sets M for the sparse sizes; where the size's random trials hold fewer than
M + 20 % points, more trials of the same length are taken (the title says n).

For each size and each thread count of ``--threads`` (default 1 and 2;
:class:`core.parallel.Workers`) it prints the median and the fastest wall time of J and of
J + dJ/dθ, whether J and dJ/dθ are bit-identical to those of the first thread count, and the
peak memory traced (tracemalloc) during one J + dJ/dθ; at the end the peak resident memory of
the process. ``--iterations N`` (cart-pole only) also times an N-iteration L-BFGS-B policy
optimisation. Run (one BLAS thread, as pilco does):

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/propagation.py
        [--size cartpole|cdp|pendubot|all] [--threads 1,2] [--repeats 5] [--horizon 100]
        [--iterations 0] [--mode M] [--inducing M]

Reference figures on a 2-core machine (from the issue): nrontsis/PILCO (TensorFlow) 0.54 s
for J, 1.15 s for J + dJ/dθ, 130-160 s for 50 iterations, 1.7 GB; MATLAB PILCO under Octave
0.60 s and 1.27 s, 68 MB. Targets: J <= 0.11 s, J + dJ/dθ <= 0.23 s (issue 16: <= 0.1 s on 2
threads), 50 iterations <= 30 s, peak memory of the optimisation under 300 MB; at E >= 4, 2
threads <= 0.6 x the time of 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import statistics
import time
import tracemalloc

import numpy as np

from core.cost import cartpole_tip_cost, embed, links_tip_cost
from core.dataset import InputMap, training_data
from core.gp import MODES, GPBlock, data_scaled_start, fit
from core.learn import PolicyProblem, augmented_gaussian, improve_policy
from core.parallel import Workers
from core.policy import init_rbf_policy
from core.rollout import random_controller, run_trial
from core.sparse import SparseGP, initial_inducing
from core.systems import make_system


def _times(f, repeats: int) -> tuple[float, float, float]:
    """(median, fastest) wall time and median CPU time (all threads) of ``repeats`` calls.

    On a machine that other work shares, the CPU time is the work done and the wall time what
    the scheduler made of it.
    """
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        f()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(times), min(times), statistics.median(cpu)


def cartpole(
    mode: str, horizon: int | None, trials: int = 10, inducing: int | None = None
) -> tuple[str, PolicyProblem, object]:
    """The cart-pole problem: a trained GP on n = 25 ``trials`` points (default 250), 50 basis
    functions, H = 40 (``inducing`` is not used: the GP is full)."""
    rng = np.random.default_rng(0)
    system = make_system("cartpole", dt=0.1, init_std=0.1, noise_std=0.01)
    trials = [
        run_trial(system, random_controller(rng, system.u_max), 25, rng) for _ in range(trials)
    ]
    X, Y = training_data(trials, system.angle_indices, (0, 1, 2, 3))
    gp, _ = fit(X, Y, rng=rng, restarts=0)
    imap = InputMap(4, 1, system.angle_indices)
    mu0, Sigma0 = np.zeros(4), 0.1**2 * np.eye(4)
    policy = init_rbf_policy(
        rng, *augmented_gaussian(mu0, Sigma0, imap), 50, 1, np.log([1, 1, 1, 0.7, 0.7])
    )
    cost = embed(cartpole_tip_cost(0.5, 0.25), [0, 3, 4], imap.D_aug)
    H = horizon or 40
    problem = PolicyProblem(system.u_max, GPBlock(gp, mode), cost, imap, mu0, Sigma0, H=H)
    title = (
        f"cart-pole: full GP, n = {gp.n} training points, GP input {gp.D}-D, {gp.E} outputs, "
        f"{policy.n_basis} basis functions ({policy.n_params} parameters), H = {H}, mode {mode}"
    )
    return title, problem, policy


def _sparse_problem(
    name: str,
    label: str,
    std: list[float],
    trials: int,
    steps: int,
    M: int,
    log_ell: list[float],
    cost,
    cost_idx: list[int],
    H: int,
    mode: str,
) -> tuple[str, PolicyProblem, object]:
    """A two-link problem on a sparse GP: ``trials`` random trials of ``steps`` steps of the
    MuJoCo system ``name``, the data-scaled hyperparameters and M farthest-point pseudo-inputs
    (untrained: the cost of an evaluation does not depend on their values), a 200-basis RBF
    policy of log length scales ``log_ell`` and the cost on the augmented entries
    ``cost_idx``."""
    rng = np.random.default_rng(0)
    trials = max(trials, -(-int(1.2 * M) // steps))
    std = np.asarray(std)
    D_x = std.size
    system = make_system(name, init_std=std, noise_std=0.01)
    rollouts = [
        run_trial(system, random_controller(rng, system.u_max), steps, rng) for _ in range(trials)
    ]
    X, Y = training_data(rollouts, system.angle_indices, tuple(range(D_x)))
    h = data_scaled_start(X, Y)
    D = X.shape[1]
    U = initial_inducing(X, M, rng, method="farthest", scale=np.exp(h[0, :D]))
    gp = SparseGP(X, Y, U, h[:, :D], h[:, D], h[:, D + 1])
    imap = InputMap(D_x, 1, system.angle_indices)
    mu0, Sigma0 = np.zeros(D_x), np.diag(std**2)
    m0, s0 = augmented_gaussian(mu0, Sigma0, imap)
    policy = init_rbf_policy(rng, m0, s0, 200, 1, np.asarray(log_ell))
    problem = PolicyProblem(
        system.u_max, GPBlock(gp, mode), embed(cost, cost_idx, imap.D_aug), imap, mu0, Sigma0, H=H
    )
    title = (
        f"{label}: sparse GP, M = {U.shape[0]} pseudo-inputs (n = {gp.n}), GP "
        f"input {gp.D}-D, {gp.E} outputs, {policy.n_basis} basis functions "
        f"({policy.n_params} parameters), H = {H}, mode {mode}"
    )
    return title, problem, policy


def cart_double_pendulum(
    mode: str, horizon: int | None, trials: int = 10, inducing: int | None = None
) -> tuple[str, PolicyProblem, object]:
    """The cart-double-pendulum problem: sparse GP, M = ``inducing`` (default 400), E = 6, 200
    basis functions (``trials`` is the cart-pole's; 5 random trials of 100 steps)."""
    H = horizon or 100
    log_ell = np.log([1, 1, 1, 1, 0.7, 0.7, 0.7, 0.7])
    cost = links_tip_cost([0.6, 0.6], 0.5, cart=True)
    std = [0.1, 0.1, 0.1, 0.1, 0.01, 0.01]
    return _sparse_problem(
        "cart_double_pendulum",
        "cart-double-pendulum",
        std,
        trials=5,
        steps=100,
        M=inducing or 400,
        log_ell=log_ell,
        cost=cost,
        cost_idx=[0, 4, 5, 6, 7],
        H=H,
        mode=mode,
    )


def pendubot(
    mode: str, horizon: int | None, trials: int = 10, inducing: int | None = None
) -> tuple[str, PolicyProblem, object]:
    """The pendubot problem: sparse GP, M = ``inducing`` (default 300), E = 4, 200 basis
    functions, H = 60 (``trials`` is the cart-pole's; 8 random trials of 60 steps)."""
    H = horizon or 60
    log_ell = np.log([1, 1, 0.7, 0.7, 0.7, 0.7])
    cost = links_tip_cost([0.5, 0.5], 0.25)
    std = [0.1, 0.1, 0.01, 0.01]
    return _sparse_problem(
        "pendubot",
        "pendubot",
        std,
        trials=8,
        steps=60,
        M=inducing or 300,
        log_ell=log_ell,
        cost=cost,
        cost_idx=[2, 3, 4, 5],
        H=H,
        mode=mode,
    )


SIZES = {"cartpole": cartpole, "cdp": cart_double_pendulum, "pendubot": pendubot}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", choices=[*SIZES, "all"], default="all")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--horizon", type=int, default=None, help="H (default 40 / 100 / 60)")
    ap.add_argument("--mode", choices=MODES, default="moment_matching")
    ap.add_argument("--iterations", type=int, default=0, help="cart-pole optimisation (0: none)")
    ap.add_argument(
        "--cartpole-trials",
        type=int,
        default=10,
        help="random trials of 25 steps in the cart-pole's GP (default 10: n = 250)",
    )
    ap.add_argument(
        "--inducing",
        type=int,
        default=None,
        help="pseudo-inputs M of the sparse sizes (default: cdp 400, pendubot 300; "
        "cartpole's GP is full and ignores it)",
    )
    args = ap.parse_args()
    if args.inducing is not None and args.inducing < 1:
        ap.error(f"--inducing must be a positive number of pseudo-inputs, not {args.inducing}")
    if args.inducing is not None and args.size == "cartpole":
        ap.error("--inducing applies to the sparse sizes (cdp, pendubot); cartpole's GP is full")
    counts = [int(t) for t in args.threads.split(",")]
    sizes = list(SIZES) if args.size == "all" else [args.size]
    load = os.getloadavg()
    print(
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
        f"{os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    for size in sizes:
        # 1) the problem
        title, problem, policy = SIZES[size](
            args.mode, args.horizon, args.cartpole_trials, args.inducing
        )
        print(title)
        ref = None
        for threads in counts:
            with Workers(threads) as w:
                p = dataclasses.replace(
                    problem, dynamics=dataclasses.replace(problem.dynamics, workers=w)
                )
                # 2) results and the traced peak of one J + dJ/dθ
                tracemalloc.start()
                pred = p.predict(policy, grad=True)
                peak = tracemalloc.get_traced_memory()[1] / 2**20
                tracemalloc.stop()
                J = p.predict(policy).J
                if ref is None:
                    ref = (J, pred.J, pred.dJdp)
                same = J == ref[0] and pred.J == ref[1] and bool(np.array_equal(pred.dJdp, ref[2]))
                # 3) timings
                t_J, f_J, c_J = _times(lambda p=p, pol=policy: p.predict(pol), args.repeats)
                t_dJ, f_dJ, c_dJ = _times(
                    lambda p=p, pol=policy: p.predict(pol, grad=True), args.repeats
                )
            print(
                f"  {threads} thread(s): J median {t_J:7.3f} s (fastest {f_J:6.3f}, CPU "
                f"{c_J:6.3f});  J + dJ/dtheta median {t_dJ:7.3f} s (fastest {f_dJ:6.3f}, CPU "
                f"{c_dJ:6.3f});  J = {pred.J:.10g}, identical to {counts[0]} thread(s): {same}; "
                f" traced peak {peak:6.1f} MB"
            )
            if threads == counts[0]:
                base = t_dJ
            else:
                print(f"     J + dJ/dtheta: {t_dJ / base:.2f} x the time of {counts[0]} thread(s)")
        # 4) (cart-pole) an optimisation
        if size == "cartpole" and args.iterations:
            t0 = time.perf_counter()
            _, res = improve_policy(
                problem,
                policy,
                max_iter=args.iterations,
                max_evals=10 * args.iterations,
                tol=1e-15,
            )
            t_opt = time.perf_counter() - t0
            print(
                f"  {args.iterations}-iteration L-BFGS-B (1 thread) {t_opt:7.2f} s "
                f"({res.n_evals} evaluations, {t_opt / res.n_evals:.3f} s each; "
                f"J {res.J0:.3f} -> {res.J:.3f}; {res.message}; target <= 30 s)"
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    load = os.getloadavg()
    print(
        f"peak resident memory of the process {peak:7.1f} MB; load average now "
        f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )


if __name__ == "__main__":
    main()
