"""Time :meth:`render.renderer.Renderer.render` on the real Flexiv Rizon 4 at 640x360.

``python -m render.bench`` prints milliseconds per frame. The arm is posed by a minimal URDF chain
walker (:func:`urdf_link_poses`) so the benchmark needs nothing from ``kinematics/``; it is a test and
benchmark helper only (no mimic joints, no limits), not the project's FK.
"""

from __future__ import annotations

import argparse
import time
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from render.renderer import Renderer, part_poses_from_links
from render.urdf_visuals import origin_to_matrix
from schemas.calibration import CameraIntrinsics

RIZON4_URDF = Path(__file__).resolve().parents[2] / "shared" / "robots" / "rizon4" / "rizon4.urdf"
BENCH_Q_RAD = {"joint1": 0.3, "joint2": -0.6, "joint3": 0.0, "joint4": 1.6, "joint5": 0.0, "joint6": 0.8,
               "joint7": 0.0}
"""A typical table-top working pose (elbow up, flange pointing down and forward)."""


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def urdf_link_poses(urdf_path: str | Path, q: Mapping[str, float] | None = None) -> dict[str, np.ndarray]:
    """T_root_link (4, 4) of every link for joint values ``q`` (rad / m; missing joints are 0)."""
    q = dict(q or {})
    root = ET.parse(urdf_path).getroot()
    children: dict[str, list[ET.Element]] = {}
    child_links = set()
    for j in root.findall("joint"):
        children.setdefault(j.find("parent").get("link"), []).append(j)
        child_links.add(j.find("child").get("link"))
    links = [lnk.get("name") for lnk in root.findall("link")]
    poses: dict[str, np.ndarray] = {}
    stack = [(name, np.eye(4)) for name in links if name not in child_links]
    while stack:
        link, T = stack.pop()
        poses[link] = T
        for j in children.get(link, []):
            o = j.find("origin")
            xyz = np.array([float(x) for x in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()])
            rpy = np.array([float(x) for x in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()])
            T_joint = origin_to_matrix(xyz, rpy)
            ax = j.find("axis")
            axis = np.array([float(x) for x in (ax.get("xyz") if ax is not None else "1 0 0").split()])
            value = float(q.get(j.get("name"), 0.0))
            T_move = np.eye(4)
            if j.get("type") in ("revolute", "continuous"):
                T_move[:3, :3] = axis_angle_matrix(axis, value)
            elif j.get("type") == "prismatic":
                T_move[:3, 3] = axis / np.linalg.norm(axis) * value
            stack.append((j.find("child").get("link"), T @ T_joint @ T_move))
    return poses


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_camera_world for an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down)."""
    z = target - eye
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


def bench_render(urdf_path: str | Path = RIZON4_URDF, n_frames: int = 30, width: int = 640, height: int = 360,
                 shade: bool = True, n_threads: int = 0) -> float:
    """Median milliseconds per :meth:`Renderer.render` of one Rizon 4 arm seen from a table-top camera.

    The pose changes every frame (joint 1 sweeps) so nothing is accidentally cached between frames.
    """
    renderer = Renderer(bench_intrinsics(width, height), n_threads=n_threads)
    link_parts = renderer.add_urdf(urdf_path)
    # Camera 1 m in front of and above the base, looking at the workspace, like the paper's global camera.
    T_camera_base = look_at(np.array([1.1, -0.35, 0.75]), np.array([0.35, 0.0, 0.3]))
    frames = []
    for i in range(n_frames):
        q = dict(BENCH_Q_RAD, joint1=BENCH_Q_RAD["joint1"] + 0.4 * np.sin(i / max(n_frames, 1) * 2 * np.pi))
        frames.append(part_poses_from_links(link_parts, T_camera_base, urdf_link_poses(urdf_path, q), strict=False))
    renderer.render(frames[0], shade=shade)  # warm-up (first Embree commit happens lazily)
    times = []
    for poses in frames:
        start = time.perf_counter()
        renderer.render(poses, shade=shade)
        times.append(time.perf_counter() - start)
    # Median, not mean: the machine is shared and other jobs' bursts should not count as ours.
    return float(np.median(times)) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--urdf", default=str(RIZON4_URDF))
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()
    for shade in (True, False):
        ms = bench_render(args.urdf, args.frames, shade=shade, n_threads=args.threads)
        print(f"render 640x360 {'shaded' if shade else 'depth+ids'}: {ms:.2f} ms/frame")


if __name__ == "__main__":
    main()
