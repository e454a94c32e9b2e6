"""What ``python -m calibrate`` leaves next to the calibration: overlays, the loss curve, the JSON report."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibrate.metrics import slot_poses
from calibrate.refine import CalibrationScene
from schemas.calibration import Calibration, CameraIntrinsics

PAPER = {"initial": {"mask_diff_pct": 1.71, "depth_diff_mm": 21.6},
         "two_stage_mask_only": {"mask_diff_pct": 1.10, "depth_diff_mm": 17.6},
         "two_stage": {"mask_diff_pct": 0.78, "depth_diff_mm": 14.0}}
"""The paper's Table "Calibration Analysis" (real data, SAM-2 masks, RealSense D415)."""

OBSERVED_BGR = (255, 160, 0)  # observed mask outline: blue-ish
RENDER_BGR = {"before": (0, 0, 255), "after": (0, 220, 0)}  # rendered outline: red before, green after


def _outline(canvas: np.ndarray, mask: np.ndarray, color: tuple[int, int, int]) -> None:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(canvas, contours, -1, color, 1, lineType=cv2.LINE_8)


def write_overlays(out_dir: Path, scene: CalibrationScene, reference: Calibration,
                   calibrations: dict[str, Calibration], intrinsics: CameraIntrinsics, n_show: int = 4) -> list[Path]:
    """``overlay_<name>.png`` per calibration: rendered exoskeleton outline over a 2x2 grid of frames.

    The observed mask's outline is drawn too (blue), so misalignment shows as a gap between lines.
    """
    picks = np.linspace(0, len(scene.frames) - 1, min(n_show, len(scene.frames))).round().astype(int)
    rc = scene.raycaster(intrinsics)
    paths = []
    for name, cal in calibrations.items():
        T = slot_poses(scene, reference, cal)
        tiles = []
        for f in picks:
            fr = scene.frames[f]
            base = fr.rgb if fr.rgb is not None else np.zeros((*fr.mask.shape, 3), np.uint8)
            canvas = cv2.cvtColor(np.ascontiguousarray(base), cv2.COLOR_RGB2BGR)
            _outline(canvas, fr.mask, OBSERVED_BGR)
            _outline(canvas, rc.render(T[f]).mask, RENDER_BGR.get(name, (0, 255, 255)))
            cv2.putText(canvas, f"{name}  frame {fr.stamp_ns}", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(canvas)
        while len(tiles) % 2:
            tiles.append(np.zeros_like(tiles[0]))
        rows = [np.hstack(tiles[i:i + 2]) for i in range(0, len(tiles), 2)]
        path = out_dir / f"overlay_{name}.png"
        cv2.imwrite(str(path), np.vstack(rows))
        paths.append(path)
    return paths


def write_loss_curve(path: Path, history: list[dict[str, float]]) -> None:
    """Loss, mask mismatch and mean depth error per step (one panel each), levels marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, label in zip(axes, ("loss", "mask_mismatch_pct", "depth_abs_mean_mm"),
                              ("objective", "mask mismatch (% of pixels)", "mean |depth error| (mm)"), strict=True):
        ax.plot(steps, [h[key] for h in history], marker=".", lw=1)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("step (exact renders of all frames)")
        if key == "loss":
            ax.set_yscale("log")
        for k in range(1, len(history)):
            if history[k]["level"] != history[k - 1]["level"]:
                ax.axvline(steps[k] - 0.5, color="grey", lw=0.8, ls="--")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return round(v, 6) if np.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def write_report(path: Path, report: dict[str, Any]) -> None:
    path.write_text(json.dumps(_jsonable(report), indent=2) + "\n")


def summary_text(report: dict[str, Any]) -> str:
    """A few lines for the terminal: the headline numbers beside the paper's."""
    lines = []
    ini = report.get("initial", {})
    nan = float("nan")
    if "translation_err_mm" in report:
        lines.append(f"vs truth   translation {ini.get('translation_err_mm', nan):.2f} -> "
                     f"{report['translation_err_mm']:.3f} mm   rotation {ini.get('rotation_err_deg', nan):.3f}"
                     f" -> {report['rotation_err_deg']:.3f} deg   joint zeros (max) "
                     f"{ini.get('joint_zero_err_deg_max', nan):.3f} -> {report['joint_zero_err_deg_max']:.3f} deg")
    lines.append(f"mask diff  {ini.get('mask_diff_pct', float('nan')):.3f} -> {report['mask_diff_pct']:.3f} %   "
                 f"(paper: {PAPER['initial']['mask_diff_pct']} -> {PAPER['two_stage']['mask_diff_pct']} %)")
    lines.append(f"depth diff {ini.get('depth_diff_mm', float('nan')):.2f} -> {report['depth_diff_mm']:.2f} mm  "
                 f"(paper: {PAPER['initial']['depth_diff_mm']} -> {PAPER['two_stage']['depth_diff_mm']} mm)")
    lines.append(f"time       {report['seconds']:.1f} s")
    return "\n".join(lines)
