"""``pilco optimize``: improve the policy under the model → ``iter-III/policy.npz``.

Iterations and inputs
---------------------
Iteration III (default: the current one, :func:`pilco_cli.stages.fit.default_iteration`)
needs its model, ``iter-III/model.npz``, recorded as done by ``pilco fit``. The optimisation
starts from the policy of iteration III - 1 when run.json records its ``optimize`` as done (a
warm start; that policy must then load, and with ``optimizer.warm_curvature`` also its
``curvature.npz``), else from the config's initial policy
(:func:`pilco_cli.build.initial_policy` with ``RunDir.rng("policy-init", 1)``). It minimises
J(θ) with :func:`core.learn.improve_policy` (``[optimizer]``; the RBF length scales bounded by
``policy.lengthscale_range``). With ``optimizer.restarts = R`` it then optimises R more times,
each from a fresh initial policy drawn with ``RunDir.rng("policy-init", III, r)``, r = 1..R,
and keeps the policy of lowest predicted J (J0 stays J of the start policy; the evaluations
of every start are counted and traced, ``start`` numbering them from 0). The restarts are
skipped when ``optimizer.restart_after_success`` is false and the warm start succeeded in its
own trial (the rollout of iteration III - 1). J is that of x0 ~ N(init_mean,
diag((optimizer.init_std_scale * init_std)²)), the distribution the policy is optimised for;
the prediction and ``predicted_J`` are those of the trials' own distribution (the same J when
the scale is 1).

With ``model.propagation = "particles"`` (README "Particles") J is the mean cost of
``model.particles`` sampled trajectories (:class:`core.particles.ParticleProblem`), on common
random numbers drawn once per iteration from ``RunDir.rng("optimize", III)`` and shared by the
start, the restarts and the prediction, so J(θ) is deterministic and a resumed run reproduces
an uninterrupted one; prediction.npz then holds the particles' per-step sample mean and
covariance. With ``model.particle_dropout`` = p > 0 the J optimised (``J0``, ``J``) is that of
the policy with its basis functions dropped by fixed masks (MC-PILCO's policy dropout,
:mod:`core.particles`); the prediction and ``predicted_J`` are the policy's own, without.
With ``optimizer.method = "Adam"`` each optimisation is ``optimizer.adam_steps`` Adam steps
(:func:`core.deep.adam_policy`, MC-PILCO's optimiser); with ``optimizer.resample`` each
step's gradient is on its own draw of the particles' numbers and masks
(:func:`_particle_resample`, seeded by one draw of the stage's generator after the fixed
numbers).

With ``model.kind = "bnn"`` (DeepPILCO, README "DeepPILCO") J is the mean cost of
``bnn.particles`` particles through the dropout network, each with its own mask, the cloud
moment-matched after every step (:func:`pilco_cli.deepmodel.bnn_problems`; masks and numbers
from ``RunDir.rng("optimize", III)``, shared by the start, the restarts and the prediction),
and each optimisation is ``bnn.policy_steps`` Adam steps (:func:`core.deep.adam_policy`)
instead of L-BFGS-B (with ``bnn.resample`` each step's gradient on its own draw); no memory
estimate is made (the cloud is small).

With ``safety.enabled`` (SafePILCO, README "Safety") the objective is J + ξ (1 - Q)
(:func:`core.learn.safe_objective`; ``J0`` and ``J`` are that objective), and after the
restarts :func:`_safe_loop` judges the policy by its Q under the trials' own distribution:
ξ raised and the policy re-optimised while Q <= ε (traced as further starts), then the
fallback when it is still unsafe. The policy written is the one the rollout applies (or, for
``applied = 'random'``, the optimised one, as the next warm start); policy.json's ``safety``
holds the loop's history and reason, prediction.json's ``safety`` the per-step probability of
being inside the box (``p_inside``) and Q; run.json's figures Q, ξ, raises, ``safe``,
``applied`` and ``safety_reason``.

Outputs (each written atomically; run.json records the stage as done only after all of them)
-------------------------------------------------------------------------------------------
* ``iter-III/policy.npz`` + ``policy.json`` (:func:`pilco_cli.artifacts.save_policy`): the
  optimised policy, with J0 (J of the start), J, the number of evaluations, the optimiser's
  message and ``inputs`` (the model's and the start policy's array hashes);
* ``iter-III/prediction.npz`` + ``prediction.json``: the predicted state distribution and
  immediate cost at t = 0..H of the optimised policy under the model, and J;
* ``iter-III/curvature.npz`` + ``curvature.json``, only with ``optimizer.warm_curvature``
  (``optimizer.method = "minimize-BFGS"``): the BFGS inverse Hessian at the end of the
  optimisation whose policy was kept (:func:`pilco_cli.artifacts.save_curvature`). The warm
  start of iteration III + 1 begins from it instead of the identity (the restarts from fresh
  policies do not), and its hash is one of that iteration's ``inputs``;
* ``iter-III/optimize.jsonl``: one JSON object per evaluation of J and dJ/dθ,
  ``{"eval": k, "start": r, "J": ..., "grad_norm": ..., "seconds": ...}``, streamed to
  ``optimize.jsonl.PID.partial`` (PID: the optimising process's, so the run lock never removes
  a live trace, see :mod:`pilco_cli.lock`; :func:`partial_trace` finds it) and renamed when
  the stage completes.

Determinism, idempotence, interruption
--------------------------------------
The result is a function of the model file, the start policy (and, with
``optimizer.warm_curvature``, its curvature file) and the config, so a redone stage rewrites
identical arrays. If run.json records the stage as done, its policy and
prediction load, and the recorded inputs equal the current ones, nothing is done (``--force``
redoes it); otherwise it is redone, saying why. Ctrl-C leaves the stage pending with no new
artifact (the partial trace is removed) and exits with code 130; the next call starts again
from the start policy.
"""

from __future__ import annotations

import io
import json
import multiprocessing
import os
import signal
import time
from contextlib import ExitStack, suppress
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from core.learn import PolicyProblem, improve_policy
from core.moments import Block
from core.optimize import Evaluation, OptimizeResult
from core.parallel import Workers
from core.policy import LinearPolicy, RBFPolicy
from pilco_cli.artifacts import (
    load_curvature,
    load_model,
    load_policy,
    load_prediction,
    read_model,
    save_curvature,
    save_policy,
    save_prediction,
)
from pilco_cli.build import (
    POLICY_INIT_STAGE,
    initial_policy,
    input_map,
    particle_numbers,
    policy_problem,
)
from pilco_cli.config import Config
from pilco_cli.deepmodel import bnn_problems
from pilco_cli.errors import UserError, name_path
from pilco_cli.hints import arg
from pilco_cli.progress import StageLog
from pilco_cli.resources import auto_jobs, auto_threads, check_memory, optimize_estimate
from pilco_cli.rundir import Ledger, RunDir
from pilco_cli.stages.fit import MODEL_FILE, default_iteration
from pilco_cli.systems import build_system

__all__ = [
    "CURVATURE_FILE",
    "EXIT_INTERRUPTED",
    "OptimizeOutcome",
    "PARTIAL_TRACE_FILE",
    "POLICY_FILE",
    "PREDICTION_FILE",
    "STAGE",
    "TRACE_FILE",
    "done",
    "last_safe_policy",
    "max_evals",
    "optimize",
    "partial_trace",
]

#: Stage name in run.json.
STAGE = "optimize"
POLICY_FILE = "policy.npz"
PREDICTION_FILE = "prediction.npz"
TRACE_FILE = "optimize.jsonl"
#: The BFGS inverse Hessian of the kept optimisation (``optimizer.warm_curvature`` only).
CURVATURE_FILE = "curvature.npz"
#: The trace while the optimisation runs, ``.format(pid=...)`` (removed on Ctrl-C, by the run
#: lock after a kill once its process is gone).
PARTIAL_TRACE_FILE = "optimize.jsonl.{pid}.partial"
#: Exit status after Ctrl-C (128 + SIGINT), as shells report it.
EXIT_INTERRUPTED = 130


@dataclass(frozen=True)
class OptimizeOutcome:
    """What ``pilco optimize`` did.

    Attributes
    ----------
    iteration : int
    path : Path
        ``RUN/iter-III/policy.npz``.
    skipped : bool
        True when the policy was up to date and nothing was optimised.
    J0 : float
        J of the start policy.
    J : float
        J of the optimised policy.
    n_evals : int
    """

    iteration: int
    path: Path
    skipped: bool
    J0: float
    J: float
    n_evals: int


def done(ledger: Ledger, stage: str, iteration: int) -> bool:
    """Whether run.json records ``stage`` of ``iteration`` as done (``running`` is not)."""
    it = ledger.iterations.get(iteration)
    return it is not None and stage in it.stages and it.stages[stage].state == "done"


def max_evals(config: Config) -> int:
    """The evaluation budget: ``optimizer.max_evals``, or 30 per line search when unset
    (``optimizer.method = "Adam"``: ``optimizer.adam_steps + 1``)."""
    oc = config.optimizer
    if oc.method == "Adam":
        return oc.adam_steps + 1
    return oc.max_evals if oc.max_evals is not None else 30 * oc.max_iter


def _adam_settings(config: Config) -> dict[str, Any] | None:
    """Adam's settings when the stage optimises by Adam, else None.

    DeepPILCO (``model.kind = "bnn"``) always: ``bnn.policy_steps``, ``bnn.policy_learning_rate``,
    ``bnn.policy_lr_decay``, ``bnn.resample``; the GP particles with ``optimizer.method =
    "Adam"``: ``optimizer.adam_steps``, ``learning_rate``, ``lr_decay``, ``resample``.

    Returns
    -------
    dict or None
        ``steps``, ``learning_rate``, ``lr_decay``, ``resample``.
    """
    if config.model.kind == "bnn":
        b = config.bnn
        return {
            "steps": b.policy_steps,
            "learning_rate": b.policy_learning_rate,
            "lr_decay": b.policy_lr_decay,
            "resample": b.resample,
        }
    oc = config.optimizer
    if oc.method != "Adam":
        return None
    return {
        "steps": oc.adam_steps,
        "learning_rate": oc.learning_rate,
        "lr_decay": oc.lr_decay,
        "resample": oc.resample,
    }


def _particle_resample(config: Config, system: Any, plan: Any, seed: int):
    """``resample(k)``: the GP particles' plan on the random numbers of Adam step k.

    Step k's numbers are :func:`pilco_cli.build.particle_numbers` from
    ``numpy.random.default_rng([seed, k])`` (the particles' and, with policy dropout, the
    masks'), so they depend on the stage's seed and k only, as DeepPILCO's
    (:func:`core.deep.step_numbers`); the model, cost and x0 are the plan's.
    """

    def resample(k: int):
        numbers_k = particle_numbers(config, system, np.random.default_rng([int(seed), int(k)]))
        return replace(plan, numbers=numbers_k)

    return resample


def _start_policy(
    rd: RunDir, config: Config, system: Any, it: int
) -> tuple[RBFPolicy | LinearPolicy, dict[str, Any], str]:
    """The start policy of iteration ``it``, its ``inputs`` entry and a phrase for the log.

    The policy of ``it - 1`` if its optimize is done (it must load and fit the config), else
    the config's initial policy from ``rng("policy-init", 1)``.
    """
    imap = input_map(system)
    prev = rd.iter_dir(it - 1) / POLICY_FILE
    if it > 1 and done(rd.ledger, STAGE, it - 1):
        remedy = (
            f"the warm start of iteration {it} needs it; remake it with "
            f"`pilco optimize {arg(rd.path)} --iteration {it - 1} --force`"
        )
        policy, doc = load_policy(prev, remedy=remedy)
        if (doc["policy_kind"], policy.D, policy.F) != (config.policy.kind, imap.D_aug, imap.F):
            raise UserError(
                f"{prev}: a {doc['policy_kind']} policy of {policy.D} inputs and {policy.F} "
                f"controls, but the run's config asks for a {config.policy.kind} policy of "
                f"{imap.D_aug} inputs and {imap.F} controls; {remedy}"
            )
        start = {
            "kind": "warm",
            "iteration": it - 1,
            "file": rd.relative(prev),
            "arrays_sha256": doc["arrays_sha256"],
        }
        return policy, start, f"the policy of iteration {it - 1} ({rd.relative(prev)}, warm start)"
    policy = initial_policy(config, system, rd.rng(POLICY_INIT_STAGE, 1))
    start = {
        "kind": "initial",
        "rng": {"stage": POLICY_INIT_STAGE, "iteration": 1, "seed": rd.ledger.seed},
    }
    return policy, start, f"the initial {config.policy.kind} policy"


def _restarts(ledger: Ledger, config: Config, start: dict[str, Any], it: int) -> tuple[int, str]:
    """How many restarts iteration ``it`` runs, and a phrase for the log.

    ``optimizer.restarts``, or none when ``optimizer.restart_after_success`` is false, the
    start is the warm start of iteration ``it - 1`` and that iteration's rollout is done and
    succeeded: the warm start then already solves the task on the system.
    """
    oc = config.optimizer
    if oc.restarts == 0:
        return 0, ""
    prev = it - 1
    solved = (
        start["kind"] == "warm"
        and done(ledger, "rollout", prev)
        and bool(ledger.iterations[prev].stages["rollout"].figures.get("success", False))
    )
    if solved and not oc.restart_after_success:
        return 0, (
            f"; no restart: the warm start succeeded in its trial of iteration {prev} "
            "(optimizer.restart_after_success = false)"
        )
    return oc.restarts, f"; then {oc.restarts} restart(s) from fresh initial policies"


def _up_to_date(rd: RunDir, it: int, inputs: dict[str, Any], warm_curvature: bool) -> str | None:
    """None if the done stage's artifacts (with ``warm_curvature``, its curvature.npz too)
    load and were made from ``inputs``; else why not."""
    d = rd.iter_dir(it)
    try:
        policy, doc = load_policy(d / POLICY_FILE)
        load_prediction(d / PREDICTION_FILE)
        if warm_curvature:
            load_curvature(d / CURVATURE_FILE, policy.n_params)
    except UserError as e:
        return f"unusable ({e})"
    if not (d / TRACE_FILE).is_file():
        return f"{rd.relative(d / TRACE_FILE)} is missing"
    old = doc.get("inputs", {})
    if old.get("model") != inputs["model"]:
        return "its model changed"
    if old.get("start") != inputs["start"]:
        return "its start policy changed"
    if old.get("curvature") != inputs.get("curvature"):
        return "its start curvature changed"
    return None


def _warm_curvature(
    rd: RunDir, config: Config, it: int, start: dict[str, Any], n_params: int
) -> tuple[np.ndarray | None, dict[str, Any] | None]:
    """The inverse Hessian the warm start begins from, and its ``inputs`` entry.

    With ``optimizer.warm_curvature`` and a warm start: iteration ``it - 1``'s
    ``curvature.npz`` (it must load, of ``n_params`` parameters); otherwise (None, None): the
    identity.
    """
    if not config.optimizer.warm_curvature or start["kind"] != "warm":
        return None, None
    path = rd.iter_dir(it - 1) / CURVATURE_FILE
    remedy = (
        f"the warm start of iteration {it} needs it (optimizer.warm_curvature = true); remake "
        f"it with `pilco optimize {arg(rd.path)} --iteration {it - 1} --force`"
    )
    Hinv, doc = load_curvature(path, n_params, remedy=remedy)
    return Hinv, {"file": rd.relative(path), "arrays_sha256": doc["arrays_sha256"]}


def _check_settings(rd: RunDir, config: Config) -> tuple[float, float] | None:
    """The length-scale bounds to pass (None: none), refusing bounds with a CG method."""
    lr = config.policy.lengthscale_range
    if config.policy.kind != "rbf" or not lr:
        return None
    if config.optimizer.method not in ("L-BFGS-B", "Adam"):
        raise UserError(
            f"{rd.config_path}: policy.lengthscale_range = {lr} needs optimizer.method = "
            f"'L-BFGS-B' or 'Adam' (the CG methods take no bounds), not "
            f"{config.optimizer.method!r}; set "
            "policy.lengthscale_range = [] or change the method in the source config and run "
            f"`pilco init CONFIG --run {arg(rd.path)} --force` (which deletes the run's trials and "
            "results)"
        )
    return (float(lr[0]), float(lr[1]))


def partial_trace(directory: Path) -> Path | None:
    """The newest partial trace in an iteration directory (any writer's), or None."""
    found = sorted(directory.glob(PARTIAL_TRACE_FILE.format(pid="*")), key=os.path.getmtime)
    return found[-1] if found else None


class _Trace:
    """The per-evaluation trace, streamed to the partial file and renamed at the end."""

    def __init__(self, directory: Path) -> None:
        self.partial = directory / PARTIAL_TRACE_FILE.format(pid=os.getpid())
        self.final = directory / TRACE_FILE
        directory.mkdir(parents=True, exist_ok=True)
        try:
            self._f: IO[str] | None = open(self.partial, "w", encoding="utf-8")
        except OSError as e:
            if e.filename == str(self.partial):
                e.filename = str(self.final)
            raise
        self.start = 0  # which optimisation of the stage: 0 the start policy, r a restart

    def write(self, ev: Evaluation) -> None:
        line = {
            "eval": ev.index,
            "start": self.start,
            "J": ev.J,
            "grad_norm": ev.grad_norm,
            "seconds": ev.seconds,
        }
        try:
            self._f.write(json.dumps(line, allow_nan=False) + "\n")
            self._f.flush()
        except OSError as e:  # a full disk, a file-size limit: name the file
            name_path(e, self.final)
            raise

    def commit(self) -> None:
        """fsync the trace and rename it into place."""
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            self._f = None
            os.replace(self.partial, self.final)
        except OSError as e:
            name_path(e, self.final)
            raise

    def discard(self) -> None:
        if self._f is not None:
            with suppress(OSError):  # closing flushes, which fails again on a full disk
                self._f.close()
            self._f = None
        with suppress(FileNotFoundError):
            os.unlink(self.partial)


def optimize(
    run_path: Path,
    *,
    iteration: int | None = None,
    force: bool = False,
    progress: Console | None = None,
    max_memory: str | None = None,
    threads: int | None = 1,
    jobs: int | None = 1,
) -> OptimizeOutcome:
    """Optimise the policy of one iteration on ``threads`` threads and ``jobs`` processes.

    ``threads`` None lets :func:`pilco_cli.resources.auto_threads` choose from the model's
    support size. The stage owns the threads: it starts them (:class:`core.parallel.Workers`)
    once it knows that size, hands them to the problems J(θ) is computed from
    (:func:`pilco_cli.build.policy_problem`) and stops them when it ends, however it ends.
    ``jobs`` processes (None: :func:`pilco_cli.resources.auto_jobs`) share out the start's
    optimisation and the restarts' (:func:`_optimize`, step 6). The results depend on
    neither.
    """
    with ExitStack() as stack:
        return _optimize(
            run_path,
            iteration=iteration,
            force=force,
            progress=progress,
            max_memory=max_memory,
            threads=threads,
            jobs=jobs,
            stack=stack,
        )


def _optimize(
    run_path: Path,
    *,
    iteration: int | None,
    force: bool,
    progress: Console | None,
    max_memory: str | None,
    threads: int | None,
    jobs: int | None,
    stack: ExitStack,
) -> OptimizeOutcome:
    """Optimise the policy of one iteration and write its policy, prediction and trace.

    Steps
    -----
    1. Open the run, its config and its system.
    2. Choose the iteration (default :func:`default_iteration`); its fit must be done.
    3. Read the model's file; choose the start policy (warm or initial); the ``inputs``
       record.
    4. Skip if done, intact and made from the same inputs (unless ``force``); else say why.
    5. Start the threads (``threads``, or :func:`pilco_cli.resources.auto_threads` from the
       model's support size and the processes the optimisations get; one for particles and
       the BNN, which do not use them) on
       ``stack``; choose the processes (``jobs``, or :func:`pilco_cli.resources.auto_jobs`;
       one for particles and the BNN, whose JAX problems are not rebuilt in other processes,
       and without restarts). Refuse if the estimated peak memory
       (:func:`pilco_cli.resources.optimize_estimate`, once per process) exceeds
       ``max_memory`` (a ``--max-memory`` value; None: the memory available); build the
       model and the problem (:func:`pilco_cli.build.policy_problem`; with particles on the
       random numbers of :func:`pilco_cli.build.particle_numbers`).
    6. Inside the ``optimize`` stage of run.json: :func:`core.learn.improve_policy` with the
       streamed trace and, when ``progress`` (default: stderr) is a terminal, a live bar of
       J, evaluations and elapsed time, else a timestamped start and end line
       (:class:`pilco_cli.progress.StageLog`). With more than one process the restarts run
       in the others (:class:`_RestartPool`, :func:`_restart`) while this one optimises the
       start; their evaluations are traced after the start's, in restart order, and the
       policy kept is chosen in that order, as one process would. Ctrl-C: stop the other
       processes, discard the trace, exit 130. Predict under the optimised policy; write
       policy, prediction, then the trace; record their hashes and the figures.

    Returns
    -------
    OptimizeOutcome

    Raises
    ------
    UserError
        The fit of the iteration not done, an unusable model or start policy, settings that
        do not fit together, too little memory.
    typer.Exit
        With code 130 after Ctrl-C.
    """
    # 1) run, config, system
    rd = RunDir.open(run_path)
    config = rd.load_config()
    system = build_system(config, source=str(rd.config_path))
    lengthscale_range = _check_settings(rd, config)
    # 2) iteration
    ledger = rd.ledger
    current = default_iteration(ledger)
    it = current if iteration is None else iteration
    if it > current:
        raise UserError(
            f"{rd.path}: cannot optimize iteration {it} yet: the current iteration is "
            f"{current} (run `pilco fit {arg(rd.path)}`, then `pilco optimize {arg(rd.path)}`)"
        )
    if not done(ledger, "fit", it):
        raise UserError(
            f"{rd.path}: iteration {it} has no model to optimise the policy on: run "
            f"`pilco fit {arg(rd.path)}` first"
            + ("" if it == current else f" (with --iteration {it})")
        )
    # 3) model, start policy, inputs
    model_path = rd.iter_dir(it) / MODEL_FILE
    _, model_doc = read_model(model_path)
    policy0, start, start_text = _start_policy(rd, config, system, it)
    Hinv0, curvature = _warm_curvature(rd, config, it, start, policy0.n_params)
    inputs = {
        "model": {"file": rd.relative(model_path), "arrays_sha256": model_doc["arrays_sha256"]},
        "start": start,
    }
    if curvature is not None:
        inputs["curvature"] = curvature
        start_text += f" and its inverse Hessian ({curvature['file']})"
    path = rd.iter_dir(it) / POLICY_FILE
    rel = rd.relative(path)
    # 4) idempotence
    if done(ledger, STAGE, it):
        reason = _up_to_date(rd, it, inputs, config.optimizer.warm_curvature)
        if reason is None and not force:
            figs = ledger.iterations[it].stages[STAGE].figures
            typer.echo(
                f"iteration {it}: {rel} is up to date (J = {figs.get('J', float('nan')):.6g}): "
                "nothing to do; --force optimises again"
            )
            return OptimizeOutcome(
                it,
                path,
                True,
                figs.get("J0", np.nan),
                figs.get("J", np.nan),
                figs.get("n_evals", 0),
            )
        why = "--force" if reason is None else reason
        typer.echo(f"iteration {it}: optimising {rel} again ({why})")
    # 5) threads, memory; the problems (optimised on, predicted with) and the number of restarts
    bnn = config.model.kind == "bnn"  # DeepPILCO: its own problems (pilco_cli.deepmodel)
    particles = config.model.propagation == "particles" and not bnn
    support = int(model_doc.get("M", model_doc["n"]))  # a sparse model's support: M points
    # (the particle and BNN problems run in JAX: no threads of ours)
    n_restarts, restart_text = _restarts(ledger, config, start, it)
    n_threads = 1 if bnn or particles else auto_threads(threads, support, 1 + n_restarts, jobs)
    workers = stack.enter_context(Workers(n_threads))
    processes = 1 if bnn or particles else auto_jobs(jobs, 1 + n_restarts, n_threads)
    estimate = optimize_estimate(
        n=support,
        D=len(system.state_names),
        A=len(system.angle_indices),
        F=len(system.control_names),
        policy_kind=config.policy.kind,
        n_basis=config.policy.n_basis,
        H=config.system.steps,
        propagation=config.model.propagation,
        stage=f"optimize of iteration {it}",
        particles=config.model.particles if particles else 0,
        threads=workers.threads,
    )
    if processes > 1:  # every process holds its own model and problem
        estimate = replace(
            estimate,
            bytes=estimate.bytes * processes,
            sizes=f"{estimate.sizes}, in each of {processes} processes",
        )
    if not bnn:  # the network's particles are small: K x hidden units x H
        check_memory(estimate, max_memory)
    oc = config.optimizer
    scale_text = ""
    resample = None  # Adam's per-step problems (bnn.resample, optimizer.resample)
    if bnn:
        problem, plan, bnn_info, resample = bnn_problems(
            config, system, model_path, rd.rng(STAGE, it)
        )
    else:
        gp = load_model(model_path)
        # particles: one set of common random numbers for every optimisation of the stage
        stage_rng = rd.rng(STAGE, it)
        numbers = particle_numbers(config, system, stage_rng) if particles else None
        problem = policy_problem(config, system, gp, numbers=numbers, workers=workers)
        plan = problem
    dropout = particles and config.model.particle_dropout > 0
    if (oc.init_std_scale != 1.0 or dropout) and not bnn:
        plan = policy_problem(
            config,
            system,
            gp,
            std_scale=oc.init_std_scale,
            numbers=numbers,
            workers=workers,
            dropout=dropout,
        )
    if particles and oc.method == "Adam" and oc.resample:
        resample = _particle_resample(config, system, plan, int(stage_rng.integers(2**63)))
    if oc.init_std_scale != 1.0:
        scale_text = f", for x0 of {oc.init_std_scale:g} x system.init_std"
    if particles:
        scale_text += f", P = {config.model.particles} particles"
    if dropout:
        scale_text += f", policy dropout p = {config.model.particle_dropout:g}"
    if bnn:
        scale_text += f", BNN, K = {config.bnn.particles} particles"
    budget = max_evals(config)
    method_text = f"{oc.method}, at most {oc.max_iter} iterations and {budget} evaluations"
    adam = _adam_settings(config)
    if adam is not None:
        from core.deep import COSINE_FLOOR  # JAX is there: check_compatible required it

        budget = adam["steps"] + 1
        method_text = f"Adam, {adam['steps']} steps of learning rate {adam['learning_rate']:g}"
        if adam["lr_decay"] != "constant":
            method_text += f", {adam['lr_decay']} decay to {COSINE_FLOOR * 100:g} %"
        if adam["resample"]:
            method_text += ", each step on its own random numbers"
    if processes > 1:
        restart_text += f", in parallel on {processes} processes"
    typer.echo(
        f"iteration {it}: optimising a {config.policy.kind} policy of {policy0.n_params} "
        f"parameters over H = {problem.H} steps ({config.model.propagation}{scale_text}), "
        f"from {start_text}; {method_text}{restart_text}"
    )
    # 6) optimise, predict, write, record
    log = StageLog(progress, f"iteration {it} optimize")
    console = log.console
    basis = f", n_basis = {policy0.n_basis}" if isinstance(policy0, RBFPolicy) else ""
    log.start(
        f"{config.policy.kind} policy{basis} ({policy0.n_params} parameters), H = {problem.H} "
        f"steps, model of n = {model_doc['n']} training points and E = {model_doc['E']} "
        f"outputs, at most {budget} evaluations, {n_restarts} restart(s), "
        f"{workers.threads} thread(s), {processes} process(es)"
    )
    with rd.stage(STAGE, it) as rec:
        trace = _Trace(rd.iter_dir(it))
        t0 = time.perf_counter()
        try:
            runner = _Optimizer(console, trace, config, budget, lengthscale_range, resample)
            fresh = [
                initial_policy(config, system, rd.rng(POLICY_INIT_STAGE, it, r))
                for r in range(1, n_restarts + 1)
            ]
            pending = []  # the restarts' results in the other processes, in restart order
            if processes > 1:
                pool = stack.enter_context(_RestartPool(processes - 1))
                pending = [
                    pool.submit(
                        _restart,
                        _RestartJob(
                            config,
                            str(rd.config_path),
                            model_path,
                            policy_r,
                            budget,
                            lengthscale_range,
                        ),
                    )
                    for policy_r in fresh
                ]
            policy, result = runner(plan, policy0, Hinv0=Hinv0)
            restart_J = []
            for r in range(1, n_restarts + 1):
                trace.start = r
                if pending:
                    cand, res_r, evaluations = pending[r - 1].get()
                    for ev in evaluations:
                        trace.write(ev)
                else:
                    cand, res_r = runner(plan, fresh[r - 1])
                restart_J.append(res_r.J)
                if res_r.J < result.J:
                    policy = cand
                    result = replace(res_r, J0=result.J0, n_evals=result.n_evals + res_r.n_evals)
                else:
                    result = replace(result, n_evals=result.n_evals + res_r.n_evals)
            safety = None
            if problem.risk is not None:
                policy, result, safety = _safe_loop(
                    rd, it, runner, plan, problem, policy, result, n_restarts
                )
        except KeyboardInterrupt:
            trace.discard()
            typer.echo(
                f"interrupted: the optimize stage of iteration {it} is left incomplete and "
                f"nothing of it was written; `pilco optimize {arg(rd.path)}` (or `pilco run "
                f"{arg(rd.path)}`) redoes it from its start",
                err=True,
            )
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except BaseException:
            trace.discard()
            raise
        try:
            pred = problem.predict(policy)
            seconds = time.perf_counter() - t0
            summary = {
                "iteration": it,
                "J0": result.J0,
                "J": result.J,
                "predicted_J": pred.J,
                "n_evals": result.n_evals,
                "message": result.message,
                "inputs": inputs,
                "optimizer": {
                    "method": oc.method,
                    "max_iter": oc.max_iter,
                    "max_evals": budget,
                    "tol": oc.tol,
                    "lengthscale_range": lengthscale_range,
                    "init_std_scale": oc.init_std_scale,
                    "restarts": oc.restarts,
                    "restart_after_success": oc.restart_after_success,
                    "restarts_run": n_restarts,
                    "restart_J": restart_J,
                    "warm_curvature": oc.warm_curvature,
                },
                "propagation": config.model.propagation,
                "H": problem.H,
                "seconds": seconds,
            }
            pred_extra = {}
            if particles:
                summary["particles"] = pred_extra["particles"] = config.model.particles
                summary["particle_noise"] = config.model.particle_noise
                summary["refit"] = pred_extra["refit"] = config.model.particle_refit
                summary["policy_dropout"] = config.model.particle_dropout
            if bnn:
                summary["particles"] = pred_extra["particles"] = config.bnn.particles
                summary["refit"] = pred_extra["refit"] = bnn_info["refit"]
                summary["resample"] = bnn_info["resample"]
            if adam is not None:
                summary["optimizer"].update(method="Adam", max_iter=None, tol=None, **adam)
            if safety is not None:
                summary["safety"] = safety
                pred_extra["safety"] = {
                    "Q": pred.Q,
                    "log_q": pred.log_q,
                    "epsilon": config.safety.epsilon,
                    "constraints": list(problem.risk.names),
                    "p_inside": [float(v) for v in np.exp(pred.log_p_safe)],
                    "p_violation": [float(v) for v in -np.expm1(pred.log_p_safe)],
                }
            save_policy(
                path,
                policy,
                u_max=problem.u_max.tolist(),
                state_names=system.state_names,
                control_names=system.control_names,
                angle_indices=system.angle_indices,
                extra=summary,
            )
            save_prediction(
                rd.iter_dir(it) / PREDICTION_FILE,
                mu=pred.mu,
                Sigma=pred.Sigma,
                cost_mean=pred.cost_mean,
                cost_var=pred.cost_var,
                J=pred.J,
                extra={
                    "iteration": it,
                    "state_names": list(system.state_names),
                    "policy": {"file": rel},
                    "propagation": config.model.propagation,
                    **pred_extra,
                },
            )
            if oc.warm_curvature:
                save_curvature(
                    rd.iter_dir(it) / CURVATURE_FILE,
                    result.Hinv,
                    extra={"iteration": it, "policy": {"file": rel}},
                )
            trace.commit()
        except BaseException:
            trace.discard()
            raise
        d = rd.iter_dir(it)
        curvature_files = (
            (d / CURVATURE_FILE, (d / CURVATURE_FILE).with_suffix(".json"))
            if oc.warm_curvature
            else ()
        )
        rec.files = rd.record_files(
            path,
            path.with_suffix(".json"),
            d / PREDICTION_FILE,
            (d / PREDICTION_FILE).with_suffix(".json"),
            d / TRACE_FILE,
            *curvature_files,
        )
        rec.figures = {
            "J0": result.J0,
            "J": result.J,
            "predicted_J": pred.J,
            "n_evals": result.n_evals,
            "seconds": round(seconds, 3),
            "warm_start": start["kind"] == "warm",
            "message": result.message,
            "restarts_run": n_restarts,
            "restart_J": restart_J,
        }
        if safety is not None:
            rec.figures.update(
                {
                    "Q": safety["Q"],
                    "xi": safety["xi"],
                    "xi_raises": safety["xi_raises"],
                    "safe": safety["safe"],
                    "applied": safety["applied"],
                    "safety_reason": safety["reason"],
                }
            )
        ledger.iterations[it].figures.update(
            {"J0": result.J0, "J": result.J, "predicted_J": pred.J}
        )
        if safety is not None:
            ledger.iterations[it].figures.update(
                {"Q": safety["Q"], "xi": safety["xi"], "applied": safety["applied"]}
            )
    log.end(f"J {result.J0:.6g} → {result.J:.6g} in {result.n_evals} evaluations")
    if safety is not None:
        typer.echo(
            f"iteration {it}: safety: Q = {safety['Q']:.6g} (epsilon {config.safety.epsilon}), "
            f"xi = {safety['xi']:g} after {safety['xi_raises']} raise(s) (J: the "
            f"objective at the last xi); applies "
            f"{safety['applied_text']}: {safety['reason']}"
        )
    typer.echo(
        f"iteration {it}: J {result.J0:.6g} → {result.J:.6g} in {result.n_evals} evaluations "
        f"({seconds:.1f} s; {result.message}); wrote {rel}, "
        f"{rd.relative(rd.iter_dir(it) / PREDICTION_FILE)}, "
        f"{rd.relative(rd.iter_dir(it) / TRACE_FILE)}"
    )
    return OptimizeOutcome(it, path, False, result.J0, result.J, result.n_evals)


def last_safe_policy(rd: RunDir, it: int) -> tuple[int, Path] | None:
    """The latest earlier iteration whose optimize applied a safe policy, and its file."""
    for j in range(it - 1, 0, -1):
        if not done(rd.ledger, STAGE, j):
            continue
        figs = rd.ledger.iterations[j].stages[STAGE].figures
        if figs.get("safe") and figs.get("applied") in ("optimised", "fallback"):
            return j, rd.iter_dir(j) / POLICY_FILE
    return None


def _safe_loop(
    rd: RunDir,
    it: int,
    runner: _Optimizer,
    plan: PolicyProblem,
    problem: PolicyProblem,
    policy: Block,
    result: OptimizeResult,
    n_restarts: int,
) -> tuple[Block, OptimizeResult, dict[str, Any]]:
    """The SafePILCO loop after the optimisation (README "Safety").

    Parameters
    ----------
    rd : RunDir
    it : int
        The iteration.
    runner : _Optimizer
        The stage's optimisation (its config, trace and budget).
    plan, problem : core.learn.PolicyProblem
        The problem optimised on and the one predicted with (the same unless
        ``optimizer.init_std_scale`` widens x0).
    policy, result
        The optimised policy and its result.
    n_restarts : int
        Restarts already run (the raises' trace ``start`` numbers follow them).

    Steps
    -----
    1. Q of the optimised policy (the trials' own start distribution, as the prediction);
       with ``safety.enforce = false`` it is only recorded and the policy applied.
    2. While Q <= epsilon and fewer than ``safety.xi_raises`` raises: xi *= xi_factor and
       re-optimise from the current policy (trace ``start`` continues after the restarts;
       with ``optimizer.warm_curvature``, from the last optimisation's inverse Hessian).
    3. Safe: apply it. Unsafe with fallback 'last_safe': the latest earlier applied safe
       policy if it is safe under this model (it becomes this iteration's policy), else
       random controls ('random': the optimised policy is still written, as the next warm
       start). Unsafe with fallback 'none': keep it (the rollout refuses it without
       --accept-risk).

    Returns
    -------
    policy, result, safety
        ``safety``: Q, xi, xi_raises, history, safe, applied ('optimised', 'fallback',
        'random' or 'unsafe'), fallback_iteration, reason, applied_text.
    """
    sc = runner.config.safety
    # 1) Q of the optimised policy
    Q = problem.predict(policy).Q
    if not sc.enforce:  # the box is an end-stop only: plain PILCO, Q recorded
        return (
            policy,
            result,
            {
                "Q": Q,
                "xi": 0.0,
                "xi_raises": 0,
                "history": [{"xi": 0.0, "Q": Q, "J": result.J}],
                "safe": Q > sc.epsilon,
                "applied": "optimised",
                "fallback_iteration": None,
                "reason": "safety.enforce = false: Q is recorded, not enforced",
                "applied_text": "the optimised policy",
            },
        )
    xi = sc.xi
    history = [{"xi": xi, "Q": Q, "J": result.J}]
    raises = 0
    # 2) raise xi
    while Q <= sc.epsilon and raises < sc.xi_raises:
        raises += 1
        xi *= sc.xi_factor
        runner.trace.start = n_restarts + raises
        warm = result.Hinv if runner.config.optimizer.warm_curvature else None
        cand, res = runner(replace(plan, xi=xi), policy, Hinv0=warm)
        policy = cand
        result = replace(res, J0=result.J0, n_evals=result.n_evals + res.n_evals)
        Q = problem.predict(policy).Q
        history.append({"xi": xi, "Q": Q, "J": res.J})
    safety = {"Q": Q, "xi": xi, "xi_raises": raises, "history": history, "safe": Q > sc.epsilon}
    # 3) apply, fall back
    if Q > sc.epsilon:
        reason = f"Q = {Q:.6g} > epsilon = {sc.epsilon}"
        if raises:
            reason += f" after raising xi {raises} time(s) to {xi:g}"
        return (
            policy,
            result,
            {
                **safety,
                "applied": "optimised",
                "fallback_iteration": None,
                "reason": reason,
                "applied_text": "the optimised policy",
            },
        )
    unsafe = (
        f"the optimised policy has Q = {Q:.6g} <= epsilon = {sc.epsilon} after "
        f"{raises} raise(s) of xi (to {xi:g})"
    )
    if sc.fallback == "none":
        return (
            policy,
            result,
            {
                **safety,
                "applied": "unsafe",
                "fallback_iteration": None,
                "reason": unsafe
                + "; safety.fallback = 'none' keeps it (rollout needs --accept-risk)",
                "applied_text": "the unsafe optimised policy",
            },
        )
    last = last_safe_policy(rd, it)
    if last is not None:
        j, path = last
        old, _ = load_policy(path)
        Q_old = problem.predict(old).Q
        if Q_old > sc.epsilon:
            return (
                old,
                result,
                {
                    **safety,
                    "Q": Q_old,
                    "safe": True,
                    "applied": "fallback",
                    "fallback_iteration": j,
                    "optimised_Q": Q,
                    "reason": unsafe + f"; not applied: the policy of iteration {j} is applied "
                    f"instead (Q = {Q_old:.6g} under this model)",
                    "applied_text": f"the policy of iteration {j}",
                },
            )
        unsafe += f"; the last safe policy (iteration {j}) has Q = {Q_old:.6g} under this model"
    else:
        unsafe += "; no earlier safe policy"
    return (
        policy,
        result,
        {
            **safety,
            "applied": "random",
            "fallback_iteration": None,
            "reason": unsafe + "; not applied: the rollout explores with random controls "
            "(end-stopped at the box, guarded when the guard is on)",
            "applied_text": "random controls",
        },
    )


@dataclass(frozen=True)
class _Optimizer:
    """What every optimisation of one optimize stage shares; calling it runs one.

    Attributes
    ----------
    console : rich.console.Console
        The stage log's console (a progress bar when it is a terminal).
    trace : _Trace
        The stage's evaluation trace (``start`` set by the caller).
    config : Config
    budget : int
        Evaluations per optimisation (:func:`max_evals`).
    lengthscale_range : tuple of float or None
        The RBF policy's length-scale bounds.
    resample : callable or None
        The problem of each Adam step (DeepPILCO's with ``bnn.resample``,
        :func:`pilco_cli.deepmodel.bnn_problems`; the GP particles' with
        ``optimizer.resample``, :func:`_particle_resample`).
    """

    console: Any
    trace: _Trace
    config: Config
    budget: int
    lengthscale_range: tuple[float, float] | None
    resample: Any = None

    def __call__(
        self, problem, policy0: Block, *, Hinv0: np.ndarray | None = None
    ) -> tuple[Block, OptimizeResult]:
        """:func:`core.learn.improve_policy` of ``policy0`` on ``problem`` with the trace and,
        on a terminal, a progress bar (with ``model.kind = "bnn"`` or ``optimizer.method =
        "Adam"``: :func:`core.deep.adam_policy` with the settings of :func:`_adam_settings`);
        ``Hinv0``: the inverse Hessian "minimize-BFGS" starts from (None: the identity)."""
        console, trace, config = self.console, self.trace, self.config
        budget, lengthscale_range = self.budget, self.lengthscale_range
        oc = config.optimizer
        kwargs = dict(
            method=oc.method,
            max_iter=oc.max_iter,
            max_evals=budget,
            tol=oc.tol,
            lengthscale_range=lengthscale_range,
            Hinv0=Hinv0,
        )
        optimise = improve_policy
        adam = _adam_settings(config)
        if adam is not None:
            from core.deep import adam_policy

            def optimise(problem, policy0, *, callback, **_):
                return adam_policy(
                    problem,
                    policy0,
                    steps=adam["steps"],
                    learning_rate=adam["learning_rate"],
                    lengthscale_range=lengthscale_range,
                    callback=callback,
                    resample=self.resample,
                    decay=adam["lr_decay"],
                )

        if not console.is_terminal:
            return optimise(problem, policy0, callback=trace.write, **kwargs)
        best = [np.inf]
        with Progress(
            TextColumn("  optimising"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("evaluations  J {task.fields[J]}  best {task.fields[best]}"),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        ) as progress:
            task = progress.add_task("optimize", total=budget, J="", best="")

            def callback(ev: Evaluation) -> None:
                trace.write(ev)
                best[0] = min(best[0], ev.J)
                progress.update(task, advance=1, J=f"{ev.J:.5g}", best=f"{best[0]:.5g}")

            return optimise(problem, policy0, callback=callback, **kwargs)


@dataclass(frozen=True)
class _RestartJob:
    """What a restart in another process needs (:func:`_restart`): all of it picklable."""

    config: Config
    source: str  # the run's config file, for the system's error messages
    model_path: Path
    policy: Block  # the fresh initial policy, drawn by the stage
    budget: int
    lengthscale_range: tuple[float, float] | None


class _Collected:
    """A trace that keeps its evaluations (a restart's, sent back to the stage)."""

    def __init__(self) -> None:
        self.start = 0
        self.evaluations: list[Evaluation] = []

    def write(self, ev: Evaluation) -> None:
        self.evaluations.append(ev)


def _restart(job: _RestartJob) -> tuple[Block, OptimizeResult, list[Evaluation]]:
    """One restart's optimisation, in a process of :class:`_RestartPool`.

    It rebuilds the problem the stage optimises on from the same config and model file
    (:func:`pilco_cli.build.policy_problem` with ``optimizer.init_std_scale``, one thread:
    the same J(θ), bit for bit, :mod:`core.parallel`) and runs the stage's optimisation of
    ``job.policy`` on it, with no console.

    Returns
    -------
    policy, result, evaluations
        The optimised policy, its result and every evaluation, for the stage's trace.
    """
    config = job.config
    system = build_system(config, source=job.source)
    plan = policy_problem(
        config, system, load_model(job.model_path), std_scale=config.optimizer.init_std_scale
    )
    trace = _Collected()
    runner = _Optimizer(
        Console(file=io.StringIO()), trace, config, job.budget, job.lengthscale_range
    )
    policy, result = runner(plan, job.policy)
    return policy, result, trace.evaluations


def _child_init(parent: int) -> None:
    """A restart process: Ctrl-C is the stage's to handle (it stops the process), and the
    process ends with the stage's (:func:`pilco_cli.child.die_with_parent`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from pilco_cli.child import die_with_parent

    die_with_parent(parent)


class _RestartPool:
    """The processes that run an optimize stage's restarts (``--jobs``), a context manager.

    ``spawn``-started (fresh interpreters: the stage may already run threads), one BLAS
    thread each as the stage's environment says. Leaving the context normally closes them
    after their tasks; leaving it by an exception (Ctrl-C, an error) terminates them at once.
    """

    def __init__(self, processes: int) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._pool = ctx.Pool(processes, initializer=_child_init, initargs=(os.getpid(),))

    def submit(self, fn, arg):
        """``fn(arg)`` in a process; ``.get()`` of the result waits for it (and re-raises)."""
        return self._pool.apply_async(fn, (arg,))

    def __enter__(self) -> _RestartPool:
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is None:
            self._pool.close()
        else:
            self._pool.terminate()
        self._pool.join()
