"""Benchmark of ``--jobs``: an optimize stage's wall time with its restarts in other processes.

For each iteration of ``--iterations`` of a run (a copy of it, so the run itself is not
touched) and each value of ``--jobs``, runs ``pilco optimize COPY --iteration I --force
--jobs N`` as its own process, and prints the stage's wall time (the ``seconds`` that
run.json records), the process's CPU time (its children's included), J, the evaluations, and
whether the policy, the prediction and the trace equal those of the first ``--jobs`` value
bit for bit. The stage needs restarts for the processes to have work: ``optimizer.restarts``
of the run's config, or ``--restarts R`` (written into the copy's config.toml).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/jobs.py RUN --iterations 2 3 --jobs 1 2

Wall times mean something only on an otherwise quiet machine (README "Processes: the
restarts in parallel").
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def stage_outputs(run: Path, it: int) -> tuple[dict[str, np.ndarray], list[tuple]]:
    """The iteration's policy and prediction arrays and its trace (eval, start, J, |g|)."""
    d = run / f"iter-{it:03d}"
    arrays = {}
    for name in ("policy", "prediction"):
        with np.load(d / f"{name}.npz") as f:
            arrays |= {f"{name}/{k}": f[k] for k in f.files}
    trace = [json.loads(line) for line in (d / "optimize.jsonl").read_text().splitlines()]
    return arrays, [(e["eval"], e["start"], e["J"], e["grad_norm"]) for e in trace]


def same(a: tuple, b: tuple) -> bool:
    """Whether two :func:`stage_outputs` are equal, bit for bit."""
    (xa, ta), (xb, tb) = a, b
    return xa.keys() == xb.keys() and all(np.array_equal(xa[k], xb[k]) for k in xa) and ta == tb


def optimize_once(run: Path, it: int, jobs: int) -> dict:
    """``pilco optimize RUN --iteration it --force --jobs jobs`` in a child process."""
    cmd = [sys.executable, "-m", "pilco_cli.app", "optimize", str(run)]
    cmd += ["--iteration", str(it), "--force", "--jobs", str(jobs), "--max-memory", "none"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PILCO_THREADS": "1"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"error: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    figs = json.loads((run / "run.json").read_text())["iterations"][str(it)]["stages"]
    figs = figs["optimize"]["figures"]
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {
        "stage_s": figs["seconds"],
        "process_s": wall,
        "cpu_s": cpu,
        "J0": figs["J0"],
        "J": figs["J"],
        "n_evals": figs["n_evals"],
        "restarts_run": figs["restarts_run"],
        "outputs": stage_outputs(run, it),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a run directory whose iterations are fitted")
    ap.add_argument("--iterations", type=int, nargs="+", default=[2])
    ap.add_argument("--jobs", default="1,2", help="comma-separated --jobs values (1,2)")
    args = ap.parse_args(argv)
    try:
        jobs = [int(j) for j in args.jobs.split(",")]
    except ValueError:
        raise SystemExit(f"error: --jobs {args.jobs!r}: expected numbers, e.g. 1,2") from None
    if not (args.run / "run.json").is_file():
        raise SystemExit(f"error: {args.run} is not a run directory (no run.json)")
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="pilco-jobs-") as tmp:
        copy = Path(tmp) / args.run.name
        shutil.copytree(args.run, copy, ignore=shutil.ignore_patterns(".lock", "*.partial"))
        print(
            f"{'iteration':>9} {'jobs':>4} {'restarts':>8} {'stage s':>8} {'process s':>9} "
            f"{'CPU s':>7} {'J0':>10} {'J':>10} {'evals':>6}  identical to --jobs {jobs[0]}"
        )
        for it in args.iterations:
            first = None
            for n in jobs:
                r = optimize_once(copy, it, n)
                first = r["outputs"] if first is None else first
                print(
                    f"{it:>9} {n:>4} {r['restarts_run']:>8} {r['stage_s']:>8.1f} "
                    f"{r['process_s']:>9.1f} {r['cpu_s']:>7.1f} {r['J0']:>10.6g} "
                    f"{r['J']:>10.6g} {r['n_evals']:>6}  {same(first, r['outputs'])}"
                )
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
