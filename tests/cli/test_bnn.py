"""``model.kind = "bnn"`` (DeepPILCO) through the CLI: a tiny pendulum run end to end, resumed,
re-fitted and re-optimised bit for bit, the model artifact's round trip and damage, the
report and the recording, the config's refusals, and the error without JAX."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from pilco_cli.artifacts import (
    load_bnn,
    load_policy,
    load_prediction,
    read_bnn,
    read_model,
    save_bnn,
)
from pilco_cli.errors import UserError
from pilco_cli.rundir import RunDir
from tests.cli.conftest import PENDULUM, user_error
from tests.cli.test_run import assert_same_run, ok, tiny

#: The tiny pendulum of tests/cli/test_run.py (1 s trials, 2 iterations) with a small network,
#: short training and few Adam steps.
BNN = (
    "model.kind=bnn",
    "bnn.hidden=[16, 16]",
    "bnn.train_steps=150",
    "bnn.batch_size=16",
    "bnn.particles=8",
    "bnn.policy_steps=8",
    "optimizer.restarts=0",
)


def test_run_with_bnn_end_to_end_and_resumed(cli, tmp_path, monkeypatch):
    ref, run = tmp_path / "ref", tmp_path / "R"
    out = ok(cli("run", PENDULUM, "--run", ref, *tiny(*BNN)))
    assert "stopped after 2 iteration(s)" in out
    ledger = RunDir.open(ref).ledger
    H, D = 10, 2
    for it in (1, 2):
        d = ref / f"iter-00{it}"
        _, mdoc = read_model(d / "model.npz")  # either kind through the one reader
        assert mdoc["kind"] == "pilco.bnn" and mdoc["model_kind"] == "bnn"
        assert mdoc["hidden"] == [16, 16] and mdoc["fit"]["settings"]["train_steps"] == 150
        fit = ledger.iterations[it].stages["fit"].figures
        assert fit["model_kind"] == "bnn" and fit["train_mse"] < 1.0
        arrays, doc = load_prediction(d / "prediction.npz")
        assert arrays["mu"].shape == (H + 1, D) and arrays["Sigma"].shape == (H + 1, D, D)
        assert doc["particles"] == 8 and doc["refit"] is True
        S = arrays["Sigma"]
        assert np.allclose(S, np.swapaxes(S, 1, 2)) and np.linalg.eigvalsh(S).min() >= -1e-12
        _, pdoc = load_policy(d / "policy.npz")
        assert pdoc["optimizer"]["method"] == "Adam" and pdoc["n_evals"] == 9
        assert pdoc["J"] <= pdoc["J0"]
        assert len((d / "optimize.jsonl").read_text().splitlines()) == 9
    # stopped after one iteration and resumed: the same run, bit for bit
    ok(cli("run", PENDULUM, "--run", run, *tiny(*BNN), "--iterations", 1))
    ok(cli("run", run, "--iterations", 2))
    assert_same_run(run, ref, (1, 2))
    # fitting and optimising again rewrite the same arrays
    for stage, name in (("fit", "model.npz"), ("optimize", "policy.npz")):
        before = (ref / "iter-002" / name).read_bytes()
        ok(cli(stage, ref, "--iteration", 2, "--force"))
        assert (ref / "iter-002" / name).read_bytes() == before, stage
    # the report and the recording work
    ok(cli("report", ref))
    html = (ref / "report" / "index.html").read_text(encoding="utf-8")
    assert "BNN model" in html and "Dropout network (DeepPILCO)" in html
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    ok(cli("view", ref))
    assert (ref / "recording.rrd").is_file()


def test_resampled_policy_optimisation_is_recorded_and_reproducible(cli, tmp_path):
    """``bnn.resample``: each Adam step on its own draw and the last parameters kept;
    policy.json says so, the policy differs from the one-draw optimisation's and
    ``optimize --force`` rewrites it bit for bit."""
    one, res = tmp_path / "one", tmp_path / "res"
    for run, extra in ((one, ()), (res, ("bnn.resample=true",))):
        ok(cli("run", PENDULUM, "--run", run, *tiny(*BNN, *extra), "--iterations", 1))
    p_one, doc_one = load_policy(one / "iter-001" / "policy.npz")
    p_res, doc = load_policy(res / "iter-001" / "policy.npz")
    assert doc["resample"] is True and doc_one["resample"] is False
    assert "own random numbers" in doc["message"] and doc["n_evals"] == 9
    assert doc["J0"] == doc_one["J0"]  # the same start on the same fixed draw
    assert not np.array_equal(p_one.params, p_res.params)
    before = (res / "iter-001" / "policy.npz").read_bytes()
    ok(cli("optimize", res, "--iteration", 1, "--force"))
    assert (res / "iter-001" / "policy.npz").read_bytes() == before


def test_cosine_learning_rate_decay_is_applied_and_recorded(cli, tmp_path):
    """``bnn.policy_lr_decay = "cosine"``: policy.json and the stage's output say so, the
    (resampled) policy differs from the constant rate's, ``optimize --force`` rewrites it
    bit for bit; an unknown schedule is refused by name."""
    const, cos = tmp_path / "const", tmp_path / "cos"
    for run, extra in ((const, ()), (cos, ("bnn.policy_lr_decay=cosine",))):
        # resampled: the last iterate is kept, so the schedule shows in the policy
        sets = tiny(*BNN, "bnn.resample=true", *extra)
        ok(cli("run", PENDULUM, "--run", run, *sets, "--iterations", 1))
    p_const, doc_const = load_policy(const / "iter-001" / "policy.npz")
    p_cos, doc = load_policy(cos / "iter-001" / "policy.npz")
    assert doc["optimizer"]["lr_decay"] == "cosine"
    assert doc_const["optimizer"]["lr_decay"] == "constant"
    assert "cosine decay" in doc["message"] and "decay" not in doc_const["message"]
    assert doc["J0"] == doc_const["J0"]
    assert not np.array_equal(p_const.params, p_cos.params)
    before = (cos / "iter-001" / "policy.npz").read_bytes()
    assert "cosine decay to 1 %" in ok(cli("optimize", cos, "--iteration", 1, "--force"))
    assert (cos / "iter-001" / "policy.npz").read_bytes() == before
    user_error(
        cli("init", PENDULUM, "--run", tmp_path / "bad", "--set", "bnn.policy_lr_decay=linear"),
        "policy_lr_decay",
    )


def test_fit_writes_a_bnn_that_round_trips_and_lowers_held_out_error(cli, tmp_path):
    run = tmp_path / "F"
    sets = tiny(*BNN, "bnn.train_steps=400")
    ok(cli("init", PENDULUM, "--run", run, *sets))
    ok(cli("collect", run, "--random", "--trials", 2))
    out = ok(cli("fit", run))
    assert "held-out error" in out
    path = run / "iter-001" / "model.npz"
    arrays, doc = read_bnn(path)
    held = doc["fit"]["heldout"]
    assert held["trained"] < 0.5 * held["untrained"], held
    assert doc["fit"]["loss_end"] < doc["fit"]["loss_start"]
    assert arrays["curve"].shape == (400,)
    net = load_bnn(path)
    # writing the loaded network again gives the same arrays and hash
    doc2 = save_bnn(
        tmp_path / "copy.npz",
        net,
        arrays["X"],
        arrays["Y"],
        arrays["curve"],
        input_names=doc["input_names"],
        output_names=doc["output_names"],
    )
    assert doc2["arrays_sha256"] == doc["arrays_sha256"]
    again = load_bnn(tmp_path / "copy.npz")
    for a, b in zip(net.weights + net.biases, again.weights + again.biases, strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(net.noise_var, again.noise_var) and again.dropout == net.dropout
    # up to date: nothing is trained
    assert "up to date" in ok(cli("fit", run))


def test_a_damaged_bnn_is_one_error_naming_it(cli, tmp_path):
    run = tmp_path / "D"
    ok(cli("init", PENDULUM, "--run", run, *tiny(*BNN)))
    ok(cli("collect", run, "--random"))
    ok(cli("fit", run))
    jpath = run / "iter-001" / "model.json"
    doc = json.loads(jpath.read_text())
    doc["hidden"] = [16, 17]
    jpath.write_text(json.dumps(doc))
    with pytest.raises(UserError, match=r"hidden = \[16, 17\] but the arrays"):
        read_bnn(run / "iter-001" / "model.npz")
    user_error(cli("optimize", run), "model.json", "pilco fit")
    # refitting repairs it
    assert "unusable" in ok(cli("fit", run))
    ok(cli("optimize", run))


@pytest.mark.parametrize(
    ("sets", "needles"),
    [
        (("model.propagation=linearization",), ("model.kind = 'bnn'", "linearization")),
        (
            (
                "safety.enabled=true",
                "safety.constraints=[{state = 'theta_dot', low = -20.0, high = 20.0}]",
            ),
            ("safety.enabled", "model.kind = 'bnn'"),
        ),
        (("bnn.particles=2",), ("bnn.particles = 2", "at least 3")),
        (("model.particle_refit=true",), ("model.particle_refit", "model.propagation")),
        (("bnn.dropout=1.0",), ("bnn.dropout",)),
        (("bnn.hidden=[]",), ("bnn.hidden",)),
    ],
)
def test_config_refusals(cli, tmp_path, sets, needles):
    args = ["init", PENDULUM, "--run", tmp_path / "X", "--set", "model.kind=bnn"]
    for item in sets:
        args += ["--set", item]
    user_error(cli(*args), *needles)
    assert not (tmp_path / "X").exists()


def test_bnn_without_jax_is_one_clear_error(cli, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "jax", None)  # `import jax` now raises ImportError
    res = cli("init", PENDULUM, "--run", tmp_path / "X", "--set", "model.kind=bnn")
    err = user_error(res, "model.kind = 'bnn'", "needs JAX", "pip install 'pilco[deep]'")
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "X").exists()
