"""Array artifacts of a run: ``NAME.npz`` (named float64 arrays) with ``NAME.json`` beside it.

Generic format (every kind: the GP model, the policy, the prediction and the rollout below)
-------------------------------------------------------------------------------------------
* ``NAME.npz`` (``numpy.savez``, no pickles): the kind's named float64 arrays, all finite,
  plus two 0-d arrays ``kind`` (str) and ``format_version`` (int) so the file describes itself.
* ``NAME.json``: ``{"kind", "format_version", "arrays": {name: shape}, "arrays_sha256", ...}``
  followed by the kind's summary keys. ``arrays_sha256`` is :func:`arrays_hash` of the arrays
  in the ``.npz``, which ties the pair together.
* Writing (:func:`save_npz_artifact`): the ``.npz`` first, then the ``.json``, each atomically
  (:func:`pilco_cli.rundir.atomic_open`); a stage records completion in run.json only after
  both are in place. A pair whose writing was interrupted in between (new ``.npz``, old
  ``.json``) fails the hash check on loading.
* Loading (:func:`load_npz_artifact`) checks, in this order, and names the file and the first
  problem in a :class:`~pilco_cli.errors.UserError`: the ``.json`` exists and parses, its kind
  and format version; the ``.npz`` exists and reads, its kind and format version agree; the
  arrays present (none missing, none unexpected), their dtype, their shapes against the kind's
  symbolic shapes (e.g. X (n, D), log_ell (E, D): every symbol takes one value), finiteness;
  finally the hash against the ``.json``.

The GP dynamics model, kind ``"pilco.gp"`` (:data:`MODEL_KIND`, :data:`MODEL_VERSION`)
---------------------------------------------------------------------------------------
``model.npz`` holds ``X`` (n, D), ``Y`` (n, E), ``log_ell`` (E, D), ``log_sf`` (E,),
``log_sn`` (E,) of :class:`core.gp.GP`; a sparse model (:class:`core.sparse.SparseGP`) adds its
pseudo-inputs ``U`` (M, D) and its relative Kmm jitter ``ridge`` (0-d). ``model.json`` adds
``model_kind`` (``"full"`` or ``"sparse"``; ``M`` too for a sparse model), ``data_sha256`` (the
training-set hash :func:`training_set_hash` of X and Y), ``n``, ``D``, ``E``, ``input_names``,
``output_names``, ``hyperparameters`` (:meth:`core.gp.GP.hyp_names` → log-space value),
``summary`` (:meth:`core.gp.GP.summary`, natural units) and whatever the writing stage adds
(per-output NLL, SNR, timings, targets, angle indices, ...).

Format versions: 2 (this code) added ``model_kind`` and the sparse arrays; version 1 (a full GP
without ``model_kind``) is still read (:data:`MODEL_OLDER_VERSIONS`).

The BNN dynamics model, kind ``"pilco.bnn"`` (:data:`BNN_KIND`, :data:`BNN_VERSION`)
----------------------------------------------------------------------------------
``model.kind = "bnn"`` writes the same ``model.npz`` + ``model.json``, of this kind:
``X`` (n, D), ``Y`` (n, E) (its training set), ``W1``, ``b1``, ..., ``WL``, ``bL`` (the
layers of :class:`core.bnn.BNN`, hidden sizes ``h1``, ``h2``, ...), ``x_mean``, ``x_std``
(D,), ``y_mean``, ``y_std`` (E,), ``noise_var`` (E,) and the training ``curve`` (steps,).
``model.json`` adds ``model_kind = "bnn"``, ``data_sha256``, ``n``, ``D``, ``E``, ``hidden``,
``dropout``, ``activation``, ``n_weights``, the name lists, ``summary`` (per output the target
std and the residual noise std) and the stage's keys (training settings and errors).
:func:`read_model` reads either kind (:func:`read_bnn` for this one); :func:`load_bnn`
builds the network.

The policy, kind ``"pilco.policy"`` (:data:`POLICY_KIND`, :data:`POLICY_VERSION`)
-------------------------------------------------------------------------------
``policy.npz`` holds the pre-squash policy's arrays (:data:`POLICY_SHAPES`): for
``policy_kind = "rbf"`` the pseudo-inputs ``centres`` (n_b, D), pseudo-targets ``targets``
(n_b, F), ``log_ell`` (D,) and the fixed ``sf2`` and ``sn2`` (0-d) of
:class:`core.policy.RBFPolicy`; for ``"linear"`` ``A`` (F, D), ``b`` (F,) of
:class:`core.policy.LinearPolicy` (D = the augmented state's dimension). ``policy.json``
adds ``policy_kind``, ``D``, ``F``, ``n_basis`` (rbf), ``n_params``, ``u_max`` (the sine
squashing's bounds, F), ``state_names``, ``control_names``, ``input_names`` (the augmented
state), ``angle_indices`` and whatever the writing stage adds (J0, J, evaluations, inputs).

The prediction, kind ``"pilco.prediction"`` (:data:`PREDICTION_KIND`)
------------------------------------------------------------------
``prediction.npz``: ``mu`` (H+1, D) and ``Sigma`` (H+1, D, D), the predicted state
distribution at t = 0..H under the policy and the model; ``cost_mean`` (H+1,) and
``cost_var`` (H+1,), the immediate cost's mean and variance; ``J`` (0-d), their long-term sum
(docs/maths.md §long-term-prediction).

The rollout, kind ``"pilco.rollout"`` (:data:`ROLLOUT_KIND`)
----------------------------------------------------------
``rollout.npz``: ``t`` (T+1,) the trial's time stamps (s), ``cost`` (T+1,) the actual
immediate cost of each measured state, and the prediction of the same trial copied from
``prediction.npz``: ``predicted_mu`` (T+1, D), ``predicted_Sigma`` (T+1, D, D),
``predicted_cost_mean`` (T+1,), ``predicted_cost_var`` (T+1,).

The curvature, kind ``"pilco.curvature"`` (:data:`CURVATURE_KIND`)
------------------------------------------------------------------
``curvature.npz`` (only with ``optimizer.warm_curvature``): ``Hinv`` (P, P), the BFGS
inverse-Hessian approximation at the end of the optimisation whose policy was kept, over the
policy's P parameters in the order of ``policy.params``; the next iteration's warm start
begins from it. ``curvature.json`` names the iteration and the policy file.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.dataset import InputMap
from core.gp import GP, GPError
from core.policy import LinearPolicy, RBFPolicy
from core.sparse import SparseGP
from pilco_cli import __version__
from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.rundir import atomic_write_bytes, atomic_write_text, now

__all__ = [
    "BNN_KIND",
    "BNN_VERSION",
    "CURVATURE_KIND",
    "CURVATURE_VERSION",
    "MODEL_KIND",
    "MODEL_SHAPES",
    "MODEL_OLDER_VERSIONS",
    "MODEL_VERSION",
    "SPARSE_MODEL_SHAPES",
    "POLICY_KIND",
    "POLICY_SHAPES",
    "POLICY_VERSION",
    "PREDICTION_KIND",
    "PREDICTION_SHAPES",
    "PREDICTION_VERSION",
    "ROLLOUT_KIND",
    "ROLLOUT_SHAPES",
    "ROLLOUT_VERSION",
    "arrays_hash",
    "augmented_state_names",
    "bnn_shapes",
    "gp_input_names",
    "load_bnn",
    "load_curvature",
    "load_model",
    "load_npz_artifact",
    "load_policy",
    "load_prediction",
    "load_rollout",
    "model_file_kind",
    "policy_arrays",
    "read_bnn",
    "read_model",
    "save_bnn",
    "save_curvature",
    "save_model",
    "save_npz_artifact",
    "save_policy",
    "save_prediction",
    "save_rollout",
    "training_set_hash",
]

#: Reserved names of the 0-d self-description arrays in every ``.npz`` artifact.
_META_ARRAYS = ("kind", "format_version")

MODEL_KIND = "pilco.gp"
MODEL_VERSION = 2
#: Older model format versions still read (1: the full GP only, no ``model_kind``).
MODEL_OLDER_VERSIONS = (1,)
#: Symbolic shapes of the model's arrays: n training points, D inputs, E outputs.
MODEL_SHAPES: dict[str, tuple[str, ...]] = {
    "X": ("n", "D"),
    "Y": ("n", "E"),
    "log_ell": ("E", "D"),
    "log_sf": ("E",),
    "log_sn": ("E",),
}
#: ... and those of a sparse model: M pseudo-inputs, the 0-d relative ridge.
SPARSE_MODEL_SHAPES: dict[str, tuple[str, ...]] = {
    **MODEL_SHAPES,
    "U": ("M", "D"),
    "ridge": (),
}


# ----------------------------------------------------------------------------- names and hashes


def augmented_state_names(state_names: Sequence[str], angle_indices: Sequence[int]) -> list[str]:
    """Names of the augmented state: non-angle states, then ``sin(θ)``, ``cos(θ)`` per angle.

    The order is the one of :class:`core.dataset.InputMap` (cart-pole: ``x, x_dot, theta_dot,
    sin(theta), cos(theta)``).
    """
    imap = InputMap(len(state_names), 0, tuple(angle_indices))
    names = [state_names[i] for i in imap.nonangle_indices]
    for i in imap.angle_indices:
        names += [f"sin({state_names[i]})", f"cos({state_names[i]})"]
    return names


def gp_input_names(
    state_names: Sequence[str], control_names: Sequence[str], angle_indices: Sequence[int]
) -> list[str]:
    """Names of the GP input ``[augmented state, u]`` (cart-pole: ``..., cos(theta), force``)."""
    return augmented_state_names(state_names, angle_indices) + list(control_names)


def arrays_hash(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 (hex) of named arrays: for each name in sorted order, the name, the shape and
    the values as little-endian float64 in C order (so a reshape changes the hash)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name], dtype="<f8")
        h.update(f"{name}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def training_set_hash(X: np.ndarray, Y: np.ndarray) -> str:
    """The training-set hash of a GP: :func:`arrays_hash` of ``{"X": X, "Y": Y}``.

    Parameters
    ----------
    X : ndarray of shape (n, D)
    Y : ndarray of shape (n, E)
    """
    return arrays_hash({"X": X, "Y": Y})


def _jsonable(value: Any) -> Any:
    """numpy scalars and arrays (nested in dicts, lists, tuples) as plain JSON values."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


# ----------------------------------------------------------------------------- generic format


def _json_path(path: Path) -> Path:
    return path.with_suffix(".json")


def save_npz_artifact(
    path: str | Path,
    arrays: Mapping[str, np.ndarray],
    summary: Mapping[str, Any],
    *,
    kind: str,
    version: int,
) -> dict[str, Any]:
    """Write ``path`` (``.npz``) and the ``.json`` beside it, atomically, the ``.npz`` first.

    Parameters
    ----------
    path : path-like
        The ``.npz`` file; the summary goes to the same name with ``.json``.
    arrays : mapping of str to ndarray
        The kind's arrays (cast to float64; must be finite). ``kind`` and ``format_version``
        are reserved names.
    summary : mapping
        JSON-serialisable keys of the kind (numpy scalars and arrays are converted); must not
        redefine ``kind``, ``format_version``, ``arrays`` or ``arrays_sha256``.
    kind : str
        E.g. ``"pilco.gp"``.
    version : int
        The kind's format version.

    Returns
    -------
    dict
        The JSON document written.

    Raises
    ------
    ValueError
        Reserved names, non-finite values (a bug of the caller: artifacts are always finite).

    Steps
    -----
    1. Check the arrays (float64, finite) and the names.
    2. Write the ``.npz`` (arrays + 0-d ``kind`` and ``format_version``) atomically.
    3. Write the ``.json`` (header with the arrays' shapes and hash, then the summary) atomically.
    """
    path = Path(path)
    # 1) check
    arrays = {name: np.asarray(a, dtype=np.float64) for name, a in arrays.items()}
    reserved = {"kind", "format_version", "arrays", "arrays_sha256"}
    if set(arrays) & set(_META_ARRAYS) or set(summary) & reserved:
        raise ValueError(f"array or summary names use a reserved name {sorted(reserved)}")
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"refusing to write {path}: array {name} has non-finite values")
    header = {
        "kind": kind,
        "format_version": int(version),
        "arrays": {name: list(a.shape) for name, a in arrays.items()},
        "arrays_sha256": arrays_hash(arrays),
    }
    doc = {**header, **_jsonable(dict(summary))}
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"  # fails before writing anything
    # 2) the arrays
    buf = io.BytesIO()
    np.savez(buf, kind=np.array(kind), format_version=np.array(int(version)), **arrays)
    atomic_write_bytes(path, buf.getvalue())
    # 3) the summary, last
    atomic_write_text(_json_path(path), text)
    return doc


def _bad(path: Path, problem: str, remedy: str) -> UserError:
    return UserError(f"{path}: {problem}{'; ' + remedy if remedy else ''}")


def _read_json(
    path: Path, kind: str, version: int, remedy: str, older: Sequence[int] = ()
) -> dict[str, Any]:
    """The ``.json`` of an artifact, with its kind, format version (``version`` or one of the
    ``older`` ones still read) and hash checked."""
    jpath = _json_path(path)
    if not jpath.is_file():
        raise _bad(
            jpath,
            f"missing (the summary of {path.name}; its stage was interrupted or the file "
            "was deleted)",
            remedy,
        )
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _bad(jpath, f"not valid JSON ({e})", remedy) from None
    if not isinstance(doc, dict):
        raise _bad(jpath, "not a JSON object", remedy)
    if doc.get("kind") != kind:
        raise _bad(jpath, f"kind {doc.get('kind')!r}, expected {kind!r}", remedy)
    got = doc.get("format_version")
    if got != version and not (isinstance(got, int) and got in older):
        newer = isinstance(got, int) and got > version
        hint = " (written by a newer pilco)" if newer else ""
        raise _bad(
            jpath, f"format version {got!r}{hint}, this pilco reads version {version}", remedy
        )
    if not isinstance(doc.get("arrays_sha256"), str):
        raise _bad(jpath, "no 'arrays_sha256' (not written by pilco)", remedy)
    return doc


def _read_npz(path: Path, remedy: str) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise _bad(path, "missing (it was deleted or never written)", remedy)
    # a damaged zip can fail in many ways (BadZipFile, ValueError, EOFError, zlib.error, ...),
    # all of which mean the same thing here
    try:
        with np.load(path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except Exception as e:  # noqa: BLE001 - see above
        raise _bad(
            path, f"cannot be read: truncated or corrupt ({type(e).__name__}: {e})", remedy
        ) from None


def _shape_text(shape: Sequence[int | str]) -> str:
    return "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"


def _check_shapes(
    path: Path,
    arrays: Mapping[str, np.ndarray],
    expected_shapes: Mapping[str, Sequence[int | str]],
    remedy: str,
) -> dict[str, int]:
    """Bind the symbols of ``expected_shapes`` in order; return {symbol: size}."""
    sizes: dict[str, int] = {}
    origin: dict[str, str] = {}
    for name, want in expected_shapes.items():
        a = arrays[name]
        bound = tuple(sizes.get(s, s) if isinstance(s, str) else s for s in want)
        ok, new = a.ndim == len(want), {}
        if ok:
            for s, w, got in zip(want, bound, a.shape, strict=True):
                if isinstance(w, str):  # a symbol seen here first
                    w = new.setdefault(s, got)  # (twice in one shape: must agree)
                ok = ok and w == got
        if ok:
            sizes.update(new)
            origin.update(dict.fromkeys(new, name))
        else:
            where = ", ".join(f"{s} = {sizes[s]} from {origin[s]}" for s in sizes)
            raise _bad(
                path,
                f"array {name} has shape {_shape_text(a.shape)}, expected "
                f"{_shape_text(want)} = {_shape_text(bound)}" + (f" ({where})" if where else ""),
                remedy,
            )
    return sizes


def load_npz_artifact(
    path: str | Path,
    *,
    kind: str,
    version: int,
    expected_shapes: Mapping[str, Sequence[int | str]]
    | Callable[[dict[str, Any]], Mapping[str, Sequence[int | str]]],
    remedy: str = "",
    older: Sequence[int] = (),
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read and check an artifact written by :func:`save_npz_artifact`.

    Parameters
    ----------
    path : path-like
        The ``.npz`` file (a ``.json`` path is taken to mean its ``.npz``).
    kind : str
    version : int
        The format version this code reads.
    expected_shapes : mapping of str to tuple of (int or str), or callable
        Every array of the kind with its shape; a str is a symbol (``"n"``, ``"D"``) that must
        take the same size wherever it appears (bound by the first array using it). A callable
        gets the checked ``.json`` document and returns the mapping (arrays that depend on the
        format version or on a variant the document names); it raises
        :class:`~pilco_cli.errors.UserError` for a document it cannot place.
    remedy : str
        How to fix a bad artifact, appended to every error (e.g. the command that remakes it).
    older : sequence of int
        Older format versions this code still reads (the ``.npz`` must carry the same version
        as its ``.json``).

    Returns
    -------
    arrays : dict of str to ndarray
        Exactly the names of ``expected_shapes``, float64, finite, with the expected shapes.
    doc : dict
        The ``.json`` document, with ``doc["sizes"]`` set to the symbols' sizes.

    Raises
    ------
    UserError
        Naming the file and the first problem (see the module docstring for the order).

    Steps
    -----
    1. The ``.json``: present, valid, kind, format version.
    2. The ``.npz``: present, readable, its own kind and format version agreeing.
    3. Array names, dtypes, shapes, finiteness.
    4. The hash of the arrays against the ``.json``'s ``arrays_sha256``.
    """
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    # 1) the summary
    doc = _read_json(path, kind, version, remedy, older)
    if callable(expected_shapes):
        expected_shapes = expected_shapes(doc)
    version = doc["format_version"]
    # 2) the arrays and their self-description
    raw = _read_npz(path, remedy)
    meta = {name: raw.pop(name, None) for name in _META_ARRAYS}
    try:
        file_kind = None if meta["kind"] is None else str(meta["kind"][()])
        file_version = None if meta["format_version"] is None else int(meta["format_version"])
    except (TypeError, ValueError):
        file_kind = file_version = None
    if (file_kind, file_version) != (kind, version):
        raise _bad(
            path,
            f"kind {file_kind!r} and format version {file_version!r}, expected {kind!r} "
            f"version {version}",
            remedy,
        )
    # 3) names, dtypes, shapes, finiteness
    missing = [name for name in expected_shapes if name not in raw]
    extra = sorted(set(raw) - set(expected_shapes))
    if missing or extra:
        what = []
        if missing:
            what.append(f"lacks the array(s) {', '.join(missing)}")
        if extra:
            what.append(f"has unexpected array(s) {', '.join(extra)}")
        raise _bad(
            path, f"{' and '.join(what)} (a {kind} needs {', '.join(expected_shapes)})", remedy
        )
    for name in expected_shapes:
        if raw[name].dtype != np.float64:
            raise _bad(path, f"array {name} has dtype {raw[name].dtype}, expected float64", remedy)
    sizes = _check_shapes(path, raw, expected_shapes, remedy)
    for name in expected_shapes:
        bad = int(np.sum(~np.isfinite(raw[name])))
        if bad:
            raise _bad(path, f"array {name} has {bad} non-finite value(s)", remedy)
    # 4) the pair belongs together
    if arrays_hash(raw) != doc["arrays_sha256"]:
        raise _bad(
            path,
            f"its arrays do not match {_json_path(path).name} (sha256 differs): the pair was "
            "not written together (an interrupted write, or one file replaced)",
            remedy,
        )
    doc["sizes"] = sizes
    return {name: raw[name] for name in expected_shapes}, doc


# ----------------------------------------------------------------------------- the GP model


def _model_remedy(path: Path) -> str:
    """The command that remakes a model, e.g. ``pilco fit RUN --iteration 1 --force``."""
    m = re.fullmatch(r"iter-(\d+)", path.parent.name)
    if m is None:
        return "remake it with `pilco fit RUN --force`"
    return f"remake it with `pilco fit {arg(path.parent.parent)} --iteration {int(m[1])} --force`"


def save_model(
    path: str | Path,
    gp: GP | SparseGP,
    *,
    input_names: Sequence[str],
    output_names: Sequence[str],
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a GP as ``model.npz`` + ``model.json`` (:data:`MODEL_KIND`, :data:`MODEL_VERSION`).

    Parameters
    ----------
    path : path-like
        The ``.npz`` file, e.g. ``RUN/iter-001/model.npz``.
    gp : core.gp.GP or core.sparse.SparseGP
    input_names : sequence of str of length D
    output_names : sequence of str of length E
    extra : mapping, optional
        Further summary keys of the writing stage (NLL, SNR, timings, ...).

    Returns
    -------
    dict
        The JSON document written.
    """
    names = gp.hyp_names(input_names, output_names)  # also checks the name counts
    sparse = isinstance(gp, SparseGP)
    summary = {
        "model_kind": "sparse" if sparse else "full",
        **({"M": gp.M} if sparse else {}),
        "data_sha256": training_set_hash(gp.X, gp.Y),
        "n": gp.n,
        "D": gp.D,
        "E": gp.E,
        "input_names": list(input_names),
        "output_names": list(output_names),
        "hyperparameters": dict(zip(names, gp.hyp_vector().tolist(), strict=True)),
        "summary": gp.summary(input_names, output_names),
        "created": now(),
        "pilco_version": __version__,
        **dict(extra or {}),
    }
    arrays = {"X": gp.X, "Y": gp.Y, "log_ell": gp.log_ell, "log_sf": gp.log_sf, "log_sn": gp.log_sn}
    if sparse:
        arrays.update(U=gp.U, ridge=np.array(gp.ridge))
    return save_npz_artifact(path, arrays, summary, kind=MODEL_KIND, version=MODEL_VERSION)


def _check_data_and_sizes(
    jpath: Path, doc: dict[str, Any], arrays: dict[str, np.ndarray], keys, remedy: str
) -> None:
    """A model's json against its arrays: the training set's hash, the recorded sizes
    ``keys`` and the input/output names (one per input D, one per output E).

    Raises
    ------
    UserError
        Naming the json file and the first mismatch.
    """
    sizes = doc["sizes"]
    if doc.get("data_sha256") != training_set_hash(arrays["X"], arrays["Y"]):
        raise _bad(jpath, "its data_sha256 is not the hash of X and Y in the .npz", remedy)
    for key in keys:
        if doc.get(key) != sizes[key]:
            raise _bad(jpath, f"{key} = {doc.get(key)!r} but the arrays have {sizes[key]}", remedy)
    for key, size in (("input_names", "D"), ("output_names", "E")):
        names = doc.get(key)
        if not (isinstance(names, list) and all(isinstance(s, str) for s in names)):
            raise _bad(jpath, f"{key} must be a list of names", remedy)
        if len(names) != sizes[size]:
            raise _bad(
                jpath,
                f"{key} has {len(names)} entries, the arrays have {size} = {sizes[size]}",
                remedy,
            )


def read_model(
    path: str | Path, *, remedy: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The checked arrays and JSON document of a model, without building the GP.

    Besides the checks of :func:`load_npz_artifact`, the JSON's ``model_kind``,
    ``data_sha256``, ``n``/``D``/``E`` (and ``M``) and name lists must agree with the arrays.
    A format-version-1 document (no ``model_kind``) reads as a full GP and gets
    ``doc["model_kind"] = "full"``. A model of kind :data:`BNN_KIND` (``model.kind = "bnn"``)
    is read by :func:`read_bnn` (``doc["model_kind"] == "bnn"``).

    Returns
    -------
    arrays : dict
        ``X`` (n, D), ``Y`` (n, E), ``log_ell`` (E, D), ``log_sf`` (E,), ``log_sn`` (E,); for a
        sparse model also ``U`` (M, D) and ``ridge`` (0-d).
    doc : dict
        The ``model.json`` document.

    Raises
    ------
    UserError
        Naming the file and what is wrong.
    """
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    remedy = _model_remedy(path) if remedy is None else remedy
    if model_file_kind(path) == BNN_KIND:
        return read_bnn(path, remedy=remedy)
    jpath = _json_path(path)

    def shapes(doc: dict[str, Any]) -> dict[str, tuple[str, ...]]:
        if doc["format_version"] == 1:
            doc.setdefault("model_kind", "full")
        kind = doc.get("model_kind")
        if kind not in ("full", "sparse"):
            raise _bad(jpath, f"model_kind {kind!r}, expected 'full' or 'sparse'", remedy)
        return SPARSE_MODEL_SHAPES if kind == "sparse" else MODEL_SHAPES

    arrays, doc = load_npz_artifact(
        path,
        kind=MODEL_KIND,
        version=MODEL_VERSION,
        expected_shapes=shapes,
        remedy=remedy,
        older=MODEL_OLDER_VERSIONS,
    )
    sizes = doc["sizes"]
    _check_data_and_sizes(
        jpath, doc, arrays, ("n", "D", "E", "M") if "M" in sizes else ("n", "D", "E"), remedy
    )
    return arrays, doc


def load_model(path: str | Path, *, remedy: str | None = None) -> GP | SparseGP | Any:
    """Load ``model.npz`` (+ ``model.json``) as a :class:`core.gp.GP` or, for a sparse model,
    a :class:`core.sparse.SparseGP` (a model of kind :data:`BNN_KIND`: a
    :class:`core.bnn.BNN`, :func:`load_bnn`, which imports JAX).

    Parameters
    ----------
    path : path-like
        The ``model.npz`` (or ``model.json``) file.
    remedy : str, optional
        How to fix a bad file, appended to every error (default: the ``pilco fit ... --force``
        command of the iteration the file belongs to).

    Raises
    ------
    UserError
        Naming the file: missing, unreadable, of another kind or format version, arrays missing
        or of the wrong shape, non-finite values, the .npz and .json not written together, or
        a Gram matrix that cannot be factorised.
    """
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    remedy = _model_remedy(path) if remedy is None else remedy
    if model_file_kind(path) == BNN_KIND:
        return load_bnn(path, remedy=remedy)
    a, _ = read_model(path, remedy=remedy)
    try:
        if "U" in a:
            return SparseGP(
                a["X"],
                a["Y"],
                a["U"],
                a["log_ell"],
                a["log_sf"],
                a["log_sn"],
                ridge=float(a["ridge"]),
            )
        return GP(a["X"], a["Y"], a["log_ell"], a["log_sf"], a["log_sn"])
    except (GPError, ValueError) as e:
        raise _bad(path, f"the model cannot be built ({e})", remedy) from None


# ----------------------------------------------------------------------------- the BNN model

BNN_KIND = "pilco.bnn"
BNN_VERSION = 1


def bnn_shapes(hidden: Sequence[int]) -> dict[str, tuple[str, ...]]:
    """Symbolic shapes of a BNN model's arrays with ``len(hidden)`` hidden layers.

    ``X`` (n, D), ``Y`` (n, E), per layer l = 1..L ``W{l}`` and ``b{l}`` (hidden sizes
    ``h1``, ``h2``, ...; the last layer's output is E), the standardisation ``x_mean``,
    ``x_std`` (D,), ``y_mean``, ``y_std`` (E,), the residual ``noise_var`` (E,) and the
    training ``curve`` (steps,).
    """
    sizes = ["D", *[f"h{k + 1}" for k in range(len(hidden))], "E"]
    shapes: dict[str, tuple[str, ...]] = {"X": ("n", "D"), "Y": ("n", "E")}
    for layer, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True), start=1):
        shapes[f"W{layer}"] = (a, b)
        shapes[f"b{layer}"] = (b,)
    for name, sym in (("x_mean", "D"), ("x_std", "D"), ("y_mean", "E"), ("y_std", "E")):
        shapes[name] = (sym,)
    shapes["noise_var"] = ("E",)
    shapes["curve"] = ("steps",)
    return shapes


def save_bnn(
    path: str | Path,
    bnn: Any,
    X: np.ndarray,
    Y: np.ndarray,
    curve: np.ndarray,
    *,
    input_names: Sequence[str],
    output_names: Sequence[str],
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a dropout network as ``model.npz`` + ``model.json`` (:data:`BNN_KIND`).

    Parameters
    ----------
    path : path-like
        The ``.npz`` file, e.g. ``RUN/iter-001/model.npz``.
    bnn : core.bnn.BNN
    X : ndarray of shape (n, D)
        Its training inputs (kept for the training-set hash, the report and the recording).
    Y : ndarray of shape (n, E)
    curve : ndarray of shape (steps,)
        The training objective per Adam step (:class:`core.bnn.TrainInfo`).
    input_names, output_names : sequence of str
    extra : mapping, optional
        Further summary keys of the writing stage (training settings, timings, ...).

    Returns
    -------
    dict
        The JSON document written.
    """
    if len(input_names) != bnn.D or len(output_names) != bnn.E:
        raise ValueError("input_names and output_names must have D and E entries")
    arrays = {"X": X, "Y": Y}
    for layer, (W, b) in enumerate(zip(bnn.weights, bnn.biases, strict=True), start=1):
        arrays[f"W{layer}"], arrays[f"b{layer}"] = W, b
    arrays.update(
        x_mean=bnn.x_mean,
        x_std=bnn.x_std,
        y_mean=bnn.y_mean,
        y_std=bnn.y_std,
        noise_var=bnn.noise_var,
        curve=np.asarray(curve),
    )
    noise_std = np.sqrt(bnn.noise_var)
    summary = {
        "model_kind": "bnn",
        "data_sha256": training_set_hash(X, Y),
        "n": int(np.shape(X)[0]),
        "D": bnn.D,
        "E": bnn.E,
        "hidden": list(bnn.hidden),
        "dropout": bnn.dropout,
        "activation": bnn.activation,
        "n_weights": bnn.n_weights,
        "input_names": list(input_names),
        "output_names": list(output_names),
        "summary": {
            out: {"target_std": float(bnn.y_std[a]), "noise_std": float(noise_std[a])}
            for a, out in enumerate(output_names)
        },
        "created": now(),
        "pilco_version": __version__,
        **dict(extra or {}),
    }
    return save_npz_artifact(path, arrays, summary, kind=BNN_KIND, version=BNN_VERSION)


def read_bnn(
    path: str | Path, *, remedy: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The checked arrays (:func:`bnn_shapes`) and JSON document of a BNN model.

    Besides the checks of :func:`load_npz_artifact`: ``hidden`` (a list of positive sizes
    matching the arrays), ``dropout`` in [0, 1), ``activation``, ``data_sha256``,
    ``n``/``D``/``E`` and the name lists must agree with the arrays, the standard deviations
    be positive and the noise variances non-negative.

    Raises
    ------
    UserError
        Naming the file and what is wrong.
    """
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    remedy = _model_remedy(path) if remedy is None else remedy
    jpath = _json_path(path)

    def shapes(doc: dict[str, Any]) -> dict[str, tuple[str, ...]]:
        hidden = doc.get("hidden")
        ok = (
            isinstance(hidden, list)
            and hidden
            and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden)
        )
        if not ok:
            raise _bad(jpath, f"hidden = {hidden!r}, expected a list of layer sizes", remedy)
        return bnn_shapes(hidden)

    arrays, doc = load_npz_artifact(
        path, kind=BNN_KIND, version=BNN_VERSION, expected_shapes=shapes, remedy=remedy
    )
    sizes = doc["sizes"]
    if [sizes[f"h{k + 1}"] for k in range(len(doc["hidden"]))] != doc["hidden"]:
        raise _bad(jpath, f"hidden = {doc['hidden']} but the arrays have other sizes", remedy)
    dropout = doc.get("dropout")
    if not (isinstance(dropout, int | float) and 0 <= dropout < 1):
        raise _bad(jpath, f"dropout = {dropout!r}, expected a probability in [0, 1)", remedy)
    if doc.get("activation") not in ("relu", "tanh"):
        raise _bad(
            jpath, f"activation = {doc.get('activation')!r}, expected 'relu' or 'tanh'", remedy
        )
    _check_data_and_sizes(jpath, doc, arrays, ("n", "D", "E"), remedy)
    if np.any(arrays["x_std"] <= 0) or np.any(arrays["y_std"] <= 0):
        raise _bad(path, "x_std and y_std must be positive", remedy)
    if np.any(arrays["noise_var"] < 0):
        raise _bad(path, "noise_var must be non-negative", remedy)
    return arrays, doc


def load_bnn(path: str | Path, *, remedy: str | None = None) -> Any:
    """Load ``model.npz`` (+ ``model.json``) of kind :data:`BNN_KIND` as a
    :class:`core.bnn.BNN` (imports JAX).

    Raises
    ------
    UserError
        As :func:`read_bnn`.
    """
    from core.bnn import BNN

    a, doc = read_bnn(path, remedy=remedy)
    L = len(doc["hidden"]) + 1
    return BNN(
        tuple(a[f"W{k}"] for k in range(1, L + 1)),
        tuple(a[f"b{k}"] for k in range(1, L + 1)),
        a["x_mean"],
        a["x_std"],
        a["y_mean"],
        a["y_std"],
        float(doc["dropout"]),
        a["noise_var"],
        doc["activation"],
    )


def model_file_kind(path: str | Path) -> str | None:
    """The ``kind`` of a model's ``.json`` (``"pilco.gp"`` or ``"pilco.bnn"``), or None when
    it is missing or unreadable (the readers then say what is wrong)."""
    jpath = _json_path(Path(path).with_suffix(".npz"))
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return doc.get("kind") if isinstance(doc, dict) else None


# ----------------------------------------------------------------------------- the policy

POLICY_KIND = "pilco.policy"
POLICY_VERSION = 1
#: Symbolic shapes of the policy's arrays per policy kind: n_b basis functions, D inputs
#: (the augmented state), F controls.
POLICY_SHAPES: dict[str, dict[str, tuple[str, ...]]] = {
    "rbf": {
        "centres": ("n_b", "D"),
        "targets": ("n_b", "F"),
        "log_ell": ("D",),
        "sf2": (),
        "sn2": (),
    },
    "linear": {"A": ("F", "D"), "b": ("F",)},
}

PREDICTION_KIND = "pilco.prediction"
PREDICTION_VERSION = 1
#: Symbolic shapes of the prediction's arrays: H1 = H + 1 time steps, D states.
PREDICTION_SHAPES: dict[str, tuple[str, ...]] = {
    "mu": ("H1", "D"),
    "Sigma": ("H1", "D", "D"),
    "cost_mean": ("H1",),
    "cost_var": ("H1",),
    "J": (),
}

ROLLOUT_KIND = "pilco.rollout"
ROLLOUT_VERSION = 1
#: Symbolic shapes of the rollout's arrays: T1 = T + 1 measured states, D states.
ROLLOUT_SHAPES: dict[str, tuple[str, ...]] = {
    "t": ("T1",),
    "cost": ("T1",),
    "predicted_mu": ("T1", "D"),
    "predicted_Sigma": ("T1", "D", "D"),
    "predicted_cost_mean": ("T1",),
    "predicted_cost_var": ("T1",),
}


def _iteration_remedy(path: Path, command: str) -> str:
    """``remake it with `pilco COMMAND RUN --iteration I --force``` for ``RUN/iter-III/...``."""
    m = re.fullmatch(r"iter-(\d+)", path.parent.name)
    if m is None:
        return f"remake it with `pilco {command} RUN --force`"
    run = arg(path.parent.parent)
    return f"remake it with `pilco {command} {run} --iteration {int(m[1])} --force`"


def policy_arrays(policy: RBFPolicy | LinearPolicy) -> tuple[str, dict[str, np.ndarray]]:
    """The policy kind (``"rbf"`` or ``"linear"``) and the named arrays of a policy."""
    if isinstance(policy, RBFPolicy):
        return "rbf", {
            "centres": policy.centres,
            "targets": policy.targets,
            "log_ell": policy.log_ell,
            "sf2": np.asarray(policy.sf2, dtype=np.float64),
            "sn2": np.asarray(policy.sn2, dtype=np.float64),
        }
    if isinstance(policy, LinearPolicy):
        return "linear", {"A": policy.A, "b": policy.b}
    raise TypeError(f"cannot save a policy of type {type(policy).__name__}")


def save_policy(
    path: str | Path,
    policy: RBFPolicy | LinearPolicy,
    *,
    u_max: Sequence[float],
    state_names: Sequence[str],
    control_names: Sequence[str],
    angle_indices: Sequence[int],
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a policy as ``policy.npz`` + ``policy.json`` (:data:`POLICY_KIND`).

    Parameters
    ----------
    path : path-like
        The ``.npz`` file, e.g. ``RUN/iter-001/policy.npz``.
    policy : RBFPolicy or LinearPolicy
        The pre-squash policy on the augmented state.
    u_max : sequence of float of length F
        Bounds of the sine squashing.
    state_names, control_names : sequence of str
    angle_indices : sequence of int
    extra : mapping, optional
        Further summary keys of the writing stage.

    Returns
    -------
    dict
        The JSON document written.
    """
    policy_kind, arrays = policy_arrays(policy)
    input_names = augmented_state_names(state_names, angle_indices)
    if len(input_names) != policy.D or len(control_names) != policy.F or len(u_max) != policy.F:
        raise ValueError(
            f"a policy of {policy.D} inputs and {policy.F} outputs does not fit the names "
            f"{input_names} / {list(control_names)} and u_max {list(u_max)}"
        )
    summary = {
        "policy_kind": policy_kind,
        "D": policy.D,
        "F": policy.F,
        **({"n_basis": policy.n_basis} if policy_kind == "rbf" else {}),
        "n_params": policy.n_params,
        "u_max": [float(u) for u in u_max],
        "state_names": list(state_names),
        "control_names": list(control_names),
        "input_names": input_names,
        "angle_indices": [int(i) for i in angle_indices],
        "created": now(),
        "pilco_version": __version__,
        **dict(extra or {}),
    }
    return save_npz_artifact(path, arrays, summary, kind=POLICY_KIND, version=POLICY_VERSION)


def load_policy(
    path: str | Path, *, remedy: str | None = None
) -> tuple[RBFPolicy | LinearPolicy, dict[str, Any]]:
    """Load ``policy.npz`` (+ ``policy.json``) as a :class:`core.policy.RBFPolicy` or
    :class:`core.policy.LinearPolicy`.

    Besides the checks of :func:`load_npz_artifact` (with the shapes of the JSON's
    ``policy_kind``), ``D``, ``F``, ``u_max``, ``input_names`` and ``control_names`` must agree
    with the arrays.

    Returns
    -------
    policy : RBFPolicy or LinearPolicy
    doc : dict
        The ``policy.json`` document.

    Raises
    ------
    UserError
        Naming the file and what is wrong (default remedy: the ``pilco optimize ... --force``
        command of its iteration).
    """
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    remedy = _iteration_remedy(path, "optimize") if remedy is None else remedy
    jpath = _json_path(path)
    # the policy kind selects the arrays to expect
    policy_kind = _read_json(path, POLICY_KIND, POLICY_VERSION, remedy).get("policy_kind")
    if policy_kind not in POLICY_SHAPES:
        raise _bad(
            jpath, f"policy_kind {policy_kind!r}, expected one of {list(POLICY_SHAPES)}", remedy
        )
    a, doc = load_npz_artifact(
        path,
        kind=POLICY_KIND,
        version=POLICY_VERSION,
        expected_shapes=POLICY_SHAPES[policy_kind],
        remedy=remedy,
    )
    sizes = doc["sizes"]
    for key in ("D", "F"):
        if doc.get(key) != sizes[key]:
            raise _bad(jpath, f"{key} = {doc.get(key)!r} but the arrays have {sizes[key]}", remedy)
    for key, size in (("input_names", "D"), ("control_names", "F"), ("u_max", "F")):
        value = doc.get(key)
        if not isinstance(value, list) or len(value) != sizes[size]:
            raise _bad(jpath, f"{key} must be a list of {size} = {sizes[size]} entries", remedy)
    u_max = np.asarray(doc["u_max"], dtype=float)
    if not (np.all(np.isfinite(u_max)) and np.all(u_max > 0)):
        raise _bad(jpath, f"u_max = {doc['u_max']} must be positive bounds", remedy)
    try:
        if policy_kind == "rbf":
            policy = RBFPolicy(
                a["centres"], a["targets"], a["log_ell"], sf2=float(a["sf2"]), sn2=float(a["sn2"])
            )
        else:
            policy = LinearPolicy(a["A"], a["b"])
    except ValueError as e:
        raise _bad(path, f"the policy cannot be built ({e})", remedy) from None
    return policy, doc


# ----------------------------------------------------------------------------- the prediction


def save_prediction(
    path: str | Path,
    *,
    mu: np.ndarray,
    Sigma: np.ndarray,
    cost_mean: np.ndarray,
    cost_var: np.ndarray,
    J: float,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``prediction.npz`` + ``prediction.json`` (:data:`PREDICTION_KIND`).

    Parameters
    ----------
    path : path-like
    mu : ndarray of shape (H+1, D)
    Sigma : ndarray of shape (H+1, D, D)
    cost_mean, cost_var : ndarray of shape (H+1,)
    J : float
    extra : mapping, optional
        Further summary keys (state names, the policy's file, ...).
    """
    arrays = {
        "mu": mu,
        "Sigma": Sigma,
        "cost_mean": cost_mean,
        "cost_var": cost_var,
        "J": np.asarray(J, dtype=np.float64),
    }
    summary = {"H": int(np.shape(mu)[0]) - 1, "J": float(J), **dict(extra or {})}
    return save_npz_artifact(
        path, arrays, summary, kind=PREDICTION_KIND, version=PREDICTION_VERSION
    )


def load_prediction(
    path: str | Path, *, remedy: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The checked arrays (:data:`PREDICTION_SHAPES`) and JSON document of a prediction."""
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    remedy = _iteration_remedy(path, "optimize") if remedy is None else remedy
    return load_npz_artifact(
        path,
        kind=PREDICTION_KIND,
        version=PREDICTION_VERSION,
        expected_shapes=PREDICTION_SHAPES,
        remedy=remedy,
    )


# ----------------------------------------------------------------------------- the curvature

CURVATURE_KIND = "pilco.curvature"
CURVATURE_VERSION = 1


def save_curvature(
    path: str | Path, Hinv: np.ndarray, *, extra: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Write ``curvature.npz`` + ``curvature.json`` (:data:`CURVATURE_KIND`).

    Parameters
    ----------
    path : path-like
    Hinv : ndarray of shape (P, P)
        The inverse-Hessian approximation (symmetric positive definite).
    extra : mapping, optional
        Further summary keys (the iteration, the policy's file).
    """
    Hinv = np.asarray(Hinv, dtype=np.float64)
    summary = {"P": int(Hinv.shape[0]), "created": now(), **dict(extra or {})}
    return save_npz_artifact(
        path, {"Hinv": Hinv}, summary, kind=CURVATURE_KIND, version=CURVATURE_VERSION
    )


def load_curvature(
    path: str | Path, P: int, *, remedy: str | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """The checked ``Hinv`` of shape (P, P) of a ``curvature.npz``, and its JSON document.

    Raises
    ------
    UserError
        Besides :func:`load_npz_artifact`'s problems: not P x P, not symmetric, not positive
        definite (default remedy: the ``pilco optimize ... --force`` command of its iteration).
    """
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    remedy = _iteration_remedy(path, "optimize") if remedy is None else remedy
    a, doc = load_npz_artifact(
        path,
        kind=CURVATURE_KIND,
        version=CURVATURE_VERSION,
        expected_shapes={"Hinv": ("P", "P")},
        remedy=remedy,
    )
    Hinv = a["Hinv"]
    if Hinv.shape[0] != P:
        raise _bad(
            path, f"an inverse Hessian of {Hinv.shape[0]} parameters, the policy has {P}", remedy
        )
    if not np.array_equal(Hinv, Hinv.T):
        raise _bad(path, "Hinv is not symmetric", remedy)
    try:
        np.linalg.cholesky(Hinv)
    except np.linalg.LinAlgError:
        raise _bad(path, "Hinv is not positive definite", remedy) from None
    return Hinv, doc


# ----------------------------------------------------------------------------- the rollout


def save_rollout(
    path: str | Path,
    arrays: Mapping[str, np.ndarray],
    summary: Mapping[str, Any],
) -> dict[str, Any]:
    """Write ``rollout.npz`` + ``rollout.json`` (:data:`ROLLOUT_KIND`, arrays of
    :data:`ROLLOUT_SHAPES`)."""
    if set(arrays) != set(ROLLOUT_SHAPES):
        raise ValueError(f"a rollout needs exactly the arrays {list(ROLLOUT_SHAPES)}")
    return save_npz_artifact(path, arrays, summary, kind=ROLLOUT_KIND, version=ROLLOUT_VERSION)


def load_rollout(
    path: str | Path, *, remedy: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The checked arrays (:data:`ROLLOUT_SHAPES`) and JSON document of a rollout."""
    path = Path(path)
    path = path.with_suffix(".npz") if path.suffix == ".json" else path
    remedy = _iteration_remedy(path, "rollout") if remedy is None else remedy
    return load_npz_artifact(
        path,
        kind=ROLLOUT_KIND,
        version=ROLLOUT_VERSION,
        expected_shapes=ROLLOUT_SHAPES,
        remedy=remedy,
    )
