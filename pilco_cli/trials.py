"""Trials as MCAP files: one file per trial, readable by any MCAP tool.

Format (version 1)
------------------
* One channel, topic ``/pilco/step``, message encoding ``json``, with the registered
  ``jsonschema`` schema ``pilco.TrialStep`` (:func:`step_schema`). The schema names every state
  and control dimension (``prefixItems`` titles); the channel metadata repeats the names as
  JSON lists under ``state_names`` and ``control_names``.
* One message per time step k = 0..T: ``{"t": seconds since the trial start, "state": [D
  numbers], "control": [F numbers]}``; ``control`` is the control applied from ``t[k]`` to
  ``t[k+1]``, so the final message (the final state) has no ``control``. Message log and
  publish times are ``t`` in nanoseconds; the sequence number is k.
* One metadata record ``pilco`` (all values strings; lists and numbers JSON-encoded):
  ``format_version``, ``scenario``, ``dt`` (s), ``seed``, ``source`` (``random``, ``policy``
  or ``imported``), ``iteration`` (the policy's iteration, empty otherwise), ``pilco_version``,
  ``state_names``, ``control_names``, ``u_max``, ``steps`` (T).
* zstd-compressed chunks of about 1 KiB, so a crash while writing loses little; the file is
  written under a temporary name and renamed when complete; NaN and infinity are refused.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pilco_cli import __version__
from pilco_cli.errors import UserError
from pilco_cli.rundir import atomic_open

__all__ = [
    "FORMAT_VERSION",
    "METADATA_NAME",
    "SCHEMA_NAME",
    "TOPIC",
    "Trial",
    "TrialInfo",
    "read_trial",
    "step_schema",
    "write_trial",
]

FORMAT_VERSION = 1
TOPIC = "/pilco/step"
SCHEMA_NAME = "pilco.TrialStep"
METADATA_NAME = "pilco"
#: Chunk size in bytes: small, so that a crash before ``finish()`` loses only the last chunk.
CHUNK_SIZE = 1024


@dataclass(frozen=True)
class TrialInfo:
    """What a trial is, stored in its ``pilco`` metadata record.

    Attributes
    ----------
    scenario : str
        The system (``"cartpole"``, or a python system's ``package.module:Class``).
    dt : float
        Control period, s.
    seed : int
        The run seed the trial's generators were derived from.
    source : {"random", "policy", "imported"}
    state_names, control_names : tuple of str
        Names of the D state and F control dimensions.
    u_max : tuple of float
        Control bounds (F,): every control lies in ``[-u_max, u_max]``.
    iteration : int or None
        The policy's iteration for ``source = "policy"``.
    pilco_version : str
        Version of the package that wrote the file.
    """

    scenario: str
    dt: float
    seed: int
    source: Literal["random", "policy", "imported"]
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    u_max: tuple[float, ...]
    iteration: int | None = None
    pilco_version: str = field(default=__version__)


@dataclass(frozen=True)
class Trial:
    """One trial as arrays.

    Attributes
    ----------
    states : ndarray of shape (T+1, D)
    controls : ndarray of shape (T, F)
        ``controls[k]`` is applied from ``t[k]`` to ``t[k+1]``.
    t : ndarray of shape (T+1,)
        Time since the trial start, s.
    info : TrialInfo
    """

    states: np.ndarray
    controls: np.ndarray
    t: np.ndarray
    info: TrialInfo

    @property
    def steps(self) -> int:
        """Number of control steps T."""
        return self.controls.shape[0]


def step_schema(state_names: tuple[str, ...], control_names: tuple[str, ...]) -> dict:
    """The JSON schema of one ``/pilco/step`` message, naming every dimension."""

    def vector(names: tuple[str, ...], what: str) -> dict:
        return {
            "type": "array",
            "description": f"{what}: [{', '.join(names)}]",
            "prefixItems": [{"title": n, "type": "number"} for n in names],
            "items": False,
            "minItems": len(names),
            "maxItems": len(names),
        }

    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_NAME,
        "description": "one time step of a PILCO trial; the final step has no control",
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "time since the trial start, s"},
            "state": vector(state_names, "measured state"),
            "control": vector(control_names, "control held from t to t + dt"),
        },
        "required": ["t", "state"],
        "additionalProperties": False,
    }


def _check_finite(path: Path, name: str, a: np.ndarray, dims: tuple[str, ...]) -> None:
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        k, i = bad[0]
        raise UserError(
            f"refusing to write {path}: {name}[{k}] has a non-finite {dims[i]} = {a[k, i]} "
            f"({len(bad)} non-finite values in all); the system or policy produced NaN or "
            "infinity, check it before recording"
        )


def write_trial(
    path: str | Path,
    states: np.ndarray,
    controls: np.ndarray,
    info: TrialInfo,
    t: np.ndarray | None = None,
) -> None:
    """Write one trial as an MCAP file, atomically.

    Parameters
    ----------
    path : path-like
    states : ndarray of shape (T+1, D)
    controls : ndarray of shape (T, F)
    info : TrialInfo
    t : ndarray of shape (T+1,), optional
        Time stamps, s (default ``k * info.dt``); non-negative and increasing.

    Steps
    -----
    1. Check shapes, names and that every number is finite.
    2. Register the schema and channel, write one message per step, then the metadata.
    3. Finish the file under a temporary name and rename it into place.

    Raises
    ------
    UserError
        If a value is NaN or infinite (nothing is written).
    """
    path = Path(path)
    # 1) shapes and finiteness
    states = np.asarray(states, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    T = controls.shape[0]
    D, F = len(info.state_names), len(info.control_names)
    t = info.dt * np.arange(T + 1) if t is None else np.asarray(t, dtype=np.float64)
    if states.shape != (T + 1, D) or controls.shape != (T, F) or t.shape != (T + 1,) or T < 1:
        raise ValueError(
            f"expected states (T+1, {D}), controls (T, {F}), t (T+1,) with T >= 1; got "
            f"{states.shape}, {controls.shape}, {t.shape}"
        )
    _check_finite(path, "states", states, info.state_names)
    _check_finite(path, "controls", controls, info.control_names)
    _check_finite(path, "t", t[:, None], ("time",))
    if t[0] < 0 or np.any(np.diff(t) <= 0):
        raise ValueError("time stamps must be non-negative and increasing")

    # 2) + 3) write under a temporary name, rename when finished
    with atomic_open(path) as f:
        writer = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"pilco {info.pilco_version}")
        schema = json.dumps(step_schema(info.state_names, info.control_names))
        schema_id = writer.register_schema(SCHEMA_NAME, "jsonschema", schema.encode("utf-8"))
        channel_id = writer.register_channel(
            TOPIC,
            "json",
            schema_id,
            metadata={
                "state_names": json.dumps(list(info.state_names)),
                "control_names": json.dumps(list(info.control_names)),
            },
        )
        for k in range(T + 1):
            msg = {"t": float(t[k]), "state": states[k].tolist()}
            if k < T:
                msg["control"] = controls[k].tolist()
            ns = round(t[k] * 1e9)
            writer.add_message(
                channel_id,
                log_time=ns,
                publish_time=ns,
                data=json.dumps(msg, allow_nan=False).encode("utf-8"),
                sequence=k,
            )
        writer.add_metadata(
            METADATA_NAME,
            {
                "format_version": str(FORMAT_VERSION),
                "scenario": info.scenario,
                "dt": repr(float(info.dt)),
                "seed": str(info.seed),
                "source": info.source,
                "iteration": "" if info.iteration is None else str(info.iteration),
                "pilco_version": info.pilco_version,
                "state_names": json.dumps(list(info.state_names)),
                "control_names": json.dumps(list(info.control_names)),
                "u_max": json.dumps([float(u) for u in info.u_max], allow_nan=False),
                "steps": str(T),
            },
        )
        writer.finish()


class _BadTrial(Exception):
    """A readable MCAP file that is not a valid pilco trial (internal to :func:`read_trial`)."""


def _raw_records(path: Path) -> tuple[dict[str, dict[str, str]], list, dict[int, tuple]]:
    """Metadata records, (channel id, message) pairs and {channel id: (channel, schema)}."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise _BadTrial("the file has no summary section (it was not finished)")
        channels = {
            cid: (ch, summary.schemas.get(ch.schema_id)) for cid, ch in summary.channels.items()
        }
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages = [(ch.id, msg) for _, ch, msg in reader.iter_messages()]
    return meta, messages, channels


def _parse_info(meta: dict[str, dict[str, str]]) -> TrialInfo:
    if METADATA_NAME not in meta:
        raise _BadTrial(f"no '{METADATA_NAME}' metadata record (not a pilco trial)")
    m = meta[METADATA_NAME]
    if m.get("format_version") != str(FORMAT_VERSION):
        raise _BadTrial(
            f"trial format version {m.get('format_version')!r}, this pilco reads {FORMAT_VERSION}"
        )
    try:
        iteration = m.get("iteration", "")
        return TrialInfo(
            scenario=m["scenario"],
            dt=float(m["dt"]),
            seed=int(m["seed"]),
            source=m["source"],
            state_names=tuple(json.loads(m["state_names"])),
            control_names=tuple(json.loads(m["control_names"])),
            u_max=tuple(float(u) for u in json.loads(m["u_max"])),
            iteration=int(iteration) if iteration else None,
            pilco_version=m["pilco_version"],
        )
    except (KeyError, ValueError, TypeError) as e:
        raise _BadTrial(f"bad '{METADATA_NAME}' metadata record ({type(e).__name__}: {e})") from e


def _vector(msg: dict, key: str, n: int, k: int) -> list[float]:
    v = msg.get(key)
    if (
        not isinstance(v, list)
        or len(v) != n
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    ):
        raise _BadTrial(f"message {k}: '{key}' must be a list of {n} numbers, got {v!r:.80}")
    return v


def read_trial(path: str | Path) -> Trial:
    """Read a trial written by :func:`write_trial` (or any file in the same format).

    Steps
    -----
    1. Read the MCAP records (any failure of the MCAP reader means truncated or corrupt).
    2. Check the metadata record, the channel's schema and encoding.
    3. Decode and check every message; assemble the arrays.

    Returns
    -------
    Trial
        states of shape (T+1, D), controls of shape (T, F), t of shape (T+1,).

    Raises
    ------
    UserError
        One paragraph naming the file, if it is missing, truncated, corrupt or of another
        schema.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"trial file {path} not found; {_remedy(path)}")
    # 1) records; a damaged file can make the MCAP parser fail in many ways (McapError,
    # struct.error, zstd errors, ...), all of which mean the same thing here
    try:
        meta, messages, channels = _raw_records(path)
    except _BadTrial as e:
        raise UserError(_damaged(path, str(e))) from None
    except Exception as e:  # noqa: BLE001 - see above
        raise UserError(_damaged(path, f"{type(e).__name__}: {e}")) from None
    try:
        # 2) metadata, schema, encoding
        info = _parse_info(meta)
        step_channels = [cid for cid, (ch, _) in channels.items() if ch.topic == TOPIC]
        if len(step_channels) != 1:
            raise _BadTrial(f"expected one '{TOPIC}' channel, found {len(step_channels)}")
        ch, schema = channels[step_channels[0]]
        if (
            ch.message_encoding != "json"
            or schema is None
            or schema.name != SCHEMA_NAME
            or (schema.encoding != "jsonschema")
        ):
            got = "none" if schema is None else f"{schema.name!r} ({schema.encoding})"
            raise _BadTrial(
                f"channel '{TOPIC}' has encoding {ch.message_encoding!r} and schema {got}; "
                f"expected 'json' with the jsonschema '{SCHEMA_NAME}'"
            )
        # 3) messages
        steps = [json.loads(msg.data) for cid, msg in messages if cid == ch.id]
        D, F = len(info.state_names), len(info.control_names)
        T = len(steps) - 1
        if T < 1 or str(T) != meta[METADATA_NAME].get("steps"):
            raise _BadTrial(
                f"{len(steps)} step messages, but the metadata says "
                f"{meta[METADATA_NAME].get('steps')} steps (+ 1 final state)"
            )
        for k, msg in enumerate(steps):
            if not isinstance(msg, dict) or not isinstance(msg.get("t"), int | float):
                raise _BadTrial(f"message {k} has no number 't'")
            if ("control" in msg) != (k < T):
                raise _BadTrial(
                    f"message {k} {'lacks' if k < T else 'has'} a control (only the final "
                    "state has none)"
                )
        states = np.array([_vector(m, "state", D, k) for k, m in enumerate(steps)], dtype=float)
        controls = np.array(
            [_vector(m, "control", F, k) for k, m in enumerate(steps[:-1])], dtype=float
        ).reshape(T, F)
        t = np.array([m["t"] for m in steps], dtype=float)
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(controls))):
            raise _BadTrial("non-finite values in the states or controls")
        if np.any(np.diff(t) <= 0):
            raise _BadTrial("time stamps are not increasing")
    except (_BadTrial, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path} is not a valid pilco trial: {e}; {_remedy(path)}") from None
    return Trial(states=states, controls=controls, t=t, info=info)


def _remedy(path: Path) -> str:
    """How to get a lost or damaged trial back: ``pilco repair`` for a run's trial file."""
    if path.parent.name == "trials":
        return (
            f"`pilco repair {path.parent.parent}` re-creates it if it is a random or policy "
            "trial of a simulated system, else restore it from a copy (`pilco status` says "
            "which)"
        )
    return "restore it from a copy or record it again"


def _damaged(path: Path, reason: str) -> str:
    return (
        f"{path} cannot be read as an MCAP trial: it is truncated or corrupt ({reason}); it "
        f"was probably cut short by a crash or an incomplete copy; {_remedy(path)}"
    )
