"""Tests of core.gp: likelihood gradient, penalty, training, prediction and the GP blocks.

Tolerances (stated once):
* derivatives: central differences, relative error <= 1e-6 (tests/blockcheck.max_rel_err);
* moments: 1e5 Monte-Carlo samples, within 3 standard errors (tests/blockcheck.mc_check);
* recovery (y = sin(q1) + 0.5 q2 + 0.05 ε, q3 irrelevant, n = 200, q ~ U(-3, 3)^3): learned
  noise std within 20 % of 0.05; ℓ1 < 3 std(q1) and ℓ2 < 20 std(q2) (relevant, finite);
  ℓ3 > 40 std(q3) and ℓ3 > 3 max(ℓ1, ℓ2) (irrelevant); posterior-mean RMSE < 0.03 on
  fresh points.
"""

import numpy as np
import pytest

from core.gp import (
    FAIL_VALUE,
    GP,
    MODES,
    GPBlock,
    GPError,
    _spread,
    cholesky_jitter,
    data_scaled_start,
    fit,
    neg_log_likelihood,
    objective,
    penalty,
    predict,
)
from core.moments import Block
from tests.blockcheck import assert_psd, fd_block_5pt, max_rel_err, mc_check, random_gaussian

TOL = 1e-6
# Step of the five-point differences of the blocks and of the predictive. The moment-matching
# variance term α² - tr(K̃⁻¹ Q) cancels n² products with |K̃⁻¹| ~ 1/σ_ε² ~ 1e2, so the
# round-off of a difference quotient, ~ eps·|K̃⁻¹|·n²/h, is ~1e-5 relative at h = 1e-6 and
# still ~1e-6 at h = 1e-5, where plain central differences' truncation error is ~1e-7: the
# two together sat at the 1e-6 tolerance, and a fresh install of 2026-12-24 (numpy 2.4.6,
# OpenBLAS 0.3.31) pushed them over it. The five-point stencil's O(h⁴) truncation allows
# h = 1e-3, where both errors are below 1e-8 (measured: 2e-11 to 3e-9 on these problems).
H_5PT = 1e-3


def _fd_grad(f, x, h=1e-6):
    """Central differences of a scalar or array function of a vector."""
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def _fd5_grad(f, x, h=H_5PT):
    """Five-point central differences (error O(h⁴)) of an array function of a vector."""
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = h
        up = np.asarray(f(x + e)) - np.asarray(f(x - e))
        dn = np.asarray(f(x + 2 * e)) - np.asarray(f(x - 2 * e))
        cols.append((8 * up - dn) / (12 * h))
    return np.stack(cols, axis=-1)


def _random_gp(rng, n=20, D=3, E=2, sn=0.1):
    """A random, well-conditioned GP (hyperparameters not trained)."""
    X = rng.normal(size=(n, D))
    Y = np.column_stack([np.sin(X @ rng.normal(size=D)) for _ in range(E)])
    Y += 0.1 * rng.normal(size=Y.shape)
    log_ell = np.log(rng.uniform(0.8, 2.0, size=(E, D)))
    log_sf = np.log(rng.uniform(0.7, 1.5, size=E))
    return GP(X, Y, log_ell, log_sf, np.full(E, np.log(sn)))


def _recovery_data(rng, n=200):
    X = rng.uniform(-3, 3, size=(n, 3))
    f = np.sin(X[:, 0]) + 0.5 * X[:, 1]
    return X, (f + 0.05 * rng.normal(size=n))[:, None]


# ------------------------------------------------------------------------------------------
# likelihood and penalty
# ------------------------------------------------------------------------------------------


def test_nlml_matches_dense_formula():
    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(15, 2)), rng.normal(size=15)
    h = np.array([0.2, -0.3, 0.1, -1.0])
    d2 = (((X[:, None] - X[None]) / np.exp(h[:2])) ** 2).sum(-1)
    Kt = np.exp(2 * h[2]) * np.exp(-0.5 * d2) + np.exp(2 * h[3]) * np.eye(15)
    want = 0.5 * y @ np.linalg.solve(Kt, y) + 0.5 * np.linalg.slogdet(Kt)[1]
    want += 7.5 * np.log(2 * np.pi)
    assert abs(neg_log_likelihood(h, X, y)[0] - want) < 1e-10 * abs(want)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nlml_gradient_fd(seed):
    rng = np.random.default_rng(seed)
    n, D = 30, 3
    X = rng.normal(size=(n, D)) * rng.uniform(0.5, 2, size=D) + 3.0
    y = np.sin(X[:, 0]) + 0.1 * rng.normal(size=n)
    h = np.r_[np.log(rng.uniform(0.5, 2, size=D)), 0.1, np.log(0.2)]
    g = neg_log_likelihood(h, X, y)[1]
    num = _fd_grad(lambda v: neg_log_likelihood(v, X, y, grad=False)[0], h)
    assert max_rel_err(g, num) <= TOL


def test_objective_gradient_fd_with_active_penalty():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(25, 3))
    y = np.cos(X[:, 1]) + 0.1 * rng.normal(size=25)
    x_std = _spread(X)
    # tight ranges so that the penalty contributes a sizeable part of value and gradient
    kw = {"ls_max": 3.0, "snr_max": 5.0}
    h = np.r_[np.log(x_std * [2.5, 0.5, 1.0]), 0.5, np.log(0.3)]
    f, g = objective(h, X, y, x_std, **kw)
    p, gp = penalty(h, x_std, **kw)
    assert p > 0.01 * abs(f) and np.abs(gp).max() > 0.1 * np.abs(g - gp).max()
    num = _fd_grad(lambda v: objective(v, X, y, x_std, **kw)[0], h)
    assert max_rel_err(g, num) <= TOL


@pytest.mark.parametrize(
    "u, v, kw",
    [
        ([1.02, -0.97, 0.95], 1.0, {}),  # at both upper walls and the lower ℓ wall
        ([-1.3, 0.7, 1.2], -0.8, {"ls_max": 5.0, "snr_max": 50.0, "power": 8}),  # lower walls
    ],
)
def test_penalty_gradient_fd(u, v, kw):
    """Every component of the penalty's gradient, on both sides of each range.

    The objective's test above resolves only the components where the penalty is a sizeable
    part of the gradient, so here the penalty alone: every scaled distance u_d, v is of order
    1 (each component of the gradient within 2 orders of magnitude of the largest).
    """
    x_std = np.array([0.5, 2.0, 1.3])
    a_ell, a_snr = np.log(kw.get("ls_max", 100.0)), np.log(kw.get("snr_max", 500.0))
    log_sn = -2.0
    h = np.r_[np.log(x_std) + np.array(u) * a_ell, log_sn + v * a_snr, log_sn]
    value, g = penalty(h, x_std, **kw)
    assert value > 1.0  # at or beyond the walls: the penalty is active
    num = _fd_grad(lambda q: penalty(q, x_std, **kw)[0], h, h=1e-5)
    assert np.abs(num).min() > 1e-2 * np.abs(num).max()
    assert max_rel_err(g, num) <= TOL, (g, num)
    np.testing.assert_array_equal(g[-1], -g[-2])  # α / σ_ε: opposite signs


def test_penalty_edges():
    x_std = np.array([0.5, 2.0])
    h = np.r_[np.log(100 * x_std), np.log(500.0), 0.0]  # every term at the edge of its range
    assert np.isclose(penalty(h, x_std)[0], 3.0)
    h_in = np.r_[np.log(10 * x_std), np.log(20.0), 0.0]  # well inside: negligible
    assert penalty(h_in, x_std)[0] < 1e-8
    h_out = np.r_[np.log(300 * x_std[0]), np.log(x_std[1]), np.log(2000.0), 0.0]
    assert penalty(h_out, x_std)[0] > 1e3  # a wall beyond the range
    with pytest.raises(ValueError):
        penalty(h, x_std, power=3)


def test_objective_never_raises():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(10, 2))
    X = np.vstack([X, X])  # duplicated inputs: K is singular, K̃ = K + tiny noise is not PD
    y = rng.normal(size=20)
    with pytest.raises(np.linalg.LinAlgError):
        neg_log_likelihood(np.array([0.0, 0.0, 0.0, -40.0]), X, y)
    for h in ([0.0, 0.0, 0.0, -40.0], [0.0, 0.0, 400.0, 0.0], [0.0, 0.0, 0.0, np.nan]):
        f, g = objective(np.array(h), X, y, _spread(X))
        assert f == FAIL_VALUE and np.all(g == 0)


# ------------------------------------------------------------------------------------------
# construction, jitter, hyperparameters
# ------------------------------------------------------------------------------------------


def test_gp_derived_quantities():
    rng = np.random.default_rng(5)
    gp = _random_gp(rng)
    for a in range(gp.E):
        d2 = (((gp.X[:, None] - gp.X[None]) / np.exp(gp.log_ell[a])) ** 2).sum(-1)
        Kt = gp.sf2[a] * np.exp(-0.5 * d2) + gp.sn2[a] * np.eye(gp.n)
        np.testing.assert_allclose(gp.iK[a], np.linalg.inv(Kt), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(gp.beta[a], np.linalg.solve(Kt, gp.Y[:, a]), rtol=1e-9)
    assert np.all(gp.jitter == 0)
    with pytest.raises(ValueError):
        gp.iK[0, 0, 0] = 1.0  # read-only
    with pytest.raises(ValueError, match="log_ell"):
        GP(gp.X, gp.Y, gp.log_ell[:, :2], gp.log_sf, gp.log_sn)
    with pytest.raises(ValueError, match="non-finite"):
        GP(gp.X, gp.Y, gp.log_ell, np.array([np.nan, 0.0]), gp.log_sn)


def test_jitter_duplicated_inputs_tiny_noise():
    rng = np.random.default_rng(6)
    X = rng.normal(size=(10, 2))
    X = np.vstack([X, X, X])
    Y = rng.normal(size=(30, 2))
    gp = GP(X, Y, np.zeros((2, 2)), np.zeros(2), np.full(2, -30.0))  # σ_ε² ≈ 1e-26
    assert np.all(gp.jitter > 0) and np.all(gp.jitter <= 1e-6)
    assert np.all(np.isfinite(gp.iK)) and np.all(np.isfinite(gp.beta))
    # the factorised matrix is K + (σ_ε² + jitter) I: its inverse is what iK holds
    d2 = ((X[:, None] - X[None]) ** 2).sum(-1)
    Kt = np.exp(-0.5 * d2) + (gp.sn2[0] + gp.jitter[0]) * np.eye(30)
    np.testing.assert_allclose(gp.iK[0] @ Kt, np.eye(30), atol=1e-3)
    # its likelihood is that of the jittered model, finite
    assert np.all(np.isfinite(gp.neg_log_likelihoods()))


def test_cholesky_impossible_gives_clear_error():
    with pytest.raises(GPError, match="my matrix is not positive definite.*condition number"):
        cholesky_jitter(np.array([[1.0, 2.0], [2.0, 1.0]]), "my matrix")
    L, jitter = cholesky_jitter(np.array([[4.0, 2.0], [2.0, 3.0]]))
    assert jitter == 0 and np.allclose(L @ L.T, [[4, 2], [2, 3]])
    rng = np.random.default_rng(7)
    X, Y = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    with pytest.raises(GPError, match="GP output 1: .*non-finite"):
        GP(X, Y, np.zeros((2, 2)), np.array([0.0, 400.0]), np.zeros(2))  # α² overflows


def test_hyp_vector_names_summary():
    rng = np.random.default_rng(8)
    gp = _random_gp(rng, D=2, E=2)
    h = gp.hyp_vector()
    assert h.shape == (8,)
    np.testing.assert_array_equal(h[:4], np.r_[gp.log_ell[0], gp.log_sf[0], gp.log_sn[0]])
    gp2 = GP.from_hyp_vector(gp.X, gp.Y, h)
    np.testing.assert_array_equal(gp2.iK, gp.iK)
    names = gp.hyp_names(["x", "u"], ["dx", "dv"])
    assert names[:4] == ["dx/log_ell/x", "dx/log_ell/u", "dx/log_sf", "dx/log_sn"]
    assert len(names) == 8 and names[7] == "dv/log_sn"
    summ = gp.summary(["x", "u"], ["dx", "dv"])
    assert np.isclose(summ["dv"]["length_scales"]["u"], np.exp(gp.log_ell[1, 1]))
    assert np.isclose(summ["dx"]["snr"], np.exp(gp.log_sf[0] - gp.log_sn[0]))
    text = gp.format_summary(["x", "u"], ["dx", "dv"])
    assert "dv" in text and "SNR" in text
    with pytest.raises(ValueError):
        gp.hyp_names(["x"], ["dx", "dv"])
    with pytest.raises(ValueError):
        GP.from_hyp_vector(gp.X, gp.Y, h[:-1])


# ------------------------------------------------------------------------------------------
# training
# ------------------------------------------------------------------------------------------


def test_recovery_known_function():
    rng = np.random.default_rng(9)
    X, Y = _recovery_data(rng)
    gp, info = fit(X, Y, rng=rng, restarts=1)
    ell = np.exp(gp.log_ell[0])
    std = X.std(0)
    assert abs(np.exp(gp.log_sn[0]) - 0.05) <= 0.2 * 0.05
    assert ell[0] < 3 * std[0] and ell[1] < 20 * std[1]
    assert ell[2] > 40 * std[2] and ell[2] > 3 * max(ell[0], ell[1])
    Xt = rng.uniform(-2.5, 2.5, size=(500, 3))
    rmse = np.sqrt(np.mean((predict(gp, Xt).mean[:, 0] - np.sin(Xt[:, 0]) - 0.5 * Xt[:, 1]) ** 2))
    assert rmse < 0.03
    # FitInfo is consistent with the model
    assert np.isclose(info.nlml[0], gp.neg_log_likelihoods()[0])
    assert np.isclose(info.snr[0], gp.snr[0]) and info.n_evals[0] > 0 and info.time[0] > 0
    assert gp.snr[0] < 500


def test_restarts_never_worse_and_best_kept():
    rng = np.random.default_rng(10)
    X = rng.uniform(-3, 3, size=(80, 2))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1]) * X[:, 0]]) + 0.05 * rng.normal(
        size=(80, 2)
    )
    # wide perturbations: some starts end in worse local optima, some at failing points
    gp, info = fit(X, Y, rng=rng, restarts=5, perturbation=3.0, max_iter=50)
    x_std = _spread(X)
    for a in range(2):
        runs = info.starts[a]
        assert len(runs) == 6
        assert all(f_end <= f_start for f_start, f_end in runs)
        assert info.best_start[a] == int(np.argmin([r[1] for r in runs]))
        assert info.objective[a] == min(r[1] for r in runs)
        f_model = objective(gp.hyp_matrix()[a], X - X.mean(0), Y[:, a], x_std)[0]
        assert np.isclose(f_model, info.objective[a], rtol=1e-12, atol=1e-9)
    # the first start is the data-scaled one
    f0 = objective(data_scaled_start(X, Y)[0], X - X.mean(0), Y[:, 0], x_std)[0]
    assert np.isclose(info.starts[0][0][0], f0)
    # the same generator gives the same fit
    gp2, _ = fit(X, Y, rng=np.random.default_rng(10), restarts=5, perturbation=3.0, max_iter=50)
    gp3, _ = fit(X, Y, rng=np.random.default_rng(10), restarts=5, perturbation=3.0, max_iter=50)
    np.testing.assert_array_equal(gp2.hyp_vector(), gp3.hyp_vector())


def test_warm_start():
    rng = np.random.default_rng(11)
    X, Y = _recovery_data(rng)
    cold, info_cold = fit(X, Y, rng=rng, restarts=0)
    warm, info_warm = fit(X, Y, rng=rng, restarts=0, init=cold)
    assert info_warm.starts[0][0][0] == pytest.approx(info_cold.objective[0], abs=1e-9)
    assert info_warm.objective[0] <= info_cold.objective[0] + 1e-9
    assert info_warm.n_evals[0] < info_cold.n_evals[0]
    # a vector warm start is the same thing
    _, info_vec = fit(X, Y, rng=rng, restarts=0, init=cold.hyp_vector())
    assert info_vec.objective[0] == info_warm.objective[0]
    with pytest.raises(ValueError, match="init"):
        fit(X, Y, rng=rng, init=np.zeros(3))


def test_fit_input_errors():
    rng = np.random.default_rng(12)
    with pytest.raises(ValueError):
        fit(np.zeros((5, 2)), np.zeros((4, 1)), rng=rng)
    with pytest.raises(ValueError, match="non-finite"):
        fit(np.full((5, 2), np.nan), np.zeros((5, 1)), rng=rng)


# ------------------------------------------------------------------------------------------
# prediction at deterministic inputs
# ------------------------------------------------------------------------------------------


def test_predict_matches_dense_and_batched():
    rng = np.random.default_rng(13)
    gp = _random_gp(rng)
    xs = rng.normal(size=(7, gp.D))
    p = predict(gp, xs)
    assert p.mean.shape == (7, gp.E) and p.dmean is None
    for a in range(gp.E):
        k = gp.sf2[a] * np.exp(
            -0.5 * (((xs[:, None] - gp.X[None]) / np.exp(gp.log_ell[a])) ** 2).sum(-1)
        )
        np.testing.assert_allclose(p.mean[:, a], k @ gp.beta[a], rtol=1e-10)
        want_var = gp.sf2[a] - np.einsum("ni,ij,nj->n", k, gp.iK[a], k)
        np.testing.assert_allclose(p.var[:, a], want_var, rtol=1e-9, atol=1e-12)
    p1 = predict(gp, xs[3])
    np.testing.assert_allclose(p1.mean, p.mean[3], rtol=1e-12)
    np.testing.assert_allclose(p1.var, p.var[3], rtol=1e-12)
    with pytest.raises(ValueError):
        predict(gp, xs, grad=True)
    with pytest.raises(ValueError):
        predict(gp, xs[:, :2])


@pytest.mark.parametrize("seed", [14, 15])
def test_predict_derivatives_fd(seed):
    rng = np.random.default_rng(seed)
    gp = _random_gp(rng)
    x = rng.normal(size=gp.D)
    p = predict(gp, x, grad=True)
    assert max_rel_err(p.dmean, _fd5_grad(lambda v: predict(gp, v).mean, x)) <= TOL
    assert max_rel_err(p.dvar, _fd5_grad(lambda v: predict(gp, v).var, x)) <= TOL
    assert max_rel_err(p.d2mean, _fd5_grad(lambda v: predict(gp, v, grad=True).dmean, x)) <= TOL
    np.testing.assert_array_equal(p.d2mean, np.swapaxes(p.d2mean, 1, 2))


# ------------------------------------------------------------------------------------------
# blocks at a Gaussian input
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("seed", [16, 17, 23])
def test_block_derivatives_fd(mode, seed):
    rng = np.random.default_rng(seed)
    gp = _random_gp(rng, n=15, D=3, E=2)
    block = GPBlock(gp, mode)
    assert isinstance(block, Block) and block.n_params == 0 and block.params.shape == (0,)
    m, s = random_gaussian(rng, gp.D)
    mom = block(m, s, grad=True)
    d = mom.d
    shapes = {
        "dMdm": (2, 3),
        "dMds": (2, 3, 3),
        "dSdm": (2, 2, 3),
        "dSds": (2, 2, 3, 3),
        "dCdm": (3, 2, 3),
        "dCds": (3, 2, 3, 3),
    }
    for name, shape in shapes.items():
        assert getattr(d, name).shape == shape, name
    assert d.dMdp is None and d.dSdp is None and d.dCdp is None
    errs = fd_block_5pt(lambda m_, s_: block(m_, s_), m, s, d, h=H_5PT)
    assert max(errs.values()) <= TOL, errs
    # the no-derivative path gives the same moments
    plain = block(m, s)
    assert plain.d is None
    for key in ("M", "S", "C"):
        np.testing.assert_allclose(getattr(plain, key), getattr(mom, key), rtol=1e-12, atol=0)


@pytest.mark.parametrize("mode", MODES)
def test_block_S_symmetric_psd(mode):
    rng = np.random.default_rng(18)
    gp = _random_gp(rng, n=25, D=3, E=3)
    block = GPBlock(gp, mode)
    for _ in range(5):
        m, s = random_gaussian(rng, gp.D, scale=rng.uniform(0.1, 1.5))
        mom = block(m, s)
        assert mom.M.shape == (3,) and mom.S.shape == (3, 3) and mom.C.shape == (3, 3)
        assert_psd(mom.S)
        # the joint covariance [[s, s C], [(s C)^T, S]] is PSD too
        sC = s @ mom.C
        assert_psd(np.block([[s, sC], [sC.T, mom.S]]), tol=1e-9)


def test_moment_matching_monte_carlo():
    rng = np.random.default_rng(19)
    gp = _random_gp(rng, n=20, D=3, E=2)
    m, s = random_gaussian(rng, gp.D, scale=0.5)
    mom = GPBlock(gp, "moment_matching")(m, s)
    mc_check(
        mom,
        m,
        s,
        lambda x: predict(gp, x).mean,
        rng,
        n=100_000,
        extra_var=lambda x: predict(gp, x).var,
    )


def test_mean_mode_monte_carlo():
    rng = np.random.default_rng(20)
    gp = _random_gp(rng, n=20, D=3, E=2)
    m, s = random_gaussian(rng, gp.D, scale=0.5)
    mom = GPBlock(gp, "mean")(m, s)
    mc_check(mom, m, s, lambda x: predict(gp, x).mean, rng, n=100_000)
    # the model uncertainty is what moment matching adds on the diagonal
    full = GPBlock(gp, "moment_matching")(m, s)
    np.testing.assert_allclose(full.M, mom.M, rtol=1e-12)
    np.testing.assert_allclose(full.C, mom.C, rtol=1e-12)
    assert np.all(np.diag(full.S) > np.diag(mom.S))


def test_linearization_at_point_mass_is_prediction():
    rng = np.random.default_rng(21)
    gp = _random_gp(rng)
    x = rng.normal(size=gp.D)
    p = predict(gp, x, grad=True)
    s = np.zeros((gp.D, gp.D))
    lin = GPBlock(gp, "linearization")(x, s)
    np.testing.assert_allclose(lin.M, p.mean, rtol=1e-12)
    np.testing.assert_allclose(lin.S, np.diag(p.var), rtol=1e-12)
    np.testing.assert_allclose(lin.C, p.dmean.T, rtol=1e-12)
    # and moment matching agrees with the deterministic prediction at s = 0
    mm = GPBlock(gp, "moment_matching")(x, s)
    np.testing.assert_allclose(mm.M, p.mean, rtol=1e-10)
    np.testing.assert_allclose(mm.S, np.diag(p.var), rtol=1e-8, atol=1e-12)


def test_block_errors():
    gp = _random_gp(np.random.default_rng(22))
    with pytest.raises(ValueError, match="mode"):
        GPBlock(gp, "exact")
    with pytest.raises(ValueError):
        GPBlock(gp)(np.zeros(2), np.eye(2))


def test_run_ending_above_its_start_keeps_the_start(monkeypatch):
    """The guard behind "never worse": an optimiser result above its start is discarded."""
    import scipy.optimize

    import core.gp

    def worse(f, x0, **kw):
        return scipy.optimize.OptimizeResult(x=x0 + 1.0, fun=f(x0)[0] + 1.0, nfev=1)

    monkeypatch.setattr(core.gp, "minimize", worse)
    rng = np.random.default_rng(24)
    X, Y = _recovery_data(rng, n=30)
    gp, info = fit(X, Y, rng=rng, restarts=0)
    np.testing.assert_allclose(gp.hyp_matrix(), data_scaled_start(X, Y))
    gp, info = fit(X, Y, rng=rng, restarts=2)
    assert all(f_end == f_start for f_start, f_end in info.starts[0])
