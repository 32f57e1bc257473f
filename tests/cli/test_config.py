"""Config schema, loading, --set overrides, error messages and the TOML snapshot writer."""

from __future__ import annotations

import math
import tomllib

import pytest

from pilco_cli.config import (
    Config,
    apply_overrides,
    config_hash,
    config_values_hash,
    load_config,
    parse_override,
    to_toml,
)
from pilco_cli.errors import UserError
from tests.cli.conftest import CARTPOLE, PENDULUM

SYSTEM = """
[system]
name = "cartpole"
dt = 0.1
horizon = 2.5
init_mean = [0, 0, 0, 0]
init_std = [0.1, 0.1, 0.1, 0.1]
"""


def error_of(write, text: str, overrides=()) -> str:
    path = write("bad.toml", text)
    with pytest.raises(UserError) as e:
        load_config(path, overrides)
    msg = str(e.value)
    assert str(path) in msg or "--set" in msg
    return msg


def test_published_cartpole_settings():
    c = load_config(CARTPOLE)
    s = c.system
    assert (s.kind, s.name, s.dt, s.horizon, s.steps) == ("mujoco", "cartpole", 0.1, 4.0, 40)
    assert s.init_mean == [0.0] * 4 and s.init_std == [0.1] * 4 and s.noise_std == 0.01
    assert c.policy.kind == "rbf" and c.policy.n_basis == 50
    assert c.policy.init_log_lengthscales == pytest.approx(
        [math.log(v) for v in (1, 1, 1, 0.7, 0.7)], rel=0, abs=1e-15
    )
    assert (c.cost.kind, c.cost.form, c.cost.width, c.cost.length) == (
        "saturating",
        "cartpole_tip",
        0.25,
        0.5,
    )
    assert c.cost.exploration == 0.0
    assert (c.loop.initial_random_trials, c.loop.iterations) == (1, 15)
    assert (c.loop.success.window_s, c.loop.success.threshold) == (1.0, 0.2)
    assert (c.model.restarts, c.model.max_iter, c.model.snr_max) == (2, 300, 500.0)
    assert (c.optimizer.method, c.optimizer.max_iter) == ("L-BFGS-B", 150)


def test_published_pendulum_settings():
    c = load_config(PENDULUM)
    s = c.system
    assert (s.name, s.dt, s.horizon, s.steps) == ("pendulum", 0.1, 4.0, 40)
    assert s.init_std == [0.1, 0.1] and s.noise_std == 0.01
    assert (c.cost.form, c.cost.width, c.cost.length) == ("pendulum_tip", 0.5, 1.0)
    assert len(c.policy.init_log_lengthscales) == 3


def test_every_config_value_is_commented():
    for path in (CARTPOLE, PENDULUM):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if "=" in line and not line.lstrip().startswith("#"):
                assert "#" in line or lines[i - 1].startswith("#"), (path, line)


@pytest.mark.parametrize("path", [CARTPOLE, PENDULUM])
def test_snapshot_round_trip_keeps_the_hash(path, tmp_path):
    c = load_config(path)
    text = to_toml(c, header="a header\nsecond line")
    assert text.startswith("# a header\n# second line\n")
    snap = tmp_path / "config.toml"
    snap.write_text(text)
    c2 = load_config(snap)
    assert c2 == c and config_hash(c2) == config_hash(c)
    # every key written is documented in a comment line just above it
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.startswith(("#", "[")):
            assert lines[i - 1].startswith("#"), line


def test_hash_depends_on_values_not_on_spelling_of_defaults(write):
    a = load_config(write("a.toml", SYSTEM))
    b = load_config(write("b.toml", SYSTEM + "\n[model]\nrestarts = 2\n"))
    c = load_config(write("c.toml", SYSTEM + "\n[model]\nrestarts = 3\n"))
    assert config_hash(a) == config_hash(b) != config_hash(c)
    assert len(config_hash(a)) == 64


def test_a_key_added_with_its_default_leaves_older_hashes_alone(write):
    """A run made before a key existed keeps its hash when a later schema adds that key with
    a default (simulated by a Config grown by one key); a non-default value changes it."""
    from pydantic import create_model

    cfg = load_config(write("a.toml", SYSTEM))
    grown = create_model("Config", __base__=Config, added_later=(int, 0))
    assert config_hash(grown(**cfg.model_dump())) == config_hash(cfg)
    assert config_hash(grown(**cfg.model_dump(), added_later=1)) != config_hash(cfg)


def _other_defaults(**model_defaults):
    """A Config whose [model] section has other defaults (a later pilco, simulated)."""
    from pydantic import create_model

    from pilco_cli.config import ModelConfig

    fields = {k: (type(v), v) for k, v in model_defaults.items()}
    model = create_model("ModelConfig", __base__=ModelConfig, **fields)
    return create_model("Config", __base__=Config, model=(model, model()))


def test_values_hash_of_a_snapshot_ignores_changed_defaults(write, tmp_path):
    """A full snapshot read by a pilco whose default of model.restarts changed from 2 to 3:
    config_hash changes (the file's 2 is now not the default), config_values_hash does not;
    an edited value changes both; a key added later (absent from the file) changes neither."""
    from pydantic import create_model

    path = tmp_path / "snap.toml"
    path.write_text(to_toml(load_config(write("a.toml", SYSTEM))))
    cfg = load_config(path)
    later = _other_defaults(restarts=3).model_validate(tomllib.loads(path.read_text()))
    assert later.model.restarts == 2 == cfg.model.restarts
    assert config_hash(later) != config_hash(cfg)
    assert config_values_hash(later) == config_values_hash(cfg)
    grown = create_model("Config", __base__=Config, added_later=(int, 0))
    data = tomllib.loads(path.read_text())
    assert config_values_hash(grown.model_validate(data)) == config_values_hash(cfg)
    edited = load_config(path, ["model.restarts=3"])
    assert config_values_hash(edited) != config_values_hash(cfg)
    assert config_hash(edited) != config_hash(cfg)


def test_misspelled_key_names_file_key_and_suggestion(write):
    msg = error_of(write, SYSTEM + "\n[model]\nrestrats = 3\n")
    assert "model.restrats" in msg and "did you mean model.restarts?" in msg
    assert "propagation" in msg  # the allowed keys are listed
    assert "\n" not in msg


def test_misspelled_section_and_nested_key(write):
    assert "did you mean model?" in error_of(write, SYSTEM + "\n[modle]\nrestarts = 3\n")
    msg = error_of(write, SYSTEM + "\n[loop.success]\nwindow = 1.0\n")
    assert "loop.success.window" in msg and "did you mean loop.success.window_s?" in msg


@pytest.mark.parametrize(
    "extra, needles",
    [
        ('[model]\nrestarts = "3"', ["model.restarts", '"3"', "valid integer"]),
        ("[model]\nrestarts = 1.5", ["model.restarts", "1.5", "valid integer"]),
        ("[model]\nrestarts = -1", ["model.restarts", "-1", "greater than or equal to 0"]),
        ('[model]\npropagation = "exact"', ["model.propagation", '"exact"', "'moment_matching'"]),
        (
            '[optimizer]\nmethod = "BFGS"',
            ["optimizer.method", "'L-BFGS-B', 'CG', 'minimize-CG', 'minimize-BFGS' or 'Adam'"],
        ),
        ("[policy]\nn_basis = 0", ["policy.n_basis", "greater than or equal to 1"]),
        ("[loop]\nsuccess = 3", ["loop.success", "must be a table"]),
        ('[policy]\ninit_log_lengthscales = [0, "a"]', ["policy.init_log_lengthscales[1]"]),
        ('[cost]\nform = "state"', ["cost.form = 'state' needs cost.target"]),
        ('[cost]\nform = "pendulum_tip"', ["needs cost.length"]),
        ("[cost]\nlength = 0.5\nwidth = 0", ["cost.width", "greater than 0"]),
        ('[model]\ntargets = ["x", "x"]', ["model.targets", "distinct"]),
    ],
)
def test_bad_values_name_key_value_and_allowed(write, extra, needles):
    msg = error_of(write, SYSTEM + "\n" + extra + "\n")
    for needle in needles:
        assert needle in msg, (needle, msg)


@pytest.mark.parametrize(
    "change, needles",
    [
        (
            ("init_std = [0.1, 0.1, 0.1, 0.1]", "init_std = [0.1]"),
            ["system.init_std has 1 entries", "init_mean has 4"],
        ),
        (("horizon = 2.5", "horizon = 2.55"), ["not a whole number of steps"]),
        (
            ('name = "cartpole"', 'name = "acrobot"'),
            ["system.name", "'cartpole', 'pendulum', 'double_pendulum'"],
        ),
        (('name = "cartpole"', 'kind = "python"'), ["needs system.entry"]),
        (("dt = 0.1", "dt = nan"), ["system.dt", "finite"]),
        (("dt = 0.1", ""), ["required key system.dt is missing", "control period"]),
        (
            ("init_std = [0.1, 0.1, 0.1, 0.1]", "init_std = [0.1, 0.1, -0.1, 0.1]"),
            ["system.init_std[2]"],
        ),
    ],
)
def test_bad_system_section(write, change, needles):
    msg = error_of(write, SYSTEM.replace(*change))
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_noise_std_number_or_list(write):
    assert load_config(write("a.toml", SYSTEM + "noise_std = 0\n")).system.noise_std == 0.0
    c = load_config(write("b.toml", SYSTEM + "noise_std = [0.1, 0, 0, 0.2]\n"))
    assert c.system.noise_std == [0.1, 0.0, 0.0, 0.2]
    for bad in ("-0.1", "[0.1, 0.1]", '"a"', "true"):
        msg = error_of(write, SYSTEM + f"noise_std = {bad}\n")
        assert "system.noise_std" in msg


def test_several_problems_in_one_message(write):
    msg = error_of(write, SYSTEM + '\n[model]\nrestrats = 3\npropagation = "x"\n')
    assert msg.startswith("invalid configuration (2 problems):")
    assert "model.restrats" in msg and "model.propagation" in msg


def test_file_and_toml_errors(tmp_path, write):
    with pytest.raises(UserError, match="not found"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(UserError, match=r"bad\.toml: not valid TOML"):
        load_config(write("bad.toml", "[system\n"))


def test_parse_override_values():
    assert parse_override("model.restarts=3") == (("model", "restarts"), 3)
    assert parse_override("system.dt=0.05") == (("system", "dt"), 0.05)
    assert parse_override("system.init_mean=[0, 0.5]") == (("system", "init_mean"), [0, 0.5])
    assert parse_override("system.name=pendulum") == (("system", "name"), "pendulum")
    assert parse_override('system.name="pendulum"') == (("system", "name"), "pendulum")
    assert parse_override("loop.success.window_s=2.0") == (("loop", "success", "window_s"), 2.0)
    assert parse_override("x.flag=true") == (("x", "flag"), True)
    for bad in ("model.restarts", "restarts=3", "model..x=1", "=3", "model.re starts=1"):
        with pytest.raises(UserError, match="expected section.key=value"):
            parse_override(bad)


def test_override_into_a_value_is_refused():
    with pytest.raises(UserError, match="system.dt is a value, not a section"):
        apply_overrides({"system": {"dt": 0.1}}, ["system.dt.x=1"])


def test_overrides_are_validated_and_named(write):
    path = write("ok.toml", SYSTEM)
    c = load_config(path, ["model.restarts=4", "loop.success.window_s=0.5", "run.seed=7"])
    assert (c.model.restarts, c.loop.success.window_s, c.run.seed) == (4, 0.5, 7)
    with pytest.raises(UserError) as e:
        load_config(path, ["model.restrats=4"])
    msg = str(e.value)
    assert msg.startswith("--set model.restrats=4: unknown key model.restrats")
    assert "did you mean model.restarts?" in msg
    with pytest.raises(UserError, match=r"--set model.restarts=lots: model.restarts = \"lots\""):
        load_config(path, ["model.restarts=lots"])


def test_config_is_frozen_and_strict():
    c = Config.model_validate(tomllib.loads(CARTPOLE.read_text()))
    with pytest.raises(Exception):  # noqa: B017 - pydantic's frozen-instance error
        c.model.restarts = 5


def test_an_unknown_section_made_by_set_blames_the_set_item(write):
    path = write("ok.toml", SYSTEM)
    with pytest.raises(UserError) as e:
        load_config(path, ["nosuch.key=1"])
    msg = str(e.value)
    assert msg.startswith("--set nosuch.key=1: unknown key nosuch"), msg
    assert str(path) not in msg
    # an unknown section of the file itself is still the file's
    bad = write("bad.toml", SYSTEM + "\n[nosuch]\nkey = 1\n")
    with pytest.raises(UserError, match=rf"^{bad}: unknown key nosuch"):
        load_config(bad, ["model.restarts=1"])


# ----------------------------------------------------------------------------- size bounds


@pytest.mark.parametrize(
    "item, needles",
    [
        # the examples: accepted before, then 5 GB or a MemoryError traceback
        ("policy.n_basis=15000", ["policy.n_basis = 15000", "less than or equal to 2000"]),
        ("policy.n_basis=100000", ["policy.n_basis = 100000", "less than or equal to 2000"]),
        ("system.horizon=1e9", ["system.horizon = 1000000000.0", "limit of 5000 steps", "500 s"]),
        ("system.horizon=500.1", ["system.horizon = 500.1", "5001 steps", "limit of 5000"]),
        ("model.restarts=51", ["model.restarts = 51", "less than or equal to 50"]),
        ("model.max_iter=10001", ["model.max_iter = 10001", "less than or equal to 10000"]),
        ("optimizer.max_iter=10001", ["optimizer.max_iter", "less than or equal to 10000"]),
        ("optimizer.max_evals=300001", ["optimizer.max_evals", "less than or equal to 300000"]),
        ("optimizer.restarts=1000", ["optimizer.restarts = 1000", "less than or equal to 50"]),
        ("loop.initial_random_trials=101", ["loop.initial_random_trials", "or equal to 100"]),
        ("loop.iterations=501", ["loop.iterations = 501", "less than or equal to 500"]),
    ],
)
def test_size_like_keys_are_bounded_naming_key_and_limit(write, item, needles):
    msg = error_of(write, SYSTEM, [item])
    assert msg.startswith(f"--set {item}: ")
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_the_bounds_themselves_are_allowed(write):
    items = [
        "policy.n_basis=2000",
        "system.horizon=500.0",
        "model.restarts=50",
        "optimizer.max_evals=300000",
        "loop.iterations=500",
    ]
    config = load_config(write("ok.toml", SYSTEM), items)
    assert config.policy.n_basis == 2000 and config.system.steps == 5000


def test_cli_refuses_a_bound_with_exit_2_and_no_run(cli, tmp_path):
    from tests.cli.conftest import user_error

    for item in ("policy.n_basis=100000", "system.horizon=1e9"):
        run = tmp_path / "R"
        err = user_error(cli("run", CARTPOLE, "--run", run, "--set", item), f"--set {item}")
        assert len(err.strip().splitlines()) == 1
        assert not run.exists()
