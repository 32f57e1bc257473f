"""The online guard's step (core/export.py) and the exported guard (format version 2).

Both guards step with ``core.export.one_step_risk``: its closed-form trig moments are checked
against the trig block through the chain (``core.chain.append`` of ``core.trig.TrigBlock``)
and its erfc-based box risk against ``core.safety.BoxConstraints`` (scipy's ``log_ndtr``),
relatively, in the far tails too; the guard's probability itself against Monte Carlo is in
tests/core/test_safety.py. The exported guard, read back from the file's JSON text, gives the
host guard's probabilities and decisions, and its guarded controller hands over to the backup
as ``core.rollout.run_safe_trial`` does.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from core.dataset import InputMap
from core.export import (
    ExportedPolicy,
    GuardedController,
    guard_dict,
    load_policy_file,
    packed_array,
    to_json,
)
from core.gp import GP
from core.safety import BoxConstraints, OnlineGuard
from core.sparse import SparseGP
from tests.core.test_export import CARTPOLE, TWO_ANGLES, rbf_doc, rbf_policy, run_alone

U_MAX = {1: [10.0], 2: [3.0, 2.0]}


def _model(rng, names, kind):
    """A GP of the names' sizes on random data (inputs [augmented state, u], E = D)."""
    D, F = len(names["state_names"]), len(names["control_names"])
    D_in = len(names["input_names"]) + F
    n = 60
    X = rng.normal(size=(n, D_in))
    Y = 0.3 * np.tanh(X[:, :D] + X[:, -1:]) + 0.01 * rng.normal(size=(n, D))
    hyp = dict(
        log_ell=np.log(1.0 + rng.uniform(size=(D, D_in))),
        log_sf=np.log(np.full(D, 0.4)),
        log_sn=np.log(np.full(D, 0.05)),
    )
    if kind == "sparse":
        return SparseGP(X, Y, X[::3], **hyp)
    return GP(X, Y, **hyp)


def _box(names):
    """A two-sided box on the first state, a one-sided one on -0.6 cos of the last angle and
    one on the first angle mixed with its sine and cosine (so that every entry of the
    extended state's covariance counts: the angle's variance, sin and cos, their
    covariance and theirs with the angle)."""
    D = len(names["state_names"])
    N = D + 2 * len(names["angle_indices"])
    i = names["angle_indices"][0]
    A = np.zeros((3, N))
    A[0, 0] = 1.0
    A[1, N - 1] = -0.6
    A[2, [i, D, D + 1]] = [1.0, 0.5, -0.3]
    return BoxConstraints(A, [-0.8, -np.inf, -2.5], [0.8, 0.3, 2.5], ("first", "tip_y", "mix"))


def _guards(names, kind, lookahead=1, terms=((0, 2.0), (1, 0.5)), threshold=0.05, box=None):
    """The host guard and the exported policy with its guard, from the same model and box."""
    rng = np.random.default_rng(3)
    D, F = len(names["state_names"]), len(names["control_names"])
    gp = _model(rng, names, kind)
    box = _box(names) if box is None else box
    policy = rbf_policy(rng, len(names["input_names"]), F)
    u_max = np.array(U_MAX[F])

    def backup(x):
        return np.full(F, -sum(g * x[i] for i, g in terms), dtype=float)

    host = OnlineGuard(
        gp,
        InputMap(D, F, tuple(names["angle_indices"])),
        box,
        threshold,
        lookahead=lookahead,
        backup=backup,
        u_max=u_max,
    )
    guard = guard_dict(
        gp,
        box,
        threshold=threshold,
        lookahead=lookahead,
        backup_terms=[(names["state_names"][i], g) for i, g in terms],
    )
    doc = rbf_doc(policy, names, u_max.tolist()) | {"format_version": 2, "guard": guard}
    # through the JSON text, as the robot's computer reads it
    exported = ExportedPolicy.from_dict(json.loads(to_json(doc)))
    return host, exported, backup, doc


@pytest.mark.parametrize("angles", [(3,), (1, 3), (0, 2, 4)])
def test_extended_moments_are_the_trig_blocks_at_a_diagonal_covariance(angles):
    from core.chain import Joint, append
    from core.export import extended_moments
    from core.trig import TrigBlock

    rng = np.random.default_rng(9)
    D = 5
    for _ in range(20):
        m = rng.normal(scale=2.0, size=D)
        var = rng.uniform(1e-6, 2.0, size=D)
        m_e, s_e = extended_moments(m, var, angles)
        joint, _ = append(Joint.start(m, np.diag(var)), TrigBlock(), np.array(angles))
        assert np.allclose(m_e, joint.m, rtol=1e-12, atol=1e-14)
        assert np.allclose(s_e, joint.s, rtol=1e-11, atol=1e-14)


def test_box_risk_is_the_box_constraints_one_in_the_far_tails_too():
    from core.export import box_risk

    rng = np.random.default_rng(10)
    N = 6
    for shift in (0.0, 3.0, 12.0, 30.0):
        for _ in range(10):
            m = rng.normal(size=N)
            L = rng.normal(scale=0.3, size=(N, N))
            s = L @ L.T + 1e-3 * np.eye(N)
            A = rng.normal(size=(3, N))
            mu = A @ m
            sd = np.sqrt(np.einsum("ki,ij,kj->k", A, s, A))
            low = mu - sd * (shift + rng.uniform(0.5, 2.0, size=3))
            high = mu + sd * (shift + rng.uniform(0.5, 2.0, size=3))
            low[0] = -np.inf  # one-sided
            box = BoxConstraints(A, low, high)
            p_ref = -np.expm1(box(m, s).log_p)
            p = box_risk(A, low, high, m, s)
            assert p > 0 and abs(p - p_ref) <= 1e-9 * p_ref, (shift, p, p_ref)
    # a box beside the mean: nearly certain violation, and a zero-variance indicator
    A = np.eye(2)
    assert box_risk(A, np.array([5.0, -1]), np.array([6.0, 1]), np.zeros(2), np.eye(2)) > 0.99
    s0 = np.diag([0.0, 1.0])
    assert box_risk(A, np.array([-1.0, -np.inf]), np.array([1.0, np.inf]), np.zeros(2), s0) == 0
    assert box_risk(A, np.array([1.0, -np.inf]), np.array([2.0, np.inf]), np.zeros(2), s0) == 1


@pytest.mark.parametrize("kind", ["full", "sparse"])
@pytest.mark.parametrize("names", [CARTPOLE, TWO_ANGLES], ids=["cartpole", "two-angles"])
@pytest.mark.parametrize("lookahead", [1, 3])
def test_violation_probability_matches_the_host_guard(names, kind, lookahead):
    host, exported, _, _ = _guards(names, kind, lookahead)
    guard = exported.guard
    rng = np.random.default_rng(4)
    D, F = len(names["state_names"]), len(names["control_names"])
    ps = []
    for _ in range(150):
        x = rng.normal(scale=0.6, size=D)
        u = rng.uniform(-1, 1, size=F) * np.array(U_MAX[F])
        p_host = host.violation_probability(x, u)
        p = guard.violation_probability(x, u)
        assert abs(p - p_host) <= 1e-12 + 1e-9 * p_host, (x, u, p, p_host)
        assert guard.unsafe(x, u) == (p > guard.threshold, p)
        ps.append(p_host)
    ps = np.array(ps)
    # the comparison covered small, middling and large risks
    assert ps.min() < 0.02 and ps.max() > 0.5 and np.any((ps > 0.01) & (ps < 0.5))


def test_the_point_prediction_is_the_host_guards_bit_for_bit():
    for kind in ("full", "sparse"):
        host, exported, _, _ = _guards(CARTPOLE, kind)
        rng = np.random.default_rng(5)
        for q in rng.normal(size=(20, host.gp.D)):
            for a, b in zip(exported.guard._point(q), host._point(q), strict=True):
                assert np.array_equal(a, b)


def test_far_boxes_keep_the_digits_of_tiny_risks():
    """A box many standard deviations from the predicted state: relative agreement, no 0."""
    D = 4
    A = np.zeros((1, D + 2))
    A[0, 0] = 1.0
    for width, lo, hi in ((1.0, -1.0, 1.0), (2.0, -2.0, 2.0), (0.0, 3.0, 4.0)):
        box = BoxConstraints(A, [lo], [hi], ("x",))
        host, exported, _, _ = _guards(CARTPOLE, "full", box=box)
        x, u = np.zeros(D), np.zeros(1)
        p_host = host.violation_probability(x, u)
        p = exported.guard.violation_probability(x, u)
        assert np.isfinite(p) and p > 0
        assert abs(p - p_host) <= 1e-9 * p_host, (width, p, p_host)
    assert p_host > 1 - 1e-12  # the last box lies beyond the state: certain violation


def test_repr_names_the_guard():
    _, exported, _, doc = _guards(CARTPOLE, "full", lookahead=3)
    assert repr(exported).endswith("dt=0.1, guard=(n=60, threshold=0.05, lookahead=3))")
    plain = ExportedPolicy.from_dict(
        {k: v for k, v in doc.items() if k != "guard"} | {"format_version": 1}
    )
    assert "guard" not in repr(plain)


def test_backup_law_is_the_hosts_and_clipped():
    host, exported, backup, _ = _guards(TWO_ANGLES, "full")
    rng = np.random.default_rng(6)
    u_max = np.array(U_MAX[2])
    for x in rng.normal(scale=2.0, size=(50, 4)):
        assert np.array_equal(exported.guard.backup(x), np.clip(backup(x), -u_max, u_max))
    zero = _guards(CARTPOLE, "full", terms=())[1]
    assert zero.guard.backup_kind == "zero"
    assert np.array_equal(zero.guard.backup(np.ones(4)), np.zeros(1))


def test_guarded_controller_hands_the_rest_of_the_trial_to_the_backup():
    """As core.rollout.run_safe_trial: the policy's control until the guard objects, then the
    backup at every step; reset starts the next trial with the policy."""
    host, exported, backup, _ = _guards(CARTPOLE, "full", threshold=0.05)
    rng = np.random.default_rng(7)
    xs = rng.normal(scale=0.6, size=(40, 4))
    ctrl = exported.guarded()
    assert isinstance(ctrl, GuardedController) and ctrl.takeover is None
    out = [ctrl(x) for x in xs]
    # the host's decisions on the same states
    first = next(
        t for t, x in enumerate(xs) if host.unsafe(x, exported(x))[0]
    )  # the data make one happen
    assert ctrl.takeover[0] == first
    assert abs(ctrl.takeover[1] - host.unsafe(xs[first], exported(xs[first]))[1]) < 1e-12
    for t, (x, u) in enumerate(zip(xs, out, strict=True)):
        want = exported(x) if t < first else np.clip(backup(x), -10.0, 10.0)
        assert np.array_equal(u, want), t
    ctrl.reset()
    assert ctrl.takeover is None and np.array_equal(ctrl(xs[0]), out[0])
    # a policy exported without a guard has no guarded controller
    plain = ExportedPolicy.from_dict(
        {k: v for k, v in _guards(CARTPOLE, "full")[3].items() if k != "guard"}
        | {"format_version": 1}
    )
    assert plain.guard is None
    with pytest.raises(ValueError, match="has no guard"):
        plain.guarded()


def test_packed_arrays_round_trip_exactly():
    rng = np.random.default_rng(8)
    a = rng.normal(size=(3, 4, 5)) * 10.0 ** rng.integers(-300, 300, size=(3, 4, 5))
    _, exported, _, doc = _guards(CARTPOLE, "full")
    doc["guard"]["model"]["iK"] = packed_array(np.asarray(exported.guard.model["iK"]))
    again = ExportedPolicy.from_dict(json.loads(to_json(doc)))
    assert np.array_equal(again.guard.model["iK"], exported.guard.model["iK"])
    packed = json.loads(json.dumps(packed_array(a)))
    from core.export import _unpack

    assert np.array_equal(_unpack(packed, 3, "a"), a)


def _set(doc, path, value):
    d = doc
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    if value is _DELETE:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value


_DELETE = object()


@pytest.mark.parametrize(
    "path, value, needle",
    [
        ("format_version", 1, "version 1 with a guard"),
        ("guard.threshold", 1.5, "guard.threshold must be in (0, 1)"),
        ("guard.lookahead", 0, "guard.lookahead must be an integer >= 1"),
        ("guard.model.iK", _DELETE, "field guard.model.iK is missing"),
        ("guard.model.beta", [[0.0] * 5] * 4, "guard.model.beta has shape (4, 5)"),
        ("guard.model.support.base64", "!!", "guard.model.support.base64 is not valid base64"),
        ("guard.model.support.shape", [60, 5], "holds 2880 bytes, expected 8 x 300"),
        ("guard.model.sn2", [0.1, 0.1, -0.1, 0.1], "sn2 non-negative"),
        ("guard.box.A", [[0.0] * 6, [1.0] + [0.0] * 5], "non-zero rows of N = 6"),
        ("guard.box.low", [-1.0, "x", 0.0], "guard.box.low must be a list of 3 finite numbers"),
        ("guard.box.high", [-1.0, None, 1.0], "every low must be below its high"),
        ("guard.backup.terms.0.state", "y", "guard.backup.terms[0] must name a state"),
        ("guard.backup.kind", "zero", "'damping' needs terms, 'zero' none"),
    ],
)
def test_validation_names_the_field(path, value, needle):
    doc = copy.deepcopy(_guards(CARTPOLE, "full")[3])
    _set(doc, path, value)
    with pytest.raises(ValueError, match=None) as e:
        ExportedPolicy.from_dict(json.loads(json.dumps(doc)))
    assert needle in str(e.value), str(e.value)


def test_version_2_needs_its_guard():
    doc = copy.deepcopy(_guards(CARTPOLE, "full")[3])
    del doc["guard"]
    with pytest.raises(ValueError, match="version 2 without a guard"):
        ExportedPolicy.from_dict(doc)


def test_the_guarded_file_runs_alone_with_numpy(tmp_path):
    """core/export.py copied alone runs the guard without scipy, core or pilco_cli."""
    host, exported, _, doc = _guards(CARTPOLE, "full", lookahead=3)
    x, u = [0.3, -0.2, 0.5, 2.0], [4.0]
    (p, first), bad = run_alone(
        tmp_path,
        doc,
        [
            f"print(json.dumps(p.guard.violation_probability({x}, {u})))",
            f"print(json.dumps(p.guarded()({x}).tolist()))",
        ],
    )
    assert bad == []
    assert p == exported.guard.violation_probability(np.array(x), np.array(u))
    assert first == exported.guarded()(np.array(x)).tolist()
    assert load_policy_file(tmp_path / "policy.json").guard.lookahead == 3
