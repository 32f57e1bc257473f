"""The sparse GP through the CLI: model.kind, the auto switch-over, warm starts, kill -9.

Tiny pendulum runs (10 points per trial): ``model.inducing = 15`` makes ``auto`` fit the full GP
at iteration 1 (n = 10) and the sparse one at iteration 2 (n = 20).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from core.gp import GP, neg_log_likelihood, predict
from core.sparse import SparseGP, posterior_mean, residual_inducing
from pilco_cli.artifacts import load_model
from pilco_cli.rundir import RunDir
from tests.cli.conftest import PENDULUM
from tests.cli.test_fit import add_policy_trial, make_run, model_doc
from tests.cli.test_run import DRIVER, check_intact, env, killed_at, npz, ok, stage_state, tiny

AUTO = ("model.kind=auto", "model.inducing=15")

#: test_run's driver with one more pause point: ``fitc``, an evaluation of the FITC likelihood
#: (inside the sparse training).
SPARSE_DRIVER = DRIVER.replace(
    'elif what == "trial":',
    """elif what == "fitc":
    import core.sparse

    real_nll = core.sparse.fitc_nll

    def fitc_nll(*args, **kwargs):
        pause()
        return real_nll(*args, **kwargs)

    core.sparse.fitc_nll = fitc_nll
elif what == "trial":""",
)


def _figures(ledger, it, stage):
    figs = ledger.iterations[it].stages[stage].figures
    return {k: v for k, v in figs.items() if k not in ("seconds", "seconds_sparse")}


@pytest.fixture(scope="module")
def auto_run(tmp_path_factory):
    """``pilco run`` on the pendulum, 2 iterations, model.kind = auto, model.inducing = 15."""
    from typer.testing import CliRunner

    from pilco_cli.app import app

    run = tmp_path_factory.mktemp("sparse") / "ref"
    result = CliRunner().invoke(app, ["run", str(PENDULUM), "--run", str(run), *tiny(*AUTO)])
    assert result.exit_code == 0, result.output
    (run.parent / "stderr.txt").write_text(result.stderr)
    return run


def test_auto_switch_over_end_to_end_and_kill_during_sparse_training(auto_run, tmp_path):
    ref, run = auto_run, tmp_path / "K"
    # iteration 1: n = 10 <= 15, the full GP; iteration 2: n = 20 > 15, the sparse one
    d1, d2 = model_doc(ref, 1), model_doc(ref, 2)
    assert d1["model_kind"] == "full" and "M" not in d1 and d1["n"] == 10
    assert d2["model_kind"] == "sparse" and d2["M"] == 15 and d2["n"] == 20
    assert isinstance(load_model(ref / "iter-001" / "model.npz"), GP)
    sp = load_model(ref / "iter-002" / "model.npz")
    assert isinstance(sp, SparseGP) and sp.U.shape == (15, 4)
    # the recorded NLLs: FITC per output, the full GP's at its own hyperparameters (recorded:
    # the FITC training moved the sparse model's), the gap
    nll = sp.neg_log_likelihoods()
    np.testing.assert_allclose([d2["nll"][o] for o in d2["output_names"]], nll, rtol=1e-12)
    H = np.asarray(d2["fit"]["sparse"]["hyp_full"])
    assert H.shape == (2, 6) and not np.allclose(H, sp.hyp_matrix())
    full = [neg_log_likelihood(H[a], sp.X, sp.Y[:, a], grad=False)[0] for a in range(2)]
    np.testing.assert_allclose([d2["nll_full"][o] for o in d2["output_names"]], full, rtol=1e-9)
    assert abs(d2["nll_gap"] - (nll.sum() - sum(full))) < 1e-9
    assert d2["fit"]["model_kind"] == "sparse" and d2["fit"]["sparse"]["init"] == "residual"
    assert d2["fit"]["sparse"]["hyp_subset"] is None and d2["fit"]["sparse"]["n_evals"] > 1
    figs = RunDir.open(ref).ledger.iterations[2].stages["fit"].figures
    assert figs["model_kind"] == "sparse" and figs["M"] == 15
    assert figs["nll_gap"] == d2["nll_gap"] and figs["seconds_sparse"] >= 0
    # the fit's end line (stderr off a terminal) names the gap of a sparse model only
    ends = [x for x in (ref.parent / "stderr.txt").read_text().splitlines() if " fit: done " in x]
    assert len(ends) == 2 and ends[0].endswith("(summed over the outputs)"), ends
    assert ends[1].endswith(
        f"; sparse, M = 15: NLL gap to the full GP (sparse - full) {d2['nll_gap']:.4g}"
    )
    assert RunDir.open(ref).ledger.iterations[1].stages["fit"].figures["model_kind"] == "full"
    # the policy of iteration 2 was optimised on the sparse model (GPBlock, moment matching)
    assert stage_state(RunDir.open(ref).ledger, 2, "optimize") == "done"

    # kill -9 at the 10th FITC evaluation of iteration 2's sparse training, then resume
    first = ["run", PENDULUM, "--run", run, *tiny(*AUTO)]
    killed_at(tmp_path, first, "fitc", 10, driver=SPARSE_DRIVER)
    ledger = check_intact(run)
    assert stage_state(ledger, 1, "rollout") == "done"
    assert stage_state(ledger, 2, "fit") == "running"
    assert not (run / "iter-002" / "model.npz").exists()
    r = subprocess.run(
        [sys.executable, "-c", DRIVER, "run", str(run)],
        env=env(PAUSE_MARKER=str(tmp_path / "never"), PAUSE_ON="none", PAUSE_AT="0"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, (r.stdout, r.stderr)
    a, b = check_intact(run), check_intact(ref)
    for it in (1, 2):
        for name in ("model.npz", "policy.npz"):
            x, y = npz(run / f"iter-00{it}" / name), npz(ref / f"iter-00{it}" / name)
            assert x.keys() == y.keys()
            for k in x:
                assert np.array_equal(x[k], y[k]), (it, name, k)
        assert _figures(a, it, "fit") == _figures(b, it, "fit")


def test_sparse_kind_subset_warm_start_and_force(cli, tmp_path):
    """kind = sparse, M = 6 < n: a hyperparameter subset (n = 10 > 8), then a warm start."""
    run = make_run(cli, tmp_path, "model.kind=sparse", "model.inducing=6", "model.hyp_subset=8")
    out = ok(cli("fit", run))
    assert "hyperparameters on a random subset of 8 points" in out
    assert "pseudo-inputs: 6 shared by 4 output(s): FITC NLL" in out, out
    doc = model_doc(run, 1)
    assert doc["model_kind"] == "sparse" and doc["M"] == 6
    assert doc["fit"]["sparse"]["hyp_subset"] == 8
    sp = load_model(run / "iter-001" / "model.npz")
    H = np.asarray(doc["fit"]["sparse"]["hyp_full"])  # the full GP's, from the subset
    full = [neg_log_likelihood(H[a], sp.X, sp.Y[:, a], grad=False)[0] for a in range(4)]
    np.testing.assert_allclose([doc["nll_full"][o] for o in doc["output_names"]], full, rtol=1e-9)
    # refitting reproduces the model exactly
    before = npz(run / "iter-001" / "model.npz")
    ok(cli("fit", run, "--force"))
    after = npz(run / "iter-001" / "model.npz")
    assert all(np.array_equal(before[k], after[k]) for k in before)
    # iteration 2: the default holds the pseudo-inputs, so they are selected afresh from the
    # 20 points (the hyperparameters start warm from iteration 1's)
    add_policy_trial(run, 1)
    out = ok(cli("fit", run))
    assert "(residual selection)" in out
    doc2 = model_doc(run, 2)
    assert doc2["fit"]["sparse"]["init"] == "residual" and doc2["fit"]["init"]["kind"] == "warm"
    assert doc2["M"] == 6 and doc2["n"] == 20
    sp2 = load_model(run / "iter-002" / "model.npz")
    H = np.asarray(doc2["fit"]["sparse"]["hyp_full"])
    (F,) = posterior_mean(sp2.X, sp2.Y, H, sp2.X)
    np.testing.assert_array_equal(sp2.U, residual_inducing(sp2.X, F, H, 6))


def test_trained_pseudo_inputs_start_warm(cli, tmp_path):
    """inducing_train = 'pseudo_inputs': iteration 2 starts from iteration 1's pseudo-inputs."""
    sets = ("model.kind=sparse", "model.inducing=6", "model.inducing_train=pseudo_inputs")
    run = make_run(cli, tmp_path, *sets)
    ok(cli("fit", run))
    U1 = load_model(run / "iter-001" / "model.npz").U
    add_policy_trial(run, 1)
    out = ok(cli("fit", run))
    assert "(warm start)" in out
    doc2 = model_doc(run, 2)
    assert doc2["fit"]["sparse"]["init"] == "warm" and doc2["fit"]["init"]["kind"] == "warm"
    U2 = load_model(run / "iter-002" / "model.npz").U
    assert U2.shape == U1.shape and not np.array_equal(U2, U1)  # started there, then trained


@pytest.mark.parametrize(
    "inducing, fraction, n, M",
    [(300, 0.0, 2400, 300), (600, 0.5, 1000, 600), (600, 0.5, 1300, 650), (4, 0.5, 3, 3)],
)
def test_inducing_count(inducing, fraction, n, M):
    from pilco_cli.config import ModelConfig
    from pilco_cli.stages.fit import inducing_count

    mc = ModelConfig(kind="sparse", inducing=inducing, inducing_fraction=fraction)
    assert inducing_count(mc, n) == M


def test_pseudo_inputs_that_grow_with_the_data(cli, tmp_path):
    """model.inducing_fraction = 0.5: M = 5 of n = 10, then 10 of 20; with trained
    pseudo-inputs the grown set starts from the previous ones (completed by selection)."""
    for train in ("hyperparameters", "pseudo_inputs"):
        run = make_run(
            cli,
            tmp_path,
            "model.kind=sparse",
            "model.inducing=4",
            "model.inducing_fraction=0.5",
            f"model.inducing_train={train}",
            name=train,
        )
        ok(cli("fit", run))
        doc = model_doc(run, 1)
        assert (doc["n"], doc["M"]) == (10, 5)
        assert doc["fit"]["inducing_fraction"] == 0.5
        add_policy_trial(run, 1)
        out = ok(cli("fit", run))
        doc2 = model_doc(run, 2)
        assert (doc2["n"], doc2["M"]) == (20, 10)
        assert "M = 10 pseudo-inputs" in out
        assert load_model(run / "iter-002" / "model.npz").U.shape == (10, 6)
        expected = "warm" if train == "pseudo_inputs" else "residual"
        assert doc2["fit"]["sparse"]["init"] == expected
    with pytest.raises(ValueError, match="inducing_fraction"):
        from pilco_cli.config import ModelConfig

        ModelConfig(inducing_fraction=1.0)


def test_sparse_kind_with_few_points_uses_every_input(cli, tmp_path):
    """kind = sparse with n <= M: M = n pseudo-inputs (starting at the training inputs)."""
    run = make_run(cli, tmp_path, "model.kind=sparse", "model.inducing=50")
    ok(cli("fit", run))
    doc = model_doc(run, 1)
    assert doc["model_kind"] == "sparse" and doc["M"] == 10
    json.dumps(doc)  # JSON-clean


def test_report_and_recording_show_the_sparse_model(auto_run, tmp_path):
    import shutil
    import warnings

    from rerun.error_utils import RerunWarning

    from pilco_cli.recording import RECORDING_FILE, build_recording, entity
    from pilco_cli.report import REPORT_DIR, write_report
    from tests.cli.test_recording import read_store, scalars

    run = tmp_path / "copy"
    shutil.copytree(auto_run, run)
    doc = model_doc(run, 2)
    write_report(run)
    summary = json.loads((run / REPORT_DIR / "summary.json").read_text())
    assert summary["model"]["model_kind"] == "sparse" and summary["model"]["M"] == 15
    assert summary["model"]["nll_gap"] == doc["nll_gap"]
    html = (run / REPORT_DIR / "index.html").read_text()
    assert "Sparse GP (FITC) on M = 15 pseudo-inputs; NLL gap (sparse − full GP" in html
    assert f"{doc['nll_gap']:.4g}" in html
    with warnings.catch_warnings():
        warnings.simplefilter("error", RerunWarning)
        build_recording(run)
    store = read_store(run / RECORDING_FILE)
    U = load_model(run / "iter-002" / "model.npz").U
    for j, name in enumerate(doc["input_names"]):
        e = store[entity("model", "training_data", "pseudo_inputs", name)]
        np.testing.assert_array_equal(scalars(e), U[:, j])
        assert e["training_point"] == list(range(15))
        x = store[entity("model", "training_data", "inputs", name)]
        assert x["training_point"] == list(range(20))
    text = store["/model/hyperparameters"]["static"]["TextDocument:text"][0]
    assert "Sparse GP (FITC) on M = 15 pseudo-inputs" in text


def test_benchmark_helpers_on_a_tiny_problem():
    """benchmarks/sparse.py's data, sparse training and accuracy (its figures are not tested)."""
    import argparse

    from tests.cli.test_benchmarks import bench

    b = bench("sparse")
    X, Y = b.transitions(50, seed=0)
    assert X.shape == (50, 6) and Y.shape == (50, 4)
    Xt, Yt = b.transitions(30, seed=1)
    assert not np.isin(Xt[:, 0], X[:, 0]).any()  # other trials
    args = argparse.Namespace(
        M=10,
        hyp_subset=40,
        max_iter=5,
        restarts=0,
        inducing_max_iter=5,
        inducing_init="farthest",
        inducing_train="pseudo_inputs",
        residual_subset=30,
    )
    sp, evals, t_hyp, t_u, peak, n_hyp = b.train_sparse(X, Y, args)
    assert isinstance(sp, SparseGP) and sp.M == 10 and n_hyp == 40 and evals >= 1
    mse, nlpd, worst, e2, var = b.accuracy(sp, Xt, Yt)
    assert mse.shape == nlpd.shape == worst.shape == (4,)
    assert e2.shape == var.shape == (30, 4) and np.allclose(e2.mean(axis=0), mse)
    assert np.all(np.isfinite(nlpd)) and np.all(mse >= 0)
    # the worst trial's share: of 50 held-out transitions the first STEPS = 40 are one trial
    Xt, Yt = b.transitions(50, seed=1)
    mse, nlpd, worst, *_ = b.accuracy(sp, Xt, Yt)
    e2 = (Yt - predict(sp, Xt).mean) ** 2
    first, rest = e2[: b.STEPS].sum(axis=0), e2[b.STEPS :].sum(axis=0)
    assert np.allclose(worst, np.maximum(first, rest) / (first + rest))
    U_trained = sp.U
    args.inducing_max_iter = 0  # the first pseudo-inputs, untrained
    sp, evals, *_ = b.train_sparse(X, Y, args)
    assert evals == 0 and sp.M == 10 and not np.array_equal(sp.U, U_trained)
    assert np.isin(sp.U, X).all(axis=1).all()  # training inputs
    # the residual selection (its mean on a subset of 30 points), hyperparameters trained
    args.inducing_init, args.inducing_train, args.inducing_max_iter = (
        "residual",
        "hyperparameters",
        5,
    )
    sp, evals, *_ = b.train_sparse(X, Y, args)
    assert evals >= 1 and sp.M == 10 and np.isin(sp.U, X).all(axis=1).all()
    args.M = 60  # M >= n: the training inputs, untrained
    sp, evals, *_ = b.train_sparse(X, Y, args)
    assert evals == 0 and np.array_equal(sp.U, X)


def test_benchmark_excess_locates_the_extra_error():
    """benchmarks/sparse.py's excess(): ratios on all and on the "sure" points, and how many
    points carry the sparse model's extra squared error, on a hand-made case."""
    from tests.cli.test_benchmarks import bench

    b = bench("sparse")
    N = 100
    e2_full = np.ones((N, 2))
    var_full = np.tile(np.arange(N, dtype=float)[:, None], (1, 2))  # point 99 least sure
    e2_sparse = e2_full.copy()
    e2_sparse[99, 0] = 41.0  # output 0: one unsure point carries +40 of excess
    e2_sparse[:, 1] = 0.5  # output 1: the sparse model is better everywhere
    e2_sparse[[10, 20], 0] = [1.5, 0.5]  # and output 0 has +0.5 and -0.5 among sure points
    ratio_all, ratio_sure, carriers = b.excess(e2_full, var_full, e2_sparse, sure=98.0)
    assert np.allclose(ratio_all, [140.0 / 100.0, 0.5])
    # the 98th percentile of 0..99 is 97.02: points 0..97 are sure
    assert np.allclose(ratio_sure, [98.0 / 98.0, 0.5])
    # the excess is 40 + 0.5 - 0.5 = 40, and point 99 alone carries it
    assert carriers.tolist() == [1, 0]


def test_untrained_pseudo_inputs(cli, tmp_path):
    """model.inducing_max_iter = 0: the first pseudo-inputs (training inputs, by the default
    residual selection) and the full GP's hyperparameters are kept as they are, no FITC
    evaluation, whatever model.inducing_train says; the same run with training changes the
    model."""
    docs, models = {}, {}
    for its, train in ((0, "joint"), (20, "pseudo_inputs")):
        run = make_run(
            cli,
            tmp_path,
            "model.kind=sparse",
            "model.inducing=6",
            f"model.inducing_max_iter={its}",
            f"model.inducing_train={train}",
            name=f"R{its}",
        )
        ok(cli("fit", run))
        docs[its] = model_doc(run, 1)["fit"]["sparse"]
        models[its] = load_model(run / "iter-001" / "model.npz")
    d0, sp = docs[0], models[0]
    assert (d0["n_evals"], d0["max_iter"], d0["init"]) == (0, 0, "residual")
    assert (d0["train"], docs[20]["train"]) == ("none", "pseudo_inputs")  # what was trained
    assert d0["objective"] == d0["objective_start"]
    assert isinstance(sp, SparseGP) and sp.M == 6
    rows = {tuple(x) for x in sp.X}
    assert all(tuple(u) in rows for u in sp.U)  # training inputs, as selected
    assert docs[20]["n_evals"] >= 1 and docs[20]["objective"] < docs[20]["objective_start"]
    assert np.array_equal(models[20].X, sp.X) and not np.array_equal(models[20].U, sp.U)
    np.testing.assert_array_equal(models[20].hyp_matrix(), sp.hyp_matrix())  # both the full GP's


def test_joint_training_of_pseudo_inputs_and_hyperparameters(cli, tmp_path):
    run = make_run(
        cli, tmp_path, "model.kind=sparse", "model.inducing=6", "model.inducing_train=joint"
    )
    ok(cli("fit", run))
    doc = model_doc(run, 1)
    assert doc["fit"]["sparse"]["train"] == "joint"
    sp = load_model(run / "iter-001" / "model.npz")
    # the hyperparameters moved away from the full GP's (whose NLL nll_full records)
    full = [
        neg_log_likelihood(sp.hyp_matrix()[a], sp.X, sp.Y[:, a], grad=False)[0] for a in range(4)
    ]
    assert not np.allclose(full, [doc["nll_full"][o] for o in doc["output_names"]])
    assert doc["fit"]["sparse"]["objective"] <= doc["fit"]["sparse"]["objective_start"]


def test_residual_selection_and_hyperparameter_training(cli, tmp_path):
    """model.inducing_init = 'residual': the pseudo-inputs are core.sparse's greedy selection
    on the full GP's posterior mean (checked against it, untrained); inducing_train =
    'hyperparameters' then holds them and moves the hyperparameters only."""
    sets = ("model.kind=sparse", "model.inducing=6", "model.inducing_init=residual")
    run0 = make_run(cli, tmp_path, *sets, "model.inducing_max_iter=0", name="R0")
    runh = make_run(cli, tmp_path, *sets, "model.inducing_train=hyperparameters", name="RH")
    ok(cli("fit", run0))
    ok(cli("fit", runh))
    sp0 = load_model(run0 / "iter-001" / "model.npz")
    sph = load_model(runh / "iter-001" / "model.npz")
    H = sp0.hyp_matrix()  # untrained: the full GP's hyperparameters
    (F,) = posterior_mean(sp0.X, sp0.Y, H, sp0.X)
    np.testing.assert_array_equal(sp0.U, residual_inducing(sp0.X, F, H, 6))
    doc0, doch = model_doc(run0, 1)["fit"]["sparse"], model_doc(runh, 1)["fit"]["sparse"]
    assert (doc0["init"], doch["init"], doch["train"]) == (
        "residual",
        "residual",
        "hyperparameters",
    )
    np.testing.assert_array_equal(sph.U, sp0.U)  # held
    assert not np.allclose(sph.hyp_matrix(), H)
    assert doch["objective"] < doch["objective_start"]


def test_sparse_check_rebuilds_the_runs_model_and_its_prediction(auto_run, capsys):
    """benchmarks/sparse_check.py on iteration 2 of the auto run (M = 15 of n = 20): the
    run's model gives the recorded gap and the optimiser's J; the full GP has no gap; M = n
    pseudo-inputs (the training inputs themselves) are the full GP up to the ridge, and few are
    visibly worse; FITC training does not raise the NLL; bad specs are refused."""
    from tests.cli.test_benchmarks import bench

    b = bench("sparse_check")
    models = ["run", "train+3", "extend:20", "farthest:20", "farthest:4", "farthest:4+3", "full"]
    header, table = b.rows(auto_run, 2, models)
    assert "n = 20, D = 4, E = 2, M = 15" in header
    got = {spec: (nll, gap, J) for spec, nll, gap, J, _ in table}
    assert list(got) == models
    doc = model_doc(auto_run, 2)
    figures = RunDir.open(auto_run).ledger.iterations[2].figures
    nll, gap, J = got["run"]
    np.testing.assert_allclose(nll, [doc["nll"][o] for o in doc["output_names"]], rtol=1e-12)
    assert gap == pytest.approx(doc["nll_gap"], rel=1e-9, abs=1e-9)
    assert J == pytest.approx(figures["J"], rel=1e-12)
    assert got["full"][1] == 0.0
    # (FITC on U = X equals the full GP only up to the ridge of Kmm, core.sparse.RIDGE: 0.016 here)
    assert abs(got["farthest:20"][1]) < 0.05 and got["farthest:20"][2] == pytest.approx(
        got["full"][2], rel=1e-4
    )
    assert got["extend:20"][2] == pytest.approx(got["full"][2], rel=1e-3)
    # FITC training from the same start, with the same (the full GP's) hyperparameters; this
    # run's fit also trained its hyperparameters, so "run" is not that start
    assert got["farthest:4+3"][0].sum() <= got["farthest:4"][0].sum()
    assert np.isfinite(got["train+3"][0]).all()
    assert got["farthest:4"][1] > 0.1  # 4 pseudo-inputs of 20 points: visibly worse
    for bad in ("nearest:5", "run+3", "full:10", "train:20+1", "farthest", "extend:15"):
        with pytest.raises(SystemExit, match="expected run|must exceed"):
            next(b.rows(auto_run, 2, [bad])[1])
    with pytest.raises(SystemExit, match="iter-009/model.json does not exist.*pilco status"):
        b.rows(auto_run, 9, ["run"])


def test_sparse_check_takes_the_full_gps_hyperparameters_of_an_older_model(
    auto_run, tmp_path, capsys
):
    """A model.json without ``fit.sparse.hyp_full`` (written before pilco recorded it): where
    the fit trained only the pseudo-inputs the full GP's hyperparameters are the model's own;
    where it trained the hyperparameters too, sparse_check says they are not known."""
    from tests.cli.test_benchmarks import bench

    b = bench("sparse_check")
    run = tmp_path / "old"
    shutil.copytree(auto_run, run)
    path = run / "iter-002" / "model.json"
    doc = json.loads(path.read_text())
    del doc["fit"]["sparse"]["hyp_full"]
    path.write_text(json.dumps(doc))
    with pytest.raises(SystemExit, match="hyp_full is missing .* trained the hyperparameters"):
        b.rows(run, 2, ["full"])
    doc["fit"]["sparse"]["train"] = "pseudo_inputs"
    path.write_text(json.dumps(doc))
    run_gp = load_model(run / "iter-002" / "model.npz")
    ((spec, nll, gap, J, _),) = b.rows(run, 2, ["full"])[1]
    own = GP(run_gp.X, run_gp.Y, run_gp.log_ell, run_gp.log_sf, run_gp.log_sn)
    np.testing.assert_array_equal(nll, own.neg_log_likelihoods())
    assert gap == 0.0 and np.isfinite(J)
