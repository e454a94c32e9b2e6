"""Image adaptor, step 4: composite the rendered robot onto the inpainted scene, respecting occlusion.

The robot is drawn only where it is nearer to the camera than the scene (z-test against the scene
depth: recorded depth outside the human region, the inpainter's background depth inside it). So an
object between the camera and the robot -- a cup in front of the gripper -- stays in front, which
the reference implementation gets wrong by pasting the robot over everything.

Edges are feathered *inward* by ``feather_px``: the outermost robot pixels are blended with the
scene, the scene is never blended with the black outside the render (which would leave a dark halo).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.depth_adapt import robot_in_front
from stages.masks import bbox


@dataclass(frozen=True)
class OverlayConfig:
    """z_margin_mm: the robot wins a depth tie within this margin (contact; :func:`composite_robot` only:
    the chain in :mod:`stages.visual` uses the depth adaptor's z-test for colour too, so the two always
    agree); feather_px: edge softening."""

    z_margin_mm: float = 5.0
    feather_px: int = 1


def feather_alpha(visible: np.ndarray, feather_px: int) -> np.ndarray:
    """Alpha in [0, 1]: 1 inside, ramping down over ``feather_px`` pixels at the edge, 0 outside.

    The box-blurred silhouette is mapped to ``0.5 + 0.5 * blur`` inside, so the outermost robot pixel
    keeps 75-85 % of the robot (a straight edge, a corner): about the half-pixel edge blur of a real
    camera, not the much softer edge of a plain 3x3 blur.
    """
    a = visible.astype(np.float32)
    if feather_px <= 0:
        return a
    k = 2 * feather_px + 1
    blurred = cv2.blur(a, (k, k), borderType=cv2.BORDER_REPLICATE)
    return np.where(visible, np.clip(0.5 + 0.5 * blurred, 0.0, 1.0), 0.0).astype(np.float32)


def composite_robot(
    scene_rgb: np.ndarray,
    scene_depth_mm: np.ndarray,
    robot_rgb: np.ndarray,
    robot_depth_m: np.ndarray,
    config: OverlayConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw the robot over the scene where it passes the z-test; returns (rgb uint8, robot-visible bool).

    scene_rgb (H, W, 3) uint8 and scene_depth_mm (H, W) uint16 (0 = unknown: the robot wins there);
    robot_rgb (H, W, 3) uint8 and robot_depth_m (H, W) float32 (0 = no robot) from the renderer.
    """
    cfg = config or OverlayConfig()
    visible = robot_in_front(robot_depth_m, scene_depth_mm, cfg.z_margin_mm)
    return composite_visible(scene_rgb, robot_rgb, visible, cfg.feather_px), visible


def composite_visible(
    scene_rgb: np.ndarray, robot_rgb: np.ndarray, visible: np.ndarray, feather_px: int = 1
) -> np.ndarray:
    """Blend ``robot_rgb`` over ``scene_rgb`` on the (already z-tested) ``visible`` pixels, edges feathered."""
    out = np.array(scene_rgb, dtype=np.uint8, copy=True)
    if not visible.any():
        return out
    robot_rgb = np.ascontiguousarray(robot_rgb, dtype=np.uint8)
    cv2.copyTo(robot_rgb, visible.view(np.uint8), out)  # interior: plain copy (fast)
    if feather_px <= 0:
        return out
    box = bbox(visible, pad=feather_px + 1)
    assert box is not None
    vis = visible[box]
    # feather_alpha's ramp, evaluated where it matters: alpha < 1 only on the edge ring (a few
    # percent of the robot's pixels), which alone is blended
    k = 2 * feather_px + 1
    ramp = cv2.blur(vis.astype(np.float32), (k, k), borderType=cv2.BORDER_REPLICATE)
    ramp *= 0.5
    ramp += 0.5
    edge = vis & (ramp < 1.0)
    # flat indices of the edge pixels in the whole image: row gathers with np.take are several times
    # faster than boolean indexing of (H, W, 3) crops
    rows, cols = np.nonzero(edge)
    flat = (rows + box[0].start) * visible.shape[1] + cols + box[1].start
    a = ramp[rows, cols][:, None]
    robot_px = np.take(robot_rgb.reshape(-1, 3), flat, axis=0).astype(np.float32)
    scene_px = np.take(np.ascontiguousarray(scene_rgb, dtype=np.uint8).reshape(-1, 3), flat, axis=0).astype(np.float32)
    blend = a * robot_px + (1.0 - a) * scene_px
    out.reshape(-1, 3)[flat] = np.clip(blend + 0.5, 0, 255).astype(np.uint8)
    return out
