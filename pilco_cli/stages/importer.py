"""``pilco import``: add trials recorded elsewhere (a real machine, another simulator) to a run.

Each FILE is a CSV file (format in :mod:`pilco_cli.csvtrials`) or an MCAP trial in pilco's own
schema (:mod:`pilco_cli.trials`, chosen by the ``.mcap`` suffix). Every file is checked
against the run's system and config: the state and control names, a regular time step equal to
``system.dt``, finite values, controls within the bounds, at least one transition. A file's
length may differ from ``system.horizon``: the GP is trained on every step of every trial.

All or nothing
--------------
Every file is read and checked before anything is written. If any is rejected, the command
fails with one message per rejected file (naming the file, the row or field and the rule) and
the run is unchanged. Otherwise each file becomes ``trials/trial-KKK.mcap`` (written
atomically, ``source = "imported"``) and all of them are recorded in run.json in one ledger
save; a failure while writing removes the files this call wrote.

A file whose trial is already in the run is skipped, so running the same import twice adds
nothing. "The same trial" means the same parsed arrays (states and controls, at the run's
dt; the ``data_sha256`` figure of an imported trial, :func:`trial_key`), whatever the bytes:
the same CSV saved with a byte-order mark, other line endings or its columns in another order
is the same trial. (Trials imported before ``data_sha256`` was recorded are still matched by
their file's bytes, the ``sha256`` figure.)

Trials of a learned policy
--------------------------
``--iteration III`` records the files as trials of the policy of iteration III run on the
machine (e.g. through ``pilco export``): their records and metadata carry ``iteration = III``
(the source stays ``imported``). That policy must exist in the run.
"""

from __future__ import annotations

import hashlib
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer

from pilco_cli.csvtrials import DT_RTOL, BadTrialFile, TrialSpec, check_trial, read_csv_trial
from pilco_cli.errors import UserError
from pilco_cli.rundir import RunDir, TrialRecord, file_sha256, now
from pilco_cli.systems import build_system, scenario_name
from pilco_cli.trials import TrialInfo, read_trial, write_trial

__all__ = ["ImportedTrial", "import_trials", "read_any", "trial_key"]

#: Characters of the file's SHA-256 kept in the trial's ``sha256`` figure.
_SHA_CHARS = 16


@dataclass(frozen=True)
class ImportedTrial:
    """One checked file, ready to be written.

    Attributes
    ----------
    path : Path
        The source file.
    fmt : {"csv", "mcap"}
    states : ndarray of shape (T+1, D)
    controls : ndarray of shape (T, F)
    t : ndarray of shape (T+1,)
        Time since the trial start, s.
    sha256 : str
        The first characters of the source file's SHA-256.
    """

    path: Path
    fmt: str
    states: np.ndarray
    controls: np.ndarray
    t: np.ndarray
    sha256: str


def trial_key(states: np.ndarray, controls: np.ndarray, dt: float) -> str:
    """The identity of a trial's data: the first characters of a SHA-256 of its arrays.

    Hashes the shapes and the float64 bytes of ``states`` (T+1, D) and ``controls`` (T, F)
    and the time step ``dt`` (s), so two files that parse to the same trial (a CSV with and
    without a byte-order mark, with its columns reordered, or its clock started elsewhere)
    have the same key.
    """
    h = hashlib.sha256()
    for a in (states, controls, np.array([dt])):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(repr(a.shape).encode("ascii"))
        h.update(a.tobytes())
    return h.hexdigest()[:_SHA_CHARS]


def _read_mcap(path: Path, spec: TrialSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a pilco MCAP trial and check it against ``spec`` (fields, then the arrays)."""
    try:
        trial = read_trial(path)
    except UserError as e:  # its message starts with the path: "PATH is not a valid ..."
        raise BadTrialFile("file", str(e).removeprefix(f"{path} ").removeprefix("is ")) from None
    info = trial.info
    for field, got, want, what in (
        ("state_names", info.state_names, spec.state_names, "states"),
        ("control_names", info.control_names, spec.control_names, "controls"),
    ):
        if tuple(got) != tuple(want):
            raise BadTrialFile(
                f"field {field}",
                f"the file's {what} are [{', '.join(got)}], the run's system has "
                f"[{', '.join(want)}] (same names, same order)",
            )
    if abs(info.dt - spec.dt) > spec.dt_rtol * spec.dt:
        raise BadTrialFile(
            "field dt", f"the file says dt = {info.dt:g} s, the run's system.dt is {spec.dt:g} s"
        )
    return check_trial(
        trial.states, trial.controls, trial.t, spec, lambda k, name: f"message {k}, {name}"
    )


def read_any(path: Path, spec: TrialSpec) -> ImportedTrial:
    """Read and check one file, CSV or MCAP (by suffix).

    Raises
    ------
    BadTrialFile
        At the file's first broken rule, or if it cannot be read.
    """
    if not path.is_file():
        raise BadTrialFile("file", "not found" if not path.exists() else "not a file")
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:_SHA_CHARS]
        if path.suffix.lower() == ".mcap":
            fmt, arrays = "mcap", _read_mcap(path, spec)
        else:
            fmt, arrays = "csv", read_csv_trial(path, spec)
    except OSError as e:
        raise BadTrialFile("file", f"cannot be read ({e.strerror or e})") from None
    return ImportedTrial(path, fmt, *arrays, sha256=digest)


def import_trials(
    run_path: Path, files: list[Path], *, dt_rtol: float = DT_RTOL, iteration: int | None = None
) -> list[TrialRecord]:
    """Check every file, then add them all to the run as imported trials (or none).

    Steps
    -----
    1. Open the run, its config and its system (names, dt, bounds); with ``iteration``,
       check that its policy exists.
    2. Read and check every file (:func:`read_any`); skip those whose trial is already in the
       run (:func:`trial_key`).
    3. Any rejected file: one :class:`UserError` with one line per rejected file; nothing
       is written.
    4. Write each trial as ``trials/trial-KKK.mcap`` (source ``imported``); on a failure
       remove those written so far.
    5. Record them all in run.json in one save.

    Parameters
    ----------
    run_path : Path
    files : list of Path
    dt_rtol : float
        Relative tolerance of every time step against ``system.dt``.
    iteration : int, optional
        The files are trials of the policy of this iteration (see the module docstring).

    Returns
    -------
    list of TrialRecord
        The trials added.

    Raises
    ------
    UserError
        If any file is rejected (nothing is imported then).
    """
    if not files:
        raise UserError("give at least one FILE to import (CSV or pilco MCAP)")
    if not (dt_rtol >= 0 and np.isfinite(dt_rtol)):
        raise UserError(f"--dt-tol {dt_rtol}: must be a non-negative number")
    # 1) run, config, system
    rd = RunDir.open(run_path)
    config = rd.load_config()
    if iteration is not None and not (rd.iter_dir(iteration) / "policy.npz").is_file():
        raise UserError(
            f"{rd.path} has no policy of iteration {iteration}: --iteration {iteration} marks "
            "the files as trials of that policy run on the machine (learn it with `pilco "
            "optimize`, run it with `pilco export`), or leave --iteration out"
        )
    system = build_system(config, source=str(rd.config_path))
    u_max = tuple(float(u) for u in np.asarray(system.u_max, dtype=np.float64))
    spec = TrialSpec(
        state_names=tuple(system.state_names),
        control_names=tuple(system.control_names),
        dt=float(system.dt),
        u_max=u_max,
        dt_rtol=dt_rtol,
    )
    # 2) read and check every file
    imported = [t for t in rd.ledger.trials if t.source == "imported"]
    known = {t.figures["data_sha256"]: t.file for t in imported if "data_sha256" in t.figures}
    known_bytes = {t.figures["sha256"]: t.file for t in imported if "data_sha256" not in t.figures}
    accepted: list[ImportedTrial] = []
    rejected: list[str] = []
    for path in files:
        try:
            trial = read_any(Path(path), spec)
        except BadTrialFile as e:
            rejected.append(f"{path}: {e}")
            continue
        key = trial_key(trial.states, trial.controls, spec.dt)
        same = known.get(key, known_bytes.get(trial.sha256))
        if same is not None:
            typer.echo(f"{path}: already imported as {same}: skipped")
            continue
        known[key] = str(path)
        accepted.append(trial)
    # 3) all or nothing
    if rejected:
        raise UserError(
            f"{len(rejected)} of {len(files)} file(s) rejected, nothing was imported into "
            f"{rd.path}:\n  " + "\n  ".join(rejected)
        )
    if not accepted:
        typer.echo(f"{rd.path}: nothing to import")
        return []
    # 4) write every trial
    info = TrialInfo(
        scenario=scenario_name(config),
        dt=spec.dt,
        seed=rd.ledger.seed,
        source="imported",
        state_names=spec.state_names,
        control_names=spec.control_names,
        u_max=u_max,
        iteration=iteration,
    )
    first = rd.next_trial_index()
    records, written, recorded = [], [], False
    try:
        for j, trial in enumerate(accepted):
            k = first + j
            path = rd.trial_path(k)
            write_trial(path, trial.states, trial.controls, info, t=trial.t)
            written.append(path)
            records.append(
                TrialRecord(
                    index=k,
                    file=rd.relative(path),
                    source="imported",
                    iteration=iteration,
                    steps=trial.controls.shape[0],
                    recorded=now(),
                    figures={
                        "imported_from": trial.path.name,
                        "sha256": trial.sha256,
                        "data_sha256": trial_key(trial.states, trial.controls, spec.dt),
                    },
                    sha256=file_sha256(path),
                )
            )
        # 5) one ledger save
        rd.ledger.trials.extend(records)
        recorded = True
        rd.save_ledger()
    except BaseException:
        if recorded:
            del rd.ledger.trials[-len(records) :]
        for path in written:
            with suppress(FileNotFoundError):
                path.unlink()
        raise
    for rec, trial in zip(records, accepted, strict=True):
        typer.echo(
            f"trial {rec.index}: {rec.file} ({rec.steps} steps of {spec.dt:g} s, imported from "
            f"{trial.path})"
        )
    return records
