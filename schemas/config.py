"""``dataset.yaml`` and the dataset folder layout (``DatasetPaths``), with pipeline options.

Options the contract gives defaults for (``max_joint_gap_ms``, ``min_episode_s``,
``max_dropped_frac``, keyframe thresholds) may be set as top-level keys of ``dataset.yaml``;
the CLI can override them. Unknown keys are kept in ``extra`` so other tools may add their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from schemas.calibration import ARM_NAMES
from schemas.errors import InputError

BUILTIN_PREFIX = "builtin:"
SamplingMode = Literal["none", "keyframes"]


@dataclass(frozen=True)
class ArmSpec:
    """Which URDF joints an arm drives (in encoder order) and where its tool centre point is."""

    joints: tuple[str, ...]
    tcp_link: str = "flange"
    tcp_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # translation in the tcp_link frame


@dataclass(frozen=True)
class KeyframeThresholds:
    """RISE-2 keyframe rule (paper Appendix B): keep a frame when any arm moved more than these."""

    translation_m: float = 0.005
    rotation_rad: float = math.pi / 24
    gripper_m: float = 0.005


@dataclass(frozen=True)
class DatasetConfig:
    """Parsed ``dataset.yaml``. ``robot_urdf`` / ``exoskeleton_urdf`` are ``builtin:<name>`` or absolute paths."""

    task: str
    robot_urdf: str
    arms: dict[str, ArmSpec]
    exoskeleton_urdf: str
    fps: float | None = None
    sampling: SamplingMode = "none"
    max_joint_gap_ms: float = 50.0
    min_episode_s: float = 2.0
    max_dropped_frac: float = 0.2
    keyframes: KeyframeThresholds = field(default_factory=KeyframeThresholds)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def arm_names(self) -> list[str]:
        """Arms in output order (left first)."""
        return [a for a in ARM_NAMES if a in self.arms]

    @property
    def robot_type(self) -> str:
        """LeRobot's ``robot_type``: ``rizon4`` for ``builtin:rizon4``, else the URDF's file stem."""
        return robot_type_of(self.robot_urdf)


def robot_type_of(robot_urdf: str) -> str:
    """``robot_type`` for a ``robot.urdf`` spec (shared by converted and teleop datasets so they compare)."""
    return robot_urdf[len(BUILTIN_PREFIX):] if robot_urdf.startswith(BUILTIN_PREFIX) else Path(robot_urdf).stem


def _resolve_urdf(value: Any, *, file: Path, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise InputError("expected 'builtin:<name>' or a path to a URDF", file=file, key=key)
    if value.startswith(BUILTIN_PREFIX):
        return value
    path = (file.parent / value).resolve()
    if not path.is_file():
        raise InputError(f"URDF not found: {path}", file=file, key=key)
    return str(path)


def parse_dataset_config(data: Any, *, file: Path) -> DatasetConfig:
    """Validate a parsed ``dataset.yaml`` mapping; every problem names the file and key."""
    if not isinstance(data, dict):
        raise InputError("top level must be a mapping", file=file)
    known = {"task", "fps", "robot", "exoskeleton", "sampling", "max_joint_gap_ms", "min_episode_s",
             "max_dropped_frac", "keyframe_thresholds"}
    task = data.get("task")
    if not isinstance(task, str) or not task.strip():
        raise InputError("missing or empty task text", file=file, key="task")
    robot = data.get("robot")
    if not isinstance(robot, dict):
        raise InputError("missing robot section", file=file, key="robot")
    if "urdf" not in robot:
        raise InputError("missing required key", file=file, key="robot.urdf")
    robot_urdf = _resolve_urdf(robot["urdf"], file=file, key="robot.urdf")
    arms_raw = robot.get("arms")
    if not isinstance(arms_raw, dict) or not arms_raw:
        raise InputError("must map arm names (left/right) to joints and tcp_link", file=file, key="robot.arms")
    arms: dict[str, ArmSpec] = {}
    for name, spec in arms_raw.items():
        key = f"robot.arms.{name}"
        if name not in ARM_NAMES:
            raise InputError(f"unknown arm {name!r}; expected one of {ARM_NAMES}", file=file, key=key)
        if not isinstance(spec, dict) or "joints" not in spec:
            raise InputError("missing required key", file=file, key=f"{key}.joints")
        joints = spec["joints"]
        if not isinstance(joints, list) or len(joints) != 7 or not all(isinstance(j, str) for j in joints):
            raise InputError("expected a list of 7 joint names", file=file, key=f"{key}.joints")
        offset = np.asarray(spec.get("tcp_offset_m", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(-1)
        if offset.shape != (3,):
            raise InputError(f"expected 3 numbers, got {offset.shape[0]}", file=file, key=f"{key}.tcp_offset_m")
        arms[name] = ArmSpec(joints=tuple(joints), tcp_link=str(spec.get("tcp_link", "flange")),
                             tcp_offset_m=(float(offset[0]), float(offset[1]), float(offset[2])))
    exo = data.get("exoskeleton", {"urdf": robot["urdf"]})
    if not isinstance(exo, dict) or "urdf" not in exo:
        raise InputError("missing required key", file=file, key="exoskeleton.urdf")
    exo_urdf = _resolve_urdf(exo["urdf"], file=file, key="exoskeleton.urdf")
    sampling = data.get("sampling", "none")
    if sampling not in ("none", "keyframes"):
        raise InputError(f"expected 'none' or 'keyframes', got {sampling!r}", file=file, key="sampling")
    fps = data.get("fps")
    if fps is not None and (not isinstance(fps, (int, float)) or fps <= 0):
        raise InputError(f"expected a positive number, got {fps!r}", file=file, key="fps")
    kt_raw = data.get("keyframe_thresholds") or {}
    keyframes = KeyframeThresholds(
        translation_m=float(kt_raw.get("translation_m", KeyframeThresholds.translation_m)),
        rotation_rad=float(kt_raw.get("rotation_rad", KeyframeThresholds.rotation_rad)),
        gripper_m=float(kt_raw.get("gripper_m", KeyframeThresholds.gripper_m)),
    )
    ordered = {a: arms[a] for a in ARM_NAMES if a in arms}
    return DatasetConfig(
        task=task.strip(),
        robot_urdf=robot_urdf,
        arms=ordered,
        exoskeleton_urdf=exo_urdf,
        fps=float(fps) if fps is not None else None,
        sampling=sampling,
        max_joint_gap_ms=float(data.get("max_joint_gap_ms", 50.0)),
        min_episode_s=float(data.get("min_episode_s", 2.0)),
        max_dropped_frac=float(data.get("max_dropped_frac", 0.2)),
        keyframes=keyframes,
        extra={k: v for k, v in data.items() if k not in known},
    )


def load_dataset_config(path: str | Path) -> DatasetConfig:
    """Read and validate ``dataset.yaml``."""
    path = Path(path)
    if not path.is_file():
        raise InputError("dataset.yaml not found", file=path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML: {exc}".replace("\n", " "), file=path) from None
    return parse_dataset_config(data, file=path)


@dataclass(frozen=True)
class DatasetPaths:
    """Every input path of a dataset folder (the ``DATASET=`` of ``make adapt``), in one place."""

    root: Path

    @property
    def dataset_yaml(self) -> Path:
        return self.root / "dataset.yaml"

    @property
    def calibration_yaml(self) -> Path:
        return self.root / "calibration.yaml"

    @property
    def recordings_dir(self) -> Path:
        return self.root / "recordings"

    @property
    def reference_mcap(self) -> Path | None:
        path = self.root / "reference.mcap"
        return path if path.is_file() else None

    @property
    def ground_truth_dir(self) -> Path:
        return self.root / "ground_truth"

    def recordings(self) -> list[Path]:
        """Episode recordings in file-name order; an InputError if there are none."""
        if not self.recordings_dir.is_dir():
            raise InputError("missing recordings/ folder", file=self.recordings_dir)
        files = sorted(self.recordings_dir.glob("*.mcap"))
        if not files:
            raise InputError("no *.mcap files", file=self.recordings_dir)
        return files
