"""Replay recorded trials through the online guard: when would it have taken over?

Tuning ``[safety.guard]`` by learning runs costs a whole benchmark per setting. The trials a
run recorded already hold what a setting needs: each learned trial's states and controls,
and the model and policy of its iteration, which give the guard's risk of each control
(:meth:`core.safety.OnlineGuard.violation_probability`). For each
guard setting (every combination of ``--threshold`` and ``--lookahead``; the box, the backup
law and the bounds from ``--config``'s ``[safety]``), each learned trial is replayed step by
step, with the controls it recorded, until the first step whose risk exceeds the threshold,
the step the guard would take over at. A trial whose own guard took over is replayed up to
that step only: from there on its states and controls are the backup's; at that step the
control asked for is the policy's (a rollout that explored with random controls, the
optimised policy not applied, is replayed up to the step before).

It prints, per setting:

* over the trials that hit the box (a measured state outside it, ``violation_step`` > 0;
  end-stopped there with ``safety.on_violation = "stop"``): how many it warned
  of, and the lead of each warning (the hit's step minus the takeover's: the steps the backup
  would have had to keep the system inside; with a lead of 1 it had one control period). A
  trial that hit the box after its own guard took over is replayed up to that takeover, so
  it counts as warned of only if the setting takes over there or earlier;
* over the trials that did not hit the box: how many it would have taken over, and of those
  how many succeeded without it (a takeover there costs a success).

What a replay cannot say is what the backup would then have done: the trial after an
earlier takeover was never run. So it ranks settings by how early they warn and how often
they fire needlessly; a learning benchmark (``benchmarks/safety.py``) still has the last word.

    .venv/bin/python benchmarks/guard_replay.py RUN_OR_SWEEP... [--config CONFIG]
        [--threshold 0.05 1e-3] [--lookahead 1 3]

A sweep directory stands for all of its runs. The trials' iterations must have their model
and policy files (``iter-III/model.npz``, ``policy.npz``).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def run_dirs(paths: list[Path]) -> list[Path]:
    """The run directories of ``paths``: a sweep directory (``sweep.json``) gives its runs
    that have a ledger, in the sweep's order; any other path is a run directory."""
    from pilco_cli.sweep import LEDGER, load_sweep

    out = []
    for path in paths:
        if (path / LEDGER).is_file():
            out += [
                path / r.id for r in load_sweep(path).runs if (path / r.id / "run.json").is_file()
            ]
        else:
            out.append(path)
    return out


def replay(run: Path, config, settings: list[tuple[float, int]]) -> list[dict]:
    """Every learned trial of ``run`` replayed under each guard setting.

    Parameters
    ----------
    run : Path
        A run directory.
    config : pilco_cli.config.Config
        Gives the system, the box, the backup law (``safety.guard.damping``) and the bounds.
    settings : list of (threshold, lookahead)

    Returns
    -------
    list of dict
        Per learned trial: ``index``, ``iteration``, ``random`` (its rollout explored with
        random controls, the optimised policy not applied), ``hit`` (the step of the first state
        outside the box, or None), ``guard_step`` (its own guard's takeover, or None),
        ``success`` and ``takeover``: per setting the first step at which it would have taken
        over (None: never, within the replayed steps).

    Steps
    -----
    1) the box, the backup law and the input map from ``config``;
    2) per learned trial: its iteration's model and policy, and the control asked for at each
       step up to its own takeover: the recorded one before it, the policy's at it;
    3) per setting: the first step whose risk exceeds the threshold.
    """
    from core.rollout import policy_controller
    from core.safety import OnlineGuard
    from pilco_cli.artifacts import load_model, load_policy
    from pilco_cli.build import feedback_law, input_map, safety_constraints
    from pilco_cli.errors import UserError
    from pilco_cli.rundir import RunDir
    from pilco_cli.systems import build_system
    from pilco_cli.trials import read_trial

    # 1) what the guard is made of
    system = build_system(config)
    box = safety_constraints(config, system)
    if box is None:
        raise UserError("the config has no [safety] constraints for the guard; pass --config")
    backup = feedback_law(system, config.safety.guard.damping)
    imap = input_map(system)
    rows = []
    ledger = RunDir.open(run).ledger
    for trial in ledger.trials:
        if trial.source != "policy":
            continue
        # 2) the iteration's model and policy; the controls asked for: the recorded ones up
        #    to the trial's own takeover, and there the policy's (unknown for a rollout that
        #    explored with random controls, which is replayed up to the step before)
        it_dir = run / f"iter-{trial.iteration:03d}"
        gp = load_model(it_dir / "model.npz")
        policy, doc = load_policy(it_dir / "policy.npz")
        u_max = np.asarray(doc["u_max"], dtype=float)
        record = read_trial(run / trial.file)
        states, asked = record.states, list(record.controls)
        own = trial.figures.get("guard_step")
        opt = ledger.iterations[trial.iteration].stages.get("optimize")
        random = opt is not None and opt.figures.get("applied") == "random"
        if own is not None:
            asked = asked[:own]
            if not random:
                controller = policy_controller(policy, u_max, tuple(system.angle_indices))
                asked.append(np.clip(controller(states[own]), -u_max, u_max))
        steps = len(asked)
        # 3) the first step over each setting's threshold
        takeover = []
        for threshold, lookahead in settings:
            guard = OnlineGuard(
                gp, imap, box, threshold, lookahead=lookahead, backup=backup, u_max=u_max
            )
            first = next((t for t in range(steps) if guard.unsafe(states[t], asked[t])[0]), None)
            takeover.append(first)
        rows.append(
            {
                "index": trial.index,
                "iteration": trial.iteration,
                "random": random,
                "hit": trial.figures.get("violation_step") or None,
                "guard_step": own,
                "success": bool(trial.figures.get("success")),
                "takeover": takeover,
            }
        )
    return rows


def summary(rows: list[dict], settings: list[tuple[float, int]]) -> list[str]:
    """One line per setting: the hits warned of and their leads, the takeovers of trials
    without a hit (and of successful ones).

    A hit with no guard in control is warned of when the setting takes over before it (with
    ``safety.on_violation = "flag"`` a trial goes on past its hit, and a takeover after the hit
    is no warning); a hit after the trial's own guard took over is replayed up to that
    takeover only, so it counts as warned of when the setting takes over there or earlier
    (else its lead is unknown).
    """
    hits = [r for r in rows if r["hit"] is not None]
    free = sum(r["guard_step"] is None for r in hits)
    clear = [r for r in rows if r["hit"] is None]
    lines = [
        f"{len(rows)} learned trial(s): {len(hits)} hit the box ({free} with no guard in "
        f"control, {len(hits) - free} after their own guard took over), {len(clear)} did not "
        f"hit it ({sum(r['success'] for r in clear)} of them succeeded)"
    ]
    for i, (threshold, lookahead) in enumerate(settings):
        leads = sorted(
            r["hit"] - t for r in hits if (t := r["takeover"][i]) is not None and t < r["hit"]
        )
        fired = [r for r in clear if r["takeover"][i] is not None]
        lead_text = (
            f"leads {', '.join(map(str, leads))} (median {statistics.median(leads):g})"
            if leads
            else "no lead"
        )
        lines.append(
            f"threshold {threshold:g}, lookahead {lookahead}: warned of {len(leads)}/{len(hits)} "
            f"hit(s), {lead_text}, {sum(x <= 1 for x in leads)} with lead 1; takes over "
            f"{len(fired)}/{len(clear)} trial(s) without a hit, "
            f"{sum(r['success'] for r in fired)} of them successful"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", type=Path, nargs="+", help="run or sweep directories")
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "cartpole_track.toml")
    ap.add_argument("--threshold", type=float, nargs="+", default=None)
    ap.add_argument("--lookahead", type=int, nargs="+", default=None)
    args = ap.parse_args(argv)

    from pilco_cli.config import load_config
    from pilco_cli.errors import UserError

    try:
        config = load_config(args.config)
        runs = run_dirs(args.paths)
        guard = config.safety.guard
        settings = list(
            itertools.product(
                args.threshold or [guard.threshold], args.lookahead or [guard.lookahead]
            )
        )
        rows = []
        for run in runs:
            mine = replay(run, config, settings)
            print(f"{run}: {len(mine)} learned trial(s)")
            for r in mine:
                print(
                    f"  trial {r['index']} (iteration {r['iteration']}): hit "
                    f"{r['hit'] if r['hit'] is not None else '-'}, own takeover "
                    f"{r['guard_step'] if r['guard_step'] is not None else '-'}, "
                    f"{'success' if r['success'] else 'no success'}; takeover per setting "
                    f"{['-' if t is None else t for t in r['takeover']]}"
                )
            rows += mine
    except UserError as e:
        sys.exit(f"error: {e}")
    print()
    print("\n".join(summary(rows, settings)))


if __name__ == "__main__":
    main()
