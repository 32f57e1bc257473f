"""``pilco repair``: re-create what :mod:`pilco_cli.health` finds damaged, bit-identically.

``pilco repair RUN [--ledger]``
-------------------------------
* ``--ledger``: first restore run.json from its last-good copy ``run.json.last-good`` (the
  ledger as last saved, :meth:`RunDir.save_ledger`); the damaged run.json is kept as
  ``run.json.damaged``. Nothing else in the run is touched by the restore.
* Then, for every damaged artifact (:func:`pilco_cli.health.check_run`), in the order the
  run made them:

  1. random trials, from the run seed (:func:`pilco_cli.stages.collect.random_trial`);
  2. per iteration III: a damaged model redoes ``fit`` of III, a damaged policy, prediction
     or trace redoes ``optimize`` of III, a damaged rollout.npz/.json redoes ``rollout`` of
     III (the stage functions with ``force``: the same inputs give the same arrays); a damaged
     rollout trial or ``collect --policy`` trial of III is re-run with the policy of III and
     the trial's own generator (``rng("rollout", III)`` or ``rng("collect-policy", III, K)``;
     a rollout with ``[safety]`` on as the rollout ran it: end-stopped, guarded, random
     controls where its policy was not applied, :func:`pilco_cli.stages.rollout.rollout_trial`).

  Imported trials and, on a real machine (``system.kind = "python"``), trials and rollouts
  cannot be re-created: repair says so, fixes the rest and exits with code 2.

What "identical" means
----------------------
A trial file holds no wall-clock time (its time stamps are the trial's own, from 0), so a
re-created trial has the same bytes as the original: repair writes it under a temporary
name, compares its SHA-256 with the one run.json recorded, and only then renames it into
place (a mismatch, e.g. after a change of pilco or MuJoCo version, is an error and the old
file is left as it was). Its run.json record is unchanged (it gains the hash if it had none).
A redone stage rewrites the same arrays (``.npz``); its ``.json`` summary and
``optimize.jsonl`` differ only in wall-clock fields (``created``, ``seconds``), and run.json
records the new files' hashes and times (a redone rollout also records its trial's new
``recorded`` stamp).
"""

from __future__ import annotations

import os
from contextlib import suppress
from pathlib import Path

import numpy as np
import typer

from core.systems.base import System
from pilco_cli.config import Config
from pilco_cli.errors import UserError
from pilco_cli.health import Problem, check_run, rollout_trial_iteration
from pilco_cli.rundir import Ledger, RunDir, TrialRecord, atomic_write_bytes, file_sha256
from pilco_cli.stages.collect import random_trial, random_trial_info
from pilco_cli.stages.fit import fit
from pilco_cli.stages.optimize import optimize
from pilco_cli.stages.rollout import (
    COLLECT_STAGE,
    _load_iteration_policy,
    _policy_trial,
    _trial_info,
    rollout,
    rollout_trial,
)
from pilco_cli.systems import build_system
from pilco_cli.trials import TrialInfo, write_trial

__all__ = ["recreate_trial", "repair", "restore_ledger"]


def restore_ledger(run_path: Path) -> None:
    """Restore run.json from run.json.last-good, keeping a damaged run.json as run.json.damaged.

    An intact run.json is left alone (and said so).

    Raises
    ------
    UserError
        If run.json is damaged or missing and there is no usable last-good copy.
    """
    rd = RunDir(run_path)
    if rd.ledger_path.is_file():
        try:
            Ledger.model_validate_json(rd.ledger_path.read_bytes())
        except (OSError, ValueError):
            pass
        else:
            typer.echo(f"{rd.ledger_path} is intact: nothing to restore")
            return
    good = rd.last_good_path
    try:
        text = good.read_bytes()
        Ledger.model_validate_json(text)
    except (OSError, ValueError):
        raise UserError(
            f"{good}: no usable last-good copy of the ledger to restore; fix {rd.ledger_path} "
            "by hand at the place `pilco status` names, or restore it from a backup"
        ) from None
    kept = ""
    if rd.ledger_path.exists():
        os.replace(rd.ledger_path, rd.path / rd.DAMAGED)
        kept = f"; the damaged file is kept as {rd.DAMAGED}"
    atomic_write_bytes(rd.ledger_path, text)
    typer.echo(f"restored {rd.ledger_path} from {good.name}{kept}")


def _trial_arrays(
    rd: RunDir, config: Config, system: System, record: TrialRecord
) -> tuple[np.ndarray, np.ndarray, TrialInfo]:
    """The states, controls and info of a random or policy trial, from its generators."""
    T = record.steps
    if record.source == "random":
        states, controls = random_trial(rd, config, system, T, record.index)
        return states, controls, random_trial_info(rd, config, system)
    it = record.iteration
    if rollout_trial_iteration(rd, record) is not None:
        # the rollout's own path: end-stopped and guarded with [safety] on
        states, controls = rollout_trial(rd, config, system, it)
        return states, controls, _trial_info(config, system, rd, it)
    policy, doc = _load_iteration_policy(rd, system, it)
    u_max = np.asarray(doc["u_max"], dtype=np.float64)
    rng = rd.rng(COLLECT_STAGE, it, record.index)
    states, controls = _policy_trial(system, policy, u_max, T, rng)
    return states, controls, _trial_info(config, system, rd, it)


def recreate_trial(rd: RunDir, config: Config, system: System, record: TrialRecord) -> None:
    """Re-create one random or policy trial file bit-identically (module docstring).

    Steps
    -----
    1. Run it again from its generators (:func:`_trial_arrays`).
    2. Write it under a temporary name; compare its SHA-256 with the recorded one.
    3. Rename it into place; record the hash if run.json had none.

    Raises
    ------
    UserError
        If the re-created file differs from the recorded hash (the old file is kept).
    """
    # 1) run it again
    states, controls, info = _trial_arrays(rd, config, system, record)
    # 2) write aside, compare
    path = rd.path / record.file
    tmp = path.parent / f".{path.name}.repair.tmp"
    try:
        write_trial(tmp, states, controls, info)
        sha = file_sha256(tmp)
        if record.sha256 is not None and sha != record.sha256:
            raise UserError(
                f"{record.file}: the re-created trial differs from the one recorded (SHA-256 "
                f"{sha[:12]}… instead of {record.sha256[:12]}…): the system or pilco changed "
                f"since it was recorded (run.json lists the versions it was made with); the "
                "file was left as it was: restore it from a copy"
            )
        # 3) into place
        os.replace(tmp, path)
    finally:
        with suppress(FileNotFoundError):
            tmp.unlink()
    if record.sha256 is None:
        record.sha256 = sha
        rd.save_ledger()


def _refit(rd: RunDir, it: int) -> None:
    """Redo the fit of ``it`` on the trials it was trained on (the same training set)."""
    figs = rd.ledger.iterations[it].stages["fit"].figures
    fit(
        rd.path,
        iteration=it,
        force=True,
        trials=figs.get("trials"),
        data_sha256=figs.get("data_sha256"),
    )
    typer.echo(f"redid the fit of iteration {it}")


def _fresh(rd: RunDir) -> RunDir:
    return RunDir.open(rd.path)


def repair(run_path: Path, *, ledger: bool = False) -> list[Problem]:
    """Restore the ledger (``ledger``), then re-create every damaged artifact that can be.

    Steps
    -----
    1. ``ledger``: :func:`restore_ledger`.
    2. Open the run and its config; list the damaged artifacts (:func:`check_run`).
    3. Re-create the random trials.
    4. Per iteration in order: redo fit, optimize, rollout as needed; re-create its policy
       trials.
    5. Check again; say what is healthy now and what pilco could not re-create.

    Returns
    -------
    list of Problem
        What was repaired.

    Raises
    ------
    UserError
        If damage remains that pilco cannot re-create (naming each with its fix), or from a
        stage that was redone.
    """
    # 1) the ledger
    if ledger:
        restore_ledger(run_path)
    # 2) what is damaged
    rd = RunDir.open(run_path)
    config = rd.load_config()
    problems = check_run(rd, config)
    if not problems:
        typer.echo(f"{rd.path}: healthy, nothing to repair")
        return []
    fixable = [p for p in problems if p.repairable]
    system = build_system(config, source=str(rd.config_path)) if fixable else None
    by_index = {t.index: t for t in rd.ledger.trials}
    # 3) random trials
    for p in fixable:
        if p.trial is not None and by_index[p.trial].source == "random":
            recreate_trial(rd, config, system, by_index[p.trial])
            typer.echo(f"re-created {p.path} (random trial {p.trial}, from the run seed)")
    # 4) iterations in order
    for it in sorted({p.iteration for p in fixable if p.iteration is not None}):
        mine = [p for p in fixable if p.iteration == it]
        stages = {p.stage for p in mine if p.stage is not None}
        if "fit" in stages:
            _refit(rd, it)
        for stage, fn in (("optimize", optimize), ("rollout", rollout)):
            if stage in stages:
                fn(rd.path, iteration=it, force=True)
                typer.echo(f"redid the {stage} of iteration {it}")
        rd = _fresh(rd)
        for p in mine:
            if p.trial is None:
                continue
            record = next(t for t in rd.ledger.trials if t.index == p.trial)
            if "rollout" in stages and rollout_trial_iteration(rd, record) == it:
                continue  # the redone rollout rewrote it
            recreate_trial(rd, config, system, record)
            typer.echo(f"re-created {p.path} (trial {p.trial} of the policy of iteration {it})")
    # 5) again
    rd = _fresh(rd)
    left = check_run(rd, config)
    if left:
        raise UserError(
            f"{rd.path}: {len(left)} problem(s) pilco cannot repair: "
            + "; ".join(p.line() for p in left)
        )
    typer.echo(f"{rd.path}: healthy ({len(problems)} damaged artifact(s) re-created)")
    return problems
