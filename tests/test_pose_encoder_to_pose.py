"""encoder_to_pose: TCP in the camera frame, the contract's state/joints layouts, joint-limit counts."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from schemas.calibration import ArmCalibration, Calibration, CameraIntrinsics, GripperMapping
from schemas.config import ArmSpec, DatasetConfig
from schemas.episode import IngestedEpisode
from stages.encoder_to_pose import encoder_to_pose

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
# Rizon 4 flange at q = 0, derived by hand from the URDF origins (see test_kinematics_fk).
T_BASE_FLANGE_ZERO = np.array([[0, 0, 1, 0.136], [0, 1, 0, -0.11], [-1, 0, 0, 1.255], [0, 0, 0, 1.0]])


def rigid(seed: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = np.random.default_rng(seed).uniform(-1, 1, 3)
    return T


def rz(a: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def make_episode(joints: dict[str, np.ndarray], widths: dict[str, np.ndarray]) -> IngestedEpisode:
    n = next(iter(joints.values())).shape[0]
    return IngestedEpisode(
        label="test.mcap#0", source_file="test.mcap", task="t",
        intrinsics=CameraIntrinsics(width=4, height=2, K=np.array([[2.0, 0, 2], [0, 2.0, 1], [0, 0, 1]])),
        stamps_ns=np.arange(n, dtype=np.int64) * 100_000_000, source_frame_index=np.arange(n, dtype=np.int64),
        rgb=np.zeros((n, 2, 4, 3), np.uint8), depth_mm=np.zeros((n, 2, 4), np.uint16),
        joints_rad=joints, gripper_width_m=widths, frames_in=n)


def test_two_arms_camera_frame_and_layout() -> None:
    n = 6
    offset = (0.0, 0.0, 0.13)
    urdf = resolve_urdf("builtin:rizon4")
    config = DatasetConfig(task="t", robot_urdf="builtin:rizon4", exoskeleton_urdf="builtin:airexo2",
                           arms={a: ArmSpec(joints=ARM_JOINTS, tcp_offset_m=offset) for a in ("left", "right")})
    T_cam_base = {"left": rigid(1), "right": rigid(2)}
    calib = Calibration(arms={a: ArmCalibration(T_camera_base=T_cam_base[a], encoder_zero_rad=np.zeros(7),
                                                joint_sign=np.ones(7), gripper=GripperMapping(0.0, 1.0))
                              for a in ("left", "right")})
    arms = {a: ArmKinematics(urdf, ARM_JOINTS, tcp_offset_m=offset) for a in ("left", "right")}
    rng = np.random.default_rng(0)
    angle = {a: rng.uniform(-2.5, 2.5, n) for a in ("left", "right")}
    joints = {a: np.zeros((n, 7)) for a in ("left", "right")}
    for a in joints:
        joints[a][:, 0] = angle[a]  # joint1 only: the flange turns rigidly about the base z axis
    joints["right"][[1, 4], 1] = 2.5  # joint2 beyond its 2.2689 limit in two frames
    widths = {"left": np.linspace(0, 0.1, n), "right": np.full(n, 0.02)}
    pose = encoder_to_pose(make_episode(joints, widths), config, calib, arms)

    assert pose.state.shape == (n, 20) and pose.state.dtype == np.float32
    assert pose.joints.shape == (n, 16) and pose.joints.dtype == np.float32
    assert pose.joint_limit_violations == {"left": 0, "right": 2}
    T_tcp = np.eye(4)
    T_tcp[:3, 3] = offset
    for k in range(n):
        expected = T_cam_base["left"] @ rz(angle["left"][k]) @ T_BASE_FLANGE_ZERO @ T_tcp
        np.testing.assert_allclose(pose.T_camera_tcp["left"][k], expected, atol=1e-12)
        s = pose.state[k, :10]
        np.testing.assert_allclose(s[:3], expected[:3, 3], atol=1e-6)
        np.testing.assert_allclose(s[3:6], expected[0, :3], atol=1e-6)  # first row of R_camera_tcp
        np.testing.assert_allclose(s[6:9], expected[1, :3], atol=1e-6)  # second row
        assert s[9] == np.float32(widths["left"][k])
    np.testing.assert_allclose(pose.joints[:, :7], joints["left"], atol=1e-6)
    np.testing.assert_allclose(pose.joints[:, 7], widths["left"], atol=1e-7)
    np.testing.assert_allclose(pose.joints[:, 8:15], joints["right"], atol=1e-6)
    np.testing.assert_allclose(pose.state[:, 19], widths["right"], atol=1e-7)
    # The right arm's block uses the right arm's own T_camera_base.
    k = 0
    expected_right = T_cam_base["right"] @ rz(angle["right"][k]) @ T_BASE_FLANGE_ZERO @ T_tcp
    np.testing.assert_allclose(pose.state[k, 10:13], expected_right[:3, 3], atol=1e-6)
