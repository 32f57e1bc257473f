"""Per-call latency of the exported policy evaluator (core/export.py) at the cart-pole size.

Policy: the cart-pole's initial RBF policy of configs/cartpole.toml (50 basis functions on the
5-D augmented state [x, ẋ, θ̇, sin θ, cos θ], 1 control, sine squashing to ±10 N), built as
``pilco optimize`` builds it (:func:`pilco_cli.build.initial_policy` from a fixed generator),
exported as ``pilco export`` does (:func:`core.export.export_dict`, the JSON text of
:func:`core.export.to_json`) and read back (:meth:`core.export.ExportedPolicy.from_dict`).
The latency does not depend on the parameter values, only on the sizes.

Timing: ``CALLS`` calls (after ``WARMUP`` untimed ones), each on its own state drawn from
N(0, diag(0.1, 0.5, 2, 2)²) (fixed seed) and timed alone with ``time.perf_counter_ns``;
printed: median, 99th percentile, mean and maximum, in µs. The rollout's own controller
(:func:`core.rollout.policy_controller`, which goes through core.policy and core.kernels) is
timed the same way for comparison, and the two are checked to give identical controls.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/export_latency.py [--calls N]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from core.export import ExportedPolicy, export_dict, to_json
from core.rollout import policy_controller
from pilco_cli.artifacts import augmented_state_names
from pilco_cli.build import initial_policy
from pilco_cli.config import load_config
from pilco_cli.systems import build_system

CALLS = 10_000
WARMUP = 1_000
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "cartpole.toml"


def latencies_us(f, xs: np.ndarray) -> np.ndarray:
    """Wall time of ``f(x)`` for every row of ``xs``, each call timed alone, in µs."""
    out = np.empty(len(xs))
    clock = time.perf_counter_ns
    for i, x in enumerate(xs):
        t0 = clock()
        f(x)
        out[i] = clock() - t0
    return out / 1e3


def summary(t: np.ndarray) -> str:
    """Median, 99th percentile, mean and maximum of latencies ``t`` in µs, one line."""
    return (
        f"median {np.median(t):7.2f} µs   p99 {np.percentile(t, 99):7.2f} µs   "
        f"mean {t.mean():7.2f} µs   max {t.max():8.1f} µs"
    )


def main() -> None:
    """Build, export and time the policy; print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=CALLS)
    args = parser.parse_args()
    # 1) the cart-pole's 50-basis policy, exported and read back from its JSON text
    config = load_config(CONFIG)
    system = build_system(config)
    policy = initial_policy(config, system, np.random.default_rng(0))
    u_max = np.asarray(system.u_max, dtype=np.float64)
    names = dict(
        state_names=list(system.state_names),
        angle_indices=list(system.angle_indices),
        input_names=augmented_state_names(system.state_names, system.angle_indices),
        control_names=list(system.control_names),
    )
    params = {
        "centres": policy.centres,
        "targets": policy.targets,
        "log_ell": policy.log_ell,
        "sf2": policy.sf2,
        "sn2": policy.sn2,
        "beta": policy.weights,
    }
    doc = export_dict(
        "rbf",
        params,
        **names,
        u_max=u_max.tolist(),
        dt=config.system.dt,
        source={"benchmark": "export_latency"},
        pilco_version="benchmark",
        created="",
    )
    text = to_json(doc)
    t0 = time.perf_counter()
    exported = ExportedPolicy.from_dict(json.loads(text))
    load_ms = (time.perf_counter() - t0) * 1e3
    controller = policy_controller(policy, u_max, tuple(system.angle_indices))
    # 2) states
    rng = np.random.default_rng(1)
    xs = rng.normal(size=(args.calls + WARMUP, 4)) * np.array([0.1, 0.5, 2.0, 2.0])
    same = all(
        np.array_equal(exported(x), np.clip(controller(x), -u_max, u_max)) for x in xs[:1000]
    )
    # 3) timing
    for x in xs[:WARMUP]:
        exported(x)
        controller(x)
    t_export = latencies_us(exported, xs[WARMUP:])
    t_core = latencies_us(controller, xs[WARMUP:])
    print(
        f"exported cart-pole policy: {policy.n_basis} basis functions, D_aug = {policy.D}, "
        f"F = {policy.F}; file {len(text.encode()) / 1024:.1f} KiB, parsed and checked in "
        f"{load_ms:.2f} ms"
    )
    print(
        f"numpy {np.__version__}, Python {platform.python_version()}, {platform.machine()}, "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}"
    )
    print(f"{args.calls} calls, each timed alone:")
    print(f"  core.export.ExportedPolicy(x)     {summary(t_export)}")
    print(f"  core.rollout.policy_controller(x) {summary(t_core)}")
    print(f"  identical controls on the first 1000 states: {same}")


if __name__ == "__main__":
    main()
