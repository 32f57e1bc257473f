"""Damage to a finished run directory: every artifact kind truncated or deleted, a corrupt ledger.

One uninterrupted tiny pendulum run (:data:`tests.cli.test_run.TINY`, plus one ``collect
--policy`` trial so that both kinds of policy trial are there) is made once per module; each
case copies it, damages one file, and asserts:

* ``pilco status`` names the file, exits with code 2, no traceback;
* ``pilco run`` refuses with one ``error:`` naming the file and ``pilco repair``, exit 2, and
  leaves no stage ``running``;
* ``pilco repair`` exits 0 and ``pilco status`` then says ``healthy``;
* the run equals the uninterrupted one: every trial file byte for byte, the arrays of every
  ``.npz``, the ``.json`` summaries and ``optimize.jsonl`` up to their wall-clock fields
  (``created``, ``seconds``), and run.json's trials and stage figures (up to ``seconds`` and
  a redone rollout's ``recorded`` stamp).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from pilco_cli.app import app
from pilco_cli.rundir import RunDir
from tests.cli.conftest import PENDULUM, user_error
from tests.cli.test_run import tiny

#: Keys whose values are wall-clock times or durations, not results.
WALL_CLOCK = {"created", "seconds", "total_seconds", "recorded"}


def cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    assert "Traceback" not in result.output
    return result.stdout


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: 1 random trial, 2 iterations, 1 extra trial of policy 1."""
    path = tmp_path_factory.mktemp("damage") / "ref"
    ok(cli("run", PENDULUM, "--run", path, *tiny()))
    ok(cli("collect", path, "--policy", 1))
    ledger = RunDir.open(path).ledger
    assert [(t.source, t.iteration) for t in ledger.trials] == [
        ("random", None),
        ("policy", 1),
        ("policy", 2),
        ("policy", 1),
    ]
    return path


def truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def delete(path):
    path.unlink()


def strip(value):
    """A JSON value without its wall-clock keys (:data:`WALL_CLOCK`)."""
    if isinstance(value, dict):
        return {k: strip(v) for k, v in value.items() if k not in WALL_CLOCK}
    if isinstance(value, list):
        return [strip(v) for v in value]
    return value


def npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def assert_same_run(run, ref):
    """Artifacts of ``run`` identical to those of ``ref`` (module docstring)."""
    a, b = RunDir.open(run).ledger, RunDir.open(ref).ledger
    assert [strip(t.model_dump()) for t in a.trials] == [strip(t.model_dump()) for t in b.trials]
    for t in b.trials:
        assert (run / t.file).read_bytes() == (ref / t.file).read_bytes(), t.file
    assert a.iterations.keys() == b.iterations.keys()
    for it in b.iterations:
        assert a.iterations[it].figures == b.iterations[it].figures
        for stage, rec in b.iterations[it].stages.items():
            mine = a.iterations[it].stages[stage]
            assert mine.state == rec.state == "done"
            assert strip(mine.figures) == strip(rec.figures), (it, stage)
    for d in sorted(ref.glob("iter-*")):
        names = sorted(p.name for p in d.iterdir())
        assert sorted(p.name for p in (run / d.name).iterdir()) == names
        for name in names:
            mine, theirs = run / d.name / name, d / name
            if name.endswith(".npz"):
                x, y = npz(mine), npz(theirs)
                assert x.keys() == y.keys()
                for k in x:
                    assert np.array_equal(x[k], y[k]), (mine, k)
            elif name.endswith(".jsonl"):
                rows = [strip(json.loads(s)) for s in mine.read_text().splitlines()]
                assert rows == [strip(json.loads(s)) for s in theirs.read_text().splitlines()]
            else:
                assert strip(json.loads(mine.read_text())) == strip(json.loads(theirs.read_text()))
    assert not list(run.rglob("*.tmp")) and not list(run.rglob("*.partial"))


def no_stage_running(run):
    ledger = RunDir.open(run).ledger
    states = [r.state for r in ledger.stages.values()] + [
        r.state for it in ledger.iterations.values() for r in it.stages.values()
    ]
    assert "running" not in states


#: (file, what the repair does) for every kind of artifact of the run.
ARTIFACTS = [
    ("trials/trial-000.mcap", "re-created trials/trial-000.mcap (random trial 0"),
    ("trials/trial-001.mcap", "re-created trials/trial-001.mcap (trial 1 of the policy of"),
    ("trials/trial-003.mcap", "re-created trials/trial-003.mcap (trial 3 of the policy of"),
    ("iter-001/model.npz", "redid the fit of iteration 1"),
    ("iter-002/model.json", "redid the fit of iteration 2"),
    ("iter-001/policy.npz", "redid the optimize of iteration 1"),
    ("iter-002/policy.json", "redid the optimize of iteration 2"),
    ("iter-002/prediction.npz", "redid the optimize of iteration 2"),
    ("iter-001/prediction.json", "redid the optimize of iteration 1"),
    ("iter-001/optimize.jsonl", "redid the optimize of iteration 1"),
    ("iter-002/rollout.npz", "redid the rollout of iteration 2"),
    ("iter-001/rollout.json", "redid the rollout of iteration 1"),
]


@pytest.mark.parametrize("damage", [truncate, delete], ids=["truncated", "deleted"])
@pytest.mark.parametrize(("name", "repaired"), ARTIFACTS, ids=[a[0] for a in ARTIFACTS])
def test_damaged_artifact_is_named_and_repaired_identically(
    reference, tmp_path, name, repaired, damage
):
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    damage(run / name)
    # status names it with its fix
    r = cli("status", run)
    user_error(r, "1 damaged artifact(s)", f"`pilco repair {run}`")
    line = next(s for s in r.stdout.splitlines() if s.startswith("damaged "))
    assert line.startswith(f"damaged {name}: ")
    assert ("missing" if damage is delete else "truncated, corrupted or replaced") in line
    assert f"`pilco repair {run}`" in line and "health 1 problem(s)" in r.stdout
    # run refuses to build on it, and changes nothing
    user_error(cli("run", run), name, f"`pilco repair {run}`")
    no_stage_running(run)
    # repair makes the uninterrupted run's artifacts again
    out = ok(cli("repair", run))
    assert repaired in out and f"{run}: healthy (1 damaged artifact(s) re-created)" in out
    assert "health healthy" in ok(cli("status", run))
    no_stage_running(run)
    assert_same_run(run, reference)
    assert "already finished" in ok(cli("run", run))


def test_damaged_trial_of_an_unfinished_run(reference, tmp_path):
    """A stage that reads a damaged trial names it and the repair; the stage stays pending."""
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    truncate(run / "trials" / "trial-002.mcap")
    user_error(cli("fit", run), "trial-002.mcap", f"`pilco repair {run}` re-creates it")
    no_stage_running(run)
    assert 3 not in RunDir.open(run).ledger.iterations  # fit of iteration 3 not even started
    user_error(cli("run", run, "--iterations", 3), "trials/trial-002.mcap (truncated")
    ok(cli("repair", run))
    assert_same_run(run, reference)


def test_several_damaged_artifacts_are_repaired_in_order(reference, tmp_path):
    """A random trial, a model, a policy and a rollout trial lost together."""
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    for name in ("trials/trial-000.mcap", "iter-001/model.npz", "iter-002/policy.npz"):
        delete(run / name)
    truncate(run / "trials" / "trial-002.mcap")
    r = cli("status", run)
    user_error(r, "4 damaged artifact(s)")
    assert "health 4 problem(s)" in r.stdout
    out = ok(cli("repair", run))
    order = [
        "re-created trials/trial-000.mcap",
        "redid the fit of iteration 1",
        "redid the optimize of iteration 2",
        "re-created trials/trial-002.mcap",  # with the policy just remade
    ]
    assert [out.index(s) for s in order] == sorted(out.index(s) for s in order)
    assert "healthy (4 damaged artifact(s) re-created)" in out
    assert_same_run(run, reference)


@pytest.mark.parametrize(
    ("corrupt", "needle"),
    [
        (lambda text: text[: len(text) // 2], "Invalid JSON: EOF while parsing"),
        (lambda text: "", "Invalid JSON"),
        (lambda text: text.replace('"steps": 10', '"steps": "ten"', 1), "trials[0].steps = "),
    ],
    ids=["truncated", "empty", "bad-field"],
)
def test_corrupt_ledger_is_restored_from_its_last_good_copy(reference, tmp_path, corrupt, needle):
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    ledger = run / "run.json"
    good = ledger.read_text()
    assert (run / "run.json.last-good").read_text() == good
    ledger.write_text(corrupt(good))
    damaged = ledger.read_bytes()
    for args in (("status", run), ("run", run), ("repair", run), ("fit", run)):
        err = user_error(cli(*args), "damaged run ledger: ", needle, f"pilco repair {run} --ledger")
        assert "run.json.last-good (saved " in err
        assert err.index("--ledger") < err.index("--force") and "DELETES all its trials" in err
    out = ok(cli("repair", run, "--ledger"))
    assert "restored" in out and "kept as run.json.damaged" in out
    assert (run / "run.json.damaged").read_bytes() == damaged  # nothing is thrown away
    assert ledger.read_text() == good
    assert "health healthy" in ok(cli("status", run))
    assert_same_run(run, reference)


def test_deleted_ledger_is_restored(reference, tmp_path):
    run = tmp_path / "R"
    shutil.copytree(reference, run)
    (run / "run.json").unlink()
    user_error(cli("status", run), "run.json is missing", f"`pilco repair {run} --ledger`")
    out = ok(cli("repair", run, "--ledger"))
    assert "restored" in out and "damaged" not in out
    assert_same_run(run, reference)
