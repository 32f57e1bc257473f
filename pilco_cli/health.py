"""The health of a run directory: every artifact the ledger lists, present and intact.

What is checked (:func:`check_run`)
-----------------------------------
* ``config.toml``: present, valid, its hash the one in run.json (:meth:`RunDir.load_config`).
* Every trial of run.json: its file is present and, where run.json records its SHA-256
  (``TrialRecord.sha256``), has that hash; without a hash (runs made before hashes were
  recorded) it must read as a trial (:func:`pilco_cli.trials.read_trial`). The trial of a
  rollout that is being redone (its stage not ``done``) is skipped: that stage rewrites it.
* Every artifact of a ``done`` stage (:data:`STAGE_FILES`, and any further file its record
  lists, such as the optimize stage's ``curvature.npz``): present and, where the stage
  record has its SHA-256 (``StageRecord.files``), of that hash; without one it must read
  (every array of a ``.npz``, a ``.json`` as JSON, ``optimize.jsonl`` line by line; whether
  the pair belongs together is checked by the stage that loads it).

run.json itself is checked by opening the run (:meth:`RunDir.open`): a damaged ledger is a
:class:`~pilco_cli.errors.UserError` naming the parse error and the last-good copy.

Each :class:`Problem` says what is wrong and the fix: ``pilco repair RUN``
(:mod:`pilco_cli.stages.repair`) re-creates random and policy trials of simulated systems
from their generators and redoes the stage of a damaged iteration artifact; imported trials
and the trials of a real machine (``system.kind = "python"``) cannot be re-created.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pilco_cli.config import Config
from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.rundir import RunDir, TrialRecord, file_sha256
from pilco_cli.trials import read_trial

__all__ = ["STAGE_FILES", "Problem", "check_run", "refuse_damage", "rollout_trial_iteration"]

#: The artifacts of each iteration stage, in ``RUN/iter-III/``.
STAGE_FILES: dict[str, tuple[str, ...]] = {
    "fit": ("model.npz", "model.json"),
    "optimize": (
        "policy.npz",
        "policy.json",
        "prediction.npz",
        "prediction.json",
        "optimize.jsonl",
    ),
    "rollout": ("rollout.npz", "rollout.json"),
}


@dataclass(frozen=True)
class Problem:
    """One damaged artifact.

    Attributes
    ----------
    path : str
        The file, relative to the run directory.
    what : str
        What is wrong (``missing``, the hash differs, unreadable: why).
    fix : str
        The command that fixes it, or what to do when pilco cannot.
    repairable : bool
        Whether ``pilco repair`` re-creates it.
    trial : int or None
        The trial's index, for a trial file.
    iteration : int or None
        The iteration of a stage artifact, or of a policy trial's policy.
    stage : str or None
        The stage that wrote a stage artifact (``fit``, ``optimize``, ``rollout``).
    """

    path: str
    what: str
    fix: str
    repairable: bool
    trial: int | None = None
    iteration: int | None = None
    stage: str | None = None

    def line(self) -> str:
        """``PATH: WHAT; FIX``."""
        return f"{self.path}: {self.what}; {self.fix}"


def rollout_trial_iteration(rd: RunDir, record: TrialRecord) -> int | None:
    """The iteration whose rollout recorded ``record``, or None (random, imported, collect)."""
    if record.source != "policy" or record.iteration is None:
        return None
    it = rd.ledger.iterations.get(record.iteration)
    rec = it.stages.get("rollout") if it is not None else None
    if rec is not None and rec.figures.get("trial") == record.index:
        return record.iteration
    return None


def _file_problem(path: Path, sha: str | None, read) -> str | None:
    """What is wrong with one file (None: intact): missing, hash, or ``read`` failing."""
    if not path.is_file():
        return "missing (deleted, or moved away)"
    if sha is not None:
        try:
            got = file_sha256(path)
        except OSError as e:
            return f"cannot be read ({e.strerror or e})"
        if got != sha:
            return (
                f"truncated, corrupted or replaced (its SHA-256 is {got[:12]}…, not the "
                f"{sha[:12]}… recorded when it was written)"
            )
        return None
    # a damaged file can make a reader fail in many ways (zip, zstd, MCAP, JSON errors)
    try:
        read(path)
    except UserError as e:
        return f"unreadable ({e})"
    except Exception as e:  # noqa: BLE001 - see above
        return f"unreadable ({type(e).__name__}: {e})"
    return None


def _read_npz(path: Path) -> None:
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            z[name]


def _read_jsonl(path: Path) -> None:
    for line in path.read_text(encoding="utf-8").splitlines():
        json.loads(line)


def _read_json(path: Path) -> None:
    json.loads(path.read_text(encoding="utf-8"))


def _trial_fix(rd: RunDir, record: TrialRecord, simulated: bool | None) -> tuple[str, bool]:
    """The fix of a damaged trial and whether ``pilco repair`` can do it."""
    if record.source == "imported":
        origin = record.figures.get("imported_from", "the original recording")
        return (
            f"an imported trial (from {origin}) cannot be re-created: restore {record.file} "
            "from a copy (re-importing the original adds a new trial, it does not replace "
            "this one)",
            False,
        )
    if simulated is False:
        return (
            "the trials of a real machine (system.kind = 'python') cannot be re-created (a "
            f"new run on the machine is another trial): restore {record.file} from a copy",
            False,
        )
    if simulated is None:
        return "fix config.toml first; then `pilco status` says how to re-create it", False
    how = (
        "from the run seed"
        if record.source == "random"
        else f"with the policy of iteration {record.iteration} and its generator"
    )
    return f"`pilco repair {arg(rd.path)}` re-creates it {how}", True


def _stage_fix(rd: RunDir, stage: str, it: int, simulated: bool | None) -> tuple[str, bool]:
    """The fix of a damaged artifact of ``stage`` of iteration ``it``."""
    if simulated is None:
        return "fix config.toml first; then `pilco status` says how to remake it", False
    if stage == "rollout" and simulated is False:
        return (
            "a rollout of a real machine cannot be redone without a new trial on the machine: "
            "restore it from a copy",
            False,
        )
    return (
        f"`pilco repair {arg(rd.path)}` redoes the {stage} of iteration {it} (the same as `pilco "
        f"{stage} {rd.path} --iteration {it} --force`)",
        True,
    )


def check_run(rd: RunDir, config: Config | None = None) -> list[Problem]:
    """Every damaged artifact of an opened run (module docstring), in the ledger's order.

    Parameters
    ----------
    rd : RunDir
        An opened run (its ledger loaded).
    config : Config, optional
        Its config, if already loaded (else it is loaded here; a bad one is a problem).

    Steps
    -----
    1. The config snapshot (and from it whether the system is simulated).
    2. The trials.
    3. The artifacts of every ``done`` stage of every iteration.

    Returns
    -------
    list of Problem
        Empty when the run is healthy.
    """
    problems: list[Problem] = []
    # 1) config
    simulated: bool | None = None
    if config is None:
        try:
            config = rd.load_config()
        except UserError as e:
            problems.append(
                Problem(
                    rd.CONFIG,
                    f"unusable ({e})",
                    "restore it from a copy (its hash is recorded in run.json)",
                    False,
                )
            )
    if config is not None:
        simulated = config.system.kind != "python"
    # 2) trials
    for record in rd.ledger.trials:
        it = rollout_trial_iteration(rd, record)
        if it is not None and rd.ledger.iterations[it].stages["rollout"].state != "done":
            continue  # its rollout is being redone and rewrites it
        what = _file_problem(rd.path / record.file, record.sha256, read_trial)
        if what is not None:
            fix, ok = _trial_fix(rd, record, simulated)
            problems.append(
                Problem(record.file, what, fix, ok, trial=record.index, iteration=record.iteration)
            )
    # 3) stage artifacts
    for i, itrec in sorted(rd.ledger.iterations.items()):
        for stage, names in STAGE_FILES.items():
            rec = itrec.stages.get(stage)
            if rec is None or rec.state != "done":
                continue
            paths = [rd.iter_dir(i) / name for name in names]
            listed = {rd.relative(path) for path in paths}
            paths += [rd.path / rel for rel in sorted(rec.files) if rel not in listed]
            for path in paths:
                rel = rd.relative(path)
                read = {".npz": _read_npz, ".jsonl": _read_jsonl}.get(path.suffix, _read_json)
                what = _file_problem(path, rec.files.get(rel), read)
                if what is not None:
                    fix, ok = _stage_fix(rd, stage, i, simulated)
                    problems.append(Problem(rel, what, fix, ok, iteration=i, stage=stage))
    return problems


def refuse_damage(rd: RunDir, config: Config | None = None) -> None:
    """Raise a :class:`UserError` naming the damaged artifacts of ``rd``, if there are any.

    For commands that would otherwise build on damaged files (``pilco run``).
    """
    problems = check_run(rd, config)
    if not problems:
        return
    shown = "; ".join(f"{p.path} ({p.what.split(' (')[0]})" for p in problems[:5])
    more = f" and {len(problems) - 5} more" if len(problems) > 5 else ""
    repairable = all(p.repairable for p in problems)
    todo = (
        f"`pilco repair {arg(rd.path)}` re-creates them"
        if repairable
        else f"`pilco status {arg(rd.path)}` says how to fix each"
    )
    raise UserError(
        f"{rd.path}: {len(problems)} damaged artifact(s): {shown}{more}; {todo}, then run "
        "this command again"
    )
