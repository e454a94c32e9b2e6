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


# ── a fake dataset folder and a fake DAG (same stage names as the real one) ──

def write_fake_dataset(root: Path, episodes_per_file: list[list[int | str]], *, arms: tuple[str, ...] = ("left",),
                       task: str = "stack the cups", min_episode_s: float = 0.5) -> Path:
    """A dataset folder whose "recordings" are JSON lists of episode lengths (``"boom"``/``"bad"`` fail).

    Only the fake scan/ingest stages can read these files; the YAML files are real.
    """
    import json

    import yaml

    from schemas.calibration import save_calibration

    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.yaml").write_text(yaml.safe_dump({
        "task": task, "robot": {"urdf": "builtin:rizon4", "arms": {a: {"joints": [f"joint{i}" for i in range(1, 8)]}
                                                                 for a in arms}},
        "exoskeleton": {"urdf": "builtin:airexo2"}, "min_episode_s": min_episode_s,
    }))
    save_calibration(fake_calibration(arms), root / "calibration.yaml")
    (root / "recordings").mkdir(exist_ok=True)
    for k, lengths in enumerate(episodes_per_file):
        (root / "recordings" / f"rec_{k:03d}.mcap").write_text(json.dumps(lengths))
    return root


def _fake_lengths(path: Path) -> list[int | str]:
    import json

    return json.loads(Path(path).read_text())


def fake_scan_stage(ctx: object, path: Path) -> list[EpisodeSpan]:
    return fake_spans(path, len(_fake_lengths(path)))


def fake_ingest_stage(ctx: object, source: object) -> IngestedEpisode:
    from schemas.errors import InputError

    span = source.span  # type: ignore[attr-defined]
    n = _fake_lengths(span.file)[span.index_in_file]
    if n == "boom":
        raise RuntimeError(f"stage failure in {source.label}")  # type: ignore[attr-defined]
    if n == "bad":
        raise InputError("unreadable message", file=span.file, topic="/camera/color/image_raw", frame=3)
    config = ctx.config  # type: ignore[attr-defined]
    return fake_ingested(int(n), arms=tuple(config.arm_names), label=source.label,  # type: ignore[attr-defined]
                         task=span.task or config.task, offset=50 * source.index)  # type: ignore[attr-defined]


def fake_pose_stage(ctx: object, source: object, ingested: IngestedEpisode) -> PoseEpisode:
    return fake_pose(ingested)


def fake_filter_stage(ctx: object, source: object, ingested: IngestedEpisode, pose: PoseEpisode) -> FilterVerdict:
    """Reject episodes shorter than ``min_episode_s`` at 10 fps (the fakes' rate)."""
    min_s = ctx.config.min_episode_s  # type: ignore[attr-defined]
    duration = ingested.n_frames / 10.0
    keep = duration >= min_s
    return FilterVerdict(keep=keep, reasons=[] if keep else [f"too short: {duration:.1f} s < {min_s:g} s"],
                         frame_keep=np.ones(ingested.n_frames, dtype=bool))


def fake_pipeline() -> object:
    """The real DAG's shape (scan -> ingest -> encoder_to_pose -> visual -> filter) over the fakes."""
    from pipeline.dag import PipelineSpec, ScanSpec, StageSpec
    from pipeline.registry import filter_fingerprint, passthrough_stage, summarize_filter, summarize_ingest

    return PipelineSpec(
        scan=ScanSpec(fake_scan_stage),
        stages=(
            StageSpec("ingest", (), fake_ingest_stage, lambda ctx: {"task": ctx.config.task},
                      summarize=summarize_ingest),
            StageSpec("encoder_to_pose", ("ingest",), fake_pose_stage),
            StageSpec("visual", ("ingest",), passthrough_stage),
            StageSpec("filter", ("ingest", "encoder_to_pose"), fake_filter_stage, filter_fingerprint,
                      summarize=summarize_filter),
        ),
        write_inputs={"ingested": "ingest", "pose": "encoder_to_pose", "visual": "visual", "verdict": "filter"},
    )
