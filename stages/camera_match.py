"""Image/depth adaptor, step 5: make the pasted robot look like the recording camera saw it.

The rendered robot is cleaner than the camera: no sensor noise, no optical blur, and its depth has
none of the holes and flying pixels a stereo sensor produces at silhouettes. A classifier (or a
policy) tells the pasted robot from the real scene by exactly that. This module **estimates** those
properties from the episode's own recorded frames (the model's form is fixed, its values all come from
the data: no sensor settings are read) and applies them to the robot's pixels only.

Estimation (:func:`estimate_camera_model`, once per episode, on ``frames`` evenly spaced frames,
human/exoskeleton pixels excluded):

* **colour noise** sigma(I)^2 = read^2 + shot * I (8-bit levels): the residual of each frame against
  the per-pixel temporal median of static pixels (after removing the frame's exposure gain),
  binned by intensity; a clipped standard deviation per bin (robust to moving objects and exact
  for integer data, unlike a MAD), corrected for the median's own noise, then a non-negative
  weighted least-squares fit of the two terms;
* **colour blur** (Gaussian sigma in px beyond the pixel aperture): near-axis step edges fitted
  against templates "pixel box (x) Gaussian sigma (x) step at sub-pixel x0"; the median over edges;
* **depth noise** std = k * z^2 (m, z in m): as the colour noise, binned by depth, fitted through the
  origin; plus the fraction of its variance that is spatially smooth (from the residual's
  neighbour correlation; stereo matching errors come in patches);
* **depth holes at silhouettes**: on the static median depth, every pixel on the far side of a
  depth discontinuity is labelled with the direction and distance (1..``shadow_max_px``) of the
  nearer surface; P(no reading | direction, distance) over the frames, minus the background
  dropout rate. A stereo shadow shows as a wider band on one side (the left of near objects for a
  sensor matching from its left imager);
* **flying pixels**: the fraction of readings next to a discontinuity that lie between the two
  surfaces (mixed pixels).

Application (per frame, on the robot's pixels and the ring around them): :func:`apply_to_robot_rgb` blurs
the composited frame and adds the intensity-dependent noise, and writes only robot pixels back;
:func:`apply_to_robot_depth` adds the depth noise to robot pixels, then removes readings on the far
side of the robot's silhouettes (which may be scene pixels next to the robot: that is where a real
stereo shadow falls) and mixes a fraction of silhouette pixels. Randomness is per (episode, frame):
:func:`frame_rng`.

Cost, measured on the sample (640x360, two arms in view, two shared cores): ~1.2 ms colour and
~2.5-3 ms depth of CPU per frame, plus ~0.17 s per episode for the estimate (~1.3 ms a frame over
130 frames); ``camera_match.depth=false`` leaves the colour half.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import nnls
from scipy.special import ndtr

from stages.masks import bbox, dilate, median_nonzero

DIRECTIONS: dict[str, tuple[int, int]] = {"right": (0, 1), "left": (0, -1), "down": (1, 0), "up": (-1, 0)}
"""Where the nearer surface is, seen from a far-side pixel: ``right`` = the pixel is left of a near object."""

_CLIP_SIGMAS = 3.0
"""Residuals beyond this many sigmas are outliers (moving objects, a missed human pixel)."""
_NOISE_SUBSAMPLE = 2
"""Noise statistics on every 2nd pixel each way: a quarter of the cost, the same per-pixel variance."""
_RGB_BIN_LEVELS = 16
_DEPTH_BIN_MM = 100
_MIN_BIN_SAMPLES = 300
_MIN_STATIC_PX = 500
_MIN_HOLE_PROB = 0.05
"""Hole rates below this (beyond the dropout rate) are not applied at a distance."""
_MIN_EDGE_SAMPLES = 200
"""Pixel-frames a direction needs at the silhouettes for its own hole estimate (a quarter per distance)."""


@dataclass(frozen=True)
class CameraMatchConfig:
    """Camera matching options (``--visual-set camera_match.KEY=VALUE``).

    enabled: the whole step; color / depth: each half of it. frames: frames sampled for estimation
    (bounded memory and time). seed: mixed into the per-episode seed (which also depends on the
    episode's first frame, so two episodes get different noise). min_blur_px: estimated blur below
    this is treated as none (the estimator's own floor on sharp, noisy edges). human_margin_px:
    growth of the human mask before pixels count as static. shadow_max_px: how far from a
    discontinuity holes are looked for. jump_min_mm / jump_rel: a depth step bigger than
    max(jump_min_mm, jump_rel * z) between pixels is a discontinuity (estimation and application
    use the same rule). depth_noise_cell_px: correlation length of the smooth part of the depth noise.
    min_flying_frac: estimated flying-pixel rates below this are not applied (the estimator reads
    ~0.3-0.8 % on a sensor without any: noise tails and objects moved between frames).
    """

    enabled: bool = True
    color: bool = True
    depth: bool = True
    frames: int = 8
    seed: int = 0
    min_blur_px: float = 0.3
    human_margin_px: int = 4
    shadow_max_px: int = 6
    jump_min_mm: float = 25.0
    jump_rel: float = 0.04
    depth_noise_cell_px: int = 8
    min_flying_frac: float = 0.01


@dataclass
class CameraModel:
    """What the recording camera does to an image, as estimated from the recording (JSON-able).

    Colour: noise sigma(I) = sqrt(rgb_read_sigma^2 + rgb_shot_var * I) in 8-bit levels at intensity
    I, Gaussian blur rgb_blur_sigma_px. Depth: noise std = depth_noise_per_m2 * z^2 (m), of which
    depth_noise_smooth_frac of the variance is spatially smooth; depth_hole_prob[direction][k-1]: the
    probability (beyond depth_dropout_frac) that a far-side pixel whose nearer surface is k px away
    in that direction has no reading; depth_flying_frac: the fraction of pixels at a discontinuity
    that read a depth between the two surfaces. ``seed``: the episode's seed for :func:`frame_rng`.
    ``stats``: what the estimates rest on (bin tables, counts), for the run report.
    """

    rgb_read_sigma: float = 0.0
    rgb_shot_var: float = 0.0
    rgb_blur_sigma_px: float = 0.0
    depth_noise_per_m2: float = 0.0
    depth_noise_smooth_frac: float = 0.0
    depth_dropout_frac: float = 0.0
    depth_hole_prob: dict[str, list[float]] = field(default_factory=dict)
    depth_flying_frac: float = 0.0
    seed: int = 0
    stats: dict[str, Any] = field(default_factory=dict)

    def rgb_sigma(self, level: np.ndarray | float) -> np.ndarray:
        """Noise sigma (levels) at intensity ``level``."""
        lv = np.asarray(level, dtype=np.float64)
        return np.sqrt(np.maximum(self.rgb_read_sigma**2 + self.rgb_shot_var * lv, 0.0))

    def rgb_sigma_lut(self) -> np.ndarray:
        """(256,) float32 sigma per 8-bit level."""
        return self.rgb_sigma(np.arange(256)).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (rounded for the report); ``from_dict(to_dict())`` round-trips."""
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, float):
                out[k] = round(v, 6)
        out["depth_hole_prob"] = {d: [round(float(p), 4) for p in ps] for d, ps in self.depth_hole_prob.items()}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CameraModel:
        """From :meth:`to_dict`'s data (unknown keys ignored: a report written by a later version)."""
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def episode_seed(first_rgb: np.ndarray, seed: int = 0) -> int:
    """A seed from the episode's content (a strided sample of its first frame) and ``seed``:
    reruns give the same noise, two episodes different noise."""
    sample = np.ascontiguousarray(np.asarray(first_rgb)[::17, ::13])
    return int(zlib.crc32(sample.tobytes()) ^ (int(seed) & 0xFFFFFFFF))


def frame_rng(model: CameraModel, index: int, stream: int = 0) -> np.random.Generator:
    """The generator for frame ``index`` of the episode ``model`` was estimated on; ``stream`` separates
    colour (1) from depth (2), so switching one half off leaves the other's noise identical."""
    return np.random.default_rng([int(model.seed), int(index), int(stream)])


# ----------------------------------------------------------------------------------------------
# Robust statistics


def clipped_sigma(residuals: np.ndarray, iterations: int = 3) -> float:
    """Std of the Gaussian core of ``residuals`` (zero-centred): MAD start, then std within
    +-3 sigma, rescaled for the truncation. Exact for integer-valued data (a MAD is not)."""
    r = np.asarray(residuals, dtype=np.float64).ravel()
    if r.size < 2:
        return float("nan")
    s = 1.4826 * float(np.median(np.abs(r)))
    if s <= 0:
        s = float(np.std(r))
    c = _CLIP_SIGMAS
    trunc = 1.0 - 2.0 * c * math.exp(-0.5 * c * c) / math.sqrt(2 * math.pi) / (2.0 * float(ndtr(c)) - 1.0)
    for _ in range(iterations):
        core = r[np.abs(r) <= c * max(s, 0.5)]  # floor: integer data with sigma < 0.5 would clip to 0
        if core.size < 2:
            break
        s = float(np.sqrt(np.mean(core * core) / trunc))
    return s


@functools.lru_cache(maxsize=32)
def median_residual_factor(k: int) -> float:
    """clipped_sigma(x_0 - median(x_0..x_{k-1})) for unit Gaussians: residuals against a k-frame median
    are this much smaller (x_0 pulls its own median) or larger (the median's noise) than sigma."""
    if k < 2:
        return 1.0
    x = np.random.default_rng(12345).standard_normal((40000, k))
    return clipped_sigma(x[:, 0] - np.median(x, axis=1))


# ----------------------------------------------------------------------------------------------
# Colour noise


def estimate_rgb_noise(frames: np.ndarray, static: np.ndarray, max_px: int = 8000
                       ) -> tuple[float, float, dict[str, Any]]:
    """(read sigma, shot variance per level, stats) from (K, H, W, 3) uint8 frames of a scene that is
    static at ``static`` (H, W) bool (pixels free of the human in every frame; objects may still move:
    their residuals are outliers). Each frame's exposure gain is divided out first; at most ``max_px``
    pixels (evenly spread) are used."""
    k = frames.shape[0]
    idx = np.flatnonzero(static.ravel())
    if idx.size > max_px:  # evenly thinned: the bins stay well filled, the cost stays small
        idx = idx[np.linspace(0, idx.size - 1, max_px).round().astype(np.int64)]
    if k < 3 or idx.size < _MIN_STATIC_PX:
        return 0.0, 0.0, {"reason": f"{k} frames, {idx.size} static px"}
    px = frames.reshape(k, -1, 3)[:, idx, :].astype(np.float32)  # (K, P, 3)
    med = np.median(px, axis=0)  # (P, 3)
    mid = (med > 32) & (med < 224)
    gains = np.array([float(np.median(px[t][mid] / med[mid])) if mid.any() else 1.0 for t in range(k)])
    resid = px - gains[:, None, None] * med[None]
    level = np.broadcast_to(med[None], resid.shape)
    bins = np.clip((level / _RGB_BIN_LEVELS).astype(np.int32), 0, 256 // _RGB_BIN_LEVELS - 1).ravel()
    r = resid.ravel()
    factor = median_residual_factor(k)
    centres, sigmas, counts = [], [], []
    order = np.argsort(bins, kind="stable")
    edges = np.searchsorted(bins[order], np.arange(256 // _RGB_BIN_LEVELS + 1))
    lv = level.ravel()
    for b in range(256 // _RGB_BIN_LEVELS):
        sel = order[edges[b]:edges[b + 1]]
        if sel.size < _MIN_BIN_SAMPLES:
            continue
        centres.append(float(np.mean(lv[sel])))
        sigmas.append(clipped_sigma(r[sel]) / factor)
        counts.append(int(sel.size))
    stats: dict[str, Any] = {"frames": k, "static_px": int(idx.size),
                             "exposure_gain_sd": round(float(np.std(gains)), 5),
                             "table": [[round(c, 1), round(s, 3), n]
                                       for c, s, n in zip(centres, sigmas, counts, strict=True)]}
    if not centres:
        return 0.0, 0.0, {**stats, "reason": "no intensity bin had enough samples"}
    c = np.asarray(centres)
    v = np.asarray(sigmas) ** 2
    n = np.asarray(counts, dtype=np.float64)
    # weights 1/var(v_hat) ~ n / v^2: a variance estimate's spread grows with the variance
    w = np.sqrt(n) / np.maximum(v, 1e-3)
    if len(c) == 1:
        return float(np.sqrt(v[0])), 0.0, stats
    coef, _ = nnls(np.stack([np.ones_like(c), c], axis=1) * w[:, None], v * w)
    return float(np.sqrt(coef[0])), float(coef[1]), stats


# ----------------------------------------------------------------------------------------------
# Colour blur

_PROFILE_HALF = 5
"""Edge profiles are 2 * 5 samples across the edge."""
_BLUR_SIGMAS = np.round(np.arange(0.0, 2.501, 0.05), 3)
_EDGE_OFFSETS = np.round(np.arange(-0.5, 0.501, 0.05), 3)


def edge_template(sigma_px: float, x0_px: float, half: int = _PROFILE_HALF) -> np.ndarray:
    """(2*half,) samples of a unit step at ``x0_px`` (0 = the boundary between the middle two pixels),
    integrated over each pixel's width, then blurred by the sampled Gaussian kernel of ``sigma_px``
    (what ``cv2.GaussianBlur`` does): the family the application can reproduce, since it blurs a
    point-sampled render (an edge at a pixel boundary, x0 = 0) with exactly that kernel."""
    r = int(math.ceil(4 * sigma_px)) if sigma_px > 1e-6 else 0
    x = np.arange(-half - r, half + r) + 0.5  # pixel centres, widened by the kernel's radius
    step = np.clip(x + 0.5 - x0_px, 0.0, 1.0)  # the fraction of each pixel beyond the edge
    if r == 0:
        return step
    j = np.arange(-r, r + 1)
    kernel = np.exp(-0.5 * (j / sigma_px) ** 2)
    return np.convolve(step, kernel / kernel.sum(), mode="valid")


@functools.lru_cache(maxsize=2)
def _templates(half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centred unit-norm templates (M, 2*half), their norms before normalising (M,), their sigmas (M,)."""
    rows, sig = [], []
    for s in _BLUR_SIGMAS:
        for x0 in _EDGE_OFFSETS:
            rows.append(edge_template(float(s), float(x0), half))
            sig.append(float(s))
    t = np.asarray(rows)
    t -= t.mean(axis=1, keepdims=True)
    norms = np.linalg.norm(t, axis=1)
    return t / norms[:, None], norms, np.asarray(sig)


def _edge_profiles(gray: np.ndarray, exclude: np.ndarray | None, min_step: float, axis: int) -> np.ndarray:
    """(P, 2*half) profiles across near-axis edges (``axis`` 1: along rows, vertical edges)."""
    g = gray if axis == 1 else gray.T
    ex = None if exclude is None else (exclude if axis == 1 else exclude.T)
    half = _PROFILE_HALF
    d = np.diff(g, axis=1)  # d[:, j] = g[:, j + 1] - g[:, j]: the boundary right of pixel j
    ad = np.abs(d)
    # the gradient across the other axis at the same boundary, for the orientation test
    other = np.abs(np.gradient(g, axis=0))
    other = np.maximum(other[:, 1:], other[:, :-1])
    peak = ad >= min_step
    for s in (1, 2):  # a local maximum of |d| within +-2 boundaries: one profile per edge per row
        peak[:, s:] &= ad[:, s:] >= ad[:, :-s]
        peak[:, :-s] &= ad[:, :-s] > ad[:, s:]
    peak &= other <= 0.25 * ad
    peak[:, :half - 1] = False
    peak[:, d.shape[1] - half + 1:] = False
    rows, cols = np.nonzero(peak)
    if rows.size == 0:
        return np.zeros((0, 2 * half), np.float32)
    offs = np.arange(-half + 1, half + 1)
    win_cols = cols[:, None] + offs[None]
    if ex is not None:
        keep = ~ex[rows[:, None], win_cols].any(axis=1)
        rows, win_cols = rows[keep], win_cols[keep]
    return g[rows[:, None], win_cols].astype(np.float32)


def fit_edge_profiles(profiles: np.ndarray, min_contrast: float = 30.0, min_r2: float = 0.97
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Best template per profile: (blur sigma px, contrast levels) of the profiles that are clean
    steps (R^2 >= ``min_r2`` and |contrast| >= ``min_contrast``)."""
    if len(profiles) == 0:
        return np.zeros(0), np.zeros(0)
    t, norms, sig = _templates(profiles.shape[1] // 2)
    pc = profiles - profiles.mean(axis=1, keepdims=True)
    energy = np.einsum("ij,ij->i", pc, pc)
    proj = pc @ t.T  # (P, M)
    best = np.argmax(proj * proj, axis=1)
    coef = proj[np.arange(len(pc)), best]
    r2 = coef * coef / np.maximum(energy, 1e-9)
    contrast = coef / norms[best]
    ok = (r2 >= min_r2) & (np.abs(contrast) >= min_contrast)
    return sig[best][ok], contrast[ok]


def estimate_blur_sigma(gray_frames: list[np.ndarray], exclude: list[np.ndarray] | None = None,
                        min_contrast: float = 30.0, max_profiles: int = 2000) -> tuple[float, dict[str, Any]]:
    """Gaussian blur sigma (px) of the camera from near-axis step edges in grey frames (H, W); pixels
    in ``exclude`` (H, W) bool are not used. Returns (median sigma over edges, stats)."""
    profiles = []
    for i, g in enumerate(gray_frames):
        gf = np.asarray(g, dtype=np.float32)
        ex = None if exclude is None else exclude[i]
        for axis in (1, 0):
            profiles.append(_edge_profiles(gf, ex, min_step=min_contrast / 6.0, axis=axis))
    p = np.concatenate(profiles) if profiles else np.zeros((0, 2 * _PROFILE_HALF), np.float32)
    if len(p) > max_profiles:  # evenly thinned (deterministic), not the sharpest kept: that would bias
        p = p[np.linspace(0, len(p) - 1, max_profiles).round().astype(int)]
    sig, contrast = fit_edge_profiles(p, min_contrast)
    stats: dict[str, Any] = {"candidates": int(len(p)), "edges": int(sig.size)}
    if sig.size < 20:
        return 0.0, {**stats, "reason": "too few clean step edges"}
    q25, q50, q75 = np.percentile(sig, [25, 50, 75])
    stats["sigma_px_quartiles"] = [round(float(q25), 3), round(float(q50), 3), round(float(q75), 3)]
    return float(q50), stats


# ----------------------------------------------------------------------------------------------
# Depth noise

@functools.lru_cache(maxsize=8)
def _smooth_field_stats(cell_px: int) -> tuple[float, float]:
    """(variance, correlation at lag ``_NOISE_SUBSAMPLE`` px) of :func:`_smooth_field` before its
    normalisation, by simulation (fixed seed)."""
    rng = np.random.default_rng(54321)
    f = _smooth_field_raw((256, 256), cell_px, rng)
    f -= f.mean()
    lag = _NOISE_SUBSAMPLE
    corr = float(np.mean(f[:, lag:] * f[:, :-lag]) / np.mean(f * f))
    return float(np.var(f)), corr


def _smooth_field_raw(shape: tuple[int, int], cell_px: int, rng: np.random.Generator, scale: float = 1.0
                      ) -> np.ndarray:
    h, w = shape
    coarse = rng.standard_normal((h // cell_px + 3, w // cell_px + 3)).astype(np.float32)
    coarse *= np.float32(scale)  # on the grid, not on every interpolated pixel
    big = cv2.resize(coarse, ((coarse.shape[1] - 1) * cell_px, (coarse.shape[0] - 1) * cell_px),
                     interpolation=cv2.INTER_LINEAR)
    oy, ox = int(rng.integers(0, cell_px)), int(rng.integers(0, cell_px))  # random phase of the grid
    return big[oy:oy + h, ox:ox + w]


def smooth_field(shape: tuple[int, int], cell_px: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """Spatially smooth Gaussian noise (H, W) float32 of std ``scale``: a random grid of ``cell_px``
    spacing, bilinearly interpolated (one small draw and one resize: cheap enough per frame)."""
    var, _ = _smooth_field_stats(cell_px)
    return _smooth_field_raw(shape, cell_px, rng, scale / math.sqrt(var))


def estimate_depth_noise(depth_frames_mm: np.ndarray, static: np.ndarray, cell_px: int = 8
                         ) -> tuple[float, float, dict[str, Any]]:
    """(k in std = k * z^2 (m), smooth variance fraction, stats) from (K, H, W) uint16 depth frames
    of a scene static at ``static`` (H, W) bool; only pixels valid in every frame count."""
    k = depth_frames_mm.shape[0]
    st = static[::_NOISE_SUBSAMPLE, ::_NOISE_SUBSAMPLE]
    sub = depth_frames_mm[:, ::_NOISE_SUBSAMPLE, ::_NOISE_SUBSAMPLE]
    ok = st & (sub > 0).all(axis=0)
    if k < 3 or ok.sum() < _MIN_STATIC_PX:
        return 0.0, 0.0, {"reason": f"{k} frames, {int(ok.sum())} static valid px"}
    med = median_nonzero(sub).astype(np.float32)
    # a discontinuity's pixels mix two surfaces from frame to frame: not noise of either
    grad = np.maximum(np.abs(np.gradient(med, axis=0)), np.abs(np.gradient(med, axis=1)))
    ok &= grad < 0.02 * med + 10.0
    factor = median_residual_factor(k)
    resid = sub.astype(np.float32) - med[None]  # (K, h, w)
    z = med[ok]
    bins = (z // _DEPTH_BIN_MM).astype(np.int32)
    r = resid[:, ok]  # (K, P)
    table = []
    for b in np.unique(bins):
        sel = bins == b
        if sel.sum() * k < _MIN_BIN_SAMPLES:
            continue
        s = clipped_sigma(r[:, sel]) / factor
        table.append((float(np.mean(z[sel])), s, int(sel.sum() * k)))
    stats: dict[str, Any] = {"frames": k, "static_px": int(ok.sum()),
                             "table": [[round(zz, 0), round(s, 3), n] for zz, s, n in table]}
    if not table:
        return 0.0, 0.0, {**stats, "reason": "no depth bin had enough samples"}
    zt = np.array([t[0] for t in table]) / 1000.0
    st_m = np.array([t[1] for t in table]) / 1000.0
    n = np.array([t[2] for t in table], dtype=np.float64)
    # std = k z^2: least squares through the origin, each bin weighted by count / std^2 (relative error)
    w = n / np.maximum(st_m, 1e-6) ** 2
    kz = float(np.sum(w * st_m * zt**2) / np.sum(w * zt**4))
    # spatial correlation of the normalised residuals at the subsampled grid's lag (2 px)
    sig = np.maximum(kz * (med / 1000.0) ** 2 * 1000.0, 0.3)
    zr = resid / sig[None]
    pair = ok[:, 1:] & ok[:, :-1]
    a, b = zr[:, :, 1:][:, pair], zr[:, :, :-1][:, pair]
    core = (np.abs(a) < _CLIP_SIGMAS) & (np.abs(b) < _CLIP_SIGMAS)
    norm = float(np.sqrt(np.mean(a[core] ** 2) * np.mean(b[core] ** 2))) if core.any() else 0.0
    corr = float(np.mean(a[core] * b[core])) / norm if norm > 0 else 0.0
    _, rho_smooth = _smooth_field_stats(cell_px)
    frac = float(np.clip(corr / rho_smooth, 0.0, 1.0))
    stats["neighbour_corr_2px"] = round(corr, 4)
    return kz, frac, stats


# ----------------------------------------------------------------------------------------------
# Depth discontinuities: holes and flying pixels


_FAR = np.float32(1e9)
"""Depth given to pixels without a reading when looking for nearer neighbours: they are never nearer."""


def _shift(a: np.ndarray, dy: int, dx: int, fill: float) -> np.ndarray:
    """b[y, x] = a[y + dy, x + dx] (``fill`` outside)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
    xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
    out[yd, xd] = a[ys, xs]
    return out


def jump_limit_mm(z_mm: np.ndarray, jump_min_mm: float, jump_rel: float) -> np.ndarray:
    """A neighbour nearer than this (mm) is across a discontinuity from a pixel at ``z_mm``.

    "z - z_q > max(jump_min, jump_rel * z_q)" solved for z_q: the limit depends on this pixel only,
    so "any nearer pixel within k" is one running minimum (an erosion) compared with it.
    """
    z = z_mm.astype(np.float32, copy=False)
    return np.minimum(z - np.float32(jump_min_mm), z * np.float32(1.0 / (1.0 + jump_rel)))


def nearer_distance(depth_mm: np.ndarray, direction: str, max_px: int, jump_min_mm: float, jump_rel: float,
                    involve: np.ndarray | None = None, where: np.ndarray | None = None) -> np.ndarray:
    """(H, W) int8: the smallest k in 1..max_px such that the pixel k px away in ``direction`` is
    nearer by more than the jump threshold (0 = none). 0-depth pixels are neither side. With
    ``involve`` (H, W) bool, only pairs where at least one of the two pixels is in it count (checked
    at that smallest k); ``where`` (H, W) bool: only these pixels are looked at."""
    z = depth_mm.astype(np.float32)
    h, w = z.shape
    zz = np.where(z > 0, z, _FAR)
    limit = jump_limit_mm(z, jump_min_mm, jump_rel)
    dy, dx = DIRECTIONS[direction]
    # running minimum over this pixel and the next max_px in the direction (this pixel never passes)
    size = (1, 1 + max_px) if dy else (1 + max_px, 1)  # cv2 sizes are (width, height)
    kernel = np.ones((size[1], size[0]), np.uint8)
    anchor = (0 if dx >= 0 else max_px, 0) if dx else (0, 0 if dy >= 0 else max_px)
    run_min = cv2.erode(zz, kernel, anchor=anchor, borderType=cv2.BORDER_CONSTANT, borderValue=float(_FAR))
    cand = (z > 0) & (run_min < limit)
    if where is not None:
        cand &= where
    out = np.zeros((h, w), np.int8)
    ys, xs = np.nonzero(cand)
    lim = limit[ys, xs]
    todo = np.ones(ys.size, bool)
    for k in range(1, max_px + 1):
        qy, qx = ys + dy * k, xs + dx * k
        inside = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
        qyc, qxc = np.clip(qy, 0, h - 1), np.clip(qx, 0, w - 1)
        hit = todo & inside & (zz[qyc, qxc] < lim)
        if involve is not None:
            ok = involve[ys[hit], xs[hit]] | involve[qyc[hit], qxc[hit]]
            sel = np.flatnonzero(hit)
            out[ys[sel[ok]], xs[sel[ok]]] = k
        else:
            out[ys[hit], xs[hit]] = k
        todo &= ~hit
        if not todo.any():
            break
    return out


def _fill_holes_far(depth_mm: np.ndarray, radius_px: int) -> np.ndarray:
    """Zeros replaced by the farthest reading within ``radius_px`` (a stereo hole is background)."""
    k = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    far = cv2.dilate(depth_mm, k)
    return np.where(depth_mm > 0, depth_mm, far)


def estimate_depth_edges(depth_frames_mm: np.ndarray, exclude: np.ndarray, noise_per_m2: float,
                         config: CameraMatchConfig) -> tuple[dict[str, list[float]], float, float, dict[str, Any]]:
    """(hole probability per direction and distance beyond the dropout rate, dropout rate, flying-pixel
    fraction, stats) from (K, H, W) uint16 frames; ``exclude`` (K, H, W) bool: pixels not to use
    (the grown human mask) per frame."""
    kf, h, w = depth_frames_mm.shape
    r_max = config.shadow_max_px
    masked = np.where(exclude, np.uint16(0), depth_frames_mm)
    med = median_nonzero(masked)
    # a reading seen in a minority of the frames (a thin rim, a speck) is no surface to measure holes against
    n_valid = np.count_nonzero(masked, axis=0)
    n_seen = kf - np.count_nonzero(exclude, axis=0)
    med[2 * n_valid < n_seen] = 0
    clean = _fill_holes_far(med, r_max).astype(np.float32)
    dist = {d: nearer_distance(clean, d, r_max, config.jump_min_mm, config.jump_rel) for d in DIRECTIONS}
    # category per pixel: 0 interior (no discontinuity within r_max), 1 + i*r_max + (k-1) for direction
    # i at distance k when exactly one direction applies, -1 ambiguous (corners) or no depth
    n_dir = np.zeros((h, w), np.int8)
    code = np.zeros((h, w), np.int32)
    # the nearer surface's pixel of each far-side pixel: it must be there in a frame for the frame to count
    ys, xs = np.mgrid[0:h, 0:w].astype(np.int32)
    qy, qx = ys.copy(), xs.copy()
    for i, (d, (dy, dx)) in enumerate(DIRECTIONS.items()):
        has = dist[d] > 0
        n_dir += has
        k = dist[d].astype(np.int32)
        code = np.where(has, 1 + i * r_max + k - 1, code)
        qy = np.where(has, ys + dy * k, qy)
        qx = np.where(has, xs + dx * k, qx)
    # interior = far from any discontinuity (also from the near side, where holes may be too)
    near_side = np.zeros((h, w), bool)
    for d, (dy, dx) in DIRECTIONS.items():
        near_side |= _shift(dist[d] == 1, -dy, -dx, False)
    grown_edge = dilate(near_side | (n_dir > 0), r_max)
    code = np.where(n_dir > 1, -1, code)
    code = np.where((n_dir == 0) & grown_edge, -1, code)
    code = np.where(clean > 0, code, -1)
    # pixels with no reading in any frame are out of range or at grazing angles, not edge holes
    code = np.where(med > 0, code, np.where(n_dir == 1, code, -1))
    n_codes = 1 + 4 * r_max
    sig_mm = noise_per_m2 * (clean / 1000.0) ** 2 * 1000.0
    margin = 4.0 * sig_mm + 5.0
    # flying pixels: 1-px neighbours across a discontinuity, both sides
    far1 = np.zeros((h, w), bool)
    for d in DIRECTIONS:
        far1 |= dist[d] == 1
    edge1 = far1 | near_side
    # the two surfaces at an edge pixel: the nearest and farthest of it and its 4-neighbours
    lo, hi = clean.copy(), clean.copy()
    for dy, dx in DIRECTIONS.values():
        nb = _shift(clean, dy, dx, 0.0)
        nb_ok = nb > 0
        lo = np.where(nb_ok, np.minimum(lo, nb), lo)
        hi = np.where(nb_ok, np.maximum(hi, nb), hi)
    # the frames are read at these pixels only: every edge-category pixel and edge pixel, and the
    # interior (the dropout rate) on a sparse grid
    sparse = np.zeros((h, w), bool)
    sparse[::3, ::3] = True
    idx = np.flatnonzero(((code > 0) | ((code == 0) & sparse)).ravel())
    c_idx = code.ravel()[idx]
    q_idx = (qy * w + qx).ravel()[idx]
    cq, mq = clean.ravel()[q_idx], margin.ravel()[q_idx]
    f_idx = np.flatnonzero((edge1 & (clean > 0)).ravel())
    f_lo = (lo + margin).ravel()[f_idx]
    f_hi = (hi - margin).ravel()[f_idx]
    # "something moved here" is judged on a half-resolution grid (it is grown by r_max anyway), away
    # from the edges, where a flying pixel also reads something else
    clean2 = clean[::2, ::2]
    moved_thr2 = (margin + 0.05 * clean)[::2, ::2]
    calm2 = ~dilate(edge1, 1)[::2, ::2] & (clean2 > 0)
    ys_i, xs_i = np.divmod(idx, w)
    ys_f, xs_f = np.divmod(f_idx, w)
    seen = np.zeros(n_codes)
    lost = np.zeros(n_codes)
    fly_n = fly_hit = 0
    for t in range(kf):
        d_t = depth_frames_mm[t]
        d2 = d_t[::2, ::2].astype(np.float32)
        # a toy the human carried: its edges are not the static scene's
        changed = calm2 & (d2 > 0) & (np.abs(d2 - clean2) > moved_thr2)
        bad2 = dilate(exclude[t][::2, ::2] | changed, r_max // 2 + 1)
        flat = d_t.ravel()
        v = flat[idx].astype(np.float32)
        dq = flat[q_idx].astype(np.float32)
        # an object that was at the near side in most frames may be gone (carried away) in this one
        present = (c_idx == 0) | ((dq > 0) & (np.abs(dq - cq) <= mq))
        use = present & ~bad2[ys_i // 2, xs_i // 2]
        seen += np.bincount(c_idx[use], minlength=n_codes)
        lost += np.bincount(c_idx[use], weights=(v[use] == 0).astype(np.float64), minlength=n_codes)
        fv = flat[f_idx].astype(np.float32)
        fu = (fv > 0) & ~bad2[ys_f // 2, xs_f // 2]
        fly_n += int(fu.sum())
        fly_hit += int((fu & (fv > f_lo) & (fv < f_hi)).sum())
    base = float(lost[0] / seen[0]) if seen[0] > 0 else 0.0
    probs: dict[str, list[float]] = {}
    counts: dict[str, list[int]] = {}
    for i, d in enumerate(DIRECTIONS):
        ps, ns = [], []
        for k in range(1, r_max + 1):
            j = 1 + i * r_max + k - 1
            raw = lost[j] / seen[j] if seen[j] >= _MIN_EDGE_SAMPLES // 4 else 0.0
            ps.append(float(max(0.0, (raw - base) / max(1.0 - base, 1e-6))))
            ns.append(int(seen[j]))
        probs[d], counts[d] = ps, ns
    # stereo baselines are horizontal: up and down behave alike, so a vertical direction the scene
    # has too few examples of borrows the other's estimate (left and right are never mirrored)
    borrowed = []
    for a, b in (("up", "down"), ("down", "up")):
        if sum(counts[a]) < _MIN_EDGE_SAMPLES <= sum(counts[b]):
            probs[a] = list(probs[b])
            borrowed.append(a)
    flying = fly_hit / fly_n if fly_n else 0.0
    stats = {"frames": kf, "interior_px_frames": int(seen[0]), "edge_px_frames": counts,
             "flying_px_frames": fly_n, "borrowed": borrowed}
    return probs, base, float(flying), stats


# ----------------------------------------------------------------------------------------------
# The episode's model


def estimate_camera_model(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    human_mask: np.ndarray | None,
    config: CameraMatchConfig | None = None,
    frames: np.ndarray | None = None,
) -> CameraModel:
    """Estimate the recording camera from an episode's frames (read-only, may be memmaps).

    rgb (N, H, W, 3) uint8, depth_mm (N, H, W) uint16, human_mask (N, H, W) bool (excluded; None =
    no human); ``frames``: the indices to use (default ``config.frames`` evenly spaced). Only those
    frames are read, so memory is bounded by their number.
    """
    cfg = config or CameraMatchConfig()
    n = depth_mm.shape[0]
    if frames is None:
        frames = np.unique(np.linspace(0, n - 1, min(cfg.frames, n)).round().astype(int))
    frames = np.asarray(frames, dtype=int)
    model = CameraModel(seed=episode_seed(rgb[0], cfg.seed) if n else cfg.seed)
    if frames.size == 0:
        return model
    ex = np.stack([dilate(np.asarray(human_mask[i], bool), cfg.human_margin_px) if human_mask is not None
                   else np.zeros(depth_mm.shape[1:], bool) for i in frames])
    static = ~ex.any(axis=0)
    stats: dict[str, Any] = {"frames": int(frames.size)}
    if cfg.color:
        cols = np.stack([np.asarray(rgb[i]) for i in frames])
        st = static.copy()
        st[1::_NOISE_SUBSAMPLE, :] = False
        st[:, 1::_NOISE_SUBSAMPLE] = False
        model.rgb_read_sigma, model.rgb_shot_var, stats["rgb_noise"] = estimate_rgb_noise(cols, st)
        # blur from one frame: every edge row gives a profile, hundreds of them
        pick = np.array([len(frames) // 2])
        grays = [cv2.cvtColor(cols[j], cv2.COLOR_RGB2GRAY) for j in pick]
        model.rgb_blur_sigma_px, stats["rgb_blur"] = estimate_blur_sigma(grays, [ex[j] for j in pick])
    if cfg.depth:
        deps = np.stack([np.asarray(depth_mm[i]) for i in frames])
        model.depth_noise_per_m2, model.depth_noise_smooth_frac, stats["depth_noise"] = estimate_depth_noise(
            deps, static, cfg.depth_noise_cell_px)
        # hole rates are averages over many edge pixels: half the frames give them as well
        sel = np.unique(np.linspace(0, len(frames) - 1, min(5, len(frames))).round().astype(int))
        (model.depth_hole_prob, model.depth_dropout_frac, model.depth_flying_frac,
         stats["depth_edges"]) = estimate_depth_edges(deps[sel], ex[sel], model.depth_noise_per_m2, cfg)
    model.stats = stats
    return model


# ----------------------------------------------------------------------------------------------
# Application


_POOL_SIZE = 1 << 19


@functools.lru_cache(maxsize=2)
def _normal_pool(seed: int) -> np.ndarray:
    """(2^19,) float32 standard normals for an episode (read-only)."""
    pool = np.random.default_rng([int(seed), 7]).standard_normal(_POOL_SIZE, dtype=np.float32)
    pool.flags.writeable = False
    return pool


def pooled_normals(n: int, seed: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) standard normals: a slice of the episode's pool at a random offset.

    Drawing ~10^5 fresh normals per frame costs about as much as all the rest of the application;
    slices of a 5 * 10^5-sample pool at random offsets are, to any statistic of an image, as random
    (two frames would have to draw the same offset to repeat their noise).
    """
    if n > _POOL_SIZE // 2:
        return rng.standard_normal(n, dtype=np.float32)
    off = int(rng.integers(0, _POOL_SIZE - n))
    return _normal_pool(seed)[off:off + n]


_SMOOTH_POOL_PX = 1024


@functools.lru_cache(maxsize=2)
def _smooth_pool(seed: int, cell_px: int) -> np.ndarray:
    """A 1024 x 1024 unit-variance :func:`smooth_field` for an episode (read-only)."""
    pool = smooth_field((_SMOOTH_POOL_PX, _SMOOTH_POOL_PX), cell_px, np.random.default_rng([int(seed), 8]))
    pool.flags.writeable = False
    return pool


def pooled_smooth_at(shape: tuple[int, int], flat_idx: np.ndarray, cell_px: int, seed: int,
                     rng: np.random.Generator) -> np.ndarray:
    """Smooth unit-variance noise at the flat pixel indices ``flat_idx`` of an (H, W) image: a window of
    the episode's pool at a random offset (a fresh field for an image larger than the pool)."""
    h, w = shape
    if h >= _SMOOTH_POOL_PX or w >= _SMOOTH_POOL_PX:
        return smooth_field(shape, cell_px, rng).reshape(-1)[flat_idx]
    oy, ox = int(rng.integers(0, _SMOOTH_POOL_PX - h)), int(rng.integers(0, _SMOOTH_POOL_PX - w))
    ys, xs = np.divmod(flat_idx, w)
    return _smooth_pool(seed, cell_px).reshape(-1)[(ys + oy) * _SMOOTH_POOL_PX + xs + ox]


def apply_to_robot_rgb(rgb: np.ndarray, robot_mask: np.ndarray, model: CameraModel, rng: np.random.Generator,
                       min_blur_px: float = 0.3) -> np.ndarray:
    """The composited frame (H, W, 3) uint8 with the robot's pixels (``robot_mask``) as the camera
    would show them: blurred with the scene around them (a camera blurs across the silhouette),
    then intensity-dependent noise. Pixels outside the mask are returned unchanged (new array)."""
    out = np.array(rgb, dtype=np.uint8, copy=True)
    h, w = robot_mask.shape
    idx = np.flatnonzero(robot_mask)  # flat pixel indices: gathers are several times faster than masks
    if idx.size == 0:
        return out
    sigma_b = model.rgb_blur_sigma_px if model.rgb_blur_sigma_px >= min_blur_px else 0.0
    if sigma_b > 0:
        box = bbox(robot_mask, pad=int(math.ceil(3 * sigma_b)) + 1)
        assert box is not None
        blurred = cv2.GaussianBlur(np.ascontiguousarray(rgb[box]), (0, 0), sigma_b, borderType=cv2.BORDER_REFLECT)
        y0, x0 = box[0].start, box[1].start
        bw = box[1].stop - x0
        local = (idx // w - y0) * bw + (idx % w - x0)
        src = np.take(blurred.reshape(-1, 3), local, axis=0)
    else:
        src = np.take(out.reshape(-1, 3), idx, axis=0)
    noisy = src.astype(np.float32)
    if model.rgb_read_sigma > 0 or model.rgb_shot_var > 0:
        sigma = cv2.LUT(src.reshape(-1, 1, 3), model.rgb_sigma_lut()).reshape(src.shape)
        sigma *= pooled_normals(src.size, model.seed, rng).reshape(src.shape)
        noisy += sigma
    noisy += 0.5
    np.clip(noisy, 0, 255, out=noisy)
    # one flat scatter of the three channel values: several times faster than scattering (P, 3) rows
    idx3 = (idx[:, None] * 3 + np.arange(3)).reshape(-1)
    out.reshape(-1)[idx3] = noisy.astype(np.uint8).reshape(-1)
    return out


def robot_boxes(mask: np.ndarray, pad: int) -> list[tuple[slice, slice]]:
    """Bounding boxes (grown by ``pad``) of the mask's column groups split at empty gaps wider than
    2 * pad: two arms apart are two boxes, together a fraction of their joint box's area."""
    cols = np.flatnonzero(mask.any(axis=0))
    if cols.size == 0:
        return []
    h, w = mask.shape
    cuts = np.flatnonzero(np.diff(cols) > 2 * pad + 1)
    starts = np.concatenate([[cols[0]], cols[cuts + 1]])
    stops = np.concatenate([cols[cuts], [cols[-1]]]) + 1
    boxes = []
    for c0, c1 in zip(starts, stops, strict=True):
        rows = np.flatnonzero(mask[:, c0:c1].any(axis=1))
        boxes.append((slice(max(0, int(rows[0]) - pad), min(h, int(rows[-1]) + pad + 1)),
                      slice(max(0, int(c0) - pad), min(w, int(c1) + pad))))
    return boxes


def apply_to_robot_depth(depth_mm: np.ndarray, robot_mask: np.ndarray, model: CameraModel,
                         rng: np.random.Generator, config: CameraMatchConfig | None = None,
                         noise: bool = True) -> np.ndarray:
    """The adapted depth (H, W) uint16 (robot already merged at ``robot_mask``) with the robot read as
    the camera would: noise on robot pixels, a fraction of its silhouette pixels mixed between the
    two surfaces (flying pixels), dropouts, and no reading on the far side of its silhouettes with
    the estimated per-direction probabilities (a stereo shadow: these may be scene pixels up to
    ``shadow_max_px`` from the robot). Every other pixel is unchanged (new array).

    Everything per pixel works on flat index lists of the robot's pixels and of its edge pixels; the
    only image-sized work is one erosion and one dilation per arm in uint16/uint8 (the budget is a
    couple of milliseconds a frame).
    """
    cfg = config or CameraMatchConfig()
    out = np.array(depth_mm, dtype=np.uint16, copy=True)
    h, w = robot_mask.shape
    ri = np.flatnonzero(robot_mask)
    if ri.size == 0:
        return out
    d_flat, r_flat, o_flat = depth_mm.reshape(-1), robot_mask.reshape(-1), out.reshape(-1)
    zr = d_flat[ri].astype(np.float32)
    vals = zr
    if noise and model.depth_noise_per_m2 > 0:
        sig = np.float32(model.depth_noise_per_m2 / 1000.0) * zr * zr  # mm: k * (z / 1000)^2 * 1000
        f = float(np.clip(model.depth_noise_smooth_frac, 0.0, 1.0))
        n = np.float32(math.sqrt(1.0 - f)) * pooled_normals(ri.size, model.seed, rng)
        if f > 0:
            n += np.float32(math.sqrt(f)) * pooled_smooth_at((h, w), ri, cfg.depth_noise_cell_px, model.seed, rng)
        n *= sig
        vals = zr + n  # zr = 0 (robot over a hole with robot_over_invalid off) has sig = 0: stays 0
    o_flat[ri] = np.clip(np.rint(vals), 0, 65535).astype(np.uint16)
    lost = [ri[rng.integers(0, ri.size, rng.binomial(ri.size, min(model.depth_dropout_frac, 1.0)))]]
    probs = {d: np.asarray(p, dtype=np.float32) for d, p in model.depth_hole_prob.items()}
    # distances whose hole rate is this small are not worth looking for (estimation noise, mostly)
    reach = {d: int(np.flatnonzero(p >= _MIN_HOLE_PROB)[-1]) + 1 for d, p in probs.items()
             if (p >= _MIN_HOLE_PROB).any()}
    flying = model.depth_flying_frac >= cfg.min_flying_frac
    if flying:
        reach = {d: max(reach.get(d, 0), 1) for d in DIRECTIONS}
    if reach:
        cand = _robot_edge_candidates(depth_mm, robot_mask, reach, cfg)
        if cand.size:
            _silhouette_effects(d_flat, r_flat, o_flat, (h, w), cand, lost, model, rng, cfg, probs, reach, flying)
    o_flat[np.concatenate(lost)] = 0
    return out


def _cross(reach: dict[str, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """The structuring element covering every direction's reach, and its anchor (x, y)."""
    up, down, left, right = (reach.get(d, 0) for d in ("up", "down", "left", "right"))
    kern = np.zeros((up + down + 1, left + right + 1), np.uint8)
    kern[up, :] = 1
    kern[:, left] = 1
    return kern, (left, up)


def _robot_edge_candidates(depth_mm: np.ndarray, robot_mask: np.ndarray, reach: dict[str, int],
                           cfg: CameraMatchConfig) -> np.ndarray:
    """Flat indices of the pixels with a nearer pixel within reach in some direction and a robot pixel
    within the same reach: a superset of the robot's far-side edge pixels, a few percent of its box.

    One erosion by a cross covering every direction's reach gives the nearest depth around each pixel;
    the jump test is done on it in uint16 (1 mm rounding of the limit, refined exactly later).
    """
    kern, anchor = _cross(reach)
    h, w = robot_mask.shape
    cands = []
    for box in robot_boxes(robot_mask, max(reach.values()) + 1):
        z = np.ascontiguousarray(depth_mm[box])
        zz = np.where(z > 0, z, np.uint16(65535))
        run_min = cv2.erode(zz, kern, anchor=anchor, borderType=cv2.BORDER_CONSTANT, borderValue=65535)
        # nearer by more than max(jump_min, jump_rel * z_near): z_near + jump_min < z and z_near * (1 + rel) < z
        m = cv2.compare(cv2.add(run_min, int(round(cfg.jump_min_mm))), z, cv2.CMP_LT)
        m &= cv2.compare(cv2.multiply(run_min, 1.0 + cfg.jump_rel, dtype=cv2.CV_16U), z, cv2.CMP_LT)
        m &= cv2.dilate(np.ascontiguousarray(robot_mask[box]).view(np.uint8), kern, anchor=anchor)
        ly, lx = np.divmod(np.flatnonzero(m.view(bool)), m.shape[1])  # (bool: 5x faster than on uint8)
        cands.append((ly + box[0].start) * w + lx + box[1].start)
    return np.concatenate(cands) if cands else np.zeros(0, np.int64)


def _silhouette_effects(d_flat: np.ndarray, r_flat: np.ndarray, o_flat: np.ndarray, shape: tuple[int, int],
                        cand: np.ndarray, lost: list[np.ndarray], model: CameraModel, rng: np.random.Generator,
                        cfg: CameraMatchConfig, probs: dict[str, np.ndarray], reach: dict[str, int],
                        flying: bool) -> None:
    """Holes (appended to ``lost``) and flying pixels (written to ``o_flat``) at the robot's
    discontinuities, for the candidate far-side pixels ``cand`` (flat indices)."""
    h, w = shape
    cy, cx = np.divmod(cand, w)
    z_c = d_flat[cand].astype(np.float32)
    lim = jump_limit_mm(z_c, cfg.jump_min_mm, cfg.jump_rel)
    dirs = list(reach)
    k_top = max(reach.values())
    # the (direction, k) neighbours of every candidate, one row each (no padding to the longest reach)
    rows = [(j, DIRECTIONS[d][0] * k, DIRECTIONS[d][1] * k) for j, d in enumerate(dirs) for k in range(1, reach[d] + 1)]
    ry = np.array([r[1] for r in rows])[:, None]
    rx = np.array([r[2] for r in rows])[:, None]
    ny, nx = cy[None, :] + ry, cx[None, :] + rx  # (R, n)
    inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
    nb = np.where(inside, cand[None, :] + (ry * w + rx), cand[None, :])
    z_nb = d_flat[nb]
    nearer = inside & (z_nb > 0) & (z_nb < lim)
    hit = np.zeros((len(dirs), cand.size), bool)
    k = np.zeros((len(dirs), cand.size), np.int64)
    near_i = np.zeros((len(dirs), cand.size), np.int64)
    row = 0
    for j, d in enumerate(dirs):
        block = nearer[row:row + reach[d]]
        first = block.argmax(axis=0)  # the nearest nearer pixel (k = first + 1)
        hit[j], k[j] = block.any(axis=0), first
        near_i[j] = nb[row + first, np.arange(cand.size)]
        row += reach[d]
    # only discontinuities with a robot pixel on at least one side are the robot's
    hit &= r_flat[cand][None, :] | r_flat[near_i]
    table = np.zeros((len(dirs), k_top), np.float32)
    for j, d in enumerate(dirs):
        p = probs.get(d)
        if p is not None:
            table[j, :min(k_top, p.size)] = p[:k_top]
    p_hole = np.take_along_axis(table, k, axis=1)
    lost.append(cand[(hit & (rng.random(hit.shape, dtype=np.float32) < p_hole)).any(axis=0)])
    if flying:
        one = hit & (k == 0) & (rng.random(hit.shape, dtype=np.float32) < model.depth_flying_frac)
        dj, ci = np.nonzero(one)
        far_i, nr = cand[ci], near_i[dj, ci]
        z_far, z_near = d_flat[far_i].astype(np.float32), d_flat[nr].astype(np.float32)
        mix = rng.random(ci.size, dtype=np.float32)
        side = rng.random(ci.size) < 0.5  # the mixed reading lands on either side of the edge
        o_flat[np.where(side, far_i, nr)] = np.rint(z_near + mix * (z_far - z_near)).astype(np.uint16)


class CameraMatcher:
    """One episode's camera matching: the estimated model and the per-frame application."""

    def __init__(self, model: CameraModel, config: CameraMatchConfig | None = None, depth_noise: bool = True):
        self.model = model
        self.config = config or CameraMatchConfig()
        self.depth_noise = depth_noise

    def rgb(self, frame_rgb: np.ndarray, robot_mask: np.ndarray, index: int) -> np.ndarray:
        """Colour of frame ``index`` with the robot's pixels camera-matched (unchanged when colour is off)."""
        if not (self.config.enabled and self.config.color):
            return frame_rgb
        return apply_to_robot_rgb(frame_rgb, robot_mask, self.model, frame_rng(self.model, index, 1),
                                  self.config.min_blur_px)

    def depth(self, depth_mm: np.ndarray, robot_mask: np.ndarray, index: int) -> np.ndarray:
        """Depth of frame ``index`` with the robot camera-matched (unchanged when depth is off)."""
        if not (self.config.enabled and self.config.depth):
            return depth_mm
        return apply_to_robot_depth(depth_mm, robot_mask, self.model, frame_rng(self.model, index, 2), self.config,
                                    self.depth_noise)
