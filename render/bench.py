"""Time :meth:`render.renderer.Renderer.render` on the real Flexiv Rizon 4 at 640x360.

``python -m render.bench`` prints milliseconds per frame. The arm is posed by a minimal chain walker
(:func:`urdf_link_poses`) over the tree that :func:`kinematics.urdf.load_urdf` reads, so the benchmark
needs nothing of ``kinematics.chain``'s FK stack; it is a test and benchmark helper only (no mimic
joints, no limits), not the project's FK.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinematics.urdf import UrdfJoint, load_urdf
from render.renderer import Renderer, part_poses_from_links
from schemas.calibration import CameraIntrinsics

RIZON4_URDF = Path(__file__).resolve().parents[2] / "shared" / "robots" / "rizon4" / "rizon4.urdf"
BENCH_Q_RAD = {"joint1": 0.3, "joint2": -0.6, "joint3": 0.0, "joint4": 1.6, "joint5": 0.0, "joint6": 0.8,
               "joint7": 0.0}
"""A typical table-top working pose (elbow up, flange pointing down and forward)."""


def _bench_camera() -> np.ndarray:
    # About 1 m from the base, above and in front: the whole arm fills ~23% of the image, a close
    # (so rather expensive) version of the paper's global-camera view.
    return look_at(np.array([0.95, -0.3, 0.8]), np.array([0.3, 0.0, 0.45]))


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def urdf_link_poses(urdf_path: str | Path, q: Mapping[str, float] | None = None) -> dict[str, np.ndarray]:
    """T_root_link (4, 4) of every link for joint values ``q`` (rad / m; missing joints are 0)."""
    q = dict(q or {})
    model = load_urdf(urdf_path)
    children: dict[str, list[UrdfJoint]] = {}
    for j in model.joints.values():
        children.setdefault(j.parent, []).append(j)
    poses: dict[str, np.ndarray] = {}
    stack = [(model.root_link, np.eye(4))]
    while stack:
        link, T = stack.pop()
        poses[link] = T
        for j in children.get(link, []):
            value = float(q.get(j.name, 0.0))
            T_move = np.eye(4)
            if j.type in ("revolute", "continuous"):
                T_move[:3, :3] = axis_angle_matrix(j.axis, value)
            elif j.type == "prismatic":
                T_move[:3, 3] = j.axis * value  # load_urdf gives unit axes
            stack.append((j.child, T @ j.T_parent_child0 @ T_move))
    return poses


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_camera_world for an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down)."""
    z = np.asarray(target, dtype=np.float64) - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_camera = np.column_stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R_world_camera.T
    T[:3, 3] = -R_world_camera.T @ eye
    return T


def bench_intrinsics(width: int = 640, height: int = 360) -> CameraIntrinsics:
    """RealSense-like colour intrinsics (about 69 deg horizontal field of view at 640x360)."""
    f = 460.0 * width / 640.0
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(width=width, height=height, K=K)


BENCH_T_CAMERA_BASE = _bench_camera()
"""T_camera_base of the benchmark view."""


@dataclass(frozen=True)
class BenchResult:
    """Per-frame medians: wall-clock and CPU time (all threads) of one :meth:`Renderer.render`."""

    wall_ms: float
    cpu_ms: float
    mask_fraction: float  # share of the image covered by the robot (how much work a frame was)


def bench_render_stats(urdf_path: str | Path = RIZON4_URDF, n_frames: int = 30, width: int = 640,
                       height: int = 360, shade: bool = True, n_threads: int = 0) -> BenchResult:
    """Time one Rizon 4 arm seen from a table-top camera, the pose changing every frame (joint 1 sweeps)."""
    renderer = Renderer(bench_intrinsics(width, height), n_threads=n_threads)
    link_parts = renderer.add_urdf(urdf_path)
    T_camera_base = BENCH_T_CAMERA_BASE
    frames = []
    for i in range(n_frames):
        q = dict(BENCH_Q_RAD, joint1=BENCH_Q_RAD["joint1"] + 0.4 * np.sin(i / max(n_frames, 1) * 2 * np.pi))
        frames.append(part_poses_from_links(link_parts, T_camera_base, urdf_link_poses(urdf_path, q), strict=False))
    renderer.render(frames[0], shade=shade)  # warm-up (Embree builds its BVH lazily, on the first cast)
    wall, cpu, cover = [], [], []
    for poses in frames:
        start, start_cpu = time.perf_counter(), time.process_time()
        res = renderer.render(poses, shade=shade)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        cover.append(res.mask.mean())
    # Medians, not means: the machine is shared and other jobs' bursts should not count as ours.
    return BenchResult(wall_ms=float(np.median(wall)) * 1e3, cpu_ms=float(np.median(cpu)) * 1e3,
                       mask_fraction=float(np.mean(cover)))


def bench_render(urdf_path: str | Path = RIZON4_URDF, n_frames: int = 30, width: int = 640, height: int = 360,
                 shade: bool = True, n_threads: int = 0) -> float:
    """Median wall-clock milliseconds per :meth:`Renderer.render` (see :func:`bench_render_stats`)."""
    return bench_render_stats(urdf_path, n_frames, width, height, shade, n_threads).wall_ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--urdf", default=str(RIZON4_URDF))
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--threads", type=int, default=0, help="Open3D threads per cast (0: all cores)")
    args = parser.parse_args()
    for shade in (True, False):
        r = bench_render_stats(args.urdf, args.frames, shade=shade, n_threads=args.threads)
        print(f"render 640x360 {'shaded' if shade else 'depth+ids'}: {r.wall_ms:.2f} ms/frame wall, "
              f"{r.cpu_ms:.2f} ms CPU (threads={args.threads}, robot covers {100 * r.mask_fraction:.0f}% of the image)")


if __name__ == "__main__":
    main()
