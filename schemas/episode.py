"""Typed per-episode data that flows between stages: recording -> episode arrays -> stage outputs.

Each stage takes some of these and returns one. Arrays may be ``np.memmap`` views of the
pipeline's cache (the pipeline saves every ndarray field as ``.npy`` and everything else as JSON),
so stages must treat inputs as read-only and return new arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from schemas.calibration import CameraIntrinsics


class FrameAllocator(Protocol):
    """Where a stage puts its big frame arrays: ``allocate(shape, dtype)`` returns a zero-filled, writable
    array (the pipeline's are memory maps of ``.npy`` files its stage cache adopts without a copy), and
    ``release(arr)`` says the part written so far is done, so its pages need not stay resident.

    Stages take one as an optional argument; None means plain arrays in RAM (library callers).
    """

    def __call__(self, shape: tuple[int, ...], dtype: Any) -> np.ndarray: ...

    def release(self, arr: np.ndarray) -> None: ...


@dataclass
class IngestedEpisode:
    """Output of ``stages.ingest``: paired RGB-D frames with robot joints interpolated at colour stamps.

    Only kept frames are present (N of them). Joint angles are already mapped to robot joints
    (sign, zero, wrap-around) and linearly interpolated at each colour stamp.
    """

    label: str  # "<file name>#<index in file>"
    source_file: str
    task: str
    intrinsics: CameraIntrinsics
    stamps_ns: np.ndarray  # (N,) int64, colour header stamps
    source_frame_index: np.ndarray  # (N,) int64, index of the colour message in its file (for errors/QA)
    rgb: np.ndarray  # (N, H, W, 3) uint8
    depth_mm: np.ndarray  # (N, H, W) uint16, 0 = no reading
    joints_rad: dict[str, np.ndarray]  # arm -> (N, 7) robot joint angles
    gripper_width_m: dict[str, np.ndarray]  # arm -> (N,)
    frames_in: int  # colour frames inside the episode span, before drops
    drops: dict[str, int] = field(default_factory=dict)  # reason -> count
    encoder_stats: dict[str, Any] = field(default_factory=dict)  # for filtering: frozen/NaN checks

    @property
    def n_frames(self) -> int:
        return int(self.stamps_ns.shape[0])


@dataclass
class PoseEpisode:
    """Output of ``stages.encoder_to_pose`` (operation-space adaptor), all in the camera frame.

    ``state`` and ``joints`` are the contract's ``observation.state`` / ``observation.joints``
    layouts (per arm, left first): state = TCP xyz (m), rotation 6D (``R[:2, :].reshape(6)``),
    gripper width (m); joints = 7 joint angles (rad), gripper width (m).

    ``robot_link_poses`` / ``exo_link_poses`` (arm -> link -> (N, 4, 4) ``T_base_link``, float64) are what
    the visual stage renders from; present only when the pipeline adapts the images, and ``exo_link_poses``
    only when the exoskeleton's URDF is not the robot's (else the robot's serve both). With
    ``encoder_to_pose(..., links_by_frame=True)`` (the pipeline's visual adapter) each arm's value is a
    ``kinematics.chain.LinkPosesByFrame`` instead (``.at(i)`` -> link -> (4, 4)), computed per frame.
    """

    T_camera_tcp: dict[str, np.ndarray]  # arm -> (N, 4, 4)
    state: np.ndarray  # (N, 10 * arms) float32
    joints: np.ndarray  # (N, 8 * arms) float32
    joint_limit_violations: dict[str, int] = field(default_factory=dict)  # arm -> frames outside limits
    robot_link_poses: dict[str, Any] | None = None  # arm -> link -> (N, 4, 4), or arm -> LinkPosesByFrame
    exo_link_poses: dict[str, Any] | None = None  # as robot_link_poses


@dataclass
class VisualEpisode:
    """Output of the visual stages: the adapted (pseudo-robot) RGB-D frames, same N as the input."""

    rgb: np.ndarray  # (N, H, W, 3) uint8
    depth_mm: np.ndarray  # (N, H, W) uint16, 0 = invalid
    human_mask: np.ndarray | None = None  # (N, H, W) bool, human + exoskeleton region (QA, fidelity)
    robot_mask: np.ndarray | None = None  # (N, H, W) bool, visible robot pixels after the z-test
    camera_model: dict[str, Any] | None = None  # stages.camera_match.CameraModel.to_dict() (run report)
    uncertain_mask: np.ndarray | None = None  # (N, H, W) bool, kept foreground the masks were unsure of (QA)


@dataclass
class FilterVerdict:
    """Output of ``stages.filter``: keep or reject the episode, and which frames to keep."""

    keep: bool
    reasons: list[str]  # why rejected (empty when kept)
    frame_keep: np.ndarray  # (N,) bool; all True for sampling "none", keyframe mask for "keyframes"
