"""Robustness of the final policies of a data-efficiency benchmark over the initial states.

For each run directory of an earlier `benchmarks/data_efficiency.py` (its --out), the final
policy is run on the system from R fresh draws of the initial state (generators
``[seed, 7007, r]``) for the trial length and for --long-s. Per seed it reports in how many
draws the success criterion holds at the end of the trial and at the end of the longer run,
and, for the draws that fail the trial, in how many the learned GP's posterior mean simulated
from the same measured initial state (x_{t+1} = x_t + mean(augment(x_t), u_t), the same
policy) predicts a success: a model error, not a failure of the moment-matching approximation.

    .venv/bin/python benchmarks/robustness.py DIR --scenario cartpole --seeds 20 --draws 30
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from core.dataset import augment
from core.gp import predict
from core.rollout import policy_controller, run_trial
from pilco_cli.artifacts import load_model, load_policy
from pilco_cli.build import build_cost
from pilco_cli.rundir import RunDir
from pilco_cli.stages.optimize import done
from pilco_cli.stages.rollout import judge_trial
from pilco_cli.systems import build_system


def _gp_mean_states(gp, controller, x0: np.ndarray, T: int, u_max, angles) -> np.ndarray:
    """States x_0..x_T of the GP posterior-mean dynamics under ``controller`` from ``x0``."""
    states = np.empty((T + 1, x0.size))
    states[0] = x0
    for t in range(T):
        u = np.clip(controller(states[t]), -u_max, u_max)
        q = np.concatenate([augment(states[t][None], angles)[0], u])
        states[t + 1] = states[t] + predict(gp, q).mean
    return states


def _seed_row(run_dir: Path, seed: int, draws: int, long_s: float) -> tuple[int, np.ndarray]:
    """The final iteration and [trial ok, long ok, trial failed, GP mean predicted ok] counts."""
    rd = RunDir.open(run_dir)
    config = rd.load_config()
    optimized = [i for i in rd.ledger.iterations if done(rd.ledger, "optimize", i)]
    if not optimized:
        return 0, np.zeros(4, dtype=int)
    k = max(optimized)
    policy, _ = load_policy(rd.iter_dir(k) / "policy.npz")
    gp = load_model(rd.iter_dir(k) / "model.npz")
    system = build_system(config, str(rd.config_path))
    controller = policy_controller(policy, system.u_max, system.angle_indices)
    cost = build_cost(config, system)
    dt, angles = config.system.dt, system.angle_indices
    T = int(round(config.system.horizon / dt))
    T_long = int(round(long_s / dt))

    def ok(states: np.ndarray) -> bool:
        return bool(judge_trial(cost, states, dt, angles, config.loop.success).success)

    row = np.zeros(4, dtype=int)
    for r in range(draws):
        rng = np.random.default_rng([seed, 7007, r])
        states, _ = run_trial(system, controller, max(T, T_long), rng)
        trial_ok = ok(states[: T + 1])
        row += [trial_ok, ok(states[: T_long + 1]), not trial_ok, 0]
        if not trial_ok:
            sim = _gp_mean_states(gp, controller, states[0], T, system.u_max, angles)
            row[3] += ok(sim)
    return k, row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path, help="the --out directory of data_efficiency.py")
    ap.add_argument("--scenario", default="cartpole", help="run directories NAME-seedSSS")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--draws", type=int, default=30, help="initial states per seed")
    ap.add_argument("--long-s", type=float, default=5.0, help="duration of the longer run, s")
    args = ap.parse_args()

    totals = np.zeros(4, dtype=int)
    print(f"{'seed':>4}  {'iter':>4}  {'trial ok':>8}  {'long ok':>8}  {'failed, GP mean: ok':>19}")
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        run_dir = args.out / f"{args.scenario}-seed{seed:03d}"
        k, row = _seed_row(run_dir, seed, args.draws, args.long_s)
        totals += row
        print(
            f"{seed:>4}  {k:>4}  {row[0]:>5}/{args.draws:<2}  {row[1]:>5}/{args.draws:<2}  "
            f"{row[3]:>15}/{row[2]:<3}"
        )
    n = args.draws * args.seeds
    print(
        f"\ntrial succeeded from {totals[0]}/{n} initial states, the {args.long_s:g} s run from "
        f"{totals[1]}/{n}; of the {totals[2]} failed trials the GP mean predicted success for "
        f"{totals[3]}"
    )


if __name__ == "__main__":
    main()
