"""``pilco collect``: run trials on the system and record them as MCAP files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.console import Console

from core.rollout import run_safe_trial, run_trial
from core.safety import extended_state
from core.systems.base import System
from pilco_cli.build import random_exploration, safety_constraints
from pilco_cli.config import Config
from pilco_cli.errors import UserError
from pilco_cli.progress import StageLog
from pilco_cli.resources import check_memory, collect_estimate
from pilco_cli.rundir import RunDir, TrialRecord, file_sha256, now
from pilco_cli.stages.rollout import collect_with_policy
from pilco_cli.systems import build_system, scenario_name
from pilco_cli.trials import TrialInfo, write_trial

__all__ = [
    "RANDOM_STAGE",
    "collect",
    "end_stopped_random_trial",
    "random_trial",
    "random_trial_info",
]

#: Stage name of random trials, for :meth:`RunDir.rng`.
RANDOM_STAGE = "collect-random"


def random_trial(
    rd: RunDir, config: Config, system: System, steps: int, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The states (T+1, D) and controls (T, F) of random trial ``k`` (``collect`` step 3).

    A function of the run seed, the config, the system and ``k`` alone, so ``pilco repair``
    re-creates a lost random trial bit-identically. The controls: uniform, plus
    ``safety.random_feedback`` if set (:func:`pilco_cli.build.random_exploration`).
    """
    controller = random_exploration(config, system, rd.rng(RANDOM_STAGE, k, 1))
    return run_trial(system, controller, steps, rd.rng(RANDOM_STAGE, k, 0))


def end_stopped_random_trial(
    rd: RunDir, config: Config, system: System, steps: int, k: int
) -> tuple[np.ndarray, np.ndarray, int | None]:
    """Random trial ``k`` ended at the safe box (``[safety]`` with ``on_violation = 'stop'``).

    The same generators and controller as :func:`random_trial`, consumed in the same order,
    so the stopped trial is the first steps of the unstopped one and ``random_trial(rd,
    config, system, steps', k)`` with its own length re-creates it (``pilco repair``).

    Returns
    -------
    states, controls, violation_step
        ``violation_step``: the first step outside the box (None: it stayed inside).
    """
    box = safety_constraints(config, system)
    angles = tuple(system.angle_indices)
    trial = run_safe_trial(
        system,
        random_exploration(config, system, rd.rng(RANDOM_STAGE, k, 1)),
        steps,
        rd.rng(RANDOM_STAGE, k, 0),
        inside=lambda x: bool(box.inside(extended_state(x, angles)).all()),
        stop=True,
    )
    return trial.states, trial.controls, trial.violation_step


def random_trial_info(rd: RunDir, config: Config, system: System) -> TrialInfo:
    """The metadata of the run's random trials."""
    return TrialInfo(
        scenario=scenario_name(config),
        dt=system.dt,
        seed=rd.ledger.seed,
        source="random",
        state_names=tuple(system.state_names),
        control_names=tuple(system.control_names),
        u_max=tuple(float(u) for u in np.asarray(system.u_max, dtype=np.float64)),
    )


def collect(
    run_path: Path,
    *,
    random: bool = False,
    policy: int | None = None,
    trials: int | None = None,
    progress: Console | None = None,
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
       ``rng("collect-random", k, 0)`` (:func:`random_trial`; with ``[safety]`` on and
       ``on_violation = 'stop'`` ended at the safe box, :func:`end_stopped_random_trial`;
       with ``safety.random_feedback``, that state feedback added to the controls);
       write trials/trial-KKK.mcap, then record it with its SHA-256.

    Before the first trial (either kind) it refuses if the estimated peak memory
    (:func:`pilco_cli.resources.collect_estimate`) exceeds ``max_memory`` (a ``--max-memory``
    value; None: the memory available).

    With ``policy`` (III): ``trials`` (default 1) trials of the policy of iteration III, by
    :func:`pilco_cli.stages.rollout.collect_with_policy` (generator
    ``rng("collect-policy", III, k)``; each trial judged like a rollout).

    Off a terminal, ``progress`` (default: stderr) gets a timestamped line when the trials
    start and when they are recorded (:class:`pilco_cli.progress.StageLog`).

    Returns
    -------
    list of TrialRecord
        The trials recorded by this call.
    """
    if random and policy is not None:
        raise UserError(
            f"--random and --policy {policy} exclude each other: use one of them (--random for "
            f"random controls, --policy {policy} for the policy of iteration {policy})"
        )
    if not random and policy is None:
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
        return collect_with_policy(rd, config, policy, K, progress=progress)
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
    T = config.system.steps
    info = random_trial_info(rd, config, system)
    done = []
    log = StageLog(progress, "collect")
    log.start(f"{K} random trial(s), H = {T} steps each")
    end_stop = config.safety.enabled and config.safety.on_violation == "stop"
    with rd.stage("collect"):
        for _ in range(K):
            k = rd.next_trial_index()
            figures, stop_text = {}, ""
            if end_stop:
                states, controls, v = end_stopped_random_trial(rd, config, system, T, k)
                figures = {"violation_step": v}
                if v is not None and v > 0:
                    stop_text = f"; LEFT the safe box at step {v}, stopped there (end-stop)"
            else:
                states, controls = random_trial(rd, config, system, T, k)
            path = rd.trial_path(k)
            write_trial(path, states, controls, info)
            n = controls.shape[0]
            record = TrialRecord(
                index=k,
                file=rd.relative(path),
                source="random",
                steps=n,
                recorded=now(),
                figures=figures,
                sha256=file_sha256(path),
            )
            rd.add_trial(record)
            done.append(record)
            typer.echo(
                f"trial {k}: {record.file} ({n} steps of {system.dt:g} s, random controls"
                f"{stop_text})"
            )
    log.end(f"{len(done)} trial(s): {', '.join(r.file for r in done)}")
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
