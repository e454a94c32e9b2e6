"""Tiny synthetic AirExo-style LeRobot dataset (RGB video + depth video + state/action + meta/airexo.json).

Used by the tests and the README smoke run. The scene is a tilted table, one box whose position changes per
episode, and one small cube per arm at its TCP. The right arm reaches for the box and closes its gripper; the
left arm drifts slightly. Everything is in the camera frame (OpenCV: x right, y down, z forward), metres.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SyntheticSpec:
    """Size of the synthetic dataset.

    Attributes:
        width: Image width in pixels.
        height: Image height in pixels.
        episodes: Number of episodes.
        frames: Frames per episode.
        fps: Frames per second written into the dataset.
        n_arms: Number of arms (state/action have 10 values per arm).
        seed: Random seed for the box positions.
    """

    width: int = 64
    height: int = 36
    episodes: int = 3
    frames: int = 24
    fps: int = 10
    n_arms: int = 2
    seed: int = 0


def synthetic_intrinsics(width: int, height: int) -> np.ndarray:
    """A plausible pinhole K (about 65 deg horizontal field of view) for a `width` x `height` image."""
    f = 0.78 * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _rot6d_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot[:2, :].reshape(6)


def _render(
    K: np.ndarray, width: int, height: int, boxes: list[tuple[np.ndarray, float, tuple[int, int, int]]]
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast a tilted table plus axis-aligned boxes (centre, half size, colour). Returns rgb uint8, depth m."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rx = (u - K[0, 2]) / K[0, 0]
    ry = (v - K[1, 2]) / K[1, 1]
    # Table: depth shrinks from 1.25 m (top row) to 1.0 m (bottom row).
    depth = 1.25 - 0.25 * v / max(height - 1, 1)
    shade = (90 + 60 * v / max(height - 1, 1)).astype(np.uint8)
    rgb = np.stack([shade, shade, shade], axis=-1)
    for centre, half, colour in boxes:
        z_front = centre[2] - half
        x = rx * z_front
        y = ry * z_front
        hit = (np.abs(x - centre[0]) <= half) & (np.abs(y - centre[1]) <= half) & (z_front < depth)
        depth = np.where(hit, z_front, depth)
        rgb[hit] = colour
    return rgb, depth.astype(np.float32)


def make_synthetic_dataset(root: str | Path, spec: SyntheticSpec | None = None, repo_id: str = "local/rise2_synth"):
    """Write the dataset to `root` (must not exist yet) and return the finalised `LeRobotDataset`."""
    from lerobot.configs.video import DepthEncoderConfig
    from lerobot.datasets import LeRobotDataset

    spec = spec or SyntheticSpec()
    root = Path(root)
    rng = np.random.default_rng(spec.seed)
    W, H = spec.width, spec.height
    K = synthetic_intrinsics(W, H)
    dim = 10 * spec.n_arms
    names = [
        f"{arm}_{n}"
        for arm in ("left", "right")[: spec.n_arms]
        for n in ("x", "y", "z", "r0", "r1", "r2", "r3", "r4", "r5", "gripper")
    ]
    features = {
        "observation.images.global": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.images.global_depth": {
            "dtype": "video",
            "shape": (H, W, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        },
        "observation.state": {"dtype": "float32", "shape": (dim,), "names": names},
        "action": {"dtype": "float32", "shape": (dim,), "names": names},
    }
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=spec.fps,
        features=features,
        root=root,
        robot_type="synthetic_dual_arm",
        use_videos=True,
        depth_encoder=DepthEncoderConfig(depth_min=0.01, depth_max=4.0, use_log=False, preset="ultrafast"),
    )
    n = spec.frames
    for _ in range(spec.episodes):
        target = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.05, 0.12), rng.uniform(1.0, 1.1)])
        starts = [np.array([-0.35, -0.2, 0.9]), np.array([0.35, -0.2, 0.9])][: spec.n_arms]
        states = np.zeros((n + 1, dim), np.float32)
        for t in range(n + 1):
            a = min(t / (0.7 * n), 1.0)
            for k, start in enumerate(starts):
                if k == spec.n_arms - 1:  # the reaching arm
                    pos = (1 - a) * start + a * (target - np.array([0.0, 0.08, 0.0]))
                    grip = 0.08 if a < 1.0 else max(0.08 - 0.02 * (t - 0.7 * n), 0.02)
                    theta = 0.5 * a
                else:
                    pos = start + np.array([0.03 * np.sin(t / 5.0), 0.0, 0.0])
                    grip, theta = 0.08, 0.0
                states[t, 10 * k : 10 * k + 10] = np.concatenate([pos, _rot6d_z(theta), [grip]])
        for t in range(n):
            boxes = [(target, 0.06, (200, 40, 40))]
            boxes += [
                (states[t, 10 * k : 10 * k + 3].astype(np.float64), 0.025, (40, 40, 200)) for k in range(spec.n_arms)
            ]
            rgb, depth_m = _render(K, W, H, boxes)
            ds.add_frame(
                {
                    "observation.images.global": rgb,
                    "observation.images.global_depth": np.round(depth_m * 1000.0).astype(np.uint16)[..., None],
                    "observation.state": states[t],
                    "action": states[t + 1],
                    "task": "reach the red box",
                }
            )
        ds.save_episode()
    ds.finalize()
    airexo = {
        "camera": {"width": W, "height": H, "K": K.tolist(), "D": [0.0] * 5},
        "arms": {arm: {"T_camera_base": np.eye(4).tolist()} for arm in ("left", "right")[: spec.n_arms]},
        "state_layout": "per arm: tcp xyz (m, camera frame), rot6d, gripper width (m)",
        "provenance": {"inputs": {}, "config": {"synthetic": True}, "project_version": "synthetic"},
    }
    (root / "meta" / "airexo.json").write_text(json.dumps(airexo, indent=2))
    return ds
