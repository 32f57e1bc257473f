"""Tests of core.dataset: the trig augmentation, the GP's training pairs and the index map."""

import numpy as np
import pytest

from core.dataset import InputMap, augment, training_data


def test_augment_cartpole_order():
    x = np.array([0.1, -0.2, 0.3, 1.2])  # [x, ẋ, θ̇, θ]
    got = augment(x, (3,))
    want = np.array([0.1, -0.2, 0.3, np.sin(1.2), np.cos(1.2)])
    np.testing.assert_array_equal(got, want)


def test_augment_batched_two_angles_and_none():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 5, 4))
    got = augment(x, (2, 0))  # angles in the given order: θ_2 first, then θ_0
    assert got.shape == (2, 5, 6)
    np.testing.assert_array_equal(got[..., :2], x[..., [1, 3]])
    np.testing.assert_array_equal(got[..., 2], np.sin(x[..., 2]))
    np.testing.assert_array_equal(got[..., 3], np.cos(x[..., 2]))
    np.testing.assert_array_equal(got[..., 4], np.sin(x[..., 0]))
    np.testing.assert_array_equal(got[..., 5], np.cos(x[..., 0]))
    np.testing.assert_array_equal(augment(x, ()), x)


@pytest.mark.parametrize("angles", [(4,), (-1,), (1, 1)])
def test_augment_bad_indices(angles):
    with pytest.raises(ValueError, match="angle indices"):
        augment(np.zeros(4), angles)


def test_training_data_values():
    rng = np.random.default_rng(1)
    trials = [
        (rng.normal(size=(6, 4)), rng.normal(size=(5, 1))),
        (rng.normal(size=(3, 4)), rng.normal(size=(2, 1))),
    ]
    X, Y = training_data(trials, (3,), (0, 1, 2, 3))
    assert X.shape == (7, 6) and Y.shape == (7, 4)
    x0, u0 = trials[0]
    np.testing.assert_array_equal(X[0], np.r_[augment(x0[0], (3,)), u0[0]])
    np.testing.assert_array_equal(Y[0], x0[1] - x0[0])
    x1, u1 = trials[1]
    np.testing.assert_array_equal(X[5:, -1], u1[:, 0])
    np.testing.assert_array_equal(Y[6], x1[2] - x1[1])
    # a subset of targets, in the given order
    _, Y2 = training_data(trials, (3,), (3, 0))
    np.testing.assert_array_equal(Y2, Y[:, [3, 0]])


@pytest.mark.parametrize(
    "trials, match",
    [
        ([], "at least one trial"),
        ([(np.zeros((5, 4)), np.zeros((5, 1)))], "need 4 controls"),
        ([(np.zeros(5), np.zeros((4, 1)))], r"\(T\+1, D\)"),
        ([(np.zeros((1, 4)), np.zeros((0, 1)))], "no transitions"),
        (
            [(np.zeros((3, 4)), np.zeros((2, 1))), (np.zeros((3, 3)), np.zeros((2, 1)))],
            "trial 1: state/control dimensions",
        ),
        ([(np.full((3, 4), np.nan), np.zeros((2, 1)))], "non-finite"),
    ],
)
def test_training_data_errors(trials, match):
    with pytest.raises(ValueError, match=match):
        training_data(trials, (3,), (0, 1, 2, 3))


def test_training_data_bad_targets():
    trials = [(np.zeros((3, 4)), np.zeros((2, 1)))]
    with pytest.raises(ValueError, match="target indices"):
        training_data(trials, (3,), (0, 4))
    with pytest.raises(ValueError, match="at least one target"):
        training_data(trials, (3,), ())


def test_input_map_cartpole():
    imap = InputMap(4, 1, (3,))
    assert imap.nonangle_indices == (0, 1, 2)
    assert (imap.D_aug, imap.policy_dim, imap.gp_dim) == (5, 5, 6)
    # a joint [x (4), sin θ, cos θ, u] selects the GP input in augment order
    x, u = np.array([0.1, 0.2, 0.3, 0.4]), np.array([0.5])
    joint = np.r_[x, np.sin(x[3]), np.cos(x[3]), u]
    np.testing.assert_array_equal(joint[imap.policy_input_indices(4)], augment(x, (3,)))
    np.testing.assert_array_equal(joint[imap.gp_input_indices(4, 6)], np.r_[augment(x, (3,)), u])
    with pytest.raises(ValueError):
        InputMap(4, 1, (4,))
    with pytest.raises(ValueError):
        InputMap(0, 1)
