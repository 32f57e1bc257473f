"""Array artifacts of a run: ``NAME.npz`` (named float64 arrays) with ``NAME.json`` beside it.

Generic format (every kind: the GP model here; the policy and the prediction later)
---------------------------------------------------------------------------------------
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
``log_sn`` (E,) of :class:`core.gp.GP`; ``model.json`` adds ``data_sha256`` (the training-set
hash :func:`training_set_hash` of X and Y), ``n``, ``D``, ``E``, ``input_names``,
``output_names``, ``hyperparameters`` (:meth:`core.gp.GP.hyp_names` → log-space value),
``summary`` (:meth:`core.gp.GP.summary`, natural units) and whatever the writing stage adds
(per-output NLL, SNR, timings, targets, angle indices, ...).
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.dataset import InputMap
from core.gp import GP, GPError
from pilco_cli import __version__
from pilco_cli.errors import UserError
from pilco_cli.rundir import atomic_write_bytes, atomic_write_text, now

__all__ = [
    "MODEL_KIND",
    "MODEL_SHAPES",
    "MODEL_VERSION",
    "arrays_hash",
    "augmented_state_names",
    "gp_input_names",
    "load_model",
    "load_npz_artifact",
    "read_model",
    "save_model",
    "save_npz_artifact",
    "training_set_hash",
]

#: Reserved names of the 0-d self-description arrays in every ``.npz`` artifact.
_META_ARRAYS = ("kind", "format_version")

MODEL_KIND = "pilco.gp"
MODEL_VERSION = 1
#: Symbolic shapes of the model's arrays: n training points, D inputs, E outputs.
MODEL_SHAPES: dict[str, tuple[str, ...]] = {
    "X": ("n", "D"),
    "Y": ("n", "E"),
    "log_ell": ("E", "D"),
    "log_sf": ("E",),
    "log_sn": ("E",),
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


def _read_json(path: Path, kind: str, version: int, remedy: str) -> dict[str, Any]:
    """The ``.json`` of an artifact, with its kind, format version and hash checked."""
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
    if got != version:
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
    expected_shapes: Mapping[str, Sequence[int | str]],
    remedy: str = "",
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read and check an artifact written by :func:`save_npz_artifact`.

    Parameters
    ----------
    path : path-like
        The ``.npz`` file (a ``.json`` path is taken to mean its ``.npz``).
    kind : str
    version : int
        The format version this code reads.
    expected_shapes : mapping of str to tuple of (int or str)
        Every array of the kind with its shape; a str is a symbol (``"n"``, ``"D"``) that must
        take the same size wherever it appears (bound by the first array using it).
    remedy : str
        How to fix a bad artifact, appended to every error (e.g. the command that remakes it).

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
    doc = _read_json(path, kind, version, remedy)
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
    return f"remake it with `pilco fit {path.parent.parent} --iteration {int(m[1])} --force`"


def save_model(
    path: str | Path,
    gp: GP,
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
    gp : core.gp.GP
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
    summary = {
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
    return save_npz_artifact(path, arrays, summary, kind=MODEL_KIND, version=MODEL_VERSION)


def read_model(
    path: str | Path, *, remedy: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The checked arrays and JSON document of a model, without building the GP.

    Besides the checks of :func:`load_npz_artifact`, the JSON's ``data_sha256``, ``n``/``D``/
    ``E`` and name lists must agree with the arrays.

    Returns
    -------
    arrays : dict
        ``X`` (n, D), ``Y`` (n, E), ``log_ell`` (E, D), ``log_sf`` (E,), ``log_sn`` (E,).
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
    arrays, doc = load_npz_artifact(
        path, kind=MODEL_KIND, version=MODEL_VERSION, expected_shapes=MODEL_SHAPES, remedy=remedy
    )
    jpath = _json_path(path)
    sizes = doc["sizes"]
    if doc.get("data_sha256") != training_set_hash(arrays["X"], arrays["Y"]):
        raise _bad(jpath, "its data_sha256 is not the hash of X and Y in the .npz", remedy)
    for key in ("n", "D", "E"):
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
    return arrays, doc


def load_model(path: str | Path, *, remedy: str | None = None) -> GP:
    """Load ``model.npz`` (+ ``model.json``) as a :class:`core.gp.GP`.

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
    a, _ = read_model(path, remedy=remedy)
    try:
        return GP(a["X"], a["Y"], a["log_ell"], a["log_sf"], a["log_sn"])
    except (GPError, ValueError) as e:
        raise _bad(path, f"the model cannot be built ({e})", remedy) from None
