"""The run directory: paths, the ``run.json`` ledger, atomic writes and per-stage generators.

Layout of a run directory ``RUN``::

    RUN/config.toml           validated config snapshot (pilco init)
    RUN/run.json              the ledger (this module's :class:`Ledger`)
    RUN/run.json.last-good    a copy of the ledger as last saved (:meth:`RunDir.save_ledger`)
    RUN/trials/trial-KKK.mcap one MCAP file per trial (pilco_cli.trials)
    RUN/iter-III/             artifacts of learning iteration III (model, policy, ...)

Every file is written atomically (:func:`atomic_open`): to a temporary name in the same
directory, flushed and fsynced, then renamed into place, so an interrupted stage never leaves a
half-written artifact; completion is recorded in run.json only after the rename.

Hashes: every trial record keeps the SHA-256 of its file (``TrialRecord.sha256``) and every
stage record the SHA-256 of each artifact it wrote (``StageRecord.files``, relative path →
hash), so damage to a file is detected (:mod:`pilco_cli.health`). Runs made before the hashes
were recorded have none; their files are checked for presence and readability only.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import secrets
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Annotated, Any, BinaryIO, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError
from typing_extensions import TypedDict

from pilco_cli import __code_id__
from pilco_cli.config import Config, config_hash, config_values_hash, load_config
from pilco_cli.errors import UserError, name_path
from pilco_cli.hints import arg

__all__ = [
    "IterationRecord",
    "Ledger",
    "RunDir",
    "StageRecord",
    "TrialRecord",
    "atomic_open",
    "atomic_savez",
    "atomic_write_bytes",
    "atomic_write_text",
    "file_sha256",
    "ledger_problems",
    "now",
    "package_versions",
    "snapshot_matches",
]

LEDGER_FORMAT = 1
#: Packages whose versions the ledger records.
VERSIONED_PACKAGES = ("pilco", "numpy", "scipy", "mujoco", "mcap", "pydantic", "typer", "rerun-sdk")


# ----------------------------------------------------------------------------- atomic files


def _fsync_dir(path: Path) -> None:
    with suppress(OSError):  # not every platform can open a directory
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextmanager
def atomic_open(path: str | Path) -> Iterator[BinaryIO]:
    """Open ``path`` for binary writing so that it appears complete or not at all.

    Steps
    -----
    1. Create a hidden temporary file in the same directory (same file system), named with
       this process's pid (:func:`pilco_cli.lock.partial_owner`).
    2. Yield it for writing; on success flush and fsync it.
    3. Rename it over ``path`` and fsync the directory; on any exception remove it instead.
       An environment :class:`OSError` (a full disk, ...) names ``path`` when it propagates
       (:func:`pilco_cli.errors.name_path`), not the temporary name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # 1) temporary file beside the target (mode 0o666 less the umask, like open())
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as e:
        if e.filename == str(tmp):
            e.filename = str(path)
        raise
    try:
        # 2) write, flush, fsync
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        # 3) rename into place
        os.replace(tmp, path)
    except BaseException as e:
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename == str(tmp):
            e.filename = None
        name_path(e, path)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`atomic_open`)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_savez(path: str | Path, **arrays: np.ndarray) -> None:
    """``numpy.savez`` to ``path`` atomically (see :func:`atomic_open`)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------- the ledger


def now() -> str:
    """The current UTC time as ISO 8601 with seconds, e.g. ``2025-01-31T12:00:00+00:00``."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def package_versions() -> dict[str, str]:
    """Versions of Python and of :data:`VERSIONED_PACKAGES` (``"not installed"`` if absent)."""
    out = {"python": sys.version.split()[0]}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


# The key figures pilco writes, with their types and ranges. A figure not listed here (one a
# later version adds) is kept as it is; a listed one of the wrong type or range makes run.json
# invalid, naming the key. Numbers are strict: a JSON string is never read as a number.
_Number = Annotated[float, Strict()]
_NonNeg = Annotated[float, Strict(), Field(ge=0)]
_Count = Annotated[int, Strict(), Field(ge=0)]
_Positive = Annotated[int, Strict(), Field(ge=1)]
_Flag = Annotated[bool, Strict()]
_Text = Annotated[str, Strict()]
_PerOutput = dict[str, _Number]


class StageFigures(TypedDict, total=False):
    """The figures of a stage record (fit, optimize, rollout); any other key is kept as is.

    ``seconds`` wall time (s, ≥ 0); fit: ``n`` training pairs (≥ 1), ``nll`` and ``snr`` per
    output, ``data_sha256``, ``warm_start``; optimize: ``J0``, ``J``, ``predicted_J``,
    ``n_evals`` (≥ 0), ``restarts_run`` (≥ 0), ``restart_J``, ``message``, ``warm_start``;
    rollout: ``trial`` (an index, ≥ 0), ``cost_sum``, ``predicted_J``, ``success``,
    ``interaction_s`` (s, ≥ 0).
    """

    __pydantic_config__ = ConfigDict(extra="allow")  # type: ignore[misc]

    seconds: _NonNeg
    n: _Positive
    nll: _PerOutput
    snr: _PerOutput
    data_sha256: _Text
    warm_start: _Flag
    J0: _Number
    J: _Number
    predicted_J: _Number
    n_evals: _Count
    restarts_run: _Count
    restart_J: list[_Number]
    message: _Text
    trial: _Count
    cost_sum: _Number
    success: _Flag
    interaction_s: _NonNeg


class TrialFigures(TypedDict, total=False):
    """The figures of a trial record; any other key is kept as is.

    Judged trials: ``cost_sum``, ``success``, ``interaction_s`` (s, ≥ 0), ``window_max_cost``;
    imported trials: ``imported_from``, ``sha256``, ``data_sha256``.
    """

    __pydantic_config__ = ConfigDict(extra="allow")  # type: ignore[misc]

    cost_sum: _Number
    success: _Flag
    interaction_s: _NonNeg
    window_max_cost: _Number
    imported_from: _Text
    sha256: _Text
    data_sha256: _Text


class IterationFigures(TypedDict, total=False):
    """The key figures of an iteration; any other key is kept as is.

    ``train_nll`` and ``train_n`` (≥ 1) from fit, ``J0``, ``J``, ``predicted_J`` from optimize,
    ``trial_cost`` and ``success`` from rollout.
    """

    __pydantic_config__ = ConfigDict(extra="allow")  # type: ignore[misc]

    train_nll: _Number
    train_n: _Positive
    J0: _Number
    J: _Number
    predicted_J: _Number
    trial_cost: _Number
    success: _Flag


class StageRecord(_Record):
    """State of one stage: ``pending`` (not run or interrupted), ``running``, ``done``."""

    state: Literal["pending", "running", "done"] = "pending"
    started: str | None = None
    finished: str | None = None
    figures: StageFigures = Field(default_factory=dict)  # type: ignore[arg-type]
    #: SHA-256 of each artifact the stage wrote, by path relative to the run directory
    #: (empty in runs made before it was recorded).
    files: dict[str, str] = Field(default_factory=dict)
    #: :data:`pilco_cli.__code_id__` of the process that last started the stage (None in runs
    #: made before it was recorded).
    code: str | None = None


class TrialRecord(_Record):
    """One trial file of the run, relative to the run directory.

    ``index`` ≥ 0, ``steps`` (control steps T) ≥ 1, ``iteration`` (of a policy's trial) ≥ 1.
    """

    index: _Count
    file: str = Field(min_length=1)
    source: Literal["random", "policy", "imported"]
    iteration: _Positive | None = None
    steps: _Positive
    recorded: str
    figures: TrialFigures = Field(default_factory=dict)  # type: ignore[arg-type]
    #: SHA-256 of the trial file (None in runs made before it was recorded).
    sha256: str | None = None


class IterationRecord(_Record):
    """Stages and key figures (train NLL, J before/after, trial cost, ...) of one iteration."""

    stages: dict[str, StageRecord] = Field(default_factory=dict)
    figures: IterationFigures = Field(default_factory=dict)  # type: ignore[arg-type]


def predicted_J(figures: dict[str, Any]) -> float:
    """The predicted J of an iteration's figures, NaN if none.

    ``predicted_J``: J of the optimised policy for the trials' own initial-state
    distribution; runs made before it was recorded have only ``J``, the optimiser's value,
    which is the same number when ``optimizer.init_std_scale`` is 1.
    """
    return float(figures.get("predicted_J", figures.get("J", np.nan)))


def snapshot_matches(config: Config, ledger: Ledger) -> bool:
    """Whether a run's config snapshot, read back as ``config``, is the one ``pilco init`` wrote.

    It is when its :func:`~pilco_cli.config.config_hash` is the ledger's, or, failing that
    (this version of pilco has other defaults than the one that made the run), when its
    :func:`~pilco_cli.config.config_values_hash` is: the file then holds the run's own values,
    and every stage reads those.
    """
    if config_hash(config) == ledger.config_hash:
        return True
    return ledger.config_values_hash is not None and (
        config_values_hash(config) == ledger.config_values_hash
    )


class Ledger(_Record):
    """The content of run.json."""

    format_version: int = LEDGER_FORMAT
    created: str
    config_source: str | None = None
    config_hash: str
    #: :func:`pilco_cli.config.config_values_hash` of config.toml as ``pilco init`` wrote it
    #: (None in runs made before it was recorded): what shows config.toml unedited when a
    #: later pilco's changed defaults have changed ``config_hash`` of the same values.
    config_values_hash: str | None = None
    seed: _Count
    versions: dict[str, str]
    stages: dict[str, StageRecord] = Field(default_factory=dict)
    trials: list[TrialRecord] = Field(default_factory=list)
    iterations: dict[Annotated[int, Field(ge=1)], IterationRecord] = Field(default_factory=dict)

    def stage_records(self) -> list[StageRecord]:
        """Every stage record: the run-level ones, then each iteration's, in order."""
        recs = list(self.stages.values())
        return recs + [r for _, it in sorted(self.iterations.items()) for r in it.stages.values()]


def ledger_problems(err: ValidationError) -> str:
    """What is wrong with a run.json, naming each field: ``trials[0].steps = -5: ...``.

    A JSON syntax error keeps pydantic's message with the line and column
    (``Invalid JSON: expected value at line 3 column 5``).
    """
    out = []
    for e in err.errors(include_url=False):
        loc = e["loc"]
        path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc).lstrip(".")
        path = path.replace(".[key]", " key")
        if e["type"] == "json_invalid":
            out.append(e["msg"])  # "Invalid JSON: ... at line L column C"
        elif e["type"] == "missing":
            out.append(f"{path}: required field missing")
        else:
            value = json.dumps(e["input"]) if not isinstance(e["input"], dict) else "{...}"
            out.append(f"{path or 'the ledger'} = {value[:40]}: {e['msg']}")
    more = f" (and {len(out) - 3} more)" if len(out) > 3 else ""
    return "; ".join(out[:3]) + more


# ----------------------------------------------------------------------------- the directory


def _stage_key(stage: str) -> int:
    """A stable 64-bit integer for a stage name (Python's ``hash`` is salted per process)."""
    return int.from_bytes(hashlib.sha256(stage.encode("utf-8")).digest()[:8], "little")


class RunDir:
    """One run directory: its paths, its ledger (``self.ledger``) and its generators.

    Parameters
    ----------
    path : path-like
        The run directory. :meth:`open` checks it is one and loads the ledger.
    """

    LEDGER = "run.json"
    #: The copy of the ledger as last saved, beside it (:meth:`save_ledger`).
    LAST_GOOD = "run.json.last-good"
    #: Where :func:`pilco_cli.stages.repair.restore_ledger` keeps a damaged run.json.
    DAMAGED = "run.json.damaged"
    CONFIG = "config.toml"
    #: What :meth:`clear` removes: pilco's own files and directories in a run directory.
    ARTIFACTS = ("run.json", LAST_GOOD, DAMAGED, "config.toml", "trials", "report")
    ARTIFACT_GLOBS = ("iter-[0-9][0-9][0-9]*", "*.rrd", "*.rbl", ".*.tmp")

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.ledger: Ledger | None = None

    # paths
    @property
    def ledger_path(self) -> Path:
        return self.path / self.LEDGER

    @property
    def last_good_path(self) -> Path:
        return self.path / self.LAST_GOOD

    @property
    def config_path(self) -> Path:
        return self.path / self.CONFIG

    @property
    def trials_dir(self) -> Path:
        return self.path / "trials"

    def iter_dir(self, iteration: int) -> Path:
        """Directory of learning iteration ``iteration``, e.g. ``RUN/iter-001``."""
        return self.path / f"iter-{iteration:03d}"

    def trial_path(self, index: int) -> Path:
        """File of trial ``index``, e.g. ``RUN/trials/trial-000.mcap``."""
        return self.trials_dir / f"trial-{index:03d}.mcap"

    def relative(self, path: Path) -> str:
        """``path`` relative to the run directory, with forward slashes (for the ledger)."""
        return Path(path).relative_to(self.path).as_posix()

    def clear(self) -> list[str]:
        """Delete everything pilco writes in the run directory (for ``pilco init --force``).

        Returns
        -------
        list of str
            The names removed. Files pilco does not write are left alone.
        """
        removed = []
        for p in sorted(self.path.iterdir()) if self.path.is_dir() else []:
            if p.name in self.ARTIFACTS or any(p.match(g) for g in self.ARTIFACT_GLOBS):
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
                removed.append(p.name)
        return removed

    # ledger and config
    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        """Open an existing run directory and load its ledger.

        Raises
        ------
        UserError
            If ``path`` is not a run directory or its run.json is unreadable.
        """
        run = cls(path)
        if not run.ledger_path.is_file():
            if run.last_good_path.is_file():
                raise UserError(f"{run.ledger_path} is missing; {run._last_good_offer()}")
            what = "does not exist" if not run.path.exists() else "has no run.json"
            raise UserError(
                f"{run.path} is not a run directory ({what}); create one with "
                f"`pilco init CONFIG --run {arg(run.path)}`"
            )
        run.ledger = run.load_ledger()
        return run

    def load_ledger(self) -> Ledger:
        """Read and validate run.json.

        Raises
        ------
        UserError
            If it is unreadable or invalid: the parse error (line and column, or the field and
            what is wrong with it, :func:`ledger_problems`) and the fixes, the last-good copy's
            restore first (:meth:`_last_good_offer`).
        """
        try:
            data = self.ledger_path.read_bytes()
        except OSError as e:
            raise UserError(
                f"{self.ledger_path}: the run ledger cannot be read ({e.strerror or e})"
            ) from None
        try:
            return Ledger.model_validate_json(data)
        except ValidationError as e:
            raise UserError(
                f"{self.ledger_path}: damaged run ledger: {ledger_problems(e)}; "
                + self._last_good_offer()
            ) from None

    def _last_good_offer(self) -> str:
        """The fixes of a damaged or missing run.json, the non-destructive one first."""
        last_resort = (
            f"as a last resort `pilco init CONFIG --run {arg(self.path)} --force` starts the run "
            "afresh, which DELETES all its trials and results"
        )
        good = self.last_good_path
        try:
            Ledger.model_validate_json(good.read_bytes())
        except (OSError, ValidationError):
            where = "no usable" if good.exists() else "no"
            return (
                f"there is {where} last-good copy ({good.name}) to restore: fix the file by "
                f"hand at the place named, or restore it from a backup; {last_resort}"
            )
        saved = datetime.fromtimestamp(good.stat().st_mtime, UTC).isoformat(timespec="seconds")
        return (
            f"the last-good copy {good.name} (saved {saved.replace('T', ' ')[:19]} UTC) "
            f"restores it: `pilco repair {arg(self.path)} --ledger` (the damaged file is kept as "
            f"{self.DAMAGED}); {last_resort}"
        )

    def save_ledger(self) -> None:
        """Write ``self.ledger`` to run.json atomically, then the same to run.json.last-good.

        The last-good copy lets a run.json damaged later (a bad hand edit, a disk fault) be
        restored (``pilco repair RUN --ledger``); it is written only after run.json was saved,
        from the content just validated and written.
        """
        text = json.dumps(self.ledger.model_dump(mode="json"), indent=2, allow_nan=False)
        atomic_write_text(self.ledger_path, text + "\n")
        atomic_write_text(self.last_good_path, text + "\n")

    def record_files(self, *paths: Path) -> dict[str, str]:
        """``{relative path: sha256}`` of files just written, for :attr:`StageRecord.files`."""
        return {self.relative(p): file_sha256(p) for p in paths}

    def load_config(self) -> Config:
        """The run's validated config snapshot, checked against the hash in the ledger.

        Raises
        ------
        UserError
            If config.toml is invalid or was edited after ``pilco init``.
        """
        config = load_config(self.config_path)
        if not snapshot_matches(config, self.ledger):
            init = self.ledger.stages.get("init")
            made_by = init.code if init is not None else None
            other = (
                f"; or this run was made by another version of pilco (code {made_by}, this is "
                f"{__code_id__}) whose defaults differ: continue it with that version"
                if self.ledger.config_values_hash is None and made_by not in (None, __code_id__)
                else ""
            )
            raise UserError(
                f"{self.config_path} was changed after `pilco init` (its hash no longer "
                f"matches {self.ledger_path}); restore it, or edit the source config and run "
                f"`pilco init CONFIG --run {arg(self.path)} --force` (which deletes the run's "
                f"trials and results){other}"
            )
        return config

    # randomness
    def rng(self, stage: str, iteration: int, extra: int = 0) -> np.random.Generator:
        """The generator of one stage, derived from the run seed alone.

        ``SeedSequence(entropy=seed, spawn_key=(key(stage), iteration, extra))`` where
        ``key`` is a SHA-256-derived integer of the stage name: the same stage, iteration and
        ``extra`` always give the same stream, so a resumed run reproduces an uninterrupted one.
        """
        if iteration < 0 or extra < 0:
            raise ValueError("iteration and extra must be non-negative")
        key = (_stage_key(stage), iteration, extra)
        return np.random.default_rng(np.random.SeedSequence(self.ledger.seed, spawn_key=key))

    # stages
    def stage_record(self, name: str, iteration: int | None = None) -> StageRecord:
        """The record of stage ``name`` (of ``iteration``, or of the run), created pending."""
        if iteration is None:
            stages = self.ledger.stages
        else:
            stages = self.ledger.iterations.setdefault(iteration, IterationRecord()).stages
        return stages.setdefault(name, StageRecord())

    @contextmanager
    def stage(self, name: str, iteration: int | None = None) -> Iterator[StageRecord]:
        """Mark a stage running for the ``with`` body, then done (pending again on error).

        The ledger is saved at each transition. A process killed inside the body leaves the
        stage ``running``, which every stage treats as not done (``pilco status`` shows it
        as ``interrupted`` once no process holds the run's lock). So does an error whose
        ``pending`` cannot be saved (a full disk): the body's error is raised, not the
        ledger's.
        """
        rec = self.stage_record(name, iteration)
        before = rec.model_copy()
        rec.state, rec.started, rec.finished, rec.code = "running", now(), None, __code_id__
        try:
            self.save_ledger()
        except BaseException:
            rec.state, rec.started, rec.finished = before.state, before.started, before.finished
            rec.code = before.code
            raise
        try:
            yield rec
            rec.state, rec.finished = "done", now()
            self.save_ledger()
        except BaseException:
            rec.state, rec.finished = "pending", None
            with suppress(OSError):  # e.g. the disk is still full: run.json keeps `running`
                self.save_ledger()
            raise

    # trials
    def next_trial_index(self) -> int:
        """Index of the next trial to record."""
        return max((t.index for t in self.ledger.trials), default=-1) + 1

    def add_trial(self, record: TrialRecord) -> None:
        """Record a trial whose file is already in place, and save the ledger."""
        self.ledger.trials.append(record)
        self.save_ledger()
