"""``pilco export``: one iteration's policy as a self-contained JSON file for a robot.

The file (format in :mod:`core.export`) holds the pre-squash policy's parameters with the RBF
weights ``beta`` precomputed (by :class:`core.policy.RBFPolicy`, the code the rollout uses),
the input augmentation, the squashing, the control bounds, the names, ``dt`` and where the
policy came from. :func:`core.export.load_policy_file` evaluates it with numpy alone.

Before writing, the evaluator built from the document is compared with the rollout's own
controller (:func:`core.rollout.policy_controller`) at the iteration's predicted mean states
(``prediction.npz``); the message reports the largest difference (0 when bit-identical, which
is what the same operations in the same order give).

With ``--guard`` (the default where the run's config enables ``safety.guard``) the file also
carries the online guard (format version 2): the iteration's GP model (the one its trial is
guarded with), the safe box, the threshold, the look-ahead and the backup law, so that the
robot's computer runs the guard beside the policy (:class:`core.export.GuardedController`).
Before writing, the exported guard is compared with the host's
(:class:`core.safety.OnlineGuard`, what ``pilco rollout`` runs) at the predicted mean states
and the policy's controls there; the message reports the largest difference of the violation
probability (rounding: the two compute the trig moments and the normal CDFs in different
ways).

With ``safety.enabled`` (and ``safety.enforce``) the export makes the pre-trial check of
``pilco rollout`` too: a policy whose predicted Q is at most ``safety.epsilon``, or one that
the optimize stage did not apply (its trial explored with random controls), is not written
unless ``--accept-risk``; the message names the latest earlier iteration whose policy was
safe (:func:`pilco_cli.stages.optimize.last_safe_policy`, the optimize stage's fallback).

Nothing in the run directory changes, so the command takes no lock; the output file is
written atomically (complete or not at all).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer

from core.export import ExportedPolicy, export_dict, guard_dict, to_json
from core.policy import RBFPolicy
from core.rollout import policy_controller
from core.safety import OnlineGuard
from core.sparse import SparseGP
from pilco_cli import __version__
from pilco_cli.artifacts import load_model, load_policy, load_prediction, policy_arrays
from pilco_cli.build import input_map, safety_constraints
from pilco_cli.config import Config
from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.rundir import RunDir, atomic_write_text, now
from pilco_cli.stages.optimize import POLICY_FILE, PREDICTION_FILE, done, last_safe_policy
from pilco_cli.systems import build_system, scenario_name

__all__ = ["ExportOutcome", "export"]

#: Largest tolerated difference between the exported evaluator and the rollout controller,
#: relative to u_max (anything above is a bug, not rounding).
_CHECK_RTOL = 1e-9
#: Largest tolerated difference of the exported guard's violation probability from the host
#: guard's: absolute, plus relative to it (anything above is a bug, not rounding).
_GUARD_ATOL, _GUARD_RTOL = 1e-12, 1e-9


@dataclass(frozen=True)
class ExportOutcome:
    """What ``pilco export`` did.

    Attributes
    ----------
    iteration : int
    path : Path
        The file written.
    max_diff : float
        Largest ``|u_export - u_rollout|`` over the checked states (0: bit-identical).
    guard_max_diff : float or None
        With the guard: the largest ``|p_export - p_host|`` of the violation probability over
        the checked states.
    """

    iteration: int
    path: Path
    max_diff: float
    guard_max_diff: float | None = None


def _iteration(rd: RunDir, iteration: int | None) -> int:
    """The iteration to export: the given one (its optimize done) or the last optimised."""
    ledger = rd.ledger
    optimized = [i for i in ledger.iterations if done(ledger, "optimize", i)]
    if iteration is None and optimized:
        return max(optimized)
    if iteration is not None and iteration in optimized:
        return iteration
    it = 1 if iteration is None else iteration
    flag = "" if iteration is None else f" --iteration {it}"
    todo = f"run `pilco optimize {arg(rd.path)}{flag}` first"
    if not done(ledger, "fit", it):
        todo = (
            f"run `pilco fit {arg(rd.path)}{flag}`, then `pilco optimize {arg(rd.path)}{flag}` "
            "first"
        )
    what = (
        "no policy has been optimised yet"
        if iteration is None
        else f"iteration {it} has no optimised policy"
    )
    raise UserError(f"{rd.path}: {what} to export: {todo}")


def _check_out(out: Path) -> None:
    """Refuse an --out that is a directory or lies in a directory that does not exist."""
    if out.is_dir():
        raise UserError(f"--out {out} is a directory; give a file name, e.g. {out / 'policy.json'}")
    if not out.parent.is_dir():
        what = "is not a directory" if out.parent.exists() else "does not exist"
        raise UserError(f"--out {out}: the directory {out.parent} {what}; create it first")


def _refuse_unsafe(
    rd: RunDir, config: Config, it: int, pred_doc: dict, policy_doc: dict, accept_risk: bool
) -> None:
    """The pre-trial check for the robot (module docstring): refuse an unsafe policy."""
    from pilco_cli.stages.rollout import safety_check

    risk = safety_check(rd, config, it, pred_doc, policy_doc)
    if risk is None or not risk["enforce"] or accept_risk:
        return
    random = risk["applied"] == "random"
    if not (random or risk["Q"] <= risk["epsilon"]):
        return
    safe = last_safe_policy(rd, it)
    other = (
        f"`pilco export {arg(rd.path)} --iteration {safe[0]} ...` exports the latest safe one"
        if safe is not None
        else "no earlier iteration has a safe policy"
    )
    what = "; its trial explored with random controls instead" if random else ""
    raise UserError(
        f"{rd.path}: the policy of iteration {it} is predicted unsafe: Q = {risk['Q']:.6g} <= "
        f"safety.epsilon = {risk['epsilon']} (the probability that every state stays inside "
        f"the safe box){what}; not exported. {other}; --accept-risk exports it anyway"
    )


def _want_guard(rd: RunDir, config: Config, guard: bool | None) -> bool:
    """Whether to export the guard: ``--guard`` / ``--no-guard``, else the config's choice."""
    on = config.safety.enabled and config.safety.guard.enabled
    if guard is None:
        return on
    if guard and not on:
        which = "safety.enabled" if not config.safety.enabled else "safety.guard.enabled"
        raise UserError(
            f"{rd.path}: --guard: the run's config has no online guard ({which} = false); "
            "export without --guard, or enable the guard in the config of a new run"
        )
    return guard


def _guard(
    rd: RunDir,
    config: Config,
    it: int,
    doc: dict,
    exported: ExportedPolicy,
    states: np.ndarray,
) -> tuple[dict, float, str]:
    """The guard section of iteration ``it`` for the policy document ``doc`` (and its
    evaluator ``exported``), its check against the host guard, and a summary for the message.

    Steps
    -----
    1. The iteration's model, the system's box and the backup terms of the config.
    2. The section (:func:`core.export.guard_dict`) and the exported guard built from it.
    3. Both guards at each predicted mean state with the exported policy's control there:
       the largest difference of the violation probability.
    """
    from pilco_cli.stages.fit import MODEL_FILE
    from pilco_cli.stages.rollout import backup_controller

    sg = config.safety.guard
    # 1) model, box, backup
    gp = load_model(rd.iter_dir(it) / MODEL_FILE)
    system = build_system(config, source=str(rd.config_path))
    box = safety_constraints(config, system)
    terms = [(d.state, d.gain) for d in sg.damping] if sg.backup == "damping" else []
    # 2) the section, the exported guard
    section = guard_dict(
        gp,
        box,
        threshold=sg.threshold,
        lookahead=sg.lookahead,
        backup_terms=terms,
    )
    guard = ExportedPolicy.from_dict({**doc, "format_version": 2, "guard": section}).guard
    # 3) against the host guard
    host = OnlineGuard(
        gp,
        input_map(system),
        box,
        sg.threshold,
        lookahead=sg.lookahead,
        backup=backup_controller(config, system),
        u_max=exported.u_max_bound,
    )
    diff = 0.0
    for x in states:
        u = exported(x)
        p_host, p = host.violation_probability(x, u), guard.violation_probability(x, u)
        if abs(p - p_host) > _GUARD_ATOL + _GUARD_RTOL * p_host:
            raise RuntimeError(
                f"bug: the exported guard's violation probability {p!r} differs from the host "
                f"guard's {p_host!r} at the state {x.tolist()}"
            )
        diff = max(diff, abs(p - p_host))
    backup = "zero force"
    if terms:
        first, *rest = terms
        backup = f"u = {-first[1]:g} {first[0]}" + "".join(
            f" {'-' if g > 0 else '+'} {abs(g):g} {name}" for name, g in rest
        )
    kind = "sparse GP" if isinstance(gp, SparseGP) else "GP"
    summary = (
        f"with the online guard ({kind} of {len(gp.support)} support points, box on "
        f"[{', '.join(box.names)}], threshold {sg.threshold:g}, look-ahead {sg.lookahead}, "
        f"backup {backup}), checked against the host's guard at the same states: largest "
        f"difference of the violation probability {diff:.3g}"
    )
    return section, diff, summary


def export(
    run_path: Path,
    *,
    out: Path,
    iteration: int | None = None,
    guard: bool | None = None,
    accept_risk: bool = False,
) -> ExportOutcome:
    """Write the policy of one iteration as an export file (:mod:`core.export`).

    Parameters
    ----------
    run_path : Path
    out : Path
        The file to write (its directory must exist).
    iteration : int, optional
        Default: the last iteration whose optimize is done.
    guard : bool, optional
        Include the online guard (format version 2); default: where the config enables it.
    accept_risk : bool
        Export a policy that the safety check refuses (module docstring).

    Returns
    -------
    ExportOutcome

    Raises
    ------
    UserError
        No optimised policy (naming the stage to run), a bad --out, ``--guard`` without a
        guard in the config, a policy predicted unsafe (without ``accept_risk``), unusable
        artifacts, or the file cannot be written.

    Steps
    -----
    1. Open the run and its config; check --out.
    2. Choose the iteration; load its policy (and prediction, for the check); with safety,
       refuse an unsafe policy (:func:`_refuse_unsafe`).
    3. The document: parameters (+ ``beta`` from :attr:`core.policy.RBFPolicy.weights`),
       names, squashing, bounds ``±u_max``, ``dt``, the source.
    4. Check the evaluator against :func:`core.rollout.policy_controller` at the predicted
       mean states.
    5. With the guard: its section, checked against the host's guard (:func:`_guard`).
    6. Write the file atomically and say what was written.
    """
    # 1) run, config, --out
    rd = RunDir.open(run_path)
    config = rd.load_config()
    out = Path(out)
    _check_out(out)
    with_guard = _want_guard(rd, config, guard)
    # 2) iteration, policy, prediction
    it = _iteration(rd, iteration)
    policy_path = rd.iter_dir(it) / POLICY_FILE
    policy, pdoc = load_policy(policy_path)
    pred, pred_doc = load_prediction(rd.iter_dir(it) / PREDICTION_FILE)
    _refuse_unsafe(rd, config, it, pred_doc, pdoc, accept_risk)
    # 3) the document
    policy_kind, arrays = policy_arrays(policy)
    if isinstance(policy, RBFPolicy):
        arrays = {**arrays, "beta": policy.weights}
    doc = export_dict(
        policy_kind,
        arrays,
        state_names=pdoc["state_names"],
        angle_indices=pdoc["angle_indices"],
        input_names=pdoc["input_names"],
        control_names=pdoc["control_names"],
        u_max=pdoc["u_max"],
        dt=config.system.dt,
        source={
            "run": str(rd.path.resolve()),
            "iteration": it,
            "policy_file": rd.relative(policy_path),
            "policy_sha256": pdoc["arrays_sha256"],
            "scenario": scenario_name(config),
            "seed": rd.ledger.seed,
            "config_hash": rd.ledger.config_hash,
            "predicted_J": pdoc.get("predicted_J", pdoc.get("J")),
        },
        pilco_version=__version__,
        created=now(),
    )
    # 4) the evaluator against the rollout's controller
    exported = ExportedPolicy.from_dict(doc)
    u_max = np.asarray(pdoc["u_max"], dtype=np.float64)
    controller = policy_controller(policy, u_max, tuple(pdoc["angle_indices"]))
    states = pred["mu"]
    diff = max(
        float(np.max(np.abs(exported(x) - np.clip(controller(x), -u_max, u_max)))) for x in states
    )
    if diff > _CHECK_RTOL * float(np.max(u_max)):
        raise RuntimeError(
            f"bug: the exported evaluator differs from the rollout controller by {diff:g}"
        )
    # 5) the guard
    guard_diff, guard_note = None, ""
    if with_guard:
        section, guard_diff, summary = _guard(rd, config, it, doc, exported, states)
        doc = {**doc, "format_version": 2, "guard": section}
        guard_note = f"; {summary}"
    # 6) write
    try:
        atomic_write_text(out, to_json(doc))
    except OSError as e:
        raise UserError(f"--out {out}: cannot write the file ({e.strerror or e})") from None
    size = (
        f"{policy.n_basis} basis functions"
        if policy_kind == "rbf"
        else f"{policy.F} x {policy.D} gain matrix"
    )
    bounds = ", ".join(
        f"|{name}| <= {u:g}" for name, u in zip(pdoc["control_names"], u_max, strict=True)
    )
    same = "bit-identical" if diff == 0.0 else f"largest difference {diff:.3g}"
    typer.echo(
        f"iteration {it}: wrote {out} (the {policy_kind} policy of {rd.relative(policy_path)}, "
        f"{size} on [{', '.join(pdoc['input_names'])}]; {bounds}; dt {config.system.dt:g} s); "
        f"checked against the rollout's controller at the {len(states)} predicted mean states: "
        f"{same}{guard_note}. Evaluate it with numpy alone: core/export.py, "
        + (
            "`load_policy_file(PATH).guarded()` gives a trial's controller under the guard"
            if with_guard
            else "`load_policy_file(PATH)(x)`"
        )
    )
    return ExportOutcome(it, out, diff, guard_diff)
