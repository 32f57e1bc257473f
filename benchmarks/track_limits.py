"""How far the cart of each trial of cart-pole runs travels: max |x| per trial, and how many
trials would have left a track of half-length L (the measurement behind
configs/cartpole_track.toml).

Run: ``.venv/bin/python benchmarks/track_limits.py RUN [RUN ...] [--limits 0.3 0.4 0.5]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pilco_cli.rundir import RunDir
from pilco_cli.trials import read_trial


def main() -> None:
    """Print one line per trial and the counts per limit."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--limits", nargs="+", type=float, default=[0.3, 0.4, 0.5, 0.6])
    args = parser.parse_args()
    rows = []
    for run in args.runs:
        ledger = RunDir.open(run).ledger
        for rec in ledger.trials:
            trial = read_trial(run / rec.file)
            x = trial.states[:, list(trial.info.state_names).index("x")]
            rows.append((run.name, rec.index, rec.source, float(np.abs(x).max())))
            print(
                f"{run.name:>8} trial {rec.index:2d} {rec.source:>7}  max |x| = {rows[-1][3]:.3f} m"
            )
    policy = [r for r in rows if r[2] == "policy"]
    for L in args.limits:
        n = sum(r[3] > L for r in policy)
        print(f"|x| > {L:g} m: {n} of {len(policy)} policy trials")


if __name__ == "__main__":
    main()
