"""Run directory: atomic writes, the ledger, stage states and per-stage generators."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pilco_cli.errors import UserError
from pilco_cli.rundir import (
    Ledger,
    RunDir,
    TrialRecord,
    atomic_open,
    atomic_savez,
    atomic_write_text,
    now,
    package_versions,
)


def make_run(tmp_path, seed=0) -> RunDir:
    rd = RunDir(tmp_path / "run")
    rd.path.mkdir(parents=True)
    rd.ledger = Ledger(created=now(), config_hash="0" * 64, seed=seed, versions={})
    rd.save_ledger()
    return RunDir.open(rd.path)


def test_paths(tmp_path):
    rd = RunDir(tmp_path)
    assert rd.iter_dir(1) == tmp_path / "iter-001"
    assert rd.trial_path(12) == tmp_path / "trials" / "trial-012.mcap"
    assert rd.relative(rd.trial_path(0)) == "trials/trial-000.mcap"


def test_atomic_write_replaces_whole_or_not_at_all(tmp_path):
    path = tmp_path / "sub" / "a.txt"
    atomic_write_text(path, "old")
    with pytest.raises(RuntimeError), atomic_open(path) as f:
        f.write(b"half of the new")
        raise RuntimeError("crash while writing")
    assert path.read_text() == "old"
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.txt"]  # no temporary left
    atomic_write_text(path, "new")
    assert path.read_text() == "new"


def test_atomic_savez(tmp_path):
    a = np.arange(6.0).reshape(2, 3)
    atomic_savez(tmp_path / "x.npz", a=a)
    with np.load(tmp_path / "x.npz") as z:
        assert np.array_equal(z["a"], a)


def test_ledger_round_trip_and_versions(tmp_path):
    rd = make_run(tmp_path, seed=5)
    rd.add_trial(
        TrialRecord(
            index=0, file="trials/trial-000.mcap", source="random", steps=25, recorded=now()
        )
    )
    rd.stage_record("fit", 1).figures["nll"] = {"theta": -3.5}
    rd.save_ledger()
    again = RunDir.open(rd.path)
    assert again.ledger == rd.ledger and again.ledger.seed == 5
    assert again.ledger.iterations[1].stages["fit"].figures == {"nll": {"theta": -3.5}}
    assert json.loads(rd.ledger_path.read_text())["iterations"]["1"]["stages"]["fit"]
    assert again.next_trial_index() == 1
    v = package_versions()
    assert {"python", "pilco", "numpy", "scipy", "mujoco", "mcap"} <= set(v)


def test_not_a_run_and_corrupt_ledger(tmp_path):
    with pytest.raises(UserError, match="does not exist.*pilco init"):
        RunDir.open(tmp_path / "nope")
    with pytest.raises(UserError, match="has no run.json"):
        RunDir.open(tmp_path)
    rd = make_run(tmp_path)
    good = rd.ledger_path.read_text()
    assert rd.last_good_path.read_text() == good  # the copy of the ledger as last saved
    rd.ledger_path.write_text('{"format_version": 1, "seed": "x"')
    with pytest.raises(UserError, match="run.json: damaged run ledger: Invalid JSON") as e:
        RunDir.open(rd.path)
    msg = str(e.value)
    assert "at line 1 column 33" in msg  # pydantic's position of the error
    assert f"`pilco repair {rd.path} --ledger`" in msg and "run.json.last-good (saved " in msg
    # the destructive fix comes last and says that it deletes the trials
    assert msg.index("--ledger") < msg.index("--force") and "DELETES all its trials" in msg
    # a field error names the field and the value
    rd.ledger_path.write_text(good.replace('"seed": ', '"seed": "abc", "x": ', 1))
    with pytest.raises(UserError, match='seed = "abc": Input should be a valid integer'):
        RunDir.open(rd.path)
    # no usable last-good copy: no restore offered, the hand fix first, init --force last
    rd.last_good_path.write_text("{")
    with pytest.raises(UserError, match="no usable last-good copy.*fix the file by hand.*DELETES"):
        RunDir.open(rd.path)
    rd.last_good_path.unlink()
    rd.ledger_path.unlink()
    with pytest.raises(UserError, match="has no run.json"):
        RunDir.open(rd.path)
    rd.last_good_path.write_text(good)  # run.json deleted, its copy left: offered
    with pytest.raises(UserError, match="run.json is missing; the last-good copy"):
        RunDir.open(rd.path)


def test_stage_states(tmp_path):
    rd = make_run(tmp_path)
    with rd.stage("collect") as rec:
        assert RunDir.open(rd.path).ledger.stages["collect"].state == "running"
        assert rec.started and rec.finished is None
    assert RunDir.open(rd.path).ledger.stages["collect"].state == "done"
    with pytest.raises(KeyboardInterrupt), rd.stage("fit", iteration=2):
        raise KeyboardInterrupt
    assert RunDir.open(rd.path).ledger.iterations[2].stages["fit"].state == "pending"


def test_rng_is_a_function_of_seed_stage_iteration_extra(tmp_path):
    a, b = make_run(tmp_path / "a", seed=1), make_run(tmp_path / "b", seed=1)
    c = make_run(tmp_path / "c", seed=2)
    draw = lambda rd, *key: rd.rng(*key).standard_normal(8)  # noqa: E731
    assert np.array_equal(draw(a, "collect-random", 0), draw(b, "collect-random", 0))
    assert np.array_equal(draw(a, "collect-random", 0), draw(a, "collect-random", 0, 0))
    others = [
        draw(a, "collect-random", 1),
        draw(a, "collect-random", 0, 1),
        draw(a, "rollout", 0),
        draw(c, "collect-random", 0),
    ]
    for x in others:
        assert not np.allclose(x, draw(a, "collect-random", 0))
    with pytest.raises(ValueError):
        a.rng("fit", -1)


def test_clear_removes_only_pilco_artifacts(tmp_path):
    rd = make_run(tmp_path)
    (rd.trials_dir).mkdir()
    rd.trial_path(0).write_bytes(b"x")
    rd.iter_dir(3).mkdir()
    atomic_write_text(rd.config_path, "x")
    (rd.path / "notes.txt").write_text("mine")
    (rd.path / RunDir.DAMAGED).write_text("{")
    assert sorted(rd.clear()) == [
        "config.toml",
        "iter-003",
        "run.json",
        "run.json.damaged",
        "run.json.last-good",
        "trials",
    ]
    assert [p.name for p in rd.path.iterdir()] == ["notes.txt"]


def _ledger_with_figures(tmp_path) -> tuple[RunDir, dict]:
    rd = make_run(tmp_path)
    rd.add_trial(
        TrialRecord(
            index=0,
            file="trials/trial-000.mcap",
            source="policy",
            iteration=1,
            steps=10,
            recorded=now(),
            figures={"cost_sum": 3.5, "success": False, "interaction_s": 1.0, "later": "kept"},
        )
    )
    rd.stage_record("fit", 1).figures.update({"seconds": 0.5, "n": 9, "nll": {"x": -1.0}})
    rd.ledger.iterations[1].figures.update({"train_nll": -2.0, "train_n": 9, "J": 4})
    rd.save_ledger()
    return rd, json.loads(rd.ledger_path.read_text())


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda d: d["trials"][0].update(steps=-5), "trials[0].steps = -5"),
        (lambda d: d["trials"][0].update(steps=0), "trials[0].steps = 0"),
        (lambda d: d["trials"][0].update(index=-1), "trials[0].index = -1"),
        (lambda d: d["trials"][0].update(iteration=0), "trials[0].iteration = 0"),
        (lambda d: d["trials"][0].update(steps="10"), 'trials[0].steps = "10"'),
        (lambda d: d["iterations"]["1"]["figures"].update(train_nll="abc"), "train_nll"),
        (lambda d: d["iterations"]["1"]["figures"].update(train_n=0), "train_n = 0"),
        (lambda d: d["trials"][0]["figures"].update(success="yes"), "figures.success"),
        (lambda d: d["trials"][0]["figures"].update(cost_sum="3.5"), "figures.cost_sum"),
        (lambda d: d["trials"][0]["figures"].update(interaction_s=-1), "interaction_s = -1"),
        (lambda d: d["iterations"]["1"]["stages"]["fit"]["figures"].update(seconds=-1), "seconds"),
        (lambda d: d["iterations"]["1"]["stages"]["fit"]["figures"].update(n=1.5), "figures.n"),
        (lambda d: d["iterations"]["1"]["stages"]["fit"]["figures"].update(nll={"x": "a"}), "nll"),
        (lambda d: d.update(seed=-3), "seed = -3"),
        (lambda d: d["iterations"].update({"0": d["iterations"]["1"]}), "iterations.0 key"),
    ],
)
def test_the_ledger_rejects_bad_types_and_ranges_naming_the_field(tmp_path, edit, field):
    rd, doc = _ledger_with_figures(tmp_path)
    edit(doc)
    rd.ledger_path.write_text(json.dumps(doc))
    with pytest.raises(UserError) as e:
        RunDir.open(rd.path)
    assert field in str(e.value) and "damaged run ledger" in str(e.value), str(e.value)


def test_the_ledger_keeps_unknown_figures_and_reads_back_what_it_wrote(tmp_path):
    rd, doc = _ledger_with_figures(tmp_path)
    ledger = RunDir.open(rd.path).ledger
    assert ledger.trials[0].figures["later"] == "kept"
    assert ledger.iterations[1].figures == {"train_nll": -2.0, "train_n": 9, "J": 4.0}
    assert json.loads(rd.ledger_path.read_text()) == doc
