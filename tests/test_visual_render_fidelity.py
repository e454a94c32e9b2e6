"""The chain's real renderers (builtin URDFs) and the fidelity CLI over a written LeRobot dataset (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.resources import episode_renders
from schemas.calibration import ArmCalibration, Calibration, CameraIntrinsics, GripperMapping

H, W, N = 64, 96, 4
ARM_JOINTS = [f"joint{i}" for i in range(1, 8)]


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_camera_base for an OpenCV camera at ``eye`` (base frame, z up) looking at ``target``."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in the base frame
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _setup() -> tuple[CameraIntrinsics, np.ndarray, dict, dict]:
    intr = CameraIntrinsics(width=W, height=H, K=np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]]))
    T = _look_at(np.array([1.6, 0.0, 0.7]), np.array([0.0, 0.0, 0.45]))
    q = np.zeros((N, 7))
    q[:, 1] = np.linspace(0.0, 0.4, N)
    q[:, 3] = 1.2
    return intr, T, {"left": q}, {"left": np.full(N, 0.05)}


@pytest.mark.slow
def test_episode_renders_builtin_models() -> None:
    intr, T, q, g = _setup()
    r = episode_renders(q, g, intr, {"left": T}, "builtin:rizon4", "builtin:airexo2", {"left": ARM_JOINTS})
    exo, robot = r.exo(0), r.robot(0)
    assert exo.mask.sum() > 50 and (robot.depth_m > 0).sum() > 100
    assert exo.seed_mask.any() and not (exo.seed_mask & ~exo.mask).any()
    assert exo.grip_mask is not None and not (exo.grip_mask & ~exo.mask).any()
    assert robot.rgb[robot.depth_m > 0].mean() > 20  # shaded, not black
    z = robot.depth_m[robot.depth_m > 0]
    assert 0.8 < z.min() and z.max() < 2.2  # the camera is 1.7 m from the base, the arm reaches towards it
    # a second episode reuses the built models (no rebuild: same renderer object)
    r2 = episode_renders(q, g, intr, {"left": T}, "builtin:rizon4", "builtin:airexo2", {"left": ARM_JOINTS})
    assert r2._robot is r._robot


@pytest.mark.slow
def test_fidelity_cli_on_written_dataset(tmp_path: Path) -> None:
    """A converted dataset equal to its ground truth (up to the colour codec) scores as such."""
    from stages.write import WriteEpisode, airexo_metadata, write_dataset
    from tools.fidelity.__main__ import main

    intr, T, q, g = _setup()
    r = episode_renders(q, g, intr, {"left": T}, "builtin:rizon4", "builtin:airexo2", {"left": ARM_JOINTS})
    yy, xx = np.mgrid[0:H, 0:W]
    scene = np.stack([(xx * 2) % 256, (yy * 3) % 256, np.full_like(xx, 90)], -1).astype(np.uint8)
    rgb = np.repeat(scene[None], N, 0)
    depth = np.full((N, H, W), 2500, np.uint16)
    robot_mask = np.zeros((N, H, W), bool)
    for i in range(N):
        rr = r.robot(i)
        m = rr.depth_m > 0
        robot_mask[i] = m
        rgb[i][m] = rr.rgb[m]
        depth[i][m] = np.round(rr.depth_m[m] * 1000).astype(np.uint16)
    joints = np.concatenate([q["left"], g["left"][:, None]], 1).astype(np.float32)
    human = np.zeros((N, H, W), bool)
    human[:, 40:60, 10:30] = True
    ds_dir = tmp_path / "dataset"
    (ds_dir / "ground_truth").mkdir(parents=True)
    (ds_dir / "dataset.yaml").write_text(yaml.safe_dump({
        "task": "t", "robot": {"urdf": "builtin:rizon4", "arms": {"left": {"joints": ARM_JOINTS}}},
        "exoskeleton": {"urdf": "builtin:airexo2"}}))
    np.savez(ds_dir / "ground_truth" / "episode_0.npz", joints=joints, robot_rgb=rgb, robot_depth_mm=depth,
             robot_mask=robot_mask, human_mask=human)
    cal = Calibration(arms={"left": ArmCalibration(T_camera_base=T, encoder_zero_rad=np.zeros(7),
                                                   joint_sign=np.ones(7),
                                                   gripper=GripperMapping(encoder_closed_rad=0.0,
                                                                          encoder_open_rad=1.0))},
                      camera=intr)
    ep = WriteEpisode(label="a#0", task="t", rgb=rgb, depth_mm=depth, state=np.zeros((N, 10), np.float32),
                      joints=joints)
    out = tmp_path / "converted"
    write_dataset(out, [ep], repo_id="local/t", fps=10, arms=["left"],
                  airexo_meta=airexo_metadata(intr, cal, ["left"], {"inputs": {}, "config": {},
                                                                    "project_version": "test"}))
    report = tmp_path / "fidelity.json"
    assert main([str(ds_dir), str(out), "--out", str(report)]) == 0
    res = json.loads(report.read_text())
    assert res["frames"] == N
    assert res["depth_median_mm"] == 0 and res["depth_p95_mm"] == 0  # depth is lossless
    assert res["robot_iou"] == 1.0  # recovered from depth + rendering exactly
    assert res["psnr_db"] > 30  # only the colour codec's loss
    assert set(res) >= {"psnr_db", "psnr_region_db", "ssim", "robot_iou", "depth_median_mm", "depth_p95_mm"}
