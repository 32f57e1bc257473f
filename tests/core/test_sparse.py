"""Tests of core.sparse: the FITC likelihood and its gradient, the sparse predictive and blocks.

Tolerances (stated once, as tests/core/test_gp.py):
* derivatives: central (five-point for the blocks) differences, relative error <= 1e-6
  (tests/blockcheck.max_rel_err);
* moments: 1e5 Monte-Carlo samples of the sparse predictive, within 3 standard errors;
* M = n with U = X: equal to the full GP to 1e-8, with the ridge (the documented jitter of
  Kmm, core.sparse.RIDGE) set to 1e-14 instead of its default 1e-6.
"""

import numpy as np
import pytest

from core.gp import GP, MODES, GPBlock, predict
from core.kernels import se_kernel
from core.moments import Block
from core.sparse import (
    SparseGP,
    fit_sparse,
    fitc_nll,
    initial_inducing,
    posterior_mean,
    residual_inducing,
)
from tests.blockcheck import assert_psd, fd_block_5pt, max_rel_err, mc_check, random_gaussian

TOL = 1e-6
H_5PT = 1e-3  # the five-point step of tests/core/test_gp.py's block checks (same argument)


def _data(rng, n=40, D=3, E=2, noise=0.1):
    X = rng.normal(size=(n, D))
    Y = np.column_stack([np.sin(X @ rng.normal(size=D)) for _ in range(E)])
    return X, Y + noise * rng.normal(size=Y.shape)


def _hyp(rng, D, E, sn=0.1):
    return np.column_stack(
        [
            np.log(rng.uniform(0.8, 2.0, size=(E, D))),
            np.log(rng.uniform(0.7, 1.5, size=E)),
            np.full(E, np.log(sn)),
        ]
    )


def _sparse(rng, n=40, M=10, D=3, E=2, **kw):
    X, Y = _data(rng, n, D, E)
    H = _hyp(rng, D, E)
    U = rng.normal(size=(M, D))
    return SparseGP(X, Y, U, H[:, :D], H[:, D], H[:, D + 1], **kw)


def _fd(f, x, h=1e-3):
    """Five-point central differences of a scalar function of an array (error O(h⁴)).

    The nll (~ 20) carries a round-off of ~ 1e-14 that a two-point difference at h = 1e-6
    turns into ~ 1e-8, more than 1e-6 of the smallest gradient entries; the five-point
    stencil at h = 1e-3 keeps both its truncation and its round-off near 1e-11.
    """
    g = np.zeros(x.shape)
    for i in np.ndindex(x.shape):
        e = np.zeros(x.shape)
        e[i] = h
        g[i] = (8 * (f(x + e) - f(x - e)) - (f(x + 2 * e) - f(x - 2 * e))) / (12 * h)
    return g


def _dense_fitc(U, h, X, y, ridge):
    """Q + Λ, Kmm⁻¹ - B⁻¹ and β of FITC from their definitions (dense, for small problems)."""
    D = X.shape[1]
    log_ell, sf2, sn2 = h[:D], np.exp(2 * h[D]), np.exp(2 * h[D + 1])
    Kmm = se_kernel(U, U, log_ell, sf2) + ridge * sf2 * np.eye(len(U))
    Kmn = se_kernel(U, X, log_ell, sf2)
    Q = Kmn.T @ np.linalg.solve(Kmm, Kmn)
    lam = sf2 - np.diag(Q) + sn2
    B = Kmm + (Kmn / lam) @ Kmn.T
    beta = np.linalg.solve(B, Kmn @ (y / lam))
    iK = np.linalg.inv(Kmm) - np.linalg.inv(B)
    return Q + np.diag(lam), iK, beta


# ------------------------------------------------------------------------------------------
# likelihood
# ------------------------------------------------------------------------------------------


def test_fitc_nll_matches_dense_formula():
    rng = np.random.default_rng(0)
    X, Y = _data(rng, n=25, E=1)
    U, h = rng.normal(size=(6, 3)), _hyp(rng, 3, 1)[0]
    S, _, _ = _dense_fitc(U, h, X, Y[:, 0], 1e-6)
    want = 0.5 * Y[:, 0] @ np.linalg.solve(S, Y[:, 0]) + 0.5 * np.linalg.slogdet(S)[1]
    want += 12.5 * np.log(2 * np.pi)
    got = fitc_nll(U, h, X, Y[:, 0], grad=False)[0]
    assert abs(got - want) < 1e-10 * abs(want)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fitc_nll_gradient_fd(seed):
    """∂nll/∂U and ∂nll/∂hyp against central differences (relative error <= 1e-6)."""
    rng = np.random.default_rng(seed)
    X, Y = _data(rng, n=30, D=3, E=1, noise=rng.uniform(0.05, 0.3))
    U = X[rng.choice(30, 8, replace=False)] + 0.3 * rng.normal(size=(8, 3))
    h = _hyp(rng, 3, 1, sn=0.15)[0]
    y = Y[:, 0]
    _, dU, dh = fitc_nll(U, h, X, y)
    assert max_rel_err(dU, _fd(lambda u: fitc_nll(u, h, X, y, grad=False)[0], U)) <= TOL
    assert max_rel_err(dh, _fd(lambda v: fitc_nll(U, v, X, y, grad=False)[0], h)) <= TOL


def test_fitc_nll_raises_on_unfactorisable_kmm():
    rng = np.random.default_rng(4)
    X, Y = _data(rng, n=10, E=1)
    U = np.repeat(X[:1], 3, axis=0)  # three identical pseudo-inputs: Kmm singular without ridge
    with pytest.raises(np.linalg.LinAlgError):
        fitc_nll(U, _hyp(rng, 3, 1)[0], X, Y[:, 0], ridge=0.0)
    # with the ridge it is well defined
    assert np.isfinite(fitc_nll(U, _hyp(rng, 3, 1)[0], X, Y[:, 0], grad=False)[0])


# ------------------------------------------------------------------------------------------
# the model and its predictive
# ------------------------------------------------------------------------------------------


def test_sparse_predictive_is_fitc():
    """β and iK are FITC's B⁻¹ Kmn Λ⁻¹ y and Kmm⁻¹ - B⁻¹; predict uses them."""
    rng = np.random.default_rng(5)
    sp = _sparse(rng, n=30, M=7)
    for a in range(sp.E):
        _, iK, beta = _dense_fitc(sp.U, sp.hyp_matrix()[a], sp.X, sp.Y[:, a], sp.ridge)
        np.testing.assert_allclose(sp.beta[a], beta, rtol=1e-7, atol=1e-9 * np.abs(beta).max())
        np.testing.assert_allclose(sp.iK[a], iK, rtol=1e-6, atol=1e-8 * np.abs(iK).max())
    xs = rng.normal(size=(4, sp.D))
    p = predict(sp, xs)
    for a in range(sp.E):
        k = se_kernel(xs, sp.U, sp.log_ell[a], sp.sf2[a])
        np.testing.assert_allclose(p.mean[:, a], k @ sp.beta[a], rtol=1e-10)
        np.testing.assert_allclose(
            p.var[:, a], sp.sf2[a] - np.einsum("ni,ij,nj->n", k, sp.iK[a], k), rtol=1e-9
        )
    assert sp.M == 7 and sp.n == 30 and sp.support is sp.U
    assert "M = 7 pseudo-inputs" in sp.format_summary()


def test_m_equals_n_is_the_full_gp():
    """With U = X (M = n) and the ridge 1e-14, the sparse model is the full GP to 1e-8."""
    rng = np.random.default_rng(6)
    X, Y = _data(rng, n=30, E=2)
    H = _hyp(rng, 3, 2)
    full = GP(X, Y, H[:, :3], H[:, 3], H[:, 4])
    sp = SparseGP(X, Y, X, H[:, :3], H[:, 3], H[:, 4], ridge=1e-14)
    xs = rng.normal(size=(6, 3))
    pf, ps = predict(full, xs), predict(sp, xs)
    np.testing.assert_allclose(ps.mean, pf.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ps.var, pf.var, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sp.neg_log_likelihoods(), full.neg_log_likelihoods(), atol=1e-8)
    m, s = random_gaussian(rng, 3, scale=0.5)
    for mode in MODES:
        a, b = GPBlock(full, mode)(m, s, grad=True), GPBlock(sp, mode)(m, s, grad=True)
        for key in ("M", "S", "C"):
            np.testing.assert_allclose(getattr(b, key), getattr(a, key), rtol=0, atol=1e-8)
        for key in ("dMdm", "dMds", "dSdm", "dSds", "dCdm", "dCds"):
            np.testing.assert_allclose(getattr(b.d, key), getattr(a.d, key), rtol=0, atol=1e-8)


def test_sparse_gp_errors():
    rng = np.random.default_rng(7)
    X, Y = _data(rng, n=10)
    H = _hyp(rng, 3, 2)
    with pytest.raises(ValueError, match="pseudo-inputs"):
        SparseGP(X, Y, np.zeros((4, 2)), H[:, :3], H[:, 3], H[:, 4])
    with pytest.raises(ValueError, match="non-finite"):
        SparseGP(X, Y, np.full((4, 3), np.nan), H[:, :3], H[:, 3], H[:, 4])
    with pytest.raises(ValueError, match="ridge"):
        SparseGP(X, Y, X[:4], H[:, :3], H[:, 3], H[:, 4], ridge=-1.0)
    # identical pseudo-inputs and no ridge: growing jitter makes it usable, and is recorded
    sp = SparseGP(X, Y, np.repeat(X[:1], 3, axis=0), H[:, :3], H[:, 3], H[:, 4], ridge=0.0)
    assert np.all(sp.jitter > 0) and np.all(np.isfinite(sp.neg_log_likelihoods()))


# ------------------------------------------------------------------------------------------
# the sparse model as a block (the same GPBlock)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("seed", [8, 9])
def test_sparse_block_derivatives_fd(mode, seed):
    rng = np.random.default_rng(seed)
    sp = _sparse(rng, n=40, M=12, D=3, E=2)
    block = GPBlock(sp, mode)
    assert isinstance(block, Block)
    m, s = random_gaussian(rng, sp.D)
    mom = block(m, s, grad=True)
    errs = fd_block_5pt(lambda m_, s_: block(m_, s_), m, s, mom.d, h=H_5PT)
    assert max(errs.values()) <= TOL, errs
    plain = block(m, s)
    for key in ("M", "S", "C"):
        np.testing.assert_allclose(getattr(plain, key), getattr(mom, key), rtol=1e-12, atol=0)
    assert_psd(mom.S)


def test_sparse_moment_matching_monte_carlo():
    rng = np.random.default_rng(10)
    sp = _sparse(rng, n=40, M=12, D=3, E=2)
    m, s = random_gaussian(rng, sp.D, scale=0.5)
    mom = GPBlock(sp, "moment_matching")(m, s)
    mc_check(
        mom,
        m,
        s,
        lambda x: predict(sp, x).mean,
        rng,
        n=100_000,
        extra_var=lambda x: predict(sp, x).var,
    )


def test_sparse_mean_mode_monte_carlo():
    rng = np.random.default_rng(11)
    sp = _sparse(rng, n=40, M=12, D=3, E=2)
    m, s = random_gaussian(rng, sp.D, scale=0.5)
    mc_check(GPBlock(sp, "mean")(m, s), m, s, lambda x: predict(sp, x).mean, rng, n=100_000)


def test_sparse_predict_derivatives_fd():
    rng = np.random.default_rng(12)
    sp = _sparse(rng)
    x = rng.normal(size=sp.D)
    p = predict(sp, x, grad=True)

    def col(f):
        return np.stack([(f(x + e) - f(x - e)) / 2e-6 for e in 1e-6 * np.eye(sp.D)], axis=-1)

    assert max_rel_err(p.dmean, col(lambda v: predict(sp, v).mean)) <= TOL
    assert max_rel_err(p.dvar, col(lambda v: predict(sp, v).var)) <= TOL


# ------------------------------------------------------------------------------------------
# training
# ------------------------------------------------------------------------------------------


def test_initial_inducing():
    rng = np.random.default_rng(13)
    X = rng.normal(size=(20, 3))
    U = initial_inducing(X, 5, np.random.default_rng(1))
    assert U.shape == (5, 3)
    assert all(any(np.array_equal(u, x) for x in X) for u in U)  # a subset of the inputs
    assert len({tuple(u) for u in U}) == 5  # without replacement
    np.testing.assert_array_equal(U, initial_inducing(X, 5, np.random.default_rng(1)))
    assert initial_inducing(X, 50, rng).shape == (20, 3)  # at most n
    warm = rng.normal(size=(3, 3))
    W = initial_inducing(X, 5, rng, warm=warm)
    np.testing.assert_array_equal(W[:3], warm)
    assert W.shape == (5, 3)
    np.testing.assert_array_equal(initial_inducing(X, 2, rng, warm=warm), warm[:2])
    with pytest.raises(ValueError):
        initial_inducing(X, 0, rng)


def _covering_radius(U, X, scale):
    """The largest distance from a training input to its nearest pseudo-input."""
    d2 = (((X[:, None, :] - U[None, :, :]) / scale) ** 2).sum(-1)
    return float(np.sqrt(d2.min(axis=1).max()))


def test_farthest_point_inducing_inputs():
    rng = np.random.default_rng(15)
    # dense near the origin, a few points far out: a random subset misses the far ones
    X = np.vstack([0.1 * rng.normal(size=(190, 2)), rng.uniform(-5, 5, size=(10, 2))])
    scale = np.array([1.0, 2.0])
    U = initial_inducing(X, 12, np.random.default_rng(1), method="farthest", scale=scale)
    assert U.shape == (12, 2) and len({tuple(u) for u in U}) == 12
    assert all(any(np.array_equal(u, x) for x in X) for u in U)  # a subset of the inputs
    np.testing.assert_array_equal(
        U, initial_inducing(X, 12, np.random.default_rng(1), method="farthest", scale=scale)
    )
    # greedy farthest-point: each chosen point is the farthest from those before it, so the
    # covering radius is at most that of any random subset here (2-approximation bound)
    r_far = _covering_radius(U, X, scale)
    r_rand = [
        _covering_radius(initial_inducing(X, 12, np.random.default_rng(k)), X, scale)
        for k in range(20)
    ]
    assert r_far <= min(r_rand), (r_far, min(r_rand))
    # a warm start is kept and completed by the inputs farthest from it
    warm = X[:3].copy()
    W = initial_inducing(X, 5, rng, warm=warm, method="farthest", scale=scale)
    np.testing.assert_array_equal(W[:3], warm)
    d = (((X - warm[:, None, :]) / scale) ** 2).sum(-1).min(axis=0)
    assert any(np.array_equal(W[3], x) or np.array_equal(W[4], x) for x in X[[np.argmax(d)]])
    with pytest.raises(ValueError, match="method"):
        initial_inducing(X, 5, rng, method="kmeans")
    with pytest.raises(ValueError, match="positive length scales"):
        initial_inducing(X, 5, rng, method="farthest", scale=np.array([1.0, 0.0]))


@pytest.mark.parametrize("train", ["pseudo_inputs", "hyperparameters", "joint"])
def test_fit_sparse_lowers_the_fitc_nll(train):
    rng = np.random.default_rng(14)
    X, Y = _data(rng, n=80, D=2, E=2)
    H = _hyp(rng, 2, 2)
    U0 = initial_inducing(X, 8, rng)
    sp, info = fit_sparse(X, Y, H, U0, max_iter=30, train=train)
    assert isinstance(sp, SparseGP) and sp.M == 8 and info.train == train
    start = sum(fitc_nll(U0, H[a], X, Y[:, a], grad=False)[0] for a in range(2))
    assert sp.neg_log_likelihoods().sum() < start - 1.0
    assert info.objective <= info.objective_start
    np.testing.assert_allclose(info.nll, sp.neg_log_likelihoods())
    if train == "pseudo_inputs":
        np.testing.assert_array_equal(sp.hyp_matrix(), H)  # hyperparameters held
    else:
        assert not np.allclose(sp.hyp_matrix(), H)
    if train == "hyperparameters":
        np.testing.assert_array_equal(sp.U, U0)  # pseudo-inputs held
    else:
        assert not np.allclose(sp.U, U0)
    again, _ = fit_sparse(X, Y, H, U0, max_iter=30, train=train)
    np.testing.assert_array_equal(again.U, sp.U)  # deterministic
    np.testing.assert_array_equal(again.hyp_matrix(), sp.hyp_matrix())
    with pytest.raises(ValueError, match="train must be"):
        fit_sparse(X, Y, H, U0, max_iter=30, train="both")


# ------------------------------------------------------------------------------------------
# the residual selection (f-greedy kernel interpolation of the posterior mean)
# ------------------------------------------------------------------------------------------


def _se(A, B, h):
    D = A.shape[1]
    return np.exp(2 * h[D]) * np.exp(
        -0.5 * (((A[:, None, :] - B[None, :, :]) / np.exp(h[:D])) ** 2).sum(-1)
    )


def _residual_greedy_by_solves(X, F, H, M, warm=None, F_warm=None):
    """The selection written out: at each step, solve for every output's interpolant."""
    E = H.shape[0]
    S = np.zeros((0, X.shape[1])) if warm is None else warm.copy()
    FS = np.zeros((0, E)) if warm is None else F_warm.copy()
    chosen = []
    while S.shape[0] < M:
        score = np.zeros(len(X))
        for a in range(E):
            r = F[:, a].copy()
            if S.shape[0]:
                r -= _se(X, S, H[a]) @ np.linalg.solve(_se(S, S, H[a]), FS[:, a])
            score += r**2 / np.exp(2 * H[a, X.shape[1]])
        score[chosen] = -np.inf
        i = int(np.argmax(score))
        chosen.append(i)
        S, FS = np.vstack([S, X[i]]), np.vstack([FS, F[i]])
    return chosen


def test_residual_selection_is_the_greedy_interpolation_of_the_mean():
    """Each pick is the input of largest summed squared residual of the interpolant of F on
    the points chosen before it (checked against explicit solves), warm rows first."""
    rng = np.random.default_rng(31)
    X, Y = _data(rng, n=60, D=2, E=2)
    H = _hyp(rng, 2, 2)
    (F,) = posterior_mean(X, Y, H, X)
    U = residual_inducing(X, F, H, 7)
    ref = _residual_greedy_by_solves(X, F, H, 7)
    np.testing.assert_array_equal(U, X[np.sort(ref)])
    # the first pick: the largest Σ_a F_a² / α_a² (nothing chosen yet)
    assert ref[0] == int(np.argmax((F**2 / np.exp(2 * H[:, 2])).sum(1)))
    # warm rows (not training inputs) are kept in order and the rest chosen given them
    warm = rng.normal(size=(3, 2))
    (Fw,) = posterior_mean(X, Y, H, warm)
    U = residual_inducing(X, F, H, 7, warm, Fw)
    np.testing.assert_array_equal(U[:3], warm)
    ref = _residual_greedy_by_solves(X, F, H, 7, warm, Fw)
    np.testing.assert_array_equal(U[3:], X[np.sort(ref)])
    # through initial_inducing: the same, and no random draw (any generator, the same rows)
    U2 = initial_inducing(
        X,
        7,
        np.random.default_rng(0),
        warm=warm,
        method="residual",
        hyp=H,
        values=F,
        warm_values=Fw,
    )
    np.testing.assert_array_equal(U2, U)
    with pytest.raises(ValueError, match="needs hyp, values"):
        initial_inducing(X, 7, rng, method="residual", hyp=H)


def test_residual_selection_with_duplicates_and_m_at_least_n():
    """Duplicated inputs are not chosen twice while others are left; M >= n gives every
    input; an interpolated F has no residual left at the chosen points."""
    rng = np.random.default_rng(32)
    X0, Y0 = _data(rng, n=10, D=2, E=2)
    X, Y = np.vstack([X0, X0[:4]]), np.vstack([Y0, Y0[:4]])
    H = _hyp(rng, 2, 2)
    (F,) = posterior_mean(X, Y, H, X)
    U = residual_inducing(X, F, H, 10)
    assert np.unique(U, axis=0).shape[0] == 10  # the 10 distinct inputs, each once
    U = residual_inducing(X, F, H, 30)
    assert U.shape == (14, 2) and np.all(np.isfinite(U))
    np.testing.assert_array_equal(np.unique(U, axis=0), np.unique(X, axis=0))


def test_posterior_mean_is_the_full_gps():
    rng = np.random.default_rng(33)
    X, Y = _data(rng, n=30, D=3, E=2)
    H = _hyp(rng, 3, 2)
    Z = rng.normal(size=(9, 3))
    gp = GP(X, Y, H[:, :3], H[:, 3], H[:, 4])
    a, b = posterior_mean(X, Y, H, Z, X[:5])
    np.testing.assert_allclose(a, predict(gp, Z).mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b, predict(gp, X[:5]).mean, rtol=1e-10, atol=1e-12)


def test_residual_selection_is_not_stopped_by_a_smooth_output():
    """An output whose smooth kernel represents every input after a few pivots (ℓ = 50)
    leaves the others to choose: with its values zero, the selection is the other output's
    own."""
    rng = np.random.default_rng(34)
    X, Y = _data(rng, n=60, D=2, E=1)
    H1 = _hyp(rng, 2, 1)
    (F1,) = posterior_mean(X, Y, H1, X)
    smooth = np.array([[np.log(50.0), np.log(50.0), 0.0, np.log(0.1)]])
    H = np.vstack([smooth, H1])
    F = np.column_stack([np.zeros(len(X)), F1[:, 0]])
    U = residual_inducing(X, F, H, 15)
    np.testing.assert_array_equal(U, residual_inducing(X, F1, H1, 15))
    np.testing.assert_array_equal(U, X[np.sort(_residual_greedy_by_solves(X, F1, H1, 15))])
