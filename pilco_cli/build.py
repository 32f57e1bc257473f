"""From the validated config (and the built system) to the core objects of policy search.

Everything here is a pure function of the config, the system and (for the problem) the GP, so
``pilco optimize``, ``pilco rollout``, ``pilco run`` and the benchmarks build the same objects:

* :func:`input_map` -- the :class:`core.dataset.InputMap` of the system (state, angles,
  controls);
* :func:`build_cost` -- the immediate cost on the augmented state ``[non-angle states, sin θ,
  cos θ, ...]`` from ``[cost]`` (docs/maths.md §costs);
* :func:`initial_policy` -- the first policy from ``[policy]`` (PILCO's initialisation);
* :func:`safety_constraints` -- the safe box of ``[safety]`` (:mod:`core.safety`);
* :func:`policy_problem` -- the :class:`core.learn.PolicyProblem` (horizon ``system.steps``,
  ``x0 ~ N(init_mean, diag(init_std²))``, the safe box and ξ when ``safety.enabled``), or with
  ``model.propagation = "particles"`` the :class:`core.particles.ParticleProblem` on the
  common random numbers of :func:`particle_numbers`;
* :func:`require_deep` -- the one check that the optional extra ``pilco[deep]`` (JAX) is
  installed, for the modes that need it.

Cost forms (``cost.form``)
--------------------------
* ``cartpole_tip``: the tip distance of :func:`core.cost.cartpole_tip_cost` on
  ``[x, sin θ, cos θ]``, where ``x`` is the state named ``"x"`` and θ the system's one angle;
* ``pendulum_tip``: :func:`core.cost.pendulum_tip_cost` on ``[sin θ, cos θ]`` of the one angle;
* ``double_pendulum_tip``: :func:`core.cost.links_tip_cost` with ``cost.lengths`` on
  ``[sin θ1, cos θ1, sin θ2, cos θ2]`` of the system's two angles (absolute link angles,
  inner first): the outer tip ``(l1 sin θ1 + l2 sin θ2, -l1 cos θ1 - l2 cos θ2)`` from
  ``(0, l1 + l2)``;
* ``cart_double_pendulum_tip``: the same on a cart, on ``[x, sin θ1, cos θ1, sin θ2, cos θ2]``;
* ``state``: ``d² = Σ_i w_i (x_i - z_i)²`` with target ``z = cost.target`` and weights
  ``w = cost.weights`` (default 1), written on the augmented state: a non-angle state keeps
  its entry; an angle θ_k is compared through ``(sin θ_k, cos θ_k)`` against
  ``(sin z_k, cos z_k)`` with weight w_k on both (the squared chord, ≈ (θ_k - z_k)² near the
  target, and 2π-periodic).

Each form is embedded into the whole augmented state with :func:`core.cost.embed`. With
``cost.kind = "saturating"`` the cost is ``1 - exp(-d² / (2 width²))``, with ``"quadratic"``
it is ``d² / width²``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from core.cost import (
    QuadraticCost,
    SaturatingCost,
    cartpole_tip_cost,
    embed,
    links_tip_cost,
    pendulum_tip_cost,
)
from core.dataset import InputMap
from core.gp import GP, GPBlock
from core.learn import PolicyProblem, augmented_gaussian
from core.parallel import Workers
from core.policy import LinearPolicy, RBFPolicy, init_rbf_policy
from core.rollout import random_controller
from core.safety import BoxConstraints
from core.systems.base import System
from pilco_cli.config import Config, DampingTerm
from pilco_cli.errors import UserError

__all__ = [
    "POLICY_INIT_STAGE",
    "build_cost",
    "check_compatible",
    "feedback_law",
    "initial_policy",
    "initial_state",
    "input_map",
    "particle_numbers",
    "policy_problem",
    "random_exploration",
    "require_deep",
    "safety_constraints",
]

#: Stage name of the initial policy's generator: ``RunDir.rng("policy-init", 1)``.
POLICY_INIT_STAGE = "policy-init"


def input_map(system: System) -> InputMap:
    """The index sets of the system's state, angles and controls."""
    return InputMap(len(system.state_names), len(system.control_names), system.angle_indices)


def initial_state(config: Config, std_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The initial state distribution ``x0 ~ N(mu0, Sigma0)`` of the config.

    Parameters
    ----------
    config : Config
    std_scale : float
        Factor on ``system.init_std`` (``optimizer.init_std_scale`` for the distribution the
        policy is optimised for; 1 for the trials' own).

    Returns
    -------
    mu0 : ndarray of shape (D,)
        ``system.init_mean``.
    Sigma0 : ndarray of shape (D, D)
        ``diag((std_scale * system.init_std)²)``.
    """
    mu0 = np.asarray(config.system.init_mean, dtype=np.float64)
    Sigma0 = np.diag((std_scale * np.asarray(config.system.init_std, dtype=np.float64)) ** 2)
    return mu0, Sigma0


def _one_angle(system: System, form: str) -> int:
    if len(system.angle_indices) != 1:
        raise UserError(
            f"cost.form = '{form}' needs a system with exactly one angle state; this one has "
            f"{len(system.angle_indices)} (states [{', '.join(system.state_names)}]); use "
            "cost.form = 'state'"
        )
    return 0


def _cart_index(system: System, form: str, imap: InputMap) -> int:
    """Position of the non-angle state ``x`` in the augmented state (a UserError if none)."""
    names = tuple(system.state_names)
    if "x" not in names or names.index("x") in imap.angle_indices:
        raise UserError(
            f"cost.form = '{form}' needs a (non-angle) state named 'x' (the cart position); "
            f"the states are [{', '.join(names)}]"
        )
    return imap.nonangle_indices.index(names.index("x"))


def build_cost(config: Config, system: System) -> SaturatingCost | QuadraticCost:
    """The immediate cost of ``[cost]`` on the system's augmented state (module docstring).

    Steps
    -----
    1. The cost on its own inputs: the tip forms from :mod:`core.cost`, or the weighted
       state distance on the augmented state.
    2. Saturating (widths = [width]) or quadratic (W / width²).
    3. Embed it into the augmented state of dimension ``D_aug``.

    Raises
    ------
    UserError
        A one-pole tip form on a system without exactly one angle, a two-link form without
        exactly two (or, for the cart forms, without a state named ``"x"``).
    """
    cc = config.cost
    imap = input_map(system)
    n_free = len(imap.nonangle_indices)
    names = tuple(system.state_names)
    # 1) the cost's own inputs and its W (before the width) and target z
    if cc.form in ("cartpole_tip", "pendulum_tip"):
        k = _one_angle(system, cc.form)
        trig = [n_free + 2 * k, n_free + 2 * k + 1]  # sin θ, cos θ in the augmented state
        if cc.form == "cartpole_tip":
            idx = [_cart_index(system, cc.form, imap), *trig]
            tip = cartpole_tip_cost(cc.length, 1.0)
        else:
            idx = trig
            tip = pendulum_tip_cost(cc.length, 1.0)
        W, z = tip.W, tip.z
    elif cc.form in ("double_pendulum_tip", "cart_double_pendulum_tip"):
        if len(system.angle_indices) != 2:
            raise UserError(
                f"cost.form = '{cc.form}' needs a system with exactly two angle states (the "
                f"links' absolute angles, inner first); this one has "
                f"{len(system.angle_indices)} (states [{', '.join(names)}])"
            )
        idx = list(range(n_free, n_free + 4))  # sin θ1, cos θ1, sin θ2, cos θ2
        cart = cc.form == "cart_double_pendulum_tip"
        if cart:
            idx = [_cart_index(system, cc.form, imap), *idx]
        tip = links_tip_cost(cc.lengths, 1.0, cart=cart)
        W, z = tip.W, tip.z
    else:
        w = np.ones(imap.D) if cc.weights is None else np.asarray(cc.weights, dtype=float)
        target = np.asarray(cc.target, dtype=float)
        free, angles = list(imap.nonangle_indices), list(imap.angle_indices)
        w_aug = np.concatenate([w[free], np.repeat(w[angles], 2)])
        trig_z = np.column_stack([np.sin(target[angles]), np.cos(target[angles])]).ravel()
        z = np.concatenate([target[free], trig_z])
        W, idx = np.diag(w_aug), list(range(imap.D_aug))
    # 2) saturating or quadratic
    if cc.kind == "saturating":
        cost = SaturatingCost(W, z, [cc.width])
    else:
        cost = QuadraticCost(W / cc.width**2, z)
    # 3) on the whole augmented state
    return embed(cost, idx, imap.D_aug)


#: Relative tolerance between cost.length and the system's pole_length.
_LENGTH_RTOL = 1e-6


def check_compatible(config: Config, system: System, source: str) -> None:
    """Check that the config's cost fits the system, before any trial runs.

    Called by :func:`pilco_cli.systems.build_system`, so ``pilco init``, ``collect``, ``run``
    and every other stage refuse a config whose cost cannot work on the system,
    instead of ``pilco optimize`` finding out after a trial has already run on the machine.

    Steps
    -----
    1. ``model.propagation = "particles"``: JAX installed (:func:`require_deep`), and no
       state constraints (SafePILCO's Q is a moment-matching quantity) (:func:`_check_particles`);
       ``model.kind = "bnn"``: JAX installed.
    2. Build the cost (:func:`build_cost`): a tip form needs exactly one angle, and
       ``cartpole_tip`` a non-angle state named ``x``.
    3. A tip form on a system that states its ``pole_length`` (m): ``cost.length`` must
       equal it, or the cost would aim at a point that is not the tip; a two-link form on a
       system that states its ``link_lengths``: ``cost.lengths`` must equal them.

    (The policy's sizes, ``policy.init_log_lengthscales`` against the augmented state, are
    checked by :func:`pilco_cli.systems.check_config_against_system`.)

    Raises
    ------
    UserError
        Naming ``source``, the key and what the system needs.
    """
    cc = config.cost
    # 1) particle propagation
    _check_particles(config, source)
    # 2) the cost's own requirements
    try:
        build_cost(config, system)
    except UserError as e:
        raise UserError(f"{source}: the cost does not fit the system: {e}") from None
    # 3) the tip's length
    if cc.form in ("double_pendulum_tip", "cart_double_pendulum_tip"):
        _check_link_lengths(config, system, source)
        return
    pole = getattr(system, "pole_length", None)
    if cc.form != "state" and pole is not None:
        ok = isinstance(pole, int | float) and not isinstance(pole, bool) and np.isfinite(pole)
        if not ok or pole <= 0:
            raise UserError(
                f"{source}: the system's pole_length must be a positive number of metres (or "
                f"None), got {pole!r}"
            )
        if not np.isclose(cc.length, pole, rtol=_LENGTH_RTOL, atol=0.0):
            raise UserError(
                f"{source}: cost.length = {cc.length:g} m but the system's pole is {pole:g} m "
                f"long (pivot to tip, its pole_length): cost.form = '{cc.form}' would measure "
                f"the distance of a point that is not the tip; set cost.length = {pole:g}"
            )


def _check_particles(config: Config, source: str) -> None:
    """``model.propagation = "particles"`` needs JAX and refuses state constraints; so does
    ``model.kind = "bnn"`` need JAX (its constraints are refused by the config's schema)."""
    if config.model.kind == "bnn":
        require_deep(source, "model.kind = 'bnn' (DeepPILCO's dropout network)")
    if config.model.propagation != "particles":
        return
    require_deep(source, "model.propagation = 'particles'")
    if config.safety.enabled:
        raise UserError(
            f"{source}: safety.enabled = true needs moment matching (the probability Q of "
            "staying in the safe box is computed from the predicted Gaussians), not "
            "model.propagation = 'particles'; set safety.enabled = false or another "
            "model.propagation"
        )


def _check_link_lengths(config: Config, system: System, source: str) -> None:
    """``cost.lengths`` against the system's ``link_lengths`` (m, inner first), if it states
    them (a UserError naming both otherwise)."""
    links = getattr(system, "link_lengths", None)
    if links is None:
        return
    lengths = config.cost.lengths
    try:
        links = tuple(float(v) for v in links)
    except (TypeError, ValueError):
        links = ()
    if len(links) != 2 or not all(np.isfinite(v) and v > 0 for v in links):
        raise UserError(
            f"{source}: the system's link_lengths must be two positive numbers of metres (or "
            f"None), got {getattr(system, 'link_lengths', None)!r}"
        )
    if not np.allclose(lengths, links, rtol=_LENGTH_RTOL, atol=0.0):
        want = ", ".join(f"{v:g}" for v in links)
        have = ", ".join(f"{v:g}" for v in lengths)
        raise UserError(
            f"{source}: cost.lengths = [{have}] m but the system's links are [{want}] m long "
            f"(hinge to hinge, hinge to tip; its link_lengths): cost.form = "
            f"'{config.cost.form}' would measure the distance of a point that is not the "
            f"outer tip; set cost.lengths = [{want}]"
        )


def initial_policy(
    config: Config, system: System, rng: np.random.Generator
) -> RBFPolicy | LinearPolicy:
    """The first policy of a run (before any optimisation).

    * ``rbf``: :func:`core.policy.init_rbf_policy` -- ``policy.n_basis`` centres drawn from
      the trig-augmented initial state distribution (:func:`core.learn.augmented_gaussian`),
      weights ``policy.init_target_std · N(0, 1)``, log length scales
      ``policy.init_log_lengthscales`` (default 0).
    * ``linear``: ``A = policy.init_target_std · N(0, 1)`` of shape (F, D_aug), ``b = 0``.

    Parameters
    ----------
    config : Config
    system : System
    rng : numpy.random.Generator
        ``RunDir.rng("policy-init", 1)`` in the stages.

    Returns
    -------
    RBFPolicy or LinearPolicy
    """
    pc = config.policy
    imap = input_map(system)
    if pc.kind == "rbf":
        mu0, Sigma0 = initial_state(config)
        log_ell = (
            np.zeros(imap.D_aug)
            if pc.init_log_lengthscales is None
            else np.asarray(pc.init_log_lengthscales, dtype=float)
        )
        return init_rbf_policy(
            rng,
            *augmented_gaussian(mu0, Sigma0, imap),
            pc.n_basis,
            imap.F,
            log_ell,
            pc.init_target_std,
        )
    A = pc.init_target_std * rng.standard_normal((imap.F, imap.D_aug))
    return LinearPolicy(A, np.zeros(imap.F))


def feedback_law(system: System, terms: list[DampingTerm]) -> Callable[[np.ndarray], np.ndarray]:
    """``x -> -Σ gain · x[state]`` over ``terms`` (:class:`pilco_cli.config.DampingTerm`),
    the same value on every control, of shape (F,): the guard's damping backup and the
    feedback of random exploration (``safety.random_feedback``)."""
    F = len(system.control_names)
    pairs = [(list(system.state_names).index(d.state), d.gain) for d in terms]

    def law(x: np.ndarray) -> np.ndarray:
        return np.full(F, -sum(g * x[i] for i, g in pairs), dtype=float)

    return law


def random_exploration(
    config: Config, system: System, rng: np.random.Generator
) -> Callable[[np.ndarray], np.ndarray]:
    """The controller of a random trial: uniform controls in [-u_max, u_max] from ``rng``
    (:func:`core.rollout.random_controller`, one draw per step), plus, with
    ``safety.random_feedback``, that state feedback, the sum clipped to the bounds."""
    u_max = np.asarray(system.u_max, dtype=np.float64)
    controller = random_controller(rng, u_max)
    if not (config.safety.enabled and config.safety.random_feedback):
        return controller
    feedback = feedback_law(system, config.safety.random_feedback)

    def with_feedback(x: np.ndarray) -> np.ndarray:
        return np.clip(controller(x) + feedback(x), -u_max, u_max)

    return with_feedback


def safety_constraints(config: Config, system: System) -> BoxConstraints | None:
    """The safe box of ``[safety]`` on the extended state ``[x, sin/cos of the angles]``.

    A ``state`` constraint reads that state (an angle state reads the angle itself, which the
    extended state holds as one of its first D entries); a ``tip`` constraint reads the pole
    tip of the cost's tip form: ``x + l sin θ`` ('x'; ``l sin θ`` for the pendulum) or
    ``-l cos θ`` ('y'), ``l = cost.length``. A missing bound is infinite.

    Returns
    -------
    core.safety.BoxConstraints or None
        None when ``safety.enabled`` is false.

    Raises
    ------
    UserError
        An unknown state name, or a tip constraint without a tip form of the cost.
    """
    sc = config.safety
    if not sc.enabled:
        return None
    names = tuple(system.state_names)
    D = len(names)
    N = D + 2 * len(system.angle_indices)
    rows, low, high, labels = [], [], [], []
    for k, c in enumerate(sc.constraints):
        a = np.zeros(N)
        if c.state is not None:
            if c.state not in names:
                raise UserError(
                    f"safety.constraints[{k}].state = {c.state!r} is not a state of the system "
                    f"[{', '.join(names)}]"
                )
            a[names.index(c.state)] = 1.0
            labels.append(c.state)
        else:
            form = config.cost.form
            if form not in ("cartpole_tip", "pendulum_tip"):
                raise UserError(
                    f"safety.constraints[{k}].tip = {c.tip!r} needs cost.form 'cartpole_tip' or "
                    f"'pendulum_tip' (the tip is the cost's), not {form!r}; constrain a state"
                )
            _one_angle(system, form)
            sin_i, cos_i = D, D + 1  # the one angle's sin and cos in the extended state
            length = float(config.cost.length)
            if c.tip == "x":
                a[sin_i] = length
                if form == "cartpole_tip":
                    a[names.index("x")] = 1.0
            else:
                a[cos_i] = -length
            labels.append(f"tip_{c.tip}")
        rows.append(a)
        low.append(-np.inf if c.low is None else c.low)
        high.append(np.inf if c.high is None else c.high)
    return BoxConstraints(np.array(rows), low, high, tuple(labels))


def require_deep(source: str, what: str) -> None:
    """Check that JAX, the optional extra ``pilco[deep]``, can be imported.

    Parameters
    ----------
    source : str
        Where the config came from, for the message.
    what : str
        The setting that needs it, e.g. ``"model.propagation = 'particles'"``.

    Raises
    ------
    UserError
        JAX is not installed: names the setting and the command that installs it.
    """
    try:
        import jax  # noqa: F401
    except ImportError:
        raise UserError(
            f"{source}: {what} needs JAX, which is not installed: pip install 'pilco[deep]' "
            "(or choose another setting)"
        ) from None


def particle_numbers(config: Config, system: System, rng: np.random.Generator):
    """The common random numbers of one optimisation in particle mode.

    :func:`core.particles.draw_numbers` of ``model.particles`` particles, ``system.steps``
    steps and one model output per state, from ``rng`` (``RunDir.rng("optimize", III)``);
    with ``model.particle_refit`` also the normals of the refitted clouds, and with
    ``model.particle_dropout`` the masks of the policy's ``policy.n_basis`` basis functions
    (each drawn after the others, so z0 and eps are those of the same run without them).

    Returns
    -------
    core.particles.ParticleNumbers
    """
    from core.particles import draw_numbers

    D = len(system.state_names)
    return draw_numbers(
        rng,
        config.model.particles,
        config.system.steps,
        D,
        D,
        refit=config.model.particle_refit,
        dropout=config.model.particle_dropout,
        n_basis=config.policy.n_basis,
    )


def policy_problem(
    config: Config,
    system: System,
    gp: GP,
    *,
    std_scale: float = 1.0,
    numbers=None,
    workers: Workers | None = None,
    dropout: bool = False,
) -> PolicyProblem:
    """J(θ)'s ingredients: the GP block, the cost, the initial state, the horizon.

    Parameters
    ----------
    config : Config
        ``model.propagation``, ``[cost]``, ``system.steps`` (H), ``system.init_mean/std``,
        ``policy.variance_jitter``.
    system : System
    gp : core.gp.GP or core.sparse.SparseGP
        Trained on inputs ``[augmented state, u]`` with one output per state, in state order.
    std_scale : float
        Factor on ``system.init_std`` in the initial state distribution
        (:func:`initial_state`): ``optimizer.init_std_scale`` for the problem the policy is
        optimised on, 1 (the default) for the prediction of a trial.
    numbers : core.particles.ParticleNumbers, optional
        The common random numbers (:func:`particle_numbers`); needed with
        ``model.propagation = "particles"``, which then gives a
        :class:`core.particles.ParticleProblem` (same interface; ``policy.variance_jitter``
        does not apply to its deterministic policy, ``model.particle_noise`` and
        ``model.particle_refit`` do).
    workers : core.parallel.Workers, optional
        Threads for J and dJ/dθ under moment matching, linearisation or the mean (the GP
        block's output pairs); the stage that made them closes them. None: one thread.
        Particle propagation runs on JAX's own threads.
    dropout : bool
        With particles and ``model.particle_dropout`` > 0: drop the policy's basis functions
        with the masks of ``numbers`` (the problem the policy is optimised on; the
        prediction of a trial has none, the default).

    Raises
    ------
    UserError
        If the GP does not predict every state's change (``model.targets`` a strict subset or
        reordered), which the long-term prediction needs.
    """
    imap = input_map(system)
    names = list(system.state_names)
    targets = list(config.model.targets or names)
    if targets != names or gp.E != imap.D or gp.D != imap.gp_dim:
        raise UserError(
            f"the long-term prediction needs a GP predicting the change of every state in state "
            f"order [{', '.join(names)}] from {imap.gp_dim} inputs; this model has {gp.E} "
            f"output(s) [{', '.join(targets)}] and {gp.D} inputs (leave model.targets unset)"
        )
    mu0, Sigma0 = initial_state(config, std_scale)
    if config.model.propagation == "particles":
        if numbers is None:
            raise ValueError("policy_problem: particle propagation needs its random numbers")
        from core.particles import ParticleProblem, gp_model

        return ParticleProblem(
            u_max=np.asarray(system.u_max, dtype=np.float64),
            model=gp_model(gp, noise=config.model.particle_noise),
            cost=build_cost(config, system),
            imap=imap,
            mu0=mu0,
            Sigma0=Sigma0,
            H=config.system.steps,
            numbers=numbers,
            exploration=config.cost.exploration,
            refit=config.model.particle_refit,
            policy_dropout=dropout and config.model.particle_dropout > 0,
        )
    return PolicyProblem(
        u_max=np.asarray(system.u_max, dtype=np.float64),
        dynamics=GPBlock(gp, config.model.propagation, workers=workers),
        cost=build_cost(config, system),
        imap=imap,
        mu0=mu0,
        Sigma0=Sigma0,
        H=config.system.steps,
        exploration=config.cost.exploration,
        variance_jitter=config.policy.variance_jitter,
        risk=safety_constraints(config, system),
        xi=config.safety.xi if config.safety.enforce else 0.0,
        penalty=config.safety.penalty,
    )
