"""The frames the visual chain passes around: renders in (:class:`ExoFrame`, :class:`RobotFrame`, through a
:class:`RenderSource`), the scene geometry (:class:`SceneFrame`) and the adapted frames out (:class:`AdaptedFrame`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from stages.masks import SupportPlane, fit_support_plane


@dataclass
class ExoFrame:
    """The rendered exoskeleton of one frame: silhouette, handle pixels, depth (m, 0 = none)."""

    mask: np.ndarray  # (H, W) bool
    seed_mask: np.ndarray  # (H, W) bool: pixels of the seed (handle) links
    depth_m: np.ndarray  # (H, W) float32
    grip_mask: np.ndarray | None = None  # (H, W) bool: gripper finger pixels (protects a held object)


@dataclass
class RobotFrame:
    """The rendered robot of one frame: shaded colour and depth (m, 0 = none)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32


class RenderSource(Protocol):
    """Per-frame renders the chain consumes (frame index in the episode's order)."""

    def exo(self, i: int) -> ExoFrame: ...

    def robot(self, i: int) -> RobotFrame: ...


@dataclass(frozen=True)
class SceneFrame:
    """Where the scene is, for the mask rules: pinhole ``K`` and each arm's ``T_camera_base`` (the
    bases stand on the table and their z axes point up)."""

    K: np.ndarray  # (3, 3)
    T_camera_base: Mapping[str, np.ndarray]  # arm -> (4, 4)

    def support_plane(self, background_mm: np.ndarray) -> SupportPlane:
        """The table plane fitted to the background depth (:func:`stages.masks.fit_support_plane`)."""
        T = [np.asarray(t, dtype=np.float64) for t in self.T_camera_base.values()]
        up = np.mean([t[:3, 2] for t in T], axis=0)
        return fit_support_plane(background_mm, self.K, up, np.stack([t[:3, 3] for t in T]))


@dataclass
class AdaptedFrame:
    """One output frame of :func:`iter_adapted` (also what the QA video shows)."""

    index: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16
    human_mask: np.ndarray  # (H, W) bool
    robot_mask: np.ndarray  # (H, W) bool
    inpainted_rgb: np.ndarray  # (H, W, 3) uint8 before the robot overlay
    uncertain_mask: np.ndarray | None = None  # (H, W) bool: kept foreground the masks are unsure of
