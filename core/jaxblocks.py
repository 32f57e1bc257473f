"""JAX versions of the pieces of one prediction step, pointwise and batched over particles.

The moment-matching path (:mod:`core.propagate`) pushes Gaussians through the blocks with
analytic derivatives; the particle methods (:mod:`core.particles`, and DeepPILCO's network
model) push *points* through the same functions and differentiate by JAX's autodiff. This
module holds those functions, each the deterministic counterpart of a numpy implementation
in ``core`` and equal to it to round-off (tests/core/test_particles.py checks 1e-10):

* :func:`augment` -- ``[non-angle states, sin θ_1, cos θ_1, ...]`` (:func:`core.dataset.augment`);
* :func:`se_kernel` -- the SE-ARD kernel matrix (:func:`core.kernels.se_kernel`);
* :func:`linear_policy`, :func:`rbf_policy` -- ``evaluate`` of :class:`core.policy.LinearPolicy`
  and :class:`core.policy.RBFPolicy` from their flat parameter vectors (their ``params``);
  :func:`policy_spec` and :func:`apply_policy` dispatch on a hashable description, and
  :func:`prepare_policy` / :func:`policy_output` split it into the part computed once per θ
  (the RBF weights) and the part per state;
* :func:`squash` -- ``u_max (9 sin y + sin 3y) / 8`` (:class:`core.squash.SinSquash`);
* :func:`saturating_cost`, :func:`quadratic_cost` -- the pointwise cost ``c(v)`` (``evaluate``
  of :class:`core.cost.SaturatingCost` / :class:`core.cost.QuadraticCost`, not the
  expectation); :func:`cost_spec` / :func:`cost_arrays` / :func:`apply_cost` dispatch;
* :func:`gp_arrays`, :func:`gp_predict` -- the predictive mean and latent variance of an SE
  model at points (:func:`core.gp.predict`), for the full GP (training inputs, β = K̃⁻¹ y,
  K̃⁻¹) and the sparse GP (pseudo-inputs, its β and ``iK`` in place of K̃⁻¹) alike;
* :func:`safe_sqrt` -- ``sqrt(max(v, 0))`` whose gradient is 0 (not NaN) where ``v <= 0``.

Every function is pure: arrays in, arrays out, no state. Static structure (angle indices,
sizes, the kind of a policy or cost) is passed as hashable Python values so that the
functions can be traced under ``jax.jit`` with those as static arguments.

Precision
---------
Importing this module switches JAX to float64 (``jax_enable_x64``), here and only here: the
particle objective is compared with finite differences at 1e-6 relative, and ``core`` is
float64 everywhere (docs/design.md). It is a process-wide JAX setting, made when (and only
when) a particle or network module is imported (they import this one); the moment-matching
path never imports JAX.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402  (after the precision switch)
import jax.scipy.linalg as jsl  # noqa: E402
import numpy as np  # noqa: E402
from jax.ad_checkpoint import checkpoint_name  # noqa: E402

from core.cost import QuadraticCost, SaturatingCost  # noqa: E402
from core.policy import LinearPolicy, RBFPolicy, VarianceJitter  # noqa: E402

__all__ = [
    "IK_NAME",
    "CostSpec",
    "PolicySpec",
    "apply_cost",
    "apply_policy",
    "augment",
    "cost_arrays",
    "cost_spec",
    "gp_arrays",
    "gp_predict",
    "linear_policy",
    "policy_output",
    "policy_spec",
    "prepare_policy",
    "quadratic_cost",
    "rbf_policy",
    "rbf_weights",
    "safe_sqrt",
    "saturating_cost",
    "se_kernel",
    "squash",
]


#: Name (:func:`jax.ad_checkpoint.checkpoint_name`) of the product ``k iK`` in
#: :func:`gp_predict`: a checkpointed particle step saves it for the backward pass instead of
#: recomputing it (:func:`core.particles.simulate`).
IK_NAME = "gp_k_iK"


# --------------------------------------------------------------------------------------------
# elementary pieces
# --------------------------------------------------------------------------------------------


def safe_sqrt(v: jnp.ndarray) -> jnp.ndarray:
    """``sqrt(max(v, 0))`` elementwise, with gradient 0 where ``v <= 0`` (not NaN or inf)."""
    pos = v > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, v, 1.0)), 0.0)


def augment(x: jnp.ndarray, angle_indices: Sequence[int]) -> jnp.ndarray:
    """Replace each angle by its (sin, cos) pair, after the non-angle states.

    Parameters
    ----------
    x : array of shape (..., D)
    angle_indices : sequence of int (static)

    Returns
    -------
    array of shape (..., D + len(angle_indices))
        ``[x[..., non-angle], sin x[..., θ_1], cos x[..., θ_1], ...]``, as
        :func:`core.dataset.augment`.
    """
    D = x.shape[-1]
    angles = [int(i) for i in angle_indices]
    free = [i for i in range(D) if i not in angles]
    if not angles:
        return x
    theta = x[..., angles]
    trig = jnp.stack([jnp.sin(theta), jnp.cos(theta)], axis=-1).reshape(x.shape[:-1] + (-1,))
    return jnp.concatenate([x[..., free], trig], axis=-1)


def se_kernel(x: jnp.ndarray, X: jnp.ndarray, log_ell: jnp.ndarray, sf2) -> jnp.ndarray:
    """SE-ARD kernel matrix ``sf2 exp(-½ |(x_r - X_i) / ℓ|²)`` of shape (N, n).

    The same squared-distance expansion (clipped at 0) as :func:`core.kernels.se_kernel`.

    Parameters
    ----------
    x : array of shape (N, D)
    X : array of shape (n, D)
    log_ell : array of shape (D,)
    sf2 : float or 0-d array
    """
    il = jnp.exp(-log_ell)
    xs, Xs = x * il, X * il
    d2 = (xs * xs).sum(1)[:, None] + (Xs * Xs).sum(1)[None, :] - 2.0 * (xs @ Xs.T)
    return sf2 * jnp.exp(-0.5 * jnp.maximum(d2, 0.0))


def squash(y: jnp.ndarray, u_max: jnp.ndarray) -> jnp.ndarray:
    """Sine squashing ``u = u_max (9 sin y + sin 3y) / 8`` (:class:`core.squash.SinSquash`).

    Parameters
    ----------
    y : array of shape (..., F)
    u_max : array of shape (F,)
    """
    return u_max * (9.0 * jnp.sin(y) + jnp.sin(3.0 * y)) / 8.0


# --------------------------------------------------------------------------------------------
# policies
# --------------------------------------------------------------------------------------------


def linear_policy(params: jnp.ndarray, x: jnp.ndarray, F: int, D: int) -> jnp.ndarray:
    """``A x + b`` from ``params = concat(A.ravel(), b)`` (:class:`core.policy.LinearPolicy`).

    Parameters
    ----------
    params : array of shape (F D + F,)
    x : array of shape (N, D)
    F, D : int (static)

    Returns
    -------
    array of shape (N, F)
    """
    A = params[: F * D].reshape(F, D)
    b = params[F * D :]
    return x @ A.T + b


def rbf_weights(
    params: jnp.ndarray, n_basis: int, D: int, F: int, sf2: float, sn2: float
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The RBF network of :class:`core.policy.RBFPolicy`'s parameters: centres, weights, ℓ.

    Parameters
    ----------
    params : array of shape (n_basis D + n_basis F + D,)
        ``concat(centres.ravel(), targets.ravel(), log_ell)``, the policy's ``params``.
    n_basis, D, F : int (static)
    sf2, sn2 : float (static)
        The policy's fixed signal and noise variances.

    Returns
    -------
    C : array of shape (n_basis, D)
    beta : array of shape (n_basis, F)
        ``(K + sn2 I)⁻¹ y``, the policy's ``weights``.
    log_ell : array of shape (D,)

    Steps
    -----
    1) unpack the centres C, pseudo-targets y and log length scales;
    2) K = k(C, C) (symmetrised), its Cholesky factor with sn2 on the diagonal, β.
    """
    # 1) unpack
    nc, ny = n_basis * D, n_basis * F
    C = params[:nc].reshape(n_basis, D)
    y = params[nc : nc + ny].reshape(n_basis, F)
    log_ell = params[nc + ny :]
    # 2) weights
    K = se_kernel(C, C, log_ell, sf2)
    K = 0.5 * (K + K.T)
    L = jnp.linalg.cholesky(K + sn2 * jnp.eye(n_basis))
    return C, jsl.cho_solve((L, True), y), log_ell


def rbf_policy(
    params: jnp.ndarray, x: jnp.ndarray, n_basis: int, D: int, F: int, sf2: float, sn2: float
) -> jnp.ndarray:
    """``k(x, C) β``, ``β = (K + sn2 I)⁻¹ y`` (:class:`core.policy.RBFPolicy`), shape (N, F).

    :func:`rbf_weights` (same parameters), then the network at x of shape (N, D).
    """
    C, beta, log_ell = rbf_weights(params, n_basis, D, F, sf2, sn2)
    return se_kernel(x, C, log_ell, sf2) @ beta


@dataclass(frozen=True)
class PolicySpec:
    """The static (hashable) structure of a policy: its kind and sizes.

    Attributes
    ----------
    kind : {"linear", "rbf"}
    D, F : int
        Input and output dimension.
    n_basis : int
        Basis functions (rbf; 0 for linear).
    sf2, sn2 : float
        The RBF policy's fixed signal and noise variances (0 for linear).
    """

    kind: str
    D: int
    F: int
    n_basis: int = 0
    sf2: float = 0.0
    sn2: float = 0.0


def policy_spec(policy) -> PolicySpec:
    """The :class:`PolicySpec` of a numpy policy (a :class:`core.policy.VarianceJitter` is
    unwrapped: a deterministic policy has no output variance to add to).

    Raises
    ------
    TypeError
        Neither a LinearPolicy nor an RBFPolicy.
    """
    if isinstance(policy, VarianceJitter):
        policy = policy.policy
    if isinstance(policy, LinearPolicy):
        return PolicySpec("linear", policy.D, policy.F)
    if isinstance(policy, RBFPolicy):
        return PolicySpec(
            "rbf", policy.D, policy.F, policy.n_basis, float(policy.sf2), float(policy.sn2)
        )
    raise TypeError(f"no JAX version of a {type(policy).__name__} policy")


def prepare_policy(spec: PolicySpec, params: jnp.ndarray):
    """What the policy's output needs from its parameters, computed once per θ.

    The RBF network's weights (:func:`rbf_weights`, a Cholesky solve) do not depend on the
    state: a trajectory of H steps computes them once, outside its loop over the steps.

    Returns
    -------
    pytree
        ``params`` itself (linear) or ``(C, beta, log_ell)`` (rbf), for :func:`policy_output`.
    """
    if spec.kind == "linear":
        return params
    if spec.kind == "rbf":
        return rbf_weights(params, spec.n_basis, spec.D, spec.F, spec.sf2, spec.sn2)
    raise ValueError(f"unknown policy kind {spec.kind!r}")


def policy_output(spec: PolicySpec, prepared, x: jnp.ndarray, mask=None) -> jnp.ndarray:
    """The pre-squash output (N, F) at x (N, D) from :func:`prepare_policy`'s result.

    ``mask`` of shape (N, n_basis) (rbf only): each point's basis activations ``k(x, C)`` are
    multiplied by it before the weights (dropout of the basis functions, with the masks
    already scaled by 1 / (1 - p): :func:`core.particles.draw_numbers`).
    """
    if spec.kind == "linear":
        if mask is not None:
            raise ValueError("dropout masks apply to the RBF policy's basis functions only")
        return linear_policy(prepared, x, spec.F, spec.D)
    C, beta, log_ell = prepared
    k = se_kernel(x, C, log_ell, spec.sf2)
    return (k if mask is None else k * mask) @ beta


def apply_policy(spec: PolicySpec, params: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """The pre-squash output of the policy ``spec`` with parameters ``params`` at x (N, D)."""
    return policy_output(spec, prepare_policy(spec, params), x)


# --------------------------------------------------------------------------------------------
# costs
# --------------------------------------------------------------------------------------------


def saturating_cost(v: jnp.ndarray, Wk: jnp.ndarray, z: jnp.ndarray) -> jnp.ndarray:
    """``1 - mean_k exp(-½ (v - z)ᵀ W_k (v - z))`` (:meth:`core.cost.SaturatingCost.evaluate`).

    Parameters
    ----------
    v : array of shape (N, D)
    Wk : array of shape (K, D, D)
        ``W / σ_k²`` per width.
    z : array of shape (D,)

    Returns
    -------
    array of shape (N,)
    """
    d = v - z
    q = jnp.einsum("ni,kij,nj->nk", d, Wk, d)
    return 1.0 - jnp.exp(-0.5 * q).mean(1)


def quadratic_cost(v: jnp.ndarray, W: jnp.ndarray, z: jnp.ndarray) -> jnp.ndarray:
    """``(v - z)ᵀ W (v - z)`` (:meth:`core.cost.QuadraticCost.evaluate`), shape (N,)."""
    d = v - z
    return jnp.einsum("ni,ij,nj->n", d, W, d)


@dataclass(frozen=True)
class CostSpec:
    """The static structure of a cost: ``kind`` "saturating" or "quadratic"."""

    kind: str


def cost_spec(cost) -> CostSpec:
    """The :class:`CostSpec` of a :class:`core.cost.SaturatingCost` or ``QuadraticCost``."""
    if isinstance(cost, SaturatingCost):
        return CostSpec("saturating")
    if isinstance(cost, QuadraticCost):
        return CostSpec("quadratic")
    raise TypeError(f"no JAX version of a {type(cost).__name__} cost")


def cost_arrays(cost) -> dict[str, np.ndarray]:
    """The arrays of a cost for :func:`apply_cost`: ``{"W": (K, D, D) or (D, D), "z": (D,)}``.

    For a saturating cost ``W`` holds ``W / σ_k²`` per width σ_k.
    """
    spec = cost_spec(cost)
    W = np.asarray(cost.W, dtype=float)
    if spec.kind == "saturating":
        W = W[None] / np.asarray(cost.widths, dtype=float)[:, None, None] ** 2
    return {"W": W, "z": np.asarray(cost.z, dtype=float)}


def apply_cost(spec: CostSpec, arrays, v: jnp.ndarray) -> jnp.ndarray:
    """The pointwise cost ``c(v)`` of shape (N,) from :func:`cost_arrays`' arrays."""
    if spec.kind == "saturating":
        return saturating_cost(v, arrays["W"], arrays["z"])
    if spec.kind == "quadratic":
        return quadratic_cost(v, arrays["W"], arrays["z"])
    raise ValueError(f"unknown cost kind {spec.kind!r}")


# --------------------------------------------------------------------------------------------
# the GP predictive
# --------------------------------------------------------------------------------------------


def gp_arrays(model) -> dict[str, np.ndarray]:
    """The arrays of an SE model's predictive (:class:`core.gp.SEModel`: full or sparse GP).

    Both share one predictive form (:class:`core.gp.SEModel`)::

        mean_a(x) = k_a(x, support)ᵀ β_a,   var_a(x) = α_a² - k_a(x, support)ᵀ iK_a k_a(x, support)

    with ``support`` the training inputs, ``β = K̃⁻¹ y`` and ``iK = K̃⁻¹`` of a full GP, or the
    pseudo-inputs and the FITC ``β`` and ``iK = Kmm⁻¹ - B⁻¹`` of a sparse one.

    Returns
    -------
    dict
        ``support`` (n, D) centred by ``centre`` (D,) (as :func:`core.gp.predict` does),
        ``beta`` (E, n), ``iK`` (E, n, n) (symmetrised), ``log_ell`` (E, D), ``sf2`` (E,)
        and ``sn2`` (E,) (the noise variances, for a sample that includes observation noise).
    """
    support = np.asarray(model.support, dtype=float)
    centre = support.mean(axis=0)
    iK = np.asarray(model.iK, dtype=float)
    return {
        "support": support - centre,
        "centre": centre,
        "beta": np.asarray(model.beta, dtype=float),
        "iK": 0.5 * (iK + np.swapaxes(iK, 1, 2)),  # symmetric (as built), exactly
        "log_ell": np.asarray(model.log_ell, dtype=float),
        "sf2": np.asarray(model.sf2, dtype=float),
        "sn2": np.asarray(model.sn2, dtype=float),
    }


def gp_predict(arrays, x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Predictive mean and latent variance of every output at the points x.

    Parameters
    ----------
    arrays : dict
        :func:`gp_arrays` of the model.
    x : array of shape (N, D)

    Returns
    -------
    mean : array of shape (N, E)
    var : array of shape (N, E)
        Latent variance (no observation noise), clipped at 0, as :func:`core.gp.predict`.

    Differentiable in x; the model's arrays are constants (the gradient of ``kᵀ iK k`` is
    the custom rule of :func:`_quad_form`, which needs ``iK`` symmetric, as
    :func:`gp_arrays` makes it). The product ``k iK`` carries the name :data:`IK_NAME`.

    Steps
    -----
    1) centre x as the support; per output the scaled squared distances and k (E, N, n);
    2) mean = k β, var = α² - Σ (k iK) ∘ k.
    """
    # 1) kernel vectors of every output
    xc = x - arrays["centre"]
    il = jnp.exp(-arrays["log_ell"])[:, None, :]  # (E, 1, D)
    xs = xc[None] * il  # (E, N, D)
    Xs = arrays["support"][None] * il  # (E, n, D)
    d2 = (
        (xs * xs).sum(2)[:, :, None]
        + (Xs * Xs).sum(2)[:, None, :]
        - 2.0 * jnp.einsum("end,emd->enm", xs, Xs)
    )
    k = arrays["sf2"][:, None, None] * jnp.exp(-0.5 * jnp.maximum(d2, 0.0))  # (E, N, n)
    # 2) mean and variance
    mean = jnp.einsum("enm,em->ne", k, arrays["beta"])
    ik = checkpoint_name(
        jax.lax.stop_gradient(jnp.einsum("enm,eml->enl", k, arrays["iK"])), IK_NAME
    )
    var = arrays["sf2"][None, :] - _quad_form(k, ik).T
    return mean, jnp.maximum(var, 0.0)


@jax.custom_vjp
def _quad_form(k: jnp.ndarray, ik: jnp.ndarray) -> jnp.ndarray:
    """``kᵀ iK k`` per output and point from k (E, N, n) and ``ik = k iK`` (E, N, n).

    Its gradient in k is ``2 iK k = 2 ik`` (iK symmetric); ``ik`` enters as a constant (its
    cotangent is not formed, and :func:`gp_predict` stops its gradient). Autodiff of the two
    products would add a second (E, N, n) x (E, n, n) product to the backward pass, the
    dominant cost of a particle step's gradient (O(E N n²)).
    """
    return jnp.einsum("enm,enm->en", ik, k)


def _quad_form_fwd(k, ik):
    return jnp.einsum("enm,enm->en", ik, k), ik


def _quad_form_bwd(ik, g):
    return 2.0 * g[..., None] * ik, None


_quad_form.defvjp(_quad_form_fwd, _quad_form_bwd)
