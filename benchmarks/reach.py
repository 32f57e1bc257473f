"""Whether and when the learned trials of runs reach a state threshold: an environment's own
goal where it differs from pilco's success criterion (issue 16: MountainCarContinuous-v0
"reaches the goal", position >= 0.45 at some step of a trial, against pilco's stricter
"stays beyond 0.45 for the last 20 steps").

Per run (a run directory, or every done run of a sweep directory): per learned trial (source
``policy``, in order) the first step at which the state is at least ``--at-least`` (or at most
``--at-most``), or ``-`` with the extreme reached; then whether one of the first ``--within``
learned trials reached it, and the interaction time (steps × dt, random trials included) up
to the end of the first that did. Run:

    .venv/bin/python benchmarks/reach.py DIR [DIR ...] --state position --at-least 0.45 --within 5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pilco_cli.rundir import RunDir
from pilco_cli.sweep import LEDGER, load_sweep
from pilco_cli.trials import read_trial


def run_dirs(paths: list[Path]) -> tuple[list[Path], int]:
    """The run directories named, with a sweep directory standing for its done runs; and the
    number of a sweep's runs left out (not done)."""
    out, left = [], 0
    for p in paths:
        if (p / LEDGER).is_file():
            runs = load_sweep(p).runs
            out += [p / r.id for r in runs if r.state == "done"]
            left += sum(r.state != "done" for r in runs)
        else:
            out.append(p)
    return out, left


def first_reach(values: np.ndarray, threshold: float, above: bool) -> int | None:
    """The first index at which ``values`` reaches ``threshold`` (None: never)."""
    hit = values >= threshold if above else values <= threshold
    return int(np.argmax(hit)) if hit.any() else None


def reach(run: Path, state: str, threshold: float, above: bool, within: int) -> dict:
    """Per learned trial of ``run``: the first step at the threshold (None) and the extreme;
    whether one of the first ``within`` did, and the interaction time to the end of it."""
    rd = RunDir.open(run)
    dt = rd.load_config().system.dt
    steps_so_far, rows, first_time = 0, [], None
    for rec in rd.ledger.trials:
        trial = read_trial(run / rec.file)
        steps_so_far += trial.steps
        if rec.source != "policy":
            continue
        x = trial.states[:, list(trial.info.state_names).index(state)]
        k = first_reach(x, threshold, above)
        rows.append((k, float(x.max() if above else x.min())))
        if k is not None and first_time is None and len(rows) <= within:
            first_time = steps_so_far * dt
    return {"trials": rows, "reached": first_time is not None, "interaction": first_time}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="run or sweep directories")
    ap.add_argument("--state", required=True, help="a state name of the runs")
    side = ap.add_mutually_exclusive_group(required=True)
    side.add_argument("--at-least", type=float)
    side.add_argument("--at-most", type=float)
    ap.add_argument("--within", type=int, default=5, help="learned trials")
    args = ap.parse_args()
    above = args.at_least is not None
    threshold = args.at_least if above else args.at_most
    sign = ">=" if above else "<="
    runs, left = run_dirs(args.dirs)
    reached = 0
    for run in runs:
        r = reach(run, args.state, threshold, above, args.within)
        reached += r["reached"]
        cells = [
            str(k) if k is not None else f"- ({'max' if above else 'min'} {ext:.3g})"
            for k, ext in r["trials"]
        ]
        when = f"after {r['interaction']:g} s" if r["reached"] else "not"
        print(
            f"{run}: {args.state} {sign} {threshold:g} first at step "
            f"{', '.join(cells) or '(no learned trial)'}; within {args.within}: {when}"
        )
    print(f"reached within {args.within} learned trials: {reached} of {len(runs)} runs", end="")
    print(f" ({left} run(s) of the sweep(s) not done, left out)" if left else "")


if __name__ == "__main__":
    main()
