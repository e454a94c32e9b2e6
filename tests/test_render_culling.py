"""The renderer's batched culling (all parts' hulls at once) against its per-part reference path."""

from __future__ import annotations

import numpy as np
import trimesh

from render.renderer import Renderer
from schemas.calibration import CameraIntrinsics

W, H = 160, 90
K = np.array([[120.0, 0, 79.5], [0, 118.0, 44.2], [0, 0, 1.0]])


def _random_pose(rng: np.random.Generator, z_range: tuple[float, float]) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.quaternion_matrix(q)[:3, :3]
    T[:3, 3] = [rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), rng.uniform(*z_range)]
    return T


def _renderer() -> tuple[Renderer, list[int]]:
    r = Renderer(CameraIntrinsics(width=W, height=H, K=K, D=np.zeros(5)))
    ids = []
    meshes = [trimesh.creation.box((0.3, 0.1, 0.05)), trimesh.creation.icosphere(2, 0.12),
              trimesh.creation.cylinder(0.04, 0.5, sections=24), trimesh.creation.box((0.2, 0.2, 0.2))]
    for k, mesh in enumerate(meshes):
        ids.append(r.add_part(f"p{k}", mesh.vertices, mesh.faces))
    return r, ids


def test_batched_culling_matches_per_part_path() -> None:
    """Same candidate pixels and nearest depths as the per-part path, also for parts behind the camera,
    crossing the near plane, around the camera or far off to the side."""
    r, ids = _renderer()
    rng = np.random.default_rng(3)
    for trial in range(60):
        z_range = (-0.3, 0.4) if trial % 3 == 0 else (0.3, 2.5)  # every third frame near or behind the camera
        poses = {pid: _random_pose(rng, z_range) for pid in ids if rng.random() > 0.2}
        if trial == 1:
            poses[ids[3]] = np.eye(4)  # the camera inside the box: every pixel is a candidate
        got = {k: (z, pix) for z, k, _, _, pix in r._jobs(poses)}
        want = {}
        for pid, T in poses.items():
            cand = r._candidate_pixels(r._parts[pid - r.first_part_id], T[:3, :3], T[:3, 3])
            if cand is not None:
                want[pid - r.first_part_id] = (cand[1], cand[0])
        assert sorted(got) == sorted(want)
        for k, (z, pix) in want.items():
            assert abs(got[k][0] - z) <= 1e-12
            assert np.array_equal(got[k][1], pix)


def test_jobs_are_near_to_far() -> None:
    r, ids = _renderer()
    poses = {pid: np.array([[1, 0, 0, 0.1 * i], [0, 1, 0, 0], [0, 0, 1, 3.0 - 0.5 * i], [0, 0, 0, 1.0]])
             for i, pid in enumerate(ids)}
    z_near = [job[0] for job in r._jobs(poses)]
    assert z_near == sorted(z_near) and len(z_near) == len(ids)
