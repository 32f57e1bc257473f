"""Tests of core.chain: composing blocks and carrying parameter derivatives.

See docs/maths.md §chaining-blocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from core.chain import Joint, append, grow, linear, scalar_grad, vjp_append, vjp_linear
from core.cost import cartpole_tip_cost
from core.moments import Derivatives, Moments
from core.safety import BoxConstraints
from core.squash import SinSquash
from core.trig import TrigBlock
from tests.blockcheck import (
    assert_psd,
    fd_block,
    fd_params,
    max_rel_err,
    random_gaussian,
)


@dataclass(frozen=True, eq=False)
class ParamLinear:
    """Test block y = A x + b with parameters p = [A.ravel(), b] (exact moments)."""

    A: np.ndarray
    b: np.ndarray

    @property
    def n_params(self) -> int:
        return self.A.size + self.b.size

    @property
    def params(self) -> np.ndarray:
        return np.concatenate([self.A.ravel(), self.b])

    def with_params(self, p: np.ndarray) -> ParamLinear:
        E, D = self.A.shape
        return ParamLinear(p[: E * D].reshape(E, D), p[E * D :])

    def __call__(self, m, s, *, grad=False) -> Moments:
        A, b = self.A, self.b
        E, D = A.shape
        M, S, C = A @ m + b, A @ s @ A.T, A.T.copy()
        if not grad:
            return Moments(M, S, C)
        IE = np.eye(E)
        dSds = 0.5 * (np.einsum("ei,fj->efij", A, A) + np.einsum("ej,fi->efij", A, A))
        # parameters: A_kl (k-major), then b_k
        dMdA = np.einsum("ek,l->ekl", IE, m).reshape(E, E * D)
        dMdp = np.concatenate([dMdA, IE], axis=1)
        sAt = s @ A.T  # (D, E)
        dSdA = np.einsum("ek,lf->efkl", IE, sAt) + np.einsum("fk,le->efkl", IE, sAt)
        dSdp = np.concatenate([dSdA.reshape(E, E, E * D), np.zeros((E, E, E))], axis=2)
        dCdA = np.einsum("ek,dl->dekl", IE, np.eye(D))
        dCdp = np.concatenate([dCdA.reshape(D, E, E * D), np.zeros((D, E, E))], axis=2)
        d = Derivatives(
            A.copy(),
            np.zeros((E, D, D)),
            np.zeros((E, E, D)),
            dSds,
            np.zeros((D, E, D)),
            np.zeros((D, E, D, D)),
            dMdp,
            dSdp,
            dCdp,
        )
        return Moments(M, S, C, d)


def _problem(seed: int):
    rng = np.random.default_rng(seed)
    m0, s0 = random_gaussian(rng, 3, scale=0.4)
    lin1 = ParamLinear(0.6 * rng.normal(size=(2, 3)), 0.3 * rng.normal(size=2))
    lin2 = ParamLinear(0.6 * rng.normal(size=(2, 3)), 0.3 * rng.normal(size=2))
    return m0, s0, lin1, lin2


def _chain(m0, s0, lin1, lin2, p, grad):
    """x (3) -> lin1 -> trig (k=2) -> squash on [sin θ1, cos θ2] -> lin2 on [u1, x3, u2] -> cost.

    Returns the final joint (N = 3 + 2 + 4 + 2 + 2 + 1 = 14 entries).
    """
    n1 = lin1.n_params
    P = p.size
    joint = Joint.start(m0, s0, P if grad else None)
    joint, _ = append(
        joint, lin1.with_params(p[:n1]), [0, 1, 2], grad=grad, param_slice=slice(0, n1)
    )
    joint, _ = append(joint, TrigBlock(), [3, 4], grad=grad)  # entries 5..8
    joint, _ = append(joint, SinSquash(np.array([1.5, 0.8])), [5, 8], grad=grad)  # 9, 10
    idx2 = np.arange(n1, P)
    joint, _ = append(joint, lin2.with_params(p[n1:]), [9, 2, 10], grad=grad, param_slice=idx2)
    joint, _ = append(joint, cartpole_tip_cost(0.5, 0.6), [0, 5, 6], grad=grad)
    return joint


def _fd_joint(f, p, h=1e-5):
    """Central differences of a joint's m (N,) and s (N, N) over p: (N, P), (N, N, P).

    The step 1e-5 balances truncation and round-off for this 5-block chain (errors ~1e-7).
    """
    base = f(p)
    dm = np.zeros(base.m.shape + (p.size,))
    ds = np.zeros(base.s.shape + (p.size,))
    for k in range(p.size):
        e = np.zeros(p.size)
        e[k] = h
        up, dn = f(p + e), f(p - e)
        dm[:, k] = (up.m - dn.m) / (2 * h)
        ds[:, :, k] = (up.s - dn.s) / (2 * h)
    return dm, ds


def test_param_linear_test_block_is_right():
    """The inline test block's own derivatives, so the chain tests rest on a checked block."""
    m0, s0, lin1, _ = _problem(0)
    mom = lin1(m0, s0, grad=True)
    err = fd_block(lambda a, b: lin1(a, b), m0, s0, mom.d)
    err |= fd_params(lambda q: lin1.with_params(q)(m0, s0), lin1.params, mom.d)
    assert max(err.values()) <= 1e-6, err


@pytest.mark.parametrize("seed", [0, 1])
def test_chain_derivatives_match_end_to_end_fd(seed):
    m0, s0, lin1, lin2 = _problem(seed)
    p = np.concatenate([lin1.params, lin2.params])
    joint = _chain(m0, s0, lin1, lin2, p, grad=True)
    assert joint.m.shape == (14,) and joint.dm.shape == (14, p.size)
    assert joint.ds.shape == (14, 14, p.size)
    dm, ds = _fd_joint(lambda q: _chain(m0, s0, lin1, lin2, q, grad=False), p)
    assert max_rel_err(joint.dm, dm) <= 1e-6
    assert max_rel_err(joint.ds, ds) <= 1e-6
    np.testing.assert_array_equal(joint.ds, joint.ds.transpose(1, 0, 2))
    assert_psd(joint.s)
    # the no-derivative path gives the same moments
    plain = _chain(m0, s0, lin1, lin2, p, grad=False)
    np.testing.assert_array_equal(plain.m, joint.m)
    np.testing.assert_array_equal(plain.s, joint.s)
    assert plain.dm is None and plain.ds is None


def test_append_linear_blocks_gives_exact_joint():
    """Linear blocks keep the joint exactly Gaussian: [x; y1; y2] = G x + g."""
    m0, s0, lin1, lin2 = _problem(2)
    joint = Joint.start(m0, s0)
    joint, mom1 = append(joint, lin1, [2, 0, 1])
    joint, _ = append(joint, lin2, [4, 1, 3])  # reads y1[1], x1, y1[0]
    A1 = lin1.A @ np.eye(3)[[2, 0, 1]]  # y1 = A1 x + b1 in terms of x
    sel = np.vstack([np.eye(3), A1])[[4, 1, 3]]  # rows of [x; y1] read by lin2
    b_sel = np.concatenate([np.zeros(3), lin1.b])[[4, 1, 3]]
    G = np.vstack([np.eye(3), A1, lin2.A @ sel])
    g = np.concatenate([np.zeros(3), lin1.b, lin2.A @ b_sel + lin2.b])
    np.testing.assert_allclose(joint.m, G @ m0 + g, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(joint.s, G @ s0 @ G.T, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(mom1.M, joint.m[3:5])


def test_append_trig_cross_covariance_exact_on_gaussian_entries():
    """Trig on entries of a Gaussian joint: cov with the *other* entries (s[:, I] C) by MC."""
    rng = np.random.default_rng(9)
    m0, s0 = random_gaussian(rng, 4, scale=0.5)
    joint, _ = append(Joint.start(m0, s0), TrigBlock(), [3, 1])
    x = rng.multivariate_normal(m0, s0, size=100_000)
    y = np.column_stack([x, np.sin(x[:, 3]), np.cos(x[:, 3]), np.sin(x[:, 1]), np.cos(x[:, 1])])
    yc = y - y.mean(0)
    prod = yc[:, :, None] * yc[:, None, :]
    se = prod.std(0) / np.sqrt(x.shape[0])
    assert np.all(np.abs(joint.s - prod.mean(0)) <= 3 * se + 1e-12)
    assert np.all(np.abs(joint.m - y.mean(0)) <= 3 * y.std(0) / np.sqrt(x.shape[0]) + 1e-12)


def test_linear_moments_and_derivatives():
    m0, s0, lin1, lin2 = _problem(3)
    p = np.concatenate([lin1.params, lin2.params])
    rng = np.random.default_rng(10)
    A = rng.normal(size=(4, 14))
    b = rng.normal(size=4)

    def f(q, grad):
        return linear(_chain(m0, s0, lin1, lin2, q, grad), A, b)

    j = _chain(m0, s0, lin1, lin2, p, grad=True)
    out = f(p, True)
    np.testing.assert_allclose(out.m, A @ j.m + b, rtol=1e-13)
    np.testing.assert_allclose(out.s, A @ j.s @ A.T, rtol=1e-12)
    np.testing.assert_allclose(out.dm, A @ j.dm, rtol=1e-12)
    np.testing.assert_allclose(
        out.ds, np.einsum("ai,ijp,bj->abp", A, j.ds, A), rtol=1e-10, atol=1e-14
    )
    np.testing.assert_array_equal(out.ds, out.ds.transpose(1, 0, 2))
    dm, ds = _fd_joint(lambda q: f(q, False), p)
    assert max_rel_err(out.dm, dm) <= 1e-6
    assert max_rel_err(out.ds, ds) <= 1e-6
    # without b, without derivatives
    plain = linear(Joint.start(m0, s0), np.eye(3)[[2, 0]])
    np.testing.assert_array_equal(plain.m, m0[[2, 0]])
    np.testing.assert_array_equal(plain.s, s0[np.ix_([2, 0], [2, 0])])
    assert plain.dm is None


@pytest.mark.parametrize("seed", [5, 6])
def test_scalar_grad_matches_end_to_end_fd(seed):
    """dF/dp of a scalar function of marginal moments, F = log P(box) on entries read out of
    order (a risk on [u1, y1[0], lin2 out[0], cost]), against central differences of F(joint(p)).

    The box's own derivatives in (m, s) are checked in tests/core/test_safety.py; the box mixes
    the entries (two rows of A) so that g_s has off-diagonal terms.
    """
    m0, s0, lin1, lin2 = _problem(seed)
    p = np.concatenate([lin1.params, lin2.params])
    idx = np.array([9, 3, 11, 13])
    joint = _chain(m0, s0, lin1, lin2, p, grad=True)
    A = np.array([[1.0, 0.5, 0.0, 0.0], [0.0, -0.3, 1.0, 0.7]])
    mu = A @ joint.m[idx]
    sd = np.sqrt(np.diag(A @ joint.s[np.ix_(idx, idx)] @ A.T))
    box = BoxConstraints(A, mu - [0.7, 1.5] * sd, mu + [1.2, 0.4] * sd)  # fixed, not centred

    def F(q):
        j = _chain(m0, s0, lin1, lin2, q, grad=False)
        return box(j.m[idx], j.s[np.ix_(idx, idx)]).log_p

    rv = box(joint.m[idx], joint.s[np.ix_(idx, idx)], grad=True)
    g = scalar_grad(joint, idx, rv.dm, rv.ds)
    assert g.shape == (p.size,)
    h = 1e-5
    num = np.array([(F(p + h * e) - F(p - h * e)) / (2 * h) for e in np.eye(p.size)])
    assert np.abs(num).max() > 1e-2  # a gradient worth checking
    assert max_rel_err(g, num) <= 1e-6, (g, num)
    with pytest.raises(ValueError, match="carries derivatives"):
        scalar_grad(_chain(m0, s0, lin1, lin2, p, grad=False), idx, rv.dm, rv.ds)


def _sym(rng, N, R):
    """Random adjoints: gm of shape (N, R) and gs of shape (N, N, R), symmetric in (N, N)."""
    G = rng.normal(size=(N, N, R))
    return rng.normal(size=(N, R)), 0.5 * (G + G.transpose(1, 0, 2))


@pytest.mark.parametrize("seed", [7, 8])
def test_reverse_mode_gives_forward_modes_directional_derivatives(seed):
    """vjp_append / vjp_linear over _chain's blocks and an affine map (docs/maths.md
    §reverse-mode-gradient): for random adjoints (gm, gs) of the final joint, the reverse
    sweep's parameter adjoint equals gm . dm + gs : ds of forward mode, column by column (the
    adjoint identity; the start has no parameter derivatives).
    """
    rng = np.random.default_rng(seed)
    m0, s0, lin1, lin2 = _problem(seed)
    p = np.concatenate([lin1.params, lin2.params])
    n1, P = lin1.n_params, p.size
    A = rng.normal(size=(5, 14))
    fwd = linear(_chain(m0, s0, lin1, lin2, p, grad=True), A)
    # the same chain's value half, recorded as core.propagate does
    tape, m, s = [], m0, s0
    steps = [
        (lin1.with_params(p[:n1]), [0, 1, 2], slice(0, n1)),
        (TrigBlock(), [3, 4], None),
        (SinSquash(np.array([1.5, 0.8])), [5, 8], None),
        (lin2.with_params(p[n1:]), [9, 2, 10], np.arange(n1, P)),
        (cartpole_tip_cost(0.5, 0.6), [0, 5, 6], None),
    ]
    for block, idx, ps in steps:
        m, s, mom, s_I = grow(m, s, block, idx, grad=True)
        tape.append((np.asarray(idx), s_I, mom, block.n_params, ps))
    R = 3
    gm, gs = _sym(rng, 5, R)
    gp = np.zeros((P, R))
    g_m, g_s = vjp_linear(gm, gs, A)
    assert g_m.shape == (14, R) and g_s.shape == (14, 14, R)
    np.testing.assert_array_equal(g_s, g_s.transpose(1, 0, 2))
    for idx, s_I, mom, n_params, ps in reversed(tape):
        g_m, g_s = vjp_append(g_m, g_s, idx, s_I, mom, n_params=n_params, param_slice=ps, gp=gp)
        np.testing.assert_allclose(g_s, g_s.transpose(1, 0, 2), rtol=1e-13, atol=1e-13)
    assert g_m.shape == (3, R) and g_s.shape == (3, 3, R)
    want = np.einsum("nr,np->pr", gm, fwd.dm) + np.einsum("ijr,ijp->pr", gs, fwd.ds)
    np.testing.assert_allclose(gp, want, rtol=1e-11, atol=1e-12 * np.abs(want).max())
    assert np.abs(want).max() > 1e-1  # a derivative worth comparing


def test_vjp_append_is_the_adjoint_of_chain_append_at_the_inputs():
    """The adjoint identity for one nonlinear block on a joint whose entries already depend on
    the parameters: <g_old, d_old> = <g_new, d_new> for random tangents and adjoints."""
    rng = np.random.default_rng(11)
    m0, s0 = random_gaussian(rng, 4, scale=0.5)
    K, R = 3, 2
    dm = rng.normal(size=(4, K))
    ds = rng.normal(size=(4, 4, K))
    ds = 0.5 * (ds + ds.transpose(1, 0, 2))
    joint = Joint(m0, s0, dm, ds)
    idx = [3, 1]
    new, _ = append(joint, TrigBlock(), idx, grad=True)
    _, _, mom, s_I = grow(m0, s0, TrigBlock(), idx, grad=True)
    gm, gs = _sym(rng, new.N, R)
    g_m, g_s = vjp_append(gm, gs, idx, s_I, mom)
    lhs = np.einsum("nr,nk->kr", g_m, dm) + np.einsum("ijr,ijk->kr", g_s, ds)
    rhs = np.einsum("nr,nk->kr", gm, new.dm) + np.einsum("ijr,ijk->kr", gs, new.ds)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match="gp"):  # parameters without their adjoints
        lin = ParamLinear(np.ones((1, 2)), np.zeros(1))
        _, _, mom, s_I = grow(m0, s0, lin, [0, 1], grad=True)
        vjp_append(*_sym(rng, 5, 1), [0, 1], s_I, mom, n_params=3, param_slice=slice(0, 3))
    with pytest.raises(ValueError, match="selects 2"):
        vjp_append(
            *_sym(rng, 5, 1),
            [0, 1],
            s_I,
            mom,
            n_params=3,
            param_slice=slice(0, 2),
            gp=np.zeros((3, 1)),
        )


def test_next_state_from_joint_like_propagation():
    """x' = x + Δ read off the joint equals the update Σ + S + cov + cov^T.

    See docs/maths.md §long-term-prediction.
    """
    m0, s0, lin1, _ = _problem(4)
    lin = ParamLinear(np.vstack([lin1.A, lin1.A[:1]]), np.r_[lin1.b, 0.1])  # Δ of dim 3
    joint, mom = append(Joint.start(m0, s0), lin, [0, 1, 2])
    nxt = linear(joint, np.hstack([np.eye(3), np.eye(3)]))
    cov = s0 @ mom.C
    np.testing.assert_allclose(nxt.m, m0 + mom.M)
    np.testing.assert_allclose(nxt.s, s0 + mom.S + cov + cov.T, rtol=1e-12)


def test_joint_start_and_errors():
    j = Joint.start(np.zeros(2), np.eye(2), 5)
    assert j.dm.shape == (2, 5) and j.ds.shape == (2, 2, 5) and not j.dm.any()
    assert j.N == 2 and j.P == 5 and Joint.start(np.zeros(2), np.eye(2)).P is None
    with pytest.raises(ValueError):
        Joint(np.zeros(2), np.eye(3))
    with pytest.raises(ValueError):
        Joint(np.zeros(2), np.eye(2), np.zeros((2, 1)), None)
    with pytest.raises(ValueError):  # grad without carried derivatives
        append(Joint.start(np.zeros(1), np.eye(1)), TrigBlock(), [0], grad=True)
    lin = ParamLinear(np.ones((1, 2)), np.zeros(1))
    with pytest.raises(ValueError):  # param_slice of the wrong length
        append(j, lin, [0, 1], grad=True, param_slice=slice(0, 2))
    with pytest.raises(ValueError):
        linear(j, np.eye(3))
