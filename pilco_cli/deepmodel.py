"""The stages' side of DeepPILCO (``model.kind = "bnn"``, README "DeepPILCO").

* :func:`fit_bnn` -- ``pilco fit``'s training of the dropout network (:mod:`core.bnn`) and
  its ``model.npz`` + ``model.json`` (:func:`pilco_cli.artifacts.save_bnn`);
* :func:`bnn_problems` -- ``pilco optimize``'s J(θ) on it (:mod:`core.deep`), which the stage
  minimises by Adam (:func:`core.deep.adam_policy`, ``bnn.policy_steps``,
  ``bnn.policy_learning_rate``).

Determinism
-----------
The network of iteration III starts from :func:`core.bnn.init_bnn` with
``RunDir.rng("fit", III)`` (a fresh start every iteration, no warm start) and is trained by
:func:`core.bnn.train` with the same generator; the held-out check's split and its MC-dropout
masks are drawn from ``RunDir.rng("fit", III, 1)``, its network from ``RunDir.rng("fit", III,
2)``. The result is a function of the run seed, the config and the trials, so a resumed run
reproduces an uninterrupted one and ``--force`` rewrites the same arrays.

Training report
---------------
Before training, a seeded tenth of the training pairs (at least one, none with fewer than 10
pairs) is held out once to measure the network, trained on the rest with the same settings,
against the untrained network on those pairs (MC-dropout mean, standardised squared error);
model.json's ``fit.heldout`` records both, and the network written is then trained on all
pairs. ``fit.loss_start`` and ``fit.loss_end`` are the dropout-free training errors before
and after; the curve (the minibatch objective per Adam step) is in model.npz.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import typer

from pilco_cli.build import require_deep
from pilco_cli.config import Config
from pilco_cli.errors import UserError

__all__ = ["bnn_problems", "fit_bnn", "train_configured"]


def train_configured(X: np.ndarray, Y: np.ndarray, config: Config, rng: np.random.Generator):
    """A network of ``[bnn]``'s sizes initialised and trained on ``(X, Y)`` by ``rng``.

    Returns
    -------
    net0 : core.bnn.BNN
        The untrained network (:func:`core.bnn.init_bnn`).
    net : core.bnn.BNN
        After ``bnn.train_steps`` Adam steps (:func:`core.bnn.train`).
    info : core.bnn.TrainInfo
    """
    from core.bnn import init_bnn, train

    bc = config.bnn
    net0 = init_bnn(X, Y, bc.hidden, bc.dropout, rng, bc.activation)
    net, info = train(
        net0,
        X,
        Y,
        rng,
        steps=bc.train_steps,
        batch_size=bc.batch_size,
        learning_rate=bc.learning_rate,
        weight_decay=bc.weight_decay,
    )
    return net0, net, info


def _heldout_check(
    X: np.ndarray, Y: np.ndarray, config: Config, rng_init: np.random.Generator, split_rng
) -> dict[str, Any] | None:
    """The held-out error of the untrained and the trained network (module docstring)."""
    from core.bnn import predict_mc

    n = X.shape[0]
    if n < 10:
        return None
    order = split_rng.permutation(n)
    m = max(1, n // 10)
    test, fit_rows = np.sort(order[:m]), np.sort(order[m:])
    net0, net1, _ = train_configured(X[fit_rows], Y[fit_rows], config, rng_init)

    def err(net) -> float:
        mean, _ = predict_mc(net, X[test], rng=split_rng, samples=20)
        return float(np.mean(np.sum(((mean - Y[test]) / net.y_std) ** 2, axis=1)))

    return {"n_test": int(m), "untrained": err(net0), "trained": err(net1)}


def fit_bnn(
    rd: Any,
    config: Config,
    it: int,
    X: np.ndarray,
    Y: np.ndarray,
    *,
    path: Path,
    records: list,
    inputs: list[str],
    outputs: list[str],
    extra: dict[str, Any],
    data_hash: str,
    log: Any,
) -> None:
    """Train the dropout network of iteration ``it`` and write ``path`` (inside the fit stage).

    Parameters
    ----------
    rd : RunDir
    config : Config
    it : int
    X : ndarray of shape (n, D)
    Y : ndarray of shape (n, E)
    path : Path
        ``iter-III/model.npz``.
    records : list of TrialRecord
        The training trials.
    inputs, outputs : list of str
        The model's input and output names.
    extra : dict
        model.json keys of the fit stage (names, angle indices, targets, trials).
    data_hash : str
        :func:`pilco_cli.artifacts.training_set_hash` of X and Y.
    log : StageLog

    Steps
    -----
    1. JAX present (:func:`pilco_cli.build.require_deep`).
    2. Inside the ``fit`` stage of run.json: the held-out check (module docstring), then the
       network on all pairs from ``rng("fit", III)``; write model.npz + model.json, record
       their hashes and the figures (``train_mse``, ``heldout_mse``, ``n``, seconds).
    """
    # 1) JAX
    require_deep(str(rd.config_path), "model.kind = 'bnn' (DeepPILCO's dropout network)")
    from pilco_cli.artifacts import save_bnn

    bc = config.bnn
    n, D = X.shape
    E = Y.shape[1]
    typer.echo(
        f"iteration {it}: training a dropout network (BNN, hidden {bc.hidden}, dropout "
        f"{bc.dropout:g}) on n = {n} transitions from {len(records)} trial(s), D = {D} "
        f"inputs, E = {E} outputs; {bc.train_steps} Adam steps of {bc.batch_size} pairs"
    )
    log.start(f"n = {n} training points, D = {D} inputs, E = {E} outputs (BNN)")
    # 2) train, write, record
    with rd.stage("fit", it) as stage_rec:
        t0 = time.perf_counter()
        rng = rd.rng("fit", it)
        heldout = _heldout_check(X, Y, config, rd.rng("fit", it, 2), rd.rng("fit", it, 1))
        net0, net, info = train_configured(X, Y, config, rng)
        total = time.perf_counter() - t0
        if not (np.all(np.isfinite(info.curve)) and np.isfinite(info.loss_end)):
            raise UserError(
                f"{rd.path}: the network of iteration {it} diverged in training (non-finite "
                "loss); lower bnn.learning_rate"
            )
        save_bnn(
            path,
            net,
            X,
            Y,
            info.curve,
            input_names=inputs,
            output_names=outputs,
            extra={
                **extra,
                "fit": {
                    "model_kind": "bnn",
                    "kind_setting": "bnn",
                    "init": {"kind": "glorot_uniform"},
                    "rng": {"stage": "fit", "iteration": it, "seed": rd.ledger.seed},
                    "settings": bc.model_dump(mode="json"),
                    "loss_start": info.loss_start,
                    "loss_end": info.loss_end,
                    "heldout": heldout,
                    "seconds_train": info.seconds,
                    "total_seconds": total,
                },
            },
        )
        stage_rec.files = rd.record_files(path, path.with_suffix(".json"))
        stage_rec.figures = {
            "n": n,
            "seconds": round(total, 3),
            "data_sha256": data_hash,
            "warm_start": False,
            "trials": [r.index for r in records],
            "model_kind": "bnn",
            "train_mse": info.loss_end,
            **({"heldout_mse": heldout["trained"]} if heldout else {}),
        }
        rd.ledger.iterations[it].figures.update({"train_n": n, "train_mse": info.loss_end})
    held = (
        f"; held-out error {heldout['untrained']:.4g} untrained → {heldout['trained']:.4g}"
        if heldout
        else ""
    )
    log.end(f"training error {info.loss_start:.4g} → {info.loss_end:.4g}{held}")
    rel = rd.relative(path)
    typer.echo(
        f"iteration {it}: BNN training error (standardised, no dropout) {info.loss_start:.4g} "
        f"→ {info.loss_end:.4g}{held}, {total:.1f} s; wrote {rel} and "
        f"{rd.relative(path.with_suffix('.json'))}"
    )


def bnn_problems(
    config: Config, system: Any, model_path: Path, rng: np.random.Generator
) -> tuple[Any, Any, dict[str, Any], Any]:
    """DeepPILCO's J(θ) for ``pilco optimize``: the problem predicted with and the one
    optimised on (the same unless ``optimizer.init_std_scale`` widens x0).

    Both share one draw of the random numbers (:func:`core.deep.draw` from ``rng``,
    ``RunDir.rng("optimize", III)``): ``bnn.particles`` masks and particles, so J(θ) is
    deterministic, every start and restart of the stage sees the same J, and the prediction
    written is that of the J optimised. ``model.propagation = "moment_matching"`` refits
    the cloud after every step (DeepPILCO), ``"particles"`` does not. With ``bnn.resample``
    one seed is drawn from ``rng`` after those numbers, and Adam step k of every
    optimisation of the stage takes its gradient on the plan's J under the numbers of
    :func:`core.deep.step_numbers` (seed, k).

    Returns
    -------
    problem, plan : core.particles.ParticleProblem
    info : dict
        ``n`` and ``E`` of the model, ``particles``, ``refit``, ``resample``, for the log and
        policy.json.
    resample : callable or None
        ``resample(k)``: the plan's problem for Adam step k (:func:`core.deep.adam_policy`);
        None without ``bnn.resample``.

    Raises
    ------
    UserError
        A model that is not a BNN (the config was changed since the fit), or one that does not
        predict every state's change from the GP's inputs.
    """
    require_deep(str(model_path), "model.kind = 'bnn' (DeepPILCO's dropout network)")
    from core.deep import bnn_model, deep_problem, draw, step_numbers
    from pilco_cli.artifacts import BNN_KIND, load_bnn, model_file_kind
    from pilco_cli.build import build_cost, initial_state, input_map

    if model_file_kind(model_path) not in (BNN_KIND, None):
        raise UserError(
            f"{model_path}: a GP model, but the run's config has model.kind = 'bnn'; refit it "
            f"with `pilco fit {model_path.parent.parent} --iteration "
            f"{int(model_path.parent.name.split('-')[-1])} --force`"
        )
    net = load_bnn(model_path)
    imap = input_map(system)
    names = list(system.state_names)
    targets = list(config.model.targets or names)
    if targets != names or net.E != imap.D or net.D != imap.gp_dim:
        raise UserError(
            f"the long-term prediction needs a model predicting the change of every state in "
            f"state order [{', '.join(names)}] from {imap.gp_dim} inputs; this network has "
            f"{net.E} output(s) [{', '.join(targets)}] and {net.D} inputs (leave model.targets "
            "unset)"
        )
    H = config.system.steps
    masks, numbers = draw(rng, config.bnn.particles, net, imap.D, H)
    refit = config.model.propagation != "particles"

    def problem_for(std_scale: float):
        mu0, Sigma0 = initial_state(config, std_scale)
        return deep_problem(
            net,
            masks,
            numbers,
            u_max=np.asarray(system.u_max, dtype=np.float64),
            cost=build_cost(config, system),
            imap=imap,
            mu0=mu0,
            Sigma0=Sigma0,
            H=H,
            exploration=config.cost.exploration,
            refit=refit,
        )

    problem = problem_for(1.0)
    scale = config.optimizer.init_std_scale
    plan = problem if scale == 1.0 else problem_for(scale)
    resample = None
    if config.bnn.resample:
        seed = int(rng.integers(2**63))

        def resample(k: int):
            # the plan with step k's masks and numbers (its cost and x0 are built once)
            masks_k, numbers_k = step_numbers(seed, k, config.bnn.particles, net, imap.D, H)
            return replace(plan, model=bnn_model(net, masks_k), numbers=numbers_k)

    info = {
        "E": net.E,
        "particles": config.bnn.particles,
        "refit": refit,
        "resample": config.bnn.resample,
    }
    return problem, plan, info, resample
