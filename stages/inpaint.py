"""Image adaptor, step 2: remove the human and the exoskeleton by filling their region with the scene behind.

Default backend, **temporal background propagation** (the camera is static, the human moves, the
table does not): each masked pixel takes its colour and depth from the nearest frame where it was
visible, tried in this order:

1. *past*: the last frame before (or at) this one where the pixel was visible;
2. *future*: for a pixel never seen so far, the first frame of the episode where it becomes visible
   (collected by a cheap first pass, :class:`FirstSeen`);
3. *reference*: the empty-workspace recording (``reference.mcap``), if any;
4. OpenCV inpainting (Telea or Navier-Stokes) for pixels never seen at all; their depth stays 0
   (invalid) rather than invented.

A candidate is accepted only if its depth agrees with the frame: the filled surface must lie behind
whatever occludes it now (``candidate depth >= current depth - tolerance``). A candidate closer to
the camera than the hand covering the pixel cannot be what is behind the hand (it was an object that
has since moved), so the next candidate is tried instead.

State is a fixed number of (H, W) images (last-seen colour/depth, first-seen colour/depth, the
reference), never the whole video: memory is flat in episode length.

A learned video inpainter (ProPainter-style) can replace this through :class:`Inpainter`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, Protocol

import cv2
import numpy as np

from stages.masks import dilate


class FillSource(IntEnum):
    """Where an output pixel came from (the ``source`` map of :class:`InpaintResult`, for QA)."""

    OBSERVED = 0  # not masked: the recorded pixel
    PAST = 1
    FUTURE = 2
    REFERENCE = 3
    SPATIAL = 4  # OpenCV inpainting, no depth


@dataclass(frozen=True)
class InpaintConfig:
    """Knobs of the temporal inpainter.

    depth_tol_mm, depth_tol_frac: how far in front of the current occluder a candidate may be and
        still count as "behind it" (sensor noise; relative part grows with distance).
    observe_margin_px: pixels this close to the mask are not learned as background (their colour
        mixes hand and scene on real cameras, which would leave a halo).
    spatial: OpenCV method for never-seen pixels, ``telea`` or ``ns``; spatial_radius_px its radius.
    """

    depth_tol_mm: float = 20.0
    depth_tol_frac: float = 0.01
    observe_margin_px: int = 2
    spatial: Literal["telea", "ns"] = "telea"
    spatial_radius_px: int = 3


@dataclass
class InpaintResult:
    """One inpainted frame: colour, the scene depth behind the human (0 = unknown) and a source map."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16: recorded outside the mask, background inside (0 = unknown)
    source: np.ndarray  # (H, W) uint8 FillSource codes


class Inpainter(Protocol):
    """Any inpainting backend: called on the frames of one episode in order."""

    def __call__(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray) -> InpaintResult: ...


def visible_for_learning(mask: np.ndarray, margin_px: int) -> np.ndarray:
    """Pixels trusted as background observations: outside the mask grown by ``margin_px``."""
    return ~dilate(mask, margin_px)


class FirstSeen:
    """First pass accumulator: colour and depth of each pixel at the first frame where it is visible."""

    def __init__(self, height: int, width: int) -> None:
        self.rgb = np.zeros((height, width, 3), dtype=np.uint8)
        self.depth_mm = np.zeros((height, width), dtype=np.uint16)
        self.seen = np.zeros((height, width), dtype=bool)

    def observe(self, rgb: np.ndarray, depth_mm: np.ndarray, visible: np.ndarray) -> None:
        """Record pixels visible now and never seen before (call on frames in order)."""
        new = visible & ~self.seen
        if new.any():
            np.copyto(self.rgb, rgb, where=new[..., None])
            np.copyto(self.depth_mm, depth_mm, where=new)
            self.seen |= new


class TemporalInpainter:
    """Default inpainter (see module docstring). One per episode; call on frames in order."""

    def __init__(
        self,
        height: int,
        width: int,
        config: InpaintConfig | None = None,
        first_seen: FirstSeen | None = None,
        reference_rgb: np.ndarray | None = None,
        reference_depth_mm: np.ndarray | None = None,
    ) -> None:
        self.config = config or InpaintConfig()
        self._past_rgb = np.zeros((height, width, 3), dtype=np.uint8)
        self._past_depth = np.zeros((height, width), dtype=np.uint16)
        self._past_seen = np.zeros((height, width), dtype=bool)
        self._first = first_seen
        self._ref_rgb = reference_rgb
        self._ref_depth = (
            reference_depth_mm if reference_depth_mm is not None else np.zeros((height, width), dtype=np.uint16)
        )

    def _depth_ok(self, cand_mm: np.ndarray, cur_mm: np.ndarray) -> np.ndarray:
        """Candidate lies behind (or at) the current surface, or one of the two depths is unknown."""
        cfg = self.config
        cand = cand_mm.astype(np.float32)
        cur = cur_mm.astype(np.float32)
        return (cand == 0) | (cur == 0) | (cand >= cur - (cfg.depth_tol_mm + cfg.depth_tol_frac * cur))

    def __call__(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray) -> InpaintResult:
        """Fill ``mask`` (H, W) bool in ``rgb`` (H, W, 3) uint8 / ``depth_mm`` (H, W) uint16."""
        cfg = self.config
        visible = visible_for_learning(mask, cfg.observe_margin_px)
        np.copyto(self._past_rgb, rgb, where=visible[..., None])
        np.copyto(self._past_depth, depth_mm, where=visible)
        self._past_seen |= visible

        out_rgb = np.array(rgb, dtype=np.uint8, copy=True)
        out_depth = np.array(depth_mm, dtype=np.uint16, copy=True)
        source = np.zeros(mask.shape, dtype=np.uint8)
        idx = np.flatnonzero(mask)  # work on the masked pixels only: cost follows the mask's size
        if idx.size == 0:
            return InpaintResult(out_rgb, out_depth, source)
        cur = depth_mm.reshape(-1)[idx]
        todo = np.ones(idx.size, dtype=bool)
        chosen_rgb = np.zeros((idx.size, 3), dtype=np.uint8)
        chosen_depth = np.zeros(idx.size, dtype=np.uint16)
        chosen_src = np.full(idx.size, FillSource.SPATIAL, dtype=np.uint8)

        candidates: list[tuple[FillSource, np.ndarray | None, np.ndarray, np.ndarray | None]] = [
            (FillSource.PAST, self._past_rgb, self._past_depth, self._past_seen)
        ]
        if self._first is not None:
            candidates.append((FillSource.FUTURE, self._first.rgb, self._first.depth_mm, self._first.seen))
        if self._ref_rgb is not None:
            candidates.append((FillSource.REFERENCE, self._ref_rgb, self._ref_depth, None))
        for src, c_rgb, c_depth, c_seen in candidates:
            c_d = c_depth.reshape(-1)[idx]
            ok = todo & self._depth_ok(c_d, cur)
            if c_seen is not None:
                ok &= c_seen.reshape(-1)[idx]
            if not ok.any():
                continue
            chosen_rgb[ok] = c_rgb.reshape(-1, 3)[idx[ok]]
            chosen_depth[ok] = c_d[ok]
            chosen_src[ok] = src
            todo &= ~ok
            if not todo.any():
                break
        # a pixel without a candidate may still get the reference *depth* (empty workspace behind it)
        if todo.any() and self._ref_rgb is None:
            ref_d = self._ref_depth.reshape(-1)[idx]
            use = todo & self._depth_ok(ref_d, cur) & (ref_d > 0)
            chosen_depth[use] = ref_d[use]

        out_rgb.reshape(-1, 3)[idx] = chosen_rgb
        out_depth.reshape(-1)[idx] = chosen_depth
        source.reshape(-1)[idx] = chosen_src
        if todo.any():
            holes = np.zeros(mask.shape, dtype=bool)
            holes.reshape(-1)[idx[todo]] = True
            out_rgb = spatial_inpaint(out_rgb, holes, cfg.spatial, cfg.spatial_radius_px)
        return InpaintResult(out_rgb, out_depth, source)


def spatial_inpaint(rgb: np.ndarray, holes: np.ndarray, method: str = "telea", radius_px: int = 3) -> np.ndarray:
    """OpenCV inpainting of ``holes`` (bool) in ``rgb``, run on the holes' bounding box only (speed)."""
    ys, xs = np.nonzero(holes)
    if ys.size == 0:
        return rgb
    pad = 2 * radius_px + 2
    h, w = holes.shape
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
    flag = cv2.INPAINT_TELEA if method == "telea" else cv2.INPAINT_NS
    roi = np.ascontiguousarray(rgb[y0:y1, x0:x1])
    roi_mask = holes[y0:y1, x0:x1].astype(np.uint8)
    if roi_mask.all():
        return rgb  # nothing to propagate from: leave as is (the whole region was never visible)
    out = rgb.copy()
    out[y0:y1, x0:x1] = cv2.inpaint(roi, roi_mask, radius_px, flag)
    return out
