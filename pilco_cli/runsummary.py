"""The data-efficiency figures of one finished run, as a sweep's report and the benchmark show them.

Moved here from ``benchmarks/data_efficiency.py`` (which now wraps ``pilco sweep``):
:func:`summarise_run` reads a run directory's ledger, config and rollouts and returns the
first successful trial, the interaction time until then (random trials counted), whether the
last trial succeeded, whether the run met its stopping rule (the last
``loop.success.consecutive`` trials succeeded), the model bias up to the first success, the
failed learned trials the model predicted to succeed, and the wall time to the first success.
Optionally (``long_s`` > 0) it also runs the final policy for longer trials on the system
(:func:`long_trials`), which needs the system (a simulator; never a real machine unasked).
"""

from __future__ import annotations

import json
import statistics
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["code_ids", "long_trials", "predicted_successes", "summarise_run"]


def long_trials(run_dir: Path, long_s: float, seed: int, draws: int) -> tuple[bool, int] | None:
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


def predicted_successes(run_dir: Path, ledger: dict) -> tuple[int, int]:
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


def _records(ledger: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(stage name, record) of every stage record in run.json's content: the run-level ones,
    then each iteration's (the raw-JSON twin of :meth:`pilco_cli.rundir.Ledger.stage_records`,
    for run.json files read without validating them)."""
    out = list(ledger["stages"].items())
    return out + [kv for it in ledger["iterations"].values() for kv in it["stages"].items()]


def stage_seconds(ledger: dict[str, Any]) -> float:
    """The summed durations (finished - started) of a run's finished stages, s.

    ``ledger`` is run.json's content. Every stage record with both times counts once (the
    run-wide ``run`` stage, which spans the others, does not): the time the run's work took,
    over however many calls and interruptions made it, without the time between them (a
    stage interrupted and redone counts its last attempt only).
    """
    records = [r for name, r in _records(ledger) if name != "run"]
    return float(
        sum(
            (
                datetime.fromisoformat(r["finished"]) - datetime.fromisoformat(r["started"])
            ).total_seconds()
            for r in records
            if r.get("started") and r.get("finished")
        )
    )


def code_ids(ledger: dict[str, Any]) -> list[str]:
    """The code ids (:data:`pilco_cli.__code_id__`) that the run's stage records carry, sorted
    (empty for a run made before stages recorded them). ``ledger`` is run.json's content."""
    return sorted({r["code"] for _, r in _records(ledger) if r.get("code")})


def summarise_run(run_dir: Path, seed: int, long_s: float = 0.0, draws: int = 0) -> dict[str, Any]:
    """The figures of one run (module docstring).

    Steps
    -----
    1. The trials: the first success (1-based, random trials counted), the interaction time
       until then, the last trial's success, the stopping rule (``solved``).
    2. With ``long_s`` > 0 and a success: the longer trials (:func:`long_trials`).
    3. The model bias: the median of predicted J / actual cost over the learned trials up to
       the first success (all when none succeeded); the failed learned trials and those the
       model predicted to succeed (:func:`predicted_successes`).
    4. The wall time from ``pilco init`` to the end of the first successful trial's rollout;
       the stage time (:func:`stage_seconds`); the code ids its stages recorded
       (:func:`code_ids`).

    Returns
    -------
    dict
        ``trials``, ``first_success``, ``interaction_s``, ``total_interaction_s``,
        ``last_success``, ``solved``, ``long_success``, ``long_robust``, ``bias``, ``failed``,
        ``false_ok``, ``wall_first_s`` (None where it does not apply), ``stage_s``, ``code``
        (sorted list, empty for a run made before stages recorded it).
    """
    from pilco_cli.config import load_config

    run_dir = Path(run_dir)
    ledger = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    # 1) trials
    trials = ledger["trials"]
    first = next((k for k, t in enumerate(trials) if t["figures"].get("success") is True), None)
    row: dict[str, Any] = {"trials": len(trials)}
    row["first_success"] = None if first is None else first + 1
    row["interaction_s"] = None if first is None else trials[first]["figures"]["interaction_s"]
    row["total_interaction_s"] = trials[-1]["figures"].get("interaction_s") if trials else 0.0
    row["last_success"] = bool(trials and trials[-1]["figures"].get("success") is True)
    K = load_config(run_dir / "config.toml").loop.success.consecutive
    row["solved"] = len(trials) >= K and all(
        t["figures"].get("success") is True for t in trials[-K:]
    )
    # 2) longer trials
    long = long_trials(run_dir, long_s, seed, draws) if first is not None and long_s > 0 else None
    row["long_success"], row["long_robust"] = (None, None) if long is None else long
    # 3) model bias up to the first success
    last = len(trials) if first is None else first + 1
    ratios = [
        it["stages"]["rollout"]["figures"]["predicted_J"]
        / it["stages"]["rollout"]["figures"]["cost_sum"]
        for it in ledger["iterations"].values()
        if it["stages"].get("rollout", {}).get("state") == "done"
        and it["stages"]["rollout"]["figures"]["trial"] < last
    ]
    row["bias"] = statistics.median(ratios) if ratios else None
    row["failed"], row["false_ok"] = predicted_successes(run_dir, ledger)
    # 4) wall time to the first success; the time the stages took; the code that ran them
    row["stage_s"] = stage_seconds(ledger)
    row["code"] = code_ids(ledger)
    row["wall_first_s"] = None
    for it in ledger["iterations"].values():
        rollout = it["stages"].get("rollout", {})
        if first is not None and rollout.get("figures", {}).get("trial") == first:
            created = datetime.fromisoformat(ledger["created"])
            row["wall_first_s"] = (
                datetime.fromisoformat(rollout["finished"]) - created
            ).total_seconds()
    return row
