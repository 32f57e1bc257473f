"""`pilco optimize` through the CLI, on a short cart-pole run (1.0 s trials, 10 basis functions)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import pilco_cli.stages.optimize as optimize_stage
from core.learn import improve_policy
from core.policy import LinearPolicy, RBFPolicy
from pilco_cli.artifacts import load_curvature, load_model, load_policy, load_prediction
from pilco_cli.build import initial_policy, policy_problem
from pilco_cli.health import check_run
from pilco_cli.rundir import RunDir
from pilco_cli.systems import build_system
from tests.cli.conftest import CARTPOLE, user_error

FAST = (
    "system.horizon=1.0",
    "model.restarts=0",
    "optimizer.restarts=0",  # one start per optimisation; restarts have their own test
    "optimizer.init_std_scale=1.0",  # J is the trials' distribution's; the scale has its test
    "model.max_iter=20",
    "policy.n_basis=10",
)


def make_run(cli, tmp_path, *sets, name="R", fit=True, max_iter=5):
    """A cart-pole run with one 10-step random trial and (``fit``) its model; ``max_iter``
    line searches per policy optimisation."""
    run = tmp_path / name
    args = ["init", CARTPOLE, "--run", run]
    for item in (*FAST, f"optimizer.max_iter={max_iter}", *sets):
        args += ["--set", item]
    ok(cli(*args))
    ok(cli("collect", run, "--random"))
    if fit:
        ok(cli("fit", run))
    return run


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def doc(run, name, it=1):
    return json.loads((run / f"iter-{it:03d}" / name).read_text())


def trace(run, it=1):
    lines = (run / f"iter-{it:03d}" / "optimize.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def improve_kwargs(config, max_iter):
    """The keyword arguments of core.learn.improve_policy that `pilco optimize` passes."""
    from pilco_cli.stages.optimize import max_evals

    return dict(
        method="L-BFGS-B",
        max_iter=max_iter,
        max_evals=max_evals(config),
        tol=config.optimizer.tol,
        lengthscale_range=(0.05, 10.0),
    )


def interrupt_at(monkeypatch, index):
    """Make the optimize stage's optimisation raise Ctrl-C after evaluation ``index``."""
    real = optimize_stage.improve_policy

    def interrupted(*args, callback, **kwargs):
        def cb(ev):
            callback(ev)
            if ev.index == index:
                raise KeyboardInterrupt

        return real(*args, callback=cb, **kwargs)

    monkeypatch.setattr(optimize_stage, "improve_policy", interrupted)


def problem_and_start(run):
    """The policy problem and the initial policy, rebuilt here from the run's files."""
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    gp = load_model(run / "iter-001" / "model.npz")
    return policy_problem(config, system, gp), initial_policy(
        config, system, rd.rng("policy-init", 1)
    )


def test_optimize_lowers_J_and_writes_artifacts_that_load_back(cli, tmp_path):
    run = make_run(cli, tmp_path, max_iter=20)
    out = ok(cli("optimize", run))
    assert "iteration 1: optimising a rbf policy of 65 parameters over H = 10 steps" in out
    assert "from the initial rbf policy" in out and "wrote iter-001/policy.npz" in out
    pdoc = doc(run, "policy.json")
    # J0 is J of the initial policy; the optimised J is lower
    problem, start = problem_and_start(run)
    J0 = problem.predict(start).J
    assert pdoc["J0"] == pytest.approx(J0, rel=1e-12)
    assert pdoc["J"] < pdoc["J0"] - 0.05, (pdoc["J0"], pdoc["J"])
    assert pdoc["optimizer"]["max_iter"] == 20 and pdoc["optimizer"]["max_evals"] == 600
    # the policy loads back and gives the recorded J under the model
    policy, loaded = load_policy(run / "iter-001" / "policy.npz")
    assert isinstance(policy, RBFPolicy) and policy.n_basis == 10 and policy.D == 5
    pred = problem.predict(policy)
    assert pred.J == pytest.approx(pdoc["J"], rel=1e-10)
    assert loaded["policy_kind"] == "rbf" and loaded["kind"] == "pilco.policy"
    assert (pdoc["D"], pdoc["F"], pdoc["n_basis"], pdoc["n_params"]) == (5, 1, 10, 65)
    assert pdoc["u_max"] == [10.0] and pdoc["angle_indices"] == [3]
    assert pdoc["state_names"] == ["x", "x_dot", "theta_dot", "theta"]
    assert pdoc["input_names"] == ["x", "x_dot", "theta_dot", "sin(theta)", "cos(theta)"]
    assert pdoc["arrays"]["centres"] == [10, 5] and pdoc["format_version"] == 1
    assert pdoc["inputs"]["model"]["arrays_sha256"] == doc(run, "model.json")["arrays_sha256"]
    assert pdoc["inputs"]["start"]["kind"] == "initial" and pdoc["message"]
    # the length scales stayed in policy.lengthscale_range
    assert np.all(np.exp(policy.log_ell) >= 0.05 - 1e-12)
    assert np.all(np.exp(policy.log_ell) <= 10.0 + 1e-12)
    # the prediction is the optimised policy's
    p, pred_doc = load_prediction(run / "iter-001" / "prediction.npz")
    assert p["mu"].shape == (11, 4) and p["Sigma"].shape == (11, 4, 4)
    for name in ("mu", "Sigma", "cost_mean", "cost_var"):
        assert np.allclose(p[name], getattr(pred, name), rtol=1e-12, atol=1e-14), name
    assert float(p["J"]) == pytest.approx(pred.J, rel=1e-12) and pred_doc["H"] == 10
    assert np.allclose(p["Sigma"], np.swapaxes(p["Sigma"], 1, 2))
    # the trace: one line per evaluation, the first at the start, the best is the result
    tr = trace(run)
    assert len(tr) == pdoc["n_evals"] and [t["eval"] for t in tr] == list(range(len(tr)))
    assert tr[0]["J"] == pytest.approx(J0, rel=1e-12)
    assert min(t["J"] for t in tr) == pdoc["J"]
    assert all(t["grad_norm"] >= 0 and t["seconds"] > 0 for t in tr)
    assert not list((run / "iter-001").glob("*.partial"))
    # the ledger
    ledger = RunDir.open(run).ledger
    rec = ledger.iterations[1].stages["optimize"]
    assert rec.state == "done" and rec.started and rec.finished
    figs = rec.figures
    assert (figs["J0"], figs["J"], figs["n_evals"]) == (pdoc["J0"], pdoc["J"], pdoc["n_evals"])
    assert figs["seconds"] > 0 and figs["warm_start"] is False
    assert ledger.iterations[1].figures["J"] == pdoc["J"]


def test_idempotent_force_and_reproducible(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("optimize", run))
    d = run / "iter-001"
    before = {n: (d / n).read_bytes() for n in ("policy.npz", "policy.json", "prediction.npz")}
    rec = RunDir.open(run).ledger.iterations[1].stages["optimize"]
    out = ok(cli("optimize", run))
    assert "iter-001/policy.npz is up to date (J = " in out and "--force optimises again" in out
    assert all((d / n).read_bytes() == b for n, b in before.items())
    assert RunDir.open(run).ledger.iterations[1].stages["optimize"] == rec
    out = ok(cli("optimize", run, "--force"))
    assert "optimising iter-001/policy.npz again (--force)" in out
    for name in ("policy.npz", "prediction.npz"):
        new, old = arrays(d / name), arrays_from(before[name])
        assert all(np.array_equal(new[k], old[k]) for k in old), name
    # another run with the same seed: the same policy
    other = make_run(cli, tmp_path, name="S")
    ok(cli("optimize", other))
    assert np.array_equal(
        arrays(other / "iter-001" / "policy.npz")["centres"], arrays(d / "policy.npz")["centres"]
    )


def arrays_from(data):
    import io

    with np.load(io.BytesIO(data)) as z:
        return {k: z[k] for k in z.files}


def test_redone_when_the_model_changes_or_the_policy_is_damaged(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("optimize", run))
    old = doc(run, "policy.json")
    ok(cli("collect", run, "--random", "--trials", 1))
    ok(cli("fit", run))  # the trials changed: refitted
    out = ok(cli("optimize", run))
    assert "optimising iter-001/policy.npz again (its model changed)" in out
    assert doc(run, "policy.json")["inputs"]["model"] != old["inputs"]["model"]
    p = run / "iter-001" / "policy.npz"
    p.write_bytes(p.read_bytes()[:50])
    out = ok(cli("optimize", run))
    assert "again (unusable (" in out and "truncated or corrupt" in out
    assert load_policy(p)[0].n_basis == 10


def test_warm_start_from_the_previous_policy(cli, tmp_path):
    run = make_run(cli, tmp_path)
    ok(cli("optimize", run))
    ok(cli("rollout", run))
    ok(cli("fit", run))
    out = ok(cli("optimize", run))
    assert (
        "iteration 2: optimising" in out
        and "from the policy of iteration 1 (iter-001/policy.npz, warm start)" in out
    )
    d2 = doc(run, "policy.json", 2)
    assert d2["inputs"]["start"] == {
        "kind": "warm",
        "iteration": 1,
        "file": "iter-001/policy.npz",
        "arrays_sha256": doc(run, "policy.json")["arrays_sha256"],
    }
    # its J0 is J of the iteration-1 policy under the iteration-2 model
    rd = RunDir.open(run)
    config = rd.load_config()
    problem = policy_problem(
        config, build_system(config), load_model(run / "iter-002" / "model.npz")
    )
    prev, _ = load_policy(run / "iter-001" / "policy.npz")
    assert d2["J0"] == pytest.approx(problem.predict(prev).J, rel=1e-12)
    assert rd.ledger.iterations[2].stages["optimize"].figures["warm_start"] is True
    # a damaged previous policy stops the warm start, saying how to repair it
    (run / "iter-001" / "policy.json").unlink()
    user_error(
        cli("optimize", run, "--force"),
        "iter-001/policy.json: missing",
        "the warm start of iteration 2 needs it",
        f"pilco optimize {run} --iteration 1 --force",
    )


def test_out_of_order(cli, tmp_path):
    run = make_run(cli, tmp_path, fit=False)
    user_error(cli("optimize", run), "iteration 1 has no model", f"run `pilco fit {run}` first")
    user_error(cli("rollout", run), f"run `pilco fit {run}`, then `pilco optimize {run}` first")
    ok(cli("fit", run))
    user_error(cli("rollout", run), "no policy has been optimised", f"`pilco optimize {run}`")
    user_error(
        cli("rollout", run, "--iteration", 1),
        "iteration 1 has no policy",
        f"run `pilco optimize {run} --iteration 1` first",
    )
    user_error(cli("optimize", run, "--iteration", 2), "cannot optimize iteration 2 yet")
    assert not (run / "iter-001" / "policy.npz").exists()


def test_ctrl_c_leaves_the_stage_pending_and_nothing_written(cli, tmp_path, monkeypatch):
    run = make_run(cli, tmp_path)
    real = optimize_stage.improve_policy
    seen = []

    def interrupted(*args, callback, **kwargs):
        def cb(ev):
            callback(ev)
            seen.append(ev.index)
            if ev.index == 3:
                # the trace streams to the partial file while optimising
                partial = run / "iter-001" / f"optimize.jsonl.{os.getpid()}.partial"
                assert optimize_stage.partial_trace(run / "iter-001") == partial
                assert len(partial.read_text().splitlines()) == 4
                raise KeyboardInterrupt

        return real(*args, callback=cb, **kwargs)

    monkeypatch.setattr(optimize_stage, "improve_policy", interrupted)
    r = cli("optimize", run)
    assert r.exit_code == 130, (r.output, r.exception)
    assert "interrupted: the optimize stage of iteration 1 is left incomplete" in r.stderr
    assert "Traceback" not in r.output and seen == [0, 1, 2, 3]
    assert sorted(p.name for p in (run / "iter-001").iterdir()) == ["model.json", "model.npz"]
    assert RunDir.open(run).ledger.iterations[1].stages["optimize"].state == "pending"
    # the next call redoes it from its start: the same result as an uninterrupted run
    monkeypatch.undo()
    out = ok(cli("optimize", run))
    assert "from the initial rbf policy" in out
    other = make_run(cli, tmp_path, name="S")
    ok(cli("optimize", other))
    a, b = arrays(run / "iter-001" / "policy.npz"), arrays(other / "iter-001" / "policy.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a)
    ta, tb = trace(run), trace(other)
    assert len(ta) == len(tb)
    assert all({**a, "seconds": 0} == {**b, "seconds": 0} for a, b in zip(ta, tb, strict=True))


def test_ctrl_c_anywhere_else_exits_130(cli, tmp_path, monkeypatch):
    run = make_run(cli, tmp_path)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optimize_stage, "policy_problem", interrupt)
    r = cli("optimize", run)
    assert r.exit_code == 130 and "interrupted (Ctrl-C)" in r.stderr
    assert not (run / "iter-001" / "policy.npz").exists()


def test_linear_policy(cli, tmp_path):
    run = make_run(cli, tmp_path, "policy.kind=linear")
    ok(cli("optimize", run))
    policy, pdoc = load_policy(run / "iter-001" / "policy.npz")
    assert isinstance(policy, LinearPolicy) and policy.A.shape == (1, 5)
    assert pdoc["policy_kind"] == "linear" and "n_basis" not in pdoc
    assert pdoc["J"] < pdoc["J0"]


def test_bounds_need_lbfgsb(cli, tmp_path):
    run = make_run(cli, tmp_path, "optimizer.method=CG")
    user_error(cli("optimize", run), "policy.lengthscale_range = [0.05, 10.0] needs optimizer")
    # a linear policy has no length scales: CG is fine
    run = make_run(cli, tmp_path, "optimizer.method=CG", "policy.kind=linear", name="S")
    ok(cli("optimize", run))
    assert doc(run, "policy.json")["optimizer"]["lengthscale_range"] is None


def test_restarts_keep_the_lowest_predicted_J_of_every_start(cli, tmp_path):
    """optimizer.restarts = 2: the start policy and two fresh initial policies are optimised;
    the kept policy is the one of lowest J, J0 is the start policy's, all are traced."""
    from core.learn import improve_policy

    run = make_run(cli, tmp_path, "optimizer.restarts=2", max_iter=5)
    ok(cli("optimize", run))
    pdoc = doc(run, "policy.json")
    tr = trace(run)
    assert sorted({t["start"] for t in tr}) == [0, 1, 2]
    assert len(tr) == pdoc["n_evals"]
    # each start optimised independently here gives the recorded J values
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    problem, start = problem_and_start(run)
    kw = improve_kwargs(config, max_iter=5)
    Js = [improve_policy(problem, start, **kw)[1].J]
    for r in (1, 2):
        fresh = initial_policy(config, system, rd.rng("policy-init", 1, r))
        Js.append(improve_policy(problem, fresh, **kw)[1].J)
    assert pdoc["optimizer"]["restart_J"] == pytest.approx(Js[1:], rel=1e-12)
    assert pdoc["J"] == pytest.approx(min(Js), rel=1e-12)
    assert pdoc["J0"] == pytest.approx(problem.predict(start).J, rel=1e-12)
    policy, _ = load_policy(run / "iter-001" / "policy.npz")
    assert problem.predict(policy).J == pytest.approx(min(Js), rel=1e-10)
    # the fresh starts differ from the run's initial policy
    assert not np.array_equal(
        initial_policy(config, system, rd.rng("policy-init", 1, 1)).params, start.params
    )


SUCCEED = "loop.success.threshold=2.0"  # above every immediate cost: each trial succeeds


@pytest.mark.parametrize(
    "sets, starts",
    [
        # every trial succeeds: no restart after the successful trial of iteration 1 ...
        ((SUCCEED, "optimizer.restart_after_success=false"), [0]),
        ((SUCCEED, "optimizer.restart_after_success=true"), [0, 1]),  # ... unless asked for
        (("optimizer.restart_after_success=false",), [0, 1]),  # the trial failed: restart
    ],
)
def test_restarts_are_skipped_after_the_warm_start_succeeded(cli, tmp_path, sets, starts):
    """Iteration 2 starts from the policy of iteration 1; with restart_after_success = false
    its restart runs only if that policy failed in its own trial."""
    run = make_run(cli, tmp_path, "optimizer.restarts=1", *sets, max_iter=3)
    ok(cli("optimize", run))
    assert sorted({t["start"] for t in trace(run)}) == [0, 1]  # iteration 1: initial start
    ok(cli("rollout", run))
    succeeded = RunDir.open(run).ledger.iterations[1].figures["success"]
    assert succeeded == (SUCCEED in sets)
    ok(cli("fit", run))
    out = ok(cli("optimize", run))
    assert sorted({t["start"] for t in trace(run, 2)}) == starts
    pdoc = doc(run, "policy.json", 2)
    assert pdoc["optimizer"]["restarts_run"] == len(starts) - 1
    assert len(pdoc["optimizer"]["restart_J"]) == len(starts) - 1
    if starts == [0]:
        assert "no restart: the warm start succeeded in its trial of iteration 1" in out


def test_init_std_scale_widens_the_start_distribution_of_the_optimisation_only(cli, tmp_path):
    """optimizer.init_std_scale = 1.5: J (and every traced evaluation) is that of x0 with 1.5
    times system.init_std; the prediction and predicted_J are those of the trials' x0."""
    from core.learn import improve_policy

    run = make_run(cli, tmp_path, "optimizer.init_std_scale=1.5", max_iter=4)
    out = ok(cli("optimize", run))
    assert "(moment_matching, for x0 of 1.5 x system.init_std)" in out
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    gp = load_model(run / "iter-001" / "model.npz")
    wide = policy_problem(config, system, gp, std_scale=1.5)
    trial = policy_problem(config, system, gp)
    assert np.allclose(wide.Sigma0, 1.5**2 * trial.Sigma0, rtol=1e-15, atol=0)
    # the optimisation is the one on the wide problem, from the same start
    start = initial_policy(config, system, rd.rng("policy-init", 1))
    kw = improve_kwargs(config, max_iter=4)
    expected, res = improve_policy(wide, start, **kw)
    policy, pdoc = load_policy(run / "iter-001" / "policy.npz")
    assert np.array_equal(policy.params, expected.params)
    assert pdoc["J"] == pytest.approx(res.J, rel=1e-12)
    assert pdoc["J0"] == pytest.approx(wide.predict(start).J, rel=1e-12)
    assert pdoc["optimizer"]["init_std_scale"] == 1.5
    # the prediction is the trial distribution's
    p, _ = load_prediction(run / "iter-001" / "prediction.npz")
    pred = trial.predict(policy)
    assert np.allclose(p["Sigma"][0], trial.Sigma0, rtol=0, atol=1e-15)
    assert float(p["J"]) == pytest.approx(pred.J, rel=1e-12)
    figs = rd.ledger.iterations[1].figures
    assert figs["predicted_J"] == pytest.approx(pred.J, rel=1e-12)
    assert figs["J"] == pytest.approx(res.J, rel=1e-12)
    assert abs(figs["J"] - figs["predicted_J"]) > 1e-6  # the two distributions differ
    # with a scale of 1 the two are one problem: predicted_J is J
    run = make_run(cli, tmp_path, "optimizer.init_std_scale=1.0", name="S", max_iter=4)
    ok(cli("optimize", run))
    figs = RunDir.open(run).ledger.iterations[1].figures
    # (J is the optimiser's, computed with dJ/dθ; predicted_J is computed alone, which sums
    # S's terms in another order: equal to rounding over the horizon, measured 1.2e-12)
    assert figs["predicted_J"] == pytest.approx(figs["J"], rel=1e-11)


@pytest.mark.parametrize("method", ["minimize-CG", "minimize-BFGS"])
def test_minimize_methods_keep_their_budget_and_resume_after_ctrl_c_bit_identically(
    cli, tmp_path, monkeypatch, method
):
    """optimizer.method = 'minimize-CG' / 'minimize-BFGS': exactly max_evals evaluations, J
    lowered, Ctrl-C leaves nothing, and the redone stage equals an uninterrupted run's."""
    CG_SETS = (
        f"optimizer.method={method}",
        "policy.lengthscale_range=[]",
        "optimizer.max_evals=13",
    )
    # with the length-scale bounds on, refused with one error naming the fix
    run = make_run(cli, tmp_path, f"optimizer.method={method}", name="B")
    user_error(cli("optimize", run), "policy.lengthscale_range = [0.05, 10.0] needs optimizer")
    # interrupted at the 6th evaluation
    run = make_run(cli, tmp_path, *CG_SETS, max_iter=50)
    interrupt_at(monkeypatch, 5)
    r = cli("optimize", run)
    assert r.exit_code == 130 and "Traceback" not in r.output
    assert sorted(p.name for p in (run / "iter-001").iterdir()) == ["model.json", "model.npz"]
    monkeypatch.undo()
    ok(cli("optimize", run))
    pdoc = doc(run, "policy.json")
    assert pdoc["n_evals"] == 13 and len(trace(run)) == 13
    assert pdoc["message"] == "evaluation budget reached" and pdoc["J"] < pdoc["J0"]
    assert pdoc["optimizer"]["method"] == method
    # an uninterrupted run of the same seed: bit-identical policy and trace values
    other = make_run(cli, tmp_path, *CG_SETS, name="S", max_iter=50)
    ok(cli("optimize", other))
    a, b = arrays(run / "iter-001" / "policy.npz"), arrays(other / "iter-001" / "policy.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert [t["J"] for t in trace(run)] == [t["J"] for t in trace(other)]


WARM = (
    "optimizer.method=minimize-BFGS",
    "policy.lengthscale_range=[]",
    "optimizer.warm_curvature=true",
    "optimizer.max_evals=12",
)


def test_warm_curvature_carries_the_inverse_hessian_to_the_next_iteration(
    cli, tmp_path, monkeypatch
):
    """optimizer.warm_curvature: iteration 1 writes its BFGS inverse Hessian, iteration 2's
    warm start begins from it (its inputs name it), a damaged one is refused with the fix,
    and an interrupted stage redone equals an uninterrupted one bit for bit."""
    # only with minimize-BFGS: one error naming the fix
    user_error(
        cli("init", CARTPOLE, "--run", tmp_path / "X", "--set", "optimizer.warm_curvature=true"),
        "optimizer.warm_curvature = true",
        "needs optimizer.method = 'minimize-BFGS'",
    )
    assert not (tmp_path / "X").exists()
    run = make_run(cli, tmp_path, *WARM, max_iter=50)
    ok(cli("optimize", run))
    rd = RunDir.open(run)
    P = load_policy(run / "iter-001" / "policy.npz")[0].n_params
    H1, cdoc = load_curvature(run / "iter-001" / "curvature.npz", P)
    assert cdoc["iteration"] == 1 and cdoc["policy"] == {"file": "iter-001/policy.npz"}
    # iteration 1 starts from the initial policy and the identity
    assert "curvature" not in doc(run, "policy.json")["inputs"]
    assert not np.allclose(H1, np.eye(P))  # updated by the optimisation
    files = rd.ledger.iterations[1].stages["optimize"].files
    assert {"iter-001/curvature.npz", "iter-001/curvature.json"} <= set(files)
    ok(cli("rollout", run))
    ok(cli("fit", run))

    # iteration 2, interrupted at its 4th evaluation, then redone
    interrupt_at(monkeypatch, 3)
    assert cli("optimize", run).exit_code == 130
    assert not (run / "iter-002" / "curvature.npz").exists()
    monkeypatch.undo()
    out = ok(cli("optimize", run))
    assert "warm start) and its inverse Hessian (iter-001/curvature.npz)" in out
    d2 = doc(run, "policy.json", 2)
    assert d2["inputs"]["curvature"] == {
        "file": "iter-001/curvature.npz",
        "arrays_sha256": cdoc["arrays_sha256"],
    }
    assert d2["optimizer"]["warm_curvature"] is True
    # the policy is the one improve_policy gives from the iteration-1 policy and H1, and not
    # the one from the identity
    config = rd.load_config()
    system = build_system(config)
    problem = policy_problem(config, system, load_model(run / "iter-002" / "model.npz"))
    prev, _ = load_policy(run / "iter-001" / "policy.npz")
    kw = dict(method="minimize-BFGS", max_iter=50, max_evals=12)
    warm, res = improve_policy(problem, prev, Hinv0=H1, **kw)
    cold, _ = improve_policy(problem, prev, **kw)
    p2 = load_policy(run / "iter-002" / "policy.npz")[0]
    assert p2.params.tobytes() == warm.params.tobytes() != cold.params.tobytes()
    H2, _ = load_curvature(run / "iter-002" / "curvature.npz", P)
    assert H2.tobytes() == res.Hinv.tobytes()
    # an uninterrupted run of the same seed: the same iteration-2 policy and curvature
    other = make_run(cli, tmp_path, *WARM, name="S", max_iter=50)
    for stage in ("optimize", "rollout", "fit", "optimize"):
        ok(cli(stage, other))
    for name in ("policy.npz", "curvature.npz"):
        a, b = arrays(run / "iter-002" / name), arrays(other / "iter-002" / name)
        assert all(np.array_equal(a[k], b[k]) for k in a), name
    # up to date with nothing changed
    assert "is up to date" in ok(cli("optimize", run))
    assert check_run(RunDir.open(run)) == []
    # its own curvature file lost: the stage is redone, and rewrites the same matrix
    (run / "iter-002" / "curvature.npz").unlink()
    out = ok(cli("optimize", run))
    assert "optimising iter-002/policy.npz again (unusable" in out and "curvature.npz" in out
    assert load_curvature(run / "iter-002" / "curvature.npz", P)[0].tobytes() == H2.tobytes()
    # the previous iteration's file damaged: found by the health check, refused by the stage
    (run / "iter-001" / "curvature.json").unlink()
    problems = check_run(RunDir.open(run))
    assert [p.path for p in problems] == ["iter-001/curvature.json"]
    user_error(
        cli("optimize", run, "--force"),
        "iter-001/curvature.json",
        "the warm start of iteration 2 needs it (optimizer.warm_curvature = true)",
        f"pilco optimize {run} --iteration 1 --force",
    )
