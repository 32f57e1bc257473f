"""Is a run's sparse model good enough? Its NLL gap and predicted J against other models.

For one iteration of a run whose model is sparse (FITC), rebuilt from the run's files: the
model's training set, the full GP's hyperparameters that its fit started from
(``model.json``'s ``fit.sparse.hyp_full``, held fixed here; a model.json from before pilco
recorded it is read where its fit trained the pseudo-inputs alone, whose hyperparameters are
then the full GP's, and refused otherwise) and the policy the iteration
optimised on it. For each model asked for it prints the FITC NLL per output, their sum, the
gap to the full GP's NLL at the same hyperparameters (sparse - full, as ``pilco fit``
records it), and J of that policy predicted by moment matching under the model (the start
distribution of ``pilco optimize``), next to the cost of the trial the policy ran. A gap
that grows from iteration to iteration, and a J far from the full GP's, say the pseudo-
inputs no longer cover the data (README, "The two-link scenarios": the pendubot).

Models, ``--model KIND[:M][+ITERS]`` (repeatable, in the order given):

* ``run``: the run's sparse model as it is;
* ``train+ITERS``: the run's pseudo-inputs, trained further by ITERS FITC iterations
  (:func:`core.sparse.fit_sparse`, pseudo-inputs only, the hyperparameters held);
* ``farthest:M``, ``residual:M``: M pseudo-inputs chosen afresh from the training inputs
  (:func:`core.sparse.initial_inducing`; ``farthest`` from a first point drawn with
  ``numpy.random.default_rng(0)``), untrained or ``+ITERS``;
* ``extend:M``: the run's pseudo-inputs and M - M_run more by farthest-point selection;
* ``full``: the full GP on all n points (its n x n inverse: memory 8 E n² bytes).

Every model but ``run`` has the full GP's hyperparameters, which are the run's own where its
fit trained the pseudo-inputs alone (``model.inducing_train = "pseudo_inputs"``, as the
reference; the script says so where not).

Run (one core): ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/sparse_check.py RUN
--iteration I [--model ...]`` (default models: ``run``, ``extend:2M``, ``full``).
"""

from __future__ import annotations

import argparse
import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from core.gp import GP
from core.sparse import SparseGP, fit_sparse, initial_inducing, posterior_mean
from pilco_cli.artifacts import load_model, load_policy
from pilco_cli.build import policy_problem
from pilco_cli.rundir import RunDir
from pilco_cli.systems import build_system

SPEC = re.compile(r"(run|train|farthest|residual|extend|full)(?::(\d+))?(?:\+(\d+))?")
#: Which kinds take a count M and training iterations (module docstring).
TAKES = {
    "run": (False, False),
    "train": (False, True),
    "farthest": (True, True),
    "residual": (True, True),
    "extend": (True, True),
    "full": (False, False),
}


def build(spec: str, run_gp: SparseGP, H: np.ndarray, mc) -> GP | SparseGP:
    """The model ``spec`` names (module docstring) on the training set of ``run_gp``, with
    the full GP's hyperparameters H (E, D + 2) held."""
    m = SPEC.fullmatch(spec)
    kind = m[1] if m else None
    if m is None or (m[2] is None) == TAKES[kind][0] or (m[3] is not None and not TAKES[kind][1]):
        raise SystemExit(
            f"--model {spec!r}: expected run, train+ITERS, farthest:M[+ITERS], "
            "residual:M[+ITERS], extend:M[+ITERS] or full (module docstring)"
        )
    X, Y, U_run = run_gp.X, run_gp.Y, run_gp.U
    D = X.shape[1]
    if kind == "run":
        return run_gp
    if kind == "full":
        return GP(X, Y, H[:, :D], H[:, D], H[:, D + 1])
    scale = np.exp(H[:, :D].min(axis=0))  # the shortest length scale of each input, as fit
    if kind == "train":
        U0 = U_run
    elif kind == "extend":
        if int(m[2]) <= U_run.shape[0]:
            raise SystemExit(f"--model {spec!r}: M must exceed the run's {U_run.shape[0]}")
        U0 = initial_inducing(
            X, int(m[2]), np.random.default_rng(0), U_run, method="farthest", scale=scale
        )
    else:
        values = posterior_mean(X, Y, H, X)[0] if kind == "residual" else None
        U0 = initial_inducing(
            X, int(m[2]), np.random.default_rng(0), method=kind, scale=scale, hyp=H, values=values
        )
    if m[3] is None:
        return SparseGP(X, Y, U0, H[:, :D], H[:, D], H[:, D + 1])
    gp, _ = fit_sparse(
        X,
        Y,
        H,
        U0,
        max_iter=int(m[3]),
        train="pseudo_inputs",
        snr_max=mc.snr_max,
        ls_max=mc.lengthscale_max_factor,
    )
    return gp


def full_hyperparameters(doc: dict, run_gp: SparseGP, where: Path) -> np.ndarray:
    """The full GP's hyperparameters, of shape (E, D + 2): ``fit.sparse.hyp_full`` of the
    model's json or, for a model written before pilco recorded it, the sparse model's own
    where its fit trained only the pseudo-inputs (then they are the same)."""
    sparse = doc["fit"]["sparse"]
    if "hyp_full" in sparse:
        return np.asarray(sparse["hyp_full"], dtype=float)
    if sparse["train"] in ("pseudo_inputs", "none"):
        return run_gp.hyp_matrix()
    raise SystemExit(
        f"{where}: fit.sparse.hyp_full is missing (a model from an older pilco) and its fit "
        f"trained the hyperparameters too ({sparse['train']}), so the full GP's are not known"
    )


def rows(run: Path, iteration: int, specs: list[str] | None = None) -> tuple[str, Iterator]:
    """The header line and, lazily, per model of ``specs`` (default ``run``, ``extend:2M``,
    ``full``) ``(spec, nll per output, gap to the full GP, predicted J, seconds)``."""
    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    folder = rd.iter_dir(iteration)
    for name in ("model.json", "model.npz", "policy.npz"):
        if not (folder / name).is_file():
            raise SystemExit(
                f"{folder / name} does not exist: iteration {iteration} needs its fit and "
                f"optimize stages (`pilco status {run}` shows which iterations have them)"
            )
    doc = json.loads((folder / "model.json").read_text())
    if doc.get("model_kind") != "sparse":
        raise SystemExit(f"{folder / 'model.json'}: not a sparse model")
    run_gp = load_model(folder / "model.npz")
    X, Y, U_run = run_gp.X, run_gp.Y, run_gp.U
    D = X.shape[1]
    if doc["fit"]["sparse"]["train"] not in ("pseudo_inputs", "none"):
        print(
            f"note: this fit trained the hyperparameters too ({doc['fit']['sparse']['train']}); "
            "the models other than `run` use the full GP's (fit.sparse.hyp_full)"
        )
    H = full_hyperparameters(doc, run_gp, folder / "model.json")
    policy = load_policy(folder / "policy.npz")[0]
    trial = rd.ledger.iterations[iteration].figures.get("trial_cost")
    full_gp = GP(X, Y, H[:, :D], H[:, D], H[:, D + 1])  # factorised once, for every row
    full_nll = full_gp.neg_log_likelihoods()
    header = (
        f"{run}, iteration {iteration}: n = {X.shape[0]}, D = {D}, E = {Y.shape[1]}, "
        f"M = {U_run.shape[0]}; outputs {', '.join(doc['output_names'])}; the full GP's NLL "
        f"{full_nll.sum():.1f}; the trial's cost "
        + ("not recorded" if trial is None else f"{trial:.2f}")
    )

    def table() -> Iterator[tuple]:
        for spec in specs or ["run", f"extend:{2 * U_run.shape[0]}", "full"]:
            t0 = time.perf_counter()
            gp = full_gp if spec == "full" else build(spec, run_gp, H, config.model)
            nll = gp.neg_log_likelihoods()
            scale = config.optimizer.init_std_scale
            J = policy_problem(config, system, gp, std_scale=scale).predict(policy).J
            yield spec, nll, float(nll.sum() - full_nll.sum()), J, time.perf_counter() - t0

    return header, table()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--iteration", type=int, required=True)
    ap.add_argument("--model", action="append", default=None, metavar="KIND[:M][+ITERS]")
    args = ap.parse_args()
    header, table = rows(args.run, args.iteration, args.model)
    print(header)
    print(f"{'model':>18}  {'NLL per output':>36}  {'sum':>9}  {'gap':>8}  {'J':>8}  {'s':>6}")
    for spec, nll, gap, J, seconds in table:
        per = " ".join(f"{v:8.1f}" for v in nll)
        print(
            f"{spec:>18}  {per:>36}  {nll.sum():9.1f}  {gap:8.1f}  {J:8.3f}  {seconds:6.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
