"""``calibration.yaml``: camera intrinsics and, per arm, T_camera_base, encoder zeros, signs, gripper.

Frame convention: ``T_camera_base`` maps points expressed in the arm's base frame (the URDF root
link) into the camera frame (OpenCV: x right, y down, z forward), i.e. ``p_camera = T @ p_base``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from schemas.errors import InputError
from schemas.validate import check_keys, describe, mapping, nearest, number, numbers

ARM_NAMES: tuple[str, ...] = ("left", "right")
"""Arms in output order: left first."""

RIGIDITY_TOL = 1e-4
"""Max deviation of R^T R from identity (and of det R from 1) accepted for a rigid transform."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the colour camera (depth is registered to it)."""

    width: int
    height: int
    K: np.ndarray  # (3, 3) float64
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))  # plumb_bob distortion

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def to_dict(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height, "K": self.K.tolist(), "D": self.D.tolist()}

    def scaled(self, scale: float) -> CameraIntrinsics:
        """The same camera with the image resized by ``scale`` (pixel centres kept consistent).

        A pixel centre u at full resolution is at ``scale * (u + 0.5) - 0.5`` in the resized image;
        distortion is a function of normalised coordinates, so ``D`` is unchanged.
        """
        if scale == 1.0:
            return self
        K = np.asarray(self.K, dtype=np.float64).copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[0, 2] = scale * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = scale * (K[1, 2] + 0.5) - 0.5
        return CameraIntrinsics(width=round(self.width * scale), height=round(self.height * scale), K=K,
                                D=np.asarray(self.D, dtype=np.float64).copy())


@dataclass(frozen=True)
class GripperMapping:
    """Linear map from the gripper encoder reading to the opening width, clipped to the range."""

    encoder_closed_rad: float
    encoder_open_rad: float
    width_closed_m: float = 0.0
    width_open_m: float = 0.1

    def width_m(self, encoder_rad: np.ndarray) -> np.ndarray:
        """Gripper width (m) for encoder readings (rad); clipped between closed and open widths."""
        span = self.encoder_open_rad - self.encoder_closed_rad
        frac = (np.asarray(encoder_rad, dtype=np.float64) - self.encoder_closed_rad) / span
        width = self.width_closed_m + np.clip(frac, 0.0, 1.0) * (self.width_open_m - self.width_closed_m)
        return width

    def to_dict(self) -> dict[str, float]:
        return {
            "encoder_closed_rad": self.encoder_closed_rad,
            "encoder_open_rad": self.encoder_open_rad,
            "width_closed_m": self.width_closed_m,
            "width_open_m": self.width_open_m,
        }


@dataclass(frozen=True)
class ArmCalibration:
    """One arm's calibration. Robot joint i = joint_sign[i] * (encoder[i] - encoder_zero_rad[i])."""

    T_camera_base: np.ndarray  # (4, 4) float64, base frame -> camera frame
    encoder_zero_rad: np.ndarray  # (7,)
    joint_sign: np.ndarray  # (7,) of +1 / -1
    gripper: GripperMapping

    def to_dict(self) -> dict[str, Any]:
        return {
            "T_camera_base": self.T_camera_base.tolist(),
            "encoder_zero_rad": self.encoder_zero_rad.tolist(),
            "joint_sign": [int(s) for s in self.joint_sign],
            "gripper": self.gripper.to_dict(),
        }


@dataclass(frozen=True)
class Calibration:
    """The whole ``calibration.yaml``. ``camera`` is None when CameraInfo must supply intrinsics."""

    arms: dict[str, ArmCalibration]
    camera: CameraIntrinsics | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.camera is not None:
            cam = self.camera.to_dict()
            if not np.any(self.camera.D):
                cam.pop("D")
            out["camera"] = cam
        out["arms"] = {name: arm.to_dict() for name, arm in self.arms.items()}
        return out


def check_rigid(T: np.ndarray, *, file: str | Path | None, key: str) -> None:
    """Raise InputError unless T is a 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    if T.shape != (4, 4):
        raise InputError(f"expected a 4x4 matrix, got shape {T.shape}", file=file, key=key)
    if not np.all(np.isfinite(T)):
        raise InputError("matrix has NaN or infinite entries", file=file, key=key)
    R = T[:3, :3]
    ortho_err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho_err > RIGIDITY_TOL or abs(det - 1.0) > RIGIDITY_TOL:
        raise InputError(
            f"not a rigid transform (|R^T R - I|max={ortho_err:.2e}, det R={det:.6f})", file=file, key=key
        )
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
        raise InputError(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}", file=file, key=key)


def _matrix(value: Any, shape: tuple[int, ...], *, file: Path, key: str) -> np.ndarray:
    return numbers(value, shape, file=file, key=key)


def _require(mapping: Any, name: str, *, file: Path, key: str) -> Any:
    if not isinstance(mapping, dict):
        raise InputError(f"expected a mapping, got {describe(mapping)}", file=file, key=key or None)
    if name not in mapping:
        raise InputError("missing required key", file=file, key=f"{key}.{name}" if key else name)
    return mapping[name]


TOP_KEYS = ("camera", "arms")
CAMERA_KEYS = ("width", "height", "K", "D")
ARM_KEYS = ("T_camera_base", "encoder_zero_rad", "joint_sign", "gripper")
GRIPPER_KEYS = ("encoder_closed_rad", "encoder_open_rad", "width_closed_m", "width_open_m")
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
"""OpenCV's distortion vector lengths (plumb_bob is 5)."""


def _camera(cam: Any, *, file: Path) -> CameraIntrinsics:
    cam = mapping(cam, file=file, key="camera")
    check_keys(cam, CAMERA_KEYS, file=file, prefix="camera.")
    width = int(number(_require(cam, "width", file=file, key="camera"), file=file, key="camera.width",
                       integer=True, minimum=1, maximum=100_000))
    height = int(number(_require(cam, "height", file=file, key="camera"), file=file, key="camera.height",
                        integer=True, minimum=1, maximum=100_000))
    K = _matrix(_require(cam, "K", file=file, key="camera"), (3, 3), file=file, key="camera.K")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}", file=file,
                         key="camera.K")
    if np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-9 or K[1, 0] != 0.0:
        raise InputError(f"expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}", file=file,
                         key="camera.K")
    if not (0.0 < K[0, 2] < width and 0.0 < K[1, 2] < height):
        raise InputError(f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the {width}x{height} image",
                         file=file, key="camera.K")
    D = np.zeros(5)
    if cam.get("D") is not None:
        raw = cam["D"]
        n = len(raw) if isinstance(raw, (list, tuple)) else 0
        if n not in DISTORTION_LENGTHS:
            raise InputError(f"expected a list of {', '.join(map(str, DISTORTION_LENGTHS))} numbers, got "
                             f"{describe(raw)}", file=file, key="camera.D")
        D = numbers(raw, (n,), file=file, key="camera.D")
    return CameraIntrinsics(width=width, height=height, K=K, D=D)


def _gripper(g: Any, *, file: Path, key: str) -> GripperMapping:
    g = mapping(g, file=file, key=key)
    check_keys(g, GRIPPER_KEYS, file=file, prefix=f"{key}.")
    closed = number(_require(g, "encoder_closed_rad", file=file, key=key), file=file,
                    key=f"{key}.encoder_closed_rad")
    opened = number(_require(g, "encoder_open_rad", file=file, key=key), file=file, key=f"{key}.encoder_open_rad")
    if closed == opened:
        raise InputError("encoder_closed_rad equals encoder_open_rad", file=file, key=key)
    width_closed = number(g.get("width_closed_m", 0.0), file=file, key=f"{key}.width_closed_m", minimum=0.0,
                          maximum=1.0)
    width_open = number(g.get("width_open_m", 0.1), file=file, key=f"{key}.width_open_m", minimum=0.0, maximum=1.0)
    return GripperMapping(encoder_closed_rad=closed, encoder_open_rad=opened, width_closed_m=width_closed,
                          width_open_m=width_open)


def parse_calibration(data: Any, *, file: Path, n_joints: int = 7) -> Calibration:
    """Validate a parsed ``calibration.yaml`` mapping; every problem names the file, the key path and what
    was expected (types and ranges; unknown keys with the nearest known one)."""
    if not isinstance(data, dict):
        raise InputError(f"top level must be a mapping, got {describe(data)}", file=file)
    check_keys(data, TOP_KEYS, file=file, allow_extensions=True)
    camera = _camera(data["camera"], file=file) if data.get("camera") is not None else None
    arms_raw = _require(data, "arms", file=file, key="")
    if not isinstance(arms_raw, dict) or not arms_raw:
        raise InputError(f"must map arm names (left/right) to their calibration, got {describe(arms_raw)}",
                         file=file, key="arms")
    arms: dict[str, ArmCalibration] = {}
    for name, arm in arms_raw.items():
        if name not in ARM_NAMES:
            hint = nearest(str(name), ARM_NAMES)
            raise InputError(f"unknown arm {name!r}; expected one of {ARM_NAMES}"
                             + (f" (did you mean {hint!r}?)" if hint else ""), file=file, key=f"arms.{name}")
        base = f"arms.{name}"
        arm = mapping(arm, file=file, key=base)
        check_keys(arm, ARM_KEYS, file=file, prefix=f"{base}.")
        T = _matrix(_require(arm, "T_camera_base", file=file, key=base), (4, 4), file=file, key=f"{base}.T_camera_base")
        check_rigid(T, file=file, key=f"{base}.T_camera_base")
        zero = _matrix(_require(arm, "encoder_zero_rad", file=file, key=base), (n_joints,), file=file,
                       key=f"{base}.encoder_zero_rad")
        sign = _matrix(_require(arm, "joint_sign", file=file, key=base), (n_joints,), file=file,
                       key=f"{base}.joint_sign")
        if not np.all(np.isin(sign, (-1.0, 1.0))):
            raise InputError(f"entries must be +1 or -1, got {sign.tolist()}", file=file, key=f"{base}.joint_sign")
        gripper = _gripper(_require(arm, "gripper", file=file, key=base), file=file, key=f"{base}.gripper")
        arms[name] = ArmCalibration(T_camera_base=T, encoder_zero_rad=zero, joint_sign=sign, gripper=gripper)
    ordered = {name: arms[name] for name in ARM_NAMES if name in arms}
    return Calibration(arms=ordered, camera=camera)


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate ``calibration.yaml``."""
    path = Path(path)
    if not path.is_file():
        raise InputError("calibration file not found", file=path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML: {exc}".replace("\n", " "), file=path) from None
    return parse_calibration(data, file=path)


def save_calibration(calibration: Calibration, path: str | Path) -> None:
    """Write ``calibration.yaml`` in the contract's format."""
    Path(path).write_text(yaml.safe_dump(calibration.to_dict(), sort_keys=False, default_flow_style=None))
