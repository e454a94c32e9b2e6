"""Observed exoskeleton masks without annotations (``python -m calibrate --masks auto``).

The image adaptor's masks (``stages.masks``) start from the *rendered* exoskeleton, i.e. from
the calibration being refined, so they cannot supervise it. What the recording itself says is
geometry: the exoskeleton is *in front of* the static scene. So:

* background depth = far end of what each pixel shows over the play frames, and the empty
  workspace (``reference.mcap``) where given (``stages.masks.static_background_depth``, with the
  initially rendered exoskeleton excluded from the samples);
* exoskeleton = foreground pixels (``stages.masks.foreground_mask``) within ``band_px`` of the
  initially rendered exoskeleton (wider than the initial calibration error);
* ignore = where hands may be: within ``hand_radius_m`` of the handle link (the paper's operator
  keeps the hands there), foreground outside the band connected to it (forearms) grown by the
  band's width (where they cross it), and pixels without depth inside the band (outline unknown).

Depth edges are softer than colour edges, so these masks are ~1 px less exact than annotations;
``calibrate.session``'s PNG masks (SAM-2 or any segmenter) are preferred where available.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from calibrate.metrics import slot_poses
from calibrate.refine import CalibrationScene, PlayFrame
from schemas.calibration import Calibration, CameraIntrinsics
from stages.masks import components_touching, dilate, foreground_mask, seed_region, static_background_depth

HANDLE_LINK = "link7"


def auto_masks(scene: CalibrationScene, initial: Calibration, intrinsics: CameraIntrinsics,
               reference_mm: np.ndarray | None = None, reference_rgb: np.ndarray | None = None,
               band_px: int = 30, hand_radius_m: float = 0.09, fg_tol_mm: float = 15.0, fg_tol_frac: float = 0.01,
               fg_tol_per_m2: float = 10.0, color_tol: float = 30.0, min_blob_px: int = 20) -> list[PlayFrame]:
    """The scene's frames with ``mask`` / ``ignore`` filled from depth (see the module docstring).

    With ``reference_rgb`` (the empty workspace's colour), pixels whose colour differs from it by
    more than ``color_tol`` (max over channels, after a 3x3 blur) also count as foreground: parts
    that sit on the table (the bases) are within the depth tolerance of it.
    """
    T = slot_poses(scene, initial, initial)
    rc = scene.raycaster(intrinsics)
    renders = [rc.render(T[f]) for f in range(len(scene.frames))]
    depth_mm = [np.rint(fr.depth_m * 1000.0).astype(np.uint16) for fr in scene.frames]
    background = static_background_depth(depth_mm, [dilate(r.mask, band_px) for r in renders], reference_mm)
    handle_slots = [a * len(scene.link_names) + scene.link_names.index(HANDLE_LINK)
                    for a in range(len(scene.arm_names))] if HANDLE_LINK in scene.link_names else []
    ref_blur = cv2.blur(reference_rgb, (3, 3)).astype(np.int16) if reference_rgb is not None else None
    out = []
    for fr, r, d in zip(scene.frames, renders, depth_mm, strict=True):
        band = dilate(r.mask, band_px)
        fg = foreground_mask(d, background, fg_tol_mm, fg_tol_frac, fg_tol_per_m2)
        if reference_rgb is not None and fr.rgb is not None:
            diff = np.abs(cv2.blur(fr.rgb, (3, 3)).astype(np.int16) - ref_blur).max(axis=-1)
            fg |= diff > color_tol
        handle = np.isin(r.slot, handle_slots) if handle_slots else r.mask
        hands = seed_region(handle, r.depth_m, intrinsics.fx, hand_radius_m)
        forearms = components_touching(fg & ~band, dilate(hands | band, 1)) & ~band
        # Forearms reach across the band to the handles: drop a band's width of them inside it too.
        ignore = hands | dilate(forearms, band_px) | (band & (d == 0))
        mask = fg & band & ~ignore
        # Speckle (noisy depth just over the tolerance, colour noise): drop blobs of a few pixels.
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
        small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] < min_blob_px)
        mask &= ~np.isin(labels, small[small > 0])
        out.append(replace(fr, mask=mask, ignore=ignore))
    return out
