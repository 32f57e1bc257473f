"""``pilco fit``: train the GP dynamics model on the run's trials → ``iter-III/model.npz``.

Iterations
----------
Learning iteration III is fit → optimize → rollout; the rollout's trials are recorded with
``source = "policy"`` and ``iteration = III``. The model of iteration III is trained on every
trial of the run except the policy trials of iterations III and later, i.e. (for the current
iteration) on all trials recorded so far. The default iteration is :func:`default_iteration`:
1 + the last iteration whose rollout is complete (1 after the random trials).

Determinism
-----------
The outputs are trained one after the other (:func:`core.gp.fit` per output, in output order)
with the one generator ``RunDir.rng("fit", III)``. The first start of every output is the
previous iteration's hyperparameters when run.json records the fit of iteration III - 1 as
done (a warm start; that model must then load), else the data-scaled start of
:func:`core.gp.data_scaled_start`. The result is therefore a function of the run seed, the
config, the trial files and the previous model's file: a resumed run reproduces an
uninterrupted one, and refitting with ``--force`` rewrites identical arrays.

Sparse model
------------
``model.kind`` chooses the model: ``"full"`` (default), ``"sparse"`` (FITC on M pseudo-inputs
shared by the outputs, :mod:`core.sparse`; M = min(model.inducing, n), or with
``model.inducing_fraction`` f > 0 the larger of model.inducing and ceil(f n), at most n:
:func:`inducing_count`) or ``"auto"`` (the full GP while n <= model.inducing, the sparse one
beyond). With n <= model.inducing a
``"sparse"`` model takes every training input as a pseudo-input, untrained (the full GP up to
the ridge, :data:`core.sparse.RIDGE`), as the reference does not train FITC then. A sparse fit
is the reference's two phases: the full GP's hyperparameters as above -- on a random subset of
``model.hyp_subset`` points when n exceeds it --, then the pseudo-inputs by the FITC likelihood
with the hyperparameters held (``model.inducing_train = "pseudo_inputs"``), the
hyperparameters on all n points with the pseudo-inputs held (``"hyperparameters"``) or both
(``"joint"``). The subset and the first pseudo-inputs are drawn from a second generator
``RunDir.rng("fit", III, 1)`` (the full GP's stream is the same as for a full fit); the first
pseudo-inputs are the previous iteration's model's (when it is sparse, its fit is done and
the FITC training moves them: ``inducing_train`` = ``"pseudo_inputs"`` or ``"joint"``),
completed by ``model.inducing_init``'s selection when M grew; where they are held (the default
``"hyperparameters"``, or ``inducing_max_iter`` = 0) they are selected afresh each iteration
(``"residual"``: the greedy selection on the full GP's posterior mean,
:func:`core.sparse.residual_inducing`).
model.json records ``model_kind``, ``M``, the FITC NLL per output (``nll``), the full GP's
NLL on all n points at its hyperparameters (``nll_full``) and their difference ``nll_gap`` =
Σ nll - Σ nll_full (the reference's "sparse - full"). ``"bnn"`` trains DeepPILCO's dropout
network instead of a GP (:mod:`pilco_cli.deepmodel`, same training pairs, same model.npz +
model.json names, kind ``pilco.bnn``).

Idempotence
-----------
If run.json records the fit of the iteration as done, its model loads, and the training-set
hash of the current trials (:func:`pilco_cli.artifacts.training_set_hash`) equals the
recorded one, nothing is done (``--force`` refits). Changed trials, or a missing or damaged
model, are refitted, saying why. The warm start's source is recorded in model.json
(``fit.init``) but a changed previous model alone does not trigger a refit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from core.dataset import training_data
from core.gp import GP, FitInfo, GPError, neg_log_likelihood
from core.gp import fit as gp_fit
from core.sparse import SparseFitInfo, SparseGP, fit_sparse, initial_inducing, posterior_mean
from pilco_cli.artifacts import gp_input_names, read_model, save_model, training_set_hash
from pilco_cli.config import ModelConfig
from pilco_cli.deepmodel import fit_bnn
from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.progress import StageLog
from pilco_cli.resources import check_memory, fit_estimate
from pilco_cli.rundir import Ledger, RunDir, TrialRecord
from pilco_cli.systems import build_system
from pilco_cli.trials import read_trial

__all__ = [
    "FitResult",
    "default_iteration",
    "fit",
    "inducing_count",
    "last_rollout",
    "training_trials",
]

#: Stage name in run.json and for :meth:`RunDir.rng`.
STAGE = "fit"
#: File of the model in ``iter-III/``.
MODEL_FILE = "model.npz"

_PIPE_WIDTH = 160


@dataclass(frozen=True)
class FitResult:
    """What ``pilco fit`` did.

    Attributes
    ----------
    iteration : int
    path : Path
        The model file, ``RUN/iter-III/model.npz``.
    skipped : bool
        True when the model was up to date and nothing was trained.
    data_sha256 : str
        Training-set hash of the model.
    """

    iteration: int
    path: Path
    skipped: bool
    data_sha256: str


def _done(ledger: Ledger, stage: str, iteration: int) -> bool:
    it = ledger.iterations.get(iteration)
    return it is not None and stage in it.stages and it.stages[stage].state == "done"


#: Trials that ran an iteration's policy: rolled out here, or imported with ``--iteration``.
_POLICY_SOURCES = ("policy", "imported")


def last_rollout(ledger: Ledger) -> int:
    """The last iteration whose rollout is complete (0 if none).

    A rollout counts as complete when run.json records its ``rollout`` stage as done or a
    policy trial of that iteration is recorded (rolled out, or imported with ``--iteration``).
    """
    done = [i for i in ledger.iterations if _done(ledger, "rollout", i)]
    done += [t.iteration for t in ledger.trials if t.source in _POLICY_SOURCES and t.iteration]
    return max(done, default=0)


def default_iteration(ledger: Ledger) -> int:
    """The iteration ``pilco fit`` works on by default: 1 + :func:`last_rollout`."""
    return last_rollout(ledger) + 1


def training_trials(ledger: Ledger, iteration: int) -> list[TrialRecord]:
    """The trials the model of ``iteration`` is trained on, in ledger order.

    Every trial except the policy trials of iterations ``iteration`` and later.
    """
    return [
        t
        for t in ledger.trials
        if not (t.source in _POLICY_SOURCES and (t.iteration or 0) >= iteration)
    ]


def inducing_count(mc: ModelConfig, n: int) -> int:
    """The number M of pseudo-inputs of a sparse model of ``n`` training points.

    ``M = min(n, max(model.inducing, ceil(model.inducing_fraction * n)))``: the fixed count of
    the reference (fraction 0), or one that grows with the data beyond it (README "Sparse
    GP": the sparse model falls behind the full GP as n grows at a fixed M).
    """
    return min(n, max(mc.inducing, math.ceil(mc.inducing_fraction * n)))


def _console() -> Console:
    console = Console()
    return console if console.is_terminal else Console(width=_PIPE_WIDTH)


def _summary_table(
    gp: GP | SparseGP, inputs: list[str], outputs: list[str], nll: np.ndarray
) -> Table:
    """GP hyperparameters (natural units) per output, with NLL and SNR."""
    title = f"GP model: n = {gp.n}, D = {gp.D} inputs"
    if isinstance(gp, SparseGP):
        title = f"sparse GP model (FITC): n = {gp.n}, M = {gp.M} pseudo-inputs, D = {gp.D} inputs"
    table = Table(title=title, title_justify="left")
    table.add_column("output")
    for name in inputs:
        table.add_column(escape(f"ℓ[{name}]"), justify="right")
    for col in ("signal std", "noise std", "SNR", "NLL"):
        table.add_column(col, justify="right")
    for a, out in enumerate(outputs):
        table.add_row(
            escape(out),
            *(f"{np.exp(v):.4g}" for v in gp.log_ell[a]),
            f"{np.exp(gp.log_sf[a]):.4g}",
            f"{np.exp(gp.log_sn[a]):.4g}",
            f"{gp.snr[a]:.4g}",
            f"{nll[a]:.4g}",
        )
    return table


def fit(
    run_path: Path,
    *,
    iteration: int | None = None,
    force: bool = False,
    trials: list[int] | None = None,
    data_sha256: str | None = None,
    progress: Console | None = None,
    max_memory: str | None = None,
) -> FitResult:
    """Train the GP dynamics model of one iteration and write ``iter-III/model.npz`` + ``.json``.

    ``trials`` (indices) replaces :func:`training_trials` as the training set: ``pilco
    repair`` refits a damaged model on the trials it was trained on (the stage figures'
    ``trials``), although trials recorded since then would now belong to it; with
    ``data_sha256`` (the recorded training-set hash) a different training set is refused
    before anything is trained or written.

    Steps
    -----
    1. Open the run, its config and its system (names, angle indices, target indices).
    2. Choose the iteration (default :func:`default_iteration`; a later one is refused).
    3. Read the training trials (:func:`training_trials`, or ``trials``) and build X, Y
       (:func:`core.dataset.training_data`) and their hash.
    4. Skip if the fit is done, its model is intact and the hash is unchanged (unless
       ``force``); otherwise say why it refits. With ``model.kind = "bnn"`` the dropout
       network is trained and written instead of steps 5-7
       (:func:`pilco_cli.deepmodel.fit_bnn`).
    5. First starts: the previous iteration's model (warm) if its fit is done, else data-scaled;
       full or sparse (``model.kind``, module docstring), and the previous pseudo-inputs.
       Refuse if the estimated peak memory (:func:`pilco_cli.resources.fit_estimate`)
       exceeds ``max_memory`` (a ``--max-memory`` value; None: the memory available).
    6. Inside the ``fit`` stage of run.json: train each output's hyperparameters with
       ``rng("fit", III)`` (on a subset from ``rng("fit", III, 1)`` for a large sparse fit),
       then, if sparse, the pseudo-inputs (:func:`_fit_sparse`); build the model, write
       model.npz then model.json, record their hashes and the figures. Off a terminal,
       ``progress`` (:class:`pilco_cli.progress.StageLog`; default stderr) gets a start line
       (n, D, E) and an end line (seconds, NLL).
    7. Print the summary table.

    Returns
    -------
    FitResult

    Raises
    ------
    UserError
        No trials, an iteration whose previous rollout is missing, unreadable or foreign
        trials, an unusable previous model, too little memory, or a training failure.
    """
    console = _console()
    # 1) run, config, system
    rd = RunDir.open(run_path)
    config = rd.load_config()
    system = build_system(config, source=str(rd.config_path))
    state_names, control_names = tuple(system.state_names), tuple(system.control_names)
    angles = tuple(system.angle_indices)
    targets = list(config.model.targets or state_names)  # names checked by build_system
    target_indices = [state_names.index(name) for name in targets]
    inputs = gp_input_names(state_names, control_names, angles)
    outputs = [f"d_{name}" for name in targets]
    mc = config.model
    for key in ("snr_max", "lengthscale_max_factor"):  # the penalty's ranges (core.gp.penalty)
        if getattr(mc, key) <= 1.0:
            raise UserError(
                f"{rd.config_path}: model.{key} = {getattr(mc, key)} must be greater than 1 "
                "(it is a ratio bounding the GP's hyperparameters); fix the source config and "
                f"run `pilco init CONFIG --run {arg(rd.path)} --force` (which deletes the run's "
                "trials and results)"
            )
    # 2) iteration
    ledger = rd.ledger
    default = default_iteration(ledger)
    it = default if iteration is None else iteration
    if it > default:
        last = last_rollout(ledger)
        done = (
            f"the last complete rollout is of iteration {last}"
            if last
            else "no rollout is complete"
        )
        raise UserError(
            f"{rd.path}: cannot fit iteration {it} yet: {done}, so the next model is "
            f"iteration {default} (`pilco fit {arg(rd.path)}` fits it)"
        )
    path = rd.iter_dir(it) / MODEL_FILE
    # 3) training set
    if trials is None:
        records = training_trials(ledger, it)
    else:
        records = [t for t in ledger.trials if t.index in set(trials)]
    if not records:
        raise UserError(
            f"{rd.path} has no trials to train the model on: run `pilco collect {arg(rd.path)} "
            "--random` first"
        )
    pairs = []
    for rec in records:
        trial = read_trial(rd.path / rec.file)
        if (trial.info.state_names, trial.info.control_names) != (state_names, control_names):
            raise UserError(
                f"{rd.path / rec.file}: its states [{', '.join(trial.info.state_names)}] and "
                f"controls [{', '.join(trial.info.control_names)}] are not those of the run's "
                f"system [{', '.join(state_names)}] and [{', '.join(control_names)}]; remove "
                "it from the run or re-record it"
            )
        pairs.append((trial.states, trial.controls))
    X, Y = training_data(pairs, angles, target_indices)
    n = X.shape[0]
    if n < 2:
        raise UserError(
            f"{rd.path}: {n} transition in the trials, the model needs at least 2: record "
            "more (`pilco collect --random --trials K`) or a longer system.horizon"
        )
    data_hash = training_set_hash(X, Y)
    if data_sha256 is not None and data_hash != data_sha256:
        raise UserError(
            f"{path}: cannot remake the model as it was: its training set had sha256 "
            f"{data_sha256[:12]}…, the trials it is given have {data_hash[:12]}… (run.json of "
            "a run made before the training trials were recorded, with trials added since); "
            f"nothing was changed: `pilco fit {arg(rd.path)} --iteration {it} --force` refits it "
            "on the current trials (a different model)"
        )
    # 4) idempotence
    rel = rd.relative(path)
    if _done(ledger, STAGE, it):
        try:
            _, doc = read_model(path)
            reason = None if doc["data_sha256"] == data_hash else "trials"
        except UserError as e:
            doc, reason = None, f"{e}"
        if reason is None and not force:
            typer.echo(
                f"iteration {it}: {rel} is up to date (n = {n}, training set sha256 "
                f"{data_hash[:12]}): nothing to do; --force refits"
            )
            return FitResult(it, path, True, data_hash)
        if reason == "trials":
            typer.echo(
                f"iteration {it}: the trials changed since {rel} was fitted (n = {doc['n']} → "
                f"{n}, sha256 {doc['data_sha256'][:12]} → {data_hash[:12]}): refitting"
            )
        elif reason is not None:
            typer.echo(f"iteration {it}: {rel} is unusable, refitting ({reason})")
        else:
            typer.echo(f"iteration {it}: refitting {rel} (--force)")
    if mc.kind == "bnn":  # DeepPILCO's dropout network (pilco_cli.deepmodel)
        fit_bnn(
            rd,
            config,
            it,
            X,
            Y,
            path=path,
            records=records,
            inputs=inputs,
            outputs=outputs,
            extra={
                "iteration": it,
                "state_names": list(state_names),
                "control_names": list(control_names),
                "angle_indices": list(angles),
                "targets": targets,
                "target_indices": target_indices,
                "trials": [r.file for r in records],
            },
            data_hash=data_hash,
            log=StageLog(progress, f"iteration {it} fit"),
        )
        return FitResult(it, path, False, data_hash)
    # 5) first starts
    E, D = Y.shape[1], X.shape[1]
    prev_path = rd.iter_dir(it - 1) / MODEL_FILE
    if it > 1 and _done(ledger, STAGE, it - 1):
        prev, prev_doc = read_model(
            prev_path,
            remedy=f"the warm start of iteration {it} needs it; remake it with "
            f"`pilco fit {arg(rd.path)} --iteration {it - 1} --force`",
        )
        if prev["log_ell"].shape != (E, D):
            raise UserError(
                f"{prev_path}: a model of {prev_doc['E']} outputs and {prev_doc['D']} inputs, "
                f"but iteration {it} has {E} outputs and {D} inputs; remake it with "
                f"`pilco fit {arg(rd.path)} --iteration {it - 1} --force`"
            )
        H0 = np.column_stack([prev["log_ell"], prev["log_sf"], prev["log_sn"]])
        # the pseudo-inputs start from the previous ones only where FITC moves them; held
        # (inducing_train = "hyperparameters" or no iterations) they would never follow the
        # data, so they are selected afresh from this iteration's training inputs
        moves_U = mc.inducing_train != "hyperparameters" and mc.inducing_max_iter > 0
        warm_U = prev.get("U") if moves_U else None
        init = {
            "kind": "warm",
            "iteration": it - 1,
            "file": rd.relative(prev_path),
            "arrays_sha256": prev_doc["arrays_sha256"],
        }
        start = f"warm start from {rd.relative(prev_path)}"
    else:
        H0, init, start = None, {"kind": "data_scaled"}, "data-scaled start"
        warm_U = None
    sparse = mc.kind == "sparse" or (mc.kind == "auto" and n > mc.inducing)
    M = inducing_count(mc, n) if sparse else None
    subset = mc.hyp_subset if sparse and n > mc.hyp_subset else None
    n_mean = min(n, mc.residual_subset) if sparse and mc.inducing_init == "residual" else None
    check_memory(
        fit_estimate(n, D, E, M=M, n_hyp=subset, n_mean=n_mean, stage=f"fit of iteration {it}"),
        max_memory,
    )
    typer.echo(
        f"iteration {it}: fitting {E} GP output(s) on n = {n} transitions from "
        f"{len(records)} trial(s), D = {D} inputs; {start}, {mc.restarts} restart(s), "
        f"at most {mc.max_iter} iterations each"
        + (
            f"; then a sparse GP (FITC) on M = {M} pseudo-inputs"
            + (
                " (the training inputs)"
                if M == n
                else " (warm start)"
                if warm_U is not None
                else f" ({mc.inducing_init} selection)"
            )
            + (f", hyperparameters on a random subset of {subset} points" if subset else "")
            if sparse
            else ""
        )
    )
    # 6) train, write, record
    log = StageLog(progress, f"iteration {it} fit")
    log.start(
        f"n = {n} training points from {len(records)} trial(s), D = {D} inputs, E = {E} outputs"
    )
    with rd.stage(STAGE, it) as stage_rec:
        rng = rd.rng(STAGE, it)
        sparse_rng = rd.rng(STAGE, it, 1)
        if subset:
            rows = np.sort(sparse_rng.choice(n, size=subset, replace=False))
            Xh, Yh = X[rows], Y[rows]
        else:
            Xh, Yh = X, Y
        H, infos = np.empty((E, D + 2)), []
        t_all = time.perf_counter()
        for a, out in enumerate(outputs):
            # one output at a time (for progress); the shared generator draws the same
            # perturbed starts as one call over all outputs would
            label = f"  output {a + 1}/{E} {out}"
            h0 = None if H0 is None else H0[a]
            if console.is_terminal:
                with console.status(f"{label}: training ..."):
                    gp_a, info = _fit_one(Xh, Yh[:, [a]], rng, mc, h0)
            else:
                gp_a, info = _fit_one(Xh, Yh[:, [a]], rng, mc, h0)
            H[a] = gp_a.hyp_matrix()[0]
            infos.append(info)
            typer.echo(
                f"{label}: NLL {info.nlml[0]:.4g}, SNR {info.snr[0]:.4g}, "
                f"{info.n_evals[0]} evaluations, {info.time[0]:.2f} s"
            )
        nll, snr, objective, n_evals, best_start, seconds = (
            np.concatenate([getattr(info, key) for info in infos])
            for key in ("nlml", "snr", "objective", "n_evals", "best_start", "time")
        )
        sparse_doc = None
        try:
            if sparse:
                gp, nll, sparse_doc = _fit_sparse(
                    X, Y, H, nll, subset is not None, M, warm_U, sparse_rng, mc, console
                )
                snr = gp.snr.copy()
            else:
                gp = GP(X, Y, H[:, :D], H[:, D], H[:, D + 1])
        except GPError as e:
            raise UserError(
                f"{rd.path}: the trained model of iteration {it} cannot be factorised ({e}); "
                "lower model.snr_max or record more varied trials"
            ) from None
        total = time.perf_counter() - t_all

        def per(values: np.ndarray) -> dict:
            return dict(zip(outputs, values.tolist(), strict=True))

        save_model(
            path,
            gp,
            input_names=inputs,
            output_names=outputs,
            extra={
                "iteration": it,
                "nll": per(nll),
                "snr": per(snr),
                "objective": per(objective),
                "state_names": list(state_names),
                "control_names": list(control_names),
                "angle_indices": list(angles),
                "targets": targets,
                "target_indices": target_indices,
                "trials": [r.file for r in records],
                **(
                    {
                        "nll_full": per(np.asarray(sparse_doc["nll_full"])),
                        "nll_gap": sparse_doc["nll_gap"],
                    }
                    if sparse
                    else {}
                ),
                "fit": {
                    "model_kind": "sparse" if sparse else "full",
                    "kind_setting": mc.kind,
                    "inducing": mc.inducing,
                    "inducing_fraction": mc.inducing_fraction,
                    **({"sparse": sparse_doc} if sparse else {}),
                    "init": init,
                    "rng": {"stage": STAGE, "iteration": it, "seed": ledger.seed},
                    "restarts": mc.restarts,
                    "max_iter": mc.max_iter,
                    "snr_max": mc.snr_max,
                    "lengthscale_max_factor": mc.lengthscale_max_factor,
                    "n_evals": per(n_evals),
                    "best_start": per(best_start),
                    "seconds": per(seconds),
                    "total_seconds": total,
                },
            },
        )
        stage_rec.files = rd.record_files(path, path.with_suffix(".json"))
        stage_rec.figures = {
            "nll": per(nll),
            "snr": per(snr),
            "n": n,
            "seconds": round(total, 3),
            "data_sha256": data_hash,
            "warm_start": init["kind"] == "warm",
            "trials": [r.index for r in records],
            "model_kind": "sparse" if sparse else "full",
        }
        if sparse:
            stage_rec.figures.update(
                M=M,
                nll_gap=sparse_doc["nll_gap"],
                seconds_sparse=round(sparse_doc["seconds"], 3),
            )
        ledger.iterations[it].figures.update({"train_nll": float(nll.sum()), "train_n": n})
    gap = sparse_doc["nll_gap"] if sparse_doc is not None else None
    log.end(
        f"NLL {nll.sum():.4g} (summed over the outputs)"
        + (
            ""
            if gap is None
            else f"; sparse, M = {M}: NLL gap to the full GP (sparse - full) {gap:.4g}"
        )
    )
    # 7) summary
    console.print(_summary_table(gp, inputs, outputs, nll))
    typer.echo(f"iteration {it}: wrote {rel} and {rd.relative(path.with_suffix('.json'))}")
    return FitResult(it, path, False, data_hash)


def _fit_sparse(
    X: np.ndarray,
    Y: np.ndarray,
    H: np.ndarray,
    nll_hyp: np.ndarray,
    on_subset: bool,
    M: int,
    warm_U: np.ndarray | None,
    rng: np.random.Generator,
    mc: ModelConfig,
    console: Console,
) -> tuple[SparseGP, np.ndarray, dict]:
    """The sparse phase of a fit: pseudo-inputs and/or hyperparameters by FITC.

    Parameters
    ----------
    X, Y : ndarray of shape (n, D), (n, E)
        The whole training set.
    H : ndarray of shape (E, D + 2)
        The full GP's trained hyperparameters.
    nll_hyp : ndarray of shape (E,)
        The full GP's NLL from its training (on all n points unless ``on_subset``).
    on_subset : bool
        The hyperparameters were trained on a subset: the full GP's NLL on all n points is
        recomputed (one Cholesky factorisation per output).
    M : int
        Number of pseudo-inputs (<= n).
    warm_U : ndarray of shape (M', D) or None
        The previous model's pseudo-inputs.
    rng : numpy.random.Generator
        ``rd.rng("fit", III, 1)`` (after the subset draw).
    mc : ModelConfig

    Returns
    -------
    gp : SparseGP
    nll : ndarray of shape (E,)
        FITC NLL per output.
    doc : dict
        ``init`` ("warm", "random", "farthest", "residual" or "training_inputs"), ``train``
        (what FITC trained: ``model.inducing_train``, or "none" where nothing was),
        ``max_iter``, ``hyp_subset`` (size or None), ``n_evals``, ``seconds``,
        ``objective_start``, ``objective``, ``hyp_full`` (the full GP's hyperparameters H,
        E rows of ``[log ℓ (D), log α, log σ_ε]``, where the FITC training started), ``nll_full``
        (per output at H, None where K̃ cannot be factorised) and ``nll_gap`` (Σ nll -
        Σ nll_full, or None).

    Steps
    -----
    1) the first pseudo-inputs (:func:`core.sparse.initial_inducing` by
       ``model.inducing_init``: ``farthest`` in the distance of the shortest length scale of
       each input over the outputs, ``residual`` on the posterior mean of the full GP with
       hyperparameters H, conditioned on all n points or on a seeded subset of
       ``model.residual_subset`` of them; warm if given); with
       M = n the training inputs themselves, and no training (step 2 skipped: the sparse
       model is then the full GP up to the ridge);
    2) :func:`core.sparse.fit_sparse`, unless ``model.inducing_max_iter`` is 0 (the first
       pseudo-inputs kept as they are);
    3) the full GP's NLL on all n points and the gap.
    """
    label = f"  pseudo-inputs: {M} shared by {Y.shape[1]} output(s)"
    n, D = X.shape

    def untrained(U: np.ndarray) -> tuple[SparseGP, SparseFitInfo]:
        t0 = time.perf_counter()
        gp = SparseGP(X, Y, U, H[:, :D], H[:, D], H[:, D + 1])
        nll = gp.neg_log_likelihoods()
        info = SparseFitInfo(nll, float(nll.sum()), float(nll.sum()), 0, 0.0, "none")
        return gp, replace(info, time=time.perf_counter() - t0)

    if M == n:
        # 1-2) as many pseudo-inputs as points: the training inputs themselves, not trained
        gp, info = untrained(X)
        init = "training_inputs"
    else:
        # 1) first pseudo-inputs
        scale = np.exp(H[:, :D].min(axis=0))  # the shortest length scale of each input
        values = warm_values = None
        # the residual selection's mean, unless the warm rows are all the pseudo-inputs
        if mc.inducing_init == "residual" and (warm_U is None or len(warm_U) < M):
            rows = (
                np.sort(rng.choice(n, size=mc.residual_subset, replace=False))
                if n > mc.residual_subset
                else slice(None)
            )
            at = (X,) if warm_U is None else (X, warm_U)
            values, *rest = posterior_mean(X[rows], Y[rows], H, *at)
            warm_values = rest[0] if rest else None
        U0 = initial_inducing(
            X,
            M,
            rng,
            warm=warm_U,
            method=mc.inducing_init,
            scale=scale,
            hyp=H,
            values=values,
            warm_values=warm_values,
        )
        init = "warm" if warm_U is not None else mc.inducing_init
    if M < n and mc.inducing_max_iter == 0:
        # 2) no training asked: the first pseudo-inputs as they are
        gp, info = untrained(U0)
    elif M < n:
        # 2) FITC training
        kw = {
            "max_iter": mc.inducing_max_iter,
            "train": mc.inducing_train,
            "snr_max": mc.snr_max,
            "ls_max": mc.lengthscale_max_factor,
        }
        if console.is_terminal:
            with console.status(f"{label}: training ..."):
                gp, info = fit_sparse(X, Y, H, U0, **kw)
        else:
            gp, info = fit_sparse(X, Y, H, U0, **kw)
    # 3) the full GP's NLL on all points and the gap
    if on_subset:
        nll_full = []
        for a in range(Y.shape[1]):
            try:
                nll_full.append(neg_log_likelihood(H[a], X, Y[:, a], grad=False)[0])
            except np.linalg.LinAlgError:
                nll_full.append(None)
    else:
        nll_full = [float(v) for v in nll_hyp]
    gap = None if None in nll_full else float(info.nll.sum() - sum(nll_full))
    full = "" if gap is None else f", full GP {sum(nll_full):.6g}, gap (sparse - full) {gap:.4g}"
    typer.echo(
        f"{label}: FITC NLL {info.nll.sum():.6g}{full}, {info.n_evals} evaluations, "
        f"{info.time:.2f} s"
    )
    doc = {
        "init": init,
        "train": info.train,
        "max_iter": mc.inducing_max_iter,
        "hyp_subset": mc.hyp_subset if on_subset else None,
        "n_evals": info.n_evals,
        "seconds": info.time,
        "objective_start": info.objective_start,
        "objective": info.objective,
        "nll_full": nll_full,
        "nll_gap": gap,
        "hyp_full": H.tolist(),
    }
    return gp, info.nll, doc


def _fit_one(
    X: np.ndarray,
    y: np.ndarray,
    rng: np.random.Generator,
    mc: ModelConfig,
    h0: np.ndarray | None,
) -> tuple[GP, FitInfo]:
    """:func:`core.gp.fit` of one output.

    Parameters
    ----------
    X : ndarray of shape (n, D)
    y : ndarray of shape (n, 1)
    rng : numpy.random.Generator
    mc : ModelConfig
        restarts, max_iter, snr_max, lengthscale_max_factor.
    h0 : ndarray of shape (D + 2,) or None
        First start (warm), or None for the data-scaled start.
    """
    return gp_fit(
        X,
        y,
        rng=rng,
        restarts=mc.restarts,
        max_iter=mc.max_iter,
        snr_max=mc.snr_max,
        ls_max=mc.lengthscale_max_factor,
        init=None if h0 is None else h0[None, :],
    )
