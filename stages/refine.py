"""Image adaptor, step 3: make the rendered robot look like it belongs in the recorded scene.

The paper refines the render with a ControlNet-guided Stable Diffusion model trained on robot play
data; that is a later issue and has its slot here (:class:`ControlNetRefiner`). The default is a
**classical harmonisation** that follows the camera, not a learned appearance:

* *exposure*: the render's brightness is scaled with the scene's mean luminance relative to the
  episode's first frame, so auto-exposure drifts and lighting changes during an episode carry over
  to the robot as they would to a real one;
* *colour cast*: a fraction of the scene's grey-world colour cast is applied to the robot (a warm
  lamp makes a grey robot warm), clamped, because grey-world also mistakes a wooden table for a warm
  light;
* both are smoothed over time so the robot does not flicker when the human leaves the frame.

``mask-only`` paints the robot as a flat silhouette (the Shadow-style variant, for ablations), and
``none`` keeps the shaded render as is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from schemas.errors import InputError

_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
_SAMPLE_STEP = 4  # scene statistics on every 4th pixel each way: 16x cheaper, same means


class Refiner(Protocol):
    """Turns the rendered robot into the robot drawn in the frame (only pixels in ``robot_mask`` matter)."""

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class HarmoniseConfig:
    """exposure_strength: 0 = fixed render brightness, 1 = follow the scene's exposure changes fully.
    cast_strength: fraction of the grey-world cast applied; max_cast: clamp on each channel gain
    (relative); smoothing: EMA factor of the gains between frames (0 = no smoothing)."""

    exposure_strength: float = 1.0
    cast_strength: float = 0.25
    max_cast: float = 0.08
    smoothing: float = 0.8


class Harmoniser:
    """Classical colour/exposure harmonisation (default refiner); one per episode, frames in order."""

    def __init__(self, config: HarmoniseConfig | None = None) -> None:
        self.config = config or HarmoniseConfig()
        self._ref_luma: float | None = None
        self._gain: np.ndarray | None = None

    def gains(self, scene_rgb: np.ndarray, robot_mask: np.ndarray) -> np.ndarray:
        """Per-channel gains (3,) for this frame from the scene outside the robot, smoothed over time."""
        cfg = self.config
        sub = scene_rgb[::_SAMPLE_STEP, ::_SAMPLE_STEP].reshape(-1, 3).astype(np.float32)
        keep = ~robot_mask[::_SAMPLE_STEP, ::_SAMPLE_STEP].reshape(-1)
        if keep.sum() < 16:
            return self._gain if self._gain is not None else np.ones(3, dtype=np.float32)
        mean = sub[keep].mean(axis=0) + 1e-3
        luma = float(mean @ _LUMA)
        if self._ref_luma is None:
            self._ref_luma = luma
        exposure = (luma / self._ref_luma) ** cfg.exposure_strength
        cast = 1.0 + np.clip(cfg.cast_strength * (mean / luma - 1.0), -cfg.max_cast, cfg.max_cast)
        cast /= float(cast @ _LUMA)  # a cast changes hue, not brightness
        gain = (exposure * cast).astype(np.float32)
        if self._gain is not None and cfg.smoothing > 0:
            gain = cfg.smoothing * self._gain + (1.0 - cfg.smoothing) * gain
        self._gain = gain.astype(np.float32)
        return self._gain

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        gain = self.gains(scene_rgb, robot_mask)
        if np.allclose(gain, 1.0, atol=1e-3):
            return robot_rgb
        # per-channel lookup table over the whole render: black (no robot) stays black, and a LUT is
        # ~50x cheaper than gathering the robot's pixels into float
        levels = np.arange(256, dtype=np.float32)[:, None] * gain[None, :]
        lut = np.clip(levels + 0.5, 0, 255).astype(np.uint8).reshape(256, 1, 3)
        return cv2.LUT(np.ascontiguousarray(robot_rgb), lut)


class MaskOnly:
    """The robot as a flat silhouette of one colour (ablation: geometry without appearance)."""

    def __init__(self, color_rgb: tuple[int, int, int] = (0, 0, 0)) -> None:
        self.color = np.asarray(color_rgb, dtype=np.uint8)

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        out = np.array(robot_rgb, copy=True)
        out[robot_mask] = self.color
        return out


class NoRefine:
    """The shaded render unchanged."""

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        return robot_rgb


class ControlNetRefiner:
    """Slot for the paper's ControlNet-guided Stable Diffusion refinement (a later issue)."""

    def __init__(self, checkpoint: str | None = None) -> None:
        raise InputError("refine 'controlnet' is not implemented yet; use 'harmonise', 'mask-only' or 'none'")

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        raise NotImplementedError


REFINERS = ("harmonise", "mask-only", "none", "controlnet")


def make_refiner(name: str) -> Refiner:
    """A fresh refiner (per episode: the harmoniser keeps temporal state) by name."""
    if name == "harmonise":
        return Harmoniser()
    if name == "mask-only":
        return MaskOnly()
    if name == "none":
        return NoRefine()
    if name == "controlnet":
        return ControlNetRefiner()
    raise InputError(f"unknown refine mode {name!r}; expected one of {REFINERS}")
