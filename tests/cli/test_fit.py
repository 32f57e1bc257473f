"""`pilco fit` through the CLI, on short cart-pole trials (10 steps, few L-BFGS-B iterations)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from core.dataset import training_data
from core.gp import GP, predict
from core.gp import fit as gp_fit
from pilco_cli.artifacts import load_model, training_set_hash
from pilco_cli.rundir import RunDir, TrialRecord, now
from pilco_cli.trials import TrialInfo, read_trial, write_trial
from tests.cli.conftest import CARTPOLE, user_error

FAST = ("system.horizon=1.0", "model.restarts=0", "model.max_iter=20")
OUTPUTS = ["d_x", "d_x_dot", "d_theta_dot", "d_theta"]


def make_run(cli, tmp_path, *sets, name="R", collect=True):
    """A cart-pole run with one 10-step random trial."""
    run = tmp_path / name
    args = ["init", CARTPOLE, "--run", run]
    for item in (*FAST, *sets):
        args += ["--set", item]
    assert cli(*args).exit_code == 0
    if collect:
        r = cli("collect", run, "--random")
        assert r.exit_code == 0, r.output
    return run


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def model_doc(run, it=1):
    return json.loads((run / f"iter-{it:03d}" / "model.json").read_text())


def add_policy_trial(run, iteration):
    """Record a copy of trial 0 as the rollout trial of ``iteration`` (a stand-in)."""
    rd = RunDir.open(run)
    k = rd.next_trial_index()
    shutil.copy(rd.trial_path(0), rd.trial_path(k))
    rd.add_trial(
        TrialRecord(
            index=k,
            file=rd.relative(rd.trial_path(k)),
            source="policy",
            iteration=iteration,
            steps=10,
            recorded=now(),
        )
    )


def test_fit_random_trials_writes_a_model_that_loads_back(cli, tmp_path):
    run = make_run(cli, tmp_path)
    out = ok(cli("fit", run))
    for needle in ("iteration 1: fitting 4 GP output(s) on n = 10", "data-scaled start"):
        assert needle in out, out
    for a, name in enumerate(OUTPUTS):
        assert f"output {a + 1}/4 {name}: NLL" in out
    for needle in ("ℓ[sin(theta)]", "ℓ[force]", "signal std", "SNR", "NLL", "wrote iter-001"):
        assert needle in out, out
    path = run / "iter-001" / "model.npz"
    doc = model_doc(run)
    # the training set, rebuilt here from the trial file (angle theta = state 3)
    tr = read_trial(run / "trials" / "trial-000.mcap")
    X, Y = training_data([(tr.states, tr.controls)], (3,), (0, 1, 2, 3))
    raw = arrays(path)
    assert np.array_equal(raw["X"], X) and np.array_equal(raw["Y"], Y)
    assert doc["data_sha256"] == training_set_hash(X, Y)
    assert (doc["kind"], doc["format_version"], doc["n"], doc["D"], doc["E"]) == (
        "pilco.gp",
        2,
        10,
        6,
        4,
    )
    assert doc["input_names"] == ["x", "x_dot", "theta_dot", "sin(theta)", "cos(theta)", "force"]
    assert doc["output_names"] == OUTPUTS and doc["targets"] == ["x", "x_dot", "theta_dot", "theta"]
    assert doc["angle_indices"] == [3] and doc["trials"] == ["trials/trial-000.mcap"]
    assert doc["hyperparameters"]["d_theta/log_ell/sin(theta)"] == raw["log_ell"][3, 3]
    assert doc["fit"]["init"] == {"kind": "data_scaled"} and doc["fit"]["restarts"] == 0
    # the model rebuilt from the raw arrays: same predictions, same NLL and SNR as recorded
    rebuilt = GP(raw["X"], raw["Y"], raw["log_ell"], raw["log_sf"], raw["log_sn"])
    gp = load_model(path)
    x = X + 0.05
    p, q = predict(gp, x), predict(rebuilt, x)
    assert np.array_equal(p.mean, q.mean) and np.array_equal(p.var, q.var)
    nll = rebuilt.neg_log_likelihoods()
    assert np.allclose([doc["nll"][o] for o in OUTPUTS], nll, rtol=1e-12, atol=0)
    assert np.allclose([doc["snr"][o] for o in OUTPUTS], rebuilt.snr, rtol=1e-12, atol=0)
    # the ledger
    ledger = RunDir.open(run).ledger
    rec = ledger.iterations[1].stages["fit"]
    assert rec.state == "done" and rec.started and rec.finished
    assert rec.figures["n"] == 10 and set(rec.figures["nll"]) == set(OUTPUTS)
    assert rec.figures["data_sha256"] == doc["data_sha256"] and rec.figures["seconds"] >= 0
    figs = ledger.iterations[1].figures
    assert figs["train_n"] == 10 and figs["train_nll"] == pytest.approx(nll.sum(), rel=1e-12)


def test_one_output_at_a_time_equals_one_fit_over_all(cli, tmp_path):
    """With restarts the generator is shared in output order: same as core.gp.fit on all."""
    run = make_run(cli, tmp_path, "model.restarts=2")
    ok(cli("fit", run))
    raw = arrays(run / "iter-001" / "model.npz")
    rd = RunDir.open(run)
    gp, _ = gp_fit(raw["X"], raw["Y"], rng=rd.rng("fit", 1), restarts=2, max_iter=20)
    got = load_model(run / "iter-001" / "model.npz").hyp_matrix()
    assert np.allclose(got, gp.hyp_matrix(), rtol=1e-9, atol=1e-12)
    assert model_doc(run)["fit"]["restarts"] == 2


def test_idempotent_force_and_reproducible(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("fit", run))
    path = run / "iter-001" / "model.npz"
    before, rec = path.read_bytes(), RunDir.open(run).ledger.iterations[1].stages["fit"]
    out = ok(cli("fit", run))
    assert "iter-001/model.npz is up to date (n = 10" in out and "--force refits" in out
    assert "fitting" not in out and path.read_bytes() == before
    assert RunDir.open(run).ledger.iterations[1].stages["fit"] == rec
    out = ok(cli("fit", run, "--force"))
    assert "refitting iter-001/model.npz (--force)" in out and "output 4/4" in out
    again = arrays(path)
    for k, v in arrays_from(before).items():
        assert np.array_equal(again[k], v), k
    # another run with the same seed gives the same model; another seed another one
    other = make_run(cli, tmp_path, name="S")
    ok(cli("fit", other))
    assert np.array_equal(arrays(other / "iter-001" / "model.npz")["log_ell"], again["log_ell"])
    third = make_run(cli, tmp_path, "run.seed=1", name="T")
    ok(cli("fit", third))
    assert not np.array_equal(arrays(third / "iter-001" / "model.npz")["X"], again["X"])


def arrays_from(data: bytes):
    import io

    with np.load(io.BytesIO(data)) as z:
        return {k: z[k] for k in z.files}


def test_refit_after_new_trials(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("fit", run))
    old = model_doc(run)["data_sha256"]
    ok(cli("collect", run, "--random", "--trials", 1))
    out = ok(cli("fit", run))
    assert "the trials changed since iter-001/model.npz was fitted (n = 10 → 20" in out
    assert old[:12] in out and "refitting" in out
    doc = model_doc(run)
    assert doc["n"] == 20 and doc["data_sha256"] != old
    assert doc["trials"] == ["trials/trial-000.mcap", "trials/trial-001.mcap"]
    assert RunDir.open(run).ledger.iterations[1].figures["train_n"] == 20
    assert "up to date" in ok(cli("fit", run))


def test_user_errors(cli, tmp_path):
    user_error(cli("fit", tmp_path / "none"), "is not a run directory")
    run = make_run(cli, tmp_path, collect=False)
    user_error(cli("fit", run), "has no trials", f"pilco collect {run} --random` first")
    assert not (run / "iter-001").exists()
    ok(cli("collect", run, "--random"))
    user_error(
        cli("fit", run, "--iteration", 2),
        "cannot fit iteration 2 yet: no rollout is complete, so the next model is iteration 1",
    )
    assert cli("fit", run, "--iteration", 0).exit_code == 2  # typer's range check
    # a trial of another system in the run
    rd = RunDir.open(run)
    info = TrialInfo("other", 0.1, 0, "imported", ("a", "b", "c", "d"), ("u",), (1.0,))
    write_trial(rd.trial_path(1), np.zeros((3, 4)), np.zeros((2, 1)), info)
    rd.add_trial(
        TrialRecord(
            index=1, file="trials/trial-001.mcap", source="imported", steps=2, recorded=now()
        )
    )
    user_error(cli("fit", run), "trial-001.mcap: its states [a, b, c, d]", "not those of the run")
    (run / "trials" / "trial-001.mcap").write_bytes(b"broken")
    user_error(cli("fit", run), "trial-001.mcap cannot be read as an MCAP trial")
    assert RunDir.open(run).ledger.iterations == {}


def test_penalty_ranges_must_exceed_one(cli, tmp_path):
    run = make_run(cli, tmp_path, "model.snr_max=0.5")
    user_error(cli("fit", run), "model.snr_max = 0.5 must be greater than 1")
    run = make_run(cli, tmp_path, "model.lengthscale_max_factor=1.0", name="S")
    user_error(cli("fit", run), "model.lengthscale_max_factor = 1.0 must be greater than 1")


def test_iterations_policy_trials_and_warm_start(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("fit", run))
    add_policy_trial(run, 1)  # what `pilco rollout` of iteration 1 records
    out = ok(cli("fit", run))
    assert "iteration 2: fitting" in out and "n = 20" in out
    assert "warm start from iter-001/model.npz" in out
    doc1, doc2 = model_doc(run, 1), model_doc(run, 2)
    assert doc2["trials"] == ["trials/trial-000.mcap", "trials/trial-001.mcap"]
    assert doc2["fit"]["init"] == {
        "kind": "warm",
        "iteration": 1,
        "file": "iter-001/model.npz",
        "arrays_sha256": doc1["arrays_sha256"],
    }
    assert RunDir.open(run).ledger.iterations[2].stages["fit"].figures["warm_start"] is True
    # iteration 1 is trained without the rollout trial of iteration 1: still up to date
    assert "iteration 1: iter-001/model.npz is up to date (n = 10" in ok(
        cli("fit", run, "--iteration", 1)
    )
    # the warm-started fit reproduces
    first = arrays(run / "iter-002" / "model.npz")
    ok(cli("fit", run, "--iteration", 2, "--force"))
    for k, v in arrays(run / "iter-002" / "model.npz").items():
        assert np.array_equal(v, first[k]), k
    user_error(cli("fit", run, "--iteration", 3), "the last complete rollout is of iteration 1")


def _truncate(p):
    p.write_bytes(p.read_bytes()[:100])


def _bad_version(p):
    doc = json.loads(p.with_suffix(".json").read_text())
    p.with_suffix(".json").write_text(json.dumps({**doc, "format_version": 7}))


def _bad_shape(p):
    a = arrays(p)
    a["log_ell"] = a["log_ell"][:, :5]
    np.savez(p, **a)


@pytest.mark.parametrize(
    "damage, needle",
    [
        (_truncate, "iter-001/model.npz: cannot be read: truncated or corrupt"),
        (lambda p: p.unlink(), "iter-001/model.npz: missing"),
        (_bad_version, "iter-001/model.json: format version 7 (written by a newer pilco)"),
        (_bad_shape, "iter-001/model.npz: array log_ell has shape (4, 5), expected (E, D)"),
    ],
    ids=["truncated", "missing", "version", "shape"],
)
def test_damaged_previous_model_stops_the_warm_start(cli, tmp_path, damage, needle):
    run = make_run(cli, tmp_path)
    ok(cli("fit", run))
    path = run / "iter-001" / "model.npz"
    damage(path)
    with pytest.raises(Exception) as e:  # load_model directly
        load_model(path)
    assert needle in str(e.value) and type(e.value).__name__ == "UserError"
    add_policy_trial(run, 1)
    user_error(
        cli("fit", run),
        needle,
        "the warm start of iteration 2 needs it",
        f"pilco fit {run} --iteration 1 --force",
    )
    assert not (run / "iter-002" / "model.npz").exists()
    assert 2 not in RunDir.open(run).ledger.iterations
    # remaking iteration 1 as told repairs it
    ok(cli("fit", run, "--iteration", 1, "--force"))
    assert "warm start from iter-001" in ok(cli("fit", run))


def test_damaged_own_model_is_refitted(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("fit", run))
    _truncate(run / "iter-001" / "model.npz")
    out = ok(cli("fit", run))
    assert "iter-001/model.npz is unusable, refitting" in out and "truncated or corrupt" in out
    assert load_model(run / "iter-001" / "model.npz").n == 10


def test_interrupted_write_is_detected_and_redone(cli, tmp_path, monkeypatch):
    """New model.npz, old model.json (crash between the two writes): never taken as done."""
    import pilco_cli.artifacts as artifacts

    run = make_run(cli, tmp_path)
    ok(cli("fit", run))
    ok(cli("collect", run, "--random", "--trials", 1))

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(artifacts, "atomic_write_text", crash)
    r = cli("fit", run)
    assert r.exit_code == 1 and isinstance(r.exception, OSError)
    assert RunDir.open(run).ledger.iterations[1].stages["fit"].state == "pending"
    with pytest.raises(Exception, match="its arrays do not match model.json"):
        load_model(run / "iter-001" / "model.npz")
    monkeypatch.undo()
    out = ok(cli("fit", run))
    assert "up to date" not in out and "output 4/4" in out
    assert load_model(run / "iter-001" / "model.npz").n == 20


def test_status_shows_the_fit(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("fit", run))
    out = ok(cli("status", run))
    figs = RunDir.open(run).ledger.iterations[1].figures
    row = next(line for line in out.splitlines() if "│ fit " in line)
    assert "│ 1 " in row and "done" in row
    assert "train_nll" in out and "train_n" in out and f"{figs['train_nll']:.4g}" in out
