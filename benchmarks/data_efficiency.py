"""Data-efficiency benchmark: `pilco run` over many seeds, and how much interaction it took.

For each seed it runs the whole learning loop (`pilco run configs/NAME.toml --seed S`) in its
own process and run directory, then reads the ledger and reports: the first successful
trial, the interaction time until then (counting the random trials), whether the last trial
still succeeded, whether the final policy also balances for a longer trial (--long-s, 5 s by
default, judged by the same success criterion), in how many of --long-draws such longer
trials from fresh draws of the initial state it does (its robustness over p(x0)), the median
ratio of predicted J to the actual cost of the learned trials until the first success (below
1: the model was optimistic) and the wall time. A summary gives the success rate, how many
learned trials failed although the model predicted them to succeed, how many runs met the
stopping rule (the last K trials in a row succeeded), the median and worst interaction time
and wall time (ledger timestamps) to the first success and the median wall time of a whole
run. Ablations of the seed: `--set model.propagation=linearization` or `=mean`.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/data_efficiency.py \
        --scenario cartpole --seeds 20 --workers 2 [--set k=v ...] [--out DIR]
    .venv/bin/python benchmarks/data_efficiency.py --config examples/gym_pendulum.toml --seeds 5
    .venv/bin/python benchmarks/data_efficiency.py --seeds 20 --out DIR --no-run  # re-report

Each seed's process uses one BLAS thread, so W workers use about W cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PILCO = Path(sys.executable).with_name("pilco")


def _run_seed(config: Path, seed: int, out: Path, overrides: list[str]) -> dict:
    """One `pilco run` in a subprocess; returns its wall time and exit status."""
    scenario = config.stem
    run_dir = out / f"{scenario}-seed{seed:03d}"
    cmd = [str(PILCO), "run", str(config), "--run", str(run_dir)]
    cmd += ["--seed", str(seed)]
    for item in overrides:
        cmd += ["--set", item]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    # configs outside the package (examples/) may name systems importable from the repo root
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    t0 = time.perf_counter()
    with open(out / f"{scenario}-seed{seed:03d}.log", "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    return {"seed": seed, "run": run_dir, "rc": proc.returncode, "wall_s": time.perf_counter() - t0}


def _long_trials(run_dir: Path, long_s: float, seed: int, draws: int) -> tuple[bool, int] | None:
    """Run the final policy for ``long_s`` seconds on the system; judge the success criterion.

    Returns whether the one longer trial (generator ``[seed, 5005]``) succeeded and in how
    many of ``draws`` further trials (generators ``[seed, 5005, k]``: fresh initial states and
    noise) it did; None when the run has no optimised policy.
    """
    from core.rollout import policy_controller, run_trial
    from pilco_cli.artifacts import load_policy
    from pilco_cli.build import build_cost
    from pilco_cli.rundir import RunDir
    from pilco_cli.stages.optimize import done
    from pilco_cli.stages.rollout import judge_trial
    from pilco_cli.systems import build_system

    rd = RunDir.open(run_dir)
    config = rd.load_config()
    optimized = [i for i in rd.ledger.iterations if done(rd.ledger, "optimize", i)]
    if not optimized:
        return None
    policy, _ = load_policy(rd.iter_dir(max(optimized)) / "policy.npz")
    system = build_system(config, str(rd.config_path))
    controller = policy_controller(policy, system.u_max, system.angle_indices)
    cost = build_cost(config, system)
    T = int(round(long_s / config.system.dt))

    def trial_ok(rng: np.random.Generator) -> bool:
        states, _ = run_trial(system, controller, T, rng)
        outcome = judge_trial(
            cost, states, config.system.dt, system.angle_indices, config.loop.success
        )
        return bool(outcome.success)

    first = trial_ok(np.random.default_rng([seed, 5005]))
    robust = sum(trial_ok(np.random.default_rng([seed, 5005, k])) for k in range(draws))
    return first, robust


def _summarise_seed(res: dict, long_s: float, draws: int) -> dict:
    ledger = json.loads((res["run"] / "run.json").read_text())
    trials = ledger["trials"]
    first = next((k for k, t in enumerate(trials) if t["figures"].get("success") is True), None)
    row = dict(res)
    row["trials"] = len(trials)
    row["first_success"] = None if first is None else first + 1  # 1-based, random trials count
    row["interaction_s"] = None if first is None else trials[first]["figures"]["interaction_s"]
    row["last_success"] = bool(trials and trials[-1]["figures"].get("success") is True)
    # solved: the loop's own stopping rule, the last K trials in a row succeeded
    from pilco_cli.config import load_config

    K = load_config(res["run"] / "config.toml").loop.success.consecutive
    row["solved"] = len(trials) >= K and all(
        t["figures"].get("success") is True for t in trials[-K:]
    )
    long = _long_trials(res["run"], long_s, res["seed"], draws) if first is not None else None
    row["long_success"], row["long_robust"] = (None, None) if long is None else long
    # model bias: predicted J over the actual cost of each learned trial up to the first
    # successful one (all learned trials when none succeeded)
    last = len(trials) if first is None else first + 1
    ratios = [
        it["stages"]["rollout"]["figures"]["predicted_J"]
        / it["stages"]["rollout"]["figures"]["cost_sum"]
        for it in ledger["iterations"].values()
        if it["stages"].get("rollout", {}).get("state") == "done"
        and it["stages"]["rollout"]["figures"]["trial"] < last
    ]
    row["bias"] = statistics.median(ratios) if ratios else None
    row["failed"], row["false_ok"] = _predicted_successes(res["run"], ledger)
    # wall time from `pilco init` to the end of the first successful trial's rollout
    row["wall_first_s"] = None
    for it in ledger["iterations"].values():
        rollout = it["stages"].get("rollout", {})
        if first is not None and rollout.get("figures", {}).get("trial") == first:
            created = datetime.fromisoformat(ledger["created"])
            row["wall_first_s"] = (
                datetime.fromisoformat(rollout["finished"]) - created
            ).total_seconds()
    return row


def _predicted_successes(run_dir: Path, ledger: dict) -> tuple[int, int]:
    """Failed learned trials, and how many of them the model predicted to succeed.

    A predicted success: the predicted expected immediate cost (rollout.npz) is below the
    success threshold at every step of the success window, the criterion the trial failed.
    """
    from pilco_cli.artifacts import load_rollout
    from pilco_cli.config import load_config
    from pilco_cli.stages.rollout import success_window

    success = load_config(run_dir / "config.toml").loop.success
    failed = false_ok = 0
    for i, it in ledger["iterations"].items():
        rollout = it["stages"].get("rollout", {})
        if rollout.get("state") != "done" or rollout["figures"]["success"]:
            continue
        arrays, _ = load_rollout(run_dir / f"iter-{int(i):03d}" / "rollout.npz")
        window = success_window(arrays["t"], success)
        failed += 1
        false_ok += bool(np.all(arrays["predicted_cost_mean"][window] < success.threshold))
    return failed, false_ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="cartpole", help="configs/NAME.toml")
    ap.add_argument(
        "--config", type=Path, default=None, help="another config file (overrides --scenario)"
    )
    ap.add_argument("--seeds", type=int, default=20, help="seeds 0..K-1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    ap.add_argument("--long-s", type=float, default=5.0, help="duration of the longer trial, s")
    ap.add_argument(
        "--long-draws", type=int, default=20, help="longer trials from fresh initial states"
    )
    ap.add_argument("--out", type=Path, default=None, help="where the run directories go")
    ap.add_argument(
        "--no-run",
        action="store_true",
        help="only report the run directories already in --out (wall time: -)",
    )
    args = ap.parse_args()

    config = (args.config or REPO / "configs" / f"{args.scenario}.toml").resolve()
    name = config.stem
    out = args.out or Path(tempfile.mkdtemp(prefix=f"pilco-bench-{name}-"))
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    print(
        f"{name}: seeds {seeds[0]}..{seeds[-1]}, {args.workers} worker(s), "
        f"overrides {args.overrides or 'none'}, run directories in {out}",
        flush=True,
    )
    t0 = time.perf_counter()
    if args.no_run:
        if args.out is None:
            ap.error("--no-run needs --out, the directory of an earlier benchmark")
        results = [
            {"seed": s, "run": out / f"{name}-seed{s:03d}", "rc": 0, "wall_s": float("nan")}
            for s in seeds
        ]
    else:
        with ThreadPoolExecutor(max_workers=args.workers) as pool:
            results = list(pool.map(lambda s: _run_seed(config, s, out, args.overrides), seeds))
    rows = [_summarise_seed(r, args.long_s, args.long_draws) for r in results]

    L = f"{args.long_s:g} s"
    print(
        f"\n{'seed':>4}  {'rc':>2}  {'trials':>6}  {'1st success':>11}  {'interaction s':>13}  "
        f"{'last ok':>7}  {L + ' ok':>7}  {L + ' robust':>10}  {'J/cost':>6}  {'wall s':>7}"
    )
    for r in rows:
        robust = "-" if r["long_robust"] is None else f"{r['long_robust']}/{args.long_draws}"
        print(
            f"{r['seed']:>4}  {r['rc']:>2}  {r['trials']:>6}  "
            f"{r['first_success'] if r['first_success'] else '-':>11}  "
            f"{r['interaction_s'] if r['interaction_s'] is not None else '-':>13}  "
            f"{'yes' if r['last_success'] else 'no':>7}  "
            f"{'-' if r['long_success'] is None else ('yes' if r['long_success'] else 'no'):>7}  "
            f"{robust:>10}  "
            f"{'-' if r['bias'] is None else format(r['bias'], '.2f'):>6}  "
            f"{'-' if np.isnan(r['wall_s']) else format(r['wall_s'], '.1f'):>7}"
        )
    solved = [r for r in rows if r["first_success"] is not None]
    inter = [r["interaction_s"] for r in solved]
    print(f"\nsuccess rate {len(solved)}/{len(rows)} = {100 * len(solved) / len(rows):.0f} %")
    if inter:
        print(
            f"interaction time to first success: median {statistics.median(inter):.1f} s, "
            f"worst {max(inter):.1f} s"
        )
    robust = sum(r["long_robust"] or 0 for r in rows)
    print(
        f"still succeeding at the end: {sum(r['last_success'] for r in rows)}/{len(rows)}; "
        f"{L} trial balanced: {sum(bool(r['long_success']) for r in rows)}/{len(rows)}; "
        f"{L} trials from fresh initial states balanced: {robust}/{args.long_draws * len(rows)}"
    )
    print(
        f"failed learned trials: {sum(r['failed'] for r in rows)}, of which the model predicted "
        f"success (expected cost below the threshold in the window): "
        f"{sum(r['false_ok'] for r in rows)}"
    )
    print(
        "solved (the run's last K trials in a row succeeded): "
        f"{sum(r['solved'] for r in rows)}/{len(rows)}"
    )
    biases = [r["bias"] for r in rows if r["bias"] is not None]
    if biases:
        print(
            "predicted J / actual cost of the learned trials to the first success: median "
            f"{statistics.median(biases):.2f}"
        )
    firsts = [r["wall_first_s"] for r in rows if r["wall_first_s"] is not None]
    if firsts:
        print(
            f"wall time to the first success (ledger timestamps): median "
            f"{statistics.median(firsts):.0f} s, worst {max(firsts):.0f} s"
        )
    if not args.no_run:
        print(
            f"wall time per run: median {statistics.median(r['wall_s'] for r in rows):.1f} s; "
            f"whole benchmark {time.perf_counter() - t0:.1f} s"
        )


if __name__ == "__main__":
    main()
