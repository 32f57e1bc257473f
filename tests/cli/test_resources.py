"""Memory limits: the estimates bound the measured peaks, refusals, --max-memory, availability."""

from __future__ import annotations

import hashlib
import io
import tracemalloc
from contextlib import redirect_stdout
from pathlib import Path

import pytest

from pilco_cli import resources
from pilco_cli.errors import UserError
from pilco_cli.resources import (
    available_memory,
    check_memory,
    fit_estimate,
    format_bytes,
    optimize_estimate,
    parse_size,
)
from pilco_cli.stages.fit import fit
from pilco_cli.stages.optimize import optimize
from tests.cli.conftest import CARTPOLE, PYTHON_SYSTEM, user_error

#: Settings that keep the training and optimisation to a few evaluations.
FAST = ("model.restarts=0", "model.max_iter=5", "optimizer.max_iter=1", "optimizer.max_evals=3")
#: The fake pendulum's sizes: 2 states (1 angle), 1 control; GP of 4 inputs, 2 outputs.
D, A, F = 2, 1, 1


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result.stdout


def pendulum_run(cli, write, tmp_path, steps, trials, *sets, name="R"):
    """A run of the fake pendulum with ``trials`` random trials of ``steps`` steps."""
    config = write("fake.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    run = tmp_path / name
    args = ["init", config, "--run", run, "--set", f"system.horizon={steps / 10}"]
    for item in (*FAST, *sets):
        args += ["--set", item]
    ok(cli(*args))
    ok(cli("collect", run, "--random", "--trials", trials, "--max-memory", "none"))
    return run


def traced_peak(fn, *args, **kwargs) -> int:
    """Peak bytes traced by tracemalloc (numpy's arrays included) while ``fn`` runs."""
    tracemalloc.start()
    try:
        with redirect_stdout(io.StringIO()):
            fn(*args, **kwargs)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def files(run: Path) -> dict[str, str]:
    """Every file under the run with its SHA-256: proves that nothing was written."""
    return {
        str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


# ----------------------------------------------------------------------------- estimates


@pytest.mark.parametrize(
    "steps, trials, n_basis, propagation",
    [
        (20, 10, 10, "moment_matching"),  # n = 200
        (30, 15, 10, "moment_matching"),  # n = 450: the model's n x n matrices dominate
        (20, 30, 10, "linearization"),  # n = 600
        (10, 4, 800, "moment_matching"),  # the policy's n_basis x n_basis matrices dominate
    ],
)
def test_estimates_bound_the_measured_peaks_of_fit_and_optimize(
    cli, write, tmp_path, steps, trials, n_basis, propagation
):
    run = pendulum_run(
        cli,
        write,
        tmp_path,
        steps,
        trials,
        f"policy.n_basis={n_basis}",
        f'model.propagation="{propagation}"',
    )
    n = steps * trials
    fit_peak = traced_peak(fit, run, iteration=1, max_memory="none")
    fit_est = fit_estimate(n, D + A + F, D).bytes
    opt_peak = traced_peak(optimize, run, iteration=1, max_memory="none")
    opt_est = optimize_estimate(
        n=n, D=D, A=A, F=F, policy_kind="rbf", n_basis=n_basis, H=steps, propagation=propagation
    ).bytes
    sizes = f"n = {n}, n_basis = {n_basis}"
    # an upper bound, and not a wild one: within 3x of what the stage really allocated
    assert fit_peak <= fit_est, (sizes, fit_peak, fit_est)
    if n >= 200:  # (below, the estimate's allowance for Python objects dominates)
        assert fit_est <= 3 * fit_peak, (sizes, fit_peak, fit_est)
    assert opt_peak <= opt_est <= 3 * opt_peak, (sizes, opt_peak, opt_est)


def test_the_estimate_of_a_sparse_fit_bounds_its_peak(cli, write, tmp_path):
    """A sparse fit: hyperparameters on a subset of n_hyp points, then FITC on M."""
    sets = ("model.kind=sparse", "model.inducing=40", "model.hyp_subset=150")
    run = pendulum_run(cli, write, tmp_path, 30, 15, *sets, "model.inducing_max_iter=5")
    n = 30 * 15
    peak = traced_peak(fit, run, iteration=1, max_memory="none")
    est = fit_estimate(n, D + A + F, D, M=40, n_hyp=150).bytes
    assert peak <= est <= 3 * peak + resources.OVERHEAD, (peak, est)
    # far below the full GP's estimate on all n points, which its n x n matrices dominate
    assert est < fit_estimate(n, D + A + F, D).bytes


def test_the_estimate_of_a_residual_selection_bounds_its_peak(cli, write, tmp_path):
    """The residual selection's posterior mean on n_mean of the n points, then FITC."""
    sets = ("model.kind=sparse", "model.inducing=40", "model.hyp_subset=150")
    residual = ("model.inducing_init=residual", "model.residual_subset=300")
    run = pendulum_run(cli, write, tmp_path, 30, 15, *sets, *residual, "model.inducing_max_iter=5")
    n = 30 * 15
    peak = traced_peak(fit, run, iteration=1, max_memory="none")
    est = fit_estimate(n, D + A + F, D, M=40, n_hyp=150, n_mean=300).bytes
    assert peak <= est <= 3 * peak + resources.OVERHEAD, (peak, est)


def test_estimates_grow_with_the_sizes():
    small = fit_estimate(1000, 6, 4).bytes
    assert fit_estimate(2000, 6, 4).bytes > 3.5 * (small - resources.OVERHEAD)
    # (n = 400: the policy's n_b x n_b matrices, not the model's 2 E n x n, set the ratio)
    kw = dict(n=400, D=4, A=1, F=1, policy_kind="rbf", H=40, propagation="moment_matching")
    assert (
        optimize_estimate(n_basis=2000, **kw).bytes > 8 * optimize_estimate(n_basis=200, **kw).bytes
    )
    # the n_basis = 15000 (now beyond the config's bound) would need > 10 GiB (its
    # seven n_b x n_b matrices; > 40 GiB before the policy's chain rule stopped forming
    # O = 7 more of them)
    assert optimize_estimate(n_basis=15000, **kw).bytes > 10 * 2**30


# ----------------------------------------------------------------------------- refusals


def test_a_stage_over_the_limit_is_refused_and_the_run_is_unchanged(cli, write, tmp_path):
    run = pendulum_run(cli, write, tmp_path, 10, 2)
    before = files(run)
    for args in (
        ("fit", run),
        ("collect", run, "--random", "--trials", "1"),
        ("run", run, "--iterations", "1"),
    ):
        err = user_error(
            cli(*args, "--max-memory", "1M"),
            "would need about",
            "more than the 1 MiB available (--max-memory 1M)",
            "nothing was done",
            "--max-memory none skips the check",
        )
        assert len(err.strip().splitlines()) == 1, err
        assert files(run) == before, args
    # fit names its sizes
    user_error(cli("fit", run, "--max-memory", "1M"), "fit of iteration 1", "n = 20 training")
    # allowed: an explicit large limit, the environment variable, or no check
    ok(cli("fit", run, "--max-memory", "64G"))
    err = user_error(cli("optimize", run, "--max-memory", "1M"), "optimize of iteration 1")
    assert "n_basis = 50" in err and "H = 10 steps" in err
    assert files(run)["iter-001/model.npz"] == files(run)["iter-001/model.npz"]
    ok(cli("optimize", run, "--max-memory", "none"))
    assert (run / "iter-001" / "policy.npz").is_file()
    # collecting with that policy: its estimate includes the policy
    before = files(run)
    user_error(
        cli("collect", run, "--policy", "1", "--max-memory", "1M"),
        "collect would need about",
        "1 trial(s) of T = 10 steps",
        "rbf policy of n_basis = 50",
    )
    assert files(run) == before
    # and the loop goes on under a large explicit limit
    ok(cli("run", run, "--iterations", "1", "--max-memory", "64G"))
    assert (run / "iter-001" / "rollout.npz").is_file()


def test_running_out_of_memory_is_one_error_and_the_stage_stays_pending(
    cli, write, tmp_path, monkeypatch
):
    """A MemoryError the estimate did not foresee: one error line, exit 2, nothing kept."""
    import json

    import pilco_cli.stages.fit as fit_stage

    run = pendulum_run(cli, write, tmp_path, 10, 2)

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(fit_stage, "gp_fit", no_memory)
    err = user_error(cli("fit", run), "out of memory", "run the command again")
    assert len(err.strip().splitlines()) == 1, err
    ledger = json.loads((run / "run.json").read_text())
    assert ledger["iterations"]["1"]["stages"]["fit"]["state"] == "pending"
    assert not (run / "iter-001" / "model.npz").exists()
    assert not [p for p in run.rglob("*") if p.name.endswith((".tmp", ".partial"))]
    monkeypatch.undo()
    ok(cli("fit", run))  # with the memory back, the stage is redone from its start


def test_the_environment_sets_the_limit(cli, write, tmp_path, monkeypatch):
    run = pendulum_run(cli, write, tmp_path, 10, 2)
    monkeypatch.setenv("PILCO_MAX_MEMORY", "1K")
    user_error(cli("fit", run), "(--max-memory 1K)")
    monkeypatch.setenv("PILCO_MAX_MEMORY", "100G")
    ok(cli("fit", run))


def test_a_large_policy_is_refused_by_the_memory_check(cli, write, tmp_path):
    # within the config's bound (2000) but about 234 MiB for the cart-pole's policy gradient
    run = tmp_path / "C"
    ok(
        cli(
            "init",
            CARTPOLE,
            "--run",
            run,
            "--set",
            "system.horizon=1.0",
            "--set",
            "policy.n_basis=2000",
            "--set",
            "model.restarts=0",
            "--set",
            "model.max_iter=5",
        )
    )
    ok(cli("collect", run, "--random"))
    ok(cli("fit", run))
    before = files(run)
    user_error(
        cli("optimize", run, "--max-memory", "128M"),
        "optimize of iteration 1 would need about 234 MiB",
        "n_basis = 2000",
        "mostly the policy's n_basis x n_basis matrices",
        "a smaller policy.n_basis",
        "allow more with --max-memory 257.5M",  # 1.1 x the estimate, rounded up
    )
    assert files(run) == before


def test_bad_max_memory_values(cli, write, tmp_path):
    run = pendulum_run(cli, write, tmp_path, 10, 1)
    ok(cli("fit", run))
    for args in (
        ("fit", run),
        ("optimize", run),
        ("run", run),
        ("collect", run, "--random"),
        ("import", run, tmp_path / "x.csv"),
    ):
        # refused as the command line is read, even when there would be nothing to do
        err = user_error(cli(*args, "--max-memory", "lots"), "--max-memory 'lots'", "such as 8G")
        assert len(err.strip().splitlines()) == 1


def test_parse_size():
    assert parse_size("8G") == 8 * 2**30
    assert parse_size("512m") == 512 * 2**20
    assert parse_size("1.5GiB") == 3 * 2**29
    assert parse_size("2KB") == 2048
    assert parse_size("1000") == 1000
    assert parse_size("none") == "none" and parse_size("OFF") == "none"
    assert parse_size(None) is None
    for bad in ("", "G", "-1G", "8X", "1e9"):
        with pytest.raises(UserError, match="--max-memory"):
            parse_size(bad)
    assert format_bytes(3 * 2**29) == "1.5 GiB" and format_bytes(100) == "100 B"


def test_check_memory_compares_with_the_limit():
    est = fit_estimate(1000, 6, 4)
    check_memory(est, "none")
    check_memory(est, str(est.bytes))
    with pytest.raises(UserError, match=r"n = 1000 training points \(every step of the"):
        check_memory(est, str(est.bytes - 1))


# ----------------------------------------------------------------------------- availability


def fake_proc(tmp_path: Path, available_kb: int, cgroup: str) -> Path:
    proc = tmp_path / "proc"
    (proc / "self").mkdir(parents=True)
    (proc / "meminfo").write_text(
        f"MemTotal:       16000000 kB\nMemFree:   1000 kB\nMemAvailable:   {available_kb} kB\n"
    )
    (proc / "self" / "cgroup").write_text(cgroup)
    return proc


def test_available_memory_reads_meminfo_and_cgroup_v2(tmp_path):
    proc = fake_proc(tmp_path, 8_000_000, "0::/user.slice/job\n")
    root = tmp_path / "cg"
    job = root / "user.slice" / "job"
    job.mkdir(parents=True)
    (job / "memory.max").write_text("max\n")  # no limit on the process's own cgroup
    (root / "user.slice" / "memory.max").write_text(f"{3 * 2**30}\n")  # but on its parent
    (root / "user.slice" / "memory.current").write_text(f"{2**30}\n")
    got = available_memory(proc, root)
    assert got.bytes == 2 * 2**30 and "user.slice/memory.max" in got.source
    (root / "user.slice" / "memory.max").write_text("max\n")
    got = available_memory(proc, root)
    assert got.bytes == 8_000_000 * 1024 and "MemAvailable" in got.source


def test_available_memory_reads_cgroup_v1(tmp_path):
    proc = fake_proc(tmp_path, 8_000_000, "5:memory:/docker/abc\n3:cpu,cpuacct:/docker/abc\n")
    mem = tmp_path / "cg" / "memory" / "docker" / "abc"
    mem.mkdir(parents=True)
    (mem / "memory.limit_in_bytes").write_text(f"{2**30}\n")
    (mem / "memory.usage_in_bytes").write_text(f"{2**28}\n")
    got = available_memory(proc, tmp_path / "cg")
    assert got.bytes == 3 * 2**28 and "memory.limit_in_bytes" in got.source
    (mem / "memory.limit_in_bytes").write_text("9223372036854771712\n")  # v1's "no limit"
    assert available_memory(proc, tmp_path / "cg").bytes == 8_000_000 * 1024


def test_available_memory_of_this_machine_is_positive():
    got = available_memory()
    assert got is not None and got.bytes > 0


def test_the_particle_estimate_grows_with_the_particles_and_names_them():
    """Particles: the kernel arrays (H, E, P, n) replace the joint's derivatives.

    (Not compared with a measured peak: tracemalloc does not see JAX's allocations.)"""
    kw = dict(n=400, D=4, A=1, F=1, policy_kind="rbf", n_basis=50, H=40)
    small = optimize_estimate(propagation="particles", particles=400, **kw)
    large = optimize_estimate(propagation="particles", particles=40_000, **kw)
    per_particle = (large.bytes - small.bytes) / 39_600
    assert per_particle >= 8 * 40 * 4 * 400  # the H saved (E, P, n) products k iK
    assert "particles' kernel arrays" in large.dominant and "of 40000 particles" in large.sizes
    assert "fewer model.particles" in large.remedy
