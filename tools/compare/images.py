"""Per-frame image and depth statistics, and the small feature vectors the two-sample classifier sees.

Everything is computed from one decoded frame at a time and accumulated into fixed-size
histograms (``ImageAccumulator`` / ``DepthAccumulator``), so memory does not grow with the number
of sampled frames beyond a few floats per frame and a handful of thumbnails for the contact sheet.

Classifier features are deliberately cheap and resolution independent: each frame is first
resized to ``FEATURE_SIZE`` so two datasets recorded at different resolutions are compared on what
they show, not on their pixel count.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from tools.compare.distances import summary_quantiles

FEATURE_SIZE = 64
"""Side of the square frame classifier features are computed on (area-resized, aspect not kept)."""

COLOR_BINS = 32
GRAD_BINS = 8
DEPTH_BINS = 40
THUMB_GRID = 4
"""Colour thumbnail: the frame's mean colour on a 4x4 grid (coarse layout: where the bright table is)."""


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of the grey frame at native resolution (blur -> small)."""
    return float(cv2.Laplacian(_gray(rgb).astype(np.float32), cv2.CV_32F, ksize=3).var())


def brightness(rgb: np.ndarray) -> float:
    """Mean luma (0..255)."""
    return float(_gray(rgb).mean())


def rgb_features(rgb: np.ndarray) -> np.ndarray:
    """A ~110-dim description of a frame: coarse colour layout, colour/gradient histograms, blur, saturation."""
    small = cv2.resize(rgb, (FEATURE_SIZE, FEATURE_SIZE), interpolation=cv2.INTER_AREA)
    f = small.astype(np.float32) / 255.0
    thumb = cv2.resize(f, (THUMB_GRID, THUMB_GRID), interpolation=cv2.INTER_AREA).reshape(-1)
    hist = [np.histogram(small[..., c], bins=8, range=(0, 256))[0] / small[..., c].size for c in range(3)]
    gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx**2 + gy**2)
    # Log-spaced gradient bins: most of a frame is flat, the edges are in the long tail.
    grad_hist = np.histogram(np.log10(mag + 1e-3), bins=GRAD_BINS, range=(-3, 1))[0] / mag.size
    lap = cv2.Laplacian(gray, cv2.CV_32F, ksize=3)
    hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV).astype(np.float32) / 255.0
    scalars = [np.log10(lap.var() + 1e-6), np.log10(mag.mean() + 1e-6), hsv[..., 1].mean(), hsv[..., 1].std(),
               hsv[..., 2].mean(), hsv[..., 2].std(), gray.std()]
    return np.concatenate([thumb, *hist, grad_hist, scalars]).astype(np.float64)


def depth_valid(depth_mm: np.ndarray, range_mm: tuple[float, float]) -> np.ndarray:
    """Pixels holding a real reading: strictly inside the encodable range (the ends are clipped values)."""
    lo, hi = range_mm
    return (depth_mm > lo + 0.5) & (depth_mm < hi - 0.5) & np.isfinite(depth_mm)


def depth_features(depth_mm: np.ndarray, valid: np.ndarray, hist_range_mm: tuple[float, float]) -> np.ndarray:
    """Valid fraction and depth histogram overall and on a coarse grid (where the holes and the near things are)."""
    small_valid = cv2.resize(valid.astype(np.float32), (THUMB_GRID, THUMB_GRID), interpolation=cv2.INTER_AREA)
    d = np.where(valid, depth_mm, 0.0).astype(np.float32)
    sum_d = cv2.resize(d, (THUMB_GRID, THUMB_GRID), interpolation=cv2.INTER_AREA)
    mean_d = np.where(small_valid > 1e-6, sum_d / np.maximum(small_valid, 1e-6), 0.0) / 1000.0
    hist = np.histogram(depth_mm[valid], bins=16, range=hist_range_mm)[0] / max(valid.size, 1)
    return np.concatenate([[valid.mean()], small_valid.reshape(-1), mean_d.reshape(-1), hist]).astype(np.float64)


@dataclass
class ImageAccumulator:
    """Fixed-size running statistics of one side's colour frames for one camera."""

    color_hist: np.ndarray = field(default_factory=lambda: np.zeros((3, COLOR_BINS)))
    brightness: list[float] = field(default_factory=list)
    sharpness: list[float] = field(default_factory=list)
    saturation: list[float] = field(default_factory=list)
    resolution: tuple[int, int] | None = None

    def add(self, rgb: np.ndarray) -> None:
        self.resolution = (int(rgb.shape[0]), int(rgb.shape[1]))
        for c in range(3):
            self.color_hist[c] += np.bincount((rgb[..., c] >> 3).reshape(-1), minlength=COLOR_BINS)
        self.brightness.append(brightness(rgb))
        self.sharpness.append(sharpness(rgb))
        self.saturation.append(float(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[..., 1].mean()))

    def summary(self) -> dict[str, Any]:
        total = self.color_hist.sum(axis=1, keepdims=True)
        hist = self.color_hist / np.maximum(total, 1)
        return {
            "frames": len(self.brightness),
            "resolution_hw": list(self.resolution) if self.resolution else None,
            "brightness": summary_quantiles(np.asarray(self.brightness)),
            "sharpness_laplacian_var": summary_quantiles(np.asarray(self.sharpness)),
            "saturation": summary_quantiles(np.asarray(self.saturation)),
            "channel_mean": [float((hist[c] * (np.arange(COLOR_BINS) * 8 + 4)).sum()) for c in range(3)],
            "color_hist": hist.tolist(),
        }


@dataclass
class DepthAccumulator:
    """Fixed-size running statistics of one side's depth frames (valid pixels, depth inside the box)."""

    range_mm: tuple[float, float]  # encodable range: readings at either end are invalid
    hist_range_mm: tuple[float, float]  # histogram of all valid pixels
    box_range_mm: tuple[float, float]  # histogram of the valid pixels inside the workspace box
    valid_fraction: list[float] = field(default_factory=list)
    box_fraction: list[float] = field(default_factory=list)
    hist_all: np.ndarray = field(default_factory=lambda: np.zeros(DEPTH_BINS))
    hist_box: np.ndarray = field(default_factory=lambda: np.zeros(DEPTH_BINS))
    median_mm: list[float] = field(default_factory=list)

    def add(self, depth_mm: np.ndarray, valid: np.ndarray, in_box: np.ndarray | None) -> None:
        self.valid_fraction.append(float(valid.mean()))
        values = depth_mm[valid]
        self.hist_all += np.histogram(values, bins=DEPTH_BINS, range=self.hist_range_mm)[0]
        if values.size:
            self.median_mm.append(float(np.median(values)))
        if in_box is not None:
            inside = valid & in_box
            self.box_fraction.append(float(inside.mean()))
            self.hist_box += np.histogram(depth_mm[inside], bins=DEPTH_BINS, range=self.box_range_mm)[0]

    def summary(self) -> dict[str, Any]:
        return {
            "frames": len(self.valid_fraction),
            "encodable_range_mm": [self.range_mm[0], self.range_mm[1] if np.isfinite(self.range_mm[1]) else None],
            "valid_fraction": summary_quantiles(np.asarray(self.valid_fraction)),
            "in_box_fraction": summary_quantiles(np.asarray(self.box_fraction)) if self.box_fraction else None,
            "median_depth_mm": summary_quantiles(np.asarray(self.median_mm)),
            "hist_all_edges_mm": np.linspace(*self.hist_range_mm, DEPTH_BINS + 1).tolist(),
            "hist_all": (self.hist_all / max(self.hist_all.sum(), 1)).tolist(),
            "hist_box_edges_mm": np.linspace(*self.box_range_mm, DEPTH_BINS + 1).tolist(),
            "hist_box": (self.hist_box / max(self.hist_box.sum(), 1)).tolist() if self.box_fraction else None,
        }




class WorkspaceBox:
    """An axis-aligned box in the camera frame and the test "which pixels' 3-D points fall inside it".

    Points come from back-projecting depth with the pinhole intrinsics ``K`` (OpenCV convention:
    x right, y down, z forward), scaled when the depth frame is not the calibrated size.
    """

    def __init__(self, lo_m: np.ndarray, hi_m: np.ndarray, K: np.ndarray | None, calib_hw: tuple[int, int] | None):
        self.lo = np.asarray(lo_m, dtype=np.float64)
        self.hi = np.asarray(hi_m, dtype=np.float64)
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self.calib_hw = calib_hw
        self._rays: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def _ray_grid(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        if (h, w) not in self._rays:
            K = self.K.copy()
            if self.calib_hw is not None and tuple(self.calib_hw) != (h, w):
                K[0] *= w / self.calib_hw[1]
                K[1] *= h / self.calib_hw[0]
            u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            self._rays[(h, w)] = ((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
        return self._rays[(h, w)]

    def mask(self, depth_mm: np.ndarray) -> np.ndarray:
        """Pixels whose point lies inside the box (only the depth range when no intrinsics are known)."""
        z = depth_mm.astype(np.float64) / 1000.0
        inside = (z >= self.lo[2]) & (z <= self.hi[2])
        if self.K is None:
            return inside
        rx, ry = self._ray_grid(*depth_mm.shape)
        x, y = rx * z, ry * z
        return inside & (x >= self.lo[0]) & (x <= self.hi[0]) & (y >= self.lo[1]) & (y <= self.hi[1])

    def as_dict(self) -> dict[str, Any]:
        return {"min_m": self.lo.tolist(), "max_m": self.hi.tolist(), "uses_intrinsics": self.K is not None}
