"""A learned policy as one self-contained JSON file, and its numpy-only evaluator.

``pilco export RUN --out policy.json`` writes the file; this module reads it and computes the
control of a measured state, as the rollout of ``pilco rollout`` does (docs/maths.md §policies):

    u = clip(u_max (9 sin y + sin 3y) / 8, u_min, u_max),   y = pi~(z),   z = augment(x),

* ``augment``: the non-angle states in state order, then ``(sin θ, cos θ)`` per angle state
  (cart-pole ``[x, ẋ, θ̇, θ]`` → ``[x, ẋ, θ̇, sin θ, cos θ]``);
* ``pi~``: for an RBF policy ``y = k(z, C) beta`` with
  ``k(z, c_i) = sf2 exp(-1/2 (z - c_i)^T Lambda^{-1} (z - c_i))``, ``Lambda = diag(ell^2)``
  and the weights ``beta = (K + sn2 I)^{-1} targets`` precomputed by the exporter (so
  evaluating needs no linear algebra); for a linear policy ``y = A z + b``;
* the sine squashing maps ``y`` into ``[-u_max, u_max]``; the final clip to the control
  bounds is the one every trial applies (it changes nothing but rounding).

The evaluation uses the same operations in the same order as :func:`core.rollout.
policy_controller` with :func:`core.kernels.se_kernel`, so it reproduces the controls of a
rollout bit for bit (the test ``tests/cli/test_export.py`` checks it on a real run).

This file imports only numpy and the standard library: a robot's computer can copy it alone
(``from export import load_policy_file``) and needs neither scipy nor the rest of pilco.

Usage::

    from core.export import load_policy_file
    policy = load_policy_file("policy.json")
    u = policy(x)            # x: measured state of shape (D,), in policy.state_names order

File format (``kind = "pilco.policy-export"``, :data:`FORMAT_VERSION` 1)
-----------------------------------------------------------------------
One JSON object; every number a JSON number written with Python's ``repr`` (which parses back
to the same float64), arrays as nested lists (row-major):

* ``kind`` = ``"pilco.policy-export"``; ``format_version`` = 1;
* ``policy_kind``: ``"rbf"`` or ``"linear"``;
* ``parameters``: for ``"rbf"`` ``centres`` (n_b, D_aug), ``targets`` (n_b, F),
  ``log_ell`` (D_aug,), ``sf2`` (> 0), ``sn2`` (>= 0) and ``beta`` (n_b, F), the weights
  computed from them; for ``"linear"`` ``A`` (F, D_aug) and ``b`` (F,);
* ``input``: ``state_names`` (D), ``angle_indices`` (0-based indices into the state, each
  replaced by its sine and cosine), ``input_names`` (D_aug = D + number of angles: the
  augmented state, e.g. ``"sin(theta)"``);
* ``squashing``: ``{"kind": "sine", "u_max": [F positive numbers]}``;
* ``control_names`` (F);
* ``bounds``: ``{"u_min": [F], "u_max": [F]}``, the control bounds the output is clipped to;
* ``dt``: the control period, s (the control is held for dt);
* ``source``: where the policy came from (``run``, ``iteration``, ``policy_file``,
  ``policy_sha256``); ``pilco_version``; ``created`` (ISO 8601 UTC).

Loading (:meth:`ExportedPolicy.from_dict`) checks every field and raises a
:class:`ValueError` that names the first bad one (e.g. ``parameters.beta``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "EXPORT_KIND",
    "FORMAT_VERSION",
    "ExportedPolicy",
    "export_dict",
    "load_policy_file",
    "to_json",
]

#: The file's ``kind``.
EXPORT_KIND = "pilco.policy-export"
#: The format version this module writes and reads.
FORMAT_VERSION = 1
#: Parameter arrays per policy kind, with their symbolic shapes ("" = a scalar).
_PARAMETERS: dict[str, dict[str, tuple[str, ...]]] = {
    "rbf": {
        "centres": ("n_b", "D_aug"),
        "targets": ("n_b", "F"),
        "log_ell": ("D_aug",),
        "sf2": (),
        "sn2": (),
        "beta": ("n_b", "F"),
    },
    "linear": {"A": ("F", "D_aug"), "b": ("F",)},
}


# ----------------------------------------------------------------------------- validation


def _field(doc: Mapping[str, Any], key: str, where: str) -> Any:
    """``doc[key]``, or a ValueError naming the missing field ``where + key``."""
    if not isinstance(doc, Mapping):
        raise ValueError(f"policy export: {where.rstrip('.') or 'the file'} must be an object")
    if key not in doc:
        raise ValueError(f"policy export: field {where}{key} is missing")
    return doc[key]


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _numbers(value: Any, ndim: int, name: str) -> np.ndarray:
    """A nested list (or array) of finite numbers of ``ndim`` dimensions as float64.

    Raises
    ------
    ValueError
        Naming ``name``: not a rectangular nest of numbers of that depth, or non-finite.
    """
    if isinstance(value, np.ndarray | np.generic):
        value = value.tolist()

    def shape(v: Any, depth: int) -> tuple[int, ...]:
        if depth == 0:
            if not _is_number(v):
                raise ValueError(f"policy export: {name} holds {v!r}, expected a number")
            return ()
        if not isinstance(v, list):
            what = "a number" if depth == ndim else "a list"
            raise ValueError(
                f"policy export: {name} must be a {ndim}-dimensional array (nested lists of "
                f"numbers), found {what if _is_number(v) else type(v).__name__} where a list "
                "belongs"
            )
        inner = {shape(e, depth - 1) for e in v}
        if len(inner) > 1:
            raise ValueError(f"policy export: {name} is ragged (rows of different lengths)")
        return (len(v), *(inner.pop() if inner else (0,) * (depth - 1)))

    dims = shape(value, ndim)
    a = np.array(value, dtype=np.float64).reshape(dims)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"policy export: {name} has non-finite values")
    return a


def _names(value: Any, name: str) -> tuple[str, ...]:
    if not (value and isinstance(value, list) and all(isinstance(s, str) and s for s in value)):
        raise ValueError(f"policy export: {name} must be a non-empty list of non-empty strings")
    if len(set(value)) != len(value):
        raise ValueError(f"policy export: {name} has duplicate names")
    return tuple(value)


def _sizes(arrays: Mapping[str, np.ndarray], shapes: Mapping[str, tuple[str, ...]], sizes: dict):
    """Bind the symbols of ``shapes`` (some known in ``sizes``); raise naming the array."""
    for key, want in shapes.items():
        got = arrays[key].shape
        for sym, n in zip(want, got, strict=True):
            sizes.setdefault(sym, n)
        bound = tuple(sizes[s] for s in want)
        if got != bound:
            known = ", ".join(f"{s} = {sizes[s]}" for s in want)
            raise ValueError(
                f"policy export: parameters.{key} has shape {got}, expected "
                f"({', '.join(want)}) = {bound} ({known})"
            )


# ----------------------------------------------------------------------------- the evaluator


class ExportedPolicy:
    """The deterministic controller of an exported policy: ``u = policy(x)``.

    Build it with :func:`load_policy_file` or :meth:`from_dict`; its arrays are read-only and
    it is not meant to be changed after construction.

    Attributes
    ----------
    policy_kind : {"rbf", "linear"}
    state_names : tuple of str
        The D states, in the order ``x`` is given.
    angle_indices : tuple of int
    input_names : tuple of str
        The D_aug entries of the augmented state.
    control_names : tuple of str
        The F controls.
    u_max : ndarray of shape (F,)
        Bounds of the sine squashing.
    u_min_bound, u_max_bound : ndarray of shape (F,)
        Control bounds the output is clipped to.
    dt : float
        Control period, s.
    parameters : dict of str to ndarray
        The policy's arrays as in the file (read-only; ``sf2``, ``sn2`` 0-d).
    source : dict
    pilco_version, created : str
    """

    def __init__(self, doc: Mapping[str, Any]) -> None:
        """Validate ``doc`` (a parsed export file) and precompute what evaluation needs.

        Raises
        ------
        ValueError
            Naming the first bad field.

        Steps
        -----
        1. Header: ``kind``, ``format_version``, ``policy_kind``.
        2. ``input``, ``control_names``, ``squashing``, ``bounds``, ``dt`` and the metadata.
        3. ``parameters``: the kind's arrays, their shapes against D_aug and F.
        4. Precompute the scaled centres ``C / ell`` and their squared norms (RBF).
        """
        # 1) header
        kind = _field(doc, "kind", "")
        if kind != EXPORT_KIND:
            raise ValueError(f"policy export: kind is {kind!r}, expected {EXPORT_KIND!r}")
        version = _field(doc, "format_version", "")
        if not (isinstance(version, int) and not isinstance(version, bool)):
            raise ValueError(f"policy export: format_version {version!r} is not an integer")
        if version != FORMAT_VERSION:
            newer = " (written by a newer pilco)" if version > FORMAT_VERSION else ""
            raise ValueError(
                f"policy export: format_version {version}{newer}; this evaluator reads version "
                f"{FORMAT_VERSION}"
            )
        policy_kind = _field(doc, "policy_kind", "")
        if policy_kind not in _PARAMETERS:
            raise ValueError(
                f"policy export: policy_kind {policy_kind!r}, expected one of {list(_PARAMETERS)}"
            )
        self.policy_kind: str = policy_kind
        # 2) input augmentation, controls, squashing, bounds, dt, metadata
        inp = _field(doc, "input", "")
        self.state_names = _names(_field(inp, "state_names", "input."), "input.state_names")
        D = len(self.state_names)
        angles = _field(inp, "angle_indices", "input.")
        if not (
            isinstance(angles, list)
            and all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < D for i in angles)
            and len(set(angles)) == len(angles)
        ):
            raise ValueError(
                f"policy export: input.angle_indices must be distinct integers in [0, {D}), "
                f"got {angles!r}"
            )
        self.angle_indices: tuple[int, ...] = tuple(angles)
        self.input_names = _names(_field(inp, "input_names", "input."), "input.input_names")
        D_aug = D + len(angles)
        if len(self.input_names) != D_aug:
            raise ValueError(
                f"policy export: input.input_names has {len(self.input_names)} names, expected "
                f"D_aug = {D_aug} ({D} states, {len(angles)} of them angles)"
            )
        self.control_names = _names(_field(doc, "control_names", ""), "control_names")
        F = len(self.control_names)
        squashing = _field(doc, "squashing", "")
        if _field(squashing, "kind", "squashing.") != "sine":
            raise ValueError(
                f"policy export: squashing.kind is {squashing['kind']!r}, expected 'sine'"
            )
        self.u_max = _numbers(_field(squashing, "u_max", "squashing."), 1, "squashing.u_max")
        if self.u_max.shape != (F,) or not np.all(self.u_max > 0):
            raise ValueError(
                f"policy export: squashing.u_max must be {F} positive numbers (one per control)"
            )
        bounds = _field(doc, "bounds", "")
        lo = _numbers(_field(bounds, "u_min", "bounds."), 1, "bounds.u_min")
        hi = _numbers(_field(bounds, "u_max", "bounds."), 1, "bounds.u_max")
        if lo.shape != (F,) or hi.shape != (F,) or not np.all(lo < hi):
            raise ValueError(
                f"policy export: bounds.u_min and bounds.u_max must be {F} numbers each with "
                "u_min < u_max"
            )
        for a in (self.u_max, lo, hi):
            a.setflags(write=False)
        self.u_min_bound, self.u_max_bound = lo, hi
        dt = _field(doc, "dt", "")
        if not (_is_number(dt) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"policy export: dt must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        source = _field(doc, "source", "")
        if not isinstance(source, Mapping):
            raise ValueError("policy export: source must be an object")
        self.source = dict(source)
        for key in ("pilco_version", "created"):
            if not isinstance(_field(doc, key, ""), str):
                raise ValueError(f"policy export: {key} must be a string")
        self.pilco_version: str = doc["pilco_version"]
        self.created: str = doc["created"]
        # 3) parameters
        params = _field(doc, "parameters", "")
        shapes = _PARAMETERS[policy_kind]
        if not isinstance(params, Mapping):
            raise ValueError("policy export: parameters must be an object")
        extra = sorted(set(params) - set(shapes))
        if extra:
            raise ValueError(
                f"policy export: parameters has unexpected field(s) {extra} for a "
                f"{policy_kind} policy (expected {list(shapes)})"
            )
        arrays = {
            key: _numbers(_field(params, key, "parameters."), len(want), f"parameters.{key}")
            for key, want in shapes.items()
        }
        _sizes(arrays, shapes, {"D_aug": D_aug, "F": F})
        if policy_kind == "rbf":
            if not float(arrays["sf2"]) > 0:
                raise ValueError("policy export: parameters.sf2 must be positive")
            if not float(arrays["sn2"]) >= 0:
                raise ValueError("policy export: parameters.sn2 must not be negative")
            if arrays["centres"].shape[0] == 0:
                raise ValueError("policy export: parameters.centres has no basis functions")
        for a in arrays.values():
            a.setflags(write=False)
        self.parameters: dict[str, np.ndarray] = arrays
        # 4) precomputation (the same operations as core.kernels.se_kernel)
        self._nonangle = np.array([i for i in range(D) if i not in angles], dtype=np.intp)
        self._angles = np.array(angles, dtype=np.intp)
        self._n0 = self._nonangle.size
        if policy_kind == "rbf":
            self._il = np.exp(-arrays["log_ell"])
            self._Xs = arrays["centres"] * self._il
            self._Xs2 = (self._Xs * self._Xs).sum(1)
            self._sf2 = float(arrays["sf2"])
            # column-major like the LAPACK solve that makes RBFPolicy.weights: the same
            # BLAS product, hence the same rounding, as the rollout for F > 1 controls
            self._beta = np.asfortranarray(arrays["beta"])
        else:
            self._A = arrays["A"]
            self._b = arrays["b"]

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> ExportedPolicy:
        """The evaluator of a parsed export document (see the module docstring)."""
        return cls(doc)

    @property
    def D(self) -> int:
        """State dimension."""
        return len(self.state_names)

    @property
    def D_aug(self) -> int:
        """Dimension of the augmented state (the policy's input)."""
        return len(self.input_names)

    @property
    def F(self) -> int:
        """Number of controls."""
        return len(self.control_names)

    def __repr__(self) -> str:
        n_b = f", n_b={self.parameters['centres'].shape[0]}" if self.policy_kind == "rbf" else ""
        return (
            f"ExportedPolicy({self.policy_kind}{n_b}, states={list(self.state_names)}, "
            f"controls={list(self.control_names)}, dt={self.dt:g})"
        )

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The control for the measured state ``x`` (module docstring, docs/maths.md §policies).

        Parameters
        ----------
        x : ndarray of shape (D,)
            Measured state in :attr:`state_names` order (angles in radians).

        Returns
        -------
        ndarray of shape (F,)
            The control to hold for :attr:`dt`, within the bounds.

        Raises
        ------
        ValueError
            ``x`` of the wrong shape or with non-finite entries.

        Steps
        -----
        1. Augment: ``z = [x_nonangle, sin θ_1, cos θ_1, ...]`` as a (1, D_aug) row.
        2. Pre-squash policy: RBF ``y = sf2 exp(-1/2 |z/ell - C/ell|^2) beta`` (squared
           distances by ``|a|^2 + |b|^2 - 2 a b^T``, clipped at 0, as
           :func:`core.kernels.se_kernel`); linear ``y = z A^T + b``.
        3. Squash ``u = u_max (9 sin y + sin 3y) / 8`` and clip to the bounds.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (len(self.state_names),):
            raise ValueError(
                f"state has shape {x.shape}, expected ({len(self.state_names)},) = "
                f"[{', '.join(self.state_names)}]"
            )
        if not np.all(np.isfinite(x)):
            raise ValueError(f"state {x.tolist()} has non-finite entries")
        # 1) augmented state
        theta = x[self._angles]
        z = np.empty((1, len(self.input_names)))
        z[0, : self._n0] = x[self._nonangle]
        z[0, self._n0 :: 2] = np.sin(theta)
        z[0, self._n0 + 1 :: 2] = np.cos(theta)
        # 2) pre-squash policy
        if self.policy_kind == "rbf":
            zs = z * self._il
            d2 = (zs * zs).sum(1)[:, None] + self._Xs2[None, :] - 2.0 * (zs @ self._Xs.T)
            np.maximum(d2, 0.0, out=d2)
            y = (self._sf2 * np.exp(-0.5 * d2)) @ self._beta
        else:
            y = z @ self._A.T + self._b
        # 3) squashing and bounds
        u = self.u_max * (9.0 * np.sin(y) + np.sin(3.0 * y)) / 8.0
        return np.clip(u.reshape(-1), self.u_min_bound, self.u_max_bound)


def load_policy_file(path: str | Path) -> ExportedPolicy:
    """Read an export file (written by ``pilco export``) and return its evaluator.

    Parameters
    ----------
    path : path-like

    Raises
    ------
    OSError
        The file cannot be read.
    ValueError
        Not JSON, or a bad field (named in the message; see :meth:`ExportedPolicy.from_dict`).
    """
    text = Path(path).read_text(encoding="utf-8")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"policy export {path}: not valid JSON ({e})") from None
    try:
        return ExportedPolicy.from_dict(doc)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


# ----------------------------------------------------------------------------- writing


def export_dict(
    policy_kind: str,
    parameters: Mapping[str, np.ndarray | float],
    *,
    state_names: Sequence[str],
    angle_indices: Sequence[int],
    input_names: Sequence[str],
    control_names: Sequence[str],
    u_max: Sequence[float],
    dt: float,
    source: Mapping[str, Any],
    pilco_version: str,
    created: str,
    bounds: tuple[Sequence[float], Sequence[float]] | None = None,
) -> dict[str, Any]:
    """The export document of a policy, checked by loading it (:meth:`ExportedPolicy.from_dict`).

    Parameters
    ----------
    policy_kind : {"rbf", "linear"}
    parameters : mapping of str to ndarray or float
        ``centres``, ``targets``, ``log_ell``, ``sf2``, ``sn2`` and ``beta`` (the weights
        ``(K + sn2 I)^{-1} targets``, e.g. :attr:`core.policy.RBFPolicy.weights`), or ``A``
        and ``b``.
    state_names, angle_indices, input_names, control_names : sequences
    u_max : sequence of float of length F
        Bounds of the sine squashing.
    dt : float
        Control period, s.
    source : mapping
        Where the policy came from (JSON values).
    pilco_version, created : str
    bounds : (u_min, u_max), optional
        Control bounds (default ``(-u_max, u_max)``).

    Returns
    -------
    dict
        JSON values only (floats as Python floats, which :func:`to_json` writes exactly).
    """
    u_max = [float(u) for u in u_max]
    lo, hi = bounds if bounds is not None else ([-u for u in u_max], u_max)
    doc = {
        "kind": EXPORT_KIND,
        "format_version": FORMAT_VERSION,
        "policy_kind": policy_kind,
        "parameters": {
            key: np.asarray(value, dtype=np.float64).tolist() for key, value in parameters.items()
        },
        "input": {
            "state_names": list(state_names),
            "angle_indices": [int(i) for i in angle_indices],
            "input_names": list(input_names),
        },
        "squashing": {"kind": "sine", "u_max": u_max},
        "control_names": list(control_names),
        "bounds": {"u_min": [float(u) for u in lo], "u_max": [float(u) for u in hi]},
        "dt": float(dt),
        "source": dict(source),
        "pilco_version": pilco_version,
        "created": created,
    }
    ExportedPolicy.from_dict(doc)
    return doc


def _dump(value: Any, indent: int) -> str:
    """JSON text with objects one key per line and each innermost list of numbers on one line."""
    pad = " " * indent
    if isinstance(value, Mapping) and value:
        items = [
            f"{pad}  {json.dumps(str(k))}: {_dump(v, indent + 2).lstrip()}"
            for k, v in value.items()
        ]
        return pad + "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, list) and value and isinstance(value[0], list):
        rows = [_dump(v, indent + 2) for v in value]
        return pad + "[\n" + ",\n".join(rows) + "\n" + pad + "]"
    return pad + json.dumps(value, allow_nan=False)


def to_json(doc: Mapping[str, Any]) -> str:
    """The text of an export file: indented JSON, numbers as Python's ``repr`` (exact)."""
    text = _dump(doc, 0) + "\n"
    json.loads(text)  # always valid JSON
    return text
