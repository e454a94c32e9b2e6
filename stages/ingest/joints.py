"""Joints at colour stamps: the encoder columns of a JointState message, which readings bracket each
colour frame, the linear interpolation of robot joints and gripper width between them, and the
raw-encoder statistics of the span.

A colour frame exactly at a reading's stamp is bracketed by that reading alone (gap 0); otherwise
the readings just before and just after it must be at most the allowed gap apart (inclusive).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kinematics.mapping import encoders_to_gripper_width, encoders_to_joints, wrap_to_range
from recording.decode import Where
from schemas.calibration import ArmCalibration
from schemas.recording import N_ARM_JOINTS, EpisodeSpan


class JointColumns:
    """Message column of each required joint, per name order of a JointState (cached: orders repeat)."""

    def __init__(self, required: list[str]) -> None:
        self.required = required
        self._name_maps: dict[tuple[str, ...], np.ndarray] = {}

    def __call__(self, names: list[str], where: Where) -> np.ndarray:
        key = tuple(names)
        cols = self._name_maps.get(key)
        if cols is None:
            if len(set(names)) != len(names):
                dup = sorted({n for n in names if names.count(n) > 1})
                raise where.error(f"duplicate joint names {dup}", key="name")
            missing = [n for n in self.required if n not in names]
            if missing:
                raise where.error(f"joint names do not match: missing {missing}; the message has {list(names)}",
                                  key="name")
            cols = np.array([names.index(n) for n in self.required], dtype=np.int64)
            self._name_maps[key] = cols
        return cols


@dataclass
class Brackets:
    """For each colour stamp, the joint readings around it (indices into the readings, in stamp order)."""

    lo: np.ndarray  # last reading at or before the frame; -1 if none
    has_hi: np.ndarray  # a reading follows ``lo``
    lo_c: np.ndarray  # ``lo`` and ``lo + 1`` clipped to valid indices (for gathering)
    hi_c: np.ndarray
    bracketed: np.ndarray  # an exact hit, or readings either side at most ``gap_ns`` apart


def bracket_frames(joint_ns: np.ndarray, color_ns: np.ndarray, gap_ns: int) -> Brackets:
    """Which readings bracket each colour stamp (both stamp arrays strictly increasing)."""
    n_read = joint_ns.shape[0]
    lo = np.searchsorted(joint_ns, color_ns, side="right") - 1  # last reading at or before the frame
    exact = ((lo >= 0) & (joint_ns[np.clip(lo, 0, None)] == color_ns) if n_read
             else np.zeros(color_ns.shape[0], dtype=bool))
    hi = lo + 1
    has_hi = (lo >= 0) & (hi < n_read)
    lo_c, hi_c = np.clip(lo, 0, max(n_read - 1, 0)), np.clip(hi, 0, max(n_read - 1, 0))
    gap = joint_ns[hi_c] - joint_ns[lo_c] if n_read else np.zeros_like(color_ns)
    bracketed = exact | (has_hi & (gap <= gap_ns))
    return Brackets(lo=lo, has_hi=has_hi, lo_c=lo_c, hi_c=hi_c, bracketed=bracketed)


def interpolation_weights(joint_ns: np.ndarray, t: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 1) weight of reading ``b`` at stamps ``t`` between readings ``a`` and ``b``.

    Float64 ns differences; an exact hit (``a == b``) has weight 0, i.e. the reading itself.
    """
    span_ns = (joint_ns[b] - joint_ns[a]).astype(np.float64) if joint_ns.shape[0] else np.zeros(0)
    return np.where(span_ns > 0, (t - joint_ns[a]) / np.where(span_ns > 0, span_ns, 1.0), 0.0)[:, None]


def arm_at_frames(enc: np.ndarray, arm_cal: ArmCalibration, lower: np.ndarray, a: np.ndarray, b: np.ndarray,
                  w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One arm's robot joints (N, 7) rad and gripper width (N,) m at the frames, from its encoder
    readings ``enc`` (n_readings, 8): the readings ``a`` and ``b`` mapped, then interpolated between them.

    Only the bracketing readings are mapped (the mapping is per reading, so the values are those of
    mapping them all): a long episode's 100 Hz readings would otherwise make several temporaries of
    all of them (memory flat in episode length, issue 12).
    """
    if enc.shape[0] and a.size:
        qa, qb = (encoders_to_joints(enc[i, :N_ARM_JOINTS], arm_cal.encoder_zero_rad, arm_cal.joint_sign, lower)
                  for i in (a, b))
        wa, wb = (encoders_to_gripper_width(enc[i, N_ARM_JOINTS], arm_cal.gripper) for i in (a, b))
        # Interpolate along the shorter way round: two readings either side of the 2 pi seam
        # of a joint's range must not sweep through the whole circle between them.
        step = wrap_to_range(qb - qa, np.full(N_ARM_JOINTS, -np.pi))
        return wrap_to_range(qa + w * step, lower), wa + w[:, 0] * (wb - wa)
    return np.zeros((a.size, N_ARM_JOINTS)), np.zeros(a.size)


def arm_stats(span: EpisodeSpan, joint_ns: np.ndarray, enc: np.ndarray, nan_readings: int) -> dict[str, Any]:
    """Raw-encoder statistics over the readings inside the span, for the filter (frozen / NaN checks).

    ``joint_ns`` is strictly increasing, so the span's readings are one slice: a view, not a copy of them.
    """
    i0 = int(np.searchsorted(joint_ns, span.start_ns, side="left")) if span.start_ns is not None else 0
    i1 = int(np.searchsorted(joint_ns, span.stop_ns, side="right")) if span.stop_ns is not None else len(joint_ns)
    i1 = max(i0, i1)
    e, ts = enc[i0:i1], joint_ns[i0:i1]
    n = int(e.shape[0])
    out: dict[str, Any] = {"n_readings": n, "nan_readings": int(nan_readings)}
    if n:
        out["ptp_rad"] = [float(x) for x in np.ptp(e[:, :N_ARM_JOINTS], axis=0)]
        out["std_rad"] = [float(x) for x in np.std(e[:, :N_ARM_JOINTS], axis=0)]
        out["gripper_ptp_rad"] = float(np.ptp(e[:, N_ARM_JOINTS]))
        out["gripper_std_rad"] = float(np.std(e[:, N_ARM_JOINTS]))
    if n >= 2:
        d = np.diff(ts)
        out["max_gap_ms"] = float(d.max() / 1e6)
        out["rate_hz"] = float(1e9 / np.median(d))
    return out
