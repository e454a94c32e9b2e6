"""Calibration quality: errors against a known truth, and the paper's mask / depth differences."""

from __future__ import annotations

import numpy as np

from calibrate.refine import CalibrationScene, PlayFrame, link_poses_torch_fk
from calibrate.zeros import wrap_pi
from kinematics.mapping import rotation_angle_rad
from schemas.calibration import Calibration, CameraIntrinsics


def calibration_errors(calibration: Calibration, truth: Calibration) -> dict[str, dict[str, float | list[float]]]:
    """Per arm: translation error (mm), rotation error (deg), per-joint encoder-zero errors (deg, wrapped)."""
    out: dict[str, dict[str, float | list[float]]] = {}
    for arm, cal in calibration.arms.items():
        if arm not in truth.arms:
            continue
        T, Tt = cal.T_camera_base, truth.arms[arm].T_camera_base
        dz = np.degrees(np.abs(wrap_pi(np.asarray(cal.encoder_zero_rad)
                                       - np.asarray(truth.arms[arm].encoder_zero_rad))))
        out[arm] = {
            "translation_err_mm": float(np.linalg.norm(T[:3, 3] - Tt[:3, 3]) * 1000.0),
            "rotation_err_deg": float(np.degrees(rotation_angle_rad(T[:3, :3], Tt[:3, :3]))),
            "joint_zero_err_deg": [float(x) for x in dz],
            "joint_zero_err_deg_max": float(dz.max()),
        }
    return out


def summarise_errors(per_arm: dict[str, dict]) -> dict[str, float]:
    """The worst arm's numbers (the report's headline keys)."""
    return {
        "translation_err_mm": max(e["translation_err_mm"] for e in per_arm.values()),
        "rotation_err_deg": max(e["rotation_err_deg"] for e in per_arm.values()),
        "joint_zero_err_deg_max": max(e["joint_zero_err_deg_max"] for e in per_arm.values()),
    }


def slot_poses(scene: CalibrationScene, reference: Calibration, calibration: Calibration) -> np.ndarray:
    """(F, S, 4, 4) T_camera_link of the scene's frames under ``calibration``.

    The scene's joints were read with ``reference``'s encoder zeros, so joints under another
    calibration are ``q0 - sign * (zero - zero_reference)`` (wrapped: the two may differ by turns).
    """
    per_arm = []
    for arm in scene.arm_names:
        cal, ref = calibration.arms[arm], reference.arms[arm]
        dz = wrap_pi(np.asarray(cal.encoder_zero_rad) - np.asarray(ref.encoder_zero_rad))
        q = scene.q0[arm].numpy() - np.asarray(ref.joint_sign, dtype=np.float64) * dz
        poses = link_poses_torch_fk(scene.kin[arm], q, scene.width[arm].numpy())
        stacked = np.stack([poses[n] for n in scene.link_names], axis=1)
        per_arm.append(np.einsum("ij,fljk->flik", cal.T_camera_base, stacked))
    return np.concatenate(per_arm, axis=1)


def render_differences(scene: CalibrationScene, reference: Calibration, calibration: Calibration,
                       intrinsics: CameraIntrinsics, frames: list[PlayFrame] | None = None,
                       erode_px: int = 1) -> dict[str, float]:
    """The paper's two numbers for ``calibration`` on the scene's frames (or ``frames``, same joints layout).

    * ``mask_diff_pct``: pixels where the rendered and observed exoskeleton masks disagree, as a
      percentage of the (non-ignored) image, mean over frames;
    * ``depth_diff_mm``: mean |rendered - observed depth| over the depth mask M^d (observed mask
      eroded by ``erode_px``, with depth) where the render also shows the exoskeleton, mean over frames.
    """
    import cv2

    if frames is not None and frames is not scene.frames:
        scene = CalibrationScene(scene.exo_urdf, scene.kin, frames, samples=scene.samples)
    T = slot_poses(scene, reference, calibration)
    rc = scene.raycaster(intrinsics)
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    mask_pct, depth_mm = [], []
    for f, fr in enumerate(scene.frames):
        hard = rc.render(T[f])
        valid = ~fr.ignore
        mask_pct.append(100.0 * float(((hard.mask != fr.mask) & valid).sum()) / float(valid.sum()))
        dmask = cv2.erode(fr.mask.astype(np.uint8), kernel).astype(bool) & (fr.depth_m > 0) & valid & hard.mask
        if dmask.any():
            depth_mm.append(1000.0 * float(np.abs(hard.depth_m[dmask] - fr.depth_m[dmask]).mean()))
    return {"mask_diff_pct": float(np.mean(mask_pct)), "mask_diff_pct_std": float(np.std(mask_pct)),
            "depth_diff_mm": float(np.mean(depth_mm)) if depth_mm else float("nan"),
            "depth_diff_mm_std": float(np.std(depth_mm)) if depth_mm else float("nan"),
            "frames": len(scene.frames)}
