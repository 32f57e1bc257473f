"""From the ``[system]`` config section to a :class:`core.systems.base.System` object.

* ``kind = "mujoco"``: a packaged scenario, built by :func:`core.systems.make_system`.
* ``kind = "python"``: ``entry = "package.module:Class"``, a class of your own (e.g. one that
  drives a real machine). It must be importable (installed, or on ``PYTHONPATH``) and is
  called as ``Class(dt=..., init_mean=..., init_std=..., noise_std=..., **params)`` with the
  config's values (arrays of shape (D,), ``noise_std`` a float or an array) and each entry of
  the ``[system.params]`` table as one more keyword argument (masses, lengths, limits, a
  port); the class checks those and raises :class:`core.systems.base.ParamError` (or a
  ``ValueError``) for a bad one. The object must implement the protocol of
  :mod:`core.systems.base`. ``examples/heavy_pendulum.py`` is one.
* ``kind = "gymnasium"``: ``id = "Pendulum-v1"``, a Gymnasium environment with a Box action
  space, wrapped by :class:`core.systems.gym_system.GymSystem` with the named
  ``observation`` map or the config's ``observation_map``; needs the optional extra
  (``pip install -e '.[gym]'``).

Either way the built system is checked against the whole config
(:func:`check_config_against_system`, :func:`pilco_cli.build.check_compatible`), so vector
lengths, state names, ``dt`` mismatches and a cost or policy the system cannot have (a tip
cost without its angle or ``x``, a ``cost.length`` other than the system's
``pole_length``, ``cost.lengths`` other than its ``link_lengths``) are reported as
configuration errors before any trial runs.
"""

from __future__ import annotations

import importlib
import inspect
import math
import numbers

import numpy as np

from core.systems.base import ParamError, System
from pilco_cli.build import check_compatible
from pilco_cli.config import Config
from pilco_cli.errors import UserError

__all__ = ["build_system", "check_config_against_system", "policy_input_dim", "scenario_name"]

# Relative tolerance between the config's dt and the system's dt.
_DT_RTOL = 1e-9


def scenario_name(config: Config) -> str:
    """The scenario's name for trial metadata: the MuJoCo name, the python entry or
    ``gymnasium:ID``."""
    sc = config.system
    if sc.kind == "gymnasium":
        return f"gymnasium:{sc.id}"
    return sc.name if sc.kind == "mujoco" else sc.entry


def policy_input_dim(system: System) -> int:
    """Dimension of the policy input: non-angle states, then (sin, cos) per angle."""
    return len(system.state_names) + len(system.angle_indices)


def _load_entry(entry: str, source: str) -> type:
    module_name, _, class_name = entry.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise UserError(
            f"{source}: system.entry = {entry!r}: cannot import module {module_name!r} ({e}); "
            "install it or put its directory on PYTHONPATH"
        ) from None
    cls = getattr(module, class_name, None)
    if cls is None:
        raise UserError(
            f"{source}: system.entry = {entry!r}: module {module_name!r} has no {class_name!r}"
        )
    return cls


def _angle_problems(system: object, D: int) -> list[str]:
    """Check ``system.angle_indices`` and make it a tuple of int (what is wrong, or [])."""
    raw = system.angle_indices
    try:
        items = list(raw)
    except TypeError:
        return [f"angle_indices must be a tuple of state indices, got {raw!r}"]
    if not all(isinstance(i, numbers.Integral) and not isinstance(i, bool) for i in items):
        bad = next(i for i in items if not isinstance(i, numbers.Integral) or isinstance(i, bool))
        return [
            f"angle_indices must hold integer state indices (any integral type, e.g. int or "
            f"numpy.int64), got {bad!r} of type {type(bad).__name__}"
        ]
    indices = tuple(int(i) for i in items)
    if not all(0 <= i < D for i in indices):
        return [f"angle_indices {list(indices)} must index the {D} states (0 to {D - 1})"]
    if len(set(indices)) != len(indices):
        return [f"angle_indices {list(indices)} name a state twice"]
    if raw != indices or type(raw) is not tuple or any(type(i) is not int for i in raw):
        try:  # one form from here on (JSON artifacts, index arithmetic)
            system.angle_indices = indices
        except AttributeError:
            return [f"angle_indices {raw!r} must be a tuple of int (it cannot be set to one)"]
    return []


def _check_protocol(system: object, what: str) -> None:
    """Check that ``system`` implements :class:`System` with consistent attribute values."""
    missing = [
        name
        for name in (
            "dt",
            "state_names",
            "control_names",
            "angle_indices",
            "u_max",
            "reset",
            "step",
        )
        if not hasattr(system, name)
    ]
    if missing:
        raise UserError(
            f"{what} does not implement the system protocol (core.systems.base.System): it "
            f"lacks {', '.join(missing)}"
        )
    problems = []
    if not callable(system.reset) or not callable(system.step):
        problems.append("reset and step must be methods")
    names = (system.state_names, system.control_names)
    if not all(isinstance(n, tuple) and n and all(isinstance(s, str) for s in n) for n in names):
        problems.append("state_names and control_names must be non-empty tuples of str")
    elif len(set(system.state_names)) != len(system.state_names):
        problems.append(f"state_names {system.state_names} are not distinct")
    else:
        D, F = len(system.state_names), len(system.control_names)
        problems += _angle_problems(system, D)
        u_max = np.asarray(system.u_max)
        if u_max.shape != (F,) or not np.all(np.isfinite(u_max)) or not np.all(u_max > 0):
            problems.append(f"u_max must be {F} positive finite bounds, got {system.u_max!r}")
    if not (isinstance(system.dt, int | float) and math.isfinite(system.dt) and system.dt > 0):
        problems.append(f"dt must be a positive number of seconds, got {system.dt!r}")
    if problems:
        raise UserError(f"{what} breaks the system protocol: {'; '.join(problems)}")


def _gym_system(config: Config, kwargs: dict, source: str) -> System:
    """The configured Gymnasium environment as a :class:`~core.systems.gym_system.GymSystem`.

    Raises
    ------
    UserError
        If gymnasium is not installed, cannot make the environment, or the environment does
        not fit the [system] settings (action space, observation size, dt).

    Steps
    -----
    1. Make the environment (:func:`core.systems.gym_system.make_env`).
    2. Wrap it with the named or configured observation map.
    """
    from core.systems.gym_system import GymSystem, ObservationMap, ObsSlot, make_env

    sc = config.system
    # 1) the environment
    try:
        env = make_env(sc.id)
    except (ImportError, ValueError) as e:
        raise UserError(f"{source}: system.id = {sc.id!r}: {e}") from None
    # 2) wrap it
    try:
        observation = sc.observation
        if sc.observation_map is not None:
            observation = ObservationMap(
                tuple(ObsSlot(**slot.model_dump()) for slot in sc.observation_map)
            )
        return GymSystem(
            env,
            observation,
            init=sc.init or "env",
            control_names=sc.control_names,
            **kwargs,
        )
    except ValueError as e:
        env.close()
        raise UserError(
            f"{source}: Gymnasium environment {sc.id!r} does not fit the [system] settings: {e}"
        ) from None


def _python_system(cls: type, kwargs: dict, params: dict, source: str) -> System:
    """``cls(**kwargs, **params)``: a user's class with the config's keywords and parameters.

    Raises
    ------
    UserError
        If the class takes no keyword of that name (``system.params.NAME``), cannot be
        called with the keywords, or rejects a parameter (:class:`ParamError`, named
        ``system.params.NAME``) or the settings (any other ``ValueError``).

    Steps
    -----
    1. Check every parameter's name against the class's signature.
    2. Bind all keywords (a missing required argument is an error naming it).
    3. Call the class, turning its ParamError / ValueError into one message.
    """
    name = cls.__name__
    what = f"system.entry = '{cls.__module__}:{name}'"
    # 1) names
    try:
        signature = inspect.signature(cls)
    except (TypeError, ValueError) as e:
        raise UserError(f"{source}: {what} cannot be inspected as a class: {e}") from None
    keywords = [
        p.name
        for p in signature.parameters.values()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in kwargs
    ]
    takes_any = any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values())
    for key in params:
        if not takes_any and key not in keywords:
            known = ", ".join(keywords) or "none"
            raise UserError(
                f"{source}: system.params.{key}: {name} takes no parameter {key!r} (its "
                f"parameters: {known})"
            )
    # 2) bind
    try:
        signature.bind(**kwargs, **params)
    except TypeError as e:
        raise UserError(
            f"{source}: {what} cannot be called as {name}(dt=..., init_mean=..., "
            f"init_std=..., noise_std=...{', ' if params else ''}{', '.join(params)}): {e} "
            "(its own parameters go in [system.params])"
        ) from None
    # 3) call
    try:
        return cls(**kwargs, **params)
    except ParamError as e:
        value = f" = {params[e.name]!r}" if e.name in params else ""
        where = "" if e.name in params else f" (not set in [system.params]: {name}'s default)"
        raise UserError(f"{source}: system.params.{e.name}{value}: {e.reason}{where}") from None
    except ValueError as e:
        raise UserError(f"{source}: {what} rejects the [system] settings: {e}") from None


def check_config_against_system(config: Config, system: System, source: str) -> None:
    """Check the config's vectors and names against the built system.

    Raises
    ------
    UserError
        Naming every key whose length or names do not fit the system's D states, F controls
        and policy input dimension.
    """
    names = system.state_names
    D = len(names)
    sc, problems = config.system, []
    if len(sc.init_mean) != D:  # init_std and noise_std lengths equal init_mean's (config)
        problems.append(
            f"system.init_mean and system.init_std have {len(sc.init_mean)} entries but the "
            f"system has {D} states [{', '.join(names)}]"
        )
    if not math.isclose(system.dt, sc.dt, rel_tol=_DT_RTOL):
        problems.append(f"system.dt = {sc.dt} s but the system runs at dt = {system.dt} s")
    if config.model.targets is not None:
        unknown = [n for n in config.model.targets if n not in names]
        if unknown:
            problems.append(
                f"model.targets names unknown states {unknown}; states are [{', '.join(names)}]"
            )
    lls = config.policy.init_log_lengthscales
    if lls is not None and len(lls) != policy_input_dim(system):
        problems.append(
            f"policy.init_log_lengthscales has {len(lls)} entries but the policy input has "
            f"{policy_input_dim(system)} (non-angle states, then sin and cos of each angle)"
        )
    if config.model.kind == "bnn" and config.bnn.particles <= D:
        problems.append(
            f"bnn.particles = {config.bnn.particles} cannot moment-match a cloud in {D} state "
            f"dimensions (its covariance needs more particles than dimensions); at least {D + 1}"
        )
    if config.cost.form == "state" and len(config.cost.target) != D:
        problems.append(
            f"cost.target has {len(config.cost.target)} entries but the system has {D} states"
        )
    for k, c in enumerate(config.safety.constraints):
        if c.state is not None and c.state not in names:
            problems.append(
                f"safety.constraints[{k}].state = {c.state!r} is not a state [{', '.join(names)}]"
            )
        if c.tip is not None and config.cost.form not in ("cartpole_tip", "pendulum_tip"):
            problems.append(
                f"safety.constraints[{k}].tip = {c.tip!r} needs cost.form 'cartpole_tip' or "
                f"'pendulum_tip' (the tip is the cost's), not {config.cost.form!r}"
            )
    feedback = [("safety.guard.damping", config.safety.guard.damping)]
    feedback.append(("safety.random_feedback", config.safety.random_feedback))
    for key, terms in feedback:
        for k, term in enumerate(terms):
            if term.state not in names:
                problems.append(
                    f"{key}[{k}].state = {term.state!r} is not a state [{', '.join(names)}]"
                )
    if problems:
        raise UserError(f"{source}: the config does not fit the system: " + "; ".join(problems))


def build_system(config: Config, source: str = "config") -> System:
    """Build the configured system and check it against the config.

    Steps
    -----
    1. Build it: ``core.systems.make_system`` for ``kind = "mujoco"``, the entry's class for
       ``kind = "python"`` (:func:`_python_system`, with ``system.params`` too),
       :func:`_gym_system` for ``kind = "gymnasium"``, with dt, init_mean, init_std and
       noise_std from the config.
    2. Check it implements the protocol (:func:`_check_protocol`).
    3. Check the config against it (:func:`check_config_against_system`).
    4. Check the cost and the policy against it (:func:`pilco_cli.build.check_compatible`).

    Parameters
    ----------
    config : Config
    source : str
        Where the config came from (a file name), for error messages.

    Raises
    ------
    UserError
        If the system cannot be built, breaks the protocol, or does not fit the config.
    """
    sc = config.system
    kwargs = dict(
        dt=sc.dt,
        init_mean=np.asarray(sc.init_mean, dtype=np.float64),
        init_std=np.asarray(sc.init_std, dtype=np.float64),
        noise_std=(
            np.asarray(sc.noise_std, dtype=np.float64)
            if isinstance(sc.noise_std, list)
            else sc.noise_std
        ),
    )
    # 1) build
    if sc.kind == "mujoco":
        from core.systems import make_system

        what = f"MuJoCo system {sc.name!r}"
        try:
            system = make_system(sc.name, **kwargs)
        except ValueError as e:  # the scenario rejects a setting (documented in make_system)
            raise UserError(f"{source}: {what} rejects the [system] settings: {e}") from None
    elif sc.kind == "gymnasium":
        what = f"Gymnasium environment {sc.id!r}"
        system = _gym_system(config, kwargs, source)
    else:
        what = f"system.entry = {sc.entry!r}"
        system = _python_system(_load_entry(sc.entry, source), kwargs, sc.params or {}, source)
    # 2) protocol
    _check_protocol(system, what)
    # 3) config against system
    check_config_against_system(config, system, source)
    # 4) cost and policy against system
    check_compatible(config, system, source)
    return system
