"""Benchmark of long-term prediction and policy optimisation at the cart-pole sizes.

Sizes (issue "Core: policies, costs, long-term prediction"): 4-D state, 1 control,
n = 250 GP training points (10 random trials of 25 steps on the MuJoCo cart-pole),
an RBF policy with 50 basis functions (305 parameters), horizon H = 40.

Prints the median wall time of J, of J + dJ/dθ, and of a 50-iteration L-BFGS-B policy
optimisation, and the peak resident memory of the process. Run:

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/propagation.py [--repeats 7] [--mode M]

Reference figures on a 2-core machine (from the issue): nrontsis/PILCO (TensorFlow) 0.54 s
for J, 1.15 s for J + dJ/dθ, 130-160 s for 50 iterations, 1.7 GB; MATLAB PILCO under Octave
0.60 s and 1.27 s, 68 MB. Targets: J <= 0.11 s, J + dJ/dθ <= 0.23 s, 50 iterations <= 30 s,
peak memory of the optimisation under 300 MB.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np

from core.cost import cartpole_tip_cost, embed
from core.dataset import InputMap, training_data
from core.gp import MODES, GPBlock, fit
from core.learn import PolicyProblem, augmented_gaussian, improve_policy
from core.policy import init_rbf_policy
from core.rollout import random_controller, run_trial
from core.systems import make_system


def _median_time(f, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--mode", choices=MODES, default="moment_matching")
    ap.add_argument("--iterations", type=int, default=50)
    args = ap.parse_args()

    # 1) data and model: 10 random trials of 25 steps -> n = 250
    rng = np.random.default_rng(0)
    system = make_system("cartpole", dt=0.1, init_std=0.1, noise_std=0.01)
    trials = [run_trial(system, random_controller(rng, system.u_max), 25, rng) for _ in range(10)]
    X, Y = training_data(trials, system.angle_indices, (0, 1, 2, 3))
    gp, _ = fit(X, Y, rng=rng, restarts=0)
    imap = InputMap(4, 1, system.angle_indices)
    mu0, Sigma0 = np.zeros(4), 0.1**2 * np.eye(4)
    policy = init_rbf_policy(
        rng, *augmented_gaussian(mu0, Sigma0, imap), 50, 1, np.log([1, 1, 1, 0.7, 0.7])
    )
    cost = embed(cartpole_tip_cost(0.5, 0.25), [0, 3, 4], imap.D_aug)
    problem = PolicyProblem(system.u_max, GPBlock(gp, args.mode), cost, imap, mu0, Sigma0, H=40)
    print(
        f"cart-pole: n = {gp.n} training points, GP input {gp.D}-D, {gp.E} outputs, "
        f"{policy.n_basis} basis functions ({policy.n_params} parameters), H = 40, "
        f"mode {args.mode}"
    )

    # 2) J and J + dJ/dθ
    t_J = _median_time(lambda: problem.predict(policy), args.repeats)
    t_dJ = _median_time(lambda: problem.predict(policy, grad=True), args.repeats)
    print(f"J                 median {t_J:7.3f} s   (target <= 0.11 s)")
    print(f"J + dJ/dtheta     median {t_dJ:7.3f} s   (target <= 0.23 s)")

    # 3) a 50-iteration L-BFGS-B optimisation
    t0 = time.perf_counter()
    _, res = improve_policy(
        problem, policy, max_iter=args.iterations, max_evals=10 * args.iterations, tol=1e-15
    )
    t_opt = time.perf_counter() - t0
    per_eval = t_opt / res.n_evals
    print(
        f"{args.iterations}-iteration L-BFGS-B  {t_opt:7.2f} s   ({res.n_evals} evaluations, "
        f"{per_eval:.3f} s each; J {res.J0:.3f} -> {res.J:.3f}; {res.message}; target <= 30 s)"
    )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory {peak:7.1f} MB   (target < 300 MB)")


if __name__ == "__main__":
    main()
