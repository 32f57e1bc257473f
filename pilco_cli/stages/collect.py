"""``pilco collect``: run trials on the system and record them as MCAP files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from core.rollout import random_controller, run_trial
from pilco_cli.errors import UserError
from pilco_cli.resources import check_memory, collect_estimate
from pilco_cli.rundir import RunDir, TrialRecord, now
from pilco_cli.stages.rollout import collect_with_policy
from pilco_cli.systems import build_system, scenario_name
from pilco_cli.trials import TrialInfo, write_trial

__all__ = ["collect"]

#: Stage name of random trials, for :meth:`RunDir.rng`.
RANDOM_STAGE = "collect-random"


def collect(
    run_path: Path,
    *,
    random: bool = False,
    policy: int | None = None,
    trials: int | None = None,
    max_memory: str | None = None,
) -> list[TrialRecord]:
    """Record trials with random controls (``random``) or a learned policy (``policy``).

    Steps
    -----
    1. Open the run, its config and its system.
    2. Decide the number of trials K: ``trials``, or (random) as many as are missing to reach
       ``loop.initial_random_trials`` random trials.
    3. Per trial k: controls uniform in [-u_max, u_max], drawn once per step and held for dt,
       from ``rng("collect-random", k, 1)``; the system's reset from
       ``rng("collect-random", k, 0)``; write trials/trial-KKK.mcap, then record it.

    Before the first trial (either kind) it refuses if the estimated peak memory
    (:func:`pilco_cli.resources.collect_estimate`) exceeds ``max_memory`` (a ``--max-memory``
    value; None: the memory available).

    With ``policy`` (III): ``trials`` (default 1) trials of the policy of iteration III, by
    :func:`pilco_cli.stages.rollout.collect_with_policy` (generator
    ``rng("collect-policy", III, k)``; each trial judged like a rollout).

    Returns
    -------
    list of TrialRecord
        The trials recorded by this call.
    """
    if random == (policy is not None):
        raise UserError("say how to choose the controls: --random, or --policy III")
    # 1) run, config, system
    rd = RunDir.open(run_path)
    config = rd.load_config()
    if policy is not None:
        if not (rd.iter_dir(policy) / "policy.npz").is_file():
            raise UserError(
                f"{rd.path} has no policy of iteration {policy}: collecting with a policy is "
                "not available until a policy exists (learn one with `pilco optimize`)"
            )
        K = trials if trials is not None else 1
        system = build_system(config, source=str(rd.config_path))
        _check_memory(system, config, K, config.policy.kind, max_memory)
        return collect_with_policy(rd, config, policy, K)
    system = build_system(config, source=str(rd.config_path))
    # 2) how many
    have = sum(t.source == "random" for t in rd.ledger.trials)
    K = trials if trials is not None else max(0, config.loop.initial_random_trials - have)
    if K == 0:
        typer.echo(
            f"{rd.path} already has {have} random trial(s) (loop.initial_random_trials = "
            f"{config.loop.initial_random_trials}): nothing to do; --trials K records K more"
        )
        return []
    _check_memory(system, config, K, None, max_memory)
    # 3) trials
    T, u_max = config.system.steps, np.asarray(system.u_max, dtype=np.float64)
    info = TrialInfo(
        scenario=scenario_name(config),
        dt=system.dt,
        seed=rd.ledger.seed,
        source="random",
        state_names=tuple(system.state_names),
        control_names=tuple(system.control_names),
        u_max=tuple(float(u) for u in u_max),
    )
    done = []
    with rd.stage("collect"):
        for _ in range(K):
            k = rd.next_trial_index()
            controller = random_controller(rd.rng(RANDOM_STAGE, k, 1), u_max)
            states, controls = run_trial(system, controller, T, rd.rng(RANDOM_STAGE, k, 0))
            path = rd.trial_path(k)
            write_trial(path, states, controls, info)
            record = TrialRecord(
                index=k, file=rd.relative(path), source="random", steps=T, recorded=now()
            )
            rd.add_trial(record)
            done.append(record)
            typer.echo(f"trial {k}: {record.file} ({T} steps of {system.dt:g} s, random controls)")
    return done


def _check_memory(
    system, config, trials: int, policy_kind: str | None, max_memory: str | None
) -> None:
    """:func:`pilco_cli.resources.check_memory` of ``trials`` trials (with a policy's kind)."""
    estimate = collect_estimate(
        T=config.system.steps,
        D=len(system.state_names),
        F=len(system.control_names),
        A=len(system.angle_indices),
        trials=trials,
        policy_kind=policy_kind,
        n_basis=config.policy.n_basis,
    )
    check_memory(estimate, max_memory)
