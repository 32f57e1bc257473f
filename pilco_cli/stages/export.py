"""``pilco export``: one iteration's policy as a self-contained JSON file for a robot.

The file (format in :mod:`core.export`) holds the pre-squash policy's parameters with the RBF
weights ``beta`` precomputed (by :class:`core.policy.RBFPolicy`, the code the rollout uses),
the input augmentation, the squashing, the control bounds, the names, ``dt`` and where the
policy came from. :func:`core.export.load_policy_file` evaluates it with numpy alone.

Before writing, the evaluator built from the document is compared with the rollout's own
controller (:func:`core.rollout.policy_controller`) at the iteration's predicted mean states
(``prediction.npz``); the message reports the largest difference (0 when bit-identical, which
is what the same operations in the same order give).

Nothing in the run directory changes, so the command takes no lock; the output file is
written atomically (complete or not at all).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer

from core.export import ExportedPolicy, export_dict, to_json
from core.policy import RBFPolicy
from core.rollout import policy_controller
from pilco_cli import __version__
from pilco_cli.artifacts import load_policy, load_prediction, policy_arrays
from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.rundir import RunDir, atomic_write_text, now
from pilco_cli.stages.optimize import POLICY_FILE, PREDICTION_FILE, done
from pilco_cli.systems import scenario_name

__all__ = ["ExportOutcome", "export"]

#: Largest tolerated difference between the exported evaluator and the rollout controller,
#: relative to u_max (anything above is a bug, not rounding).
_CHECK_RTOL = 1e-9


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
    """

    iteration: int
    path: Path
    max_diff: float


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


def export(run_path: Path, *, out: Path, iteration: int | None = None) -> ExportOutcome:
    """Write the policy of one iteration as an export file (:mod:`core.export`).

    Parameters
    ----------
    run_path : Path
    out : Path
        The file to write (its directory must exist).
    iteration : int, optional
        Default: the last iteration whose optimize is done.

    Returns
    -------
    ExportOutcome

    Raises
    ------
    UserError
        No optimised policy (naming the stage to run), a bad --out, unusable artifacts, or
        the file cannot be written.

    Steps
    -----
    1. Open the run and its config; check --out.
    2. Choose the iteration; load its policy (and prediction, for the check).
    3. The document: parameters (+ ``beta`` from :attr:`core.policy.RBFPolicy.weights`),
       names, squashing, bounds ``±u_max``, ``dt``, the source.
    4. Check the evaluator against :func:`core.rollout.policy_controller` at the predicted
       mean states.
    5. Write the file atomically and say what was written.
    """
    # 1) run, config, --out
    rd = RunDir.open(run_path)
    config = rd.load_config()
    out = Path(out)
    _check_out(out)
    # 2) iteration, policy, prediction
    it = _iteration(rd, iteration)
    policy_path = rd.iter_dir(it) / POLICY_FILE
    policy, pdoc = load_policy(policy_path)
    pred, _ = load_prediction(rd.iter_dir(it) / PREDICTION_FILE)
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
    # 5) write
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
        f"{same}. Evaluate it with numpy alone: core/export.py, "
        "`load_policy_file(PATH)(x)`"
    )
    return ExportOutcome(it, out, diff)
