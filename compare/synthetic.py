"""Small synthetic LeRobot datasets with our feature layout, for tests and for trying the report.

A scene is a table-coloured gradient with a gripper-sized disk that follows the TCP (projected
with a pinhole camera), a depth plane at ``TABLE_Z_M`` with the disk nearer, and per-arm state
``tcp xyz (camera frame), rot6d, gripper`` moving along smooth random trajectories; the action is
the next state (our writer's convention). ``Domain`` knobs shift one thing at a time, so a test
can say exactly what differs between two datasets.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from schemas.features import KEY_ACTION, KEY_DEPTH, KEY_RGB, KEY_STATE, state_names

TABLE_Z_M = 1.0
FOCAL_PX_PER_WIDTH = 0.9
"""Focal length as a fraction of the image width (a ~58 degree horizontal field of view)."""


@dataclass
class Domain:
    """What distinguishes one synthetic dataset's distribution (defaults: the reference domain)."""

    brightness: float = 0.0  # added to every pixel (0-255 scale)
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel gain
    blur_px: float = 0.0  # Gaussian blur sigma
    noise: float = 6.0  # per-pixel noise std (0-255 scale)
    state_shift: dict[str, float] | None = None  # name -> offset added to that state dimension
    depth_holes: float = 0.02  # fraction of depth pixels made invalid (0)
    jitter_m: float = 0.0  # white noise on the TCP (rough, encoder-like motion)


def intrinsics(height: int, width: int) -> np.ndarray:
    f = FOCAL_PX_PER_WIDTH * width
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float64)


def _trajectory(n: int, rng: np.random.Generator, jitter_m: float) -> np.ndarray:
    """(n, 3) TCP positions in the camera frame: sums of slow sinusoids around a point above the table."""
    t = np.linspace(0, 1, n)[:, None]
    centre = np.array([0.0, 0.05, 0.75]) + rng.normal(0, [0.03, 0.02, 0.02])
    amp = rng.uniform([0.08, 0.04, 0.04], [0.16, 0.08, 0.08])
    freq = rng.uniform(0.6, 1.4, size=(1, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, 3))
    pos = centre + amp * np.sin(2 * np.pi * freq * t + phase)
    return pos + rng.normal(0, jitter_m, size=pos.shape) if jitter_m > 0 else pos


def episode_arrays(n: int, rng: np.random.Generator, domain: Domain, height: int, width: int,
                   names: list[str]) -> dict[str, np.ndarray]:
    """One episode's frames: ``rgb`` (n,H,W,3) uint8, ``depth_mm`` (n,H,W,1) uint16, ``state`` (n,10) float32."""
    pos = _trajectory(n, rng, domain.jitter_m)
    yaw = np.linspace(0, rng.uniform(-0.8, 0.8), n)
    rot6d = np.stack([np.cos(yaw), -np.sin(yaw), np.zeros(n), np.sin(yaw), np.cos(yaw), np.zeros(n)], axis=1)
    # Gripper closes once in the middle of the episode and opens again near the end.
    phase = np.linspace(0, 1, n)
    gripper = np.where((phase > 0.35) & (phase < 0.75), 0.01, 0.08) + rng.normal(0, 0.001, n)
    state = np.concatenate([pos, rot6d, gripper[:, None]], axis=1)
    if domain.state_shift:
        for name, offset in domain.state_shift.items():
            state[:, names.index(name)] += offset
    K = intrinsics(height, width)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    base = np.stack([150 + 40 * u / width, 120 + 30 * v / height, 90 + 20 * (u + v) / (width + height)], axis=-1)
    rgb = np.empty((n, height, width, 3), np.uint8)
    depth = np.empty((n, height, width, 1), np.uint16)
    for i in range(n):
        x, y, z = state[i, :3]
        cu, cv_ = K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]
        radius = max(2.0, 0.04 * K[0, 0] / z)
        disk = (u - cu) ** 2 + (v - cv_) ** 2 < radius**2
        img = base.copy()
        img[disk] = (40, 40, 60) if gripper[i] > 0.04 else (200, 60, 40)
        img = img * np.asarray(domain.tint, np.float32) + domain.brightness
        img += rng.normal(0, domain.noise, img.shape).astype(np.float32)
        if domain.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), domain.blur_px)
        rgb[i] = np.clip(img, 0, 255).astype(np.uint8)
        d = np.full((height, width), TABLE_Z_M * 1000.0, np.float32) + rng.normal(0, 3, (height, width))
        d[disk] = z * 1000.0
        d[rng.random((height, width)) < domain.depth_holes] = 0
        depth[i, ..., 0] = np.clip(d, 0, 65535).astype(np.uint16)
    return {"rgb": rgb, "depth_mm": depth, "state": state.astype(np.float32)}


def write_synthetic_dataset(root: str | Path, *, seed: int = 0, episodes: int = 6, frames: int = 25,
                            height: int = 48, width: int = 64, fps: int = 10, domain: Domain | None = None,
                            arms: tuple[str, ...] = ("left",), extra_features: dict[str, dict[str, Any]] | None = None,
                            depth: bool = True, airexo_meta: bool = True) -> Path:
    """Write a small LeRobot dataset at ``root`` (must not exist); returns ``root``.

    ``extra_features`` adds features (filled with seeded noise) so schema diffs have something to find.
    Only one arm is animated; further arms repeat it with an offset (enough for layout tests).
    """
    from lerobot.configs.video import DepthEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    domain = domain or Domain()
    root = Path(root)
    names = state_names(list(arms))
    features: dict[str, dict[str, Any]] = {
        KEY_RGB: {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channels"]},
        KEY_STATE: {"dtype": "float32", "shape": (len(names),), "names": names},
        KEY_ACTION: {"dtype": "float32", "shape": (len(names),), "names": names},
    }
    if depth:
        features[KEY_DEPTH] = {"dtype": "video", "shape": (height, width, 1), "names": ["height", "width", "channels"],
                               "info": {"is_depth_map": True}}
    for key, ft in (extra_features or {}).items():
        features[key] = ft
    ds = LeRobotDataset.create(
        repo_id=f"local/{root.name}", fps=fps, features=features, root=root, use_videos=True,
        depth_encoder=DepthEncoderConfig(depth_min=0.01, depth_max=4.0, use_log=False, preset="ultrafast",
                                         extra_options={"x265-params": "lossless=1:log-level=error"}),
    )
    rng = np.random.default_rng(seed)
    single = state_names([arms[0]])
    for _ in range(episodes):
        ep = episode_arrays(frames, rng, domain, height, width, single)
        state = np.concatenate([ep["state"] + 0.01 * k for k in range(len(arms))], axis=1)
        action = np.concatenate([state[1:], state[-1:]], axis=0)
        for i in range(frames):
            frame: dict[str, Any] = {KEY_RGB: ep["rgb"][i], KEY_STATE: state[i], KEY_ACTION: action[i], "task": "pick"}
            if depth:
                frame[KEY_DEPTH] = ep["depth_mm"][i]
            for key, ft in (extra_features or {}).items():
                frame[key] = rng.normal(size=ft["shape"]).astype(ft["dtype"])
            ds.add_frame(frame)
        ds.save_episode(parallel_encoding=False)  # a process pool per tiny episode costs more than it saves
    ds.finalize()
    if airexo_meta:
        K = intrinsics(height, width)
        meta = {"camera": {"width": width, "height": height, "K": K.tolist(), "D": [0.0] * 5},
                "state_layout": "per arm: tcp xyz (m, camera frame), rot6d, gripper width (m)"}
        (root / "meta" / "airexo.json").write_text(json.dumps(meta, indent=1))
    return root
