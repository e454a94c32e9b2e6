"""Encoder -> joint mapping (wrap-around per the contract), gripper width, 6D rotations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinematics.mapping import (
    encoders_to_gripper_width,
    encoders_to_joints,
    rotation_angle_rad,
    rotation_from_6d,
    rotation_to_6d,
    wrap_to_range,
)
from schemas.calibration import GripperMapping

RIZON4_LOWER = np.array([-2.7925, -2.2689, -2.9671, -1.8675, -2.9671, -1.3963, -2.9671])
RIZON4_UPPER = np.array([2.7925, 2.2689, 2.9671, 2.6878, 2.9671, 4.5379, 2.9671])
TWO_PI = 2 * np.pi


def test_contract_example() -> None:
    """A reading of 0.05 rad with a zero of 6.20 rad is +0.133 rad, not -6.15."""
    enc = np.full((1, 7), 0.05)
    q = encoders_to_joints(enc, np.full(7, 6.20), np.ones(7), RIZON4_LOWER)
    np.testing.assert_allclose(q, np.full((1, 7), 0.05 - 6.20 + TWO_PI), atol=1e-15)
    assert q[0, 0] == pytest.approx(0.1332, abs=1e-4)


def test_joint6_above_pi() -> None:
    """Rizon 4 joint 6 (-1.396 .. 4.538) keeps angles above pi instead of folding them negative."""
    zero = np.zeros(7)
    enc = np.zeros((3, 7))
    enc[:, 5] = [4.0, 4.0 - TWO_PI, 4.5 + 3 * TWO_PI]  # the same angle, reported with different wraps
    q = encoders_to_joints(enc, zero, np.ones(7), RIZON4_LOWER)
    np.testing.assert_allclose(q[:, 5], [4.0, 4.0, 4.5], atol=1e-12)
    assert np.all(q[:, 5] <= RIZON4_UPPER[5])
    # On a joint with lower -2.97, the same 4.0 rad folds to 4.0 - 2 pi.
    assert wrap_to_range(np.array([4.0]), np.array([-2.9671]))[0] == pytest.approx(4.0 - TWO_PI)


def test_sign_zero_and_range() -> None:
    rng = np.random.default_rng(1)
    enc = rng.uniform(-20, 20, size=(500, 7))
    zero = rng.uniform(0, TWO_PI, size=7)
    sign = np.array([1, -1, 1, -1, -1, 1, 1.0])
    q = encoders_to_joints(enc, zero, sign, RIZON4_LOWER)
    assert np.all(q >= RIZON4_LOWER) and np.all(q < RIZON4_LOWER + TWO_PI)
    # Same angle modulo 2 pi as sign * (enc - zero): the difference is a whole number of turns.
    turns = (q - sign * (enc - zero)) / TWO_PI
    np.testing.assert_allclose(turns, np.round(turns), atol=1e-9)


def test_wrap_edges() -> None:
    lower = np.array([-np.pi])
    assert wrap_to_range(np.array([-np.pi]), lower)[0] == -np.pi  # lower itself is in range
    assert wrap_to_range(np.array([np.pi]), lower)[0] == pytest.approx(-np.pi)  # upper end is not
    assert wrap_to_range(np.array([-1e-17]), np.array([0.0]))[0] == 0.0  # not 2 pi
    assert wrap_to_range(np.array([1.0]), np.array([-np.inf]))[0] == 1.0  # no limits: lower = -pi
    assert wrap_to_range(np.array([4.0]), np.array([np.nan]))[0] == pytest.approx(4.0 - TWO_PI)
    assert np.isnan(wrap_to_range(np.array([np.nan]), lower)[0])


def test_gripper_width() -> None:
    mapping = GripperMapping(encoder_closed_rad=1.2, encoder_open_rad=0.2, width_closed_m=0.0, width_open_m=0.1)
    np.testing.assert_allclose(encoders_to_gripper_width(np.array([1.2, 0.7, 0.2, 2.0, -1.0]), mapping),
                               [0.0, 0.05, 0.1, 0.0, 0.1])


def test_rotation_6d_round_trip() -> None:
    R = Rotation.random(200, random_state=3).as_matrix()
    x = rotation_to_6d(R)
    assert x.shape == (200, 6)
    np.testing.assert_array_equal(x[:, :3], R[:, 0, :])  # first row, then second row
    np.testing.assert_array_equal(x[:, 3:], R[:, 1, :])
    np.testing.assert_allclose(rotation_from_6d(x), R, atol=1e-12)
    # Noisy 6D projects onto a proper rotation whose first row keeps the first row's direction.
    noisy = x + np.random.default_rng(0).normal(scale=0.05, size=x.shape)
    Rn = rotation_from_6d(noisy)
    np.testing.assert_allclose(Rn @ np.swapaxes(Rn, -1, -2), np.broadcast_to(np.eye(3), Rn.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0, atol=1e-12)
    np.testing.assert_allclose(Rn[:, 0], noisy[:, :3] / np.linalg.norm(noisy[:, :3], axis=1, keepdims=True))


def test_rotation_angle() -> None:
    a = Rotation.random(100, random_state=4)
    b = Rotation.random(100, random_state=5)
    expected = (a.inv() * b).magnitude()
    np.testing.assert_allclose(rotation_angle_rad(a.as_matrix(), b.as_matrix()), expected, atol=1e-9)
    tiny = Rotation.from_rotvec([1e-7, 0, 0]).as_matrix()
    assert rotation_angle_rad(np.eye(3), tiny) == pytest.approx(1e-7, rel=1e-6)


def test_rise2_plugin_reads_rot6d_as_the_contract_writes_it() -> None:
    """The RISE-2 plugin (its own distribution, so its own copies) uses the same rows convention."""
    evaluate = pytest.importorskip("lerobot_policy_rise2.evaluate")
    augmentation = pytest.importorskip("lerobot_policy_rise2.augmentation")
    import torch

    R = Rotation.random(64, random_state=3).as_matrix()
    r6 = rotation_to_6d(R)
    noisy = r6 + np.random.default_rng(3).normal(scale=0.05, size=r6.shape)
    # Same Gram-Schmidt, operation for operation: bit-identical on float64.
    np.testing.assert_array_equal(evaluate.rot6d_to_matrix(noisy), rotation_from_6d(noisy))
    np.testing.assert_allclose(augmentation.rot6d_rows_to_matrix(torch.from_numpy(r6)).numpy(), R, atol=1e-12)
    np.testing.assert_array_equal(augmentation.matrix_to_rot6d_rows(torch.from_numpy(R)).numpy(), r6)


def test_calibration_torch_rot6d_agrees_with_the_numpy_one() -> None:
    """calibrate's autograd form (one 6-vector, torch) is the same Gram-Schmidt as rotation_from_6d."""
    torch = pytest.importorskip("torch")
    from calibrate.refine import rotation_from_6d_torch

    r6 = rotation_to_6d(Rotation.random(16, random_state=4).as_matrix())
    noisy = r6 + np.random.default_rng(4).normal(scale=0.05, size=r6.shape)
    for x in noisy:
        got = rotation_from_6d_torch(torch.from_numpy(x)).numpy()
        np.testing.assert_allclose(got, rotation_from_6d(x), atol=1e-12)
