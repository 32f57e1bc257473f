"""The sweep report: ``DIR/report.html``, ``DIR/solved_curve.png`` and ``DIR/summary.json``.

Built from the sweep directory alone (sweep.json and the runs' directories), in the style of
the run report (:mod:`pilco_cli.report`: matplotlib's Agg renderer through
:class:`~matplotlib.figure.Figure`, one self-contained page with the PNG embedded, inline CSS,
no scripts).

Contents
--------
Per grid point: the runs done and failed, the success rate (the done runs with a successful
trial, over the done runs: a sweep still under way, or with failed runs, is judged on the runs
that finished; the runs not done are counted beside it), the interaction time to the first
success over the successful runs (median, quartiles, best, worst), how many runs met the
stopping rule (``solved``: the last ``loop.success.consecutive`` trials succeeded), the wall
time (median per run, and to the first success) and the stage time (the summed durations of
a run's stages, :func:`pilco_cli.runsummary.stage_seconds`: unlike the wall time of the call
that finished it, it counts a run resumed across calls whole). The curve the PILCO papers show: the
fraction of a grid point's done runs that had a successful trial against the total
interaction time, one line per grid point. A table per grid point with one row per seed
(:func:`pilco_cli.runsummary.summarise_run`). With ``long_s`` > 0 the final policies also
run longer trials on the system (off by default: the report then only reads files). With
baselines (the ``--json`` files of ``benchmarks/model_free.py``, :class:`Baseline`): per
baseline the same figures over its seeds, the ratio of its median interaction time to each
grid point's, and its line on the curve (then drawn on a logarithmic time axis).

summary.json (:data:`SUMMARY_VERSION`): ``sweep`` (path, config source and hash, ``--set``
items, grid, seeds, runs per state (``interrupted``: a run sweep.json marks ``running`` while
no ``pilco sweep`` holds the directory's lock, left so by a call that was killed; the next
``pilco sweep DIR`` resumes it), ``code``: the runs made by each version of pilco's code,
:data:`pilco_cli.__code_id__`, the page warning when there are several), ``points`` (the
figures above and the curve's steps), ``runs`` (one row per run), ``baselines`` (one entry
per baseline file), ``images``. NaN is written as null.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pilco_cli.config import load_config
from pilco_cli.errors import UserError
from pilco_cli.lock import lock_holder
from pilco_cli.report import _CSS, _num, _png, _table
from pilco_cli.rundir import atomic_write_bytes, atomic_write_text, now
from pilco_cli.runsummary import summarise_run
from pilco_cli.sweep import BASE_CONFIG, load_sweep, point_items
from pilco_cli.systems import scenario_name

__all__ = [
    "BASELINE_FORMAT",
    "CURVE_PNG",
    "Baseline",
    "code_warning",
    "interrupted_note",
    "load_baseline",
    "SUMMARY_VERSION",
    "SweepReport",
    "render_html",
    "solved_curve_png",
    "summarize_sweep",
    "write_sweep_report",
]

#: Format version of the sweep's summary.json.
SUMMARY_VERSION = 1
#: The curve's file in the sweep directory.
CURVE_PNG = "solved_curve.png"
#: The ``format`` of a baseline file (``benchmarks/model_free.py --json``).
BASELINE_FORMAT = "pilco-model-free-baseline"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BaselineSeed(_Strict):
    """One seed of a baseline: the steps and interaction time to the first evaluation that
    counted as solved (None: not within the budget), the wall time, every evaluation as
    (steps, successes)."""

    seed: int = Field(ge=0)
    steps: int | None = Field(ge=1)
    interaction_s: float | None = Field(ge=0.0)
    wall_s: float = Field(ge=0.0)
    evals: list[tuple[int, int]]


class Baseline(_Strict):
    """A model-free baseline's results (``benchmarks/model_free.py --json``)."""

    format: str
    format_version: int
    method: str
    config: str
    overrides: list[str]
    system: str
    dt: float = Field(gt=0.0)
    horizon: float = Field(gt=0.0)
    max_steps: int = Field(ge=1)
    eval_every: int = Field(ge=1)
    eval_episodes: int = Field(ge=1)
    need: int = Field(ge=1)
    seeds: list[BaselineSeed] = Field(min_length=1)


def load_baseline(path: str | Path, sweep_dir: str | Path) -> Baseline:
    """Read and check a baseline file against the sweep in ``sweep_dir``.

    Raises
    ------
    UserError
        The file is missing, not JSON, not a baseline file of a known version, or of another
        system or control period than the sweep's base config.
    """
    path = Path(path)
    fix = "give the --json file of benchmarks/model_free.py"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"--baseline {path}: no such file; {fix}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"--baseline {path}: cannot be read as JSON ({e}); {fix}") from None
    if not isinstance(doc, dict) or doc.get("format") != BASELINE_FORMAT:
        raise UserError(f"--baseline {path}: not a model-free baseline file; {fix}")
    if doc.get("format_version") != 1:
        raise UserError(
            f"--baseline {path}: format version {doc.get('format_version')!r}, this pilco reads "
            "version 1; write it again with this pilco's benchmarks/model_free.py"
        )
    try:
        baseline = Baseline.model_validate(doc)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(map(str, err["loc"]))
        raise UserError(f"--baseline {path}: {where}: {err['msg']}; {fix}") from None
    config = load_config(Path(sweep_dir) / BASE_CONFIG)
    mine = (scenario_name(config), config.system.dt)
    if (baseline.system, baseline.dt) != mine:
        raise UserError(
            f"--baseline {path}: its system {baseline.system} (dt {baseline.dt:g} s) is not the "
            f"sweep's {mine[0]} (dt {mine[1]:g} s); compare a baseline of the same system"
        )
    return baseline


@dataclass(frozen=True)
class SweepReport:
    """What :func:`write_sweep_report` wrote: the files (report.html last) and the summary."""

    files: list[Path]
    summary: dict[str, Any]


def _stats(values: list[float]) -> dict[str, float | None]:
    """Median, quartiles (linear interpolation), best and worst; None without values."""
    if not values:
        return {k: None for k in ("median", "q1", "q3", "best", "worst")}
    q1, med, q3 = np.percentile(values, [25, 50, 75])
    return {
        "median": float(med),
        "q1": float(q1),
        "q3": float(q3),
        "best": float(min(values)),
        "worst": float(max(values)),
    }


def _curve(interaction_s: list[float], runs: int) -> dict[str, list[float]]:
    """The steps of the solved curve: after the k-th sorted time, (k + 1) / runs solved
    (``runs``: the runs the fraction is of, the done ones for a grid point)."""
    return {
        "interaction_s": interaction_s,
        "fraction_solved": [(k + 1) / runs for k in range(len(interaction_s))],
    }


def _code_runs(rows: list[dict[str, Any]]) -> dict[str, list[str]]:
    """``{code id: the runs whose stages it made}`` over the sweep's runs (a run resumed by
    other code is under each id); more than one id: the runs were not all made by one code."""
    out: dict[str, list[str]] = {}
    for row in rows:
        for code in row.get("code", []):
            out.setdefault(code, []).append(row["id"])
    return dict(sorted(out.items()))


def code_warning(summary: dict[str, Any]) -> str | None:
    """One sentence when the sweep's runs were made by more than one version of pilco's code
    (``summary["sweep"]["code"]``), naming how many runs each made; else None."""
    code = summary["sweep"]["code"]
    if len(code) < 2:
        return None
    each = "; ".join(f"{k}: {len(v)} run(s), the first {v[0]}" for k, v in code.items())
    return (
        f"the runs were made by {len(code)} versions of pilco's code ({each}); figures of "
        "different code need not be comparable: `pilco status RUN` shows each stage's code"
    )


def interrupted_note(summary: dict[str, Any]) -> str | None:
    """The note on the ``interrupted`` runs of a summary (:func:`summarize_sweep`), or None."""
    n = summary["sweep"]["counts"]["interrupted"]
    if not n:
        return None
    path = summary["sweep"]["path"]
    return (
        f"{n} run(s) that sweep.json marks running have no `pilco sweep` behind them (the "
        f"call that ran them was killed); `pilco sweep {path}` resumes them"
    )


def summarize_sweep(
    directory: str | Path,
    *,
    long_s: float = 0.0,
    draws: int = 0,
    baselines: list[str | Path] | tuple[str | Path, ...] = (),
) -> dict:
    """Every figure of the sweep report, as the summary.json document (module docstring).

    Steps
    -----
    1. Read sweep.json; every run with a run.json is summarised
       (:func:`pilco_cli.runsummary.summarise_run`), the others keep their state alone; a
       ``running`` run is ``interrupted`` when no process holds the sweep directory's lock
       (:func:`pilco_cli.lock.lock_holder`).
    2. Per grid point: counts, success rate, interaction and wall-time statistics, the curve.
    3. Per baseline file (:func:`load_baseline`): the same statistics over its seeds, the
       curve, and its median interaction over each grid point's.

    Raises
    ------
    UserError
        Not a sweep directory, a damaged sweep.json, or no run has started yet.
    """
    path = Path(directory)
    # 1) runs (the baseline files are checked first: a bad one is an error before any work)
    ledger = load_sweep(path)
    loaded = [(Path(b), load_baseline(b, path)) for b in baselines]
    live = lock_holder(path) is not None  # a `pilco sweep` holds the directory while it runs
    rows = []
    for r in ledger.runs:
        row: dict[str, Any] = {
            "id": r.id,
            "point": point_items(r.point),
            "slug": r.id.split("/")[0],
            "seed": r.seed,
            "state": "interrupted" if r.state == "running" and not live else r.state,
            "error": r.error,
            "attempts": r.attempts,
            "wall_s": _num(r.wall_s),
        }
        if (path / r.id / "run.json").is_file():
            figures = summarise_run(path / r.id, r.seed, long_s, draws)
            row.update({k: _num(v) if isinstance(v, float) else v for k, v in figures.items()})
        rows.append(row)
    if not any("trials" in row for row in rows):
        raise UserError(
            f"{path}: no run of the sweep has started yet; run `pilco sweep {path}` first"
        )
    # 2) grid points
    points = []
    for slug in dict.fromkeys(row["slug"] for row in rows):
        mine = [row for row in rows if row["slug"] == slug]
        done = [row for row in mine if row["state"] == "done"]
        inter = sorted(row["interaction_s"] for row in done if row.get("interaction_s") is not None)
        n = len(mine)
        finished = len(done)
        points.append(
            {
                "slug": slug,
                "point": mine[0]["point"],
                "runs": n,
                "done": len(done),
                "failed": sum(row["state"] == "failed" for row in mine),
                "not_done": n - finished,
                "successes": len(inter),
                "success_rate": len(inter) / finished if finished else None,
                "interaction_s": _stats(inter),
                "solved": sum(bool(row.get("solved")) for row in done),
                "wall_s_median": _stats([row["wall_s"] for row in done if row["wall_s"]])["median"],
                "stage_s_median": _stats(
                    [row["stage_s"] for row in done if row.get("stage_s") is not None]
                )["median"],
                "wall_first_s_median": _stats(
                    [row["wall_first_s"] for row in done if row.get("wall_first_s") is not None]
                )["median"],
                "curve": _curve(inter, finished),
            }
        )
    # 3) baselines
    base_rows = []
    for file, b in loaded:
        inter = sorted(x.interaction_s for x in b.seeds if x.interaction_s is not None)
        n = len(b.seeds)
        med = _stats(inter)["median"]
        base_rows.append(
            {
                "file": str(file),
                "method": b.method,
                "config": b.config,
                "overrides": b.overrides,
                "horizon": b.horizon,
                "max_steps": b.max_steps,
                "budget_s": b.max_steps * b.dt,
                "eval_every": b.eval_every,
                "eval_episodes": b.eval_episodes,
                "need": b.need,
                "seeds": [x.seed for x in b.seeds],
                "runs": n,
                "successes": len(inter),
                "success_rate": len(inter) / n,
                "interaction_s": _stats(inter),
                "wall_s_median": _stats([x.wall_s for x in b.seeds])["median"],
                "ratio_to_points": {
                    p["slug"]: (
                        None
                        if med is None or not p["interaction_s"]["median"]
                        else med / p["interaction_s"]["median"]
                    )
                    for p in points
                },
                "curve": _curve(inter, n),
            }
        )
    return {
        "format_version": SUMMARY_VERSION,
        "generated": now(),
        "sweep": {
            "path": str(path),
            "config_source": ledger.config_source,
            "config_hash": ledger.config_hash,
            "sets": ledger.sets,
            "grid": [a.model_dump() for a in ledger.grid],
            "seeds": ledger.seeds,
            "counts": {
                s: sum(row["state"] == s for row in rows)
                for s in ("pending", "running", "interrupted", "done", "failed")
            },
            "code": _code_runs(rows),
            "long_s": long_s,
            "long_draws": draws,
        },
        "points": points,
        "runs": rows,
        "baselines": base_rows,
        "images": {"solved_curve": CURVE_PNG},
    }


def solved_curve_png(summary: dict[str, Any]) -> bytes:
    """Fraction of each grid point's done runs with a successful trial against interaction time;
    with baselines, their fraction of seeds solved too (dashed), on a logarithmic time axis
    from the first control period."""
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.add_subplot()
    baselines = summary.get("baselines", [])
    totals = [r.get("total_interaction_s") or 0.0 for r in summary["runs"]]
    for b in baselines:  # a seed not solved ran its whole budget
        solved_all = b["successes"] == b["runs"]
        totals.append(1.5 * b["curve"]["interaction_s"][-1] if solved_all else b["budget_s"])
    x_end = max([*totals, 1.0])
    x0 = 0.0
    if baselines:  # seconds to thousands of seconds: a log axis from below the first success
        firsts = [x for p in summary["points"] for x in p["curve"]["interaction_s"] if x > 0]
        firsts += [x for b in baselines for x in b["curve"]["interaction_s"] if x > 0]
        x0 = min([*firsts, x_end]) / 2.0
    for p in summary["points"]:
        xs = [x0, *p["curve"]["interaction_s"], x_end]
        ys = [0.0, *p["curve"]["fraction_solved"]]
        ys.append(ys[-1])
        label = f"{p['slug']} ({p['successes']}/{p['done']}"
        label += f", {p['not_done']} not done)" if p["not_done"] else ")"
        ax.step(xs, ys, where="post", lw=2, label=label)
    for b in baselines:
        xs = [x0, *b["curve"]["interaction_s"], x_end]
        ys = [0.0, *b["curve"]["fraction_solved"]]
        ys.append(ys[-1])
        label = f"{b['method']} ({b['successes']}/{b['runs']})"
        ax.step(xs, ys, where="post", lw=2, ls="--", label=label)
    if baselines:
        ax.set_xscale("log")
    ax.set_xlim(x0, x_end)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("total interaction time, s (random trials included)")
    ax.set_ylabel("fraction of done runs with a successful trial")
    ax.set_title("runs solved against interaction time")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _png(fig)


def _seconds(v: Any) -> Any:
    return None if v is None else float(v)


def render_html(summary: dict[str, Any], images: dict[str, bytes]) -> str:
    """The self-contained report page (the PNGs by name, every name in ``summary["images"]``)."""
    s, e = summary["sweep"], html.escape
    c = s["counts"]
    grid = "; ".join(f"{a['key']} ∈ {a['values']}" for a in s["grid"]) or "none"
    parts = [
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n',
        f"<title>pilco sweep report: {e(Path(s['path']).name)}</title>\n",
        f"<style>{_CSS}</style>\n</head>\n<body>\n",
        f"<h1>pilco sweep report: {e(s['path'])}</h1>\n",
        f"<p>config <code>{e(s['config_source'])}</code> (sha256 <code>"
        f"{e(s['config_hash'][:12])}</code>), --set {e(', '.join(s['sets']) or 'none')}<br>",
        f"grid: {e(grid)}; seeds {e(', '.join(map(str, s['seeds'])))}<br>",
        f"runs: {c['done']} done, {c['failed']} failed, {c['running']} running, "
        f"{c['interrupted']} interrupted, {c['pending']} pending; report generated "
        f"{e(summary['generated'])}</p>\n",
        *([f"<p><b>Warning</b>: {e(w)}.</p>\n"] if (w := code_warning(summary)) else []),
        *([f"<p><b>Note</b>: {e(n)}.</p>\n"] if (n := interrupted_note(summary)) else []),
        "<h2>Grid points</h2>\n",
    ]
    header = ["grid point", "runs", "done", "failed", "success rate", "median s", "q1 s", "q3 s"]
    header += ["best s", "worst s", "solved", "median wall s", "median stage s"]
    header += ["median wall to success s"]
    rows = []
    for p in summary["points"]:
        st = p["interaction_s"]
        rate = None if p["success_rate"] is None else f"{p['successes']}/{p['done']}"
        rows.append(
            [p["slug"], p["runs"], p["done"], p["failed"], rate]
            + [_seconds(st[k]) for k in ("median", "q1", "q3", "best", "worst")]
            + [f"{p['solved']}/{p['done']}", p["wall_s_median"], p["stage_s_median"]]
            + [p["wall_first_s_median"]]
        )
    parts.append(_table(header, rows))
    parts.append(
        "<p>Success rate and solved: of the done runs (a run still pending, running or failed "
        "is in the runs column but not in these). Interaction time to the first successful "
        "trial, over the runs that had one (random trials included); solved: the run met its "
        "stopping rule (its last trials in a row succeeded). Wall s: the <code>pilco "
        "sweep</code> call that finished the run (a run resumed across calls counts its last "
        "call); stage s: the summed durations of the "
        "run's stages from its run.json, over every call that ran it.</p>\n"
    )
    if summary.get("baselines"):
        parts.append("<h2>Model-free baselines</h2>\n")
        header = ["method", "file", "episode s", "seeds", "solved", "median s", "best s"]
        header += ["worst s", "median wall s"]
        header += [f"median ÷ {p['slug']}" for p in summary["points"]]
        rows = []
        for b in summary["baselines"]:
            st = b["interaction_s"]
            ratios = [b["ratio_to_points"][p["slug"]] for p in summary["points"]]
            rows.append(
                [b["method"], Path(b["file"]).name, b["horizon"], b["runs"]]
                + [f"{b['successes']}/{b['runs']}"]
                + [_seconds(st[k]) for k in ("median", "best", "worst")]
                + [b["wall_s_median"]]
                + [None if r is None else f"{r:.3g}×" for r in ratios]
            )
        parts.append(_table(header, rows))
        parts.append(
            "<p>A baseline seed is solved at the first evaluation (every <i>eval_every</i> "
            "steps, <i>eval_episodes</i> episodes of its deterministic policy) in which at least "
            "<i>need</i> episodes succeed by the sweep's success criterion; its interaction "
            "time is the training steps until then times dt (evaluation episodes not counted). "
            "The last columns: its median over each grid point's median.</p>\n"
        )
    parts.append("<h2>Runs solved against interaction time</h2>\n")
    data = base64.b64encode(images[summary["images"]["solved_curve"]]).decode("ascii")
    parts.append(
        '<p><img alt="fraction of runs solved against interaction time" '
        f'src="data:image/png;base64,{data}"></p>\n'
    )
    long_s = s["long_s"]
    header = ["seed", "state", "trials", "1st success", "interaction s", "last ok", "solved"]
    keys = ["seed", "state", "trials", "first_success", "interaction_s", "last_success", "solved"]
    if long_s:
        header += [f"{long_s:g} s ok", f"{long_s:g} s robust"]
        keys += ["long_success", "long_robust"]
    header += ["J/cost", "failed trials", "predicted ok", "wall s", "stage s"]
    header += ["wall to success s", "attempts", "error"]
    keys += ["bias", "failed", "false_ok", "wall_s", "stage_s", "wall_first_s", "attempts"]
    keys += ["error"]
    for p in summary["points"]:
        parts.append(f"<h2>Per seed: {e(p['slug'])}</h2>\n")
        parts.append(f"<p>{e(', '.join(p['point']) or 'the base config')}</p>\n")
        mine = [r for r in summary["runs"] if r["slug"] == p["slug"]]
        parts.append(_table(header, [[r.get(k) for k in keys] for r in mine]))
    parts.append("</body>\n</html>\n")
    return "".join(parts)


def write_sweep_report(
    directory: str | Path,
    *,
    long_s: float = 0.0,
    draws: int = 0,
    baselines: list[str | Path] | tuple[str | Path, ...] = (),
) -> SweepReport:
    """Write the sweep's report into the sweep directory (module docstring).

    Steps
    -----
    1. Summarize the sweep (:func:`summarize_sweep`).
    2. Draw the curve; render the page.
    3. Write the PNG, summary.json, then report.html, each atomically.
    """
    path = Path(directory)
    # 1) summary
    summary = summarize_sweep(path, long_s=long_s, draws=draws, baselines=baselines)
    # 2) figure and page
    images = {CURVE_PNG: solved_curve_png(summary)}
    page = render_html(summary, images)
    # 3) files
    atomic_write_bytes(path / CURVE_PNG, images[CURVE_PNG])
    text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
    atomic_write_text(path / "summary.json", text)
    atomic_write_text(path / "report.html", page)
    files = [path / CURVE_PNG, path / "summary.json", path / "report.html"]
    return SweepReport(files, summary)
