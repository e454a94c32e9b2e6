"""Episode filtering (keep or reject, with reasons) and RISE-2 keyframe sampling.

Rejections (each adds one line to ``FilterVerdict.reasons``):
- shorter than ``min_episode_s``: duration = last stamp - first stamp + one median frame interval
  (N frames at rate f cover N / f seconds);
- more than ``max_dropped_frac`` of the span's colour frames dropped: ``sum(ep.drops) / ep.frames_in``;
- joint limits exceeded in any frame (``PoseEpisode.joint_limit_violations``; the robot cannot follow);
- NaN encoder readings: non-finite joint angles or gripper widths in any kept frame, or
  ``ep.encoder_stats[arm]["nan_readings"] > 0`` when ingest reports raw readings;
- frozen encoders: every joint of an arm constant (peak-to-peak <= ``FROZEN_TOL_RAD``) over the whole
  episode, a dead or disconnected encoder board rather than a human holding still (a hand-held
  exoskeleton always moves by more than encoder noise); ``ep.encoder_stats[arm]["ptp_rad"]``
  (per-joint peak-to-peak of raw readings), when present, is used instead of the interpolated angles.

Keyframes (``sampling: keyframes``): frame 0 is kept; a later frame is kept when, relative to the
LAST KEPT frame, some arm moved more than ``translation_m``, turned more than ``rotation_rad``
(geodesic angle between the rotations decoded from the 6D state) or changed its gripper width by
more than ``gripper_m``. Frames dropped this way are not written; the writer sets each written
frame's ``action`` to the next written (kept) frame's state, and the last frame's to its own.
"""

from __future__ import annotations

import numpy as np

from kinematics.mapping import rotation_angle_rad, rotation_from_6d
from schemas.config import DatasetConfig, KeyframeThresholds
from schemas.episode import FilterVerdict, IngestedEpisode, PoseEpisode
from schemas.features import STATE_FIELDS

FROZEN_TOL_RAD = 1e-6
_SEARCH_WINDOW = 256  # frames compared at once against the last kept frame


def episode_duration_s(stamps_ns: np.ndarray) -> float:
    """Time the frames cover: last - first stamp plus one median frame interval (0 for < 2 frames)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if stamps.size < 2:
        return 0.0
    diffs = np.diff(stamps)
    return float(stamps[-1] - stamps[0] + np.median(diffs)) * 1e-9


def keyframe_mask(state: np.ndarray, n_arms: int, thresholds: KeyframeThresholds) -> np.ndarray:
    """(N,) bool: the RISE-2 keyframes of an (N, 10 * n_arms) state sequence (see the module docstring)."""
    state = np.asarray(state, dtype=np.float64)
    n = state.shape[0]
    width = len(STATE_FIELDS)
    if state.shape[1:] != (width * n_arms,):
        raise ValueError(f"expected state of shape (N, {width * n_arms}), got {state.shape}")
    mask = np.zeros(n, dtype=bool)
    if n == 0:
        return mask
    s = state.reshape(n, n_arms, width)
    xyz, grip = s[..., 0:3], s[..., 9]
    R = rotation_from_6d(s[..., 3:9])  # (N, arms, 3, 3)
    mask[0] = True
    last, i = 0, 1
    while i < n:
        # The rule is sequential (each kept frame moves the reference), but the search for the
        # next frame that leaves the reference's neighbourhood is vectorised over a window.
        end = min(n, i + _SEARCH_WINDOW)
        moved = (
            (np.linalg.norm(xyz[i:end] - xyz[last], axis=-1) > thresholds.translation_m)
            | (rotation_angle_rad(R[i:end], R[last]) > thresholds.rotation_rad)
            | (np.abs(grip[i:end] - grip[last]) > thresholds.gripper_m)
        ).any(axis=1)
        hits = np.flatnonzero(moved)
        if hits.size:
            last = i + int(hits[0])
            mask[last] = True
            i = last + 1
        else:
            i = end
    return mask


def _arm_reasons(arm: str, ep: IngestedEpisode, pose: PoseEpisode) -> list[str]:
    reasons = []
    n = ep.n_frames
    violations = int(pose.joint_limit_violations.get(arm, 0))
    if violations:
        reasons.append(f"{arm} arm: joint limits exceeded in {violations} of {n} frames")
    q = np.asarray(ep.joints_rad[arm], dtype=np.float64)
    width = np.asarray(ep.gripper_width_m[arm], dtype=np.float64)
    raw_stats = ep.encoder_stats.get(arm)
    stats = raw_stats if isinstance(raw_stats, dict) else {}  # optional, from ingest's raw readings
    bad = ~np.isfinite(q).all(axis=1) | ~np.isfinite(width)
    raw_nan = int(stats.get("nan_readings", 0) or 0)
    if bad.any() or raw_nan:
        detail = [f"{int(bad.sum())} of {n} frames"] if bad.any() else []
        detail += [f"{raw_nan} raw readings"] if raw_nan else []
        reasons.append(f"{arm} arm: NaN encoder readings ({', '.join(detail)})")
    if stats.get("ptp_rad") is not None:
        ptp = np.asarray(stats["ptp_rad"], dtype=np.float64)
    else:
        finite = q[np.isfinite(q).all(axis=1)]
        ptp = np.ptp(finite, axis=0) if finite.shape[0] >= 2 else None
    if ptp is not None and n >= 2 and np.all(ptp <= FROZEN_TOL_RAD):
        reasons.append(f"{arm} arm: encoders frozen (all {ptp.size} joints constant within {FROZEN_TOL_RAD:g} rad "
                       f"over {n} frames)")
    return reasons


def filter_episode(ep: IngestedEpisode, pose: PoseEpisode, config: DatasetConfig) -> FilterVerdict:
    """Keep or reject ``ep`` (reasons say why) and, for ``sampling: keyframes``, which frames to write."""
    reasons: list[str] = []
    duration = episode_duration_s(ep.stamps_ns)
    if duration < config.min_episode_s:
        reasons.append(f"too short: {duration:.2f} s ({ep.n_frames} frames) < min_episode_s {config.min_episode_s:g} s")
    dropped = int(sum(ep.drops.values()))
    if ep.frames_in <= 0:
        reasons.append("no colour frames in the episode span")
    elif dropped / ep.frames_in > config.max_dropped_frac:
        detail = ", ".join(f"{k}: {v}" for k, v in ep.drops.items() if v)
        reasons.append(f"{dropped} of {ep.frames_in} frames dropped ({dropped / ep.frames_in:.1%}) > "
                       f"max_dropped_frac {config.max_dropped_frac:g} ({detail})")
    for arm in config.arm_names:
        reasons += _arm_reasons(arm, ep, pose)
    if config.sampling == "keyframes":
        frame_keep = keyframe_mask(pose.state, len(config.arm_names), config.keyframes)
    else:
        frame_keep = np.ones(ep.n_frames, dtype=bool)
    return FilterVerdict(keep=not reasons, reasons=reasons, frame_keep=frame_keep)
