"""End to end at reduced sizes: one learning iteration of each two-link scenario.

For configs/double_pendulum.toml, pendubot.toml and cart_double_pendulum.toml, with the
learning budget cut to fit the CI time (10-step trials, 5 basis functions, no GP restarts,
20 GP and 5 policy line searches): `pilco run` for one iteration (random trial, fit, optimize,
rollout), `pilco report`, the rerun recording that `pilco view` opens (its 3D replay of both
links), `pilco export` evaluated with numpy alone, and `pilco import` of a CSV of the trial.
Each scenario asserts the artifacts exist and have the shapes of its D states, 2 angles and
F controls. (Learning the tasks is out of the CI budget; see README.)
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from core.export import load_policy_file
from pilco_cli.app import app
from pilco_cli.recording import RECORDING_FILE, build_recording
from pilco_cli.rundir import RunDir
from pilco_cli.trials import read_trial
from tests.cli.test_recording import read_store

REPO = Path(__file__).resolve().parents[1]

#: name: (D, F, link lengths, reduced horizon in s (10 steps))
SCENARIOS = {
    "double_pendulum": (4, 2, (0.5, 0.5), 1.0),
    "pendubot": (4, 1, (0.5, 0.5), 0.5),
    "cart_double_pendulum": (6, 1, (0.6, 0.6), 0.5),
}


def _cli(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, (result.output, result.exception)
    return result


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_one_iteration_report_view_export_import(name, tmp_path):
    D, F, links, horizon = SCENARIOS[name]
    D_aug, H = D + 2, 10
    run_dir = tmp_path / name
    reduced = [
        f"system.horizon={horizon}",
        f"loop.success.window_s={horizon / 2}",
        "policy.n_basis=5",
        "policy.init_log_lengthscales=[" + ", ".join(["0.0"] * D_aug) + "]",
        "model.restarts=0",
        "model.max_iter=20",
        "optimizer.max_iter=5",
    ]
    sets = [a for item in reduced for a in ("--set", item)]
    # 1) one iteration: random trial, fit, optimize, rollout
    _cli("run", REPO / "configs" / f"{name}.toml", "--run", run_dir, "--iterations", "1", *sets)
    rd = RunDir.open(run_dir)
    ledger = rd.ledger
    assert [t.source for t in ledger.trials] == ["random", "policy"]
    it = ledger.iterations[1]
    assert all(it.stages[s].state == "done" for s in ("fit", "optimize", "rollout"))
    for trial_rec in ledger.trials:
        trial = read_trial(run_dir / "trials" / f"trial-{trial_rec.index:03d}.mcap")
        assert trial.states.shape == (H + 1, D) and trial.controls.shape == (H, F)
    it_dir = run_dir / "iter-001"
    model = np.load(it_dir / "model.npz")
    assert model["X"].shape == (H, D_aug + F) and model["Y"].shape == (H, D)  # the random trial
    assert model["log_ell"].shape == (D, D_aug + F)
    policy = np.load(it_dir / "policy.npz")
    assert policy["centres"].shape == (5, D_aug) and policy["targets"].shape == (5, F)
    pred = np.load(it_dir / "prediction.npz")
    assert pred["mu"].shape == (H + 1, D) and pred["Sigma"].shape == (H + 1, D, D)
    assert np.isfinite(pred["J"]) and 0.0 < float(pred["J"]) <= H
    # 2) the report: one plot per state, the summary
    _cli("report", run_dir)
    summary = json.loads((run_dir / "report" / "summary.json").read_text())
    assert (run_dir / "report" / "index.html").is_file()
    assert (run_dir / "report" / "prediction-iter-001.png").is_file()
    assert summary  # written and valid JSON
    # 3) the recording that `pilco view` opens: every state and control, both links replayed
    path = build_recording(run_dir)
    assert path == run_dir / RECORDING_FILE
    store = read_store(path)
    root = "/trials/trial-001"  # the policy's trial (trial-000 is the random one)
    state_names = _state_names(name)
    for s in state_names:
        assert f"{root}/state/{s}" in store, s
    for c in _control_names(name):
        assert f"{root}/control/{c}" in store, c
    for body in ("link1", "link2"):
        assert f"{root}/replay/{body}" in store
    trial = read_trial(run_dir / "trials" / "trial-001.mcap")
    tip = np.array(store[f"{root}/replay/tip"]["rows"]["Points3D:positions"])[:, 0]
    th1, th2 = trial.states[:, -2], trial.states[:, -1]
    cart = trial.states[:, 0] if name == "cart_double_pendulum" else 0.0 * th1
    want = np.stack(
        [
            cart + links[0] * np.sin(th1) + links[1] * np.sin(th2),
            0.0 * th1,
            -links[0] * np.cos(th1) - links[1] * np.cos(th2),
        ],
        axis=1,
    )
    np.testing.assert_allclose(tip, want, atol=1e-5)
    # 4) export: the policy file evaluated with numpy alone, every control within its bound
    out = tmp_path / "policy.json"
    _cli("export", run_dir, "--out", out)
    u = load_policy_file(out)(trial.states[3])
    u_max = np.array(_u_max(name))
    assert u.shape == (F,) and np.all(np.abs(u) <= u_max)
    # 5) import: the trial as a CSV into a fresh run of the same config
    csv_path = tmp_path / "trial.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", *state_names, *_control_names(name)])
        for k in range(H + 1):
            controls = list(trial.controls[k]) if k < H else [""] * F
            w.writerow([trial.t[k], *trial.states[k], *controls])
    other = tmp_path / "imported"
    _cli("init", REPO / "configs" / f"{name}.toml", "--run", other, *sets)
    _cli("import", other, csv_path)
    (imported,) = RunDir.open(other).ledger.trials
    assert imported.source == "imported"
    back = read_trial(other / "trials" / f"trial-{imported.index:03d}.mcap")
    np.testing.assert_array_equal(back.states, trial.states)
    np.testing.assert_array_equal(back.controls, trial.controls)


def _state_names(name: str) -> tuple[str, ...]:
    angles = ("theta1_dot", "theta2_dot", "theta1", "theta2")
    return ("x", "x_dot", *angles) if name == "cart_double_pendulum" else angles


def _control_names(name: str) -> tuple[str, ...]:
    return {"double_pendulum": ("torque1", "torque2"), "pendubot": ("torque",)}.get(
        name, ("force",)
    )


def _u_max(name: str) -> list[float]:
    return {"double_pendulum": [2.0, 2.0], "pendubot": [3.5]}.get(name, [20.0])
