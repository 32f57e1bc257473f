"""Data-efficiency benchmark: `pilco sweep` over many seeds, and how much interaction it took.

A thin wrapper over the sweep (:mod:`pilco_cli.stages.sweep`): it runs the whole learning
loop for each seed (`pilco sweep configs/NAME.toml --seeds A-B --out DIR`: one run directory
``DIR/<grid point>/seed-SSS`` each, on a Dask LocalCluster of --workers single-threaded
workers; resumable: the same command again skips the finished runs), then summarises each
run (:func:`pilco_cli.runsummary.summarise_run`) and reports: the first successful trial,
the interaction time until then (counting the random trials), whether the last trial still
succeeded, whether the final policy also balances for a longer trial (--long-s, 5 s by
default, judged by the same success criterion), in how many of --long-draws such longer
trials from fresh draws of the initial state it does (its robustness over p(x0)), the median
ratio of predicted J to the actual cost of the learned trials until the first success (below
1: the model was optimistic) and the wall time. A summary gives the success rate, how many
learned trials failed although the model predicted them to succeed, how many runs met the
stopping rule (the last K trials in a row succeeded), the median and worst interaction time
and wall time (ledger timestamps) to the first success and the median wall time of a whole
run. Ablations of the seed: `--set model.propagation=linearization` or `=mean`, or all of
them at once with `--grid model.propagation=moment_matching,linearization,mean` (one table
per grid point).

    .venv/bin/python benchmarks/data_efficiency.py \
        --scenario cartpole --seeds 20 --workers 2 [--set k=v ...] [--grid k=v1,v2] [--out DIR]
    .venv/bin/python benchmarks/data_efficiency.py --config examples/gym_pendulum.toml --seeds 5
    .venv/bin/python benchmarks/data_efficiency.py --seeds 20 --out DIR --no-run  # re-report

Each run uses one BLAS thread, so W workers use about W cores. `pilco sweep-report DIR`
writes the same sweep's HTML report.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _summarise_seed(res: dict, long_s: float, draws: int) -> dict:
    """One row of the table: ``res`` (seed, run, rc, wall_s) with the run's figures."""
    from pilco_cli.runsummary import summarise_run

    return {**res, **summarise_run(res["run"], res["seed"], long_s, draws)}


def _rows(out: Path, long_s: float, draws: int) -> dict[str, list[dict]]:
    """The table rows of every run of the sweep in ``out`` that has a run.json, per grid point."""
    from pilco_cli.sweep import load_sweep

    rows: dict[str, list[dict]] = {}
    for r in load_sweep(out).runs:
        slug = r.id.split("/")[0]
        res = {
            "seed": r.seed,
            "run": out / r.id,
            "rc": r.rc if r.rc is not None else "-",
            "wall_s": r.wall_s if r.wall_s is not None else float("nan"),
        }
        if (out / r.id / "run.json").is_file():
            rows.setdefault(slug, []).append(_summarise_seed(res, long_s, draws))
        else:
            print(f"{r.id}: {r.state}, no run directory ({r.error or 'not started'})")
    return rows


def run_sweep(config: Path, seeds: list[int], grid, sets, out: Path, workers: int) -> None:
    """Run (or resume) the benchmark's `pilco sweep` of ``seeds`` (consecutive) into ``out``.

    A sweep that ends with failed runs is reported, not fatal (the table shows them); one that
    could not even be set up (no sweep.json) exits with code 2.
    """
    from pilco_cli.errors import UserError
    from pilco_cli.stages.sweep import sweep

    try:
        sweep(
            config,
            seeds=f"{seeds[0]}-{seeds[-1]}",
            grid=grid,
            sets=sets,
            out=out,
            workers=workers,
        )
    except UserError as e:  # failed runs: reported in the table below
        print(f"error: {e}", file=sys.stderr)
        if not (out / "sweep.json").is_file():
            sys.exit(2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="cartpole", help="configs/NAME.toml")
    ap.add_argument(
        "--config", type=Path, default=None, help="another config file (overrides --scenario)"
    )
    ap.add_argument("--seeds", type=int, default=20, help="seeds 0..K-1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    ap.add_argument("--grid", action="append", default=[], metavar="K=V1,V2")
    ap.add_argument("--long-s", type=float, default=5.0, help="duration of the longer trial, s")
    ap.add_argument(
        "--long-draws", type=int, default=20, help="longer trials from fresh initial states"
    )
    ap.add_argument("--out", type=Path, default=None, help="the sweep directory")
    ap.add_argument(
        "--no-run",
        action="store_true",
        help="only report the sweep already in --out",
    )
    args = ap.parse_args()

    from pilco_cli.errors import UserError

    config = (args.config or REPO / "configs" / f"{args.scenario}.toml").resolve()
    name = config.stem
    out = args.out or Path(tempfile.mkdtemp(prefix=f"pilco-bench-{name}-"))
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    print(
        f"{name}: seeds {seeds[0]}..{seeds[-1]}, {args.workers} worker(s), "
        f"overrides {args.overrides or 'none'}, grid {args.grid or 'none'}, sweep in {out}",
        flush=True,
    )
    # configs outside the package (examples/) may name systems importable from the repo root
    os.environ["PYTHONPATH"] = os.pathsep.join(
        filter(None, [str(REPO), os.environ.get("PYTHONPATH")])
    )
    t0 = time.perf_counter()
    if args.no_run:
        if args.out is None:
            ap.error("--no-run needs --out, the directory of an earlier benchmark")
    else:
        run_sweep(config, seeds, args.grid, args.overrides, out, args.workers)
    try:
        points = _rows(out, args.long_s, args.long_draws)
    except UserError as e:
        sys.exit(f"error: {e}")
    for slug, rows in points.items():
        if len(points) > 1:
            print(f"\n== {slug}")
        _table(rows, args, t0)


def _table(rows: list[dict], args: argparse.Namespace, t0: float) -> None:
    """The per-seed table and the summary lines of one grid point."""
    L = f"{args.long_s:g} s"
    print(
        f"\n{'seed':>4}  {'rc':>2}  {'trials':>6}  {'1st success':>11}  {'interaction s':>13}  "
        f"{'last ok':>7}  {L + ' ok':>7}  {L + ' robust':>10}  {'J/cost':>6}  {'wall s':>7}"
    )
    for r in rows:
        robust = "-" if r["long_robust"] is None else f"{r['long_robust']}/{args.long_draws}"
        print(
            f"{r['seed']:>4}  {r['rc']:>2}  {r['trials']:>6}  "
            f"{r['first_success'] if r['first_success'] else '-':>11}  "
            f"{r['interaction_s'] if r['interaction_s'] is not None else '-':>13}  "
            f"{'yes' if r['last_success'] else 'no':>7}  "
            f"{'-' if r['long_success'] is None else ('yes' if r['long_success'] else 'no'):>7}  "
            f"{robust:>10}  "
            f"{'-' if r['bias'] is None else format(r['bias'], '.2f'):>6}  "
            f"{'-' if np.isnan(r['wall_s']) else format(r['wall_s'], '.1f'):>7}"
        )
    solved = [r for r in rows if r["first_success"] is not None]
    inter = [r["interaction_s"] for r in solved]
    print(f"\nsuccess rate {len(solved)}/{len(rows)} = {100 * len(solved) / len(rows):.0f} %")
    if inter:
        print(
            f"interaction time to first success: median {statistics.median(inter):.1f} s, "
            f"worst {max(inter):.1f} s"
        )
    robust = sum(r["long_robust"] or 0 for r in rows)
    print(
        f"still succeeding at the end: {sum(r['last_success'] for r in rows)}/{len(rows)}; "
        f"{L} trial balanced: {sum(bool(r['long_success']) for r in rows)}/{len(rows)}; "
        f"{L} trials from fresh initial states balanced: {robust}/{args.long_draws * len(rows)}"
    )
    print(
        f"failed learned trials: {sum(r['failed'] for r in rows)}, of which the model predicted "
        f"success (expected cost below the threshold in the window): "
        f"{sum(r['false_ok'] for r in rows)}"
    )
    print(
        "solved (the run's last K trials in a row succeeded): "
        f"{sum(r['solved'] for r in rows)}/{len(rows)}"
    )
    biases = [r["bias"] for r in rows if r["bias"] is not None]
    if biases:
        print(
            "predicted J / actual cost of the learned trials to the first success: median "
            f"{statistics.median(biases):.2f}"
        )
    firsts = [r["wall_first_s"] for r in rows if r["wall_first_s"] is not None]
    if firsts:
        print(
            f"wall time to the first success (ledger timestamps): median "
            f"{statistics.median(firsts):.0f} s, worst {max(firsts):.0f} s"
        )
    walls = [r["wall_s"] for r in rows if not np.isnan(r["wall_s"])]
    if walls:
        print(
            f"wall time per run: median {statistics.median(walls):.1f} s; "
            f"whole benchmark {time.perf_counter() - t0:.1f} s"
        )


if __name__ == "__main__":
    main()
