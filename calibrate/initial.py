"""First stage: T_camera_base from the board capture, encoder zeros from the zero-pose capture."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from calibrate.board import BoardPose, camera_base_from_board, estimate_board_pose
from calibrate.config import BoardSpec, SessionSpec
from calibrate.session import read_color_frames, read_encoders
from calibrate.zeros import ZeroEstimate, encoder_zeros_from_capture
from schemas.calibration import Calibration, CameraIntrinsics
from schemas.errors import InputError

MAX_BOARD_FRAMES = 30
"""Board frames used (the board is static; beyond a few dozen frames only the noise averages further)."""


@dataclass
class InitialResult:
    """The initial calibration and what it was computed from."""

    calibration: Calibration
    board: BoardPose
    zeros: dict[str, ZeroEstimate]
    intrinsics: CameraIntrinsics


def initial_calibration(board: BoardSpec, session: SessionSpec, template: Calibration,
                        arms: list[str]) -> InitialResult:
    """Replace ``template``'s T_camera_base and encoder zeros with the board and zero-pose estimates.

    Joint signs and gripper mappings are mechanical facts and come from ``template`` (the
    dataset's ``calibration.yaml``), as do the intrinsics when it has them (else CameraInfo of
    the board recording).
    """
    images, info = read_color_frames(session.board_mcap, max_frames=MAX_BOARD_FRAMES)
    intr = template.camera or info
    if intr is None:
        raise InputError("no camera intrinsics: calibration.yaml has no camera section and the board recording "
                         "no CameraInfo", file=session.board_mcap)
    pose = estimate_board_pose(images, board, intr.K, intr.D, source=str(session.board_mcap))
    readings = read_encoders(session.zero_pose_mcap, arms)
    arm_cals = dict(template.arms)
    zeros: dict[str, ZeroEstimate] = {}
    for arm in arms:
        if arm not in board.T_base_marker:
            raise InputError(f"no board pose for arm {arm!r}", key=f"calibration_board.T_base_marker.{arm}")
        cal = template.arms[arm]
        zeros[arm] = encoder_zeros_from_capture(readings[arm], cal.joint_sign, session.jig_joints(arm),
                                                source=str(session.zero_pose_mcap))
        arm_cals[arm] = replace(cal, T_camera_base=camera_base_from_board(pose.T_camera_marker,
                                                                          board.T_base_marker[arm]),
                                encoder_zero_rad=zeros[arm].encoder_zero_rad)
    return InitialResult(calibration=Calibration(arms=arm_cals, camera=template.camera or intr), board=pose,
                         zeros=zeros, intrinsics=intr)


def session_available(session: SessionSpec) -> bool:
    """Whether the board and zero-pose recordings exist (else the refinement starts from calibration.yaml)."""
    return Path(session.board_mcap).is_file() and Path(session.zero_pose_mcap).is_file()
