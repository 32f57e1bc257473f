"""``pilco import``: add trials recorded elsewhere (a real machine, another simulator) to a run.

Each FILE is a CSV file (format in :mod:`pilco_cli.csvtrials`) or an MCAP trial in pilco's own
schema (:mod:`pilco_cli.trials`, chosen by the ``.mcap`` suffix). Every file is checked
against the run's system and config: the state and control names, a regular time step equal to
``system.dt``, finite values, controls within the bounds, at least one transition. A file's
length may differ from ``system.horizon``: the GP is trained on every step of every trial.

Long recordings
---------------
A file of more than :data:`LONG_FACTOR` times the run's trial length H = ``system.horizon /
system.dt`` steps is rejected (one such file would outweigh all the run's trials in the GP
and its n x n matrices), unless ``split`` (``--split``): every file longer than H steps is
cut into trials of H steps, one after the other (trial j covers steps j H .. (j + 1) H, the
state at a cut ending one piece and starting the next); the remainder of r < H steps is kept
as a shorter last trial when r >= :data:`MIN_REMAINDER` · H, else dropped (the output says
so); or ``allow_long`` (``--allow-long``): the file is imported whole.

Memory
------
Before reading, the import's peak memory is estimated from the files' sizes and row counts
(:func:`pilco_cli.resources.import_estimate`) and checked against the memory available
(``--max-memory``). CSV files are parsed row by row (:func:`pilco_cli.csvtrials.read_csv_trial`),
so the peak stays below 3 times the file's size.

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
is the same trial. The pieces of a file cut by ``--split`` record the key of the whole file,
so the file imported again is skipped too. (Trials imported before ``data_sha256`` was
recorded are still matched by their file's bytes, the ``sha256`` figure.)

Trials of a learned policy
--------------------------
``--iteration III`` records the files as trials of the policy of iteration III run on the
machine (e.g. through ``pilco export``): their records and metadata carry ``iteration = III``
(the source stays ``imported``). That policy must exist in the run.
"""

from __future__ import annotations

import hashlib
from contextlib import suppress
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import typer
from mcap.reader import make_reader

from pilco_cli.csvtrials import (
    DT_RTOL,
    BadTrialFile,
    TrialSpec,
    check_trial,
    count_lines,
    read_csv_trial,
)
from pilco_cli.errors import UserError
from pilco_cli.resources import check_memory, import_estimate
from pilco_cli.rundir import RunDir, TrialRecord, file_sha256, now
from pilco_cli.systems import build_system, scenario_name
from pilco_cli.trials import TrialInfo, read_trial, write_trial

__all__ = [
    "LONG_FACTOR",
    "MIN_REMAINDER",
    "ImportedTrial",
    "import_trials",
    "read_any",
    "trial_key",
]

#: Characters of the file's SHA-256 kept in the trial's ``sha256`` figure.
_SHA_CHARS = 16
#: A file of more than LONG_FACTOR x the run's trial length (steps) needs --split/--allow-long.
LONG_FACTOR = 2
#: With --split, a remainder of at least MIN_REMAINDER x the trial length is kept as a trial.
MIN_REMAINDER = 0.5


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
    first_step : int or None
        With ``--split``: the step of the file this piece starts at (None: the whole file).
    data_key : str or None
        :func:`trial_key` of the whole recording (the file), which the run's imported
        trials record as ``data_sha256``: the pieces of a split file share it, so the file
        imported again is skipped.
    """

    path: Path
    fmt: str
    states: np.ndarray
    controls: np.ndarray
    t: np.ndarray
    sha256: str
    first_step: int | None = None
    data_key: str | None = None


def _pieces(trial: ImportedTrial, H: int) -> tuple[list[ImportedTrial], int]:
    """``trial`` cut into pieces of H steps (module docstring), and the steps dropped."""
    T = trial.controls.shape[0]
    starts = list(range(0, T, H))
    dropped, r = 0, T - starts[-1]  # r: the last piece's steps, 1..H
    if len(starts) > 1 and r < MIN_REMAINDER * H:
        dropped = r
        starts.pop()
    out = []
    for a in starts:
        b = min(a + H, T)
        t = trial.t[a : b + 1]
        out.append(
            ImportedTrial(
                trial.path,
                trial.fmt,
                trial.states[a : b + 1],
                trial.controls[a:b],
                t - t[0],
                trial.sha256,
                first_step=a,
                data_key=trial.data_key,
            )
        )
    return out, dropped


def _sizes(path: Path, columns: int) -> tuple[int, int, bool] | None:
    """(bytes, rows, is_mcap) of a file for :func:`import_estimate` (None: unreadable)."""
    try:
        size = path.stat().st_size
        if path.suffix.lower() != ".mcap":
            return size, count_lines(path), False
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        stats = summary.statistics if summary is not None else None
        rows = stats.message_count if stats is not None else size // 16
        return size, int(rows), True
    except Exception:  # unreadable or not MCAP: read_any rejects it with the reason
        return None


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
    run_path: Path,
    files: list[Path],
    *,
    dt_rtol: float = DT_RTOL,
    iteration: int | None = None,
    split: bool = False,
    allow_long: bool = False,
    max_memory: str | None = None,
) -> list[TrialRecord]:
    """Check every file, then add them all to the run as imported trials (or none).

    Steps
    -----
    1. Open the run, its config and its system (names, dt, bounds); with ``iteration``,
       check that its policy exists.
    2. Refuse if the estimated peak memory exceeds ``max_memory`` (``--max-memory``; None:
       the memory available). Read and check every file (:func:`read_any`); skip those
       whose trial is already in the run (:func:`trial_key`); reject one longer than
       :data:`LONG_FACTOR` x the trial length unless ``split`` (cut it, :func:`_pieces`)
       or ``allow_long``.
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
    split, allow_long : bool
        Cut files longer than the trial length into trials of that length / import long
        files whole (module docstring, "Long recordings").
    max_memory : str, optional
        A ``--max-memory`` value (:func:`pilco_cli.resources.check_memory`).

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
    # 2) memory, then read and check every file
    if split and allow_long:
        raise UserError("give --split (cut long files into trials) or --allow-long, not both")
    columns = 1 + len(spec.state_names) + len(spec.control_names)
    sizes = [s for s in (_sizes(Path(p), columns) for p in files) if s is not None]
    check_memory(import_estimate(sizes, columns), max_memory)
    H = config.system.steps
    notes: list[str] = []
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
        T = trial.controls.shape[0]
        if T > LONG_FACTOR * H and not (split or allow_long):
            rejected.append(
                f"{path}: {T} steps, more than {LONG_FACTOR} x the run's trial length of {H} "
                f"steps (system.horizon = {config.system.horizon:g} s at system.dt = "
                f"{spec.dt:g} s); --split cuts it into trials of {H} steps, --allow-long "
                "imports it whole"
            )
            continue
        known[key] = str(path)
        trial = replace(trial, data_key=key)
        if split and T > H:
            pieces, dropped = _pieces(trial, H)
            accepted.extend(pieces)
            notes.append(
                f"{path}: {T} steps cut into {len(pieces)} trial(s) of at most {H} steps"
                + (
                    f"; its last {dropped} step(s) are dropped (shorter than "
                    f"{MIN_REMAINDER:g} x {H})"
                    if dropped
                    else ""
                )
            )
        else:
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
                        "data_sha256": trial.data_key,
                    }
                    | ({} if trial.first_step is None else {"first_step": trial.first_step}),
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
    for note in notes:
        typer.echo(note)
    for rec, trial in zip(records, accepted, strict=True):
        piece = "" if trial.first_step is None else f", from its step {trial.first_step}"
        typer.echo(
            f"trial {rec.index}: {rec.file} ({rec.steps} steps of {spec.dt:g} s, imported from "
            f"{trial.path}{piece})"
        )
    return records
