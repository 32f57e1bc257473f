"""Array artifacts (pilco_cli.artifacts): the generic .npz + .json pair and the GP model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from core.dataset import augment
from core.gp import GP, predict
from core.sparse import SparseGP
from pilco_cli.artifacts import (
    MODEL_KIND,
    MODEL_VERSION,
    arrays_hash,
    augmented_state_names,
    gp_input_names,
    load_model,
    load_npz_artifact,
    read_model,
    save_model,
    save_npz_artifact,
    training_set_hash,
)
from pilco_cli.errors import UserError

SHAPES = {"A": ("n", "D"), "b": ("D",), "c": (3,)}


def random_gp(rng, n=12, D=3, E=2) -> GP:
    X = rng.normal(size=(n, D))
    Y = np.column_stack([np.sin(X[:, 0]), X[:, 1] * X[:, 2]])[:, :E] + 0.01 * rng.normal(
        size=(n, E)
    )
    return GP(
        X, Y, rng.normal(0.3, 0.2, (E, D)), np.log(rng.uniform(0.5, 1.5, E)), np.full(E, -3.0)
    )


def saved_model(tmp_path, rng, **kw):
    gp = random_gp(rng, **kw)
    path = tmp_path / "iter-002" / "model.npz"
    doc = save_model(
        path,
        gp,
        input_names=[f"q{d}" for d in range(gp.D)],
        output_names=[f"d_{e}" for e in range(gp.E)],
        extra={"nll": {"d_0": 1.5}},
    )
    return gp, path, doc


def rewrite_npz(path, **changes):
    """Rewrite an .npz with some arrays replaced (None: removed), keeping the others."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(path, **arrays)


def rewrite_json(path, **changes):
    doc = json.loads(path.read_text())
    doc.update(changes)
    path.write_text(json.dumps(doc))


def resign(path):
    """Make the .json match the (changed) .npz again, as a consistent but bad pair."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k not in ("kind", "format_version")}
    rewrite_json(
        path.with_suffix(".json"),
        arrays_sha256=arrays_hash(arrays),
        data_sha256=training_set_hash(arrays["X"], arrays["Y"]),
    )


def test_names_of_the_gp_input():
    names = ("x", "x_dot", "theta_dot", "theta")
    assert gp_input_names(names, ("force",), (3,)) == [
        "x",
        "x_dot",
        "theta_dot",
        "sin(theta)",
        "cos(theta)",
        "force",
    ]
    # the names follow core.dataset.augment entry by entry, for any order of the angles
    x = np.array([0.3, 0.7, 1.1, -0.4])
    value = dict(zip("abcd", x, strict=True))
    for angles in ((2, 0), (0, 2), (), (3, 1, 0)):
        got = [
            np.sin(value[n[4:-1]])
            if n.startswith("sin(")
            else np.cos(value[n[4:-1]])
            if n.startswith("cos(")
            else value[n]
            for n in augmented_state_names("abcd", angles)
        ]
        assert np.array_equal(got, augment(x, angles)), angles


def test_hashes_see_values_shapes_and_names():
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(6, 4)), rng.normal(size=(6, 2))
    h = training_set_hash(X, Y)
    assert h == training_set_hash(X.copy(), np.asfortranarray(Y)) == arrays_hash({"Y": Y, "X": X})
    X2 = X.copy()
    X2[3, 1] = np.nextafter(X2[3, 1], 1.0)
    assert training_set_hash(X2, Y) != h
    assert training_set_hash(X.reshape(4, 6), Y) != h
    assert training_set_hash(Y, X) != h
    assert arrays_hash({"X": X, "Z": Y}) != h


def test_generic_roundtrip_and_symbolic_shapes(tmp_path):
    rng = np.random.default_rng(1)
    arrays = {"A": rng.normal(size=(5, 2)), "b": rng.normal(size=2), "c": np.arange(3.0)}
    path = tmp_path / "thing.npz"
    doc = save_npz_artifact(path, arrays, {"note": np.float64(2.5)}, kind="t.thing", version=3)
    on_disk = json.loads((tmp_path / "thing.json").read_text())
    assert on_disk == doc
    assert doc["kind"] == "t.thing" and doc["format_version"] == 3 and doc["note"] == 2.5
    assert doc["arrays"] == {"A": [5, 2], "b": [2], "c": [3]}
    assert doc["arrays_sha256"] == arrays_hash(arrays)
    got, meta = load_npz_artifact(path, kind="t.thing", version=3, expected_shapes=SHAPES)
    assert meta["sizes"] == {"n": 5, "D": 2}
    for k in arrays:
        assert got[k].dtype == np.float64 and np.array_equal(got[k], arrays[k])
    # a symbol takes one value: b must have D = 2 entries
    rewrite_npz(path, b=np.zeros(3))
    with pytest.raises(UserError) as e:
        load_npz_artifact(path, kind="t.thing", version=3, expected_shapes=SHAPES, remedy="fix it")
    msg = str(e.value)
    assert str(path) in msg and "array b has shape (3,), expected (D,) = (2,)" in msg
    assert "D = 2 from A" in msg and msg.endswith("; fix it")


def test_writer_refuses_non_finite_and_reserved(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        save_npz_artifact(tmp_path / "a.npz", {"A": np.array([np.nan])}, {}, kind="k", version=1)
    with pytest.raises(ValueError, match="reserved"):
        save_npz_artifact(tmp_path / "a.npz", {"kind": np.zeros(1)}, {}, kind="k", version=1)
    with pytest.raises(ValueError, match="reserved"):
        save_npz_artifact(
            tmp_path / "a.npz", {"A": np.zeros(1)}, {"arrays": 1}, kind="k", version=1
        )
    assert not list(tmp_path.iterdir())


def test_model_roundtrip_predicts_the_same(tmp_path):
    rng = np.random.default_rng(2)
    gp, path, doc = saved_model(tmp_path, rng)
    assert doc["kind"] == MODEL_KIND == "pilco.gp" and doc["format_version"] == MODEL_VERSION
    assert doc["data_sha256"] == training_set_hash(gp.X, gp.Y)
    assert (doc["n"], doc["D"], doc["E"]) == (12, 3, 2)
    assert doc["hyperparameters"]["d_1/log_ell/q2"] == gp.log_ell[1, 2]
    assert doc["hyperparameters"]["d_0/log_sn"] == gp.log_sn[0]
    assert doc["summary"]["d_1"]["snr"] == pytest.approx(gp.snr[1], rel=1e-15)
    assert doc["nll"] == {"d_0": 1.5}
    back = load_model(path)
    assert load_model(path.with_suffix(".json")).n == gp.n  # either file names the model
    with np.load(path) as z:  # a GP rebuilt from the raw arrays, without pilco_cli
        raw = GP(z["X"], z["Y"], z["log_ell"], z["log_sf"], z["log_sn"])
    x = rng.normal(size=(7, 3))
    for other in (gp, raw):
        p, q = predict(back, x), predict(other, x)
        assert np.array_equal(p.mean, q.mean) and np.array_equal(p.var, q.var)
    arrays, meta = read_model(path)
    assert set(arrays) == {"X", "Y", "log_ell", "log_sf", "log_sn"} and meta["E"] == 2


def test_sparse_model_roundtrip(tmp_path):
    rng = np.random.default_rng(4)
    full = random_gp(rng, n=12)
    sp = SparseGP(full.X, full.Y, full.X[:5] + 0.1, full.log_ell, full.log_sf, full.log_sn)
    path = tmp_path / "iter-003" / "model.npz"
    doc = save_model(path, sp, input_names=["a", "b", "c"], output_names=["d_a", "d_b"])
    assert doc["model_kind"] == "sparse" and doc["M"] == 5 and doc["n"] == 12
    arrays, meta = read_model(path)
    assert set(arrays) == {"X", "Y", "log_ell", "log_sf", "log_sn", "U", "ridge"}
    assert meta["sizes"]["M"] == 5
    back = load_model(path)
    assert isinstance(back, SparseGP) and back.ridge == sp.ridge
    np.testing.assert_array_equal(back.U, sp.U)
    x = rng.normal(size=(4, 3))
    assert np.array_equal(predict(back, x).mean, predict(sp, x).mean)
    # the json's M must agree with the arrays
    rewrite_json(path.with_suffix(".json"), M=6)
    with pytest.raises(UserError, match="M = 6 but the arrays have 5"):
        load_model(path)
    # a full model says so
    _, _, doc = saved_model(tmp_path, rng)
    assert doc["model_kind"] == "full" and "M" not in doc


def test_format_version_1_model_still_loads(tmp_path):
    """tests/cli/data/model-v1 was written by save_model before the sparse GP (version 1)."""
    import shutil

    src = Path(__file__).parent / "data" / "model-v1"
    run = tmp_path / "iter-001"
    shutil.copytree(src, run)
    arrays, doc = read_model(run / "model.npz")
    assert doc["format_version"] == 1 and doc["model_kind"] == "full"
    gp = load_model(run / "model.npz")
    assert isinstance(gp, GP) and (gp.n, gp.D, gp.E) == (12, 3, 2)
    np.testing.assert_array_equal(gp.X, arrays["X"])


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


BREAKAGES = {
    "npz missing": (lambda p: p.unlink(), "model.npz: missing"),
    "json missing": (lambda p: p.with_suffix(".json").unlink(), "model.json: missing"),
    "npz truncated": (_truncate, "model.npz: cannot be read: truncated or corrupt"),
    "npz garbage": (lambda p: p.write_bytes(b"not a zip"), "truncated or corrupt"),
    "json truncated": (lambda p: _truncate(p.with_suffix(".json")), "not valid JSON"),
    "json not object": (lambda p: p.with_suffix(".json").write_text("[1]"), "not a JSON object"),
    "wrong kind": (
        lambda p: rewrite_json(p.with_suffix(".json"), kind="pilco.policy"),
        "kind 'pilco.policy', expected 'pilco.gp'",
    ),
    "newer version": (
        lambda p: rewrite_json(p.with_suffix(".json"), format_version=3),
        "format version 3 (written by a newer pilco), this pilco reads version 2",
    ),
    "npz of another kind": (
        lambda p: rewrite_npz(p, kind=np.array("pilco.policy")),
        "model.npz: kind 'pilco.policy' and format version 2, expected 'pilco.gp' version 2",
    ),
    "npz older version": (
        lambda p: rewrite_npz(p, format_version=np.array(0)),
        "format version 0, expected 'pilco.gp' version 2",
    ),
    "json says version 1, npz 2": (
        lambda p: rewrite_json(p.with_suffix(".json"), format_version=1),
        "format version 2, expected 'pilco.gp' version 1",
    ),
    "unknown model_kind": (
        lambda p: rewrite_json(p.with_suffix(".json"), model_kind="dense"),
        "model.json: model_kind 'dense', expected 'full' or 'sparse'",
    ),
    "sparse without pseudo-inputs": (
        lambda p: rewrite_json(p.with_suffix(".json"), model_kind="sparse"),
        "lacks the array(s) U, ridge",
    ),
    "array missing": (
        lambda p: rewrite_npz(p, log_sn=None),
        "lacks the array(s) log_sn (a pilco.gp needs X, Y, log_ell, log_sf, log_sn)",
    ),
    "array unexpected": (
        lambda p: rewrite_npz(p, beta=np.zeros(3)),
        "has unexpected array(s) beta",
    ),
    "wrong shape": (
        lambda p: rewrite_npz(p, log_ell=np.zeros((2, 4))),
        "array log_ell has shape (2, 4), expected (E, D) = (2, 3) (n = 12 from X, D = 3 "
        "from X, E = 2 from Y)",
    ),
    "wrong ndim": (
        lambda p: rewrite_npz(p, log_sf=np.zeros((2, 1))),
        "array log_sf has shape (2, 1), expected (E,) = (2,)",
    ),
    "Y rows": (
        lambda p: rewrite_npz(p, Y=np.zeros((11, 2))),
        "array Y has shape (11, 2), expected (n, E) = (12, E) (n = 12 from X, D = 3 from X);",
    ),
    "wrong dtype": (
        lambda p: rewrite_npz(p, log_sf=np.zeros(2, dtype=np.float32)),
        "array log_sf has dtype float32, expected float64",
    ),
    "non-finite": (
        lambda p: rewrite_npz(p, log_sn=np.array([-3.0, np.inf])),
        "array log_sn has 1 non-finite value(s)",
    ),
    "npz replaced": (
        lambda p: rewrite_npz(p, log_sf=np.zeros(2)),
        "its arrays do not match model.json (sha256 differs)",
    ),
    "json data hash": (
        lambda p: rewrite_json(p.with_suffix(".json"), data_sha256="0" * 64),
        "model.json: its data_sha256 is not the hash of X and Y",
    ),
    "json names": (
        lambda p: rewrite_json(p.with_suffix(".json"), input_names=["a"]),
        "input_names has 1 entries, the arrays have D = 3",
    ),
    "not factorisable": (
        lambda p: (rewrite_npz(p, log_sf=np.full(2, 400.0)), resign(p)),
        "the model cannot be built (GP output 0: the noisy Gram matrix K̃ has non-finite",
    ),
}


@pytest.mark.parametrize("breakage", sorted(BREAKAGES))
def test_damaged_model_is_named_and_explained(tmp_path, breakage):
    _, path, _ = saved_model(tmp_path, np.random.default_rng(3))
    damage, needle = BREAKAGES[breakage]
    damage(path)
    with pytest.raises(UserError) as e:
        load_model(path)
    msg = str(e.value)
    assert needle in msg, msg
    assert str(path.parent) in msg  # names the file
    assert f"remake it with `pilco fit {tmp_path} --iteration 2 --force`" in msg
