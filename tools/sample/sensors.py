"""RGB-D sensor effects applied to clean renders: colour noise, JPEG, depth noise that grows with distance, holes.

The model follows what an Intel RealSense D4xx global camera hands a recorder: colour with
signal-dependent noise (JPEG artefacts come from the writer when the rig stores compressed images); depth whose
error grows with the square of the distance (stereo triangulation), holes along depth
discontinuities (occlusion shadow to the left of near objects, since depth is computed from
the left imager) and at grazing angles, a sprinkle of dropouts, and nothing beyond the range.

The hard sample (``--hard``, :data:`HARD_SENSOR`) adds two effects real stereo cameras also have:
a slight optical blur of the colour image (before the noise, as the lens comes before the pixel)
and "flying pixels" in depth, whose value lies between the near and the far side of an edge.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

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
RGB_BLUR_SIGMA_PX = 0.8
"""Std (px) of the Gaussian optical blur of the hard sample's colour (lens + demosaicing softness)."""
FLYING_PIXEL_FRAC = 0.35
"""Fraction of the pixels along depth edges (3x3 depth range over the discontinuity threshold) that
read a depth between the near and the far side instead of either (the hard sample's depth)."""
FLYING_PIXEL_MIX = (0.1, 0.9)
"""A flying pixel's depth is near + t * (far - near), t uniform in this range."""


@dataclass(frozen=True)
class SensorModel:
    """Which optional effects a camera adds on top of the default noise model (0 = off)."""

    blur_sigma_px: float = 0.0
    flying_pixel_frac: float = 0.0

    def describe(self) -> dict:
        """The model's constants, for ``info.json`` ``sensor_model``."""
        return {"rgb_blur_sigma_px": self.blur_sigma_px, "depth_flying_pixel_frac": self.flying_pixel_frac,
                "depth_flying_pixel_mix": list(FLYING_PIXEL_MIX) if self.flying_pixel_frac > 0 else None}


DEFAULT_SENSOR = SensorModel()
"""The default sample's camera: colour and depth noise, holes, no blur, no flying pixels."""
HARD_SENSOR = SensorModel(blur_sigma_px=RGB_BLUR_SIGMA_PX, flying_pixel_frac=FLYING_PIXEL_FRAC)
"""The hard sample's camera (recordings, reference and the teleop dataset alike)."""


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


def blur_rgb(rgb: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian optical blur of a uint8 image (returned as is for ``sigma_px`` <= 0)."""
    if sigma_px <= 0:
        return rgb
    return cv2.GaussianBlur(rgb, (0, 0), sigmaX=sigma_px, borderType=cv2.BORDER_REPLICATE)


_SQUARE = np.ones((3, 3), np.uint8)


def flying_pixels(depth_m: np.ndarray, frac: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (H, W) bool along depth edges chosen to fly, and their depth (H, W) float32 (0 elsewhere).

    An edge pixel has a 3x3 neighbourhood whose depth range exceeds the discontinuity threshold;
    ``frac`` of them read a depth interpolated between that neighbourhood's near and far values
    (stereo matching windows straddling the edge), at any fraction in :data:`FLYING_PIXEL_MIX`.
    """
    z = depth_m.astype(np.float32)
    valid = z > 0
    near = cv2.erode(np.where(valid, z, np.float32(1e3)), _SQUARE, borderType=cv2.BORDER_REPLICATE)
    far = cv2.dilate(z, _SQUARE, borderType=cv2.BORDER_REPLICATE)  # empty pixels (0) never win a max
    edge = valid & (far - near > np.maximum(np.float32(0.02), np.float32(DEPTH_EDGE_REL) * near))
    fly = edge & (rng.random(z.shape, dtype=np.float32) < frac)
    t = rng.uniform(*FLYING_PIXEL_MIX, size=int(fly.sum())).astype(np.float32)
    value = np.zeros_like(z)
    value[fly] = near[fly] + t * (far[fly] - near[fly])
    return fly, value


def add_depth_noise(depth_m: np.ndarray, normal_camera: np.ndarray, K: np.ndarray, noise: NoisePool,
                    rng: np.random.Generator, flying_pixel_frac: float = 0.0) -> np.ndarray:
    """Noisy depth (H, W) float32 metres, 0 = no reading, from a clean render (0 = no hit).

    Noise std grows as z^2; half of it is spatially smooth (stereo matching errors come in
    patches), half per pixel. Holes: discontinuities (with shadow), grazing angles, dropouts, range.
    ``flying_pixel_frac`` > 0 adds :func:`flying_pixels` (drawn after everything else, so the
    default model's draws and output are unchanged); they may fill discontinuity holes, as they do
    in real stereo depth.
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
    if flying_pixel_frac > 0:
        fly, value = flying_pixels(z, flying_pixel_frac, rng)
        fly &= (value >= DEPTH_MIN_M) & (value <= DEPTH_MAX_M)
        out[fly] = value[fly] + (sigma * 0.7 * white)[fly]
    return np.maximum(out, 0.0)


def degrade(rgb: np.ndarray, depth_m: np.ndarray, normal_camera: np.ndarray, K: np.ndarray, noise: NoisePool,
            rng: np.random.Generator, model: SensorModel = DEFAULT_SENSOR) -> tuple[np.ndarray, np.ndarray]:
    """A clean render through the camera: (noisy uint8 colour, noisy depth m); blur comes before noise.

    With :data:`DEFAULT_SENSOR` this is exactly ``add_rgb_noise`` then ``add_depth_noise`` (same draws).
    """
    out_rgb = add_rgb_noise(blur_rgb(rgb, model.blur_sigma_px), noise, rng)
    out_depth = add_depth_noise(depth_m, normal_camera, K, noise, rng, flying_pixel_frac=model.flying_pixel_frac)
    return out_rgb, out_depth


def depth_to_16uc1(depth_m: np.ndarray) -> np.ndarray:
    """Millimetres as uint16 (RealSense's native format); 0 stays 0 (no reading)."""
    return np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)


def depth_to_32fc1(depth_m: np.ndarray) -> np.ndarray:
    """Metres as float32 with NaN for no reading (the other convention the contract allows)."""
    return np.where(depth_m > 0, depth_m, np.nan).astype(np.float32)
