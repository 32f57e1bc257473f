"""Particle propagation through a learned model and the Monte-Carlo J(θ) (MC-PILCO).

The alternative to moment matching (:mod:`core.propagate`), chosen by
``model.propagation = "particles"``: instead of a Gaussian pushed through the blocks, P points
(particles) are pushed through the deterministic pieces of :mod:`core.jaxblocks` and a sample
of the model's prediction, and J(θ) is their mean cost, differentiated by JAX's autodiff
(Amadio et al., MC-PILCO, 2022). One step, for every particle p at once:

    x̃_t = augment(x_t)                          (sin/cos of the angles)
    u_t = squash(π̃_θ(x̃_t))                      (the policy, then the sine squashing)
    Δ_t = model(θ-free args, [x̃_t, u_t], ε_t)   (a sample of the model's prediction)
    x_{t+1} = x_t + Δ_t                          (the GP targets are state differences,
                                                  :func:`core.dataset.training_data`)

with x_0 = μ_0 + L_0 z (L_0 L_0ᵀ = Σ_0). For the GP (:func:`gp_model`, full or sparse: one
predictive form, :func:`core.jaxblocks.gp_predict`) the sample is reparameterised,
``Δ_t = mean(q) + sqrt(var(q)) ∘ ε_t``, independently per output as the model's outputs are
independent GPs. The variance is the *latent* one (the posterior of the function, no
observation noise), MC-PILCO's choice and the quantity that moment matching propagates
(:class:`core.gp.GPBlock`: δ_ab(α_a² - tr(K̃_a⁻¹ Q^aa)), no σ_ε²), so the two J estimate the
same thing; ``noise=True`` adds σ_ε² (the model of a *measured* next state).

The cost follows the moment-matching J exactly: ``J = Σ_{t=1..H} (mean_p c(x_t^p) + b ·
std_p c(x_t^p))`` (x_0 is reported, not summed; b the exploration weight, 0 by default, and
std over the particles), so with b = 0 J is the mean over particles of Σ_{t=1..H} c(x_t).

Common random numbers
---------------------
z (P, D) and ε (H, P, E) (:class:`ParticleNumbers`) are drawn once, from a seeded
generator passed in (:func:`draw_numbers`), and held fixed for a whole optimisation: J(θ) is
then a deterministic, smooth function of θ, and L-BFGS-B (or CG, or Adam) can minimise it with
the exact gradient of that function from ``jax.grad``.

Model-agnostic
--------------
The model enters only as a :class:`ParticleModel`: a pure JAX function
``fn(args, q, eps_t) -> Δ`` of its arrays ``args``, the model inputs ``q = [x̃, u]`` (P, D_aug + F)
and the step's standard normals (P, E). A network model with per-particle dropout masks fixed
for a trajectory (DeepPILCO) is another such function (its masks in ``args``). DeepPILCO's
refit of the cloud (``refit=True``): after each step the particles are replaced by
``m + L ζ_t`` with m, L Lᵀ the cloud's sample mean and covariance and ζ_t (P, D) fixed
standard normals (:attr:`ParticleNumbers.refit`).

Policy dropout
--------------
MC-PILCO's regularisation of the policy optimisation (Amadio et al. 2022, who ablate it;
their code drops the RBF policy's basis activations with p = 0.25): with ``policy_dropout`` every
particle's policy output at step t uses ``(k(x̃, C) ∘ m_t^p) β`` instead of ``k(x̃, C) β``,
the masks m (H, P, n_basis) having entries 0 with probability p and 1 / (1 - p) otherwise
(so E[m] = 1 and the expected output is the policy's own). They are common random numbers
too (:attr:`ParticleNumbers.drop`, drawn after the others), fixed for the optimisation, so J
stays deterministic; MC-PILCO draws fresh masks at every Adam step instead. The policy
written and its prediction use no dropout.

Compilation
-----------
:func:`simulate` and the objective are compiled by ``jax.jit`` with the static structure
(:class:`Spec`: angle indices, the policy's and the cost's kind and sizes, the model's
function, refit) as a static argument, so a problem and every policy of the same structure
share one compiled function (JAX's own compilation cache; nothing is cached here).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from core import jaxblocks as jb
from core.dataset import InputMap
from core.propagate import Prediction

__all__ = [
    "ParticleModel",
    "ParticleNumbers",
    "ParticleProblem",
    "Spec",
    "draw_numbers",
    "gp_model",
    "gp_sample",
    "simulate",
]

#: Relative jitter (times the mean of the diagonal) of the cloud's covariance before its
#: Cholesky factor in the refit, plus this much absolute (state units squared).
REFIT_JITTER = 1e-10


# --------------------------------------------------------------------------------------------
# random numbers and models
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ParticleNumbers:
    """The common random numbers of one optimisation.

    Attributes
    ----------
    z0 : ndarray of shape (P, D)
        Standard normals of the initial particles, x_0 = μ_0 + L_0 z0.
    eps : ndarray of shape (H, P, E)
        Standard normals of the model samples, one per step, particle and output.
    refit : ndarray of shape (H, P, D) or None
        Standard normals of the refitted clouds (``refit=True`` only).
    drop : ndarray of shape (H, P, n_basis) or None
        Dropout masks of the RBF policy's basis functions, 0 or 1 / (1 - p) (module
        docstring, Policy dropout; ``dropout > 0`` only).
    """

    z0: np.ndarray
    eps: np.ndarray
    refit: np.ndarray | None = None
    drop: np.ndarray | None = None

    @property
    def P(self) -> int:
        return self.z0.shape[0]

    @property
    def H(self) -> int:
        return self.eps.shape[0]


def draw_numbers(
    rng: np.random.Generator,
    P: int,
    H: int,
    D: int,
    E: int,
    *,
    refit: bool = False,
    dropout: float = 0.0,
    n_basis: int = 0,
) -> ParticleNumbers:
    """Draw the common random numbers: z0 (P, D), then eps (H, P, E), then (refit) (H, P, D),
    then (dropout) the masks (H, P, n_basis); each later draw leaves the earlier ones as they
    are without it.

    Parameters
    ----------
    rng : numpy.random.Generator
        The stage's seeded generator (``RunDir.rng("optimize", III)`` in ``pilco optimize``).
    P, H, D, E : int
        Particles, steps, state dimension, model outputs.
    refit : bool
        Also draw the numbers of the refitted clouds.
    dropout : float
        Probability p in [0, 1) of dropping a basis function; with p > 0 the masks are
        ``(u >= p) / (1 - p)`` for uniform u (module docstring, Policy dropout).
    n_basis : int
        The RBF policy's basis functions (needed with ``dropout``).
    """
    if P < 2 or H < 1:
        raise ValueError(f"draw_numbers needs P >= 2 particles and H >= 1 steps, got {P}, {H}")
    if not 0.0 <= dropout < 1.0 or (dropout > 0 and n_basis < 1):
        raise ValueError(
            f"draw_numbers needs 0 <= dropout < 1 and, with dropout, n_basis >= 1; got "
            f"dropout {dropout}, n_basis {n_basis}"
        )
    z0 = rng.standard_normal((P, D))
    eps = rng.standard_normal((H, P, E))
    zeta = rng.standard_normal((H, P, D)) if refit else None
    drop = None
    if dropout > 0:
        drop = (rng.random((H, P, n_basis)) >= dropout) / (1.0 - dropout)
    return ParticleNumbers(z0, eps, zeta, drop)


@dataclass(frozen=True, eq=False)
class ParticleModel:
    """A dynamics model as one particle step, ``Δ = fn(args, q, eps_t)``.

    Attributes
    ----------
    fn : callable
        Pure JAX function of ``args``, the inputs q of shape (P, D_q) and the step's standard
        normals eps_t of shape (P, E), returning the sampled state changes (P, E). It is a
        static argument of the compiled objective: pass the same (module-level) function for
        every model of a kind, so that they share one compilation.
    args : dict of ndarrays
        The model's arrays (not differentiated).
    E : int
        Number of outputs (one per state).
    name : str
        For messages.
    """

    fn: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray]
    args: dict
    E: int
    name: str = "model"


def gp_sample(args, q: jnp.ndarray, eps_t: jnp.ndarray) -> jnp.ndarray:
    """Reparameterised sample of an SE model's prediction: ``mean + sqrt(var) ∘ eps_t``.

    ``var`` is the latent variance plus ``args["noise"] · σ_ε²`` (``noise`` 0 or 1,
    :func:`gp_model`).

    Parameters
    ----------
    args : dict
        :func:`core.jaxblocks.gp_arrays` of the model and ``noise``.
    q : array of shape (P, D_q)
    eps_t : array of shape (P, E)
    """
    mean, var = jb.gp_predict(args, q)
    var = var + args["noise"] * args["sn2"][None, :]
    return mean + jb.safe_sqrt(var) * eps_t


def gp_model(model, *, noise: bool = False) -> ParticleModel:
    """The full GP (:class:`core.gp.GP`) or the sparse GP (:class:`core.sparse.SparseGP`) as a
    :class:`ParticleModel` (:func:`gp_sample`).

    Parameters
    ----------
    model : core.gp.SEModel
    noise : bool
        Include the observation noise σ_ε² in the sample (default: the latent variance only,
        as MC-PILCO and as moment matching).
    """
    args = jb.gp_arrays(model)
    args["noise"] = np.asarray(1.0 if noise else 0.0)
    return ParticleModel(gp_sample, args, int(model.E), type(model).__name__)


# --------------------------------------------------------------------------------------------
# the simulation and the objective (pure JAX)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Spec:
    """Static structure of a particle problem (hashable; a static argument of the jit).

    Attributes
    ----------
    angles : tuple of int
        Angle indices of the state.
    policy : core.jaxblocks.PolicySpec
    cost : core.jaxblocks.CostSpec
    model_fn : callable
        :attr:`ParticleModel.fn`.
    refit : bool
        Refit a Gaussian to the cloud after every step.
    dropout : bool
        Drop the policy's basis functions with the masks ``data["drop"]``.
    """

    angles: tuple[int, ...]
    policy: jb.PolicySpec
    cost: jb.CostSpec
    model_fn: Callable
    refit: bool = False
    dropout: bool = False


def _cloud_moments(x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Sample mean (D,) and covariance (D, D) (divisor P - 1) of particles x (P, D)."""
    m = x.mean(0)
    d = x - m
    return m, d.T @ d / (x.shape[0] - 1)


def simulate(theta: jnp.ndarray, data: dict, spec: Spec) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Particle trajectories and their immediate costs under the policy parameters θ.

    Parameters
    ----------
    theta : array of shape (n_params,)
        The policy's flat parameter vector.
    data : dict
        ``mu0`` (D,), ``L0`` (D, D), ``z0`` (P, D), ``eps`` (H, P, E), ``refit`` (H, P, D)
        (refit only), ``drop`` (H, P, n_basis) (dropout only), ``u_max`` (F,), ``cost``
        (:func:`core.jaxblocks.cost_arrays`), ``model`` (the model's args).
    spec : Spec

    Returns
    -------
    states : array of shape (H + 1, P, D)
        x_t of every particle, t = 0..H.
    costs : array of shape (H + 1, P)
        c(x_t) (on the augmented state).

    Steps
    -----
    1) x_0 = μ_0 + z0 L_0ᵀ;
    2) per step (``lax.scan`` over eps, each step under ``jax.checkpoint`` saving only
       :data:`core.jaxblocks.IK_NAME`): augment,
       policy (with the step's dropout masks), squash, the model's sample on [x̃, u], x + Δ;
       (refit) m + ζ_t Lᵀ from the cloud's mean and covariance;
    3) the cost of every x_t.
    """

    def cost(x):
        return jb.apply_cost(spec.cost, data["cost"], jb.augment(x, spec.angles))

    policy = jb.prepare_policy(spec.policy, theta)  # the RBF weights, once

    def step(x, inputs):
        eps_t, zeta_t, drop_t = inputs
        xa = jb.augment(x, spec.angles)
        mask = drop_t if spec.dropout else None
        u = jb.squash(jb.policy_output(spec.policy, policy, xa, mask), data["u_max"])
        x1 = x + spec.model_fn(data["model"], jnp.concatenate([xa, u], axis=1), eps_t)
        if spec.refit:
            m, S = _cloud_moments(x1)
            jitter = REFIT_JITTER * (jnp.trace(S) / S.shape[0] + 1.0)
            L = jnp.linalg.cholesky(S + jitter * jnp.eye(S.shape[0]))
            x1 = m + zeta_t @ L.T
        return x1, x1

    # 1) initial particles
    x0 = data["mu0"] + data["z0"] @ data["L0"].T
    # 2) the steps; checkpointed: the backward pass recomputes a step's (E, P, n) kernel arrays
    # (cheap) but keeps the GP's products k iK (E, P, n) of every step (costly to recompute)
    eps = data["eps"]
    zeta = data["refit"] if spec.refit else jnp.zeros(eps.shape[:2] + (0,))
    drop = data["drop"] if spec.dropout else jnp.zeros(eps.shape[:2] + (0,))
    saved = jax.checkpoint_policies.save_only_these_names(jb.IK_NAME)
    _, xs = jax.lax.scan(jax.checkpoint(step, policy=saved), x0, (eps, zeta, drop))
    states = jnp.concatenate([x0[None], xs], axis=0)
    # 3) costs
    costs = jax.vmap(cost)(states)
    return states, costs


def _objective(theta, data, spec):
    """J(θ) and the per-step moments of the cloud (the auxiliary output)."""
    states, costs = simulate(theta, data, spec)
    cost_mean = costs.mean(1)
    cost_var = costs.var(1, ddof=1)
    J = cost_mean[1:].sum() + data["exploration"] * jb.safe_sqrt(cost_var[1:]).sum()
    mu, Sigma = jax.vmap(_cloud_moments)(states)
    return J, (mu, Sigma, cost_mean, cost_var)


_value_and_grad = jax.jit(jax.value_and_grad(_objective, has_aux=True), static_argnames="spec")
_simulate = jax.jit(simulate, static_argnames="spec")


# --------------------------------------------------------------------------------------------
# the problem
# --------------------------------------------------------------------------------------------


def _sqrt_psd(S: np.ndarray) -> np.ndarray:
    """A square root L with L Lᵀ = S: the Cholesky factor, or V diag(sqrt w) for a singular S."""
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (S + S.T))
        return V * np.sqrt(np.maximum(w, 0.0))


@dataclass(frozen=True, eq=False)
class ParticleProblem:
    """Everything the particle J(θ) depends on besides θ; the interface of
    :class:`core.learn.PolicyProblem` (``predict``, ``H``, ``u_max``, no state constraints),
    so :func:`core.learn.improve_policy` optimises it unchanged.

    Attributes
    ----------
    u_max : ndarray of shape (F,)
    model : ParticleModel
        One output per state, in state order.
    cost : core.cost.SaturatingCost or core.cost.QuadraticCost
        On the augmented state.
    imap : InputMap
    mu0 : ndarray of shape (D,)
    Sigma0 : ndarray of shape (D, D)
    H : int
        Horizon in steps (must equal ``numbers.H``).
    numbers : ParticleNumbers
        The common random numbers (P particles).
    exploration : float
        Weight b of b · std_p[c(x_t)].
    refit : bool
        Refit a Gaussian to the cloud after every step (DeepPILCO; needs ``numbers.refit``).
    policy_dropout : bool
        Drop the RBF policy's basis functions with ``numbers.drop`` (module docstring, Policy
        dropout): the objective of the optimisation; the prediction of the policy written
        uses a problem without it.
    risk, xi, penalty
        No state constraints (``risk`` None) in particle mode: SafePILCO's Q is a
        moment-matching quantity here.
    """

    u_max: np.ndarray
    model: ParticleModel
    cost: Any
    imap: InputMap
    mu0: np.ndarray
    Sigma0: np.ndarray
    H: int
    numbers: ParticleNumbers
    exploration: float = 0.0
    refit: bool = False
    policy_dropout: bool = False
    risk: None = field(default=None, init=False)
    xi: float = field(default=0.0, init=False)
    penalty: str = field(default="1-Q", init=False)

    def __post_init__(self) -> None:
        D, n = self.imap.D, self.numbers
        if self.model.E != D:
            raise ValueError(
                f"the particle model needs one output per state ({D}), has {self.model.E}"
            )
        if n.z0.shape[1] != D or n.eps.shape != (self.H, n.P, D):
            raise ValueError(
                f"random numbers of shapes {n.z0.shape}, {n.eps.shape} do not fit P = {n.P} "
                f"particles, H = {self.H} steps, D = {D} states"
            )
        if self.refit and (n.refit is None or n.refit.shape != (self.H, n.P, D)):
            raise ValueError(
                "refit needs numbers.refit of shape (H, P, D) (draw_numbers(refit=True))"
            )
        if self.policy_dropout and (n.drop is None or n.drop.shape[:2] != (self.H, n.P)):
            raise ValueError(
                "policy_dropout needs numbers.drop of shape (H, P, n_basis) "
                "(draw_numbers(dropout=p, n_basis=...))"
            )

    @property
    def P(self) -> int:
        """Number of particles."""
        return self.numbers.P

    def _data(self) -> dict:
        data = {
            "mu0": np.asarray(self.mu0, dtype=float),
            "L0": _sqrt_psd(np.asarray(self.Sigma0, dtype=float)),
            "z0": self.numbers.z0,
            "eps": self.numbers.eps,
            "u_max": np.asarray(self.u_max, dtype=float),
            "cost": jb.cost_arrays(self.cost),
            "model": self.model.args,
            "exploration": np.asarray(float(self.exploration)),
        }
        if self.refit:
            data["refit"] = self.numbers.refit
        if self.policy_dropout:
            data["drop"] = self.numbers.drop
        return data

    def _spec(self, policy) -> Spec:
        pspec = jb.policy_spec(policy)
        if self.policy_dropout and (
            pspec.kind != "rbf" or self.numbers.drop.shape[2] != pspec.n_basis
        ):
            raise ValueError(
                f"policy dropout needs an RBF policy of {self.numbers.drop.shape[2]} basis "
                f"functions (the masks'), not a {pspec.kind} policy"
                + (f" of {pspec.n_basis}" if pspec.kind == "rbf" else "")
            )
        return Spec(
            tuple(self.imap.angle_indices),
            pspec,
            jb.cost_spec(self.cost),
            self.model.fn,
            bool(self.refit),
            bool(self.policy_dropout),
        )

    def predict(self, policy, *, grad: bool = False) -> Prediction:
        """The particle cloud's per-step moments, J and (when asked) dJ/dθ under ``policy``.

        Returns
        -------
        core.propagate.Prediction
            ``mu`` (H+1, D) and ``Sigma`` (H+1, D, D): the sample mean and covariance of the
            particles; ``cost_mean``, ``cost_var`` (H+1,): the mean and variance of c(x_t)
            over the particles; J; ``dJdp`` by autodiff (with ``grad``).
        """
        theta = np.asarray(policy.params, dtype=float)
        # one compiled function for both (the gradient of the one prediction without it is
        # cheaper than a second compilation)
        (J, aux), g = _value_and_grad(theta, self._data(), self._spec(policy))
        mu, Sigma, cost_mean, cost_var = (np.asarray(a) for a in aux)
        return Prediction(mu, Sigma, cost_mean, cost_var, float(J), np.asarray(g) if grad else None)

    def rollout(self, policy) -> tuple[np.ndarray, np.ndarray]:
        """The particles themselves: states (H+1, P, D) and immediate costs (H+1, P)."""
        states, costs = _simulate(
            np.asarray(policy.params, dtype=float), self._data(), self._spec(policy)
        )
        return np.asarray(states), np.asarray(costs)
