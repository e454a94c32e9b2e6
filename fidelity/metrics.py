"""Image and depth fidelity metrics, per frame and accumulated over a dataset.

* PSNR (dB) of the adapted colour frame against the true robot-domain frame, over the whole image
  and inside the human/exoskeleton region (where the adaptor had to invent content);
* SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, on the luma channel), whole image and
  inside the region;
* robot silhouette IoU, accumulated over all frames (sum of intersections / sum of unions);
* depth error |adapted - true| (mm) over pixels valid (non-zero) in both, as an exact integer
  histogram, so the median and 95th percentile over millions of pixels need O(1) memory;
* temporal flicker of a refined robot (:func:`temporal_flicker`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

PSNR_CAP_DB = 100.0
"""PSNR of identical images (infinite) is reported as this, so means stay finite."""
_C1 = (0.01 * 255) ** 2
_C2 = (0.03 * 255) ** 2
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB, peak 255) of uint8 images ``a`` vs ``b`` over all pixels or those in ``mask``; NaN if empty."""
    d = a.astype(np.float32) - b.astype(np.float32)
    if mask is not None:
        d = d[mask]
    if d.size == 0:
        return float("nan")
    mse = float(np.mean(d * d))
    return PSNR_CAP_DB if mse == 0 else min(PSNR_CAP_DB, 10.0 * math.log10(255.0**2 / mse))


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel SSIM (H, W) of two uint8 images (RGB ones are compared on luma)."""
    x = a.astype(np.float32)
    y = b.astype(np.float32)
    if x.ndim == 3:
        x = x @ _LUMA
        y = y @ _LUMA

    def blur(img: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(img, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    return ((2 * mx * my + _C1) * (2 * sxy + _C2)) / ((mx * mx + my * my + _C1) * (sxx + syy + _C2))


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM over the image or over ``mask``; NaN if the mask is empty."""
    m = ssim_map(a, b)
    if mask is not None:
        m = m[mask]
    return float(m.mean()) if m.size else float("nan")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks; 1.0 when both are empty."""
    union = int(np.count_nonzero(a | b))
    return 1.0 if union == 0 else int(np.count_nonzero(a & b)) / union


class DepthErrorHistogram:
    """Exact histogram of integer |error| (mm) over pixels valid in both depths."""

    def __init__(self) -> None:
        self.counts = np.zeros(65536, dtype=np.int64)

    def add(self, pred_mm: np.ndarray, true_mm: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Accumulate |pred - true| over pixels where both are > 0 (and in ``mask`` if given)."""
        p = pred_mm.astype(np.int32)
        t = true_mm.astype(np.int32)
        valid = (p > 0) & (t > 0)
        if mask is not None:
            valid &= mask
        err = np.abs(p[valid] - t[valid])
        self.counts += np.bincount(err, minlength=65536)[:65536]

    @property
    def n(self) -> int:
        return int(self.counts.sum())

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0-100) of the errors (lower value at ties); NaN if empty."""
        n = self.n
        if n == 0:
            return float("nan")
        rank = max(1, int(math.ceil(q / 100.0 * n)))
        return float(np.searchsorted(np.cumsum(self.counts), rank))


@dataclass
class FidelityAccumulator:
    """Accumulates the metrics over frames (and episodes); :meth:`summary` gives the report's numbers."""

    psnr_whole: list[float] = field(default_factory=list)
    psnr_region: list[float] = field(default_factory=list)
    psnr_robot: list[float] = field(default_factory=list)
    ssim_whole: list[float] = field(default_factory=list)
    ssim_region: list[float] = field(default_factory=list)
    inter: int = 0
    union: int = 0
    depth: DepthErrorHistogram = field(default_factory=DepthErrorHistogram)
    depth_region: DepthErrorHistogram = field(default_factory=DepthErrorHistogram)
    frames: int = 0

    def add(
        self,
        rgb: np.ndarray,
        true_rgb: np.ndarray,
        region: np.ndarray,
        robot_mask: np.ndarray | None,
        true_robot_mask: np.ndarray,
        depth_mm: np.ndarray | None,
        true_depth_mm: np.ndarray,
    ) -> None:
        """One frame: adapted vs true colour, the true human/exo ``region``, robot masks and depths.

        ``robot_mask`` may be None (a dataset that does not carry it): IoU then skips the frame.
        ``depth_mm`` may be None likewise (no depth feature).
        """
        self.frames += 1
        self.psnr_whole.append(psnr(rgb, true_rgb))
        s_map = ssim_map(rgb, true_rgb)
        self.ssim_whole.append(float(s_map.mean()))
        if region.any():
            self.psnr_region.append(psnr(rgb, true_rgb, region))
            self.ssim_region.append(float(s_map[region].mean()))
        if true_robot_mask.any():
            self.psnr_robot.append(psnr(rgb, true_rgb, true_robot_mask))
        if robot_mask is not None:
            self.inter += int(np.count_nonzero(robot_mask & true_robot_mask))
            self.union += int(np.count_nonzero(robot_mask | true_robot_mask))
        if depth_mm is not None:
            self.depth.add(depth_mm, true_depth_mm)
            self.depth_region.add(depth_mm, true_depth_mm, region)

    def summary(self) -> dict[str, float | int]:
        """The report's keys (``psnr_db``, ``psnr_region_db``, ``ssim``, ``robot_iou``, ``depth_median_mm``, ...)."""

        def mean(v: list[float]) -> float:
            return float(np.nanmean(v)) if v else float("nan")

        return {
            "frames": self.frames,
            "psnr_db": mean(self.psnr_whole),
            "psnr_region_db": mean(self.psnr_region),
            "ssim": mean(self.ssim_whole),
            "ssim_region": mean(self.ssim_region),
            "psnr_robot_db": mean(self.psnr_robot),
            "robot_iou": (self.inter / self.union) if self.union else float("nan"),
            "depth_median_mm": self.depth.percentile(50),
            "depth_p95_mm": self.depth.percentile(95),
            "depth_region_median_mm": self.depth_region.percentile(50),
            "depth_region_p95_mm": self.depth_region.percentile(95),
            "depth_valid_px": self.depth.n,
        }


TARGETS: dict[str, tuple[str, float]] = {
    "psnr_db": (">=", 30.0),
    "psnr_region_db": (">=", 25.0),
    "robot_iou": (">=", 0.97),
    "depth_median_mm": ("<=", 5.0),
}
"""The issue's targets (key -> comparison, threshold)."""


def temporal_flicker(frames: np.ndarray, masks: np.ndarray, indices: Sequence[int] | None = None) -> float:
    """Mean absolute change (grey levels) between consecutive frames, over pixels inside both frames' masks.

    frames (N, H, W, 3) uint8, masks (N, H, W) bool (e.g. the robot); read one frame at a time, so
    memmaps stay on disk. ``indices``: the frames that follow each other (e.g. the written ones);
    default all. Part of the change is real motion: compare a refined sequence against the same
    measure of its conditioning render (or of another refiner on the same renders), not against zero.
    0.0 for fewer than two frames.
    """
    order = list(range(len(frames))) if indices is None else [int(i) for i in indices]
    total, count = 0.0, 0
    prev_rgb = prev_mask = None
    for i in order:
        rgb, mask = np.asarray(frames[i]), np.asarray(masks[i], dtype=bool)
        if prev_rgb is not None:
            both = mask & prev_mask
            n = int(both.sum())
            if n:
                diff = np.abs(rgb.astype(np.int16) - prev_rgb.astype(np.int16))[both]
                total += float(diff.mean()) * n
                count += n
        prev_rgb, prev_mask = rgb, mask
    return total / count if count else 0.0


def meets(key: str, value: float) -> bool | None:
    """Whether ``value`` meets the target for ``key`` (None when there is no target or no value)."""
    if key not in TARGETS or value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    op, thr = TARGETS[key]
    return value >= thr if op == ">=" else value <= thr
