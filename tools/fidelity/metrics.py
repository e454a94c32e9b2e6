"""Image and depth fidelity metrics, per frame and accumulated over a dataset.

* PSNR (dB) of the adapted colour frame against the true robot-domain frame: ``psnr_db`` over the whole
  image; ``psnr_region_db`` (the issue's definition) over the pixels where the human/exoskeleton was and
  the robot is not (true ``human_mask & ~robot_mask``: what the adaptor had to invent);
  ``psnr_human_db`` over the whole human/exoskeleton region, the true robot's overlap included;
  ``psnr_robot_db`` over the true robot. Renamed: ``psnr_human_db`` is what ``psnr_region_db`` used to
  be, and ``psnr_region_db`` is the former ``psnr_inpaint_db`` (that key is gone, no alias: one number
  under two names would invite comparing them);
* SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, on the luma channel), whole image and
  (``ssim_region``) over the whole human/exoskeleton region, robot overlap included (unchanged);
* robot silhouette IoU, accumulated over all frames (sum of intersections / sum of unions);
* depth error |adapted - true| (mm) over pixels valid (non-zero) in both, as an exact integer
  histogram, so the median and 95th percentile over millions of pixels need O(1) memory
  (``depth_region_*``: inside the whole human/exoskeleton region);
* temporal flicker of a refined robot (:func:`pipeline.qa.temporal_flicker`, the run report's measure);
* when the ground truth has them (``recorded_rgb``, ``human_case``, ``object_case``), whether the human
  was removed and the objects kept, in total and per scene case. Pixels are compared by their distance
  in :func:`codec_space` (YCbCr with the chroma low-passed): 4:2:0 chroma subsampling (the rig's JPEG,
  then the dataset's video) smears colour across edges by a pixel or two, so a plain RGB distance is
  tens of levels off at every coloured edge of a perfectly passed-through object; luma keeps its full
  resolution, so a changed pixel still shows.

  - ``human_left_frac``: over the true human/exoskeleton pixels that are not true robot pixels, the
    fraction where the adapted pixel still *shows the human*: its colour lies on the line from the
    truth to the recorded colour (within :data:`OBJECT_KEPT_DIST`, the noise bound) and strictly past
    the midpoint, i.e. nearer the recorded frame than the truth. Where the recorded frame and the truth
    differ by no more than :data:`HUMAN_DISTINCT_DIST` the image cannot tell human from robot domain
    (``human_indistinct_px``: neither left nor removed, not in the fraction's denominator). A colour
    off that line (``human_other_px``: inpainted with something that is neither, e.g. another object's
    colour) is wrong content, which the PSNRs measure, not the human left behind. Pixels where the
    robot frame shows an object the recording hides behind the operator (``hidden_object_mask``) are
    counted apart too (``human_hidden_px``): the truth there is not the scene behind the person but an
    object no frame showed, and a correct fill (the table behind) can look like the person when skin
    and table are alike. Both ends of that line are the clean renders, but the adapted frame is made
    of what the *camera* saw (optical blur mixes a textured background's neighbours, and along a wood
    grain edge that mix can lie on the way to a skin colour): with ``sensor_blur_sigma_px`` (the ground
    truth's ``sensor_model.rgb_blur_sigma_px``) the truth and the recorded frame are first blurred as
    the camera blurs, so a faithfully filled background is not counted as the human.
    ``human_left_strict_frac`` (and ``left_strict_px`` per case) is the same test against the sharp
    renders, reported beside;
  - ``object_kept_frac``: over the true object pixels that are not true robot pixels, the fraction
    *kept*: colour within :data:`OBJECT_KEPT_DIST` of the truth, OR (with the adapted depth) depth within
    the frame's noise tolerance of the true depth (:func:`object_depth_tol_mm`). The colour test alone
    fails where the camera's optics blur the object's rim into its surroundings (the truth is sharp),
    though the adaptor passed those pixels through untouched; their depth still reads the object. An
    erased object (inpainted with what is behind it) has the wrong colour and the background's depth,
    so it still fails, except where the background lies within the tolerance of the object's surface
    (e.g. the bottom rim of an object standing on the table). A depth hole (0) is never kept by depth.
    ``object_kept_depth_px``: pixels kept by depth only. Given the frame the adaptor was handed
    (``input_rgb``: the recording as the camera delivered it), an object pixel the recording shows (not a
    true human pixel) is also kept when the adapted colour is the input's within the same distance: the
    adaptor passed it through. Without that, a camera with optical blur and flying depth pixels at
    silhouettes fails an object's whole rim (its colour is mixed with the table's, its depth is neither)
    though the adaptor left it alone. ``object_kept_input_px``: pixels kept by that test only;
    ``object_kept_strict_frac``: the fraction without it (truth colour or depth only), reported beside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

PSNR_CAP_DB = 100.0
"""PSNR of identical images (infinite) is reported as this, so means stay finite."""
_C1 = (0.01 * 255) ** 2
_C2 = (0.03 * 255) ** 2
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)

CHROMA_SIGMA_PX = 1.5
"""Gaussian sigma (px) of the chroma low-pass in :func:`codec_space`: the smallest that brings the chroma error
of passed-through pixels at coloured edges down to the noise (p99 of 50 -> 8 levels on the sample)."""
OBJECT_KEPT_DIST = 16.0
"""Distance (:func:`codec_space`, 8-bit levels) from the truth within which an object pixel is kept. On the
default sample, pixels the adaptor passes through (sensor noise + JPEG q90 + video coding; measured more than
8 px from any human or robot pixel) exceed it in 0.02 % of all cases and 0.3-0.6 % at strong luma/chroma edges
(p99 there 12-14), so a perfectly kept object meets the 0.99 target with margin; an erased toy (a coloured
block on wood: 40-170 levels) falls far outside it."""
HUMAN_DISTINCT_DIST = 2 * OBJECT_KEPT_DIST
"""Distance (:func:`codec_space`) the recorded frame must differ from the truth by for a pixel to tell human from
robot domain. Twice the noise bound, so that with noise below :data:`OBJECT_KEPT_DIST` a passed-through pixel
(recorded + noise) is always nearer the recorded frame, and an inpainted one (truth + noise) nearer the truth."""
_YCBCR = np.array([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]],
                  dtype=np.float32)
"""BT.601 RGB -> (Y, Cb, Cr) without the chroma offset (distances do not need it)."""
N_CASE_CODES = 256
"""Case codes are uint8."""
DEPTH_NOISE_WINDOW_MM = 60
"""Residuals |adapted - true| within this feed a per-frame depth noise estimate (:func:`depth_noise_k`); the
rest (occlusions, other surfaces) are not noise."""
DEPTH_NOISE_MIN_PX = 200
"""Fewer residuals in the window: no estimate (k = 0, the exact test)."""
OBJECT_DEPTH_SIGMAS = 3.0
"""Object depth tolerance in estimated noise sigmas (:func:`object_depth_tol_mm`). Only pixels whose colour
failed consult it, a few percent of an object (its rim), so the 0.27 % of passed-through pixels that noise
puts past 3 sigma cost ~1e-4 of ``object_kept_frac``; a wider tolerance would let more of an erased object's
background pass as the object. On the hard sample k is 2.7 mm/m^2 (its sensor: 3), i.e. 12 mm at 1.2 m."""
OBJECT_DEPTH_TOL_MIN_MM = 2
"""Floor of the object depth tolerance (mm): the dataset's depth quantisation, as the robot silhouette's."""


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared RGB L2 distance, exact in int32, of (..., 3) uint8 pixel arrays."""
    d = a.astype(np.int32) - b.astype(np.int32)
    return np.einsum("...c,...c->...", d, d)


def codec_space(rgb: np.ndarray, chroma_sigma_px: float = CHROMA_SIGMA_PX) -> np.ndarray:
    """(H, W, 3) float32 (Y, Cb, Cr) of an (H, W, 3) uint8 RGB frame, chroma Gaussian-low-passed (0: not).

    Distances here are what 4:2:0 colour coding cannot explain (see the module docstring). The price: an
    isolated wrong colour a pixel or two wide keeps its luma error but loses most of its chroma error.
    """
    ycc = rgb.astype(np.float32) @ _YCBCR.T
    if chroma_sigma_px > 0:
        ycc[..., 1:] = cv2.GaussianBlur(ycc[..., 1:], (0, 0), chroma_sigma_px, borderType=cv2.BORDER_REFLECT)
    return ycc


def _sq_dist_f(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared L2 distance of (..., 3) float pixel arrays."""
    d = a - b
    return np.einsum("...c,...c->...", d, d)


def _psnr_from_sse(sse: float, n_values: int) -> float:
    """PSNR (dB, peak 255) from a sum of squared errors over ``n_values`` channel values (capped)."""
    return PSNR_CAP_DB if sse == 0 else min(PSNR_CAP_DB, 10.0 * math.log10(255.0**2 * n_values / sse))


def depth_noise_k(resid_mm: np.ndarray, z_m: np.ndarray, window_mm: float = DEPTH_NOISE_WINDOW_MM,
                  min_px: int = DEPTH_NOISE_MIN_PX) -> float:
    """k (mm / m^2) of depth noise with std ``k z^2`` from residuals ``resid_mm`` at depths ``z_m`` (1-D).

    Stereo depth noise grows with z^2, so residuals are normalised by it; |n| / z^2 for n ~ N(0, (k z^2)^2)
    has median 0.6745 k (a MAD: robust to the outliers, flying pixels and occlusions, inside the window).
    0.0 (no noise: the exact test) with fewer than ``min_px`` residuals in the window.
    """
    near = np.abs(resid_mm) <= window_mm
    if np.count_nonzero(near) < min_px:
        return 0.0
    return float(np.median(np.abs(resid_mm[near]) / (z_m[near] ** 2))) / 0.6745


def object_depth_tol_mm(depth_mm: np.ndarray, true_depth_mm: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """(H, W) float32 tolerance (mm) within which an object pixel's adapted depth is the true one.

    ``max(OBJECT_DEPTH_TOL_MIN_MM, OBJECT_DEPTH_SIGMAS * k z^2)`` at the true depth z, with k estimated
    from this frame's ``scene`` pixels (what the adaptor passes through: not human, robot or object) valid
    in both depths: the sensor noise the object's own passed-through depth carries.
    """
    a = depth_mm.astype(np.int32)
    t = true_depth_mm.astype(np.int32)
    pool = scene & (a > 0) & (t > 0)
    z_m = t.astype(np.float32) / 1000.0
    k = depth_noise_k((a - t)[pool], z_m[pool])
    return np.maximum(float(OBJECT_DEPTH_TOL_MIN_MM), OBJECT_DEPTH_SIGMAS * k * z_m * z_m)


def _frac(num: int, den: int) -> float:
    return num / den if den else float("nan")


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


def _codes_bincount(codes: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Per-case-code totals (count, or sum of ``weights``) as an (N_CASE_CODES,) array."""
    out = np.bincount(codes, weights=weights, minlength=N_CASE_CODES)[:N_CASE_CODES]
    return out if weights is not None else out.astype(np.int64)


def _zeros() -> np.ndarray:
    return np.zeros(N_CASE_CODES, dtype=np.int64)


def _case_names(legend: dict[str, int], seen: np.ndarray) -> list[tuple[str, int]]:
    """(name, code) for every legend entry and every other code with pixels (named ``case_<code>``)."""
    named = {int(c): n for n, c in legend.items()}
    codes = sorted(set(named) | {int(c) for c in np.flatnonzero(seen) if c > 0})
    return [(named.get(c, f"case_{c}"), c) for c in codes]


def _camera_blur(rgb: np.ndarray, sigma_px: float) -> np.ndarray:
    """``rgb`` through a Gaussian optical blur of ``sigma_px`` (uint8 in and out, as a camera delivers it)."""
    return cv2.GaussianBlur(rgb, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def _human_line_test(adapted: np.ndarray, truth: np.ndarray, recorded: np.ndarray, hidden: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel (codec-space rows): (distinct, on_line, left) of the human test (see the module docstring)."""
    towards = recorded - truth
    sep_sq = np.einsum("...c,...c->...", towards, towards)
    distinct = sep_sq > HUMAN_DISTINCT_DIST**2
    # position along truth -> recorded (0 at the truth, 1 at the recorded colour) and distance off that line
    along = np.einsum("...c,...c->...", adapted - truth, towards) / np.maximum(sep_sq, 1e-6)
    on_line = _sq_dist_f(adapted, truth + along[:, None] * towards) <= OBJECT_KEPT_DIST**2
    # strictly past the midpoint (= strictly nearer the recorded colour): a pixel halfway counts as removed
    left = distinct & ~hidden & on_line & (along > 0.5)
    return distinct, on_line, left


@dataclass
class FidelityAccumulator:
    """Accumulates the metrics over frames (and episodes); :meth:`summary` gives the report's numbers.

    ``human_legend`` / ``object_legend``: case name -> code (``ground_truth/info.json``), to name the
    per-case results. ``chroma_sigma_px``: :func:`codec_space`'s low-pass (0 for exact hand-made tests).
    """

    psnr_whole: list[float] = field(default_factory=list)
    psnr_region: list[float] = field(default_factory=list)
    """Per frame: PSNR over human & ~robot (truth), the issue's region."""
    psnr_human: list[float] = field(default_factory=list)
    """Per frame: PSNR over the whole human/exoskeleton region (the former psnr_region)."""
    psnr_robot: list[float] = field(default_factory=list)
    ssim_whole: list[float] = field(default_factory=list)
    ssim_region: list[float] = field(default_factory=list)
    inter: int = 0
    union: int = 0
    depth: DepthErrorHistogram = field(default_factory=DepthErrorHistogram)
    depth_region: DepthErrorHistogram = field(default_factory=DepthErrorHistogram)
    frames: int = 0
    human_legend: dict[str, int] = field(default_factory=dict)
    object_legend: dict[str, int] = field(default_factory=dict)
    human_frames: int = 0
    """Frames whose ground truth has ``human_case`` and ``recorded_rgb`` (else no human metrics)."""
    human_px: np.ndarray = field(default_factory=_zeros)
    """Per case code: true human pixels that are not true robot pixels."""
    human_indistinct_px: np.ndarray = field(default_factory=_zeros)
    human_left_px: np.ndarray = field(default_factory=_zeros)
    human_other_px: np.ndarray = field(default_factory=_zeros)
    human_hidden_px: np.ndarray = field(default_factory=_zeros)
    """Per case code: pixels where the truth shows an object the recording hid behind the human (not judged)."""
    human_left_strict_px: np.ndarray = field(default_factory=_zeros)
    """Per case code: ``human_left_px`` judged against the sharp renders (no sensor blur)."""
    human_distinct_strict_px: np.ndarray = field(default_factory=_zeros)
    """Per case code: the denominator of ``human_left_strict_frac`` (distinct, not hidden, sharp renders)."""
    """Per case code: distinct pixels whose adapted colour is neither the human's nor the truth's."""
    human_case_psnr_region: dict[int, list[float]] = field(default_factory=dict)
    """Per case code: per-frame PSNR over the case's pixels that are not true robot pixels."""
    human_case_psnr_human: dict[int, list[float]] = field(default_factory=dict)
    """Per case code: per-frame PSNR over all the case's pixels."""
    object_frames: int = 0
    """Frames whose ground truth has ``object_case`` (else no object metrics)."""
    object_px: np.ndarray = field(default_factory=_zeros)
    """Per case code: true object pixels that are not true robot pixels."""
    object_kept_px: np.ndarray = field(default_factory=_zeros)
    object_kept_depth_px: np.ndarray = field(default_factory=_zeros)
    """Per case code: kept pixels whose colour failed and depth passed (blurred rims, mostly)."""
    object_kept_input_px: np.ndarray = field(default_factory=_zeros)
    """Per case code: kept pixels that failed colour and depth but are the input frame's (passed through)."""
    object_case_psnr: dict[int, list[float]] = field(default_factory=dict)
    chroma_sigma_px: float = CHROMA_SIGMA_PX
    sensor_blur_sigma_px: float = 0.0
    """The recording camera's optical blur (Gaussian sigma, px): the human test's references are blurred by it."""

    def add(
        self,
        rgb: np.ndarray,
        true_rgb: np.ndarray,
        region: np.ndarray,
        robot_mask: np.ndarray | None,
        true_robot_mask: np.ndarray,
        depth_mm: np.ndarray | None,
        true_depth_mm: np.ndarray,
        *,
        recorded_rgb: np.ndarray | None = None,
        human_case: np.ndarray | None = None,
        object_case: np.ndarray | None = None,
        hidden_object_mask: np.ndarray | None = None,
        input_rgb: np.ndarray | None = None,
    ) -> None:
        """One frame: adapted vs true colour, the true human/exo ``region``, robot masks and depths.

        ``robot_mask`` may be None (a dataset that does not carry it): IoU then skips the frame.
        ``depth_mm`` may be None likewise (no depth feature; objects are then judged by colour alone).
        ``recorded_rgb`` (the clean recorded frame) with ``human_case`` (H, W) uint8 codes gives the
        human metrics, ``object_case`` the object ones; older ground truth has neither and those metrics
        stay empty. ``input_rgb`` (the recorded frame as the adaptor received it, sensor effects and all)
        lets an object pixel count as kept where the adaptor passed it through.
        """
        self.frames += 1
        self.psnr_whole.append(psnr(rgb, true_rgb))
        s_map = ssim_map(rgb, true_rgb)
        self.ssim_whole.append(float(s_map.mean()))
        if region.any():
            self.psnr_human.append(psnr(rgb, true_rgb, region))
            self.ssim_region.append(float(s_map[region].mean()))
        # where the truth is the robot, the adapted pixel is the robot's (psnr_robot_db); the rest was invented
        invented = region & ~true_robot_mask
        if invented.any():
            self.psnr_region.append(psnr(rgb, true_rgb, invented))
        if true_robot_mask.any():
            self.psnr_robot.append(psnr(rgb, true_rgb, true_robot_mask))
        if robot_mask is not None:
            self.inter += int(np.count_nonzero(robot_mask & true_robot_mask))
            self.union += int(np.count_nonzero(robot_mask | true_robot_mask))
        if depth_mm is not None:
            self.depth.add(depth_mm, true_depth_mm)
            self.depth_region.add(depth_mm, true_depth_mm, region)
        human = human_case is not None and recorded_rgb is not None
        if human or object_case is not None:
            sigma = self.chroma_sigma_px
            ycc, true_ycc = codec_space(rgb, sigma), codec_space(true_rgb, sigma)  # once per frame, for both
            if human:
                recorded_ycc = codec_space(recorded_rgb, sigma)
                if self.sensor_blur_sigma_px > 0:
                    sensed_true = codec_space(_camera_blur(true_rgb, self.sensor_blur_sigma_px), sigma)
                    sensed_recorded = codec_space(_camera_blur(recorded_rgb, self.sensor_blur_sigma_px), sigma)
                else:  # a sharp camera: the strict test is the test
                    sensed_true = sensed_recorded = None
                self._add_human(rgb, true_rgb, ycc, true_ycc, recorded_ycc, human_case, true_robot_mask,
                                hidden_object_mask, sensed_true, sensed_recorded)
            if object_case is not None:
                self._add_object(rgb, true_rgb, ycc, true_ycc, object_case, true_robot_mask, region, depth_mm,
                                 true_depth_mm, input_rgb)

    def _add_human(self, rgb: np.ndarray, true_rgb: np.ndarray, ycc: np.ndarray, true_ycc: np.ndarray,
                   recorded_ycc: np.ndarray, human_case: np.ndarray, true_robot_mask: np.ndarray,
                   hidden_object: np.ndarray | None = None, sensed_true_ycc: np.ndarray | None = None,
                   sensed_recorded_ycc: np.ndarray | None = None) -> None:
        """Human metrics of one frame (``*_ycc``: :func:`codec_space` of the adapted, true and recorded frames;
        ``sensed_*``: of the true and recorded frames as the camera blurs them, the references of ``left``)."""
        self.human_frames += 1
        in_human = human_case > 0
        # per-case PSNR over the whole case region, robot overlap included (as psnr_human_db)
        codes_all = human_case[in_human]
        err_all = _sq_dist(rgb[in_human], true_rgb[in_human])
        self._append_case_psnr(self.human_case_psnr_human, codes_all, err_all)
        # the rest only where the truth is not the robot: there the robot must cover the human anyway,
        # and the adapted pixel is the robot's, judged by robot_iou / psnr_robot_db
        pool = in_human & ~true_robot_mask
        codes = human_case[pool]
        err_true = _sq_dist(rgb[pool], true_rgb[pool])
        adapted = ycc[pool]
        hidden = np.zeros(codes.shape, bool) if hidden_object is None else hidden_object[pool]
        distinct, on_line, left = _human_line_test(adapted, true_ycc[pool], recorded_ycc[pool], hidden)
        self.human_left_strict_px += _codes_bincount(codes[left])
        self.human_distinct_strict_px += _codes_bincount(codes[distinct & ~hidden])
        if sensed_true_ycc is not None and sensed_recorded_ycc is not None:
            distinct, on_line, left = _human_line_test(adapted, sensed_true_ycc[pool], sensed_recorded_ycc[pool],
                                                       hidden)
        judged = distinct & ~hidden
        self.human_px += _codes_bincount(codes)
        self.human_indistinct_px += _codes_bincount(codes[~distinct])
        self.human_hidden_px += _codes_bincount(codes[hidden & distinct])
        self.human_left_px += _codes_bincount(codes[left])
        self.human_other_px += _codes_bincount(codes[judged & ~on_line])
        self._append_case_psnr(self.human_case_psnr_region, codes, err_true)

    def _add_object(self, rgb: np.ndarray, true_rgb: np.ndarray, ycc: np.ndarray, true_ycc: np.ndarray,
                    object_case: np.ndarray, true_robot_mask: np.ndarray, region: np.ndarray,
                    depth_mm: np.ndarray | None, true_depth_mm: np.ndarray,
                    input_rgb: np.ndarray | None = None) -> None:
        """Object metrics of one frame (``*_ycc`` as in :meth:`_add_human`; ``region``: the true human;
        ``input_rgb``: the input frame, for the passed-through test; converted only when a pixel needs it)."""
        self.object_frames += 1
        in_object = object_case > 0
        # a true robot pixel in front of an object is the robot's to get right, not the object's
        pool = in_object & ~true_robot_mask
        codes = object_case[pool]
        ycc_pool = ycc[pool]
        kept = _sq_dist_f(ycc_pool, true_ycc[pool]) <= OBJECT_KEPT_DIST**2
        by_depth = np.zeros_like(kept)
        if depth_mm is not None and not kept.all():
            tol = object_depth_tol_mm(depth_mm, true_depth_mm, ~(region | true_robot_mask | in_object))
            a = depth_mm[pool].astype(np.int32)
            t = true_depth_mm[pool].astype(np.int32)
            # a hole (0) or no true surface (0) says nothing about the object: not kept by depth
            by_depth = ~kept & (a > 0) & (t > 0) & (np.abs(a - t) <= tol[pool])
        passed = np.zeros_like(kept)
        if input_rgb is not None:
            # only where the recording shows the object: behind a true human the input shows the human
            todo = ~(kept | by_depth) & ~region[pool]
            if todo.any():
                input_ycc = codec_space(input_rgb, self.chroma_sigma_px)[pool]
                passed[todo] = _sq_dist_f(ycc_pool[todo], input_ycc[todo]) <= OBJECT_KEPT_DIST**2
        self.object_px += _codes_bincount(codes)
        self.object_kept_px += _codes_bincount(codes[kept | by_depth | passed])
        self.object_kept_depth_px += _codes_bincount(codes[by_depth])
        self.object_kept_input_px += _codes_bincount(codes[passed])
        self._append_case_psnr(self.object_case_psnr, codes, _sq_dist(rgb[pool], true_rgb[pool]))

    def merge(self, other: FidelityAccumulator) -> None:
        """Add ``other``'s frames (e.g. an episode's into the dataset's total) without recomputing them."""
        for name in ("psnr_whole", "psnr_region", "psnr_human", "psnr_robot", "ssim_whole", "ssim_region"):
            getattr(self, name).extend(getattr(other, name))
        for name in ("inter", "union", "frames", "human_frames", "object_frames"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for name in ("human_px", "human_indistinct_px", "human_left_px", "human_other_px", "human_hidden_px",
                     "human_left_strict_px", "human_distinct_strict_px", "object_px",
                     "object_kept_px", "object_kept_depth_px", "object_kept_input_px"):
            getattr(self, name)[:] += getattr(other, name)
        self.depth.counts += other.depth.counts
        self.depth_region.counts += other.depth_region.counts
        for name in ("human_case_psnr_region", "human_case_psnr_human", "object_case_psnr"):
            mine = getattr(self, name)
            for code, values in getattr(other, name).items():
                mine.setdefault(code, []).extend(values)
        self.human_legend = self.human_legend or dict(other.human_legend)
        self.object_legend = self.object_legend or dict(other.object_legend)

    @staticmethod
    def _append_case_psnr(into: dict[int, list[float]], codes: np.ndarray, sq_err: np.ndarray) -> None:
        """One PSNR per case code present in this frame (averaged over frames later, like psnr_region_db)."""
        n = _codes_bincount(codes)
        sse = _codes_bincount(codes, weights=sq_err.astype(np.float64))
        for c in np.flatnonzero(n):
            into.setdefault(int(c), []).append(_psnr_from_sse(float(sse[c]), 3 * int(n[c])))

    def summary(self) -> dict[str, Any]:
        """The report's keys (``psnr_db``, ``psnr_region_db`` (human & ~robot), ``psnr_human_db`` (whole
        human region, the former ``psnr_region_db``), ``ssim``, ``robot_iou``, ``depth_median_mm``,
        ``human_left_frac``, ``object_kept_frac``, ..., and ``cases``). Metrics the ground truth cannot
        give are NaN (fractions) or None (pixel counts, case tables)."""

        def mean(v: list[float]) -> float:
            return float(np.nanmean(v)) if v else float("nan")

        out: dict[str, Any] = {
            "frames": self.frames,
            "psnr_db": mean(self.psnr_whole),
            "psnr_region_db": mean(self.psnr_region),
            "psnr_human_db": mean(self.psnr_human),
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
        human, obj = self.human_frames > 0, self.object_frames > 0
        distinct = self.human_px - self.human_indistinct_px - self.human_hidden_px
        out |= {
            "human_left_frac": _frac(int(self.human_left_px.sum()), int(distinct.sum())) if human else float("nan"),
            "human_px": int(self.human_px.sum()) if human else None,
            "human_indistinct_px": int(self.human_indistinct_px.sum()) if human else None,
            "human_left_px": int(self.human_left_px.sum()) if human else None,
            "human_other_px": int(self.human_other_px.sum()) if human else None,
            "human_hidden_px": int(self.human_hidden_px.sum()) if human else None,
            "human_left_strict_frac": _frac(int(self.human_left_strict_px.sum()),
                                            int(self.human_distinct_strict_px.sum())) if human else float("nan"),
            "human_left_strict_px": int(self.human_left_strict_px.sum()) if human else None,
            "sensor_blur_sigma_px": self.sensor_blur_sigma_px,
            "object_kept_frac": _frac(int(self.object_kept_px.sum()), int(self.object_px.sum())) if obj
            else float("nan"),
            "object_px": int(self.object_px.sum()) if obj else None,
            "object_kept_px": int(self.object_kept_px.sum()) if obj else None,
            "object_kept_depth_px": int(self.object_kept_depth_px.sum()) if obj else None,
            "object_kept_input_px": int(self.object_kept_input_px.sum()) if obj else None,
            "object_kept_strict_frac": _frac(int((self.object_kept_px - self.object_kept_input_px).sum()),
                                             int(self.object_px.sum())) if obj else float("nan"),
        }
        cases: dict[str, Any] = {"human": None, "object": None}
        if human:
            cases["human"] = {
                name: {"code": c, "human_left_frac": _frac(int(self.human_left_px[c]), int(distinct[c])),
                       "psnr_region_db": mean(self.human_case_psnr_region.get(c, [])),
                       "psnr_human_db": mean(self.human_case_psnr_human.get(c, [])),
                       "px": int(self.human_px[c]), "indistinct_px": int(self.human_indistinct_px[c]),
                       "left_px": int(self.human_left_px[c]), "other_px": int(self.human_other_px[c]),
                       "hidden_px": int(self.human_hidden_px[c]),
                       "human_left_strict_frac": _frac(int(self.human_left_strict_px[c]),
                                                       int(self.human_distinct_strict_px[c])),
                       "left_strict_px": int(self.human_left_strict_px[c])}
                for name, c in _case_names(self.human_legend, self.human_px)}
        if obj:
            cases["object"] = {
                name: {"code": c, "object_kept_frac": _frac(int(self.object_kept_px[c]), int(self.object_px[c])),
                       "psnr_object_db": mean(self.object_case_psnr.get(c, [])),
                       "px": int(self.object_px[c]), "kept_px": int(self.object_kept_px[c]),
                       "kept_depth_px": int(self.object_kept_depth_px[c]),
                       "kept_input_px": int(self.object_kept_input_px[c]),
                       "object_kept_strict_frac": _frac(int(self.object_kept_px[c] - self.object_kept_input_px[c]),
                                                        int(self.object_px[c]))}
                for name, c in _case_names(self.object_legend, self.object_px)}
        out["cases"] = cases
        return out


TARGETS: dict[str, tuple[str, float]] = {
    "psnr_db": (">=", 30.0),
    "psnr_region_db": (">=", 28.0),
    "robot_iou": (">=", 0.97),
    "depth_median_mm": ("<=", 5.0),
    "human_left_frac": ("<=", 0.001),
    "object_kept_frac": (">=", 0.99),
}
"""The issue's targets (key -> comparison, threshold); the human/object ones apply to each case as well."""


def meets(key: str, value: float) -> bool | None:
    """Whether ``value`` meets the target for ``key`` (None when there is no target or no value)."""
    if key not in TARGETS or value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    op, thr = TARGETS[key]
    return value >= thr if op == ">=" else value <= thr
