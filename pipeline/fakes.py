"""Small synthetic episodes and stand-in stages, for tests and for trying the pipeline without the real stages.

Frames are tiny and every frame is distinguishable (depth encodes the frame index), so a test can
check that each frame comes back at its own timestamp.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.calibration import ArmCalibration, Calibration, CameraIntrinsics, GripperMapping
from schemas.config import ArmSpec, DatasetConfig
from schemas.episode import FilterVerdict, IngestedEpisode, PoseEpisode
from schemas.recording import EpisodeSpan


def fake_intrinsics(height: int = 24, width: int = 32) -> CameraIntrinsics:
    """Pinhole intrinsics for a tiny camera."""
    K = np.array([[30.0, 0.0, width / 2], [0.0, 30.0, height / 2], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(width=width, height=height, K=K)


def fake_calibration(arms: tuple[str, ...] = ("left",)) -> Calibration:
    """A calibration with distinct, valid T_camera_base per arm."""
    out = {}
    for k, arm in enumerate(arms):
        T = np.eye(4)
        T[:3, 3] = [0.1 * (k + 1), -0.2, 0.9]
        out[arm] = ArmCalibration(T_camera_base=T, encoder_zero_rad=np.zeros(7), joint_sign=np.ones(7),
                                  gripper=GripperMapping(encoder_closed_rad=0.0, encoder_open_rad=1.0))
    return Calibration(arms=out, camera=fake_intrinsics())


def fake_config(arms: tuple[str, ...] = ("left",), task: str = "stack the cups", **kwargs: object) -> DatasetConfig:
    """A dataset config with builtin URDFs (never resolved by the fake stages)."""
    return DatasetConfig(task=task, robot_urdf="builtin:rizon4", exoskeleton_urdf="builtin:airexo2",
                         arms={a: ArmSpec(joints=tuple(f"joint{i}" for i in range(1, 8))) for a in arms},
                         **kwargs)  # type: ignore[arg-type]


def frame_depth_mm(n: int, height: int, width: int, offset: int = 0) -> np.ndarray:
    """(n, H, W) uint16 depth, unique per frame, with invalid (0) pixels and the range ends 1 and 4000 mm."""
    yy, xx = np.mgrid[0:height, 0:width]
    depth = np.empty((n, height, width), dtype=np.uint16)
    for i in range(n):
        d = 300 + 7 * (i + offset) + 3 * xx + 11 * yy
        depth[i] = np.clip(d, 1, 4000)
    depth[:, :3, :4] = 0  # a block of invalid pixels in every frame
    depth[:, -1, -1] = 4000
    depth[:, -1, -2] = 1
    depth[:, -1, -3] = 10
    return depth


def frame_rgb(n: int, height: int, width: int, offset: int = 0) -> np.ndarray:
    """(n, H, W, 3) uint8 smooth gradients that move a little each frame (codec friendly)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    rgb = np.empty((n, height, width, 3), dtype=np.uint8)
    for i in range(n):
        t = i + offset
        rgb[i, ..., 0] = np.clip(40 + 4 * xx + 2 * t, 0, 255)
        rgb[i, ..., 1] = np.clip(60 + 5 * yy + t, 0, 255)
        rgb[i, ..., 2] = np.clip(120 + 2 * (xx + yy) - t, 0, 255)
    return rgb


def fake_ingested(
    n: int = 12,
    *,
    arms: tuple[str, ...] = ("left",),
    height: int = 24,
    width: int = 32,
    label: str = "rec.mcap#0",
    task: str = "stack the cups",
    offset: int = 0,
    fps: float = 10.0,
) -> IngestedEpisode:
    """A synthetic ingested episode of ``n`` frames."""
    t = np.arange(n)
    stamps = (1_000_000_000 + (t * 1e9 / fps)).astype(np.int64)
    joints = {a: (0.01 * (t[:, None] + offset) + 0.1 * np.arange(7)[None, :] + 0.3 * k).astype(np.float64)
              for k, a in enumerate(arms)}
    grip = {a: np.linspace(0.0, 0.08, n) for a in arms}
    return IngestedEpisode(
        label=label, source_file=label.split("#")[0], task=task, intrinsics=fake_intrinsics(height, width),
        stamps_ns=stamps, source_frame_index=t.astype(np.int64),
        rgb=frame_rgb(n, height, width, offset), depth_mm=frame_depth_mm(n, height, width, offset),
        joints_rad=joints, gripper_width_m=grip, frames_in=n + 2, drops={"no_depth": 1, "joint_gap": 1},
        encoder_stats={"frozen_joints": 0, "nan_readings": np.int64(0)},
    )


def fake_pose(ep: IngestedEpisode) -> PoseEpisode:
    """A pose per frame derived from the joints (not real kinematics; distinct per frame and arm)."""
    n = ep.n_frames
    states, joints, T = [], [], {}
    for arm, q in ep.joints_rad.items():
        Ts = np.tile(np.eye(4), (n, 1, 1))
        Ts[:, :3, 3] = q[:, :3]
        c, s = np.cos(q[:, 3]), np.sin(q[:, 3])
        Ts[:, 0, 0], Ts[:, 0, 1], Ts[:, 1, 0], Ts[:, 1, 1] = c, -s, s, c
        T[arm] = Ts
        w = ep.gripper_width_m[arm][:, None]
        states.append(np.concatenate([Ts[:, :3, 3], Ts[:, :2, :3].reshape(n, 6), w], axis=1))
        joints.append(np.concatenate([q, w], axis=1))
    return PoseEpisode(T_camera_tcp=T, state=np.concatenate(states, axis=1).astype(np.float32),
                       joints=np.concatenate(joints, axis=1).astype(np.float32))


def fake_verdict(ep: IngestedEpisode, min_frames: int = 3) -> FilterVerdict:
    """Keep episodes with at least ``min_frames`` frames, every frame."""
    keep = ep.n_frames >= min_frames
    return FilterVerdict(keep=keep, reasons=[] if keep else [f"only {ep.n_frames} frames"],
                         frame_keep=np.ones(ep.n_frames, dtype=bool))


def fake_spans(path: Path, per_file: int = 1) -> list[EpisodeSpan]:
    """``per_file`` start..stop spans in one file."""
    return [EpisodeSpan(file=Path(path), index_in_file=k, start_ns=k * 10**9, stop_ns=(k + 1) * 10**9)
            for k in range(per_file)]
