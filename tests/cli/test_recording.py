"""The rerun recording of a run (pilco_cli.recording), read back with rerun's own reader."""

from __future__ import annotations

import os
import shutil
import subprocess
import warnings
from collections import defaultdict
from pathlib import Path

import mujoco
import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

import pilco_cli.recording as recording
from core.systems import make_system
from pilco_cli.artifacts import load_prediction, load_rollout, read_model
from pilco_cli.config import load_config
from pilco_cli.errors import UserError
from pilco_cli.recording import (
    APP_ID,
    RECORDING_FILE,
    build_recording,
    entity,
    load_run_content,
    mujoco_scene,
    recording_is_stale,
    save_blueprint,
)
from pilco_cli.rundir import RunDir
from pilco_cli.stages.view import rerun_executable
from pilco_cli.trials import read_trial
from tests.cli.conftest import PENDULUM, PYTHON_SYSTEM, REPO

# Container kinds of rerun's blueprint (rerun.blueprint.components.ContainerKind).
TABS, HORIZONTAL, VERTICAL, GRID = 1, 2, 3, 4


def _data_columns(chunk) -> dict[str, list]:
    """The data columns of a chunk (component name -> one value per row)."""
    batch = chunk.to_record_batch()
    return {
        f.name: batch.column(f.name).to_pylist()
        for f in batch.schema
        if f.metadata and f.metadata.get(b"rerun:kind") == b"data"
    }


def read_store(path: Path, *, blueprint: bool = False) -> dict[str, dict]:
    """One store of an .rrd / .rbl file, by entity path.

    Returns ``{path: {"static": {component: value}, "rows": {component: [values]},
    "step": [...], "time": [...], ...}}`` with the temporal rows sorted by their first
    timeline (``step`` where present).
    """
    reader = RrdReader(path)
    store = reader.blueprints()[0] if blueprint else reader.recordings()[0]
    out: dict[str, dict] = defaultdict(lambda: {"static": {}, "rows": defaultdict(list)})
    for chunk in reader.stream(store=store):
        e = out[chunk.entity_path]
        cols = _data_columns(chunk)
        if chunk.is_static:
            e["static"].update({k: v[-1] for k, v in cols.items()})
            continue
        batch = chunk.to_record_batch()
        for name in chunk.timeline_names:
            e.setdefault(name, []).extend(batch.column(name).cast("int64").to_pylist())
        for k, v in cols.items():
            e["rows"][k].extend(v)
    for e in out.values():
        key = "step" if "step" in e else next((k for k in e if k not in ("static", "rows")), None)
        if key is not None:
            order = np.argsort(e[key], kind="stable")
            for k in [k for k in e if k not in ("static", "rows")]:
                e[k] = [e[k][i] for i in order]
            for k in e["rows"]:
                e["rows"][k] = [e["rows"][k][i] for i in order]
    return dict(out)


def scalars(entry: dict) -> np.ndarray:
    """The Scalars of an entity as an array of shape (rows,) or (rows, k)."""
    a = np.array(entry["rows"]["Scalars:scalars"], dtype=np.float64)
    return a[:, 0] if a.shape[1] == 1 else a


@pytest.fixture(scope="module")
def run(tiny_run, tmp_path_factory) -> Path:
    """A copy of the tiny run with its recording built (strict: no rerun warnings)."""
    path = tmp_path_factory.mktemp("recording") / "cartpole"
    shutil.copytree(tiny_run, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RerunWarning)
        build_recording(path)
    return path


@pytest.fixture(scope="module")
def store(run) -> dict[str, dict]:
    return read_store(run / RECORDING_FILE)


@pytest.fixture(scope="module")
def content(run):
    return load_run_content(run)


def test_trials_states_and_controls_on_step_and_time(run, store, content):
    rd = RunDir.open(run)
    for rec in rd.ledger.trials:
        trial = read_trial(run / rec.file)
        T = rec.steps
        for i, name in enumerate(content.state_names):
            e = store[entity("trials", f"trial-{rec.index:03d}", "state", name)]
            np.testing.assert_array_equal(scalars(e), trial.states[:, i])
            assert e["step"] == list(range(T + 1))
            assert e["time"] == [round(k * content.dt * 1e9) for k in range(T + 1)]
            assert e["static"]["SeriesLines:names"] == [f"actual (trial {rec.index})"]
        e = store[entity("trials", f"trial-{rec.index:03d}", "control", "force")]
        np.testing.assert_array_equal(scalars(e), trial.controls[:, 0])
        assert e["step"] == list(range(T))


def test_predicted_means_and_bands_equal_prediction_npz(run, store, content):
    for it in (1, 2):
        pred, _ = load_prediction(run / f"iter-{it:03d}" / "prediction.npz")
        H1 = pred["mu"].shape[0]
        sd = np.sqrt(np.diagonal(pred["Sigma"], axis1=1, axis2=2))
        for i, name in enumerate(content.state_names):
            root = entity("iterations", f"iter-{it:03d}", "state", name)
            mean = store[f"{root}/predicted"]
            np.testing.assert_array_equal(scalars(mean), pred["mu"][:, i])
            assert mean["step"] == list(range(H1))
            band = store[f"{root}/band"]
            want = np.stack([pred["mu"][:, i] + 2 * sd[:, i], pred["mu"][:, i] - 2 * sd[:, i]], 1)
            np.testing.assert_allclose(scalars(band), want, rtol=1e-15, atol=0)
            assert band["step"] == list(range(H1))
            assert band["static"]["SeriesLines:names"] == ["predicted +2σ", "predicted -2σ"]
        root = entity("iterations", f"iter-{it:03d}", "cost")
        np.testing.assert_array_equal(scalars(store[f"{root}/predicted"]), pred["cost_mean"])
        c_sd = np.sqrt(pred["cost_var"])
        want = np.stack([pred["cost_mean"] + 2 * c_sd, pred["cost_mean"] - 2 * c_sd], 1)
        np.testing.assert_allclose(scalars(store[f"{root}/band"]), want, rtol=1e-15, atol=0)
        roll, _ = load_rollout(run / f"iter-{it:03d}" / "rollout.npz")
        np.testing.assert_array_equal(scalars(store[f"{root}/actual"]), roll["cost"])


def test_replay_geometry_from_the_mjcf_and_poses_from_the_states(run, store, content):
    model = make_system("cartpole").model

    def size(name):
        return model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)]

    for rec, trial in content.trials:
        root = f"/trials/trial-{rec.index:03d}/replay"
        assert store[root]["static"]["ViewCoordinates:xyz"] is not None
        box = store[f"{root}/cart/cart_box"]["static"]
        np.testing.assert_allclose(box["Boxes3D:half_sizes"][0], size("cart_box"), rtol=1e-6)
        rod = store[f"{root}/pole/pole_rod"]["static"]
        r, h = size("pole_rod")[:2]
        np.testing.assert_allclose(rod["Capsules3D:lengths"], [2 * h], rtol=1e-6)
        np.testing.assert_allclose(rod["Capsules3D:radii"], [r], rtol=1e-6)
        assert "Capsules3D:lengths" in store[f"{root}/world/rail"]["static"]
        # the cart's pose follows x; the tip is at (x + l sin θ, 0, -l cos θ) with l = 2h
        x, theta = trial.states[:, 0], trial.states[:, 3]
        cart = np.array(store[f"{root}/cart"]["rows"]["Transform3D:translation"])[:, 0]
        np.testing.assert_allclose(cart[:, 0], x, atol=1e-6)
        tip = np.array(store[f"{root}/tip"]["rows"]["Points3D:positions"])[:, 0]
        want = np.stack([x + 2 * h * np.sin(theta), 0 * x, -2 * h * np.cos(theta)], 1)
        np.testing.assert_allclose(tip, want, atol=1e-6)
        assert store[f"{root}/tip"]["step"] == list(range(rec.steps + 1))
        strip = store[f"{root}/tip_path"]["static"]["LineStrips3D:strips"][0]
        np.testing.assert_allclose(np.array(strip), want, atol=1e-6)


def test_learning_curve_and_model(run, store, content):
    rd = RunDir.open(run)
    its = sorted(rd.ledger.iterations)
    figs = [rd.ledger.iterations[i].figures for i in its]
    lc = {k: store[f"/learning/{k}"] for k in ("trial_cost", "predicted_J", "success")}
    assert lc["trial_cost"]["iteration"] == its
    np.testing.assert_array_equal(scalars(lc["trial_cost"]), [f["trial_cost"] for f in figs])
    np.testing.assert_array_equal(scalars(lc["predicted_J"]), [f["predicted_J"] for f in figs])
    np.testing.assert_array_equal(scalars(lc["success"]), [float(f["success"]) for f in figs])
    bars = [store[p]["static"] for p in store if p.startswith("/learning/bars/")]
    assert sum(len(b["BarChart:values"][0]["buffer"]) for b in bars) == 2 * len(its)
    # the latest model: hyperparameters and training data
    arrays, doc = read_model(run / f"iter-{max(its):03d}" / "model.npz")
    text = store["/model/hyperparameters"]["static"]["TextDocument:text"][0]
    assert f"GP model of iteration {max(its)}" in text and f"{doc['n']} training points" in text
    for j, name in enumerate(doc["input_names"]):
        e = store[entity("model", "training_data", "inputs", name)]
        np.testing.assert_array_equal(scalars(e), arrays["X"][:, j])
        assert e["training_point"] == list(range(doc["n"]))
    for j, name in enumerate(doc["output_names"]):
        e = store[entity("model", "training_data", "targets", name)]
        np.testing.assert_array_equal(scalars(e), arrays["Y"][:, j])
    props = store["/__properties/pilco"]["static"]
    assert props["iterations"] == its and props["model_iteration"] == [max(its)]


def _blueprint(path: Path) -> dict[str, dict]:
    """The blueprint store of an .rrd or .rbl file: entity -> its latest components."""
    assert [s.application_id for s in RrdReader(path).blueprints()] == [APP_ID]
    bp = read_store(path, blueprint=True)
    return {p: {**e["static"], **{k: v[-1] for k, v in e["rows"].items()}} for p, e in bp.items()}


def _active_tab(bp: dict[str, dict]) -> tuple[str, list[dict]]:
    """The name of the active tab of the Tabs container and the views inside it."""
    tabs = [e for e in bp.values() if e.get("ContainerBlueprint:container_kind") == [TABS]]
    assert len(tabs) == 1
    active = bp["/" + tabs[0]["ContainerBlueprint:active_tab"][0]]

    def views(e):
        out = []
        for child in e.get("ContainerBlueprint:contents", []):
            c = bp["/" + child]
            out += views(c) if child.startswith("container/") else [{**c, "path": "/" + child}]
        return out

    return active["ContainerBlueprint:display_name"][0], views(active)


def test_default_blueprint_is_saved_with_the_recording(run, content):
    bp = _blueprint(run / RECORDING_FILE)
    name, views = _active_tab(bp)
    assert name == "iteration 2 (trial 2)"  # the latest iteration
    kinds = [v["ViewBlueprint:class_identifier"][0] for v in views]
    assert kinds.count("TimeSeries") == len(content.state_names) + 2  # + cost, control
    for state in content.state_names:  # one plot per state: actual + prediction and band
        (v,) = [v for v in views if v["ViewBlueprint:display_name"][0].startswith(f"{state}:")]
        query = bp[v["path"] + "/ViewContents"]["ViewContents:query"]
        assert query == [
            f"/trials/trial-002/state/{state}",
            f"/iterations/iter-002/state/{state}/**",
        ]
    (replay,) = [v for v in views if v["ViewBlueprint:class_identifier"] == ["3D"]]
    assert replay["ViewBlueprint:space_origin"] == ["/trials/trial-002/replay"]
    # the learning curve below the tabs, the time panel on the time-in-seconds timeline
    bars = [e for e in bp.values() if e.get("ViewBlueprint:class_identifier") == ["BarChart"]]
    assert len(bars) == 1 and "learning curve" in bars[0]["ViewBlueprint:display_name"][0]
    assert bp["/time_panel"]["TimePanelBlueprint:timeline"] == ["time"]
    names = {e.get("ContainerBlueprint:display_name", [None])[0] for e in bp.values()}
    assert {"trial 0 (random)", "iteration 1 (trial 1)", "GP model"} <= names


def test_blueprint_file_for_an_iteration(run, content, tmp_path):
    path = save_blueprint(content, tmp_path / "view.rbl", 1)
    bp = _blueprint(path)
    name, views = _active_tab(bp)
    assert name == "iteration 1 (trial 1)"
    origins = [v["ViewBlueprint:space_origin"][0] for v in views]
    assert "/trials/trial-001/replay" in origins
    with pytest.raises(UserError, match="iteration 7 has no rollout trial"):
        save_blueprint(content, tmp_path / "bad.rbl", 7)
    assert not (tmp_path / "bad.rbl").exists()


@pytest.mark.parametrize("memfd", [True, False], ids=["memory file", "temporary file"])
def test_blueprint_file_is_the_same_through_memory_or_a_temporary_file(
    memfd, content, tmp_path, monkeypatch
):
    """Both ways of writing the blueprint (os.memfd_create or not) give a complete file."""
    if not memfd:
        monkeypatch.delattr(os, "memfd_create", raising=False)
    elif not hasattr(os, "memfd_create"):
        pytest.skip("no os.memfd_create on this system")
    path = save_blueprint(content, tmp_path / "view.rbl", 1)
    assert _active_tab(_blueprint(path))[0] == "iteration 1 (trial 1)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["view.rbl"]  # no temporary left


def test_rerun_rrd_verify_accepts_the_file(run):
    result = subprocess.run(
        [rerun_executable(), "rrd", "verify", str(run / RECORDING_FILE)],
        capture_output=True,
        text=True,
        timeout=120,
        env=os.environ.copy(),
    )
    assert result.returncode == 0, result.stderr
    assert "verified without error" in result.stdout + result.stderr


def test_recording_is_rebuilt_only_when_stale(run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    assert not recording_is_stale(copy)
    trial = copy / "trials" / "trial-001.mcap"
    later = (copy / RECORDING_FILE).stat().st_mtime_ns + 1
    os.utime(trial, ns=(later, later))  # one artifact newer than the recording
    assert recording_is_stale(copy)
    (copy / RECORDING_FILE).unlink()
    assert recording_is_stale(copy)


def test_a_failed_build_leaves_the_old_file_and_no_temporary(run, tmp_path, monkeypatch):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    before = (copy / RECORDING_FILE).read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(recording, "_log_model", boom)
    with pytest.raises(RuntimeError, match="interrupted"):
        build_recording(copy)
    assert (copy / RECORDING_FILE).read_bytes() == before
    assert not list(copy.glob(".*.tmp"))


def test_a_run_without_trials_is_a_user_error(cli, tmp_path):
    result = cli("init", REPO / "configs" / "cartpole.toml", "--run", tmp_path / "empty")
    assert result.exit_code == 0
    with pytest.raises(UserError, match="no trials yet"):
        load_run_content(tmp_path / "empty")


def test_pendulum_scene_from_its_mjcf():
    scene = mujoco_scene(load_config(PENDULUM))
    model = make_system("pendulum").model
    assert scene.bodies == ("world", "pole")
    kinds = {g["name"]: g["type"] for g in scene.geoms}
    assert kinds == {"pivot": "sphere", "pole_rod": "capsule"}
    theta = np.linspace(-np.pi, 2 * np.pi, 7)
    states = np.stack([np.zeros_like(theta), theta], axis=1)
    _, _, tip = scene.poses(states)
    length = 2 * model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "pole_rod")][1]
    want = np.stack([length * np.sin(theta), 0 * theta, -length * np.cos(theta)], 1)
    np.testing.assert_allclose(tip, want, atol=1e-12)
    pivot = next(g for g in scene.geoms if g["name"] == "pivot")
    shape = recording._geom_shape(pivot)
    assert isinstance(shape, rr.Ellipsoids3D)


def test_no_scene_for_other_systems(write):
    path = write("py.toml", PYTHON_SYSTEM.format(cls="Pendulum"))
    assert mujoco_scene(load_config(path)) is None


def test_core_knows_nothing_about_rerun():
    for path in (REPO / "core").rglob("*.py"):
        assert "rerun" not in path.read_text(encoding="utf-8"), path
