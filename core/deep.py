"""DeepPILCO's long-term prediction and policy search on the dropout network.

See docs/maths.md §deeppilco and Gal, McAllister & Rasmussen (2016), "Improving PILCO with
Bayesian neural network dynamics models".

The propagation is :class:`core.particles.ParticleProblem` (the particle machinery shared with
MC-PILCO) with the network as its model and the cloud refitted after every step:

* K particles start at ``x_0^(k) = μ0 + L0 z0^(k)`` (``L0 L0ᵀ = Σ0``);
* particle k keeps one dropout mask (one sample of the dynamics function,
  :func:`core.bnn.draw_masks`) for the whole trajectory: the masks are the model's arrays
  (:func:`bnn_model`), row k for particle k;
* each step: the augmented state and the squashed control of every particle, then
  ``x' = x_t + f_k([x̃, u]) + sqrt(noise_var) ε_t`` (:func:`bnn_sample`; ``noise_var`` the
  network's residual variance, :mod:`core.bnn`), then the paper's moment matching of the
  cloud: its sample mean ``m`` and covariance ``S``, and the particles resampled as
  ``x_{t+1}^(k) = m + chol(S) ζ_t^(k)`` with fixed standard normals ζ (``refit=True``);
  without refit the particles themselves go on (the paper's ablation);
* ``J = Σ_{t=1..H} (mean_k c(x_t^(k)) + b std_k c(x_t^(k)))``, the time indexing of the
  moment-matching J, and its gradient by JAX.

All random numbers -- masks, z0, ε, ζ -- are drawn once per optimisation (:func:`draw`):
J(θ) is then a deterministic function (common random numbers) that :func:`adam_policy`
minimises with Adam, DeepPILCO's optimiser. With ``resample`` each Adam step takes its
gradient on its own draw instead (:func:`step_numbers`: fresh masks and normals, a
stochastic gradient of the expected J, as the public PyTorch port of DeepPILCO optimises),
so the policy cannot fit the K particles' particular model samples; the draw of step k is a
function of one seed and k.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

from core import bnn as B
from core.dataset import InputMap
from core.learn import policy_bounds
from core.moments import Block
from core.optimize import Evaluation, OptimizeResult
from core.particles import ParticleModel, ParticleNumbers, ParticleProblem, draw_numbers

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

__all__ = [
    "LR_DECAYS",
    "adam_policy",
    "bnn_model",
    "bnn_sample",
    "deep_problem",
    "draw",
    "learning_rate_at",
    "step_numbers",
]

#: The learning-rate schedules of :func:`adam_policy`.
LR_DECAYS = ("constant", "cosine")
#: The cosine schedule's last rate, as a fraction of the first.
COSINE_FLOOR = 0.01


def learning_rate_at(k: int, steps: int, learning_rate: float, decay: str = "constant") -> float:
    """The step size of Adam step ``k`` (0-based) of ``steps`` under ``decay``.

    ``"constant"``: ``learning_rate`` at every step. ``"cosine"``: from ``learning_rate`` at
    ``k = 0`` down to :data:`COSINE_FLOOR` times it at ``k = steps``,
    ``lr_k = lr (f + (1 - f) (1 + cos(pi k / steps)) / 2)`` with ``f`` the floor (the
    "cosine annealing" of Loshchilov & Hutter 2017, without restarts): large early steps that
    can leave a flat start, small late ones, so that the iterate kept does not wander on
    the noise of per-step draws.

    Raises
    ------
    ValueError
        For another ``decay``.
    """
    if decay == "constant":
        return float(learning_rate)
    if decay != "cosine":
        raise ValueError(f"decay {decay!r} is not one of {LR_DECAYS}")
    f = COSINE_FLOOR
    return float(learning_rate * (f + (1.0 - f) * 0.5 * (1.0 + np.cos(np.pi * k / max(steps, 1)))))


def _sample(activation: str):
    def sample(args, q: jnp.ndarray, eps_t: jnp.ndarray) -> jnp.ndarray:
        delta = B.forward(args["params"], args["stats"], q, args["masks"], activation)
        return delta + jnp.sqrt(args["noise_var"])[None, :] * eps_t

    sample.__name__ = sample.__qualname__ = f"bnn_sample_{activation}"
    sample.__doc__ = (
        f"One particle step of a {activation} dropout network: ``f_k(q) + sqrt(noise_var) "
        "eps_t``, row k under mask row k."
    )
    return sample


#: The model function of :class:`core.particles.ParticleModel` per activation: module-level,
#: so every network of one activation shares one compiled objective.
_SAMPLES = {name: _sample(name) for name in B.ACTIVATIONS}


def bnn_sample(args, q: jnp.ndarray, eps_t: jnp.ndarray, activation: str = "relu"):
    """Sampled state changes of K particles: ``forward(q; masks) + sqrt(noise_var) ε_t``.

    Parameters
    ----------
    args : dict
        ``params``, ``stats`` (:meth:`core.bnn.BNN.params`, :meth:`core.bnn.BNN.stats`),
        ``masks`` (one (K, n_l) array per hidden layer), ``noise_var`` (E,).
    q : array of shape (K, D)
    eps_t : array of shape (K, E)
    activation : {"relu", "tanh"}

    Returns
    -------
    array of shape (K, E)
    """
    return _SAMPLES[activation](args, q, eps_t)


def bnn_model(bnn: B.BNN, masks, *, noise: bool = True) -> ParticleModel:
    """The network under fixed per-particle masks as a :class:`core.particles.ParticleModel`.

    Parameters
    ----------
    bnn : core.bnn.BNN
    masks : sequence of ndarray
        One (K, n_l) mask per hidden layer (:func:`core.bnn.draw_masks`).
    noise : bool
        Add the residual noise ``sqrt(noise_var) ε`` to each step (default), else the
        network's output alone.
    """
    masks = [np.asarray(m, dtype=np.float64) for m in masks]
    if [m.shape[1] for m in masks] != list(bnn.hidden) or len({m.shape[0] for m in masks}) != 1:
        raise ValueError(f"masks of shapes {[m.shape for m in masks]} for hidden {bnn.hidden}")
    args = {
        "params": [
            (np.asarray(W), np.asarray(b)) for W, b in zip(bnn.weights, bnn.biases, strict=True)
        ],
        "stats": tuple(np.asarray(a) for a in (bnn.x_mean, bnn.x_std, bnn.y_mean, bnn.y_std)),
        "masks": masks,
        "noise_var": bnn.noise_var if noise else np.zeros(bnn.E),
    }
    return ParticleModel(_SAMPLES[bnn.activation], args, bnn.E, f"BNN {list(bnn.hidden)}")


def draw(
    rng: np.random.Generator, K: int, bnn: B.BNN, D: int, H: int
) -> tuple[list[np.ndarray], ParticleNumbers]:
    """The random numbers of one optimisation: the masks first, then z0, ε and ζ.

    Parameters
    ----------
    rng : numpy.random.Generator
        The stage's generator (``RunDir.rng("optimize", III)``).
    K : int
        Particles; more than D, so the cloud's covariance has full rank.
    bnn : core.bnn.BNN
    D : int
        State dimension.
    H : int
        Horizon in steps.

    Returns
    -------
    masks : list of ndarray
        One (K, n_l) mask per hidden layer.
    numbers : core.particles.ParticleNumbers
        ``z0`` (K, D), ``eps`` (H, K, E), ``refit`` (H, K, D).
    """
    if K <= D:
        raise ValueError(f"{K} particles cannot have a full-rank covariance in {D} dimensions")
    masks = B.draw_masks(rng, K, bnn.hidden, bnn.dropout)
    return masks, draw_numbers(rng, K, H, D, bnn.E, refit=True)


def step_numbers(
    seed: int, k: int, K: int, bnn: B.BNN, D: int, H: int
) -> tuple[list[np.ndarray], ParticleNumbers]:
    """The random numbers of Adam step k of a resampling optimisation (:func:`adam_policy`).

    :func:`draw` from ``numpy.random.default_rng([seed, k])``: step k's masks and normals
    depend on the seed and k only, not on how many optimisations (restarts) ran before.

    Parameters
    ----------
    seed : int
        Non-negative; drawn once per stage from the stage's generator.
    k : int
        The Adam step (1..steps).
    K, bnn, D, H
        As :func:`draw`.
    """
    return draw(np.random.default_rng([int(seed), int(k)]), K, bnn, D, H)


def deep_problem(
    bnn: B.BNN,
    masks,
    numbers: ParticleNumbers,
    *,
    u_max: np.ndarray,
    cost: Block,
    imap: InputMap,
    mu0: np.ndarray,
    Sigma0: np.ndarray,
    H: int,
    exploration: float = 0.0,
    refit: bool = True,
    noise: bool = True,
) -> ParticleProblem:
    """DeepPILCO's J(θ) as a :class:`core.particles.ParticleProblem` (module docstring).

    Parameters
    ----------
    bnn : core.bnn.BNN
        On ``[augmented state, u]``, one output per state in state order (E = D).
    masks, numbers
        :func:`draw`.
    u_max, cost, imap, mu0, Sigma0, H, exploration
        As :class:`core.particles.ParticleProblem`.
    refit : bool
        The moment matching of the cloud after every step (DeepPILCO); False: the particles
        themselves.
    noise : bool
        The residual noise in each step (:func:`bnn_model`).
    """
    return ParticleProblem(
        u_max=np.asarray(u_max, dtype=np.float64),
        model=bnn_model(bnn, masks, noise=noise),
        cost=cost,
        imap=imap,
        mu0=np.asarray(mu0, dtype=np.float64),
        Sigma0=np.asarray(Sigma0, dtype=np.float64),
        H=int(H),
        numbers=numbers,
        exploration=float(exploration),
        refit=bool(refit),
    )


def adam_policy(
    problem: ParticleProblem,
    policy: Block,
    *,
    steps: int,
    learning_rate: float,
    lengthscale_range: tuple[float, float] | None = None,
    callback: Callable[[Evaluation], None] | None = None,
    resample: Callable[[int], ParticleProblem] | None = None,
    decay: str = "constant",
) -> tuple[Block, OptimizeResult]:
    """Minimise J(θ) by Adam on its gradient (DeepPILCO's policy optimisation, and MC-PILCO's
    for the GP particles with ``optimizer.method = "Adam"``).

    Parameters
    ----------
    problem : core.particles.ParticleProblem
        (:func:`deep_problem`, or any problem with ``predict(policy, grad=True)``.)
    policy : Block
        The start (a warm start); its parameters are θ0.
    steps : int
        Adam steps; J is evaluated ``steps + 1`` times (the last parameters too).
    learning_rate : float
        The step size (of the first step, with ``decay``).
    lengthscale_range : (float, float) or None
        Bounds on an RBF policy's length scales (:func:`core.learn.policy_bounds`); each step
        is projected onto them.
    callback : callable, optional
        Called with each :class:`core.optimize.Evaluation`.
    resample : callable, optional
        ``resample(k)`` is the problem whose gradient the k-th step (k = 1..steps - 1) takes,
        each with its own random numbers (:func:`step_numbers`): stochastic gradient descent
        on the expected J, and the last θ is returned (SGD's iterate). J at θ0 (with the first
        step's gradient) and at the last θ are evaluated on ``problem``; the J of the other
        evaluations are each on their own draw, not comparable, and choosing between θ0 and
        the last θ by one draw of K particles would keep θ0 by the draw's noise alone
        wherever J is flat. Without it every evaluation is on ``problem`` and the best
        evaluated θ is returned.
    decay : {"constant", "cosine"}
        The learning-rate schedule (:func:`learning_rate_at`).

    Returns
    -------
    policy : Block
        The policy with the best evaluated parameters, never worse than the start on
        ``problem`` (with ``resample``: the last parameters, or the start where the last J
        or gradient is not finite).
    result : core.optimize.OptimizeResult
        ``message`` says how many steps of which learning rate ran, and whether resampled.

    Steps
    -----
    1) evaluate J and its gradient on ``problem`` (on ``resample(k)`` for 0 < k < steps),
       record, keep the best (with ``resample``: keep the last);
    2) (not after the last evaluation) one Adam step (:func:`core.bnn.adam_update`) of the
       step size :func:`learning_rate_at` gives, projected onto the bounds.
    """
    learning_rate_at(0, steps, learning_rate, decay)  # a bad decay fails before any work
    bounds = policy_bounds(policy, lengthscale_range)
    theta = jnp.clip(
        jnp.asarray(np.array(policy.params, dtype=np.float64)), bounds[:, 0], bounds[:, 1]
    )
    state = B.adam_init(theta)
    trace: list[Evaluation] = []
    best_J, best_p = np.inf, np.asarray(theta)
    for k in range(int(steps) + 1):
        # 1) evaluate
        t0 = time.perf_counter()
        p = np.asarray(theta)
        on_problem = resample is None or k in (0, steps)
        pred = (problem if on_problem else resample(k)).predict(policy.with_params(p), grad=True)
        J, g = float(pred.J), np.asarray(pred.dJdp)
        finite = bool(np.isfinite(J) and np.all(np.isfinite(g)))
        if not finite:
            J, g = 1e10, np.zeros_like(p)
        ev = Evaluation(k, J, float(np.linalg.norm(g)), time.perf_counter() - t0)
        trace.append(ev)
        if resample is None:
            keep = J < best_J
        else:  # the start, then the last iterate unless its J is not finite
            keep = k == 0 or (k == steps and finite)
        if keep:
            best_J, best_p = J, p.copy()
        if callback is not None:
            callback(ev)
        if k == steps:
            break
        # 2) one step
        lr = learning_rate_at(k, int(steps), learning_rate, decay)
        theta, state = B.adam_update(theta, jnp.asarray(g), state, lr)
        theta = jnp.clip(theta, bounds[:, 0], bounds[:, 1])
    how = ", each on its own random numbers" if resample is not None else ""
    if decay != "constant":
        how = f", {decay} decay to {COSINE_FLOOR * 100:g} % of it{how}"
    result = OptimizeResult(
        p=best_p,
        J=best_J,
        J0=trace[0].J,
        n_evals=len(trace),
        message=f"Adam: {int(steps)} steps of learning rate {learning_rate:g}{how}",
        trace=trace,
    )
    return policy.with_params(best_p), result
