"""Simulated AirExo-2 encoders: true robot joints -> absolute 12-bit encoder readings, and their calibration.

The contract maps readings to joints as ``q = sign * (encoder - zero)`` taken modulo 2pi into
``[lower, lower + 2pi)``. The simulation is the exact inverse: ``encoder = wrap(zero + sign * q)``
into ``[0, 2pi)``, quantised to the encoder's 4096 ticks per turn. Zeros are whole ticks (a zero is
itself an encoder reading taken at the robot's zero pose), so a round trip is exact up to half a tick.
"""

from __future__ import annotations

import numpy as np

from schemas.calibration import GripperMapping

TWO_PI = 2.0 * np.pi
ENCODER_TICKS = 4096
"""12-bit absolute encoders (the AirExo-2 joints' magnetic encoders)."""
ENCODER_RESOLUTION_RAD = TWO_PI / ENCODER_TICKS

N_WRAPPING_JOINTS = 2
"""Joints per arm whose zero is placed so that ordinary motion crosses the 0 / 2pi seam."""
BIG_MOVERS = (0, 1, 3, 5)
"""Indices of joints 1, 2, 4 and 6: the ones that swing by tenths of a radian in every episode."""


def wrap_to_turn(angle_rad: np.ndarray) -> np.ndarray:
    """Angles wrapped into ``[0, 2pi)`` (what an absolute encoder reports)."""
    wrapped = np.mod(np.asarray(angle_rad, dtype=np.float64), TWO_PI)
    # np.mod can return exactly 2pi for tiny negative inputs; an encoder never reports a full turn.
    return np.where(wrapped >= TWO_PI, 0.0, wrapped)


def quantize_encoder(angle_rad: np.ndarray) -> np.ndarray:
    """Readings rounded to whole ticks of a 12-bit encoder, still in ``[0, 2pi)``."""
    ticks = np.rint(wrap_to_turn(angle_rad) / ENCODER_RESOLUTION_RAD).astype(np.int64) % ENCODER_TICKS
    return ticks * ENCODER_RESOLUTION_RAD


def joints_to_encoders(q_rad: np.ndarray, encoder_zero_rad: np.ndarray, joint_sign: np.ndarray,
                       quantize: bool = True) -> np.ndarray:
    """Encoder readings (N, 7) in ``[0, 2pi)`` for robot joints ``q_rad`` (N, 7).

    Inverse of the contract's mapping ``q = sign * (encoder - zero)`` (sign is +-1, so 1/sign = sign).
    """
    enc = np.asarray(encoder_zero_rad)[None, :] + np.asarray(joint_sign)[None, :] * np.asarray(q_rad)
    return quantize_encoder(enc) if quantize else wrap_to_turn(enc)


def gripper_to_encoder(width_m: np.ndarray, mapping: GripperMapping, quantize: bool = True) -> np.ndarray:
    """Gripper encoder readings for opening widths: linear between the closed and open readings."""
    frac = (np.asarray(width_m, dtype=np.float64) - mapping.width_closed_m) / (
        mapping.width_open_m - mapping.width_closed_m)
    enc = mapping.encoder_closed_rad + frac * (mapping.encoder_open_rad - mapping.encoder_closed_rad)
    return quantize_encoder(enc) if quantize else enc


def random_encoder_zeros(rng: np.random.Generator, joint_sign: np.ndarray, q_home_rad: np.ndarray) -> np.ndarray:
    """Random zero readings (7,), whole ticks, with a few joints' seam placed next to the home pose.

    Uniform zeros alone rarely make a reading wrap during a short episode; a real exoskeleton's
    encoders are mounted at arbitrary angles, so some do. Putting the 0/2pi seam within a few
    degrees of the home pose of ``N_WRAPPING_JOINTS`` joints makes wrap-around certain, which is
    what the pipeline's modulo handling must survive.
    """
    zeros = rng.uniform(0.0, TWO_PI, size=7)
    # Among the joints a pick-and-place moves most (shoulder yaw and pitch, elbow, wrist pitch).
    wrapping = rng.choice(np.array(BIG_MOVERS), size=N_WRAPPING_JOINTS, replace=False)
    for j in wrapping:
        # Reading at home = zero + sign * q_home; make it a few ticks either side of the seam.
        offset = rng.uniform(-0.04, 0.04)
        zeros[j] = offset - joint_sign[j] * q_home_rad[j]
    return quantize_encoder(zeros)


def random_joint_signs(rng: np.random.Generator) -> np.ndarray:
    """Mixed +1 / -1 signs (7,), always at least one of each (gears invert some joints)."""
    while True:
        signs = rng.choice(np.array([-1.0, 1.0]), size=7)
        if np.any(signs > 0) and np.any(signs < 0):
            return signs


def random_gripper_mapping(rng: np.random.Generator, inverted: bool, width_open_m: float = 0.1) -> GripperMapping:
    """A gripper encoder mapping: the trigger turns about 80 degrees between closed and open.

    Readings stay well inside ``(0, 2pi)`` (the gripper mapping is linear and clipped, not modular).
    ``inverted`` makes the reading decrease when opening, as on one side of a mirrored rig.
    """
    closed = float(quantize_encoder(rng.uniform(1.0, 2.0)))
    span = float(np.round(rng.uniform(1.2, 1.6) / ENCODER_RESOLUTION_RAD) * ENCODER_RESOLUTION_RAD)
    opened = closed + span
    if inverted:
        closed, opened = opened, closed
    return GripperMapping(encoder_closed_rad=closed, encoder_open_rad=opened, width_closed_m=0.0,
                          width_open_m=width_open_m)
