"""``pilco rollout``: run the iteration's policy on the system for one trial and judge it.

Also the trials of ``pilco collect RUN --policy III`` (:func:`collect_with_policy`).

What a rollout does
-------------------
The policy of iteration III (``iter-III/policy.npz``, made by ``pilco optimize``) runs on the
system for one trial of ``system.steps`` steps, deterministically: the controller is
``squash(π̃(augment(x)))`` of the measured state (:func:`core.rollout.policy_controller`); the
only randomness is the system's own (initial state, measurement noise) from
``RunDir.rng("rollout", III)``. The trial is recorded as ``trials/trial-KKK.mcap`` (source
``policy``, iteration III) and beside it ``iter-III/rollout.npz``
(:func:`pilco_cli.artifacts.save_rollout`): the actual immediate cost of every measured state
(the config's cost on the augmented state, :func:`pilco_cli.build.build_cost`) and the model's
prediction of the same trial copied from ``iter-III/prediction.npz``.

Judging a trial (:func:`judge_trial`)
-------------------------------------
* ``cost_sum`` = Σ_{t=1..T} c(x_t), the actual counterpart of the predicted J;
* ``success``: every measured state whose time lies in the last ``loop.success.window_s``
  seconds of the trial has immediate cost below ``loop.success.threshold``;
* ``interaction_s``: the duration of every trial of the run up to and including this one.

run.json records them in the trial's ``figures`` (``success`` a boolean under that key), and
the rollout's in the stage figures and the iteration figures (``trial_cost``, ``success``).

Looking before running (``--confirm``, ``--dry-run``)
---------------------------------------------------
For an operator at a real machine. ``--confirm`` prints the model's predicted trajectory of
the trial (:func:`prediction_table`: per step the mean ± 2σ of every state, the expected
immediate cost ± 2σ and the control the policy gives at the mean state) and asks "Run this
trial on the system? [y/N]" before the trial starts; "no" (the default) runs and records
nothing, and the stage stays as it was. ``--dry-run`` prints the same table and stops: it
neither builds the system (a plug-in's driver is not even constructed) nor writes to the run
directory (the CLI takes no lock for it). The controls are those of the deterministic
controller at the predicted means, ``u_t = squash(π̃(augment(μ_t)))``, t = 0..T-1: what
would be applied if the system followed the mean prediction.

Safety (``[safety]``, README "Safety")
-------------------------------------
With ``safety.enabled`` the recorded Q of the policy (prediction.json) is checked before the
trial: Q <= ``safety.epsilon`` is refused unless ``--accept-risk`` (``--confirm`` and
``--dry-run`` print Q and the riskiest steps). The trial is run by
:func:`core.rollout.run_safe_trial`: end-stopped at the safe box (``on_violation = 'stop'``),
guarded by :class:`core.safety.OnlineGuard` on the iteration's model with the backup of
:func:`backup_controller` (``safety.guard.enabled``), with random controls from
``rng("rollout-random", III)`` when the optimize stage did not apply its policy (the trial
is still the rollout of III, source ``policy``; the stage figures say ``applied``). A
stopped trial is shorter (its rollout.npz too); one that left the box does not succeed.

Idempotence
-----------
A rollout recorded as done whose trial and rollout.npz are intact and whose policy is
unchanged is not run again (``--force`` runs it again). When it is run again it replaces its
trial (same index, same generator): with an unchanged policy the new trial is identical.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import typer
from rich.console import Console

from core.cost import QuadraticCost, SaturatingCost
from core.dataset import augment
from core.policy import LinearPolicy, RBFPolicy
from core.rollout import (
    SafeTrial,
    policy_controller,
    run_safe_trial,
    run_trial,
)
from core.safety import OnlineGuard, extended_state
from core.systems.base import System
from pilco_cli.artifacts import (
    load_model,
    load_policy,
    load_prediction,
    load_rollout,
    save_rollout,
)
from pilco_cli.build import (
    build_cost,
    feedback_law,
    input_map,
    random_exploration,
    safety_constraints,
)
from pilco_cli.config import Config, SuccessConfig
from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.progress import StageLog
from pilco_cli.rundir import Ledger, RunDir, TrialRecord, file_sha256, now
from pilco_cli.stages.fit import default_iteration
from pilco_cli.stages.optimize import POLICY_FILE, PREDICTION_FILE, done
from pilco_cli.systems import build_system, scenario_name
from pilco_cli.trials import TrialInfo, read_trial, write_trial

__all__ = [
    "COLLECT_STAGE",
    "ROLLOUT_FILE",
    "STAGE",
    "RolloutOutcome",
    "TrialOutcome",
    "collect_with_policy",
    "interaction_seconds",
    "judge_trial",
    "mean_controls",
    "prediction_table",
    "rollout",
    "rollout_trial",
]

#: Stage name in run.json and for :meth:`RunDir.rng`.
STAGE = "rollout"
#: Generator stage of ``collect --policy`` trials: ``rng("collect-policy", III, K)``.
COLLECT_STAGE = "collect-policy"
ROLLOUT_FILE = "rollout.npz"


@dataclass(frozen=True)
class TrialOutcome:
    """A trial judged by the cost and the success criterion.

    Attributes
    ----------
    t : ndarray of shape (T+1,)
        Time stamps, s.
    cost : ndarray of shape (T+1,)
        Immediate cost c(x_t) of each measured state.
    cost_sum : float
        Σ_{t=1..T} c(x_t).
    success : bool
    window_max : float
        The largest immediate cost in the judged window.
    """

    t: np.ndarray
    cost: np.ndarray
    cost_sum: float
    success: bool
    window_max: float


@dataclass(frozen=True)
class RolloutOutcome:
    """What ``pilco rollout`` did.

    Attributes
    ----------
    iteration : int
    trial : TrialRecord
        The rollout's trial (with its figures).
    skipped : bool
        True when the rollout was up to date and nothing was run.
    """

    iteration: int
    trial: TrialRecord
    skipped: bool


def judge_trial(
    cost: SaturatingCost | QuadraticCost,
    states: np.ndarray,
    dt: float,
    angle_indices: tuple[int, ...],
    success: SuccessConfig,
) -> TrialOutcome:
    """The actual immediate costs of a trial and its success (module docstring).

    Parameters
    ----------
    cost : SaturatingCost or QuadraticCost
        The cost on the augmented state (:func:`pilco_cli.build.build_cost`).
    states : ndarray of shape (T+1, D)
    dt : float
        Control period, s.
    angle_indices : tuple of int
    success : SuccessConfig

    Returns
    -------
    TrialOutcome

    Steps
    -----
    1. ``c_t = cost.evaluate(augment(x_t))`` for t = 0..T.
    2. The window: the states at ``t_k >= t_T - window_s`` (all of them if the trial is
       shorter than the window); success iff every cost there is below the threshold.
    """
    states = np.asarray(states, dtype=np.float64)
    t = dt * np.arange(states.shape[0])
    # 1) immediate costs
    c = np.asarray(cost.evaluate(augment(states, angle_indices)), dtype=np.float64)
    # 2) the window
    in_window = success_window(t, success)
    window_max = float(c[in_window].max())
    return TrialOutcome(
        t=t,
        cost=c,
        cost_sum=float(c[1:].sum()),
        success=bool(window_max < success.threshold),
        window_max=window_max,
    )


def success_window(t: np.ndarray, success: SuccessConfig) -> np.ndarray:
    """Mask of the times ``t_k >= t_T - window_s`` that the success criterion judges.

    Parameters
    ----------
    t : ndarray of shape (T+1,)
        Times of the trial's states, s.
    success : SuccessConfig

    Returns
    -------
    ndarray of bool, shape (T+1,)
        All True when the trial is shorter than the window. A small tolerance keeps
        ``t_T - window_s`` itself in the window when it lies on the time grid.
    """
    return t >= t[-1] - success.window_s - 1e-9 * max(1.0, float(t[-1]))


def interaction_seconds(ledger: Ledger, dt: float, position: int | None = None) -> float:
    """Duration of the run's trials up to and including ``ledger.trials[position]``, s.

    ``position=None`` counts every recorded trial. Every trial lasts ``steps · dt``.
    """
    trials = ledger.trials if position is None else ledger.trials[: position + 1]
    return float(sum(t.steps for t in trials) * dt)


def _figures(outcome: TrialOutcome, interaction: float) -> dict[str, Any]:
    return {
        "cost_sum": outcome.cost_sum,
        "success": outcome.success,
        "interaction_s": round(interaction, 9),
        "window_max_cost": outcome.window_max,
    }


def _trial_info(config: Config, system: System, rd: RunDir, iteration: int) -> TrialInfo:
    return TrialInfo(
        scenario=scenario_name(config),
        dt=system.dt,
        seed=rd.ledger.seed,
        source="policy",
        state_names=tuple(system.state_names),
        control_names=tuple(system.control_names),
        u_max=tuple(float(u) for u in np.asarray(system.u_max)),
        iteration=iteration,
    )


def _load_iteration_policy(
    rd: RunDir, system: System, iteration: int, remedy: str | None = None
) -> tuple[RBFPolicy | LinearPolicy, dict[str, Any]]:
    """The policy of ``iteration``, checked against the system."""
    path = rd.iter_dir(iteration) / POLICY_FILE
    policy, doc = load_policy(path, remedy=remedy)
    names = (tuple(doc.get("state_names", ())), tuple(doc.get("control_names", ())))
    if names != (tuple(system.state_names), tuple(system.control_names)):
        raise UserError(
            f"{path}: a policy for states [{', '.join(names[0])}] and controls "
            f"[{', '.join(names[1])}], not for the run's system; remake it with "
            f"`pilco optimize {arg(rd.path)} --iteration {iteration} --force`"
        )
    return policy, doc


def _policy_trial(
    system: System,
    policy: RBFPolicy | LinearPolicy,
    u_max: np.ndarray,
    T: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """One trial of the deterministic policy (the system's noise from ``rng``)."""
    controller = policy_controller(policy, u_max, tuple(system.angle_indices))
    return run_trial(system, controller, T, rng)


def _missing_policy(rd: RunDir, it: int | None) -> UserError:
    """The out-of-order message of a rollout without a policy, naming the stage to run."""
    ledger = rd.ledger
    current = default_iteration(ledger) if it is None else it
    flag = "" if it is None else f" --iteration {it}"
    if done(ledger, "fit", current):
        todo = f"run `pilco optimize {arg(rd.path)}{flag}` first"
    else:
        todo = (
            f"run `pilco fit {arg(rd.path)}{flag}`, then `pilco optimize {arg(rd.path)}{flag}` "
            "first"
        )
    what = f"iteration {it} has no policy" if it is not None else "no policy has been optimised"
    return UserError(f"{rd.path}: {what} to run on the system: {todo}")


def _up_to_date(rd: RunDir, it: int, policy_sha: str) -> str | None:
    """None if the done rollout's trial and rollout.npz are intact and from this policy."""
    figs = rd.ledger.iterations[it].stages[STAGE].figures
    index = figs.get("trial")
    record = next((t for t in rd.ledger.trials if t.index == index), None)
    if record is None:
        return "its trial is not recorded in run.json"
    try:
        read_trial(rd.path / record.file)
        _, doc = load_rollout(rd.iter_dir(it) / ROLLOUT_FILE)
    except UserError as e:
        return f"unusable ({e})"
    if doc.get("policy", {}).get("arrays_sha256") != policy_sha:
        return "its policy changed"
    return None


def _rollout_iteration(rd: RunDir, iteration: int | None) -> int:
    """The given iteration (its optimize done) or the last optimised one."""
    ledger = rd.ledger
    if iteration is None:
        optimized = [i for i in ledger.iterations if done(ledger, "optimize", i)]
        if not optimized:
            raise _missing_policy(rd, None)
        return max(optimized)
    if not done(ledger, "optimize", iteration):
        raise _missing_policy(rd, iteration)
    return iteration


def _load_iteration_prediction(
    rd: RunDir, it: int, T: int, D: int
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The prediction of ``it`` (arrays, JSON document), checked against T steps of D states."""
    pred, doc = load_prediction(rd.iter_dir(it) / PREDICTION_FILE)
    if pred["mu"].shape != (T + 1, D):
        raise UserError(
            f"{rd.iter_dir(it) / PREDICTION_FILE}: a prediction of {pred['mu'].shape[0] - 1} "
            f"steps and {pred['mu'].shape[1]} states, but a trial has {T} steps and {D} states; "
            f"remake it with `pilco optimize {arg(rd.path)} --iteration {it} --force`"
        )
    return pred, doc


def mean_controls(
    policy: RBFPolicy | LinearPolicy, u_max: np.ndarray, angle_indices, mu: np.ndarray
) -> np.ndarray:
    """The controls the policy applies at the predicted mean states ``μ_0..μ_{T-1}``.

    Parameters
    ----------
    policy : RBFPolicy or LinearPolicy
    u_max : ndarray of shape (F,)
    angle_indices : sequence of int
    mu : ndarray of shape (T+1, D)
        Predicted means (the last state gets no control).

    Returns
    -------
    ndarray of shape (T, F)
        ``clip(squash(π̃(augment(μ_t))), -u_max, u_max)``, the rollout's controller
        (:func:`core.rollout.policy_controller`) and clipping (:func:`core.rollout.run_trial`).
    """
    u_max = np.asarray(u_max, dtype=np.float64)
    controller = policy_controller(policy, u_max, tuple(angle_indices))
    u = [np.clip(controller(m), -u_max, u_max) for m in mu[:-1]]
    return np.array(u).reshape(len(mu) - 1, u_max.size)


def prediction_table(
    pred: dict[str, np.ndarray],
    state_names: tuple[str, ...],
    control_names: tuple[str, ...],
    dt: float,
    controls: np.ndarray,
) -> list[str]:
    """The predicted trajectory as text lines: one header line and one line per step.

    Parameters
    ----------
    pred : dict
        ``mu`` (T+1, D), ``Sigma`` (T+1, D, D), ``cost_mean`` (T+1,), ``cost_var`` (T+1,).
    state_names : tuple of str of length D
    control_names : tuple of str of length F
    dt : float
    controls : ndarray of shape (T, F)
        The controls at the mean states (:func:`mean_controls`).

    Returns
    -------
    list of str
        Columns ``t s``, every state as ``mean ± 2σ`` (4 significant digits, the spread 3),
        ``E[cost]`` as ``mean ± 2σ``, every control (4 significant digits; ``—`` at t = T),
        right-aligned.
    """
    sd = np.sqrt(np.maximum(np.diagonal(pred["Sigma"], axis1=1, axis2=2), 0.0))
    cost_sd = np.sqrt(np.maximum(pred["cost_var"], 0.0))
    T = controls.shape[0]
    rows = [["t s", *state_names, "E[cost]", *control_names]]
    for t in range(T + 1):
        states = [f"{m:.4g} ± {2 * s:.3g}" for m, s in zip(pred["mu"][t], sd[t], strict=True)]
        u = [f"{v:.4g}" for v in controls[t]] if t < T else ["—"] * len(control_names)
        cost = f"{pred['cost_mean'][t]:.4g} ± {2 * cost_sd[t]:.3g}"
        rows.append([f"{t * dt:.4g}", *states, cost, *u])
    widths = [max(len(r[j]) for r in rows) for j in range(len(rows[0]))]
    return ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]


#: Generator of the random controls of a rollout whose policy was not applied (SafePILCO).
RANDOM_FALLBACK_STAGE = "rollout-random"


def safety_check(
    rd: RunDir, config: Config, it: int, pred_doc: dict[str, Any], policy_doc: dict[str, Any]
) -> dict[str, Any] | None:
    """The recorded risk of the iteration's policy, or None without ``safety.enabled``.

    Returns
    -------
    dict or None
        ``Q``, ``epsilon``, ``applied`` ('optimised', 'fallback', 'random', 'unsafe'),
        ``enforce`` (``safety.enforce``), ``p_inside`` (per step t = 0..T) and
        ``constraints``.

    Raises
    ------
    UserError
        Safety on but the policy was optimised without it (its prediction has no Q).
    """
    if not config.safety.enabled:
        return None
    risk = pred_doc.get("safety")
    applied = policy_doc.get("safety", {}).get("applied")
    if risk is None or applied is None:
        raise UserError(
            f"{rd.iter_dir(it) / PREDICTION_FILE}: safety is enabled but the policy of "
            f"iteration {it} was optimised without it (no predicted Q); remake it with "
            f"`pilco optimize {arg(rd.path)} --iteration {it} --force`"
        )
    return {
        **risk,
        "epsilon": config.safety.epsilon,
        "applied": applied,
        "enforce": config.safety.enforce,
    }


def _risk_lines(risk: dict[str, Any], dt: float, top: int = 3) -> list[str]:
    """Q and the ``top`` steps with the highest predicted violation probability."""
    p_out = np.asarray(risk.get("p_violation", 1.0 - np.asarray(risk["p_inside"])), dtype=float)
    order = np.argsort(-p_out[1:], kind="stable")[:top] + 1
    steps = ", ".join(f"t = {k * dt:.4g} s ({p_out[k]:.3g})" for k in order)
    verdict = "safe" if risk["Q"] > risk["epsilon"] else "UNSAFE"
    return [
        f"safety: predicted Q = {risk['Q']:.6g} that every state stays inside "
        f"[{', '.join(risk['constraints'])}] (epsilon = {risk['epsilon']}: {verdict}; "
        f"applied: {risk['applied']}); highest violation probabilities: {steps}"
    ]


def _refuse_unsafe(rd: RunDir, it: int, risk: dict[str, Any] | None, accept_risk: bool) -> None:
    """The pre-trial check: refuse a policy whose predicted Q <= epsilon unless accepted
    (never with ``safety.enforce = false``, nor random controls)."""
    if risk is None or risk["applied"] == "random" or not risk["enforce"] or accept_risk:
        return
    if risk["Q"] <= risk["epsilon"]:
        raise UserError(
            f"{rd.path}: the policy of iteration {it} is predicted unsafe: Q = {risk['Q']:.6g} "
            f"<= safety.epsilon = {risk['epsilon']} (the probability that every state stays "
            f"inside the safe box); not run. `pilco rollout {arg(rd.path)} --iteration {it} "
            "--confirm` shows where the risk lies; --accept-risk runs it anyway"
        )


def _safe_trial(
    rd: RunDir,
    config: Config,
    system: System,
    it: int,
    policy: RBFPolicy | LinearPolicy,
    u_max: np.ndarray,
    risk: dict[str, Any],
    rng: np.random.Generator,
) -> SafeTrial:
    """A rollout with safety on: end-stop at the box, the guard, random controls if asked.

    Steps
    -----
    1. The box on the extended state (:func:`pilco_cli.build.safety_constraints`).
    2. The controller: the policy's, or random controls from ``rng("rollout-random", III)``
       when the optimize stage did not apply its policy.
    3. With ``safety.guard.enabled``: the guard on the iteration's model, the backup law.
    4. :func:`core.rollout.run_safe_trial`.
    """
    sc = config.safety
    # 1) the box
    box = safety_constraints(config, system)
    angles = tuple(system.angle_indices)

    def inside(x: np.ndarray) -> bool:
        return bool(box.inside(extended_state(x, angles)).all())

    # 2) controller
    if risk["applied"] == "random":
        controller = random_exploration(config, system, rd.rng(RANDOM_FALLBACK_STAGE, it))
    else:
        controller = policy_controller(policy, u_max, angles)
    # 3) guard
    guard = backup = None
    if sc.guard.enabled:
        from pilco_cli.stages.fit import MODEL_FILE

        gp = load_model(rd.iter_dir(it) / MODEL_FILE)
        backup = backup_controller(config, system)
        guard = OnlineGuard(
            gp,
            input_map(system),
            box,
            sc.guard.threshold,
            lookahead=sc.guard.lookahead,
            backup=backup,
            u_max=u_max,
        ).unsafe
    # 4) run
    return run_safe_trial(
        system,
        controller,
        config.system.steps,
        rng,
        inside=inside,
        stop=sc.on_violation == "stop",
        guard=guard,
        backup=backup,
    )


def rollout_trial(
    rd: RunDir, config: Config, system: System, it: int
) -> tuple[np.ndarray, np.ndarray]:
    """The states and controls of the rollout trial of ``it`` from its generators (for repair).

    The policy of ``it`` with ``rng("rollout", III)``, through :func:`_safe_trial` when
    ``safety.enabled`` (end-stop, guard, random controls as the optimize stage decided).
    """
    policy, doc = _load_iteration_policy(rd, system, it)
    u_max = np.asarray(doc["u_max"], dtype=np.float64)
    if not config.safety.enabled:
        return _policy_trial(system, policy, u_max, config.system.steps, rd.rng(STAGE, it))
    _, pred_doc = load_prediction(rd.iter_dir(it) / PREDICTION_FILE)
    risk = safety_check(rd, config, it, pred_doc, doc)
    safe = _safe_trial(rd, config, system, it, policy, u_max, risk, rd.rng(STAGE, it))
    return safe.states, safe.controls


def backup_controller(config: Config, system: System):
    """The guard's backup law: zero force, or ``u = -Σ gain · x[state]`` on every control
    (:func:`pilco_cli.build.feedback_law`; no terms give zero force)."""
    return feedback_law(system, config.safety.guard.damping)


def _show_prediction(
    rd: RunDir,
    it: int,
    pred: dict[str, np.ndarray],
    propagation: str,
    policy: RBFPolicy | LinearPolicy,
    policy_doc: dict[str, Any],
    dt: float,
) -> None:
    """Print the title and :func:`prediction_table` of the trial about to run."""
    mu = pred["mu"]
    controls = mean_controls(
        policy, np.asarray(policy_doc["u_max"]), policy_doc["angle_indices"], mu
    )
    typer.echo(
        f"iteration {it}: the model's prediction of the trial ({mu.shape[0] - 1} steps of "
        f"{dt:g} s, {propagation}; predicted J = {float(pred['J']):.4g}): per step the mean ± "
        f"2σ of each state, the expected immediate cost ± 2σ, and the control "
        f"[{', '.join(policy_doc['control_names'])}] the policy of "
        f"{rd.relative(rd.iter_dir(it) / POLICY_FILE)} applies at the mean state"
    )
    lines = prediction_table(
        pred,
        tuple(policy_doc["state_names"]),
        tuple(policy_doc["control_names"]),
        dt,
        controls,
    )
    typer.echo("\n".join(lines))


def _dry_run(rd: RunDir, config: Config, iteration: int | None) -> None:
    """``pilco rollout --dry-run``: the prediction table, then stop (nothing is touched)."""
    it = _rollout_iteration(rd, iteration)
    policy, policy_doc = load_policy(rd.iter_dir(it) / POLICY_FILE)
    T = config.system.steps
    pred, pred_doc = _load_iteration_prediction(rd, it, T, len(policy_doc["state_names"]))
    propagation = pred_doc.get("propagation", "?")
    _show_prediction(rd, it, pred, propagation, policy, policy_doc, config.system.dt)
    if config.safety.enabled and "safety" in pred_doc and "safety" in policy_doc:
        risk = safety_check(rd, config, it, pred_doc, policy_doc)
        typer.echo("\n".join(_risk_lines(risk, config.system.dt)))
    flag = "" if iteration is None else f" --iteration {it}"
    todo = f"`pilco rollout {arg(rd.path)}{flag}` runs this trial"
    if done(rd.ledger, STAGE, it):
        todo = (
            f"the rollout of iteration {it} is already done; `pilco rollout {arg(rd.path)}{flag} "
            "--force` runs it again"
        )
    typer.echo(f"dry run: nothing was run on the system and nothing was written; {todo}")


def rollout(
    run_path: Path,
    *,
    iteration: int | None = None,
    force: bool = False,
    confirm: bool = False,
    dry_run: bool = False,
    progress: Console | None = None,
    accept_risk: bool = False,
) -> RolloutOutcome | None:
    """Run the policy of one iteration for one trial; record and judge it.

    Parameters
    ----------
    run_path : Path
    iteration : int, optional
        Default: the last iteration whose optimize is done.
    force : bool
        Run the trial again even if the rollout is up to date.
    confirm : bool
        Print the prediction and ask before the trial starts (module docstring).
    dry_run : bool
        Print the prediction and the controls at the mean states, and stop without building
        the system or writing anything.
    progress : rich.console.Console, optional
        Where the progress goes (default: stderr); off a terminal it gets a timestamped line
        when the trial starts and when the stage ends (:class:`pilco_cli.progress.StageLog`).
    accept_risk : bool
        With ``safety.enabled``: run a policy whose predicted Q <= safety.epsilon anyway.

    Steps
    -----
    1. Open the run, its config, its system and the cost (``dry_run``: the run and config
       only, then the prediction table, and return).
    2. Choose the iteration (default: the last one whose optimize is done).
    3. Load its policy and prediction.
    4. Skip if done, intact and from the same policy (unless ``force``); else say why.
    5. With safety: refuse a policy predicted unsafe unless ``accept_risk``
       (:func:`safety_check`). ``confirm``: print the prediction table (and Q with the
       riskiest steps) and ask; on "no" return without running.
    6. Run the trial with ``rng("rollout", III)`` (with safety: end-stopped, guarded,
       :func:`_safe_trial`); judge it (:func:`judge_trial`; a trial that left the box does
       not succeed).
    7. Inside the ``rollout`` stage of run.json: write the trial (a new index, or the index
       of the rollout being redone), then rollout.npz; record the trial, the hashes and the
       figures.

    Returns
    -------
    RolloutOutcome or None
        None when nothing was run: a dry run, or a trial declined at the prompt.

    Raises
    ------
    UserError
        No policy for the iteration (naming the stage to run), unusable artifacts,
        ``confirm`` with ``dry_run``.
    """
    if confirm and dry_run:
        raise UserError(
            "--confirm and --dry-run exclude each other: --dry-run only prints the prediction, "
            "--confirm prints it and asks before running the trial"
        )
    # 1) run, config, system, cost
    rd = RunDir.open(run_path)
    config = rd.load_config()
    if dry_run:
        _dry_run(rd, config, iteration)
        return None
    system = build_system(config, source=str(rd.config_path))
    cost = build_cost(config, system)
    ledger = rd.ledger
    # 2) iteration
    it = _rollout_iteration(rd, iteration)
    # 3) policy and prediction
    policy, policy_doc = _load_iteration_policy(rd, system, it)
    T = config.system.steps
    pred, pred_doc = _load_iteration_prediction(rd, it, T, len(system.state_names))
    policy_sha = policy_doc["arrays_sha256"]
    # 4) idempotence
    rec_old = ledger.iterations[it].stages.get(STAGE)
    if done(ledger, STAGE, it):
        reason = _up_to_date(rd, it, policy_sha)
        if reason is None and not force:
            trial = next(t for t in ledger.trials if t.index == rec_old.figures["trial"])
            hint = ""
            if default_iteration(ledger) > it and not done(ledger, "fit", it + 1):
                hint = f"; the next iteration starts with `pilco fit {arg(rd.path)}`"
            elif default_iteration(ledger) > it and not done(ledger, "optimize", it + 1):
                hint = f"; the next policy is made by `pilco optimize {arg(rd.path)}`"
            typer.echo(
                f"iteration {it}: the rollout is up to date ({trial.file}): nothing to do; "
                f"--force runs it again{hint}"
            )
            return RolloutOutcome(it, trial, True)
        typer.echo(
            f"iteration {it}: running the rollout again ({'--force' if reason is None else reason})"
        )
    # 5) look before running
    risk = safety_check(rd, config, it, pred_doc, policy_doc)
    if confirm:
        propagation = pred_doc.get("propagation", "?")
        _show_prediction(rd, it, pred, propagation, policy, policy_doc, system.dt)
        if risk is not None:
            typer.echo("\n".join(_risk_lines(risk, system.dt)))
    _refuse_unsafe(rd, it, risk, accept_risk)
    if confirm:
        if not typer.confirm("Run this trial on the system?", default=False):
            state = "as it was" if done(ledger, STAGE, it) else "pending"
            typer.echo(
                f"not run: nothing was run on the system or recorded; the rollout of "
                f"iteration {it} stays {state}"
            )
            return None
    # the trial's index: the one of the rollout being redone, else the next one
    old_index = rec_old.figures.get("trial") if rec_old is not None else None
    position = next((p for p, t in enumerate(ledger.trials) if t.index == old_index), None)
    k = ledger.trials[position].index if position is not None else rd.next_trial_index()
    # 6) run and judge
    log = StageLog(progress, f"iteration {it} rollout")
    log.start(f"trial {k}, H = {T} steps of {system.dt:g} s, the policy of iteration {it}")
    t0 = time.perf_counter()
    u_max = np.asarray(policy_doc["u_max"], dtype=np.float64)
    safe = None
    if risk is None:
        states, controls = _policy_trial(system, policy, u_max, T, rd.rng(STAGE, it))
    else:
        safe = _safe_trial(rd, config, system, it, policy, u_max, risk, rd.rng(STAGE, it))
        states, controls = safe.states, safe.controls
    outcome = judge_trial(cost, states, system.dt, tuple(system.angle_indices), config.loop.success)
    T_run = controls.shape[0]
    safety_figs: dict[str, Any] = {}
    if safe is not None:
        outcome = replace(outcome, success=outcome.success and safe.violation_step is None)
        safety_figs = {
            "violation_step": safe.violation_step,
            "stopped": safe.stopped,
            "guarded": safe.guard_step is not None,
            "guard_step": safe.guard_step,
            "guard_probability": safe.guard_probability,
            "applied": risk["applied"],
            "predicted_Q": risk["Q"],
        }
        if safe.guard_step is not None:
            safety_figs["guard_reason"] = (
                f"predicted violation probability {safe.guard_probability:.3g} of the next "
                f"state > safety.guard.threshold = {config.safety.guard.threshold:g}"
            )
    interaction = (
        interaction_seconds(ledger, config.system.dt, position)
        if position is not None
        else interaction_seconds(ledger, config.system.dt) + T_run * config.system.dt
    )
    # 7) write and record
    trial_path = rd.trial_path(k)
    record = TrialRecord(
        index=k,
        file=rd.relative(trial_path),
        source="policy",
        iteration=it,
        steps=T_run,
        recorded=now(),
        figures={
            **_figures(outcome, interaction),
            **{
                key: safety_figs[key]
                for key in ("violation_step", "guarded", "guard_step")
                if key in safety_figs
            },
        },
    )
    J = float(pred["J"])
    with rd.stage(STAGE, it) as rec:
        write_trial(trial_path, states, controls, _trial_info(config, system, rd, it))
        record.sha256 = file_sha256(trial_path)
        save_rollout(
            rd.iter_dir(it) / ROLLOUT_FILE,
            {
                "t": outcome.t,
                "cost": outcome.cost,
                "predicted_mu": pred["mu"][: T_run + 1],
                "predicted_Sigma": pred["Sigma"][: T_run + 1],
                "predicted_cost_mean": pred["cost_mean"][: T_run + 1],
                "predicted_cost_var": pred["cost_var"][: T_run + 1],
            },
            {
                "iteration": it,
                "trial": {"index": k, "file": record.file},
                "policy": {
                    "file": rd.relative(rd.iter_dir(it) / POLICY_FILE),
                    "arrays_sha256": policy_sha,
                },
                "rng": {"stage": STAGE, "iteration": it, "seed": ledger.seed},
                "state_names": list(system.state_names),
                "cost_sum": outcome.cost_sum,
                "predicted_J": J,
                "success": outcome.success,
                "success_criterion": config.loop.success.model_dump(),
                "window_max_cost": outcome.window_max,
                "interaction_s": interaction,
                **({"safety": safety_figs} if safety_figs else {}),
            },
        )
        seconds = time.perf_counter() - t0
        rec.files = rd.record_files(
            rd.iter_dir(it) / ROLLOUT_FILE, (rd.iter_dir(it) / ROLLOUT_FILE).with_suffix(".json")
        )
        rec.figures = {
            "trial": k,
            "cost_sum": outcome.cost_sum,
            "predicted_J": J,
            "success": outcome.success,
            "interaction_s": record.figures["interaction_s"],
            "seconds": round(seconds, 3),
            **safety_figs,
        }
        ledger.iterations[it].figures.update(
            {"trial_cost": outcome.cost_sum, "success": outcome.success}
        )
        # last: the trial record goes into run.json with the stage's "done"
        if position is not None:
            ledger.trials[position] = record
        else:
            ledger.trials.append(record)
    log.end(f"cost sum {outcome.cost_sum:.4g}, {'success' if outcome.success else 'no success'}")
    if safety_figs:
        typer.echo(f"iteration {it}: trial {k}: safety: {_safety_text(safety_figs, system.dt)}")
    crit = config.loop.success
    typer.echo(
        f"iteration {it}: trial {k} ({record.file}, policy of iteration {it}): cost sum "
        f"{outcome.cost_sum:.4g} (predicted J {J:.4g}); "
        f"{'success' if outcome.success else 'no success'} (largest cost in the last "
        f"{crit.window_s:g} s {outcome.window_max:.3g}, threshold {crit.threshold:g}); "
        f"interaction {interaction:.4g} s; wrote {rd.relative(rd.iter_dir(it) / ROLLOUT_FILE)}"
    )
    return RolloutOutcome(it, record, False)


def _safety_text(figs: dict[str, Any], dt: float) -> str:
    """One phrase on a safe trial: applied controller, violation, stop, guard."""
    parts = [f"applied {figs['applied']} (predicted Q {figs['predicted_Q']:.4g})"]
    v = figs["violation_step"]
    if v is None:
        parts.append("stayed inside the safe box")
    else:
        stop = ", trial stopped there (end-stop)" if figs["stopped"] else ", flagged"
        parts.append(f"LEFT the safe box at step {v} (t = {v * dt:.4g} s){stop}")
    if figs["guarded"]:
        parts.append(f"guarded from step {figs['guard_step']}: {figs['guard_reason']}")
    return "; ".join(parts)


def collect_with_policy(
    rd: RunDir, config: Config, iteration: int, K: int, progress: Console | None = None
) -> list[TrialRecord]:
    """``pilco collect RUN --policy III --trials K``: K more trials of a learned policy.

    Off a terminal ``progress`` (default: stderr) gets a timestamped start and end line.

    Steps
    -----
    1. Load the policy of iteration III (``iter-III/policy.npz``), the system and the cost.
    2. Per trial (index k): run it with ``rng("collect-policy", III, k)``, judge it, write
       ``trials/trial-KKK.mcap`` (source ``policy``, iteration III), then record it.

    Returns
    -------
    list of TrialRecord
    """
    # 1) policy, system, cost
    system = build_system(config, source=str(rd.config_path))
    policy, doc = _load_iteration_policy(rd, system, iteration)
    cost = build_cost(config, system)
    T = config.system.steps
    u_max = np.asarray(doc["u_max"], dtype=np.float64)
    info = _trial_info(config, system, rd, iteration)
    # 2) trials
    out = []
    log = StageLog(progress, "collect")
    log.start(f"{K} trial(s) of the policy of iteration {iteration}, H = {T} steps each")
    with rd.stage("collect"):
        for _ in range(K):
            k = rd.next_trial_index()
            states, controls = _policy_trial(
                system, policy, u_max, T, rd.rng(COLLECT_STAGE, iteration, k)
            )
            outcome = judge_trial(
                cost, states, system.dt, tuple(system.angle_indices), config.loop.success
            )
            interaction = interaction_seconds(rd.ledger, config.system.dt) + T * config.system.dt
            path = rd.trial_path(k)
            write_trial(path, states, controls, info)
            record = TrialRecord(
                index=k,
                file=rd.relative(path),
                source="policy",
                iteration=iteration,
                steps=T,
                recorded=now(),
                figures=_figures(outcome, interaction),
                sha256=file_sha256(path),
            )
            rd.add_trial(record)
            out.append(record)
            typer.echo(
                f"trial {k}: {record.file} ({T} steps of {system.dt:g} s, policy of iteration "
                f"{iteration}): cost sum {outcome.cost_sum:.4g}, "
                f"{'success' if outcome.success else 'no success'}"
            )
    log.end(f"{len(out)} trial(s): {', '.join(r.file for r in out)}")
    return out
