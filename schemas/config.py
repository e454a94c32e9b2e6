"""``dataset.yaml`` and the dataset folder layout (``DatasetPaths``), with pipeline options.

Options the contract gives defaults for (``max_joint_gap_ms``, ``min_episode_s``,
``max_dropped_frac``, keyframe thresholds) may be set as top-level keys of ``dataset.yaml``;
the CLI can override them. Every value is type- and range-checked here; an unknown key is an
error naming the nearest known one (a typo must not go unnoticed). The sections other tools read
(``visual``, ``calibration_board``, ``calibration_session``) and keys starting with ``x-`` / ``x_``
are kept in ``extra``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from schemas.calibration import ARM_NAMES
from schemas.errors import InputError
from schemas.validate import check_keys, describe, mapping, nearest, number, numbers, string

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
        raise InputError(f"expected 'builtin:<name>' or a path to a URDF, got {describe(value)}", file=file, key=key)
    if value.startswith(BUILTIN_PREFIX):
        return value
    path = (file.parent / value).resolve()
    if not path.is_file():
        raise InputError(f"URDF not found: {path}", file=file, key=key)
    return str(path)


TOP_KEYS = ("task", "fps", "robot", "exoskeleton", "sampling", "max_joint_gap_ms", "min_episode_s",
            "max_dropped_frac", "keyframe_thresholds", "visual", "calibration_board", "calibration_session")
"""Every top-level key of ``dataset.yaml``; another is an error (``x-...`` / ``x_...`` keys are kept in
``extra`` for other tools). ``visual`` is checked by ``stages.visual.VisualConfig`` before any work,
``calibration_board`` / ``calibration_session`` by ``calibrate`` (only their types here)."""
PARSED_KEYS = frozenset(TOP_KEYS[:9])  # the ones DatasetConfig has fields for; the rest go to extra
ROBOT_KEYS = ("urdf", "arms")
ARM_KEYS = ("joints", "tcp_link", "tcp_offset_m")
KEYFRAME_KEYS = ("translation_m", "rotation_rad", "gripper_m")


def parse_dataset_config(data: Any, *, file: Path) -> DatasetConfig:
    """Validate a parsed ``dataset.yaml`` mapping; every problem names the file, the key path and what
    was expected (types and ranges; unknown keys with the nearest known one)."""
    if not isinstance(data, dict):
        raise InputError(f"top level must be a mapping, got {describe(data)}", file=file)
    check_keys(data, TOP_KEYS, file=file, allow_extensions=True)
    if "task" not in data:
        raise InputError("missing required key", file=file, key="task")
    task = string(data["task"], file=file, key="task")
    if "robot" not in data:
        raise InputError("missing robot section", file=file, key="robot")
    robot = mapping(data["robot"], file=file, key="robot")
    check_keys(robot, ROBOT_KEYS, file=file, prefix="robot.")
    if "urdf" not in robot:
        raise InputError("missing required key", file=file, key="robot.urdf")
    robot_urdf = _resolve_urdf(robot["urdf"], file=file, key="robot.urdf")
    arms_raw = robot.get("arms")
    if not isinstance(arms_raw, dict) or not arms_raw:
        raise InputError(f"must map arm names (left/right) to joints and tcp_link, got {describe(arms_raw)}",
                         file=file, key="robot.arms")
    arms: dict[str, ArmSpec] = {}
    for name, spec in arms_raw.items():
        key = f"robot.arms.{name}"
        if name not in ARM_NAMES:
            hint = nearest(str(name), ARM_NAMES)
            raise InputError(f"unknown arm {name!r}; expected one of {ARM_NAMES}"
                             + (f" (did you mean {hint!r}?)" if hint else ""), file=file, key=key)
        spec = mapping(spec, file=file, key=key)
        check_keys(spec, ARM_KEYS, file=file, prefix=f"{key}.")
        if "joints" not in spec:
            raise InputError("missing required key", file=file, key=f"{key}.joints")
        joints = spec["joints"]
        if not isinstance(joints, list) or len(joints) != 7 or not all(isinstance(j, str) and j for j in joints):
            raise InputError(f"expected a list of 7 joint names, got {describe(joints)}", file=file,
                             key=f"{key}.joints")
        if len(set(joints)) != 7:
            raise InputError(f"joint names repeat: {joints}", file=file, key=f"{key}.joints")
        tcp_link = string(spec.get("tcp_link", "flange"), file=file, key=f"{key}.tcp_link")
        offset = numbers(spec.get("tcp_offset_m", [0.0, 0.0, 0.0]), (3,), file=file, key=f"{key}.tcp_offset_m")
        arms[name] = ArmSpec(joints=tuple(joints), tcp_link=tcp_link,
                             tcp_offset_m=(float(offset[0]), float(offset[1]), float(offset[2])))
    exo = mapping(data.get("exoskeleton", {"urdf": robot["urdf"]}), file=file, key="exoskeleton")
    check_keys(exo, ("urdf",), file=file, prefix="exoskeleton.")
    if "urdf" not in exo:
        raise InputError("missing required key", file=file, key="exoskeleton.urdf")
    exo_urdf = _resolve_urdf(exo["urdf"], file=file, key="exoskeleton.urdf")
    sampling = data.get("sampling", "none")
    if sampling not in ("none", "keyframes"):
        raise InputError(f"expected 'none' or 'keyframes', got {describe(sampling)}", file=file, key="sampling")
    fps = data.get("fps")
    if fps is not None:
        fps = number(fps, file=file, key="fps", above=0.0, maximum=1000.0)
    kt_raw = mapping(data.get("keyframe_thresholds"), file=file, key="keyframe_thresholds", required=False)
    check_keys(kt_raw, KEYFRAME_KEYS, file=file, prefix="keyframe_thresholds.")
    kt = {k: number(kt_raw[k], file=file, key=f"keyframe_thresholds.{k}", minimum=0.0)
          for k in KEYFRAME_KEYS if k in kt_raw}
    for section in ("visual", "calibration_board", "calibration_session"):
        mapping(data.get(section), file=file, key=section, required=False)
    ordered = {a: arms[a] for a in ARM_NAMES if a in arms}
    return DatasetConfig(
        task=task.strip(),
        robot_urdf=robot_urdf,
        arms=ordered,
        exoskeleton_urdf=exo_urdf,
        fps=fps,
        sampling=sampling,
        max_joint_gap_ms=number(data.get("max_joint_gap_ms", 50.0), file=file, key="max_joint_gap_ms", above=0.0),
        min_episode_s=number(data.get("min_episode_s", 2.0), file=file, key="min_episode_s", minimum=0.0),
        max_dropped_frac=number(data.get("max_dropped_frac", 0.2), file=file, key="max_dropped_frac",
                                minimum=0.0, maximum=1.0),
        keyframes=KeyframeThresholds(**kt),
        extra={k: v for k, v in data.items() if k not in PARSED_KEYS},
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
        for f in files:
            if not f.is_file():  # a folder (or a dangling link) named *.mcap: say so, do not crash on it
                raise InputError("not a file (a recording must be an MCAP file)", file=f)
        return files
