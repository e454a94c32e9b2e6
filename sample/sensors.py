"""RGB-D sensor effects applied to clean renders: colour noise, JPEG, depth noise that grows with distance, holes.

The model follows what an Intel RealSense D4xx global camera hands a recorder: colour with
signal-dependent noise (JPEG artefacts come from the writer when the rig stores compressed images); depth whose
error grows with the square of the distance (stereo triangulation), holes along depth
discontinuities (occlusion shadow to the left of near objects, since depth is computed from
the left imager) and at grazing angles, a sprinkle of dropouts, and nothing beyond the range.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

RGB_READ_NOISE = 1.5
"""Std (8-bit levels) of the signal-independent part of the colour noise."""
RGB_SHOT_NOISE = 0.02
"""Variance per 8-bit level of the signal-dependent (shot) part: sigma^2 = read^2 + shot * I."""

DEPTH_NOISE_PER_M2 = 0.003
"""Depth noise std = DEPTH_NOISE_PER_M2 * z^2 (m): 3 mm at 1 m, 12 mm at 2 m (D4xx-like)."""
DEPTH_MIN_M = 0.2
DEPTH_MAX_M = 6.0
DEPTH_EDGE_REL = 0.03
"""A jump to a neighbour of more than this fraction of the depth (and at least 2 cm) is a discontinuity."""
DEPTH_SHADOW_PX = 3
"""Width of the invalid band left of a near object's edge (occlusion shadow of the stereo pair)."""
DEPTH_GRAZING_COS = 0.12
"""Surfaces seen more obliquely than this (|cos| between ray and normal) give no reading."""
DEPTH_DROPOUT_FRAC = 0.003
_DROPOUT_Z = 2.748
"""Standard-normal quantile of 1 - DEPTH_DROPOUT_FRAC (scipy.stats.norm.ppf(0.997))."""
JPEG_QUALITY = 90
"""Quality of the rig's compressed colour topic (RealSense ROS driver default-ish)."""


class NoisePool:
    """A pool of standard-normal samples that frames slice at random offsets.

    Drawing 700k fresh normals per frame costs more than all the rest of the colour model; a
    slice of a 4M-sample pool at a random offset is free and, to the eye and to any statistic a
    pipeline computes, just as random (no two frames share an offset in practice).
    """

    def __init__(self, rng: np.random.Generator, size: int = 1 << 22) -> None:
        self.samples = rng.standard_normal(size, dtype=np.float32)

    def take(self, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
        """Standard normals of ``shape`` (a read-only view into the pool)."""
        n = int(np.prod(shape))
        offset = int(rng.integers(0, self.samples.size - n))
        return self.samples[offset:offset + n].reshape(shape)


_RGB_SIGMA_LUT = np.sqrt(RGB_READ_NOISE**2 + RGB_SHOT_NOISE * np.arange(256, dtype=np.float32)).astype(np.float32)


def add_rgb_noise(rgb: np.ndarray, noise: NoisePool, rng: np.random.Generator) -> np.ndarray:
    """Signal-dependent Gaussian noise (sigma from a per-level table) and a small exposure wobble, back to uint8."""
    gain = np.float32(1.0 + rng.normal(0.0, 0.01))  # auto-exposure never settles exactly
    noisy = rgb.astype(np.float32) * gain
    noisy += _RGB_SIGMA_LUT[rgb] * noise.take(rgb.shape, rng)
    noisy += 0.5
    return np.clip(noisy, 0, 255).astype(np.uint8)


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_RIGHT = np.ones((1, DEPTH_SHADOW_PX + 1), np.uint8)


def depth_discontinuity_holes(depth_m: np.ndarray) -> np.ndarray:
    """Pixels (H, W) bool on the far side of a depth discontinuity, widened into a stereo shadow.

    A pixel is lost when a 4-neighbour is nearer by more than the jump threshold, and also when
    anything within ``DEPTH_SHADOW_PX`` pixels to its right is: the left imager sees that strip
    of background, the right one does not, so stereo matching has nothing to match there.
    """
    z = depth_m.astype(np.float32)
    valid = z > 0
    zz = np.where(valid, z, np.float32(1e3))  # empty pixels never count as the nearer side
    near4 = cv2.erode(zz, _CROSS, borderType=cv2.BORDER_REPLICATE)
    # anchor (0, 0): min over this pixel and the DEPTH_SHADOW_PX pixels to its right
    near_right = cv2.erode(zz, _RIGHT, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    near = np.minimum(near4, near_right)
    return valid & (z - near > np.maximum(np.float32(0.02), np.float32(DEPTH_EDGE_REL) * near))


@functools.lru_cache(maxsize=4)
def _unit_rays(K_flat: tuple[float, ...], h: int, w: int) -> np.ndarray:
    """(H, W, 3) unit viewing rays ((u - cx) / fx, (v - cy) / fy, 1) / norm of a pinhole camera."""
    fx, cx, fy, cy = K_flat[0], K_flat[2], K_flat[4], K_flat[5]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = np.stack([(xs - cx) / fx, (ys - cy) / fy, np.ones_like(xs)], axis=-1)
    return (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)


def add_depth_noise(depth_m: np.ndarray, normal_camera: np.ndarray, K: np.ndarray, noise: NoisePool,
                    rng: np.random.Generator) -> np.ndarray:
    """Noisy depth (H, W) float32 metres, 0 = no reading, from a clean render (0 = no hit).

    Noise std grows as z^2; half of it is spatially smooth (stereo matching errors come in
    patches), half per pixel. Holes: discontinuities (with shadow), grazing angles, dropouts, range.
    """
    h, w = depth_m.shape
    z = depth_m.astype(np.float32)
    valid = z > 0
    sigma = DEPTH_NOISE_PER_M2 * z * z
    white = noise.take((h, w), rng)
    coarse = rng.standard_normal((h // 8 + 1, w // 8 + 1), dtype=np.float32)
    smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    noisy = z + sigma * (0.7 * white + 0.7 * smooth)

    holes = depth_discontinuity_holes(z)
    rays = _unit_rays(tuple(np.asarray(K, dtype=np.float64).reshape(-1).tolist()), h, w)
    cos = np.abs(np.einsum("hwc,hwc->hw", rays, normal_camera.astype(np.float32)))
    holes |= valid & (cos < DEPTH_GRAZING_COS)
    holes |= noise.take((h, w), rng) > _DROPOUT_Z  # a normal sample beyond this is as rare as a dropout
    holes |= (z < DEPTH_MIN_M) | (z > DEPTH_MAX_M)
    out = np.where(valid & ~holes, noisy, 0.0).astype(np.float32)
    return np.maximum(out, 0.0)


def depth_to_16uc1(depth_m: np.ndarray) -> np.ndarray:
    """Millimetres as uint16 (RealSense's native format); 0 stays 0 (no reading)."""
    return np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)


def depth_to_32fc1(depth_m: np.ndarray) -> np.ndarray:
    """Metres as float32 with NaN for no reading (the other convention the contract allows)."""
    return np.where(depth_m > 0, depth_m, np.nan).astype(np.float32)
