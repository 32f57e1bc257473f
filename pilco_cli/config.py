"""The run configuration: one pydantic model per section, loaded from TOML.

A configuration file (``configs/*.toml``) and the snapshot in a run directory
(``RUN/config.toml``) share this schema. Every section forbids unknown keys; values are checked
strictly (TOML types are not coerced: ``restarts = "3"`` is an error, ``dt = 1`` is a float).
Every field's description states its meaning and unit; :func:`to_toml` writes them back as
comments.

Errors a user can make (a missing file, bad TOML, an unknown or misspelled key, a bad value,
a malformed ``--set``) raise :class:`~pilco_cli.errors.UserError` with one message naming the
file (or the ``--set`` item), the key path, the bad value and what is allowed.

Checks that need the system (vector lengths against the state dimension, state names) are in
:func:`pilco_cli.systems.check_config_against_system`.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
import textwrap
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo

from pilco_cli.errors import UserError

__all__ = [
    "BnnConfig",
    "Config",
    "CostConfig",
    "GymStateSlot",
    "LoopConfig",
    "ModelConfig",
    "OptimizerConfig",
    "PolicyConfig",
    "RunConfig",
    "SafetyConfig",
    "SafetyConstraint",
    "GuardConfig",
    "SuccessConfig",
    "SystemConfig",
    "apply_overrides",
    "config_hash",
    "config_values_hash",
    "load_config",
    "parse_override",
    "to_toml",
    "toml_value",
    "validate_config",
]

PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
#: Adam's step-size schedules (core.deep.LR_DECAYS, named here so that the config needs no JAX).
LrDecay = Literal["constant", "cosine"]

# Relative tolerance for horizon / dt being a whole number of steps.
_STEPS_RTOL = 1e-9

# Upper bounds of the size-like keys. Each bounds a cost that grows with the key: memory
# (checked against the machine before each stage by pilco_cli.resources) or run time. They are
# far above the published settings (configs/*.toml) and catch a typo (n_basis = 15000,
# horizon = 1e9) at `init`, with the key and the limit named, instead of a MemoryError later.

#: system.horizon / system.dt at most: every step is a propagation step of each J evaluation
#: and a training point of the GP (whose matrices grow as n², n = all steps of all trials);
#: the published trials have 40 steps, one trial of 5000 steps alone gives 200 MB per GP output
#: matrix and minutes per J evaluation.
MAX_STEPS = 5000
#: policy.n_basis at most: the RBF policy keeps two n_basis x n_basis matrices and its
#: gradient forms (F + F² + D F) of them per evaluation (32 MB each at 2000); PILCO uses 10-200.
MAX_BASIS = 2000
#: model.restarts and optimizer.restarts at most: each is one more full training / optimisation.
MAX_RESTARTS = 50
#: model.max_iter and optimizer.max_iter at most (line searches of one training / optimisation;
#: the published settings are 300 and 150).
MAX_LINE_SEARCHES = 10_000
#: optimizer.max_evals at most: 30 per line search of the largest max_iter.
MAX_EVALS = 30 * MAX_LINE_SEARCHES
#: loop.initial_random_trials at most (each one trial on the system; PILCO uses 1).
MAX_RANDOM_TRIALS = 100
#: loop.iterations at most (each adds a trial to the GP's training set).
MAX_ITERATIONS = 500
_ENTRY_RE = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")


class _Section(BaseModel):
    """Base of every section: unknown keys are errors, values strict, finite and frozen."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


def _nonneg_number_or_list(value: Any) -> float | list[float]:
    """Validate a non-negative finite number or a non-empty list of them."""
    items = value if isinstance(value, list) else [value]
    ok = bool(items) and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
        for v in items
    )
    if not ok:
        raise ValueError("must be a non-negative number or a list of non-negative numbers")
    return [float(v) for v in items] if isinstance(value, list) else float(value)


class GymStateSlot(_Section):
    """One entry of system.observation_map: where a state comes from in the observation o."""

    name: str = Field(description="the state's name")
    obs: Annotated[int, Field(ge=0)] | None = Field(
        None, description="index i of a plain observation entry: scale * o[i] + offset"
    )
    cos: Annotated[int, Field(ge=0)] | None = Field(
        None, description="index of the angle's cosine in o (with sin)"
    )
    sin: Annotated[int, Field(ge=0)] | None = Field(
        None, description="index of the angle's sine in o (with cos)"
    )
    angle: bool = Field(False, description="the state is an angle (implied by cos and sin)")
    scale: float = Field(1.0, description="factor to the state's unit (non-zero)")
    offset: float = Field(0.0, description="added after scaling, state units")

    @model_validator(mode="after")
    def _one_source(self) -> GymStateSlot:
        if (self.cos is None) != (self.sin is None):
            raise ValueError(f"state {self.name!r}: give both cos and sin, or neither")
        if (self.cos is None) == (self.obs is None):
            raise ValueError(
                f"state {self.name!r}: give either obs (a plain entry) or cos and sin (an angle)"
            )
        if self.scale == 0:
            raise ValueError(f"state {self.name!r}: scale must not be 0")
        return self


#: Keys of [system] that apply to one kind only.
_KIND_KEYS = {
    "name": "mujoco",
    "entry": "python",
    "id": "gymnasium",
    "observation": "gymnasium",
    "observation_map": "gymnasium",
    "control_names": "gymnasium",
    "init": "gymnasium",
    "params": "python",
}
#: Keywords every system class gets from [system] itself, so not allowed in system.params.
_SYSTEM_KEYWORDS = ("dt", "init_mean", "init_std", "noise_std")
_PARAM_NAME_RE = re.compile(r"^[A-Za-z_]\w*$")


def _param_value_ok(value: Any) -> bool:
    """A TOML value pilco can forward and write back: bool, int, float, str, list, table."""
    if isinstance(value, bool | int | float | str):
        return True
    if isinstance(value, list):
        return all(_param_value_ok(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _param_value_ok(v) for k, v in value.items())
    return False


class SystemConfig(_Section):
    """[system]: where the trials come from and how they are sampled."""

    kind: Literal["mujoco", "python", "gymnasium"] = Field(
        "mujoco",
        description="where trials come from: 'mujoco' (a packaged MuJoCo scenario, see name), "
        "'python' (your own class implementing core.systems.base.System, see entry) or "
        "'gymnasium' (a Gymnasium environment with continuous actions, see id; needs "
        "pip install -e '.[gym]')",
    )
    name: (
        Literal["cartpole", "pendulum", "double_pendulum", "pendubot", "cart_double_pendulum"]
        | None
    ) = Field(None, description="packaged MuJoCo scenario (kind = 'mujoco')")
    entry: str | None = Field(
        None,
        description="'package.module:Class' of your own system (kind = 'python'); it is called "
        "with the keywords dt, init_mean, init_std, noise_std and those of system.params",
    )
    params: dict[str, Any] | None = Field(
        None,
        description="your own system's parameters (kind = 'python'), a table such as "
        "[system.params] mass = 1.5: each key is passed to the class as one more keyword "
        "argument (Class(dt=..., ..., mass=1.5)), and the class checks the values (not set: "
        "none)",
    )
    id: str | None = Field(
        None,
        description="Gymnasium environment id, e.g. 'Pendulum-v1' (kind = 'gymnasium'); its "
        "action space must be a symmetric Box, and dt must equal the environment's own",
    )
    observation: str | None = Field(
        None,
        description="named map from the environment's observation to the state (kind = "
        "'gymnasium'): 'pendulum_cos_sin_dot' (Pendulum-v1: (cos, sin, rate) -> "
        "[theta_dot, theta], theta = 0 hanging down); or give observation_map",
    )
    observation_map: list[GymStateSlot] | None = Field(
        None,
        description="your own map from the observation o to the state (kind = 'gymnasium'), "
        "one table per state in order: {name, obs = i} for scale * o[i] + offset, or {name, "
        "cos = i, sin = j} for the angle scale * atan2(o[j], o[i]) + offset (made continuous "
        "along a trial); optional scale (default 1), offset (default 0), angle = true for an "
        "angle read through obs",
    )
    control_names: list[str] | None = Field(
        None,
        description="names of the controls of a Gymnasium environment (kind = 'gymnasium') "
        "(not set: the named observation map's, else u / u0, u1, ...)",
    )
    init: Literal["env", "config"] | None = Field(
        None,
        description="how a Gymnasium trial starts (kind = 'gymnasium'): 'config' draws x0 ~ "
        "N(init_mean, init_std^2) and writes it into the environment (named observation maps "
        "only); 'env' keeps the environment's own reset, which init_mean and init_std should "
        "then describe (not set: 'env')",
    )
    dt: PosFloat = Field(description="control period, s (the control is held for dt)")
    horizon: PosFloat = Field(
        description="duration of one trial, s (a whole number of dt: T = horizon / dt steps, "
        "at most 5000)"
    )
    init_mean: list[float] = Field(
        description="mean of the initial state x0, one entry per state dimension (state units)"
    )
    init_std: list[NonNegFloat] = Field(
        description="standard deviation of x0, one entry per state dimension (state units)"
    )
    noise_std: float | list[float] = Field(
        0.01,
        description="standard deviation of the measurement noise on every state (state "
        "units): one number for all dimensions, or one per dimension",
    )

    @field_validator("noise_std", mode="plain")
    @classmethod
    def _noise_form(cls, v: Any) -> float | list[float]:
        return _nonneg_number_or_list(v)

    @field_validator("params")
    @classmethod
    def _params_form(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        for name, value in (v or {}).items():
            if name in _SYSTEM_KEYWORDS:
                raise ValueError(
                    f"system.params.{name}: {name} is given by system.{name} itself; set it there"
                )
            if not _PARAM_NAME_RE.match(name):
                raise ValueError(
                    f"system.params.{name}: a parameter's name must be a Python identifier "
                    "(letters, digits, _), as it becomes a keyword argument of the class"
                )
            if not _param_value_ok(value):
                raise ValueError(
                    f"system.params.{name}: must be a number, string, boolean, array or table "
                    f"(got {type(value).__name__})"
                )
        return v

    @field_validator("horizon")
    @classmethod
    def _at_most_max_steps(cls, v: float, info: ValidationInfo) -> float:
        dt = info.data.get("dt")
        if dt is not None and v / dt > MAX_STEPS + 0.5:
            raise ValueError(
                f"{v / dt:.6g} steps of system.dt = {dt:g} s, more than the limit of "
                f"{MAX_STEPS} steps per trial (every step is a GP training point and a "
                f"prediction step); at most {MAX_STEPS * dt:g} s, or record a long run as "
                "several trials"
            )
        return v

    @field_validator("entry")
    @classmethod
    def _entry_form(cls, v: str | None) -> str | None:
        if v is not None and not _ENTRY_RE.match(v):
            raise ValueError("must have the form 'package.module:Class'")
        return v

    @model_validator(mode="after")
    def _cross_fields(self) -> SystemConfig:
        if self.kind == "mujoco" and self.name is None:
            raise ValueError(
                "kind = 'mujoco' needs system.name ('cartpole', 'pendulum', 'double_pendulum', "
                "'pendubot' or 'cart_double_pendulum')"
            )
        if self.kind == "python" and self.entry is None:
            raise ValueError("kind = 'python' needs system.entry = 'package.module:Class'")
        if self.kind == "gymnasium":
            if self.id is None:
                raise ValueError("kind = 'gymnasium' needs system.id, e.g. 'Pendulum-v1'")
            if (self.observation is None) == (self.observation_map is None):
                raise ValueError(
                    "kind = 'gymnasium' needs one of system.observation (a named map, e.g. "
                    "'pendulum_cos_sin_dot') or system.observation_map (your own)"
                )
            if self.observation_map is not None and len(self.observation_map) != len(
                self.init_mean
            ):
                raise ValueError(
                    f"system.observation_map has {len(self.observation_map)} states but "
                    f"system.init_mean has {len(self.init_mean)} entries"
                )
        for key, kind in _KIND_KEYS.items():
            if self.kind != kind and getattr(self, key) is not None:
                raise ValueError(f"system.{key} only applies to kind = '{kind}'")
        D = len(self.init_mean)
        if D == 0:
            raise ValueError("system.init_mean must have one entry per state dimension")
        if len(self.init_std) != D:
            raise ValueError(
                f"system.init_std has {len(self.init_std)} entries but system.init_mean has {D}"
            )
        if isinstance(self.noise_std, list) and len(self.noise_std) != D:
            raise ValueError(
                f"system.noise_std has {len(self.noise_std)} entries but system.init_mean "
                f"has {D} (or give one number for all dimensions)"
            )
        T = self.horizon / self.dt
        if round(T) < 1 or abs(T - round(T)) > _STEPS_RTOL * T:
            raise ValueError(
                f"system.horizon = {self.horizon} s is not a whole number of steps of "
                f"system.dt = {self.dt} s (horizon / dt = {T:g})"
            )
        return self

    @property
    def steps(self) -> int:
        """Number of control steps T of one trial (``horizon / dt``)."""
        return round(self.horizon / self.dt)


class ModelConfig(_Section):
    """[model]: the GP dynamics model."""

    propagation: Literal["moment_matching", "linearization", "mean", "particles"] = Field(
        "moment_matching",
        description="how a Gaussian state is pushed through the GP: exact 'moment_matching', "
        "'linearization' of the GP mean, 'mean' (deterministic model, no model uncertainty), "
        "or 'particles' (MC-PILCO: model.particles sampled trajectories, J their mean cost, "
        "the gradient by JAX; needs pip install 'pilco[deep]')",
    )
    particles: int = Field(
        400,
        ge=2,
        le=100_000,
        description="number P of particles of model.propagation = 'particles' (MC-PILCO's "
        "400; at most 100000: memory and time grow as P x training points x steps)",
    )
    particle_noise: bool = Field(
        False,
        description="model.propagation = 'particles': sample each step's state change with the "
        "GP's observation noise added to its latent variance (true) or from the latent "
        "variance alone (false: MC-PILCO's choice, and what moment matching propagates)",
    )
    particle_refit: bool = Field(
        False,
        description="model.propagation = 'particles': after every step fit a Gaussian to the "
        "cloud (sample mean and covariance) and resample the particles from it with fixed "
        "normals (DeepPILCO's moment matching of the particles; keeps dJ/dθ from exploding "
        "with the horizon, README 'Particles') or let every particle go on (false: MC-PILCO)",
    )
    particle_dropout: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="model.propagation = 'particles': probability p of dropping each of the RBF "
        "policy's basis functions, per particle and step, while the policy is optimised "
        "(MC-PILCO's policy dropout, a regulariser; masks fixed for the optimisation, the "
        "kept ones scaled by 1 / (1 - p)); 0 = none. The policy written and its prediction "
        "use none",
    )
    restarts: int = Field(
        2,
        ge=0,
        le=MAX_RESTARTS,
        description="extra GP trainings from perturbed starts; the best is kept (at most 50)",
    )
    max_iter: int = Field(
        300,
        ge=1,
        le=MAX_LINE_SEARCHES,
        description="line searches of one GP training (L-BFGS-B iterations, at most 10000)",
    )
    snr_max: PosFloat = Field(
        500.0,
        description="soft upper bound on each output's signal-to-noise ratio alpha / sigma_eps "
        "(dimensionless)",
    )
    lengthscale_max_factor: PosFloat = Field(
        100.0,
        description="soft upper bound on each length scale, as a multiple of the training "
        "inputs' standard deviation (dimensionless)",
    )
    targets: list[str] | None = Field(
        None,
        description="state names whose differences x[t+1] - x[t] the GP predicts "
        "(not set: every state)",
    )
    kind: Literal["full", "sparse", "auto", "bnn"] = Field(
        "full",
        description="'full' GP on every training point, 'sparse' GP (FITC) on model.inducing "
        "pseudo-inputs (all the training inputs while there are at most that many), 'auto': "
        "the full GP while n <= model.inducing, the sparse one beyond, or 'bnn': DeepPILCO's "
        "dropout network ([bnn]; needs pip install 'pilco[deep]')",
    )
    inducing: int = Field(
        300, ge=1, description="number M of pseudo-inputs of the sparse GP (the reference's 300)"
    )
    inducing_fraction: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="pseudo-inputs that grow with the data: M = max(model.inducing, "
        "ceil(inducing_fraction x n)) (dimensionless, in [0, 1); 0: M = model.inducing "
        "whatever n; e.g. 0.5 keeps M at half the training points once n > 2 model.inducing; "
        "an evaluation of J costs about M^2, README 'Sparse GP')",
    )
    inducing_train: Literal["pseudo_inputs", "hyperparameters", "joint"] = Field(
        "hyperparameters",
        description="what the FITC likelihood trains: the 'hyperparameters' on all n points "
        "with the pseudo-inputs held (with the residual selection the most accurate "
        "measured, README), the 'pseudo_inputs' with the full GP's hyperparameters held "
        "(the reference), or both 'joint'ly",
    )
    inducing_init: Literal["farthest", "random", "residual"] = Field(
        "residual",
        description="first pseudo-inputs of the sparse GP: the greedy 'residual' selection "
        "(each the training input where the kernel interpolant of the full GP's posterior "
        "mean on those chosen so far is worst; the most accurate measured, README), "
        "'farthest'-point selection among the training inputs (in units of the shortest "
        "length scale of each input) or a 'random' subset (the reference)",
    )
    inducing_max_iter: int = Field(
        40,
        ge=0,
        description="L-BFGS-B iterations of the sparse GP's FITC training (40: with the "
        "residual selection, 20 left the d_x error of the hyperparameter subset, README; 0: "
        "no FITC training, the first pseudo-inputs and the full GP's hyperparameters as "
        "they are, whatever inducing_train says)",
    )
    hyp_subset: int = Field(
        1000,
        ge=2,
        description="sparse GP only: when n exceeds it, the full GP's hyperparameters are "
        "trained on a seeded random subset of this many training points",
    )
    residual_subset: int = Field(
        4000,
        ge=2,
        description="inducing_init = 'residual' only: the posterior mean it interpolates is "
        "the full GP's conditioned on all n training points, or on a seeded random subset of "
        "this many when n is larger (one Cholesky factorisation of that size per output)",
    )

    @field_validator("targets")
    @classmethod
    def _unique_targets(cls, v: list[str] | None) -> list[str] | None:
        if v is not None and (not v or len(set(v)) != len(v)):
            raise ValueError("must be a non-empty list of distinct state names")
        return v


class PolicyConfig(_Section):
    """[policy]: the controller being learned."""

    kind: Literal["rbf", "linear"] = Field(
        "rbf", description="'rbf' (radial-basis-function network) or 'linear' (u = A x + b)"
    )
    n_basis: int = Field(
        50,
        ge=1,
        le=MAX_BASIS,
        description="number of basis functions of the RBF policy (at most 2000)",
    )
    init_log_lengthscales: list[float] | None = Field(
        None,
        description="initial log length scales of the RBF policy, one per policy input "
        "(non-angle states, then sin and cos of each angle; log of the input's unit) "
        "(not set: 0, i.e. unit length scales)",
    )
    init_target_std: PosFloat = Field(
        0.1,
        description="standard deviation of the random initial pseudo-targets of the RBF "
        "policy (dimensionless, before squashing)",
    )
    lengthscale_range: list[PosFloat] = Field(
        [0.05, 10.0],
        description="smallest and largest length scale of the RBF policy during optimisation, "
        "in the unit of each policy input (needs optimizer.method 'L-BFGS-B' or 'Adam', which "
        "projects each step onto them; [] leaves them free)",
    )

    variance_jitter: NonNegFloat = Field(
        0.0,
        description="constant added to the diagonal of the policy's output covariance before "
        "the squashing, in the predictions J is computed from (dimensionless, a variance of "
        "the pre-squash output); the MATLAB reference adds 1e-6 (docs/parity.md), 0 adds "
        "nothing",
    )

    @field_validator("lengthscale_range")
    @classmethod
    def _empty_or_two_increasing(cls, v):
        if len(v) not in (0, 2) or (len(v) == 2 and not v[0] < v[1]):
            raise ValueError("must be [] or [smallest, largest] with smallest < largest")
        return v


class CostConfig(_Section):
    """[cost]: the immediate cost c(x) whose expected sum J the policy minimises."""

    kind: Literal["saturating", "quadratic"] = Field(
        "saturating",
        description="'saturating' 1 - exp(-d^2 / (2 width^2)) or 'quadratic' d^2 / width^2",
    )
    form: Literal[
        "cartpole_tip", "pendulum_tip", "double_pendulum_tip", "cart_double_pendulum_tip", "state"
    ] = Field(
        "cartpole_tip",
        description="what the distance d measures: the pole tip from the upright target "
        "('cartpole_tip', 'pendulum_tip'), the outer tip of two links from theirs "
        "('double_pendulum_tip', 'cart_double_pendulum_tip') or the weighted state from "
        "cost.target ('state')",
    )
    width: PosFloat = Field(
        0.25, description="cost width sigma_c, in the unit of d (m for the tip forms)"
    )
    length: PosFloat | None = Field(
        None,
        description="pole length used by the one-pole tip forms, m ('cartpole_tip', "
        "'pendulum_tip' only)",
    )
    lengths: list[PosFloat] | None = Field(
        None,
        description="the two link lengths, inner then outer, m (the two-link tip forms "
        "'double_pendulum_tip', 'cart_double_pendulum_tip' only)",
    )
    target: list[float] | None = Field(
        None, description="target state z, one entry per state (form 'state'; state units)"
    )
    weights: list[NonNegFloat] | None = Field(
        None,
        description="diagonal of W for form 'state', one per state (1 / state unit^2) "
        "(not set: all 1)",
    )
    exploration: float = Field(
        0.0,
        description="b in E[c] + b std[c]: b < 0 seeks uncertainty, b > 0 avoids it "
        "(dimensionless)",
    )

    @model_validator(mode="after")
    def _form_fields(self) -> CostConfig:
        tip1 = ("cartpole_tip", "pendulum_tip")
        tip2 = ("double_pendulum_tip", "cart_double_pendulum_tip")
        if self.form in tip1 + tip2:
            if self.form in tip1 and self.length is None:
                raise ValueError(f"cost.form = '{self.form}' needs cost.length (m)")
            if self.form in tip2 and (self.lengths is None or len(self.lengths) != 2):
                raise ValueError(
                    f"cost.form = '{self.form}' needs cost.lengths = [inner, outer] (two link "
                    "lengths, m)"
                )
            if self.form in tip1 and self.lengths is not None:
                raise ValueError(f"cost.lengths only applies to the two-link tip forms {tip2}")
            if self.form in tip2 and self.length is not None:
                raise ValueError(
                    f"cost.length only applies to 'cartpole_tip' and 'pendulum_tip'; "
                    f"cost.form = '{self.form}' takes cost.lengths"
                )
            if self.target is not None or self.weights is not None:
                raise ValueError("cost.target and cost.weights only apply to form = 'state'")
        else:
            if self.target is None:
                raise ValueError("cost.form = 'state' needs cost.target (one entry per state)")
            if self.weights is not None and len(self.weights) != len(self.target):
                raise ValueError(
                    f"cost.weights has {len(self.weights)} entries but cost.target has "
                    f"{len(self.target)}"
                )
        return self


class OptimizerConfig(_Section):
    """[optimizer]: policy optimisation."""

    method: Literal["L-BFGS-B", "CG", "minimize-CG", "minimize-BFGS", "Adam"] = Field(
        "L-BFGS-B",
        description="'L-BFGS-B' or 'CG' (scipy.optimize.minimize), or 'minimize-CG' / "
        "'minimize-BFGS' (our line search in the style of the MATLAB reference's minimize.m "
        "with conjugate-gradient / BFGS directions, core.minimize; they need "
        "policy.lengthscale_range = [] and ignore tol), or 'Adam' (GP particles only: "
        "optimizer.adam_steps steps of optimizer.learning_rate, MC-PILCO's optimiser, "
        "core.deep.adam_policy; ignores max_iter, max_evals and tol)",
    )
    max_iter: int = Field(
        150,
        ge=1,
        le=MAX_LINE_SEARCHES,
        description="line searches (optimizer iterations) per policy optimisation (at most 10000)",
    )
    max_evals: int | None = Field(
        None,
        ge=1,
        le=MAX_EVALS,
        description="evaluations of J and dJ/dtheta per policy optimisation "
        "(not set: 30 per line search, as the MATLAB reference; at most 300000)",
    )
    tol: PosFloat = Field(
        1e-8, description="convergence tolerance passed to scipy (relative decrease of J)"
    )
    restarts: int = Field(
        0,
        ge=0,
        le=MAX_RESTARTS,
        description="extra policy optimisations per iteration, each from a fresh initial policy "
        "(generator 'policy-init' of the iteration and restart); the policy with the lowest "
        "predicted J is kept, so a warm start stuck in a local minimum can be left (count); "
        "see restart_after_success; at most 50",
    )
    init_std_scale: PosFloat = Field(
        1.0,
        description="the policy is optimised for initial states x0 ~ N(system.init_mean, "
        "diag((init_std_scale * system.init_std)^2)): above 1, a start distribution wider "
        "than the trials' makes it robust to initial states no trial has visited; the "
        "predictions (prediction.npz, the predicted J) stay those of the trials' own "
        "distribution (dimensionless)",
    )
    adam_steps: int = Field(
        1000,
        ge=1,
        le=1_000_000,
        description="Adam steps of one policy optimisation with optimizer.method = 'Adam' "
        "(J is evaluated adam_steps + 1 times; count)",
    )
    learning_rate: PosFloat = Field(
        1e-2,
        description="Adam's step size with optimizer.method = 'Adam' (of its first step, with "
        "optimizer.lr_decay; MC-PILCO's 0.01; in the unit of the policy parameters)",
    )
    lr_decay: LrDecay = Field(
        "constant",
        description="Adam's step-size schedule: 'constant', or 'cosine' from "
        "optimizer.learning_rate down to 1 % of it by the last step (core.deep.learning_rate_at)",
    )
    resample: bool = Field(
        False,
        description="with optimizer.method = 'Adam': each step's gradient on its own draw of "
        "the particles' random numbers (and of the policy-dropout masks), a stochastic gradient "
        "of the expected J as MC-PILCO takes it, and the last iterate is kept; false: one draw "
        "for the whole optimisation (a deterministic J), and the best evaluated policy is kept",
    )
    restart_after_success: bool = Field(
        True,
        description="run the restarts also when the warm start (the policy of the previous "
        "iteration) succeeded in its own trial; false skips them then, which halves the "
        "optimisation time of the iterations after a success where a fresh policy seldom "
        "beats the warm start (true/false)",
    )
    warm_curvature: bool = Field(
        False,
        description="with optimizer.method = 'minimize-BFGS': start each iteration's "
        "optimisation of the warm start from the previous iteration's inverse-Hessian "
        "approximation (iter-III/curvature.npz, P x P values for P policy parameters) instead "
        "of the identity, so that its first steps are quasi-Newton steps; the restarts from "
        "fresh policies start from the identity (true/false)",
    )


class SuccessConfig(_Section):
    """[loop.success]: when a trial counts as solving the task."""

    window_s: PosFloat = Field(1.0, description="the last window_s of each trial is judged, s")
    threshold: PosFloat = Field(
        0.2,
        description="a trial succeeds when every immediate cost in the window is below this "
        "(dimensionless)",
    )
    consecutive: int = Field(
        3, ge=1, description="learning stops once this many consecutive trials succeeded"
    )


class LoopConfig(_Section):
    """[loop]: the learning loop."""

    initial_random_trials: int = Field(
        1,
        ge=1,
        le=MAX_RANDOM_TRIALS,
        description="trials with uniformly random controls before learning starts (at most 100)",
    )
    iterations: int = Field(
        15,
        ge=0,
        le=MAX_ITERATIONS,
        description="learning iterations (fit, optimize, rollout) at most (at most 500)",
    )
    success: SuccessConfig = SuccessConfig()


class RunConfig(_Section):
    """[run]: reproducibility."""

    seed: int = Field(
        0,
        ge=0,
        description="seed of every random generator of the run (numpy SeedSequence entropy)",
    )


class SafetyConstraint(_Section):
    """One entry of safety.constraints: a bound on a named state or on the pole tip."""

    state: str | None = Field(None, description="name of the constrained state")
    tip: Literal["x", "y"] | None = Field(
        None,
        description="constrain the pole tip of the cost's tip form instead: 'x' (horizontal, "
        "cart position + l sin theta) or 'y' (height -l cos theta, 0 = pivot level); needs "
        "cost.form 'cartpole_tip' or 'pendulum_tip'",
    )
    low: float | None = Field(None, description="lower bound, state units or m (not set: none)")
    high: float | None = Field(None, description="upper bound, state units or m (not set: none)")

    @model_validator(mode="after")
    def _one_target(self) -> SafetyConstraint:
        if (self.state is None) == (self.tip is None):
            raise ValueError("a constraint names either state = '...' or tip = 'x' / 'y'")
        if self.low is None and self.high is None:
            raise ValueError("a constraint needs low, high or both")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"low = {self.low} must be below high = {self.high}")
        return self


class DampingTerm(_Section):
    """One feedback term (safety.guard.damping, safety.random_feedback): u -= gain * x[state]
    on every control."""

    state: str = Field(description="name of the state fed back")
    gain: float = Field(description="feedback gain, control units per state unit")


class GuardConfig(_Section):
    """[safety.guard]: the online guard of a trial (host-side, README "Safety")."""

    enabled: bool = Field(
        False,
        description="before each control, predict the next state from the measured state with "
        "the model; if its probability of leaving the safe box exceeds threshold, the backup "
        "controller takes over for the rest of the trial (true/false)",
    )
    threshold: float = Field(
        0.05,
        gt=0,
        lt=1,
        description="violation probability of the next predicted state at which the backup "
        "takes over (dimensionless, in (0, 1))",
    )
    backup: Literal["zero", "damping"] = Field(
        "zero",
        description="the backup controller: 'zero' (no force) or 'damping' (u = -sum gain * "
        "state over safety.guard.damping, clipped to the control bounds)",
    )
    damping: list[DampingTerm] = Field(
        [],
        description="the feedback terms of backup = 'damping', e.g. "
        "[{state = 'x_dot', gain = 5.0}]",
    )
    lookahead: int = Field(
        1,
        ge=1,
        le=50,
        description="future states the guard checks (count): 1 the next one; k > 1 also the "
        "k - 1 after it along the model's mean path with the backup in control from the "
        "next step on, each by its one-step predictive, the largest risk counting (a "
        "takeover while the backup still has room to brake)",
    )

    @model_validator(mode="after")
    def _backup_terms(self) -> GuardConfig:
        if self.backup == "damping" and not self.damping:
            raise ValueError("backup = 'damping' needs safety.guard.damping terms")
        if self.backup == "zero" and self.damping:
            raise ValueError("safety.guard.damping only applies to backup = 'damping'")
        return self


class SafetyConfig(_Section):
    """[safety]: state constraints (SafePILCO), the pre-trial risk check, the online guard."""

    enabled: bool = Field(
        False, description="use the state constraints below (true/false; false: plain PILCO)"
    )
    constraints: list[SafetyConstraint] = Field(
        [],
        description="the safe box: bounds on named states or on the pole tip, e.g. "
        "[{state = 'x', low = -0.4, high = 0.4}]; the policy's Q is the product over steps "
        "and constraints of the predicted probability of each bound holding",
    )
    enforce: bool = Field(
        True,
        description="true: SafePILCO (the objective's safety term, the xi raises, the "
        "fallback, the pre-trial refusal); false: the box is only an end-stop (on_violation) "
        "and a record: Q is predicted and recorded but xi, epsilon, xi_raises and fallback "
        "play no part, as plain PILCO on a system with physical limits (the unconstrained "
        "baseline of benchmarks/safety.py; the guard still works if enabled)",
    )
    xi: NonNegFloat = Field(
        1.0, description="trade-off xi of the objective J + xi (1 - Q) (dimensionless)"
    )
    penalty: Literal["1-Q", "-logQ"] = Field(
        "1-Q",
        description="the safety term of the objective: '1-Q' (J + xi (1 - Q), the reference's) "
        "or '-logQ' (J - xi log Q: its gradient does not vanish for a policy far from safe, "
        "where Q underflows)",
    )
    epsilon: float = Field(
        0.9,
        gt=0,
        lt=1,
        description="a policy is safe when its predicted Q exceeds epsilon (dimensionless)",
    )
    xi_factor: float = Field(
        2.0, gt=1, description="xi is multiplied by this when the optimised policy is unsafe"
    )
    xi_raises: int = Field(
        3,
        ge=0,
        le=20,
        description="how many times xi is raised and the policy re-optimised before the "
        "policy is declared unsafe and not applied (count, at most 20)",
    )
    fallback: Literal["last_safe", "none"] = Field(
        "last_safe",
        description="what an iteration applies when its policy is still unsafe after the xi "
        "raises: 'last_safe' the latest earlier policy that is safe under the current model, "
        "else random controls (the trial still end-stopped and guarded); 'none' keeps the "
        "unsafe policy, which `pilco rollout` then refuses without --accept-risk",
    )
    on_violation: Literal["stop", "flag"] = Field(
        "stop",
        description="what leaving the box means for a trial: 'stop' ends it at the first state "
        "outside (as a real end-stop would) and flags it, 'flag' only flags it",
    )
    random_feedback: list[DampingTerm] = Field(
        [],
        description="state feedback added to every random control (the random trials and the "
        "rollout's random fallback): u = u_random - sum gain * state, clipped to the control "
        "bounds, so that random exploration stays inside the box longer, e.g. "
        "[{state = 'x', gain = 20.0}, {state = 'x_dot', gain = 5.0}] keeps the cart near the "
        "middle of its track while the random forces swing the pole ([]: pure random "
        "controls)",
    )
    guard: GuardConfig = GuardConfig()

    @model_validator(mode="after")
    def _constraints_when_enabled(self) -> SafetyConfig:
        if self.enabled and not self.constraints:
            raise ValueError("enabled = true needs safety.constraints (at least one)")
        if self.guard.enabled and not self.enabled:
            raise ValueError("safety.guard.enabled needs safety.enabled = true")
        if self.random_feedback and not self.enabled:
            raise ValueError("safety.random_feedback needs safety.enabled = true")
        return self


class BnnConfig(_Section):
    """[bnn]: DeepPILCO's dropout-network dynamics model (model.kind = 'bnn', README)."""

    hidden: list[Annotated[int, Field(ge=1, le=4096)]] = Field(
        [200, 200],
        min_length=1,
        max_length=8,
        description="hidden layer sizes of the network (units per layer, ReLU, dropout after each)",
    )
    dropout: float = Field(
        0.05, ge=0, lt=1, description="dropout probability of every hidden unit (dimensionless)"
    )
    activation: Literal["relu", "tanh"] = Field(
        "relu",
        description="non-linearity of the hidden layers: 'relu' (J is then piecewise smooth in "
        "the policy parameters) or 'tanh' (smooth)",
    )
    weight_decay: NonNegFloat = Field(
        1e-4,
        description="factor of the sum of squared weights in the training objective (the "
        "dropout network's Gaussian prior; standardised units)",
    )
    learning_rate: PosFloat = Field(1e-3, description="Adam step size of the network's training")
    train_steps: int = Field(
        2000, ge=1, le=1_000_000, description="Adam steps (minibatches) of one training (count)"
    )
    batch_size: int = Field(
        100, ge=1, le=100_000, description="training pairs per minibatch (drawn with replacement)"
    )
    particles: int = Field(
        10,
        ge=2,
        le=100_000,
        description="particles K of the predicted trajectory, each with its own dropout mask "
        "held for the whole trajectory (count)",
    )
    policy_steps: int = Field(
        500, ge=1, le=1_000_000, description="Adam steps of one policy optimisation (count)"
    )
    policy_learning_rate: PosFloat = Field(
        1e-2,
        description="Adam step size of the policy optimisation (of its first step, with "
        "bnn.policy_lr_decay)",
    )
    policy_lr_decay: LrDecay = Field(
        "constant",
        description="the policy optimisation's step-size schedule: 'constant', or 'cosine' "
        "from bnn.policy_learning_rate down to 1 % of it by the last step "
        "(core.deep.learning_rate_at)",
    )
    resample: bool = Field(
        False,
        description="each Adam step of the policy optimisation on its own draw of masks and "
        "particles (a stochastic gradient, as DeepPILCO's public port); false: one draw for "
        "the whole optimisation (a deterministic J)",
    )


class Config(_Section):
    """A whole run configuration."""

    system: SystemConfig
    model: ModelConfig = ModelConfig()
    policy: PolicyConfig = PolicyConfig()
    cost: CostConfig = CostConfig(length=0.5)
    optimizer: OptimizerConfig = OptimizerConfig()
    loop: LoopConfig = LoopConfig()
    run: RunConfig = RunConfig()
    safety: SafetyConfig = SafetyConfig()
    bnn: BnnConfig = BnnConfig()

    @model_validator(mode="after")
    def _particle_dropout_fits(self) -> Config:
        p = self.model.particle_dropout
        if p == 0.0:
            return self
        if self.model.propagation != "particles" or self.model.kind == "bnn":
            raise ValueError(
                f"model.particle_dropout = {p} drops the policy's basis functions of the GP "
                "particles; it needs model.propagation = 'particles' with model.kind 'full', "
                "'sparse' or 'auto' (leave it unset otherwise)"
            )
        if self.policy.kind != "rbf":
            raise ValueError(
                f"model.particle_dropout = {p} drops an RBF policy's basis functions; "
                f"policy.kind = {self.policy.kind!r} has none (set policy.kind = 'rbf' or "
                "leave model.particle_dropout unset)"
            )
        return self

    @model_validator(mode="after")
    def _warm_curvature_fits(self) -> Config:
        if not self.optimizer.warm_curvature:
            return self
        if self.model.kind == "bnn":
            raise ValueError(
                "optimizer.warm_curvature = true is for the BFGS optimiser of the GP models; "
                "model.kind = 'bnn' optimises by Adam: leave optimizer.warm_curvature unset"
            )
        if self.optimizer.method != "minimize-BFGS":
            raise ValueError(
                "optimizer.warm_curvature = true carries the BFGS inverse Hessian from one "
                "iteration to the next and needs optimizer.method = 'minimize-BFGS' (with "
                f"policy.lengthscale_range = []), not {self.optimizer.method!r}"
            )
        return self

    @model_validator(mode="after")
    def _adam_fits(self) -> Config:
        if self.optimizer.method != "Adam":
            return self
        if self.model.kind == "bnn":
            raise ValueError(
                "optimizer.method = 'Adam' is for the GP particles; model.kind = 'bnn' always "
                "optimises by Adam with its own settings (bnn.policy_steps, "
                "bnn.policy_learning_rate, bnn.policy_lr_decay, bnn.resample): leave "
                "optimizer.method unset"
            )
        if self.model.propagation != "particles":
            raise ValueError(
                "optimizer.method = 'Adam' is the optimiser of the GP particles' sampled J and "
                "needs model.propagation = 'particles'; with "
                f"model.propagation = {self.model.propagation!r} use 'L-BFGS-B' (the default), "
                "'CG', 'minimize-CG' or 'minimize-BFGS'"
            )
        return self

    @model_validator(mode="after")
    def _bnn_fits(self) -> Config:
        if self.model.kind != "bnn":
            return self
        if self.model.propagation not in ("moment_matching", "particles"):
            raise ValueError(
                f"model.kind = 'bnn' propagates particles, moment-matched after every step "
                f"(model.propagation = 'moment_matching', DeepPILCO) or not ('particles'); "
                f"model.propagation = {self.model.propagation!r} does not apply"
            )
        if self.safety.enabled:
            raise ValueError(
                "safety.enabled needs the GP's Gaussian prediction; model.kind = 'bnn' has none"
            )
        if self.model.particle_refit:
            raise ValueError(
                "model.particle_refit is the GP particles' switch; with model.kind = 'bnn' the "
                "refit is chosen by model.propagation ('moment_matching': refitted, DeepPILCO; "
                "'particles': not): leave model.particle_refit unset"
            )
        return self


# ----------------------------------------------------------------------------- loading


def parse_override(item: str) -> tuple[tuple[str, ...], Any]:
    """Parse one ``--set section.key=value`` item.

    The value is read as a TOML value (``3``, ``0.5``, ``true``, ``[0, 0.1]``, ``"text"``);
    anything that is not valid TOML is taken as a plain string (``--set system.name=pendulum``).

    Returns
    -------
    key : tuple of str
        The key path, e.g. ``("model", "restarts")``.
    value : object
    """
    key, sep, raw = item.partition("=")
    parts = tuple(p.strip() for p in key.split("."))
    if not sep or len(parts) < 2 or not all(re.fullmatch(r"[A-Za-z_]\w*", p) for p in parts):
        raise UserError(f"--set {item!r}: expected section.key=value, e.g. --set model.restarts=3")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return parts, value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict[tuple[str, ...], str]:
    """Apply ``--set`` items to the raw TOML ``data`` in place.

    Returns
    -------
    dict
        Each overridden key path mapped to the ``--set`` item that set it (for error messages).
    """
    origins: dict[tuple[str, ...], str] = {}
    for item in overrides:
        parts, value = parse_override(item)
        table = data
        for i, part in enumerate(parts[:-1]):
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                where = ".".join(parts[: i + 1])
                raise UserError(f"--set {item!r}: {where} is a value, not a section")
        table[parts[-1]] = value
        origins[parts] = item
    return origins


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read, override and validate a TOML configuration file.

    Steps
    -----
    1. Read the file and parse it as TOML.
    2. Apply the ``--set`` overrides to the raw tables.
    3. Validate with :class:`Config`, turning errors into one :class:`UserError`.

    Raises
    ------
    UserError
        For a missing or unreadable file, invalid TOML, a malformed override or an invalid
        configuration.
    """
    path = Path(path)
    # 1) read and parse
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"config file {path} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read config file {path}: {e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: not valid TOML: {e}") from None
    # 2) overrides
    origins = apply_overrides(data, overrides)
    # 3) validate
    return validate_config(data, source=str(path), origins=origins)


def validate_config(
    data: dict, *, source: str, origins: dict[tuple[str, ...], str] | None = None
) -> Config:
    """Validate raw tables as a :class:`Config`; errors name ``source`` or the ``--set`` item."""
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise UserError(_format_errors(e, source, origins or {})) from None


def _field_at(loc: tuple) -> tuple[type[BaseModel] | None, FieldInfo | None]:
    """The section class holding the key at ``loc`` and that key's field (None if unknown)."""
    cls: type[BaseModel] | None = Config
    keys = [part for part in loc if isinstance(part, str)]
    for i, key in enumerate(keys):
        field = cls.model_fields.get(key) if cls is not None else None
        if field is None or i == len(keys) - 1:
            return cls, field
        ann = field.annotation
        cls = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
    return cls, None


def _key_path(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def _show(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, str | list | bool | int | float) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _format_errors(err: ValidationError, source: str, origins: dict[tuple, str]) -> str:
    """One line per problem: where it comes from, the key path, the value, what is allowed."""
    lines = []
    for e in err.errors(include_url=False):
        loc = tuple(e["loc"])
        path = _key_path(loc) or "(top level)"
        origin = next(
            (f"--set {item}" for key, item in origins.items() if _set_caused(e, loc, key)),
            source,
        )
        cls, field = _field_at(loc)
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            parent = loc[:-1]
            allowed = list(cls.model_fields) if cls is not None else []
            close = difflib.get_close_matches(str(loc[-1]), allowed, n=1, cutoff=0.6)
            hint = f"; did you mean {_key_path((*parent, close[0]))}?" if close else ""
            where = f"in [{_key_path(parent)}]" if parent else "at the top level"
            lines.append(
                f"{origin}: unknown key {path}{hint} (keys allowed {where}: {', '.join(allowed)})"
            )
        elif e["type"] == "missing":
            what = f" ({field.description})" if field is not None and field.description else ""
            lines.append(f"{origin}: required key {path} is missing{what}")
        elif e["type"] in ("model_type", "dict_type"):
            lines.append(f"{origin}: {path} = {_show(e['input'])}: must be a table [{path}]")
        elif field is None or _is_section(field):
            # a cross-field check of a whole section
            lines.append(f"{origin}: [{path}]: {msg}")
        else:
            what = "" if e["type"] == "literal_error" else f" ({path}: {field.description})"
            lines.append(f"{origin}: {path} = {_show(e['input'])}: {msg}{what}")
    if len(lines) == 1:
        return lines[0]
    return f"invalid configuration ({len(lines)} problems):\n  " + "\n  ".join(lines)


def _set_caused(error: dict, loc: tuple, key: tuple[str, ...]) -> bool:
    """Whether the ``--set`` of ``key`` caused the validation ``error`` at ``loc``.

    It did when the error is at the key or inside its value, or when the ``--set`` key lies
    below ``loc`` and the error is an unknown key there (``--set nosuch.key=1`` made the
    unknown section ``nosuch``) or a bad value of a table-valued key
    (``--set system.params.dt=1``).
    """
    if loc[: len(key)] == key:
        return True
    if key[: len(loc)] != loc:
        return False
    field = _field_at(loc)[1]
    return error["type"] == "extra_forbidden" or (field is not None and not _is_section(field))


def _is_section(field: FieldInfo) -> bool:
    ann = field.annotation
    return isinstance(ann, type) and issubclass(ann, BaseModel)


# ----------------------------------------------------------------------------- writing


def _prune(d: dict[str, Any]) -> dict[str, Any]:
    """Drop the sections that hold nothing but defaults (empty after ``exclude_defaults``)."""
    out = {}
    for key, value in d.items():
        if isinstance(value, dict):
            value = _prune(value)
            if not value:
                continue
        out[key] = value
    return out


def config_hash(config: Config) -> str:
    """SHA-256 (hex) of the canonical JSON of the validated config, defaults left out.

    Only the values that differ from their defaults enter the hash, so a key that a later
    version of pilco adds with a default keeping the earlier behaviour does not make the run
    directories of that earlier version look edited. (A changed default would; the ledger
    records the package versions that made a run.)
    """
    return _sha256_of(config.model_dump(mode="json", exclude_defaults=True))


def config_values_hash(config: Config) -> str:
    """SHA-256 (hex) of the canonical JSON of the values the config's file sets.

    A run's config.toml is the full validated set that ``pilco init`` writes, so read back it
    sets every value the run was made with, and this hash depends on those values alone, not
    on pilco's defaults: a later version of pilco that changes a default (which changes
    :func:`config_hash` of the same file, whose values now differ from the new defaults) or
    adds a key (absent from the file, so left out) leaves it as it was, while an edited value
    changes it. (A value pilco writes by leaving it out of the file, a ``None``, is not
    covered: a later default for it applies.)
    """
    return _sha256_of(config.model_dump(mode="json", exclude_unset=True))


def _sha256_of(dump: dict[str, Any]) -> str:
    """SHA-256 (hex) of a config dump's canonical JSON, empty sections left out."""
    text = json.dumps(_prune(dump), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _toml_key(key: str) -> str:
    """A TOML key: bare if it may be, else a quoted string."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def toml_value(value: Any) -> str:
    """``value`` as a TOML value: a bool, number, string, list, inline table (a dict, or a
    config model's keys that differ from their defaults); what ``to_toml`` writes and what
    :func:`parse_override` reads back (``pilco sweep`` writes its grid points with it).

    Raises
    ------
    TypeError
        For any other type.
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):  # an inline table (system.params)
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, BaseModel):  # an inline table of the keys that differ from the default
        fields = type(value).model_fields
        items = [(k, v) for k, v in value.model_dump().items() if v != fields[k].default]
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in items) + "}"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _toml_section(model: BaseModel, prefix: str, out: list[str]) -> None:
    out.append(f"\n[{prefix}]")
    subsections = []
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            subsections.append((name, value))
            continue
        if field.description:
            out.extend(
                textwrap.wrap(field.description, 98, initial_indent="# ", subsequent_indent="# ")
            )
        if value is None:
            out.append(f"# {name}: not set")
        else:
            out.append(f"{name} = {toml_value(value)}")
    for name, value in subsections:
        _toml_section(value, f"{prefix}.{name}", out)


def to_toml(config: Config, header: str = "") -> str:
    """Write a validated config as TOML, every key preceded by its description as a comment.

    Reading the result back with :func:`load_config` gives an equal config (same hash).
    """
    out = [f"# {line}" if line else "#" for line in header.splitlines()]
    for name in type(config).model_fields:
        _toml_section(getattr(config, name), name, out)
    return "\n".join(out).lstrip("\n") + "\n"
