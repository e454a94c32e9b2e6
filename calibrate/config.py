"""The calibration sections of ``dataset.yaml``: the marker board and where the session recordings are.

``calibration_board`` describes the ArUco board screwed to the exoskeleton base (the paper's
``T^base_marker``); ``calibration_session`` names the three recordings of a calibration session.
Both are optional top-level keys, so ``schemas.config`` keeps them in ``DatasetConfig.extra``::

    calibration_board:
      type: grid                 # grid (cv2.aruco.GridBoard) or charuco (cv2.aruco.CharucoBoard)
      dictionary: DICT_5X5_100   # any cv2.aruco.DICT_* name
      grid: [4, 3]               # grid: markers along x and y; charuco: squares along x and y
      marker_length_m: 0.05      # side of one marker
      separation_m: 0.01         # grid only: gap between markers
      square_length_m: 0.04      # charuco only: side of one chessboard square
      T_base_marker:             # per arm: maps points in the board frame into the arm's base frame
        left:  [[...4x4...]]
        right: [[...4x4...]]
    calibration_session:         # all optional; paths relative to dataset.yaml
      board: calibration/board.mcap          # colour frames of the board (camera and base static)
      zero_pose: calibration/zero_pose.mcap  # encoders while the arms sit in the zero-pose jig
      play: calibration/play.mcap            # RGB-D + encoders of a "play" motion
      masks: calibration/masks               # <colour stamp ns>.png per play frame (see calibrate.session)
      zero_pose_joints_rad: {left: [0, 0, 0, 0, 0, 0, 0]}   # robot joints the jig holds (default zeros)

The board frame is OpenCV's board frame: origin at the board's top-left outer corner (first
marker's corner for a grid board, the chessboard's outer corner for ChArUco), x along the first
row, y down the columns, z into the board (away from a viewer who reads the markers).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from schemas.calibration import ARM_NAMES, check_rigid
from schemas.errors import InputError

BoardType = Literal["grid", "charuco"]

DEFAULT_BOARD_MCAP = "calibration/board.mcap"
DEFAULT_ZERO_POSE_MCAP = "calibration/zero_pose.mcap"
DEFAULT_PLAY_MCAP = "calibration/play.mcap"
DEFAULT_MASKS_DIR = "calibration/masks"


@dataclass(frozen=True)
class BoardSpec:
    """An ArUco grid or ChArUco board and where it sits on each arm's base."""

    type: BoardType
    dictionary: str
    grid: tuple[int, int]
    marker_length_m: float
    separation_m: float = 0.0  # grid boards
    square_length_m: float = 0.0  # ChArUco boards
    T_base_marker: dict[str, np.ndarray] = field(default_factory=dict)  # arm -> (4, 4)

    @property
    def size_m(self) -> tuple[float, float]:
        """Board extent (width along x, height along y) in metres, outer corners."""
        nx, ny = self.grid
        if self.type == "grid":
            return (nx * self.marker_length_m + (nx - 1) * self.separation_m,
                    ny * self.marker_length_m + (ny - 1) * self.separation_m)
        return nx * self.square_length_m, ny * self.square_length_m

    def dictionary_obj(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.type, "dictionary": self.dictionary, "grid": list(self.grid),
                               "marker_length_m": self.marker_length_m}
        if self.type == "grid":
            out["separation_m"] = self.separation_m
        else:
            out["square_length_m"] = self.square_length_m
        out["T_base_marker"] = {arm: T.tolist() for arm, T in self.T_base_marker.items()}
        return out


@dataclass(frozen=True)
class SessionSpec:
    """Paths of a calibration session's recordings (absolute) and the pose the zero jig holds."""

    board_mcap: Path
    zero_pose_mcap: Path
    play_mcap: Path
    masks_dir: Path
    zero_pose_joints_rad: dict[str, np.ndarray] = field(default_factory=dict)  # arm -> (7,)

    def jig_joints(self, arm: str) -> np.ndarray:
        """Robot joint angles held by the zero-pose jig for ``arm`` (zeros unless configured)."""
        return self.zero_pose_joints_rad.get(arm, np.zeros(7))


def _positive(value: Any, *, file: Path, key: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
        raise InputError(f"expected a positive number, got {value!r}", file=file, key=key)
    return float(value)


def parse_board_spec(data: Any, *, file: Path) -> BoardSpec:
    """Validate the ``calibration_board`` mapping; errors name the file and key."""
    key = "calibration_board"
    if not isinstance(data, dict):
        raise InputError("must be a mapping", file=file, key=key)
    btype = data.get("type", "grid")
    if btype not in ("grid", "charuco"):
        raise InputError(f"expected 'grid' or 'charuco', got {btype!r}", file=file, key=f"{key}.type")
    dictionary = data.get("dictionary")
    if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        raise InputError(f"unknown ArUco dictionary {dictionary!r} (expected a cv2.aruco.DICT_* name)",
                         file=file, key=f"{key}.dictionary")
    grid = data.get("grid")
    if (not isinstance(grid, (list, tuple)) or len(grid) != 2
            or not all(isinstance(g, int) and not isinstance(g, bool) and g >= 1 for g in grid)):
        raise InputError(f"expected two positive integers, got {grid!r}", file=file, key=f"{key}.grid")
    marker = _positive(data.get("marker_length_m"), file=file, key=f"{key}.marker_length_m")
    separation = 0.0
    square = 0.0
    if btype == "grid":
        separation = _positive(data.get("separation_m"), file=file, key=f"{key}.separation_m")
    else:
        square = _positive(data.get("square_length_m"), file=file, key=f"{key}.square_length_m")
        if marker >= square:
            raise InputError("marker_length_m must be smaller than square_length_m", file=file,
                             key=f"{key}.marker_length_m")
        if min(grid) < 2:
            raise InputError("a ChArUco board needs at least 2x2 squares", file=file, key=f"{key}.grid")
    poses_raw = data.get("T_base_marker")
    if not isinstance(poses_raw, dict) or not poses_raw:
        raise InputError("must map arm names to 4x4 matrices", file=file, key=f"{key}.T_base_marker")
    poses: dict[str, np.ndarray] = {}
    for arm, value in poses_raw.items():
        k = f"{key}.T_base_marker.{arm}"
        if arm not in ARM_NAMES:
            raise InputError(f"unknown arm {arm!r}; expected one of {ARM_NAMES}", file=file, key=k)
        try:
            T = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"expected a 4x4 matrix: {exc}", file=file, key=k) from None
        check_rigid(T, file=file, key=k)
        poses[arm] = T
    return BoardSpec(type=btype, dictionary=dictionary, grid=(int(grid[0]), int(grid[1])),
                     marker_length_m=marker, separation_m=separation, square_length_m=square,
                     T_base_marker=poses)


def parse_session_spec(data: Any, *, file: Path) -> SessionSpec:
    """Validate the (optional) ``calibration_session`` mapping; paths resolve against ``file``'s folder."""
    key = "calibration_session"
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise InputError("must be a mapping", file=file, key=key)
    root = file.parent

    def path_of(name: str, default: str) -> Path:
        value = data.get(name, default)
        if not isinstance(value, str) or not value:
            raise InputError(f"expected a path, got {value!r}", file=file, key=f"{key}.{name}")
        return (root / value).resolve()

    jig: dict[str, np.ndarray] = {}
    for arm, value in (data.get("zero_pose_joints_rad") or {}).items():
        k = f"{key}.zero_pose_joints_rad.{arm}"
        if arm not in ARM_NAMES:
            raise InputError(f"unknown arm {arm!r}; expected one of {ARM_NAMES}", file=file, key=k)
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        if arr.shape != (7,) or not np.all(np.isfinite(arr)):
            raise InputError("expected 7 finite joint angles (rad)", file=file, key=k)
        jig[arm] = arr
    return SessionSpec(board_mcap=path_of("board", DEFAULT_BOARD_MCAP),
                       zero_pose_mcap=path_of("zero_pose", DEFAULT_ZERO_POSE_MCAP),
                       play_mcap=path_of("play", DEFAULT_PLAY_MCAP),
                       masks_dir=path_of("masks", DEFAULT_MASKS_DIR),
                       zero_pose_joints_rad=jig)
