"""Trial MCAP files: round trip, refusal of NaN, damaged and foreign files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from pilco_cli.errors import UserError
from pilco_cli.trials import TOPIC, TrialInfo, read_trial, write_trial

INFO = TrialInfo(
    scenario="cartpole",
    dt=0.1,
    seed=3,
    source="random",
    state_names=("x", "x_dot", "theta_dot", "theta"),
    control_names=("force",),
    u_max=(10.0,),
)


def random_trial(rng, T=25):
    return rng.normal(size=(T + 1, 4)), rng.uniform(-10, 10, size=(T, 1))


@pytest.fixture
def trial_file(tmp_path):
    states, controls = random_trial(np.random.default_rng(0))
    path = tmp_path / "trial-000.mcap"
    write_trial(path, states, controls, INFO)
    return path, states, controls


def test_round_trip_is_exact(trial_file):
    path, states, controls = trial_file
    tr = read_trial(path)
    assert np.array_equal(tr.states, states) and np.array_equal(tr.controls, controls)
    assert tr.t == pytest.approx(0.1 * np.arange(26), abs=1e-12)
    assert tr.steps == 25 and tr.info == INFO
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left


def test_policy_source_and_custom_times(tmp_path):
    info = TrialInfo(**{**INFO.__dict__, "source": "policy", "iteration": 4})
    states, controls = random_trial(np.random.default_rng(1), T=3)
    t = np.array([0.0, 0.1, 0.2, 0.31])
    write_trial(tmp_path / "p.mcap", states, controls, info, t=t)
    tr = read_trial(tmp_path / "p.mcap")
    assert tr.info.iteration == 4 and tr.info.source == "policy"
    assert np.array_equal(tr.t, t)


def test_plain_mcap_reader_sees_schema_names_and_small_chunks(trial_file):
    path, states, controls = trial_file
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(summary.chunk_indexes) > 1  # small chunks: a crash loses little
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        assert ch.topic == TOPIC and ch.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        s = json.loads(schema.data)
        titles = [item["title"] for item in s["properties"]["state"]["prefixItems"]]
        assert titles == list(INFO.state_names)
        assert json.loads(ch.metadata["control_names"]) == ["force"]
    assert "control" not in msgs[-1][1] and all("control" in m for _, m in msgs[:-1])
    assert np.array_equal([m["state"] for _, m in msgs], states)
    p = meta["pilco"]
    assert (p["scenario"], p["dt"], p["seed"], p["source"]) == ("cartpole", "0.1", "3", "random")
    assert p["pilco_version"] and json.loads(p["state_names"]) == list(INFO.state_names)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_is_refused_and_nothing_written(tmp_path, bad):
    states, controls = random_trial(np.random.default_rng(2))
    states[7, 3] = bad
    with pytest.raises(UserError, match=r"states\[7\] has a non-finite theta"):
        write_trial(tmp_path / "t.mcap", states, controls, INFO)
    states[7, 3] = 0.0
    controls[2, 0] = bad
    with pytest.raises(UserError, match=r"controls\[2\] has a non-finite force"):
        write_trial(tmp_path / "t.mcap", states, controls, INFO)
    assert list(tmp_path.iterdir()) == []


def test_wrong_shapes_are_a_bug(tmp_path):
    states, controls = random_trial(np.random.default_rng(3))
    with pytest.raises(ValueError, match="expected states"):
        write_trial(tmp_path / "t.mcap", states[:-1], controls, INFO)


def test_truncated_file_gives_one_paragraph_naming_it(trial_file, tmp_path):
    path, _, _ = trial_file
    data = path.read_bytes()
    for n in (0, 7, 40, len(data) // 2, len(data) - 30, len(data) - 1):
        cut = tmp_path / f"cut-{n}.mcap"
        cut.write_bytes(data[:n])
        with pytest.raises(UserError) as e:
            read_trial(cut)
        msg = str(e.value)
        assert str(cut) in msg and "truncated or corrupt" in msg and "\n" not in msg


def test_corrupt_bytes(trial_file, tmp_path):
    path, _, _ = trial_file
    data = bytearray(path.read_bytes())
    data[len(data) // 3 : len(data) // 3 + 64] = b"\xff" * 64
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(UserError, match="bad.mcap"):
        read_trial(bad)


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="not found"):
        read_trial(tmp_path / "none.mcap")


def foreign_file(path, *, schema_name="other.Schema", metadata=True, messages=None):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema_name, "jsonschema", b"{}")
        cid = w.register_channel(TOPIC, "json", sid)
        for k, m in enumerate(messages or [{"t": 0.0, "state": [0.0]}]):
            w.add_message(cid, log_time=k, publish_time=k, data=json.dumps(m).encode(), sequence=k)
        if metadata:
            w.add_metadata(
                "pilco",
                {
                    "format_version": "1",
                    "scenario": "s",
                    "dt": "0.1",
                    "seed": "0",
                    "source": "imported",
                    "iteration": "",
                    "pilco_version": "x",
                    "state_names": '["a"]',
                    "control_names": '["u"]',
                    "u_max": "[1.0]",
                    "steps": "1",
                },
            )
        w.finish()


def test_other_schemas_are_refused(tmp_path):
    p = tmp_path / "other.mcap"
    foreign_file(p, metadata=False)
    with pytest.raises(UserError, match="other.mcap is not a valid pilco trial: no 'pilco'"):
        read_trial(p)
    foreign_file(p)
    with pytest.raises(UserError, match="schema 'other.Schema'"):
        read_trial(p)
    ok = [{"t": 0.0, "state": [0.0], "control": [1.0]}, {"t": 0.1, "state": [0.1]}]
    foreign_file(p, schema_name="pilco.TrialStep", messages=ok)
    assert read_trial(p).states.shape == (2, 1)
    for bad, needle in [
        ([ok[0], {"t": 0.1, "state": [0.1], "control": [1.0]}], "message 1 has a control"),
        ([ok[0], {"t": 0.1, "state": [0.1, 2.0]}], "'state' must be a list of 1 numbers"),
        ([ok[0], {"t": 0.0, "state": [0.1]}], "not increasing"),
        ([ok[0]], "1 step messages"),
    ]:
        foreign_file(p, schema_name="pilco.TrialStep", messages=bad)
        with pytest.raises(UserError, match=needle):
            read_trial(p)
