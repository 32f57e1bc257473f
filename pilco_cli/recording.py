"""The rerun recording of a run, ``RUN/recording.rrd``, built from the run directory alone.

Everything comes from the files of the run directory (run.json, config.toml, the trials'
MCAP files, ``iter-III/prediction.npz``, ``rollout.npz`` and ``model.npz``), so the recording
of any old run can be rebuilt; :mod:`core` knows nothing about rerun. The 3D replay draws the
bodies of a packaged MuJoCo scenario (``system.kind = "mujoco"``) with their geometry read from
its MJCF model (geom types, sizes, colours and poses in their bodies) and their poses from
MuJoCo's forward kinematics of each recorded state; other systems have no replay.

Timelines
---------
``step`` (sequence: the time step k of a trial), ``time`` (duration: k·dt seconds since the
trial's start), ``iteration`` (sequence: the learning iteration), ``interaction`` (duration:
the seconds of interaction with the system up to and including an iteration's trial) and
``training_point`` (sequence: the row of the GP training set).

Entity paths
------------
``KKK`` is a trial index, ``III`` an iteration (both zero-padded to 3 digits as in the run
directory), ``<state>``, ``<control>``, ``<input>``, ``<output>`` are names from the run
(escaped with :func:`rerun.escape_entity_path_part`, e.g. ``sin\\(theta\\)``)::

    /trials/trial-KKK/state/<state>              Scalars, T+1 rows on step/time: the measured
                                                 state (SeriesLines "actual")
    /trials/trial-KKK/control/<control>          Scalars, T rows: the control held from step k
    /trials/trial-KKK/replay                     ViewCoordinates RIGHT_HAND_Z_UP (static)
    /trials/trial-KKK/replay/<body>              Transform3D per step: the body's world pose
    /trials/trial-KKK/replay/<body>/<geom>       static Transform3D (the geom's pose in its
                                                 body) and Boxes3D / Capsules3D / Ellipsoids3D /
                                                 Cylinders3D of the geom's size and colour
    /trials/trial-KKK/replay/tip                 Points3D per step: the MJCF site "tip"
    /trials/trial-KKK/replay/tip_path            LineStrips3D (static): the tip's whole path
    /iterations/iter-III/state/<state>/predicted Scalars, H+1 rows: the predicted mean
                                                 mu[k, i] of prediction.npz
    /iterations/iter-III/state/<state>/band      Scalars, H+1 rows of 2 values:
                                                 mu[k, i] ± 2 sqrt(Sigma[k, i, i]) (SeriesLines
                                                 "+2σ", "-2σ")
    /iterations/iter-III/cost/actual             Scalars, T+1 rows: the actual immediate cost
                                                 (rollout.npz ``cost``)
    /iterations/iter-III/cost/predicted          Scalars: cost_mean[k] of prediction.npz
    /iterations/iter-III/cost/band               Scalars of 2: cost_mean ± 2 sqrt(cost_var)
    /learning/trial_cost                         Scalars on iteration/interaction: Σ c(x_t)
    /learning/predicted_J                        Scalars on iteration/interaction: J
    /learning/success                            Scalars (1 or 0) drawn as SeriesPoints
    /learning/bars/predicted_J                   BarChart (static): J per iteration
    /learning/bars/trial_cost_success            BarChart (static): trial cost of the
    /learning/bars/trial_cost_failure            iterations whose trial succeeded / did not
    /model/hyperparameters                       TextDocument (static, Markdown): the latest
                                                 model's hyperparameters
    /model/training_data/inputs/<input>          Scalars on training_point (SeriesPoints): the
    /model/training_data/targets/<output>        latest model's training inputs X and targets Y
    /model/training_data/pseudo_inputs/<input>   Scalars on training_point (rows 0..M-1): a
                                                 sparse model's pseudo-inputs U
    /__properties/pilco                          AnyValues: run, config hash, iterations, ...

Default blueprint (:func:`blueprint`, saved in the recording)
-------------------------------------------------------------
One tab per trial, named ``iteration III (trial KKK)`` for an iteration's rollout and
``trial KKK (random)`` (or its source) otherwise, plus a ``GP model`` tab; the active tab is
the latest iteration (or the one asked for). A trial's tab holds one time-series plot per
state dimension (actual, predicted mean and ±2σ band), the immediate cost (actual against
predicted with its ±2σ band), the controls, and the 3D replay (camera facing the x-z plane).
The ``GP model`` tab shows the hyperparameters and the training set as a table (a dataframe
view on the ``training_point`` timeline), with a sparse model's pseudo-inputs as further
columns (rows 0..M-1). Below the tabs the learning curve: bar charts
(predicted J, trial cost of successful and of failed trials; static, so visible on any
timeline) and a table on the ``iteration`` timeline. The time panel starts on ``time``.
A rerun view cannot choose its own timeline (rerun issue #6828), hence the static bar charts
and the dataframe views for what is not indexed by time.
"""

from __future__ import annotations

import os
import secrets
import uuid
from collections.abc import Iterator, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pilco_cli.artifacts import load_prediction, load_rollout, read_model
from pilco_cli.config import Config, load_config
from pilco_cli.errors import UserError, name_path
from pilco_cli.hints import arg
from pilco_cli.rundir import (
    Ledger,
    RunDir,
    StageRecord,
    TrialRecord,
    atomic_write_bytes,
    predicted_J,
    snapshot_matches,
)
from pilco_cli.trials import Trial, read_trial

__all__ = [
    "APP_ID",
    "CONFIG_NOTE",
    "RECORDING_FILE",
    "IterationData",
    "RunContent",
    "Scene",
    "blueprint",
    "build_recording",
    "check_iteration",
    "entity",
    "input_paths",
    "load_run_content",
    "mujoco_scene",
    "recording_is_stale",
    "save_blueprint",
]

#: Application id of every pilco recording (blueprint files must use the same).
APP_ID = "pilco"
#: File name of the recording in the run directory.
RECORDING_FILE = "recording.rrd"
#: What ``pilco view`` / ``pilco report`` say (on stderr) when ``config_matches`` is False.
CONFIG_NOTE = (
    "note: {run}/config.toml no longer matches the hash in run.json (edited after `pilco "
    "init`, or written by another pilco version); it is shown as it is"
)

MODEL_FILE = "model.npz"
PREDICTION_FILE = "prediction.npz"
ROLLOUT_FILE = "rollout.npz"

# Colours (RGB): actual in blue, the model in orange, its band lighter.
_ACTUAL = (31, 119, 180)
_PREDICTED = (255, 127, 14)
_BAND = (255, 187, 120)
_SUCCESS = (44, 160, 44)
_FAILURE = (214, 39, 40)
_J_COLOUR = (150, 150, 150)


# ----------------------------------------------------------------------------- run content


@dataclass(frozen=True)
class IterationData:
    """What a run directory holds about one learning iteration.

    Attributes
    ----------
    iteration : int
    stages : dict of str to StageRecord
        The iteration's stages in run.json (fit, optimize, rollout).
    figures : dict
        The iteration's figures in run.json (train_nll, J, trial_cost, success, ...).
    prediction : dict of str to ndarray or None
        ``prediction.npz`` (mu (H+1, D), Sigma (H+1, D, D), cost_mean (H+1,), cost_var (H+1,),
        J ()) when the optimize stage is done.
    rollout : dict of str to ndarray or None
        ``rollout.npz`` (t (T+1,), cost (T+1,), ...) when the rollout stage is done.
    trial : int or None
        Index of the rollout's trial.
    model : dict or None
        The ``model.json`` document when the fit stage is done.
    """

    iteration: int
    stages: dict[str, StageRecord]
    figures: dict[str, Any]
    prediction: dict[str, np.ndarray] | None = None
    rollout: dict[str, np.ndarray] | None = None
    trial: int | None = None
    model: dict[str, Any] | None = None


@dataclass(frozen=True)
class RunContent:
    """Everything the recording and the report show, read from a run directory.

    Attributes
    ----------
    path : Path
        The run directory.
    ledger : Ledger
        run.json.
    config : Config
        The validated config snapshot.
    state_names, control_names : tuple of str
        The D state and F control names (from the trials).
    dt : float
        Control period, s.
    trials : list of (TrialRecord, Trial)
        Every trial of the run, in ledger order.
    iterations : dict of int to IterationData
        Every iteration recorded in run.json, by number.
    model_iteration : int or None
        The iteration of the latest fitted model.
    model_arrays : dict of str to ndarray
        That model's ``X`` (n, D_in), ``Y`` (n, E), ``log_ell``, ``log_sf``, ``log_sn`` (and
        ``U``, ``ridge`` of a sparse one; empty without a model).
    config_matches : bool
        Whether config.toml still has the hash recorded in run.json (False: it was edited
        after ``pilco init``, or the config schema changed since; shown as it is).
    """

    path: Path
    ledger: Ledger
    config: Config
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    dt: float
    trials: list[tuple[TrialRecord, Trial]]
    iterations: dict[int, IterationData]
    model_iteration: int | None = None
    model_arrays: dict[str, np.ndarray] = field(default_factory=dict)
    config_matches: bool = True

    @property
    def model(self) -> dict[str, Any] | None:
        """The latest model's ``model.json`` document, or None."""
        if self.model_iteration is None:
            return None
        return self.iterations[self.model_iteration].model

    def iteration_of_trial(self, index: int) -> int | None:
        """The iteration whose rollout is trial ``index``, or None."""
        return next((i for i, it in self.iterations.items() if it.trial == index), None)

    def rollout_iterations(self) -> list[int]:
        """The iterations whose rollout is done, in order."""
        return sorted(i for i, it in self.iterations.items() if it.rollout is not None)


def _done(stages: dict[str, StageRecord], stage: str) -> bool:
    return stage in stages and stages[stage].state == "done"


def input_paths(rd: RunDir) -> list[Path]:
    """The files a recording of ``rd`` is built from (those that exist).

    run.json, config.toml, every trial file of the ledger and the ``model``, ``prediction``
    and ``rollout`` pairs (``.npz`` and ``.json``) of every iteration directory.
    """
    paths = [rd.ledger_path, rd.config_path]
    paths += [rd.path / t.file for t in rd.ledger.trials]
    for it in sorted(rd.ledger.iterations):
        for name in (MODEL_FILE, PREDICTION_FILE, ROLLOUT_FILE):
            npz = rd.iter_dir(it) / name
            paths += [npz, npz.with_suffix(".json")]
    return [p for p in paths if p.exists()]


def load_run_content(run_path: str | Path) -> RunContent:
    """Read what a recording or report shows from a run directory.

    Parameters
    ----------
    run_path : path-like
        The run directory.

    Returns
    -------
    RunContent

    Raises
    ------
    UserError
        Not a run directory, an invalid config.toml, no trials yet, or an unusable artifact
        (naming the file and the command that remakes it).

    Steps
    -----
    1. Open the run, its ledger and config. Unlike the stages that change a run, a config
       whose hash no longer matches run.json is shown as it is (``config_matches`` False),
       so that any old run can still be looked at.
    2. Read every trial of the ledger (the names of states and controls from the first).
    3. Per iteration: its model document (fit done; the arrays of the latest), prediction
       (optimize done), rollout and its trial (rollout done).
    """
    # 1) run, ledger, config
    rd = RunDir.open(run_path)
    ledger = rd.ledger
    config = load_config(rd.config_path)
    config_matches = snapshot_matches(config, ledger)
    # 2) trials
    if not ledger.trials:
        raise UserError(
            f"{rd.path}: the run has no trials yet, so there is nothing to show; record some "
            f"with `pilco collect {arg(rd.path)} --random` or `pilco run {arg(rd.path)}`"
        )
    trials = [(t, read_trial(rd.path / t.file)) for t in ledger.trials]
    info = trials[0][1].info
    # 3) iterations
    iterations: dict[int, IterationData] = {}
    model_iteration, model_arrays = None, {}
    for i in sorted(ledger.iterations):
        rec = ledger.iterations[i]
        d = rd.iter_dir(i)
        model = None
        if _done(rec.stages, "fit"):
            model_arrays, model = read_model(d / MODEL_FILE)
            model_iteration = i
        prediction = (
            load_prediction(d / PREDICTION_FILE)[0] if _done(rec.stages, "optimize") else None
        )
        rollout, trial = None, None
        if _done(rec.stages, "rollout"):
            rollout = load_rollout(d / ROLLOUT_FILE)[0]
            trial = rec.stages["rollout"].figures.get("trial")
        iterations[i] = IterationData(
            iteration=i,
            stages=dict(rec.stages),
            figures=dict(rec.figures),
            prediction=prediction,
            rollout=rollout,
            trial=trial,
            model=model,
        )
    return RunContent(
        path=rd.path,
        ledger=ledger,
        config=config,
        state_names=tuple(info.state_names),
        control_names=tuple(info.control_names),
        dt=float(info.dt),
        trials=trials,
        iterations=iterations,
        model_iteration=model_iteration,
        model_arrays=model_arrays,
        config_matches=config_matches,
    )


def recording_is_stale(run_path: str | Path, recording: str | Path | None = None) -> bool:
    """Whether the recording is missing or older than any file it is built from.

    Parameters
    ----------
    run_path : path-like
        The run directory.
    recording : path-like, optional
        The recording (default ``RUN/recording.rrd``).
    """
    rd = RunDir.open(run_path)
    path = Path(recording) if recording is not None else rd.path / RECORDING_FILE
    if not path.is_file():
        return True
    built = path.stat().st_mtime_ns
    return any(p.stat().st_mtime_ns > built for p in input_paths(rd))


# ----------------------------------------------------------------------------- the 3D scene


@dataclass(frozen=True)
class Scene:
    """The geometry of a MuJoCo model and its bodies' poses along trials.

    Attributes
    ----------
    bodies : tuple of str
        Entity names of the bodies (body 0 is ``world``).
    geoms : tuple of dict
        Per drawable geom: ``name``, ``body`` (index into ``bodies``), ``type`` (``"box"``,
        ``"capsule"``, ``"sphere"``, ``"ellipsoid"``, ``"cylinder"``), ``size`` (3,) (MuJoCo's
        geom_size), ``rgba`` (4,) in [0, 1], ``pos`` (3,) and ``quat`` (4,) (w, x, y, z) in
        the body's frame.
    system : object
        The system whose :meth:`set_state` poses the model (a MujocoSystem).
    tip_site : int or None
        MuJoCo id of the site ``tip``, if the model has one.
    tip_rgba : ndarray of shape (4,)
        The tip site's colour, in [0, 1].
    tip_radius : float
        The tip site's size (radius), m.
    """

    bodies: tuple[str, ...]
    geoms: tuple[dict[str, Any], ...]
    system: Any
    tip_site: int | None
    tip_rgba: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.8, 0.0, 1.0]))
    tip_radius: float = 0.03

    def poses(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """World poses of the bodies, and the tip, at each state.

        Parameters
        ----------
        states : ndarray of shape (N, D)

        Returns
        -------
        xpos : ndarray of shape (N, B, 3)
        xquat : ndarray of shape (N, B, 4)
            Orientations as (w, x, y, z).
        tip : ndarray of shape (N, 3) or None
        """
        N, B = len(states), len(self.bodies)
        xpos, xquat = np.empty((N, B, 3)), np.empty((N, B, 4))
        tip = np.empty((N, 3)) if self.tip_site is not None else None
        data = self.system.data
        for k, x in enumerate(np.asarray(states, dtype=np.float64)):  # forward kinematics
            self.system.set_state(x)
            xpos[k], xquat[k] = data.xpos, data.xquat
            if tip is not None:
                tip[k] = data.site_xpos[self.tip_site]
        return xpos, xquat, tip


def mujoco_scene(config: Config) -> Scene | None:
    """The :class:`Scene` of a packaged MuJoCo scenario, or None for other systems.

    Steps
    -----
    1. Build the scenario's system (only its model and :meth:`set_state` are used).
    2. Read the bodies, the drawable geoms (type, size, colour, pose) and the tip site.
    """
    if config.system.kind != "mujoco":
        return None
    import mujoco

    from core.systems import make_system

    # 1) the system
    system = make_system(config.system.name)
    model = system.model
    # 2) bodies, geoms, tip
    kinds = {
        mujoco.mjtGeom.mjGEOM_BOX: "box",
        mujoco.mjtGeom.mjGEOM_CAPSULE: "capsule",
        mujoco.mjtGeom.mjGEOM_SPHERE: "sphere",
        mujoco.mjtGeom.mjGEOM_ELLIPSOID: "ellipsoid",
        mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
    }

    def name(obj: Any, i: int, fallback: str) -> str:
        return mujoco.mj_id2name(model, obj, i) or f"{fallback}_{i}"

    bodies = tuple(
        "world" if b == 0 else name(mujoco.mjtObj.mjOBJ_BODY, b, "body") for b in range(model.nbody)
    )
    geoms = tuple(
        {
            "name": name(mujoco.mjtObj.mjOBJ_GEOM, g, "geom"),
            "body": int(model.geom_bodyid[g]),
            "type": kinds[int(model.geom_type[g])],
            "size": np.array(model.geom_size[g], dtype=np.float64),
            "rgba": np.array(model.geom_rgba[g], dtype=np.float64),
            "pos": np.array(model.geom_pos[g], dtype=np.float64),
            "quat": np.array(model.geom_quat[g], dtype=np.float64),
        }
        for g in range(model.ngeom)
        if int(model.geom_type[g]) in kinds
    )
    tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tip")
    if tip < 0:
        return Scene(bodies=bodies, geoms=geoms, system=system, tip_site=None)
    return Scene(
        bodies=bodies,
        geoms=geoms,
        system=system,
        tip_site=tip,
        tip_rgba=np.array(model.site_rgba[tip], dtype=np.float64),
        tip_radius=float(model.site_size[tip][0]),
    )


def _xyzw(quat_wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo's (w, x, y, z) quaternions as rerun's (x, y, z, w), of shape (..., 4)."""
    return np.concatenate([quat_wxyz[..., 1:], quat_wxyz[..., :1]], axis=-1)


def _geom_shape(geom: dict[str, Any]) -> Any:
    """The rerun archetype of one geom in its own frame (MuJoCo's size conventions)."""
    s, colour = geom["size"], [np.round(255 * geom["rgba"]).astype(np.uint8)]
    kind = geom["type"]
    if kind == "box":  # size: half-sizes
        return rr.Boxes3D(half_sizes=[s[:3]], colors=colour, fill_mode="solid")
    if kind == "capsule":  # size: radius, half-length; rerun's capsule runs from 0 to +z
        return rr.Capsules3D(
            lengths=[2 * s[1]], radii=[s[0]], translations=[[0.0, 0.0, -s[1]]], colors=colour
        )
    if kind == "cylinder":  # size: radius, half-length, centred
        return rr.Cylinders3D(lengths=[2 * s[1]], radii=[s[0]], colors=colour, fill_mode="solid")
    half = [s[0]] * 3 if kind == "sphere" else s[:3]  # sphere: radius; ellipsoid: radii
    return rr.Ellipsoids3D(half_sizes=[half], colors=colour, fill_mode="solid")


# ----------------------------------------------------------------------------- entity paths


def entity(*parts: str) -> str:
    """An entity path from name parts, each escaped, e.g. ``/model/inputs/sin\\(theta\\)``."""
    return "/" + "/".join(rr.escape_entity_path_part(p) for p in parts)


def _trial_root(index: int) -> str:
    return f"/trials/trial-{index:03d}"


def _iteration_root(iteration: int) -> str:
    return f"/iterations/iter-{iteration:03d}"


def _timelines(n: int, dt: float) -> list[rr.TimeColumn]:
    k = np.arange(n)
    return [rr.TimeColumn("step", sequence=k), rr.TimeColumn("time", duration=k * dt)]


# ----------------------------------------------------------------------------- logging


def _series(rec: rr.RecordingStream, path: str, name: str, colour: Sequence[int], **kw) -> None:
    rec.log(path, rr.SeriesLines(names=[name], colors=[colour], **kw), static=True)


def _band(
    rec: rr.RecordingStream, path: str, M: np.ndarray, V: np.ndarray, dt: float, what: str
) -> None:
    """Log ``M ± 2 sqrt(V)`` as one entity with two styled lines, a (N, 2) column."""
    sd = np.sqrt(np.maximum(V, 0.0))
    rec.log(
        path,
        rr.SeriesLines(names=[f"{what} +2σ", f"{what} -2σ"], colors=[_BAND, _BAND], widths=[1, 1]),
        static=True,
    )
    rec.send_columns(
        path,
        indexes=_timelines(len(M), dt),
        columns=rr.Scalars.columns(scalars=np.stack([M + 2 * sd, M - 2 * sd], axis=1)),
    )


def _log_trial(
    rec: rr.RecordingStream, content: RunContent, record: TrialRecord, trial: Trial
) -> None:
    """The measured states and the controls of one trial."""
    root = _trial_root(record.index)
    n = trial.states.shape[0]
    for i, name in enumerate(content.state_names):
        path = f"{root}/state/{rr.escape_entity_path_part(name)}"
        _series(rec, path, f"actual (trial {record.index})", _ACTUAL, widths=[2])
        rec.send_columns(
            path,
            indexes=_timelines(n, content.dt),
            columns=rr.Scalars.columns(scalars=trial.states[:, i]),
        )
    for j, name in enumerate(content.control_names):
        path = f"{root}/control/{rr.escape_entity_path_part(name)}"
        _series(rec, path, name, _ACTUAL)
        rec.send_columns(
            path,
            indexes=_timelines(n - 1, content.dt),
            columns=rr.Scalars.columns(scalars=trial.controls[:, j]),
        )


def _log_replay(rec: rr.RecordingStream, scene: Scene, index: int, trial: Trial, dt: float) -> None:
    """The 3D replay of one trial: static geoms, per-step body poses and the tip."""
    root = f"{_trial_root(index)}/replay"
    rec.log(root, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    xpos, xquat, tip = scene.poses(trial.states)
    n = len(trial.states)
    for b, body in enumerate(scene.bodies):
        if b > 0:  # the world body does not move
            rec.send_columns(
                f"{root}/{body}",
                indexes=_timelines(n, dt),
                columns=rr.Transform3D.columns(
                    translation=xpos[:, b], quaternion=_xyzw(xquat[:, b])
                ),
            )
    for g in scene.geoms:
        path = f"{root}/{scene.bodies[g['body']]}/{g['name']}"
        rec.log(
            path, rr.Transform3D(translation=g["pos"], quaternion=_xyzw(g["quat"])), static=True
        )
        rec.log(path, _geom_shape(g), static=True)
    if tip is not None:
        colour = np.round(255 * scene.tip_rgba).astype(np.uint8)
        rec.log(
            f"{root}/tip_path",
            rr.LineStrips3D([tip], colors=[colour], radii=[scene.tip_radius / 6]),
            static=True,
        )
        rec.send_columns(
            f"{root}/tip",
            indexes=_timelines(n, dt),
            columns=rr.Points3D.columns(positions=tip).partition(np.ones(n, dtype=np.int64)),
        )
        rec.log(
            f"{root}/tip",
            rr.Points3D.from_fields(colors=[colour], radii=[scene.tip_radius]),
            static=True,
        )


def _log_iteration(rec: rr.RecordingStream, content: RunContent, it: IterationData) -> None:
    """The prediction of one iteration (mean and ±2σ per state, cost) and its actual cost."""
    root = _iteration_root(it.iteration)
    dt = content.dt
    if it.prediction is not None:
        mu, Sigma = it.prediction["mu"], it.prediction["Sigma"]
        var = np.diagonal(Sigma, axis1=1, axis2=2)
        for i, name in enumerate(content.state_names):
            path = f"{root}/state/{rr.escape_entity_path_part(name)}"
            _series(rec, f"{path}/predicted", "predicted mean", _PREDICTED, widths=[2])
            rec.send_columns(
                f"{path}/predicted",
                indexes=_timelines(len(mu), dt),
                columns=rr.Scalars.columns(scalars=mu[:, i]),
            )
            _band(rec, f"{path}/band", mu[:, i], var[:, i], dt, "predicted")
        cm, cv = it.prediction["cost_mean"], it.prediction["cost_var"]
        _series(rec, f"{root}/cost/predicted", "predicted E[c]", _PREDICTED, widths=[2])
        rec.send_columns(
            f"{root}/cost/predicted",
            indexes=_timelines(len(cm), dt),
            columns=rr.Scalars.columns(scalars=cm),
        )
        _band(rec, f"{root}/cost/band", cm, cv, dt, "predicted")
    if it.rollout is not None:
        c = it.rollout["cost"]
        _series(rec, f"{root}/cost/actual", "actual c(x)", _ACTUAL, widths=[2])
        rec.send_columns(
            f"{root}/cost/actual",
            indexes=_timelines(len(c), dt),
            columns=rr.Scalars.columns(scalars=c),
        )


def _learning_curve(content: RunContent) -> dict[str, np.ndarray]:
    """Per iteration with a done rollout: iteration, interaction s, trial cost, J, success."""
    its = content.rollout_iterations()
    positions = {t.index: p for p, (t, _) in enumerate(content.trials)}
    steps = np.cumsum([t.steps for t, _ in content.trials]) * content.dt
    rows = []
    for i in its:
        it = content.iterations[i]
        J = predicted_J(it.figures)
        if np.isnan(J) and it.prediction:
            J = float(it.prediction["J"])
        rows.append(
            (
                i,
                steps[positions[it.trial]] if it.trial in positions else np.nan,
                float(it.figures.get("trial_cost", np.nan)),
                J,
                1.0 if it.figures.get("success") else 0.0,
            )
        )
    a = np.array(rows, dtype=np.float64).reshape(-1, 5)
    keys = ("iteration", "interaction_s", "trial_cost", "predicted_J", "success")
    return {k: a[:, c] for c, k in enumerate(keys)}


def _log_learning(rec: rr.RecordingStream, content: RunContent) -> None:
    """The learning curve, as time series (iteration, interaction) and as static bar charts."""
    lc = _learning_curve(content)
    if len(lc["iteration"]) == 0:
        return
    it = lc["iteration"]
    indexes = [rr.TimeColumn("iteration", sequence=it.astype(np.int64))]
    if np.all(np.isfinite(lc["interaction_s"])):
        indexes.append(rr.TimeColumn("interaction", duration=lc["interaction_s"]))
    _series(rec, "/learning/trial_cost", "trial cost Σc(x_t)", _ACTUAL, widths=[2])
    _series(rec, "/learning/predicted_J", "predicted J", _PREDICTED, widths=[2])
    rec.log(
        "/learning/success",
        rr.SeriesPoints(names=["success (1 = yes)"], colors=[_SUCCESS]),
        static=True,
    )
    for key, path in (
        ("trial_cost", "trial_cost"),
        ("predicted_J", "predicted_J"),
        ("success", "success"),
    ):
        rec.send_columns(
            f"/learning/{path}", indexes=indexes, columns=rr.Scalars.columns(scalars=lc[key])
        )
    # static bar charts: visible whatever the active timeline
    ok = lc["success"] > 0.5
    bars = (
        ("predicted_J", it - 0.2, lc["predicted_J"], _J_COLOUR),
        ("trial_cost_success", it[ok] + 0.2, lc["trial_cost"][ok], _SUCCESS),
        ("trial_cost_failure", it[~ok] + 0.2, lc["trial_cost"][~ok], _FAILURE),
    )
    for name, x, y, colour in bars:
        if len(y):
            rec.log(
                f"/learning/bars/{name}",
                rr.BarChart(y, abscissa=x, widths=np.full(len(y), 0.4), color=colour),
                static=True,
            )


def _hyperparameter_text(content: RunContent) -> str:
    """The latest model's hyperparameters as a Markdown document."""
    doc = content.model
    inputs, outputs = doc["input_names"], doc["output_names"]
    if doc.get("model_kind") == "bnn":
        return _bnn_text(content)
    lines = [
        f"# GP model of iteration {content.model_iteration}",
        "",
        f"{doc['n']} training points, {len(inputs)} inputs, {len(outputs)} outputs.",
        "",
        *(
            [
                f"Sparse GP (FITC) on M = {doc['M']} pseudo-inputs (the columns pseudo_inputs of "
                "the training data); NLL gap (sparse - full GP): "
                + ("n/a" if doc.get("nll_gap") is None else f"{doc['nll_gap']:.4g}")
                + ".",
                "",
            ]
            if doc.get("model_kind") == "sparse"
            else []
        ),
        "| output | signal std | noise std | SNR | " + " | ".join(f"ℓ {n}" for n in inputs) + " |",
        "|---" * (4 + len(inputs)) + "|",
    ]
    for out in outputs:
        s = doc["summary"][out]
        ell = " | ".join(f"{s['length_scales'][n]:.4g}" for n in inputs)
        lines.append(
            f"| {out} | {s['signal_std']:.4g} | {s['noise_std']:.4g} | {s['snr']:.4g} | {ell} |"
        )
    return "\n".join(lines) + "\n"


def _bnn_text(content: RunContent) -> str:
    """A DeepPILCO model (model.json of kind pilco.bnn) as a Markdown document."""
    doc = content.model
    fit = doc.get("fit", {})
    lines = [
        f"# BNN model of iteration {content.model_iteration}",
        "",
        f"Dropout network (DeepPILCO) on {doc['n']} training points: hidden layers "
        f"{doc['hidden']}, {doc.get('activation')}, dropout {doc['dropout']:g}, "
        f"{doc.get('n_weights')} weights; training error (standardised, no dropout) "
        f"{fit.get('loss_start', float('nan')):.4g} → {fit.get('loss_end', float('nan')):.4g}.",
        "",
        "| output | target std | residual noise std |",
        "|---|---|---|",
    ]
    for out in doc["output_names"]:
        s = doc["summary"][out]
        lines.append(f"| {out} | {s['target_std']:.4g} | {s['noise_std']:.4g} |")
    return "\n".join(lines) + "\n"


def _log_model(rec: rr.RecordingStream, content: RunContent) -> None:
    """The latest model: its hyperparameters and its training set (inputs and targets)."""
    if content.model_iteration is None:
        return
    doc, X, Y = content.model, content.model_arrays["X"], content.model_arrays["Y"]
    rec.log(
        "/model/hyperparameters",
        rr.TextDocument(_hyperparameter_text(content), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    groups = [("inputs", doc["input_names"], X), ("targets", doc["output_names"], Y)]
    if "U" in content.model_arrays:
        groups.append(("pseudo_inputs", doc["input_names"], content.model_arrays["U"]))
    for group, names, A in groups:
        index = [rr.TimeColumn("training_point", sequence=np.arange(len(A)))]
        for j, name in enumerate(names):
            path = f"/model/training_data/{group}/{rr.escape_entity_path_part(name)}"
            rec.log(path, rr.SeriesPoints(names=[name], marker_sizes=[2]), static=True)
            rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=A[:, j]))


# ----------------------------------------------------------------------------- the blueprint


def _tab_name(content: RunContent, record: TrialRecord) -> str:
    it = content.iteration_of_trial(record.index)
    if it is not None:
        return f"iteration {it} (trial {record.index})"
    extra = f", policy {record.iteration}" if record.iteration is not None else ""
    return f"trial {record.index} ({record.source}{extra})"


def _eye(scene: Scene, trial: Trial) -> rrb.EyeControls3D | None:
    """A camera looking at the x-z plane from -y, far enough to see the trial's tip path."""
    if scene.tip_site is None:
        return None
    tips = scene.poses(trial.states)[2]
    lo, hi = tips.min(axis=0), tips.max(axis=0)
    centre = 0.5 * (lo + hi)
    d = 2.2 * max(float(np.max(hi - lo)), 0.5)
    return rrb.EyeControls3D(
        position=[centre[0], -d, centre[2] + 0.15 * d],
        look_target=[centre[0], 0.0, centre[2]],
        eye_up=[0, 0, 1],
    )


_LEARNING_PATHS = ("/learning/trial_cost", "/learning/predicted_J", "/learning/success")


def _training_paths(content: RunContent) -> list[str]:
    """The entity paths of the latest model's training inputs and targets (and pseudo-inputs)."""
    doc = content.model
    groups = [("inputs", "input_names"), ("targets", "output_names")]
    if "U" in content.model_arrays:
        groups.append(("pseudo_inputs", "input_names"))
    return [
        f"/model/training_data/{group}/{rr.escape_entity_path_part(name)}"
        for group, key in groups
        for name in doc[key]
    ]


def _scalar_table(timeline: str, paths: Sequence[str]) -> rrb.archetypes.DataframeQuery:
    """A dataframe query on ``timeline`` showing only the Scalars of ``paths``."""
    columns = [
        rrb.components.ComponentColumnSelector(entity_path=p, component="Scalars:scalars")
        for p in paths
    ]
    return rrb.archetypes.DataframeQuery(timeline=timeline, select=[timeline, *columns])


def check_iteration(content: RunContent, iteration: int | None) -> None:
    """Raise a :class:`UserError` if ``iteration`` (not None) has no rollout trial to show."""
    its = content.rollout_iterations()
    if iteration is not None and iteration not in its:
        listed = ", ".join(map(str, its)) or "none yet"
        raise UserError(
            f"{content.path}: iteration {iteration} has no rollout trial to show (iterations "
            f"with one: {listed})"
        )


def blueprint(
    content: RunContent, iteration: int | None = None, *, scene: Scene | None = None
) -> rrb.Blueprint:
    """The default layout of the recording (module docstring).

    Parameters
    ----------
    content : RunContent
    iteration : int, optional
        The iteration whose tab is active (default: the latest with a rollout, else the last
        trial's tab).
    scene : Scene, optional
        The 3D scene (adds a 3D view to every trial's tab and aims its camera).

    Raises
    ------
    UserError
        If ``iteration`` has no rollout trial in the run.
    """
    no_legend = rrb.PlotLegend(visible=False)
    tabs, active = [], len(content.trials) - 1
    its = content.rollout_iterations()
    check_iteration(content, iteration)
    target = iteration if iteration is not None else (max(its) if its else None)
    for pos, (record, trial) in enumerate(content.trials):
        troot, it = _trial_root(record.index), content.iteration_of_trial(record.index)
        iroot = _iteration_root(it) if it is not None else None
        if it is not None and it == target:
            active = pos
        views = []
        for name in content.state_names:
            part = rr.escape_entity_path_part(name)
            contents = [f"{troot}/state/{part}"] + ([f"{iroot}/state/{part}/**"] if iroot else [])
            title = f"{name}: actual (blue)" + (", predicted mean ±2σ (orange)" if iroot else "")
            views.append(rrb.TimeSeriesView(name=title, contents=contents, plot_legend=no_legend))
        if iroot is not None:
            views.append(
                rrb.TimeSeriesView(
                    name="immediate cost: actual (blue), predicted E[c] ±2σ (orange)",
                    contents=[f"{iroot}/cost/**"],
                    plot_legend=no_legend,
                )
            )
        views.append(rrb.TimeSeriesView(name="control", contents=[f"{troot}/control/**"]))
        grid = rrb.Grid(*views, grid_columns=2 if len(views) <= 4 else 3)
        parts = [grid]
        if scene is not None:
            parts.append(
                rrb.Spatial3DView(
                    name=f"replay of trial {record.index}",
                    origin=f"{troot}/replay",
                    eye_controls=_eye(scene, trial),
                )
            )
        tabs.append(
            rrb.Horizontal(
                *parts, column_shares=[3, 2][: len(parts)], name=_tab_name(content, record)
            )
        )
    if content.model_iteration is not None:
        tabs.append(
            rrb.Horizontal(
                rrb.TextDocumentView(name="hyperparameters", origin="/model/hyperparameters"),
                rrb.DataframeView(
                    name="training data: inputs X and targets Y, one row per training point",
                    contents=["/model/training_data/**"],
                    query=_scalar_table("training_point", _training_paths(content)),
                ),
                column_shares=[1, 2],
                name="GP model",
            )
        )
    learning = rrb.Horizontal(
        rrb.BarChartView(
            name="learning curve: predicted J (grey), trial cost (green: success, red: failure)",
            contents=["/learning/bars/**"],
        ),
        rrb.DataframeView(
            name="learning curve",
            contents=list(_LEARNING_PATHS),
            query=_scalar_table("iteration", _LEARNING_PATHS),
        ),
        column_shares=[2, 1],
    )
    return rrb.Blueprint(
        rrb.Vertical(rrb.Tabs(*tabs, active_tab=active), learning, row_shares=[3, 1]),
        rrb.TimePanel(timeline="time", state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
    )


# ----------------------------------------------------------------------------- building


#: Seconds to wait for rerun's file writer to finish the recording.
_FLUSH_TIMEOUT_S = 3600.0


def _create(tmp: Path, target: Path) -> None:
    """Create the empty temporary file, so that a directory not writable raises an OSError.

    rerun's own error (a RuntimeError) names no errno; the OSError names ``target``
    (:func:`pilco_cli.errors.os_error_message`).
    """
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    except OSError as e:
        if e.filename == str(tmp):
            e.filename = str(target)
        raise


def _raise_write_error(tmp: Path, target: Path) -> None:
    """After rerun's file writer failed: raise the OSError a write to ``tmp`` gets now.

    rerun reports only that its writer stopped; the file system's reason (a full disk, a
    file-size limit) is found by appending one byte to the file it wrote. Returns if that
    succeeds (the caller re-raises rerun's error).
    """
    try:
        with open(tmp, "ab") as f:
            f.write(b"\0")
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        e.filename = str(target)
        raise e from None


def build_recording(
    run_path: str | Path,
    path: str | Path | None = None,
    *,
    content: RunContent | None = None,
) -> Path:
    """Build the recording of a run and write it atomically.

    Parameters
    ----------
    run_path : path-like
        The run directory.
    path : path-like, optional
        Where to write it (default ``RUN/recording.rrd``).
    content : RunContent, optional
        The run's content if already loaded (:func:`load_run_content`).

    Returns
    -------
    Path
        The recording written.

    Raises
    ------
    UserError
        From :func:`load_run_content`.

    Steps
    -----
    1. Read the run's content and the 3D scene.
    2. Create a temporary file beside the target (an unwritable directory raises its
       OSError here) and open a recording stream saving to it; send the default blueprint.
    3. Log the properties, every trial (states, controls, replay), every iteration
       (prediction, cost), the learning curve and the latest model, in bulk
       (``send_columns``).
    4. Close the stream (the file gets its footer), fsync it and rename it into place. When
       rerun's file writer fails (a full disk, a file-size limit) the OSError a write gets
       is raised, naming the target (:func:`_raise_write_error`).
    """
    # 1) content and scene
    content = content if content is not None else load_run_content(run_path)
    target = Path(path) if path is not None else content.path / RECORDING_FILE
    scene = mujoco_scene(content.config)
    # 2) stream to a temporary file
    tmp = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    _create(tmp, target)
    rec = rr.RecordingStream(APP_ID, recording_id=uuid.uuid4(), send_properties=True)
    try:
        # the blueprint after save(): inside save() a failed write hangs rerun for good
        rec.save(tmp)
        rec.send_blueprint(blueprint(content, scene=scene), make_active=False, make_default=True)
        rec.send_recording_name(content.path.resolve().name)
        # 3) properties and data
        rec.send_property(
            "pilco",
            rr.AnyValues(
                run=str(content.path.resolve()),
                config_hash=content.ledger.config_hash,
                seed=content.ledger.seed,
                trials=[t.index for t, _ in content.trials],
                iterations=content.rollout_iterations(),
                model_iteration=-1 if content.model_iteration is None else content.model_iteration,
            ),
        )
        for record, trial in content.trials:
            _log_trial(rec, content, record, trial)
            if scene is not None:
                _log_replay(rec, scene, record.index, trial, content.dt)
        for it in content.iterations.values():
            _log_iteration(rec, content, it)
        _log_learning(rec, content)
        _log_model(rec, content)
        # 4) close, fsync, rename
        try:
            rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)  # (without a timeout, a failed write hangs)
        except RuntimeError:
            _raise_write_error(tmp, target)
            raise
        rec.disconnect()
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException as e:
        with suppress(Exception):
            rec.disconnect()
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename == str(tmp):
            e.filename = None
        name_path(e, target)  # a full disk at the fsync: name the recording
        raise
    return target


def save_blueprint(content: RunContent, path: str | Path, iteration: int | None = None) -> Path:
    """Write the blueprint with ``iteration``'s tab active as a ``.rbl`` file, atomically.

    rerun's blueprint writer cannot be trusted with a disk that fills while it writes: it
    hangs for good (and under a file-size limit it leaves a truncated file and returns). So
    where the system has anonymous memory files (``os.memfd_create``, Linux) rerun writes
    into one, one byte more is written after its end (a write that was cut short by a
    file-size limit fails again there: that OSError is raised, naming ``path``), and pilco
    writes the bytes to ``path`` itself (:func:`pilco_cli.rundir.atomic_write_bytes`: a full
    disk raises there, naming ``path``). Elsewhere rerun writes a temporary file beside
    ``path``, which gets the same check before it is renamed into place.

    Steps
    -----
    1. Build the blueprint.
    2. Let rerun write it to a memory file (or the temporary file); check it was not cut
       short (:func:`_check_room`).
    3. Write the memory file's bytes to ``path`` atomically (or fsync and rename the
       temporary file).
    """
    path = Path(path)
    # 1) the blueprint
    bp = blueprint(content, iteration, scene=mujoco_scene(content.config))
    if hasattr(os, "memfd_create"):
        # 2) into memory
        fd = os.memfd_create("pilco-blueprint")
        try:
            _save_checked(bp, f"/proc/self/fd/{fd}", fd, path)
            size = os.fstat(fd).st_size
            data = b"".join(_pread_all(fd, size))
        finally:
            os.close(fd)
        # 3) onto the disk
        atomic_write_bytes(path, data)
        return path
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        # 2) into a temporary file
        with open(tmp, "wb") as f:
            _save_checked(bp, str(tmp), f.fileno(), path)
            os.fsync(f.fileno())
        # 3) into place
        os.replace(tmp, path)
    except BaseException:
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def _save_checked(bp: rrb.Blueprint, target: str, fd: int, path: Path) -> None:
    """rerun writes ``bp`` to ``target``, a path of the open file ``fd``; raise if cut short.

    The check (also where rerun raises its RuntimeError, which names no errno):
    :func:`_check_room`, whose OSError names ``path``.
    """
    try:
        bp.save(APP_ID, target)
    except RuntimeError:
        _check_room(fd, path)
        raise
    _check_room(fd, path)


def _check_room(fd: int, path: Path) -> None:
    """Write one byte after the end of the file ``fd`` and cut it off again; an OSError of that
    write is raised naming ``path``."""
    size = os.fstat(fd).st_size
    try:
        os.pwrite(fd, b"\0", size)
        os.fsync(fd)
    except OSError as e:
        e.filename = str(path)
        raise e from None
    os.ftruncate(fd, size)


def _pread_all(fd: int, size: int) -> Iterator[bytes]:
    """The ``size`` bytes of the file ``fd`` from its start, in blocks."""
    offset = 0
    while offset < size:
        block = os.pread(fd, min(1 << 24, size - offset), offset)
        if not block:
            raise OSError(f"the blueprint file ended after {offset} of {size} bytes")
        offset += len(block)
        yield block
