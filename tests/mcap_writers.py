"""Test helpers that write small contract recordings and remember what they wrote.

The writer itself is ``schemas.mcap_writer.RecordingWriter`` (library code, reusable by the sample
generator); this module adds a synthetic scene with known ground truth, a matching calibration
and dataset config, so ingest tests can compare against real numbers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.calibration import ArmCalibration, Calibration, CameraIntrinsics, GripperMapping
from schemas.config import ArmSpec, DatasetConfig
from schemas.mcap_writer import RecordingWriter
from schemas.recording import encoder_joint_names

__all__ = ["RecordingWriter", "Written", "calibration", "config", "depth_pattern_mm", "intrinsics",
           "linear_encoders", "lower_limits", "rgb_pattern", "write_recording"]

H, W = 6, 8
T0_NS = 1_700_000_000_000_000_000  # a realistic epoch stamp (Nov 2023), sec fits int32
GRIPPER = GripperMapping(encoder_closed_rad=0.2, encoder_open_rad=1.2, width_closed_m=0.0, width_open_m=0.1)


def intrinsics(height: int = H, width: int = W) -> CameraIntrinsics:
    K = np.array([[10.0, 0.0, width / 2], [0.0, 11.0, height / 2], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(width=width, height=height, K=K, D=np.array([0.01, -0.02, 0.0, 0.0, 0.003]))


def calibration(arms: Sequence[str] = ("left",), camera: bool = True, *, zero_rad: float = 0.0,
                sign: float = 1.0, height: int = H, width: int = W) -> Calibration:
    """Identity extrinsics; every encoder zero ``zero_rad`` and sign ``sign``; the gripper above."""
    return Calibration(
        arms={a: ArmCalibration(T_camera_base=np.eye(4), encoder_zero_rad=np.full(7, zero_rad),
                                joint_sign=np.full(7, sign), gripper=GRIPPER) for a in arms},
        camera=intrinsics(height, width) if camera else None,
    )


def config(arms: Sequence[str] = ("left",), **options: float) -> DatasetConfig:
    spec = ArmSpec(joints=tuple(f"joint{i}" for i in range(1, 8)))
    return DatasetConfig(task="stack the cups", robot_urdf="builtin:rizon4", arms={a: spec for a in arms},
                         exoskeleton_urdf="builtin:airexo2", **options)


def lower_limits(arms: Sequence[str] = ("left",)) -> dict[str, np.ndarray]:
    """-pi for every joint (a joint without limits), so the wrap range is [-pi, pi)."""
    return {a: np.full(7, -np.pi) for a in arms}


def rgb_pattern(k: int, height: int = H, width: int = W) -> np.ndarray:
    """A colour frame that differs per frame, per pixel and per channel (catches swaps and strides)."""
    yy, xx = np.mgrid[0:height, 0:width]
    return np.stack([(10 * xx + 3 * k) % 256, (20 * yy + 5 * k) % 256, (7 * xx + 11 * yy + 100 + k) % 256],
                    axis=-1).astype(np.uint8)


def depth_pattern_mm(k: int, height: int = H, width: int = W) -> np.ndarray:
    """Depth in mm, 10..4000 range with an invalid (0) pixel at the top left."""
    yy, xx = np.mgrid[0:height, 0:width]
    d = (500 + 37 * xx + 101 * yy + 13 * k).astype(np.uint16)
    d[0, 0] = 0
    return d


def linear_encoders(n_arms: int) -> Callable[[int], np.ndarray]:
    """Encoder readings linear in time (so linear interpolation is exact): (8 * n_arms,) at t (ns)."""
    base = np.concatenate([np.r_[0.1 * np.arange(1, 8), 0.3] + 0.05 * a for a in range(n_arms)])
    rate = np.concatenate([np.r_[0.2 * np.arange(1, 8) - 0.7, 0.5] for _ in range(n_arms)])  # rad / s

    def f(t_rel_ns: int) -> np.ndarray:
        return base + rate * (t_rel_ns / 1e9)

    return f


@dataclass
class Written:
    """What ``write_recording`` put in the file (ground truth for assertions)."""

    path: Path
    color_ns: list[int] = field(default_factory=list)
    rgb: list[np.ndarray] = field(default_factory=list)
    depth_ns: list[int] = field(default_factory=list)
    depth_mm: list[np.ndarray] = field(default_factory=list)
    joint_ns: list[int] = field(default_factory=list)
    joint_raw: list[np.ndarray] = field(default_factory=list)  # contract order: per arm joint1..7, gripper
    names: list[str] = field(default_factory=list)


def write_recording(
    path: Path,
    *,
    encoding: str = "cdr",
    n_frames: int = 5,
    fps: float = 10.0,
    joint_hz: float = 50.0,
    t0_ns: int = T0_NS,
    arms: Sequence[str] = ("left",),
    color: str = "rgb8",  # rgb8 | bgr8 | jpeg | png
    depth: str = "16UC1",  # 16UC1 | 32FC1
    row_padding_bytes: int = 0,
    camera_info: bool = True,
    depth_offset_ns: int | Callable[[int], int | None] = 0,
    encoders: Callable[[int], np.ndarray] | None = None,
    joint_times_ns: Sequence[int] | None = None,
    markers: Sequence[tuple[int, str]] = (),
    log_lag_ns: int = 0,
    shuffle_names: bool = True,
    writer_options: dict | None = None,
    size: tuple[int, int] = (H, W),
) -> Written:
    """A small recording: colour at ``fps`` from ``t0_ns``, depth at the same stamps (plus
    ``depth_offset_ns``, or a function k -> offset / None for "no depth for frame k"), joints at
    ``joint_hz`` covering the frames with margin (or at ``joint_times_ns``), ``/episode`` markers
    at (time, text). Messages go in log-time order, log time = stamp + ``log_lag_ns``."""
    height, width = size
    out = Written(path=Path(path))
    enc_fn = encoders or linear_encoders(len(arms))
    out.names = [n for a in arms for n in encoder_joint_names(a)]
    order = np.random.default_rng(0).permutation(len(out.names)) if shuffle_names else np.arange(len(out.names))
    period = int(round(1e9 / fps))
    events: list[tuple[int, int, str, object]] = []  # (log time, tie-break, kind, payload)
    for k in range(n_frames):
        t = t0_ns + k * period
        events.append((t + log_lag_ns, 1, "color", (t, k)))
        off = depth_offset_ns(k) if callable(depth_offset_ns) else depth_offset_ns
        if off is not None:
            events.append((t + off + log_lag_ns, 2, "depth", (t + off, k)))
    if joint_times_ns is None:
        jp = int(round(1e9 / joint_hz))
        joint_times_ns = [t0_ns - 2 * jp + i * jp for i in range((n_frames * period) // jp + 5)]
    for t in joint_times_ns:
        events.append((t + log_lag_ns, 0, "joints", t))
    if camera_info:
        events.append((t0_ns - 1 + log_lag_ns, -1, "info", t0_ns - 1))
    for t, text in markers:
        events.append((t, -2, "marker", text))
    events.sort(key=lambda e: (e[0], e[1]))
    with RecordingWriter(path, encoding, **(writer_options or {})) as w:
        for log_t, _, kind, payload in events:
            if kind == "color":
                t, k = payload
                rgb = rgb_pattern(k, height, width)
                if color in ("rgb8", "bgr8"):
                    w.write_color(t, rgb, color, row_padding_bytes=row_padding_bytes, log_time_ns=log_t)
                else:
                    w.write_color_compressed(t, rgb, color, log_time_ns=log_t)
                out.color_ns.append(t)
                out.rgb.append(rgb)
            elif kind == "depth":
                t, k = payload
                mm = depth_pattern_mm(k, height, width)
                if depth == "16UC1":
                    w.write_depth(t, mm, row_padding_bytes=row_padding_bytes, log_time_ns=log_t)
                else:
                    metres = (mm / 1000.0).astype(np.float32)
                    metres[0, 0] = np.nan  # invalid as NaN in metres, 0 in mm
                    w.write_depth(t, metres, row_padding_bytes=row_padding_bytes, log_time_ns=log_t)
                out.depth_ns.append(t)
                out.depth_mm.append(mm)
            elif kind == "joints":
                t = payload
                raw = np.asarray(enc_fn(t - t0_ns), dtype=np.float64)
                w.write_joints(t, [out.names[i] for i in order], raw[order], log_time_ns=log_t)
                out.joint_ns.append(t)
                out.joint_raw.append(raw)
            elif kind == "info":
                w.write_camera_info(payload, intrinsics(height, width), log_time_ns=log_t)
            else:
                w.write_episode(log_t, payload)
    return out
