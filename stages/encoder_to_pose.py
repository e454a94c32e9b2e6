"""Operation-space adaptor: robot joints -> TCP poses in the camera frame, and the state/joints vectors.

``T_camera_tcp = T_camera_base @ T_base_tcp(q)`` per arm, ``T_base_tcp`` from the robot URDF with the
arm's ``tcp_offset_m`` (a translation in the ``tcp_link`` frame). Layouts are the contract's
(``schemas.features``): state per arm = TCP xyz (m, camera frame), 6D rotation (first two rows of
R_camera_tcp), gripper width (m); joints per arm = 7 joint angles (rad), gripper width (m).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from kinematics.chain import ArmKinematics, LinkPosesByFrame
from kinematics.mapping import rotation_to_6d
from schemas.calibration import Calibration
from schemas.config import DatasetConfig
from schemas.episode import IngestedEpisode, PoseEpisode
from schemas.errors import InputError
from schemas.features import JOINT_FIELDS, STATE_FIELDS

LIMIT_TOL_RAD = 1e-9  # limits are inclusive; only float noise is forgiven


def state_from_poses(T_camera_tcp: np.ndarray, gripper_width_m: np.ndarray) -> np.ndarray:
    """One arm's state block (N, 10) float64: xyz, rot6d, gripper width."""
    return np.concatenate([T_camera_tcp[:, :3, 3], rotation_to_6d(T_camera_tcp[:, :3, :3]),
                           np.asarray(gripper_width_m, dtype=np.float64).reshape(-1, 1)], axis=1)


def count_limit_violations(q_rad: np.ndarray, lower_rad: np.ndarray, upper_rad: np.ndarray) -> int:
    """Frames where some joint lies outside [lower, upper] (NaN frames are not counted here)."""
    outside = (q_rad < lower_rad - LIMIT_TOL_RAD) | (q_rad > upper_rad + LIMIT_TOL_RAD)
    return int(np.any(outside, axis=1).sum())


def encoder_to_pose(ep: IngestedEpisode, config: DatasetConfig, calibration: Calibration,
                    arms: dict[str, ArmKinematics], link_arms: Mapping[str, ArmKinematics] | None = None,
                    exo_arms: Mapping[str, ArmKinematics] | None = None, links_by_frame: bool = False
                    ) -> PoseEpisode:
    """TCP poses (camera frame), ``observation.state`` and ``observation.joints`` for every frame of ``ep``.

    Given ``link_arms`` (the robot's kinematics; ``link_poses`` does not depend on the TCP, so ``arms``
    serves), also every robot link's pose, and given ``exo_arms`` too (the exoskeleton's, when its URDF
    is not the robot's) every exoskeleton link's, posed by the same joints: what the visual stage renders.
    ``links_by_frame``: those as :class:`~kinematics.chain.LinkPosesByFrame` per arm (each frame's poses
    computed when the renderer asks: memory flat in episode length) instead of (N, 4, 4) arrays.
    """
    n = ep.n_frames
    T_camera_tcp: dict[str, np.ndarray] = {}
    robot_links: dict[str, Any] | None = {} if link_arms is not None else None
    exo_links: dict[str, Any] | None = {} if robot_links is not None and exo_arms else None
    state_blocks, joint_blocks = [], []
    violations: dict[str, int] = {}
    for arm in config.arm_names:
        if arm not in calibration.arms:
            raise InputError(f"no calibration for arm {arm!r} (dataset.yaml lists it)", key=f"arms.{arm}")
        if arm not in arms:
            raise InputError(f"no kinematics for arm {arm!r}", key=f"robot.arms.{arm}")
        if arm not in ep.joints_rad or arm not in ep.gripper_width_m:
            raise InputError(f"episode has no joint readings for arm {arm!r}", file=ep.source_file)
        q = np.asarray(ep.joints_rad[arm], dtype=np.float64)
        width = np.asarray(ep.gripper_width_m[arm], dtype=np.float64)
        if q.shape != (n, len(arms[arm].joint_names)) or width.shape != (n,):
            raise ValueError(f"{ep.label}: arm {arm}: joints {q.shape} / gripper {width.shape} do not match "
                             f"{n} frames")
        T = calibration.arms[arm].T_camera_base @ arms[arm].tcp_pose(q)
        T_camera_tcp[arm] = T
        state_blocks.append(state_from_poses(T, width))
        joint_blocks.append(np.concatenate([q, width[:, None]], axis=1))
        violations[arm] = count_limit_violations(q, arms[arm].joint_lower_rad, arms[arm].joint_upper_rad)
        if robot_links is not None and link_arms is not None:
            robot_links[arm] = (LinkPosesByFrame(link_arms[arm], q, width) if links_by_frame
                                else link_arms[arm].link_poses(q, width))
        if exo_links is not None and exo_arms is not None:
            exo_links[arm] = (LinkPosesByFrame(exo_arms[arm], q, width) if links_by_frame
                              else exo_arms[arm].link_poses(q, width))
    n_arms = len(config.arm_names)
    state = np.concatenate(state_blocks, axis=1) if state_blocks else np.zeros((n, 0))
    joints = np.concatenate(joint_blocks, axis=1) if joint_blocks else np.zeros((n, 0))
    assert state.shape[1] == len(STATE_FIELDS) * n_arms and joints.shape[1] == len(JOINT_FIELDS) * n_arms
    return PoseEpisode(T_camera_tcp=T_camera_tcp, state=state.astype(np.float32), joints=joints.astype(np.float32),
                       joint_limit_violations=violations, robot_link_poses=robot_links, exo_link_poses=exo_links)
