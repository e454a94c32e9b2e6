"""The raw-recording contract: MCAP topics, message types, joint names, time rules."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

TOPIC_COLOR = "/camera/color/image_raw"
TOPIC_COLOR_COMPRESSED = "/camera/color/image_raw/compressed"
TOPIC_DEPTH = "/camera/aligned_depth_to_color/image_raw"
TOPIC_CAMERA_INFO = "/camera/color/camera_info"
TOPIC_JOINTS = "/exo/joint_states"
TOPIC_EPISODE = "/episode"

TYPE_IMAGE = "sensor_msgs/msg/Image"
TYPE_COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
TYPE_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TYPE_JOINT_STATE = "sensor_msgs/msg/JointState"
TYPE_STRING = "std_msgs/msg/String"

COLOR_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")  # millimetres as uint16; metres as float32
COMPRESSED_FORMATS = ("jpeg", "png")

PAIR_TOLERANCE_NS = 1_000_000
"""Colour and depth frames pair when their stamps differ by at most 1 ms."""

N_ARM_JOINTS = 7


def encoder_joint_names(arm: str) -> list[str]:
    """Names of one arm's entries in ``/exo/joint_states``: ``<arm>_joint1..7`` then ``<arm>_gripper``."""
    return [f"{arm}_joint{i}" for i in range(1, N_ARM_JOINTS + 1)] + [f"{arm}_gripper"]


@dataclass(frozen=True)
class EpisodeSpan:
    """One episode inside a recording: the whole file (no ``/episode`` markers) or a start..stop span.

    ``start_ns`` / ``stop_ns`` are None for a whole-file episode. ``task`` is the text given with
    ``start:<task>``, else None (the dataset's default task applies).
    """

    file: Path
    index_in_file: int
    start_ns: int | None = None
    stop_ns: int | None = None
    task: str | None = None

    @property
    def label(self) -> str:
        return f"{self.file.name}#{self.index_in_file}"
