"""Initial encoder zeros from a zero-pose capture (the paper's q~_calib, Appendix A.2).

The operator locks the exoskeleton into the 3D-printed zero-pose jig and records a few seconds
of encoder readings. Absolute encoders wrap at 2 pi, so a joint whose zero sits near the wrap
point reads both ~0.01 and ~6.27 rad in the same capture; an arithmetic mean of those is pi off.
The circular mean (the direction of the mean unit vector) is the right average, and its
resultant length tells how still the joint was held.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.errors import InputError

TWO_PI = 2.0 * np.pi


def wrap_pi(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles into ``[-pi, pi)``."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % TWO_PI - np.pi


def circular_mean(angles_rad: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Circular mean and circular standard deviation (rad) of angles along ``axis``.

    The mean is returned on the branch of the first sample (so readings in ``[0, 2 pi)`` give a
    mean in about that range, not a jump to negative values). Circular std is
    ``sqrt(-2 ln R)`` with R the mean resultant length; it equals the ordinary std for small spreads.
    """
    a = np.asarray(angles_rad, dtype=np.float64)
    s = np.sin(a).mean(axis=axis)
    c = np.cos(a).mean(axis=axis)
    mean = np.arctan2(s, c)
    first = np.take(a, 0, axis=axis)
    mean = first + wrap_pi(mean - first)
    R = np.clip(np.hypot(s, c), 1e-12, 1.0)
    return mean, np.sqrt(np.maximum(-2.0 * np.log(R), 0.0))


@dataclass(frozen=True)
class ZeroEstimate:
    """Encoder zeros of one arm from the jig capture, with how still each joint was held."""

    encoder_zero_rad: np.ndarray  # (7,)
    spread_rad: np.ndarray  # (7,) circular std of the readings
    n_readings: int


def encoder_zeros_from_capture(encoder_rad: np.ndarray, joint_sign: np.ndarray,
                               jig_joints_rad: np.ndarray | None = None, *, source: str | None = None,
                               max_spread_rad: float = np.radians(2.0)) -> ZeroEstimate:
    """Encoder zeros such that ``joint = sign * (encoder - zero)`` equals the jig pose.

    ``encoder_rad`` (N, 7) are raw readings during the capture, ``jig_joints_rad`` (7,) the robot
    joint angles the jig holds (zeros for a zero-pose jig). Since sign is +-1,
    ``zero = mean(encoder) - sign * jig``. Raises InputError if a joint moved more than
    ``max_spread_rad`` (circular std): the capture was not taken in the jig.
    """
    enc = np.asarray(encoder_rad, dtype=np.float64)
    if enc.ndim != 2 or enc.shape[1] != 7 or enc.shape[0] == 0:
        raise InputError(f"expected (N, 7) encoder readings, got shape {enc.shape}", file=source)
    if not np.all(np.isfinite(enc)):
        raise InputError("zero-pose capture has NaN or infinite encoder readings", file=source)
    jig = np.zeros(7) if jig_joints_rad is None else np.asarray(jig_joints_rad, dtype=np.float64)
    mean, spread = circular_mean(enc, axis=0)
    moving = np.flatnonzero(spread > max_spread_rad)
    if moving.size:
        joints = ", ".join(f"joint{i + 1} ({np.degrees(spread[i]):.1f} deg)" for i in moving)
        raise InputError(f"zero-pose capture is not still: {joints} moved more than "
                         f"{np.degrees(max_spread_rad):.1f} deg", file=source)
    zero = mean - np.asarray(joint_sign, dtype=np.float64) * jig
    return ZeroEstimate(encoder_zero_rad=zero, spread_rad=spread, n_readings=int(enc.shape[0]))
