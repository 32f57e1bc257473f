"""End to end: PILCO learns the pendulum swing-up from scratch, in the test suite.

The pendulum of configs/pendulum.toml (|u| <= 2.5 N m cannot lift the 1 kg, 1 m rod directly,
so the policy must pump energy), with the learning budget cut so the test fits the CI time:
10 basis functions, no GP or policy-optimisation restarts, 40 optimiser iterations, at most 9
learning iterations, stopping at the first success. The success criterion is the configured
one (every immediate cost of the last 1.0 s below 0.2). Seed 0 is fixed. Which learned trial
first succeeds moves with rounding-level changes, because each optimisation's end point
does: seed 0 solved it at the 3rd learned trial when this test was written, at the 4th once
the kernel expectations were computed one output pair at a time (issue 16's threads: the same
J and dJ/dθ to 1e-12 relative), and at the 5th in a fresh install of 2026-12-24 (numpy
2.4.6 with OpenBLAS 0.3.31; trial costs 39.69, 33.61, 35.34, 26.63, 24.89), where seeds 1, 2
and 3 solve it at the 2nd, 3rd and 3rd (measured), and at the 8th with the centred
covariance of docs/maths.md §centred-evaluation (trial costs 39.56, 34.12, 30.95, 27.85,
27.38, 25.00, 17.52, 16.72: near the threshold from the 4th on), seeds 1-3 still at the 2nd,
3rd and 3rd. The test asks for a success within a budget of 9 learning iterations, one more
than the slowest seed measured, not for the trial at which one seed's optimiser arrives.
"""

from __future__ import annotations

from pathlib import Path

from pilco_cli.rundir import RunDir
from pilco_cli.stages.run import run

REPO = Path(__file__).resolve().parents[1]

REDUCED = (
    "policy.n_basis=10",
    "model.restarts=0",
    "optimizer.restarts=0",
    "optimizer.max_iter=40",
    "loop.iterations=9",
    "loop.success.consecutive=1",
)


def test_pendulum_swing_up_is_learned(tmp_path):
    summary = run(
        REPO / "configs" / "pendulum.toml",
        run_dir=tmp_path / "pendulum",
        seed=0,
        overrides=REDUCED,
    )
    assert summary.reason == "solved", summary
    ledger = RunDir.open(tmp_path / "pendulum").ledger
    last = ledger.trials[-1]
    assert last.source == "policy" and last.figures["success"] is True
    # learned from scratch: one random trial, then at most 9 learned trials (the budget)
    assert ledger.trials[0].source == "random" and len(ledger.trials) <= 10
    # the model's prediction agreed with what happened: predicted J near the actual cost
    it = ledger.iterations[max(ledger.iterations)]
    assert abs(it.figures["J"] - last.figures["cost_sum"]) < 0.25 * last.figures["cost_sum"]
