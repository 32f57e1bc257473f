"""The sweep ledger ``DIR/sweep.json`` and the parsing of ``pilco sweep``'s grid and seeds.

Core-free: pydantic, the standard library and :func:`pilco_cli.rundir.atomic_write_text`.

A sweep is a base config (the source config with its ``--set`` items, validated and written
as ``DIR/config.toml``), a grid (``--grid section.key=v1,v2``, or keys that change together
``--grid a.k1+b.k2=[x1, y1],[x2, y2]``: every combination of the axes' values is one grid
point) and a list of seeds. Each (grid point, seed) is one ordinary pilco
run in ``DIR/<point slug>/seed-SSS`` (:func:`run_id`), made from ``DIR/config.toml`` with the
point's values as ``--set`` items and the seed as ``--seed``; its output goes to
``DIR/<point slug>/seed-SSS.log``.

sweep.json (:class:`SweepLedger`, :data:`SWEEP_FORMAT`) lists the sweep's identity (the
base config's hashes, the ``--set`` items, the grid, the seeds) and every run with its state:
``pending`` (not started), ``running`` (started by a call; a call that was killed leaves it
so, and the next call resumes it; ``pilco sweep-report`` shows such a run ``interrupted``
while no ``pilco sweep`` holds the directory's lock), ``done`` (``pilco run`` ended with exit
0) or ``failed`` (its error line; the next call tries it again).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pilco_cli.config import parse_override, toml_value
from pilco_cli.errors import UserError
from pilco_cli.rundir import atomic_write_text, ledger_problems

__all__ = [
    "BASE_CONFIG",
    "LEDGER",
    "SWEEP_FORMAT",
    "GridAxis",
    "SweepLedger",
    "SweepRun",
    "axis_keys",
    "grid_points",
    "load_sweep",
    "parse_grid",
    "parse_seeds",
    "point_items",
    "point_slug",
    "run_id",
    "save_sweep",
    "split_values",
]

#: Format version of sweep.json.
SWEEP_FORMAT = 1
#: The ledger's file name in the sweep directory.
LEDGER = "sweep.json"
#: The base config snapshot in the sweep directory.
BASE_CONFIG = "config.toml"
#: The most seeds one sweep takes (a typo such as 0-99999 is refused, not started).
MAX_SEEDS = 10_000

State = Literal["pending", "running", "done", "failed"]


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


class GridAxis(_Record):
    """One ``--grid`` option: a config key and its values (as TOML values, else strings)."""

    key: str
    values: list[Any] = Field(min_length=1)


class SweepRun(_Record):
    """One (grid point, seed) run of the sweep.

    Attributes
    ----------
    id : str
        ``<point slug>/seed-SSS``, the run directory relative to the sweep directory.
    point : dict
        The grid point: config key → value (empty without a grid).
    seed : int
    state : {"pending", "running", "done", "failed"}
    error : str or None
        The error line of a failed run.
    attempts : int
        Times a worker started it (over all calls; a retried task counts again).
    started, finished : str or None
        UTC times of the last start and of the end.
    wall_s : float or None
        Wall time of the attempt that ended it, s.
    rc : int or None
        Exit status of that attempt's ``pilco run`` (None: it did not end with one).
    figures : dict
        Key figures of a done run (:func:`pilco_cli.stages.sweep.run_figures`): trials,
        first_success, interaction_s, solved.
    """

    id: str
    point: dict[str, Any] = {}
    seed: int = Field(ge=0)
    state: State = "pending"
    error: str | None = None
    attempts: int = Field(default=0, ge=0)
    started: str | None = None
    finished: str | None = None
    wall_s: float | None = None
    rc: int | None = None
    figures: dict[str, Any] = {}


class SweepLedger(_Record):
    """The content of sweep.json (module docstring)."""

    format_version: Literal[1] = SWEEP_FORMAT
    created: str
    config_source: str
    #: :func:`pilco_cli.config.config_hash` of the base config (CONFIG with ``--set``).
    config_hash: str
    #: :func:`pilco_cli.config.config_values_hash` of CONFIG with ``--set``: the values they
    #: set, no default in it, so that a later pilco whose changed defaults change
    #: ``config_hash`` still knows the same CONFIG and items; None in a sweep made before it
    #: was recorded.
    config_values_hash: str | None = None
    sets: list[str] = []
    grid: list[GridAxis] = []
    seeds: list[int]
    runs: list[SweepRun]

    def differences(self, other: SweepLedger) -> list[str]:
        """What makes ``other`` (a new sweep's ledger) another sweep than this one: its base
        config or its grid, as the error message names them; empty if it is this sweep with,
        perhaps, other seeds (a sweep's seeds may grow).

        The base configs are the same when their ``config_hash`` is, or, failing that (as
        under a pilco with other defaults), their ``config_values_hash`` is.
        """
        same_config = self.config_hash == other.config_hash or (
            self.config_values_hash is not None
            and self.config_values_hash == other.config_values_hash
        )
        same_grid = [a.model_dump() for a in self.grid] == [a.model_dump() for a in other.grid]
        return [
            name
            for name, same in (("config (with --set)", same_config), ("grid", same_grid))
            if not same
        ]

    def counts(self) -> dict[str, int]:
        """Runs per state."""
        out = {s: 0 for s in ("pending", "running", "done", "failed")}
        for r in self.runs:
            out[r.state] += 1
        return out


# ----------------------------------------------------------------------------- parsing


def parse_seeds(text: str) -> list[int]:
    """``0-19``, ``3``, ``0,2,5`` or ``0-4,10-12`` → the seeds, in the order given.

    Raises
    ------
    UserError
        For anything else, a reversed range, a repeated seed or more than :data:`MAX_SEEDS`.
    """
    seeds: list[int] = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if m is None:
            raise UserError(
                f"--seeds {text!r}: expected seeds as N, A-B (inclusive) or a comma-separated "
                "list of them, e.g. --seeds 0-19 or --seeds 0,3,7"
            )
        a, b = int(m[1]), int(m[2] if m[2] is not None else m[1])
        if b < a:
            raise UserError(f"--seeds {text!r}: the range {a}-{b} is reversed; write {b}-{a}")
        if len(seeds) + b - a + 1 > MAX_SEEDS:
            raise UserError(f"--seeds {text!r}: more than {MAX_SEEDS} seeds in one sweep")
        seeds.extend(range(a, b + 1))
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise UserError(f"--seeds {text!r}: seed(s) {repeated} appear more than once")
    return seeds


def split_values(raw: str) -> list[str]:
    """Split ``v1,v2,...`` at the commas outside brackets and quotes (``[0, 1],[2, 3]``)."""
    out, cur, depth, quote = [], [], 0, None
    for ch in raw:
        if quote is not None:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_grid(
    items: list[str] | tuple[str, ...], sets: list[str] | tuple[str, ...]
) -> list[GridAxis]:
    """The ``--grid`` options as axes (values parsed as ``--set``'s).

    ``section.key=v1,v2,...`` is one key and its values. ``a.k1+b.k2=[x1, y1],[x2, y2]`` is
    one *joint* axis: keys that change together (a setting made of several values), each
    value a list with one element per key; its :class:`GridAxis` key is the keys joined by
    ``+`` and its values those lists.

    Raises
    ------
    UserError
        A malformed item, an empty or repeated value, a joint value that is not a list of one
        element per key, a key given twice (or also in ``--set``), or ``run.seed`` (the seeds
        are ``--seeds``).
    """
    axes: list[GridAxis] = []
    set_keys = {".".join(parse_override(s)[0]) for s in sets}
    for item in items:
        key, sep, raw = item.partition("=")
        values = split_values(raw) if sep else []
        if not sep or not raw.strip() or any(v == "" for v in values):
            raise UserError(
                f"--grid {item!r}: expected section.key=v1,v2,... with no empty value, e.g. "
                "--grid model.propagation=moment_matching,mean (or keys that change together: "
                "--grid system.horizon+optimizer.restarts=[2.5, 0],[4.0, 1])"
            )
        keys = [k.strip() for k in key.split("+")]
        if len(keys) == 1:
            parsed = [parse_override(f"{key}={v}") for v in values]
            names = [".".join(parsed[0][0])]
            vals = [v for _, v in parsed]
        else:
            names = [".".join(parse_override(f"{k}=0")[0]) for k in keys]
            vals = []
            for v in values:
                joint = parse_override(f"{keys[0]}={v}")[1]
                if not isinstance(joint, list) or len(joint) != len(keys):
                    raise UserError(
                        f"--grid {item!r}: the value {v} must be a list of {len(keys)} values, "
                        f"one for each of {', '.join(names)} in that order"
                    )
                vals.append(joint)
        if "run.seed" in names:
            raise UserError(f"--grid {item!r}: the seeds are given by --seeds, not the grid")
        taken = set_keys | {k for a in axes for k in axis_keys(a)}
        twice = [n for n in names if n in taken or names.count(n) > 1]
        if twice:
            raise UserError(f"--grid {item!r}: {twice[0]} is also given by another --grid or --set")
        shown = [json.dumps(v, sort_keys=True) for v in vals]
        if len(set(shown)) < len(shown):
            raise UserError(f"--grid {item!r}: a value appears more than once")
        axes.append(GridAxis(key="+".join(names), values=vals))
    return axes


def axis_keys(axis: GridAxis) -> list[str]:
    """The config keys an axis sets: one, or those of a joint axis (``a.k1+b.k2``)."""
    return axis.key.split("+")


def grid_points(grid: list[GridAxis]) -> list[dict[str, Any]]:
    """Every combination of the axes' values, the first axis slowest ([{}] without a grid).

    A point maps each config key to its value; a joint axis contributes all its keys.
    """
    points = []
    for combo in itertools.product(*(a.values for a in grid)):
        point: dict[str, Any] = {}
        for axis, value in zip(grid, combo, strict=True):
            keys = axis_keys(axis)
            point.update(zip(keys, value, strict=True) if len(keys) > 1 else {keys[0]: value})
        points.append(point)
    return points


def point_items(point: dict[str, Any]) -> list[str]:
    """The grid point as ``--set`` items (:func:`pilco_cli.config.toml_value`: strings quoted,
    so they stay strings; lists of inline tables, such as ``safety.random_feedback``, stay
    tables)."""
    return [f"{k}={toml_value(v)}" for k, v in point.items()]


def _slug_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "-".join(_slug_value(v) for v in value)
    return str(value)


def point_slug(point: dict[str, Any]) -> str:
    """A readable, stable directory name of a grid point.

    ``key-value`` per axis (the key's last part, e.g. ``propagation-mean_horizon-2.5``),
    joined by ``_``, characters other than letters, digits, ``.``, ``+`` and ``-`` replaced
    by ``-``; ``base`` without a grid. When replacing changed a value (or the name would be
    long), a short hash of the point is appended so distinct points keep distinct names.
    """
    if not point:
        return "base"
    raw = "_".join(f"{k.rsplit('.', 1)[-1]}-{_slug_value(v)}" for k, v in point.items())
    slug = re.sub(r"[^A-Za-z0-9.+\-_]", "-", raw)
    if slug != raw or len(slug) > 80 or slug.startswith("."):
        digest = hashlib.sha256(json.dumps(point, sort_keys=True).encode()).hexdigest()[:8]
        slug = f"{slug[:70].lstrip('.')}-{digest}"
    return slug


def run_id(point: dict[str, Any], seed: int) -> str:
    """``<point slug>/seed-SSS``: the run directory relative to the sweep directory."""
    return f"{point_slug(point)}/seed-{seed:03d}"


# ----------------------------------------------------------------------------- the file


def load_sweep(directory: str | Path) -> SweepLedger:
    """Read and validate ``DIR/sweep.json``.

    Raises
    ------
    UserError
        Missing (not a sweep directory), not JSON, or not a valid ledger (each problem named).
    """
    path = Path(directory) / LEDGER
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(
            f"{directory} is not a sweep directory (no {LEDGER}); start one with `pilco sweep "
            "CONFIG --seeds 0-19 --out DIR`"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read {path}: {e}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(
            f"{path} is damaged (not JSON: {e}); delete it and start the sweep again with the "
            "same CONFIG, --grid and --seeds (finished runs are kept and skipped)"
        ) from None
    try:
        return SweepLedger.model_validate(data)
    except ValidationError as e:
        raise UserError(
            f"{path} is not a valid sweep ledger ({ledger_problems(e)}); delete it and start "
            "the sweep again with the same CONFIG, --grid and --seeds (finished runs are kept "
            "and skipped)"
        ) from None


def save_sweep(directory: str | Path, ledger: SweepLedger) -> None:
    """Write ``DIR/sweep.json`` atomically."""
    text = json.dumps(ledger.model_dump(mode="json"), indent=2, allow_nan=False) + "\n"
    atomic_write_text(Path(directory) / LEDGER, text)
