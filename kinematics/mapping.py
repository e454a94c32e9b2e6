"""Encoder readings -> robot joints and gripper width; rotation <-> the contract's 6D representation.

Robot joint i = ``joint_sign[i] * (encoder[i] - encoder_zero_rad[i])`` taken modulo 2 pi into
``[lower_i, lower_i + 2 pi)`` (absolute encoders wrap around; see the contract). The 6D rotation is
the first two ROWS of R, row-major (``R[:2, :].reshape(6)``), as the contract specifies.
"""

from __future__ import annotations

import numpy as np

from schemas.calibration import GripperMapping

TWO_PI = 2.0 * np.pi


def wrap_to_range(angle_rad: np.ndarray, lower_rad: np.ndarray) -> np.ndarray:
    """The angle equal to ``angle_rad`` modulo 2 pi that lies in ``[lower, lower + 2 pi)``; NaN stays NaN.

    A non-finite ``lower`` (joint without limits) is taken as -pi.
    """
    angle = np.asarray(angle_rad, dtype=np.float64)
    lower = np.asarray(lower_rad, dtype=np.float64)
    lower = np.where(np.isfinite(lower), lower, -np.pi)
    offset = np.mod(angle - lower, TWO_PI)
    # np.mod can round up to exactly 2 pi for tiny negative inputs; that angle belongs at `lower`.
    offset = np.where(offset >= TWO_PI, 0.0, offset)
    return lower + offset


def encoders_to_joints(encoder_rad: np.ndarray, encoder_zero_rad: np.ndarray, joint_sign: np.ndarray,
                       lower_rad: np.ndarray) -> np.ndarray:
    """Robot joints (N, 7) rad from exoskeleton encoder readings (N, 7) rad: sign, zero, wrap-around."""
    enc = np.asarray(encoder_rad, dtype=np.float64)
    q = np.asarray(joint_sign, dtype=np.float64) * (enc - np.asarray(encoder_zero_rad, dtype=np.float64))
    return wrap_to_range(q, lower_rad)


def encoders_to_gripper_width(encoder_rad: np.ndarray, mapping: GripperMapping) -> np.ndarray:
    """Gripper opening (m) from the gripper encoder (rad): linear between closed and open, clipped."""
    return mapping.width_m(encoder_rad)


def rotation_to_6d(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 6): the first two rows, row-major."""
    R = np.asarray(R)
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def rotation_from_6d(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) rotation: Gram-Schmidt on the two rows, third row = row1 x row2.

    Exact inverse of :func:`rotation_to_6d` on rotation matrices; projects noisy 6D vectors onto SO(3).
    """
    x = np.asarray(rot6d, dtype=np.float64)
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-2)


def rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad, in [0, pi]) between rotations (..., 3, 3).

    Uses ``||R_a - R_b||_F = 2 sqrt(2) sin(theta / 2)``, which stays accurate for small angles
    (arccos of the trace loses half the digits there).
    """
    diff = np.linalg.norm(np.asarray(R_a) - np.asarray(R_b), axis=(-2, -1))
    return 2.0 * np.arcsin(np.clip(diff / (2.0 * np.sqrt(2.0)), 0.0, 1.0))
