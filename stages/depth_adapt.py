"""Depth adaptor (paper §3.1): replace the human/exoskeleton depth by the scene behind, then add the robot.

1. **Reference depth** of the empty workspace: the per-pixel median over the frames of
   ``reference.mcap`` (:func:`reference_scene`), ignoring invalid (0) readings.
2. **Episode reference**: the first frame's static depth outside the human/exoskeleton mask, the
   workspace reference inside it (:func:`episode_reference_depth`). This is the paper's rule; the
   image adaptor's temporal background (:mod:`stages.inpaint`) generalises it, taking each pixel's
   depth from the nearest frame where it was visible, which also follows objects that move.
3. **Fill** the human/exoskeleton region from the background depth, and **merge** the rendered robot
   depth by a z-test (nearest surface wins). Pixels without a valid reading stay 0 -- invalid, not
   invented -- unless the robot covers them (the robot's depth is known exactly).

Output is uint16 millimetres (the dataset's depth feature).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from schemas.errors import InputError
from stages.masks import median_nonzero

MAX_REFERENCE_FRAMES = 64
"""The median uses at most this many reference frames, evenly spaced (bounded memory, same result
for a static workspace)."""


@dataclass(frozen=True)
class ReferenceScene:
    """The empty workspace as seen by the camera: median depth (0 = never valid) and median colour."""

    depth_mm: np.ndarray  # (H, W) uint16
    rgb: np.ndarray | None = None  # (H, W, 3) uint8


def _evenly(items: list, n: int) -> list:
    if len(items) <= n:
        return items
    pick = np.linspace(0, len(items) - 1, n).round().astype(int)
    return [items[i] for i in pick]


def median_valid_depth(frames_mm: Iterable[np.ndarray]) -> np.ndarray:
    """Per-pixel median of the valid (non-zero) readings; 0 where no frame has one."""
    frames = _evenly(list(frames_mm), MAX_REFERENCE_FRAMES)
    if not frames:
        raise InputError("reference depth needs at least one frame")
    return median_nonzero(np.stack([np.asarray(f, dtype=np.uint16) for f in frames]))


def reference_scene(
    depth_frames_mm: Iterable[np.ndarray], rgb_frames: Iterable[np.ndarray] | None = None
) -> ReferenceScene:
    """Median depth (valid readings only) and, if given, median colour of the empty-workspace frames."""
    depth = median_valid_depth(depth_frames_mm)
    rgb = None
    if rgb_frames is not None:
        frames = _evenly(list(rgb_frames), MAX_REFERENCE_FRAMES)
        if frames:
            rgb = np.median(np.stack(frames), axis=0).round().astype(np.uint8)
    return ReferenceScene(depth_mm=depth, rgb=rgb)


def episode_reference_depth(
    first_depth_mm: np.ndarray, first_mask: np.ndarray, reference_mm: np.ndarray | None
) -> np.ndarray:
    """The paper's per-demonstration reference: first frame's depth outside the mask, workspace reference inside.

    Where the first frame has no valid reading outside the mask, the workspace reference is used too.
    """
    out = np.where(first_mask, 0, first_depth_mm).astype(np.uint16)
    if reference_mm is not None:
        out = np.where(out == 0, reference_mm, out).astype(np.uint16)
    return out


@dataclass(frozen=True)
class DepthConfig:
    """Depth merge knobs.

    robot_over_invalid: write the robot's depth where the scene has no reading (a real sensor would
        see the robot there). robot_margin_mm: the robot wins a tie within this margin (contact with
        the table or an object).
    denoise: average each pixel's readings over time while they agree (static scene), restarting
        when they change (something moved). Off by default: the deployed robot's camera is just as
        noisy, and a policy trained on cleaner depth than it will see meets a gap; on for measuring
        against noise-free ground truth, or for policies that want it. denoise_frames caps the
        average's span; denoise_sigma_per_m2 is the sensor noise model (sigma = this * z^2, z in m, in m).
    """

    robot_over_invalid: bool = True
    robot_margin_mm: float = 5.0
    denoise: bool = False
    denoise_frames: int = 16
    denoise_sigma_per_m2: float = 0.003


class TemporalDepthFilter:
    """Per-pixel average of agreeing readings over time (a static scene's depth, denoised); O(H*W) state.

    An exponential moving average with the span of ``max_frames`` readings (weight 2 / (N + 1)),
    which OpenCV updates in place under a mask (3x cheaper than a per-pixel running mean in numpy).
    A reading farther than 3 sigma(z) + 2 mm from the average restarts it at that reading, so moving
    things are followed at once. Invalid readings (0) stay 0 and leave the average alone.
    """

    def __init__(self, height: int, width: int, max_frames: int = 16, sigma_per_m2: float = 0.003) -> None:
        self._mean = np.zeros((height, width), dtype=np.float32)
        self.alpha = 2.0 / (float(max_frames) + 1.0)
        self._k = 3.0e-3 * float(sigma_per_m2)  # 3 sigma in mm for z in mm: 3 * s * 1000 * (z / 1000)^2

    def update(self, depth_mm: np.ndarray, where: np.ndarray | None = None) -> None:
        """Fold in the valid readings (only at ``where`` if given)."""
        d = depth_mm.astype(np.float32)
        valid = depth_mm > 0
        if where is not None:
            valid &= where
        limit = cv2.multiply(self._mean, self._mean, scale=self._k)
        limit += 2.0
        agree = valid & (self._mean > 0) & (cv2.absdiff(d, self._mean) <= limit)
        restart = valid & ~agree
        cv2.accumulateWeighted(d, self._mean, self.alpha, agree.view(np.uint8))
        cv2.copyTo(d, restart.view(np.uint8), self._mean)

    def mean_m_crop(self, box: tuple[slice, slice]) -> np.ndarray:
        """A view of the current float32 averages (mm, 0 where nothing was seen) in ``box``: rounding
        it gives :attr:`mean_mm` there without converting the whole image."""
        return self._mean[box]

    @property
    def mean_mm(self) -> np.ndarray:
        """The current averages as uint16 mm (0 where nothing was seen)."""
        return np.round(self._mean).astype(np.uint16)

    def __call__(self, depth_mm: np.ndarray) -> np.ndarray:
        """Fold in a frame and return it denoised (invalid pixels stay 0)."""
        self.update(depth_mm)
        return np.where(depth_mm > 0, np.round(self._mean), 0).astype(np.uint16)


def robot_in_front(robot_depth_m: np.ndarray, scene_depth_mm: np.ndarray, margin_mm: float) -> np.ndarray:
    """Z-test: robot pixels (depth > 0) nearer than the scene (or where the scene depth is unknown)."""
    robot_mm = robot_depth_m.astype(np.float32) * 1000.0
    scene = scene_depth_mm.astype(np.float32)
    return (robot_mm > 0) & ((scene == 0) | (robot_mm <= scene + margin_mm))


def adapt_depth(
    depth_mm: np.ndarray,
    human_mask: np.ndarray,
    background_mm: np.ndarray,
    robot_depth_m: np.ndarray | None,
    config: DepthConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Adapted depth of one frame and the robot's visible pixels.

    depth_mm (H, W) uint16 recorded; human_mask (H, W) bool; background_mm (H, W) uint16 the scene
    behind the human (episode reference or the inpainter's depth; 0 = unknown); robot_depth_m the
    rendered robot depth (metres, 0 = no robot) or None. Returns (uint16 mm, robot-visible bool).
    """
    cfg = config or DepthConfig()
    scene = np.where(human_mask, background_mm, depth_mm).astype(np.uint16)
    if robot_depth_m is None:
        return scene, np.zeros(scene.shape, dtype=bool)
    robot = robot_in_front(robot_depth_m, scene, cfg.robot_margin_mm)
    if not cfg.robot_over_invalid:
        robot &= scene > 0
    robot_mm = np.clip(np.round(robot_depth_m * 1000.0), 0, 65535).astype(np.uint16)
    return np.where(robot, robot_mm, scene).astype(np.uint16), robot
