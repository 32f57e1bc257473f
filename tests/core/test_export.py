"""The numpy-only policy evaluator of core/export.py: maths, exactness, format, validation."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.export import (
    EXPORT_KIND,
    FORMAT_VERSION,
    ExportedPolicy,
    export_dict,
    load_policy_file,
    to_json,
)
from core.policy import LinearPolicy, RBFPolicy
from core.rollout import policy_controller

CARTPOLE = dict(
    state_names=["x", "x_dot", "theta_dot", "theta"],
    angle_indices=[3],
    input_names=["x", "x_dot", "theta_dot", "sin(theta)", "cos(theta)"],
    control_names=["force"],
)
#: Two angles, not at the end, and two controls.
TWO_ANGLES = dict(
    state_names=["a", "phi", "b", "psi"],
    angle_indices=[1, 3],
    input_names=["a", "b", "sin(phi)", "cos(phi)", "sin(psi)", "cos(psi)"],
    control_names=["u0", "u1"],
)


def rbf_policy(rng, D_aug, F, n_b=12):
    centres = rng.normal(size=(n_b, D_aug))
    targets = rng.normal(size=(n_b, F))
    log_ell = rng.normal(scale=0.3, size=D_aug)
    return RBFPolicy(centres, targets, log_ell, sf2=1.3, sn2=0.01)


def rbf_doc(policy, names, u_max):
    params = {
        "centres": policy.centres,
        "targets": policy.targets,
        "log_ell": policy.log_ell,
        "sf2": policy.sf2,
        "sn2": policy.sn2,
        "beta": policy.weights,
    }
    return make_doc("rbf", params, names, u_max)


def make_doc(kind, params, names, u_max, **kw):
    return export_dict(
        kind,
        params,
        **names,
        u_max=u_max,
        dt=0.1,
        source={"run": "R", "iteration": 1},
        pilco_version="test",
        created="2025-01-01T00:00:00+00:00",
        **kw,
    )


def states(rng, n, D):
    """Measured states with angles well beyond ±π and a wide spread."""
    return rng.normal(scale=3.0, size=(n, D))


@pytest.mark.parametrize("names", [CARTPOLE, TWO_ANGLES], ids=["cartpole", "two-angles"])
def test_rbf_evaluator_reproduces_the_rollout_controller_exactly(names):
    rng = np.random.default_rng(0)
    D_aug, F = len(names["input_names"]), len(names["control_names"])
    policy = rbf_policy(rng, D_aug, F)
    u_max = [10.0, 3.5][:F]
    # through the JSON text, as a robot reads it
    exported = ExportedPolicy.from_dict(json.loads(to_json(rbf_doc(policy, names, u_max))))
    controller = policy_controller(policy, np.array(u_max), names["angle_indices"])
    for x in states(rng, 200, len(names["state_names"])):
        u = exported(x)
        assert u.shape == (F,)
        assert np.array_equal(u, np.clip(controller(x), -np.array(u_max), u_max)), x


def test_linear_evaluator_reproduces_the_rollout_controller_exactly():
    rng = np.random.default_rng(1)
    policy = LinearPolicy(rng.normal(size=(2, 6)), rng.normal(size=2))
    doc = make_doc("linear", {"A": policy.A, "b": policy.b}, TWO_ANGLES, [1.0, 2.0])
    exported = ExportedPolicy.from_dict(json.loads(to_json(doc)))
    controller = policy_controller(policy, np.array([1.0, 2.0]), TWO_ANGLES["angle_indices"])
    for x in states(rng, 100, 4):
        assert np.array_equal(exported(x), controller(x))


def test_rbf_evaluator_matches_the_documented_formula():
    """An independent evaluation of the module docstring's maths (loops, no shared code)."""
    rng = np.random.default_rng(2)
    policy = rbf_policy(rng, 6, 2, n_b=7)
    u_max = np.array([2.0, 5.0])
    exported = ExportedPolicy.from_dict(rbf_doc(policy, TWO_ANGLES, u_max))
    C, y_t, ell = policy.centres, policy.targets, np.exp(policy.log_ell)
    K = np.array([[1.3 * np.exp(-0.5 * np.sum(((ci - cj) / ell) ** 2)) for cj in C] for ci in C])
    beta = np.linalg.solve(K + 0.01 * np.eye(7), y_t)
    np.testing.assert_allclose(exported.parameters["beta"], beta, rtol=1e-10, atol=1e-12)
    for x in states(rng, 20, 4):
        a, phi, b, psi = x
        z = np.array([a, b, np.sin(phi), np.cos(phi), np.sin(psi), np.cos(psi)])
        k = np.array([1.3 * np.exp(-0.5 * np.sum(((z - c) / ell) ** 2)) for c in C])
        y = k @ beta
        u = u_max * (9 * np.sin(y) + np.sin(3 * y)) / 8
        np.testing.assert_allclose(exported(x), u, rtol=1e-10, atol=1e-12 * u_max.max())


def test_json_round_trip_is_exact_and_the_output_is_bounded(tmp_path):
    rng = np.random.default_rng(3)
    policy = rbf_policy(rng, 5, 1)
    doc = rbf_doc(policy, CARTPOLE, [10.0])
    path = tmp_path / "policy.json"
    path.write_text(to_json(doc), encoding="utf-8")
    exported = load_policy_file(path)
    for name in ("centres", "targets", "log_ell"):
        assert np.array_equal(exported.parameters[name], getattr(policy, name))
    assert np.array_equal(exported.parameters["beta"], policy.weights)
    assert exported.parameters["sf2"] == policy.sf2 and exported.parameters["sn2"] == policy.sn2
    assert (exported.D, exported.D_aug, exported.F, exported.dt) == (4, 5, 1, 0.1)
    assert exported.state_names == tuple(CARTPOLE["state_names"])
    # big weights saturate the squashing: |u| <= u_max always
    big = ExportedPolicy.from_dict(
        {**doc, "parameters": {**doc["parameters"], "beta": [[1e3]] * 12}}
    )
    u = np.array([big(x) for x in states(rng, 500, 4)])
    assert np.all(np.abs(u) <= 10.0) and np.abs(u).max() > 9.9


def test_bounds_narrower_than_the_squashing_clip_the_output():
    rng = np.random.default_rng(4)
    policy = rbf_policy(rng, 5, 1)
    params = {
        "centres": policy.centres,
        "targets": 30 * policy.targets,  # large outputs
        "log_ell": policy.log_ell,
        "sf2": policy.sf2,
        "sn2": policy.sn2,
        "beta": 30 * policy.weights,
    }
    doc = make_doc("rbf", params, CARTPOLE, [10.0], bounds=([-2.0], [3.0]))
    exported = ExportedPolicy.from_dict(doc)
    u = np.array([exported(x) for x in states(rng, 300, 4)])
    assert u.min() == -2.0 and u.max() == 3.0


def test_state_errors():
    doc = make_doc("linear", {"A": np.ones((1, 5)), "b": [0.0]}, CARTPOLE, [1.0])
    exported = ExportedPolicy.from_dict(doc)
    with pytest.raises(ValueError, match=r"shape \(5,\), expected \(4,\)"):
        exported(np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        exported(np.array([0.0, np.nan, 0.0, 0.0]))


def _valid_doc():
    rng = np.random.default_rng(5)
    return rbf_doc(rbf_policy(rng, 5, 1, n_b=3), CARTPOLE, [10.0])


def _set(doc, path, value):
    *head, last = path.split(".")
    d = doc
    for key in head:
        d = d[key]
    if value is _DELETE:
        del d[last]
    else:
        d[last] = value


_DELETE = object()


@pytest.mark.parametrize(
    "path, value, needle",
    [
        ("kind", "pilco.policy", "kind is 'pilco.policy'"),
        ("format_version", FORMAT_VERSION + 1, "newer pilco"),
        ("format_version", "1", "format_version '1' is not an integer"),
        ("policy_kind", "mlp", "policy_kind 'mlp'"),
        ("parameters", _DELETE, "field parameters is missing"),
        ("parameters.beta", _DELETE, "field parameters.beta is missing"),
        ("parameters.beta", [[1.0], [2.0]], "parameters.beta has shape (2, 1)"),
        ("parameters.centres", [[0.0] * 5, [0.0] * 4, [0.0] * 5], "parameters.centres is ragged"),
        ("parameters.log_ell", [0.0, 0.0, 0.0, 0.0, "1"], "parameters.log_ell holds '1'"),
        ("parameters.log_ell", [0.0, 0.0, 0.0, 0.0, True], "parameters.log_ell holds True"),
        ("parameters.log_ell", [0.0, 0.0, 0.0, 0.0, float("nan")], "log_ell has non-finite"),
        ("parameters.log_ell", 0.5, "parameters.log_ell must be a 1-dimensional array"),
        ("parameters.log_ell", [0.0] * 4, "parameters.log_ell has shape (4,)"),
        ("parameters.sf2", 0.0, "parameters.sf2 must be positive"),
        ("parameters.sn2", -1.0, "parameters.sn2 must not be negative"),
        ("parameters.A", [[1.0]], "unexpected field(s) ['A']"),
        ("input.angle_indices", [4], "input.angle_indices must be distinct integers in [0, 4)"),
        ("input.angle_indices", [3, 3], "input.angle_indices must be distinct"),
        ("input.input_names", ["x"], "input.input_names has 1 names, expected D_aug = 5"),
        ("input.state_names", ["x", "x", "y", "z"], "input.state_names has duplicate names"),
        ("control_names", [], "control_names must be a non-empty list"),
        ("squashing.kind", "tanh", "squashing.kind is 'tanh'"),
        ("squashing.u_max", [0.0], "squashing.u_max must be 1 positive numbers"),
        ("bounds.u_min", [10.0], "bounds.u_min and bounds.u_max"),
        ("bounds", _DELETE, "field bounds is missing"),
        ("dt", -0.1, "dt must be a positive number"),
        ("source", "R", "source must be an object"),
        ("created", 5, "created must be a string"),
    ],
)
def test_validation_names_the_field(path, value, needle):
    doc = copy.deepcopy(_valid_doc())
    ExportedPolicy.from_dict(doc)  # valid before the change
    _set(doc, path, value)
    with pytest.raises(ValueError) as e:
        ExportedPolicy.from_dict(doc)
    assert needle in str(e.value), str(e.value)


def test_load_policy_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json", encoding="utf-8")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        load_policy_file(bad)
    doc = _valid_doc()
    doc["format_version"] = 7
    other = tmp_path / "v7.json"
    other.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(ValueError, match=r"v7.json: .*format_version 7 \(written by a newer"):
        load_policy_file(other)


def run_alone(tmp_path, doc, lines):
    """Copy core/export.py alone into ``tmp_path`` with ``doc`` as policy.json and run
    ``lines`` (Python, ``p`` the loaded policy, each printing one JSON value) in a fresh
    isolated interpreter; return the printed values and the modules of scipy, core or
    pilco_cli that it imported."""
    src = Path(__file__).resolve().parents[2] / "core" / "export.py"
    (tmp_path / "export.py").write_text(src.read_text(encoding="utf-8"), encoding="utf-8")
    (tmp_path / "policy.json").write_text(to_json(doc), encoding="utf-8")
    script = "\n".join(
        [
            "import sys, json",
            "sys.path.insert(0, '.')",
            "from export import load_policy_file",
            "p = load_policy_file('policy.json')",
            *lines,
            "bad = [m for m in sys.modules if m.split('.')[0] in ('scipy', 'core', 'pilco_cli')]",
            "print(json.dumps(bad))",
        ]
    )
    out = subprocess.run(
        [sys.executable, "-I", "-c", script],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    values = [json.loads(line) for line in out]
    return values[:-1], values[-1]


def test_the_file_runs_alone_with_numpy(tmp_path):
    """core/export.py copied alone into a directory runs without scipy, core or pilco_cli."""
    doc = _valid_doc()
    x = [0.1, -0.2, 0.3, 2.0]
    (u,), bad = run_alone(tmp_path, doc, [f"print(json.dumps(p({x}).tolist()))"])
    assert bad == []
    assert u == ExportedPolicy.from_dict(doc)(np.array(x)).tolist()
    assert doc["kind"] == EXPORT_KIND
