"""Safety benchmark (issue 17): PILCO against SafePILCO against SafePILCO + guard on a track.

A thin wrapper over `pilco sweep` (as ``benchmarks/data_efficiency.py``) of
``configs/cartpole_track.toml`` with one joint grid axis, the arm (:data:`ARMS`):

* ``unconstrained``: ``safety.enforce = false``, guard off, and plain PILCO's exploration
  (4 random trials of pure random controls, no ``safety.random_feedback``; an end-stopped
  one lasts about 10 steps, so 4 give about the 40 transitions of one full trial): plain
  PILCO, whose trials the track still end-stops (a real track has its end-stops whatever the
  controller);
* ``safepilco``: the config's safety term, ξ raises, fallback and random exploration, guard
  off;
* ``safepilco+guard``: the config as shipped (the online guard too).

Per run it prints: the learned trials (random trials excluded), how many of them hit the
track (end-stopped: ``violation_step`` > 0; a start outside the box is flagged with step 0
and not counted), how many were guarded and how many explored with random controls (an
unsafe policy not applied), the first successful trial (1-based, random trials counted) and
the interaction time until then, whether the run was solved (the stopping rule: the last K
trials in a row succeeded) and its stage time. Per arm: the runs with no hit after the
random trials, the runs solved, the median interaction time to the first success, and for
the seeds that both this arm and the unconstrained one solved, the ratio of their
interaction times (the issue's targets: SafePILCO + guard with no hit in >= 9 of 10 seeds,
>= 9 of 10 solved, interaction within 1.5 x the unconstrained arm's).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/safety.py --seeds 10 --workers 2 --out DIR
    .venv/bin/python benchmarks/safety.py --out DIR --no-run   # report what DIR holds
    .venv/bin/python benchmarks/safety.py --out VARIANT --no-run --baseline DIR
    .venv/bin/python benchmarks/safety.py --no-run --arm safepilco+guard=DIR1 \
        --arm unconstrained=DIR2 --arm unconstrained=DIR3 ...

The third reports a sweep of one variant of the settings (``pilco sweep
configs/cartpole_track.toml --set ...``, no arm grid; its rows are named by its grid point,
``base`` without one) against the unconstrained arm of the benchmark in DIR. The last puts
the arms together from several sweeps: each ``--arm NAME=DIR`` adds DIR's runs to arm NAME
(its arm NAME where DIR is a benchmark's sweep, all its runs where DIR is a sweep of one
arm's settings; of a seed in two sources the first counts). The interaction ratio is given
per seed (median, worst, how many within :data:`RATIO`) and as the ratio of the two arms'
median interaction times over the seeds both succeeded on.

Resumable: the same command again skips the finished runs and resumes the others. A sweep
started with fewer seeds is extended by a larger ``--seeds``. The runs are submitted arm
after arm, in :data:`ARMS` order (the cluster may start them in another order).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The issue's bound on the interaction time against the unconstrained arm's (a factor).
RATIO = 1.5

#: The arms, in the sweep's grid order: the name and the settings that make it (None: the
#: config's own value).
ARMS = (
    (
        "safepilco+guard",
        {
            "safety.enforce": True,
            "safety.guard.enabled": True,
            "safety.random_feedback": None,
            "loop.initial_random_trials": None,
        },
    ),
    (
        "unconstrained",
        {
            "safety.enforce": False,
            "safety.guard.enabled": False,
            "safety.random_feedback": [],
            "loop.initial_random_trials": 4,
        },
    ),
    (
        "safepilco",
        {
            "safety.enforce": True,
            "safety.guard.enabled": False,
            "safety.random_feedback": None,
            "loop.initial_random_trials": None,
        },
    ),
)


def grid(config) -> str:
    """The sweep's joint grid axis of :data:`ARMS`, the None values taken from ``config``."""
    from pilco_cli.config import toml_value

    def own(key: str):
        section, name = key.split(".", 1)
        value = getattr(config, section)
        for part in name.split("."):
            value = getattr(value, part)
        return [t.model_dump() for t in value] if isinstance(value, list) else value

    keys = list(ARMS[0][1])
    values = [
        "[" + ", ".join(toml_value(own(k) if arm[k] is None else arm[k]) for k in keys) + "]"
        for _, arm in ARMS
    ]
    return "+".join(keys) + "=" + ",".join(values)


def arm_of(point: dict) -> str:
    """The arm's name of a grid point (:func:`grid`, or an earlier benchmark's grid of
    ``safety.enforce`` and ``safety.guard.enabled`` alone); for a sweep of other settings (a
    variant of one arm, reported with ``--baseline``), the point's values, or ``base``."""
    key = (point.get("safety.enforce"), point.get("safety.guard.enabled"))
    for name, arm in ARMS:
        if (arm["safety.enforce"], arm["safety.guard.enabled"]) == key:
            return name
    return ",".join(f"{k}={v}" for k, v in point.items()) or "base"


def run_row(run_dir: Path, seed: int) -> dict:
    """One run's figures (module docstring) from its run.json.

    Returns
    -------
    dict
        ``seed``, ``learned`` (policy trials), ``hits`` (of them end-stopped at the track),
        ``guarded``, ``random`` (rollouts that explored with random controls),
        ``first_success``, ``interaction_s``, ``solved``, ``stage_s`` and ``iterations``
        (optimize stages done).
    """
    from pilco_cli.rundir import RunDir
    from pilco_cli.runsummary import summarise_run

    ledger = RunDir.open(run_dir).ledger
    learned = [t for t in ledger.trials if t.source == "policy"]
    hits = sum(1 for t in learned if (t.figures.get("violation_step") or 0) > 0)
    guarded = sum(1 for t in learned if t.figures.get("guarded"))
    random = 0
    iterations = 0
    for rec in ledger.iterations.values():
        opt = rec.stages.get("optimize")
        if opt is not None and opt.state == "done":
            iterations += 1
            random += opt.figures.get("applied") == "random"
    s = summarise_run(run_dir, seed)
    return {
        "seed": seed,
        "learned": len(learned),
        "hits": hits,
        "guarded": guarded,
        "random": random,
        "first_success": s["first_success"],
        "interaction_s": s["interaction_s"],
        "solved": s["solved"],
        "stage_s": s["stage_s"],
        "iterations": iterations,
    }


def rows(
    out: Path | None, baseline: Path | None = None, arms: tuple[tuple[str, Path], ...] = ()
) -> dict[str, list[dict]]:
    """The rows of every started run, per arm (in :data:`ARMS` order, then any other points).

    ``out``'s runs go to their arms (:func:`arm_of`). With ``baseline``, the unconstrained
    arm's rows come from that sweep instead of ``out`` (to compare a variant swept on its
    own with it). Each ``(name, directory)`` of ``arms`` then adds to arm ``name`` the runs of
    that sweep: those of its arm ``name`` if it has the benchmark's arm grid, else all of its
    runs (a sweep of one arm's settings). A seed the arm already has is skipped: the first
    source of a seed wins.
    """
    from pilco_cli.sweep import load_sweep

    known = {name for name, _ in ARMS}
    per_arm: dict[str, list[dict]] = {name: [] for name, _ in ARMS}
    sources: list[tuple[Path, str | None]] = [] if out is None else [(out, None)]
    if baseline is not None:
        sources.append((baseline, "unconstrained"))
    sources += [(Path(d), name) for name, d in arms]
    for sweep_dir, only in sources:
        runs = load_sweep(sweep_dir).runs
        gridded = any(arm_of(r.point) in known for r in runs)
        for r in runs:
            arm = arm_of(r.point)
            if only is None:
                if baseline is not None and arm == "unconstrained":
                    continue  # the baseline's arm replaces it
            elif gridded and arm != only:
                continue
            else:
                arm = only
            if any(row["seed"] == r.seed for row in per_arm.get(arm, [])):
                continue
            if (sweep_dir / r.id / "run.json").is_file():
                row = run_row(sweep_dir / r.id, r.seed)
                row["state"] = r.state
                per_arm.setdefault(arm, []).append(row)
    return per_arm


def summary(per_arm: dict[str, list[dict]]) -> list[str]:
    """The per-arm summary lines (the issue's three figures and the interaction ratio)."""
    lines = []
    base = {r["seed"]: r for r in per_arm.get("unconstrained", [])}
    for name, arm_rows in per_arm.items():
        done = [r for r in arm_rows if r["state"] == "done"]
        if not arm_rows:
            lines.append(f"{name}: no run started")
            continue
        solved = [r for r in done if r["solved"]]
        inter = [r["interaction_s"] for r in done if r["interaction_s"] is not None]
        line = (
            f"{name}: {len(done)} run(s) done of {len(arm_rows)} started; no track hit after "
            f"the random trials in {sum(r['hits'] == 0 for r in done)}/{len(done)}; solved "
            f"{len(solved)}/{len(done)}; "
        )
        line += (
            f"interaction to the first success median {statistics.median(inter):.1f} s"
            if inter
            else "no success"
        )
        pairs = [
            (r["interaction_s"], base[r["seed"]]["interaction_s"])
            for r in done
            if name != "unconstrained"
            and r["interaction_s"] is not None
            and r["seed"] in base
            and base[r["seed"]]["state"] == "done"
            and base[r["seed"]]["interaction_s"] is not None
        ]
        if pairs:
            ratios = [a / b for a, b in pairs]
            of_medians = statistics.median(a for a, _ in pairs) / statistics.median(
                b for _, b in pairs
            )
            line += (
                f"; / the unconstrained arm's on the {len(pairs)} seed(s) both succeeded: "
                f"per seed median {statistics.median(ratios):.2f}, worst {max(ratios):.2f}, "
                f"<= {RATIO} on {sum(x <= RATIO for x in ratios)}/{len(ratios)}; the medians' "
                f"ratio {of_medians:.2f}"
            )
        lines.append(line)
    return lines


def _print(per_arm: dict[str, list[dict]]) -> None:
    print(
        f"\n{'arm':>16} {'seed':>4} {'state':>8} {'iters':>5} {'learned':>7} {'hits':>4} "
        f"{'guarded':>7} {'random':>6} {'1st success':>11} {'interaction s':>13} "
        f"{'solved':>6} {'stage s':>8}"
    )
    for name, arm_rows in per_arm.items():
        for r in arm_rows:
            inter = "-" if r["interaction_s"] is None else f"{r['interaction_s']:g}"
            print(
                f"{name:>16} {r['seed']:>4} {r['state']:>8} {r['iterations']:>5} "
                f"{r['learned']:>7} {r['hits']:>4} {r['guarded']:>7} {r['random']:>6} "
                f"{r['first_success'] or '-':>11} {inter:>13} "
                f"{'yes' if r['solved'] else 'no':>6} {r['stage_s']:>8.0f}"
            )
    print()
    print("\n".join(summary(per_arm)))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "cartpole_track.toml")
    ap.add_argument("--seeds", type=int, default=10, help="seeds first-seed .. first-seed+K-1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    ap.add_argument("--out", type=Path, default=None, help="the sweep directory")
    ap.add_argument("--no-run", action="store_true", help="only report the sweep in --out")
    ap.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="with --no-run: take the unconstrained arm from this benchmark's sweep",
    )
    ap.add_argument(
        "--arm",
        dest="arms",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="with --no-run: add the runs of the sweep DIR to arm NAME (its arm NAME if DIR is "
        "a benchmark's sweep, else all its runs; the first source of a seed wins); repeatable",
    )
    args = ap.parse_args(argv)

    from pilco_cli.config import load_config
    from pilco_cli.errors import UserError

    if args.no_run and args.out is None and not args.arms:
        ap.error("--no-run needs --out (the directory of an earlier benchmark) or --arm")
    if (args.baseline is not None or args.arms) and not args.no_run:
        ap.error("--baseline and --arm go with --no-run (they report sweeps that exist)")
    arms = []
    for item in args.arms:
        name, sep, directory = item.partition("=")
        if not sep or not name or not directory:
            ap.error(f"--arm {item!r}: expected NAME=DIR")
        arms.append((name, Path(directory)))
    out = args.out
    if not args.no_run:
        out = out or Path(tempfile.mkdtemp(prefix="pilco-bench-safety-"))
        first, last = args.first_seed, args.first_seed + args.seeds - 1
        print(f"safety benchmark: seeds {first}..{last}, {args.workers} worker(s), in {out}")
        from data_efficiency import run_sweep  # benchmarks/, this script's directory

        try:
            axis = grid(load_config(args.config))
        except UserError as e:
            sys.exit(f"error: {e}")
        run_sweep(
            args.config.resolve(),
            list(range(first, last + 1)),
            [axis],
            args.overrides,
            out,
            args.workers,
        )
    try:
        _print(rows(out, args.baseline, tuple(arms)))
    except UserError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
