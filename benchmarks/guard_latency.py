"""Per-step latency of the online guard (core.safety.OnlineGuard) at the cart-pole size.

Model: a GP of the cart-pole's shape (4 outputs, inputs [x, ẋ, θ̇, sin θ, cos θ, u]) trained
with fixed plausible hyperparameters on ``N_TRAIN`` random-control transitions of the MuJoCo
cart-pole (the size of the training set after about 8 trials of 40 steps; the guard's cost
grows linearly with it). The guard is the one ``configs/cartpole_track.toml`` ships (``--config``
another): its box (``safety.constraints``, there the track |x| <= 0.5 m; built by
:func:`pilco_cli.build.safety_constraints`), threshold, look-ahead and backup law
(:func:`pilco_cli.stages.rollout.backup_controller`: u = -20 x - 5 ẋ, clipped), as
``pilco rollout`` builds it. One guard step: the GP at the measured state and the policy's
control, the next state's Gaussian, its trig moments and the box's log-probability, and with
look-ahead k the k - 1 states after it along the model's mean path under the backup
(:meth:`core.safety.OnlineGuard.unsafe`); the policy's own control (the config's initial RBF
policy, :func:`core.rollout.policy_controller`) is timed beside it, and so is the same guard
as ``pilco export --guard`` writes it for the robot's computer (:class:`core.export.ExportedGuard`,
numpy only, read back from the file's JSON text), with the largest difference of its violation
probabilities from the host guard's.

Timing: ``--calls`` steps after ``WARMUP`` untimed ones, each on its own state drawn from
N(0, diag(0.1, 0.5, 2, 2)²) (fixed seed), each timed alone (``time.perf_counter_ns``);
printed: median, 99th percentile, mean and maximum in µs.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/guard_latency.py [--calls N]
[--n-train N] [--lookahead K] [--config FILE]``, from ``benchmarks/`` (it imports
``export_latency`` beside it).

``--lookahead K`` replaces the config's ``safety.guard.lookahead``: K point predictions a
step.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import numpy as np
from export_latency import latencies_us, summary  # a sibling script: run from benchmarks/

from core.dataset import InputMap, training_data
from core.export import ExportedPolicy, export_dict, guard_dict, to_json
from core.gp import GP
from core.rollout import policy_controller, random_controller, run_trial
from core.safety import OnlineGuard
from pilco_cli.artifacts import policy_arrays
from pilco_cli.build import initial_policy, safety_constraints
from pilco_cli.config import load_config
from pilco_cli.stages.rollout import backup_controller
from pilco_cli.systems import build_system

CALLS = 5_000
WARMUP = 500
N_TRAIN = 320
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "cartpole_track.toml"


def main() -> None:
    """Build the model, guard and policy; time them; print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=CALLS)
    parser.add_argument("--n-train", type=int, default=N_TRAIN)
    parser.add_argument(
        "--lookahead", type=int, default=None, help="states checked (default: the config's)"
    )
    parser.add_argument("--config", type=Path, default=CONFIG, help="a config with [safety.guard]")
    args = parser.parse_args()
    # 1) a GP of the cart-pole's size on random-control transitions
    config = load_config(args.config)
    if not config.safety.enabled or not config.safety.guard.enabled:
        raise SystemExit(
            f"{args.config}: safety and safety.guard must be enabled to time the guard"
        )
    sg = config.safety.guard
    lookahead = sg.lookahead if args.lookahead is None else args.lookahead
    system = build_system(config)
    rng = np.random.default_rng(0)
    T = config.system.steps
    trials = [
        run_trial(system, random_controller(rng, system.u_max), T, rng)
        for _ in range(-(-args.n_train // T))
    ]
    D = len(system.state_names)
    X, Y = training_data(trials, system.angle_indices, tuple(range(D)))
    X, Y = X[: args.n_train], Y[: args.n_train]
    log_ell = np.log(np.std(X, 0) * 2.0 + 0.3)[None, :].repeat(D, 0)
    gp = GP(X, Y, log_ell, np.log(np.std(Y, 0) + 0.1), np.log(np.std(Y, 0) * 0.05 + 1e-3))
    imap = InputMap(D, len(system.control_names), system.angle_indices)
    # 2) the config's guard, as pilco rollout builds it
    box = safety_constraints(config, system)
    u_max = np.asarray(system.u_max, dtype=np.float64)
    backup = backup_controller(config, system)
    guard = OnlineGuard(
        gp, imap, box, sg.threshold, lookahead=lookahead, backup=backup, u_max=u_max
    )
    policy = initial_policy(config, system, rng)
    controller = policy_controller(policy, u_max, imap.angle_indices)
    # the same guard as pilco export --guard writes it, read back from the text
    kind, arrays = policy_arrays(policy)
    doc = export_dict(
        kind,
        {**arrays, "beta": policy.weights},
        state_names=system.state_names,
        angle_indices=system.angle_indices,
        input_names=[f"z{i}" for i in range(imap.D_aug)],
        control_names=system.control_names,
        u_max=u_max,
        dt=config.system.dt,
        source={},
        pilco_version="benchmark",
        created="",
        guard=guard_dict(
            gp,
            box,
            threshold=sg.threshold,
            lookahead=lookahead,
            backup_terms=[(d.state, d.gain) for d in sg.damping],
        ),
    )
    exported = ExportedPolicy.from_dict(json.loads(to_json(doc))).guard
    # 3) states, timing
    xs = np.random.default_rng(1).normal(size=(args.calls + WARMUP, 4))
    xs *= np.array([0.1, 0.5, 2.0, 2.0])
    us = np.array([controller(x) for x in xs])

    def step(i: int) -> None:
        guard.unsafe(xs[i], us[i])

    for i in range(WARMUP):
        step(i)
    t_guard = latencies_us(lambda i: step(int(i)), np.arange(WARMUP, WARMUP + args.calls))
    t_policy = latencies_us(controller, xs[WARMUP:])
    t_export = latencies_us(
        lambda i: exported.unsafe(xs[int(i)], us[int(i)]), np.arange(WARMUP, WARMUP + args.calls)
    )
    p = np.array([guard.violation_probability(xs[i], us[i]) for i in range(WARMUP)])
    pe = np.array([exported.violation_probability(xs[i], us[i]) for i in range(WARMUP)])
    law = " ".join(f"-{d.gain:g} {d.state}" for d in sg.damping) or "0"
    print(
        f"guard of {args.config.name} on a cart-pole GP of n = {gp.n} training points, "
        f"E = {gp.E} outputs, D = {gp.D} inputs; box {', '.join(box.names)}, threshold "
        f"{sg.threshold:g}, lookahead {lookahead}, backup u = {law} (clipped)"
    )
    print(
        f"numpy {np.__version__}, Python {platform.python_version()}, {platform.machine()}, "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}"
    )
    print(f"{args.calls} steps, each timed alone:")
    print(f"  core.safety.OnlineGuard.unsafe(x, u)  {summary(t_guard)}")
    print(f"  core.rollout.policy_controller(x)     {summary(t_policy)}")
    print(f"  core.export.ExportedGuard.unsafe(x, u) {summary(t_export)}")
    print(
        f"  violation probabilities of the warm-up states: median {np.median(p):.3g}; exported "
        f"guard's largest difference {np.max(np.abs(pe - p)):.3g}"
    )


if __name__ == "__main__":
    main()
