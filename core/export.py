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

    controller = policy.guarded()   # a file with a guard (version 2): one trial under it
    u = controller(x)               # the backup's control once the guard has objected

File format (``kind = "pilco.policy-export"``, ``format_version`` 1 and 2)
------------------------------------------------------------------------
One JSON object; every number a JSON number written with Python's ``repr`` (which parses back
to the same float64), arrays as nested lists (row-major):

* ``kind`` = ``"pilco.policy-export"``; ``format_version`` = 1 (2 with ``guard``, below);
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

Version 2 adds ``guard``, the online guard of the run (README "Safety"), so that the robot's
computer can run it beside the policy (``pilco export --guard``, :class:`ExportedGuard`):

* ``threshold`` (in (0, 1)) and ``lookahead`` (>= 1), as ``safety.guard``;
* ``model``: the GP of the iteration, ``support`` (n, D_in) (the training inputs of a full GP,
  the pseudo-inputs of a sparse one), ``beta`` (E, n), ``iK`` (E, n, n), ``log_ell``
  (E, D_in), ``sf2`` (E,) and ``sn2`` (E,), with D_in = D_aug + F inputs (the augmented state
  and the controls) and E = D outputs (the change of each state);
* ``box``: ``A`` (K, N) on the extended state ``e = [x, sin θ_1, cos θ_1, ...]`` (N = D + 2
  angles), ``low`` and ``high`` (K,; ``null`` for a missing bound) and ``names`` (K);
* ``backup``: ``kind`` ``"zero"`` or ``"damping"`` and ``terms``, a list of ``{"state",
  "gain"}``: ``u = -Σ gain · x[state]`` on every control, clipped to the bounds.

Any array may also be written packed, as ``{"dtype": "<f8", "shape": [...], "base64": ...}``
(its little-endian float64 bytes in base64: exact, and about half the size of decimal
text); the writer packs the guard's model arrays (the n x n matrices are most of the file).
A file without a guard is written as version 1, which the evaluators of earlier pilco
versions read; one with a guard as version 2, which they refuse rather than run the policy
without its guard.

Loading (:meth:`ExportedPolicy.from_dict`) checks every field and raises a
:class:`ValueError` that names the first bad one (e.g. ``parameters.beta``).
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "EXPORT_KIND",
    "ExportedGuard",
    "ExportedPolicy",
    "FORMAT_VERSION",
    "GuardedController",
    "box_risk",
    "export_dict",
    "extended_moments",
    "guard_dict",
    "load_policy_file",
    "one_step_risk",
    "packed_array",
    "point_arrays",
    "point_prediction",
    "to_json",
]

#: The file's ``kind``.
EXPORT_KIND = "pilco.policy-export"
#: The newest format version this module writes and reads (2: with a guard; a file without
#: one is written as version 1).
FORMAT_VERSION = 2
#: The versions this module reads.
_READABLE = (1, 2)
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
    if isinstance(value, Mapping):
        return _unpack(value, ndim, name)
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


def packed_array(a: np.ndarray) -> dict[str, Any]:
    """``a`` as a packed array (module docstring): exact, and smaller than decimal text."""
    a = np.ascontiguousarray(a, dtype="<f8")
    return {
        "dtype": "<f8",
        "shape": list(a.shape),
        "base64": base64.b64encode(a.tobytes()).decode("ascii"),
    }


def _unpack(value: Mapping[str, Any], ndim: int, name: str) -> np.ndarray:
    """A packed array of ``ndim`` dimensions and finite values as float64, or a ValueError."""
    if set(value) != {"dtype", "shape", "base64"} or value["dtype"] != "<f8":
        raise ValueError(
            f"policy export: {name} must be a nested list of numbers or a packed array "
            '{"dtype": "<f8", "shape": [...], "base64": "..."}'
        )
    dims = value["shape"]
    if not (
        isinstance(dims, list)
        and len(dims) == ndim
        and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims)
    ):
        raise ValueError(f"policy export: {name}.shape must be {ndim} non-negative integers")
    try:
        raw = base64.b64decode(str(value["base64"]), validate=True)
    except ValueError:
        raise ValueError(f"policy export: {name}.base64 is not valid base64") from None
    if len(raw) != 8 * math.prod(dims):
        raise ValueError(
            f"policy export: {name} holds {len(raw)} bytes, expected 8 x {math.prod(dims)} "
            f"for shape {tuple(dims)}"
        )
    a = np.frombuffer(raw, dtype="<f8").astype(np.float64).reshape(dims)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"policy export: {name} has non-finite values")
    return a


def _names(value: Any, name: str) -> tuple[str, ...]:
    if not (value and isinstance(value, list) and all(isinstance(s, str) and s for s in value)):
        raise ValueError(f"policy export: {name} must be a non-empty list of non-empty strings")
    if len(set(value)) != len(value):
        raise ValueError(f"policy export: {name} has duplicate names")
    return tuple(value)


def _sizes(
    arrays: Mapping[str, np.ndarray],
    shapes: Mapping[str, tuple[str, ...]],
    sizes: dict,
    where: str = "parameters.",
    meaning: str = "",
):
    """Bind the symbols of ``shapes`` (some known in ``sizes``); raise naming the array
    (``where + key``), with ``meaning`` (what the symbols stand for) appended."""
    for key, want in shapes.items():
        got = arrays[key].shape
        for sym, n in zip(want, got, strict=True):
            sizes.setdefault(sym, n)
        bound = tuple(sizes[s] for s in want)
        if got != bound:
            known = ", ".join(f"{s} = {sizes[s]}" for s in want)
            raise ValueError(
                f"policy export: {where}{key} has shape {got}, expected "
                f"({', '.join(want)}) = {bound} ({known}){meaning}"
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
        5. ``guard`` (version 2 only): :class:`ExportedGuard`.
        """
        # 1) header
        kind = _field(doc, "kind", "")
        if kind != EXPORT_KIND:
            raise ValueError(f"policy export: kind is {kind!r}, expected {EXPORT_KIND!r}")
        version = _field(doc, "format_version", "")
        if not (isinstance(version, int) and not isinstance(version, bool)):
            raise ValueError(f"policy export: format_version {version!r} is not an integer")
        if version not in _READABLE:
            newer = " (written by a newer pilco)" if version > FORMAT_VERSION else ""
            raise ValueError(
                f"policy export: format_version {version}{newer}; this evaluator reads versions "
                f"{' and '.join(map(str, _READABLE))}"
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
        # 5) the online guard
        if (version == 2) != ("guard" in doc):
            raise ValueError(
                "policy export: format_version 2 files hold a guard and version 1 files none; "
                f"this one is version {version} {'without' if version == 2 else 'with'} a guard"
            )
        self.guard: ExportedGuard | None = (
            ExportedGuard(doc["guard"], self) if version == 2 else None
        )

    def augment(self, x: np.ndarray) -> np.ndarray:
        """The augmented state ``[x_nonangle, sin θ_1, cos θ_1, ...]`` of shape (D_aug,)."""
        theta = x[self._angles]
        z = np.empty(len(self.input_names))
        z[: self._n0] = x[self._nonangle]
        z[self._n0 :: 2] = np.sin(theta)
        z[self._n0 + 1 :: 2] = np.cos(theta)
        return z

    def guarded(self) -> GuardedController:
        """A controller for one trial: this policy under its guard (:class:`GuardedController`).

        Raises
        ------
        ValueError
            The file has no guard (exported without ``--guard``).
        """
        if self.guard is None:
            raise ValueError(
                "this policy export has no guard: export it with `pilco export RUN --guard` "
                "from a run whose config enables safety.guard"
            )
        return GuardedController(self)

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
        guard = (
            ""
            if self.guard is None
            else f", guard=(n={self.guard.n_support}, threshold={self.guard.threshold:g}, "
            f"lookahead={self.guard.lookahead})"
        )
        return (
            f"ExportedPolicy({self.policy_kind}{n_b}, states={list(self.state_names)}, "
            f"controls={list(self.control_names)}, dt={self.dt:g}{guard})"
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
        x = self.check_state(x)
        # 1) augmented state
        z = self.augment(x)[None, :]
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

    def check_state(self, x: np.ndarray) -> np.ndarray:
        """``x`` as a float64 array of shape (D,), or a ValueError (wrong shape, non-finite)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (len(self.state_names),):
            raise ValueError(
                f"state has shape {x.shape}, expected ({len(self.state_names)},) = "
                f"[{', '.join(self.state_names)}]"
            )
        if not np.all(np.isfinite(x)):
            raise ValueError(f"state {x.tolist()} has non-finite entries")
        return x


#: The guard's model arrays with their symbolic shapes (n support points, D_in = D_aug + F
#: inputs, E = D outputs).
_GUARD_MODEL: dict[str, tuple[str, ...]] = {
    "support": ("n", "D_in"),
    "beta": ("E", "n"),
    "iK": ("E", "n", "n"),
    "log_ell": ("E", "D_in"),
    "sf2": ("E",),
    "sn2": ("E",),
}
_SQRT1_2 = math.sqrt(0.5)


def point_arrays(
    support: np.ndarray, log_ell: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`point_prediction` needs of a GP's support, computed once per model.

    Parameters
    ----------
    support : ndarray of shape (n, D_in)
    log_ell : ndarray of shape (E, D_in)

    Returns
    -------
    centre : ndarray of shape (D_in,)
        The support's mean (inputs are centred on it, as :func:`core.gp.predict` does).
    inv_ell : ndarray of shape (E, D_in)
    Xs : ndarray of shape (E, n, D_in)
        Per output the centred support over the length scales.
    sq : ndarray of shape (E, n)
        Their squared norms.
    """
    centre = support.mean(axis=0)
    inv_ell = np.exp(-np.asarray(log_ell, dtype=float))
    Xs = (support - centre)[None, :, :] * inv_ell[:, None, :]
    return centre, inv_ell, Xs, np.einsum("end,end->en", Xs, Xs)


def point_prediction(
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    sf2: np.ndarray,
    beta: np.ndarray,
    iK: np.ndarray,
    q: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """GP mean and latent variance of every output at one input (docs/maths.md §gp-model).

    ``mean_a = k_a^T β_a``, ``var_a = α_a² - k_a^T iK_a k_a`` with ``k_a`` the SE kernel of
    ``q`` against the support (squared distances as ``|a|² + |b|² - 2 a·b``, clipped at 0):
    :func:`core.gp.predict` at a point, batched over the outputs. The host's guard
    (:class:`core.safety.OnlineGuard`) and the exported one both call it.

    Parameters
    ----------
    arrays : tuple
        :func:`point_arrays` of the model.
    sf2 : ndarray of shape (E,)
    beta : ndarray of shape (E, n)
    iK : ndarray of shape (E, n, n)
    q : ndarray of shape (D_in,)

    Returns
    -------
    mean, var : ndarrays of shape (E,)
    """
    centre, inv_ell, Xs, sq = arrays
    xs = (q - centre)[None, :] * inv_ell  # (E, D_in)
    d2 = sq - 2.0 * np.einsum("end,ed->en", Xs, xs) + (xs * xs).sum(1)[:, None]
    k = sf2[:, None] * np.exp(-0.5 * np.maximum(d2, 0.0))  # (E, n)
    mean = np.einsum("en,en->e", k, beta)
    ik = np.matmul(iK, k[:, :, None])[:, :, 0]
    var = np.maximum(sf2 - np.einsum("en,en->e", ik, k), 0.0)
    return mean, var


def extended_moments(
    m: np.ndarray, var: np.ndarray, angle_indices: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of ``e = [x, sin θ_1, cos θ_1, ...]`` for ``x ~ N(m, diag(var))``.

    Under a diagonal covariance each angle ``θ ~ N(μ, v)`` is independent of every other entry,
    and with ``e_1 = e^{-v/2}``, ``e_4 = e^{-2v}`` (docs/maths.md §state-constraints-safepilco,
    the trig block's formulas at a diagonal input covariance):
    ``E sin θ = e_1 sin μ``, ``E cos θ = e_1 cos μ``, ``E sin² θ = (1 - e_4 cos 2μ)/2``,
    ``E cos² θ = (1 + e_4 cos 2μ)/2``, ``E sin θ cos θ = e_4 sin 2μ / 2``,
    ``cov[θ, sin θ] = v e_1 cos μ``, ``cov[θ, cos θ] = -v e_1 sin μ``.

    Parameters
    ----------
    m, var : ndarrays of shape (D,)
    angle_indices : sequence of int

    Returns
    -------
    m_e : ndarray of shape (D + 2 A,)
    s_e : ndarray of shape (D + 2 A, D + 2 A)
    """
    D = m.size
    m_e = np.concatenate([m, np.zeros(2 * len(angle_indices))])
    s_e = np.zeros((m_e.size, m_e.size))
    s_e[:D, :D] = np.diag(var)
    for j, i in enumerate(angle_indices):
        mu, v = m[i], var[i]
        e1, e4 = math.exp(-0.5 * v), math.exp(-2.0 * v)
        si, co = D + 2 * j, D + 2 * j + 1
        m_e[si], m_e[co] = e1 * math.sin(mu), e1 * math.cos(mu)
        s_e[si, si] = 0.5 * (1.0 - e4 * math.cos(2.0 * mu)) - m_e[si] ** 2
        s_e[co, co] = 0.5 * (1.0 + e4 * math.cos(2.0 * mu)) - m_e[co] ** 2
        s_e[si, co] = s_e[co, si] = 0.5 * e4 * math.sin(2.0 * mu) - m_e[si] * m_e[co]
        s_e[i, si] = s_e[si, i] = v * e1 * math.cos(mu)
        s_e[i, co] = s_e[co, i] = -v * e1 * math.sin(mu)
    return m_e, s_e


def box_risk(
    A: np.ndarray, low: np.ndarray, high: np.ndarray, m: np.ndarray, s: np.ndarray
) -> float:
    """``1 - P(e in box)`` for ``e ~ N(m, s)``, the box ``low_k <= a_k^T e <= high_k`` taken as
    the product of its marginals (as :class:`core.safety.BoxConstraints`), keeping the digits
    of a small risk: per constraint :func:`_log_inside` of the marginal's standardised bounds
    (a zero-variance marginal is an indicator), ``1 - P = -expm1(Σ_k log P_k)``.

    Parameters
    ----------
    A : ndarray of shape (K, N)
    low, high : ndarrays of shape (K,)
        Bounds (``±inf`` for none).
    m : ndarray of shape (N,)
    s : ndarray of shape (N, N)
    """
    mu_k = A @ m
    sd_k = np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", A, s, A), 0.0))
    log_p = 0.0
    for k in range(A.shape[0]):
        lo, hi, mk, sk = low[k], high[k], mu_k[k], sd_k[k]
        if sk > 0:
            log_p += _log_inside((lo - mk) / sk, (hi - mk) / sk)
        elif not lo <= mk <= hi:
            log_p = -math.inf
    return float(-math.expm1(log_p))


def one_step_risk(
    point: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    model: Mapping[str, np.ndarray],
    box: tuple[np.ndarray, np.ndarray, np.ndarray],
    angle_indices: Sequence[int],
    x: np.ndarray,
    q: np.ndarray,
) -> tuple[np.ndarray, float]:
    """The online guard's step: the mean next state from ``x`` and its risk of leaving the box.

    Both guards call it (:class:`core.safety.OnlineGuard` on the host, :class:`ExportedGuard`
    on the robot's computer).

    Parameters
    ----------
    point : tuple
        :func:`point_arrays` of the model's support and length scales.
    model : mapping
        ``sf2``, ``sn2`` (E,), ``beta`` (E, n), ``iK`` (E, n, n).
    box : (A, low, high)
        The box on the extended state.
    angle_indices : sequence of int
    x : ndarray of shape (D,)
        The (measured or predicted mean) state.
    q : ndarray of shape (D_in,)
        The GP input ``[augment(x), u]``.

    Returns
    -------
    m1 : ndarray of shape (D,)
        The mean next state ``x + μ``.
    p : float
        ``1 - P(x' in box)`` under ``x' ~ N(x + μ, diag(var + σ_ε²))``.

    Steps
    -----
    1) the GP at the point ``q`` (:func:`point_prediction`), plus its noise: independent GPs
       at a deterministic input give a diagonal covariance;
    2) the extended state's moments (:func:`extended_moments`);
    3) the box's risk (:func:`box_risk`).
    """
    # 1) the model at a point
    mean, var = point_prediction(point, model["sf2"], model["beta"], model["iK"], q)
    var = var + model["sn2"]
    m1 = x + mean
    # 2) the extended state
    m_e, s_e = extended_moments(m1, var, angle_indices)
    # 3) the box
    return m1, box_risk(*box, m_e, s_e)


def _cdf(t: float) -> float:
    """The standard normal CDF Φ(t), accurate (relatively) in its lower tail."""
    return 0.5 * math.erfc(-t * _SQRT1_2)


def _log_inside(alpha: float, beta: float) -> float:
    """``log(Φ(β) - Φ(α))`` for ``α < β`` (either infinite), without losing small tails.

    The mass outside, ``Φ(α) + Φ(-β)``, is a sum of two lower tails (each relatively
    accurate), so ``log1p`` of minus it keeps a small violation probability's digits; where it
    is above 1/2 the inside mass is formed directly, on the side of the mean where Φ is small.
    """
    outside = _cdf(alpha) + _cdf(-beta)
    if outside < 0.5:
        return math.log1p(-outside)
    p = _cdf(-alpha) - _cdf(-beta) if alpha > 0 else _cdf(beta) - _cdf(alpha)
    return math.log(p) if p > 0 else -math.inf


class ExportedGuard:
    """The online guard of an exported policy, numpy only (README "Safety", module docstring).

    The computation of :class:`core.safety.OnlineGuard`, from the file's arrays and with the
    policy's own augmentation and bounds: each step is :func:`one_step_risk` (the GP at
    ``[augment(x), u]``, the next state ``N(x + μ, diag(var + σ_ε²))``, the exact moments of
    its extended state and the box's probability as the product of the marginals, with
    ``math.erfc``), the function the host's guard calls too. ``pilco export --guard`` checks
    the two against each other before it writes the file (the round trip of the arrays).

    Attributes
    ----------
    threshold : float
    lookahead : int
    constraint_names : tuple of str
    backup_kind : {"zero", "damping"}
    backup_terms : tuple of (int, float)
        ``(state index, gain)`` of the damping law.
    n_support : int
        Support points of the model (its training inputs, or pseudo-inputs).
    """

    def __init__(self, doc: Mapping[str, Any], policy: ExportedPolicy) -> None:
        """Validate the ``guard`` section against ``policy``'s names and sizes.

        Steps
        -----
        1. ``threshold``, ``lookahead``.
        2. ``model``: the arrays and their shapes (E = D outputs, D_in = D_aug + F inputs).
        3. ``box``: ``A`` on the extended state, the bounds (``null``: infinite), the names.
        4. ``backup``: the kind and its terms on named states.
        5. Precompute the scaled, centred support and its squared norms (as the host guard).
        """
        where = "guard."
        # 1) threshold, lookahead
        thr = _field(doc, "threshold", where)
        if not (_is_number(thr) and 0 < thr < 1):
            raise ValueError(f"policy export: guard.threshold must be in (0, 1), got {thr!r}")
        look = _field(doc, "lookahead", where)
        if not (isinstance(look, int) and not isinstance(look, bool) and look >= 1):
            raise ValueError(
                f"policy export: guard.lookahead must be an integer >= 1, got {look!r}"
            )
        self.threshold = float(thr)
        self.lookahead = int(look)
        self._policy = policy
        # 2) the model
        model = _field(doc, "model", where)
        if not isinstance(model, Mapping):
            raise ValueError("policy export: guard.model must be an object")
        arrays = {
            key: _numbers(_field(model, key, "guard.model."), len(want), f"guard.model.{key}")
            for key, want in _GUARD_MODEL.items()
        }
        sizes = {"E": policy.D, "D_in": policy.D_aug + policy.F}
        _sizes(
            arrays,
            _GUARD_MODEL,
            sizes,
            "guard.model.",
            " (E: one output per state; D_in: the augmented state and the controls)",
        )
        if arrays["support"].shape[0] == 0:
            raise ValueError("policy export: guard.model.support has no points")
        if not (np.all(arrays["sf2"] > 0) and np.all(arrays["sn2"] >= 0)):
            raise ValueError("policy export: guard.model.sf2 must be positive, sn2 non-negative")
        # 3) the box
        box = _field(doc, "box", where)
        N = policy.D + 2 * len(policy.angle_indices)
        A = _numbers(_field(box, "A", "guard.box."), 2, "guard.box.A")
        if A.ndim != 2 or A.shape[1] != N or A.shape[0] == 0 or np.any(np.all(A == 0, axis=1)):
            raise ValueError(
                f"policy export: guard.box.A must be K >= 1 non-zero rows of N = {N} (the "
                f"extended state: {policy.D} states, then sin and cos of each angle), got shape "
                f"{A.shape}"
            )
        K = A.shape[0]

        def bound(key: str, missing: float) -> np.ndarray:
            raw = _field(box, key, "guard.box.")
            if not (
                isinstance(raw, list)
                and len(raw) == K
                and all(v is None or (_is_number(v) and math.isfinite(v)) for v in raw)
            ):
                raise ValueError(
                    f"policy export: guard.box.{key} must be a list of {K} finite numbers or "
                    "nulls (null: no bound on that side)"
                )
            return np.array([missing if v is None else float(v) for v in raw])

        low, high = bound("low", -math.inf), bound("high", math.inf)
        if not np.all(low < high):
            raise ValueError("policy export: guard.box: every low must be below its high")
        names = _names(_field(box, "names", "guard.box."), "guard.box.names")
        if len(names) != K:
            raise ValueError(f"policy export: guard.box.names must have {K} names")
        # 4) the backup law
        backup = _field(doc, "backup", where)
        kind = _field(backup, "kind", "guard.backup.")
        terms = _field(backup, "terms", "guard.backup.")
        if kind not in ("zero", "damping") or not isinstance(terms, list):
            raise ValueError(
                "policy export: guard.backup must have kind 'zero' or 'damping' and a list of terms"
            )
        parsed = []
        for j, term in enumerate(terms):
            name = _field(term, "state", f"guard.backup.terms[{j}].")
            gain = _field(term, "gain", f"guard.backup.terms[{j}].")
            if name not in policy.state_names or not (_is_number(gain) and math.isfinite(gain)):
                raise ValueError(
                    f"policy export: guard.backup.terms[{j}] must name a state of "
                    f"{list(policy.state_names)} and a finite gain, got {dict(term)!r}"
                )
            parsed.append((policy.state_names.index(name), float(gain)))
        if (kind == "damping") != bool(parsed):
            raise ValueError("policy export: guard.backup: 'damping' needs terms, 'zero' none")
        for a in (*arrays.values(), A, low, high):
            a.setflags(write=False)
        self.model = arrays
        self.A, self.low, self.high, self.constraint_names = A, low, high, names
        self.backup_kind: str = kind
        self.backup_terms: tuple[tuple[int, float], ...] = tuple(parsed)
        self.n_support = int(arrays["support"].shape[0])
        # 5) precomputation of the point prediction
        self._point_arrays = point_arrays(arrays["support"], arrays["log_ell"])

    def backup(self, x: np.ndarray) -> np.ndarray:
        """The backup's control at ``x``: ``-Σ gain · x[state]`` on every control, clipped."""
        F = self._policy.F
        u = np.full(F, -sum(g * x[i] for i, g in self.backup_terms), dtype=float)
        return np.clip(u, self._policy.u_min_bound, self._policy.u_max_bound)

    def _point(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GP mean and latent variance of every output at the input ``q`` (D_in,)."""
        m = self.model
        return point_prediction(self._point_arrays, m["sf2"], m["beta"], m["iK"], q)

    def _step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        """The mean next state from ``x`` under ``u`` and ``1 - P(next state in box)``
        (:func:`one_step_risk` at ``[augment(x), u]``)."""
        q = np.concatenate([self._policy.augment(x), u])
        return one_step_risk(
            self._point_arrays,
            self.model,
            (self.A, self.low, self.high),
            self._policy.angle_indices,
            x,
            q,
        )

    def violation_probability(self, x: np.ndarray, u: np.ndarray) -> float:
        """The risk of applying the control ``u`` at the measured state ``x``.

        As :meth:`core.safety.OnlineGuard.violation_probability`: ``lookahead`` = 1, the
        probability that the next state leaves the box; k > 1, the largest such one-step
        probability along the model's mean path with the backup in control after ``u``.

        Parameters
        ----------
        x : ndarray of shape (D,)
        u : ndarray of shape (F,)
        """
        x = self._policy.check_state(x)
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape != (self._policy.F,) or not np.all(np.isfinite(u)):
            raise ValueError(f"control {u.tolist()} must be {self._policy.F} finite numbers")
        x, p = self._step(x, u)
        for _ in range(self.lookahead - 1):
            x, pj = self._step(x, self.backup(x))
            p = max(p, pj)
        return p

    def unsafe(self, x: np.ndarray, u: np.ndarray) -> tuple[bool, float]:
        """Whether the violation probability exceeds :attr:`threshold`, and that probability."""
        p = self.violation_probability(x, u)
        return p > self.threshold, p


class GuardedController:
    """One trial of an exported policy under its guard: ``u = controller(x)`` step by step.

    Before each control the guard judges the policy's control at the measured state; once it
    finds it unsafe, the backup gives every control to the end of the trial, as in
    ``pilco rollout`` (:func:`core.rollout.run_safe_trial`). Call :meth:`reset` (or make a new
    one with :meth:`ExportedPolicy.guarded`) before the next trial.

    Attributes
    ----------
    takeover : tuple of (int, float) or None
        ``(step, violation probability)`` of the takeover, None while the policy is in control.
    """

    def __init__(self, policy: ExportedPolicy) -> None:
        if policy.guard is None:
            raise ValueError("GuardedController needs a policy export with a guard")
        self._policy = policy
        self._guard = policy.guard
        self.reset()

    def reset(self) -> None:
        """Start a new trial: the policy in control, step 0."""
        self.takeover: tuple[int, float] | None = None
        self._t = 0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The control to apply at the measured state ``x`` (D,), of shape (F,)."""
        u = self._policy(x)
        if self.takeover is None:
            unsafe, p = self._guard.unsafe(x, u)
            if unsafe:
                self.takeover = (self._t, p)
        if self.takeover is not None:
            u = self._guard.backup(np.asarray(x, dtype=np.float64))
        self._t += 1
        return u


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
    guard: Mapping[str, Any] | None = None,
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
    guard : mapping, optional
        The online guard (:func:`guard_dict`); with it the file is format version 2.

    Returns
    -------
    dict
        JSON values only (floats as Python floats, which :func:`to_json` writes exactly).
    """
    u_max = [float(u) for u in u_max]
    lo, hi = bounds if bounds is not None else ([-u for u in u_max], u_max)
    doc = {
        "kind": EXPORT_KIND,
        "format_version": 1 if guard is None else 2,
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
    if guard is not None:
        doc["guard"] = dict(guard)
    ExportedPolicy.from_dict(doc)
    return doc


def guard_dict(
    model: Any,
    box: Any,
    *,
    threshold: float,
    lookahead: int,
    backup_terms: Sequence[tuple[str, float]] = (),
) -> dict[str, Any]:
    """The ``guard`` section of an export document (module docstring).

    Parameters
    ----------
    model : core.gp.SEModel
        The GP (full or sparse), read through its attributes ``support`` (n, D_in) (training
        inputs or pseudo-inputs), ``beta`` (E, n), ``iK`` (E, n, n), ``log_ell`` (E, D_in),
        ``sf2`` and ``sn2`` (E,) (so that this module needs no import of it).
    box : core.safety.BoxConstraints
        Read through ``A`` (K, N) on the extended state, ``low``, ``high`` (K,; ``±inf`` for
        none, written as ``null``) and ``names``.
    threshold : float
    lookahead : int
    backup_terms : sequence of (state name, gain)
        The damping law ``u = -Σ gain · x[state]``; empty for the zero backup.

    Returns
    -------
    dict
        JSON values; the model's arrays packed (:func:`packed_array`), the rest as lists.
    """
    return {
        "threshold": float(threshold),
        "lookahead": int(lookahead),
        "model": {
            **{key: packed_array(getattr(model, key)) for key in ("support", "beta", "iK")},
            "log_ell": packed_array(model.log_ell),
            "sf2": np.asarray(model.sf2, dtype=np.float64).tolist(),
            "sn2": np.asarray(model.sn2, dtype=np.float64).tolist(),
        },
        "box": {
            "A": np.asarray(box.A, dtype=np.float64).tolist(),
            "low": [None if math.isinf(v) else float(v) for v in box.low],
            "high": [None if math.isinf(v) else float(v) for v in box.high],
            "names": list(box.names),
        },
        "backup": {
            "kind": "damping" if backup_terms else "zero",
            "terms": [{"state": str(n), "gain": float(g)} for n, g in backup_terms],
        },
    }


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
