"""Image adaptor, step 2: remove the human and the exoskeleton by filling their region with the scene behind.

Default backend, **temporal background propagation** (the camera is static, the human moves, the
table does not): each masked pixel takes its colour and depth from the nearest frame where it was
visible, tried in this order:

1. *past*: the last frame before (or at) this one where the pixel was visible (its depth: the
   running average of the agreeing readings up to then, a better estimate than one noisy reading);
2. *future*: for a pixel never seen so far, the first frame of the episode where it becomes visible
   (collected by a cheap first pass, :class:`FirstSeen`);
3. *reference*: the empty-workspace recording (``reference.mcap``), if any;
4. OpenCV inpainting (Telea or Navier-Stokes) for pixels never seen at all; their depth stays 0
   (invalid) rather than invented. The result is kept and reused while the pixel stays unseen
   (a static part of the exoskeleton, its base, hides the same pixels in every frame, and
   re-inpainting them each frame would cost tens of milliseconds for the same answer).

Only *still* pixels are learned (:class:`DepthStability`: the depth stayed put for a few frames):
an object carried or pushed across a pixel is not the scene behind it, and learning it would paint
a ghost of it wherever a person later covers its path.

A candidate is accepted only if its depth agrees with the frame: the filled surface must lie behind
whatever occludes it now (``candidate depth >= current depth - tolerance``). A candidate closer to
the camera than the hand covering the pixel cannot be what is behind the hand (it was an object that
has since moved), so the next candidate is tried instead.

State is a fixed number of (H, W) images (last-seen colour/depth, first-seen colour/depth, the
reference), never the whole video: memory is flat in episode length.

A learned video inpainter (ProPainter-style) can replace the colour through :class:`Inpainter`;
:class:`TorchScriptInpainter` runs one exported to TorchScript from a local file.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, Protocol

import cv2
import numpy as np

from stages.masks import DepthStability, bbox, dilate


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
    average_depth_frames: the background *depth* behind the human is a moving average over about
        this many agreeing observations (restarted when the surface changes), not the last single
        noisy reading: a filled pixel is an estimate, so it should be the best one (<= 1: last reading).
    still_frames: a pixel is learned as background only once its depth has stayed within the depth
        tolerance for this many frames (0: learn every visible pixel), so moving objects leave no ghosts.
    """

    depth_tol_mm: float = 20.0
    depth_tol_frac: float = 0.01
    observe_margin_px: int = 2
    spatial: Literal["telea", "ns"] = "telea"
    spatial_radius_px: int = 3
    average_depth_frames: int = 16
    still_frames: int = 3


@dataclass
class InpaintResult:
    """One inpainted frame: colour, the scene depth behind the human (0 = unknown) and a source map."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16: recorded outside the mask, background inside (0 = unknown)
    source: np.ndarray  # (H, W) uint8 FillSource codes


class Inpainter(Protocol):
    """Any inpainting backend: called on the frames of one episode in order. Each call returns new arrays
    (callers may hold a result while later frames are inpainted, e.g. while a refine batch fills)."""

    def __call__(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray) -> InpaintResult: ...


def learnable(mask: np.ndarray, margin_px: int, still: np.ndarray | None, still_frames: int) -> np.ndarray:
    """Pixels trusted as background observations: outside the mask grown by ``margin_px`` and, with
    ``still`` (:meth:`DepthStability.update`), still for at least ``still_frames`` frames."""
    out = visible_for_learning(mask, margin_px)
    if still is not None and still_frames > 1:
        out &= still >= still_frames
    return out


def visible_for_learning(mask: np.ndarray, margin_px: int) -> np.ndarray:
    """Pixels trusted as background observations: outside the mask grown by ``margin_px``."""
    return ~dilate(mask, margin_px)


def copy_where(dst: np.ndarray, src: np.ndarray, where: np.ndarray) -> None:
    """``dst[where] = src[where]`` in place for (H, W[, C]) images (cv2.copyTo: ~100x faster than numpy here).

    Row-strided views (crops of a contiguous image) work for all three: cv2 writes through ``dst``.
    """
    cv2.copyTo(src, where.view(np.uint8), dst)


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
            copy_where(self.rgb, np.ascontiguousarray(rgb), new)
            copy_where(self.depth_mm, np.ascontiguousarray(depth_mm), new)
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
        self._ref_rgb = None if reference_rgb is None else np.ascontiguousarray(reference_rgb, dtype=np.uint8)
        self._ref_depth = (
            np.ascontiguousarray(reference_depth_mm, dtype=np.uint16) if reference_depth_mm is not None
            else np.zeros((height, width), dtype=np.uint16)
        )
        self._ref_valid = np.ones((height, width), dtype=bool)
        self._no_depth = np.zeros((height, width), dtype=np.uint16)
        self._spatial_rgb = np.zeros((height, width, 3), dtype=np.uint8)
        self._spatial_done = np.zeros((height, width), dtype=bool)
        self._depth_avg = None
        self._still = (DepthStability(height, width, self.config.depth_tol_mm, self.config.depth_tol_frac)
                       if self.config.still_frames > 1 else None)
        if self.config.average_depth_frames > 1:
            from stages.depth_adapt import TemporalDepthFilter

            self._depth_avg = TemporalDepthFilter(height, width, self.config.average_depth_frames)

    def _candidates(self, box: tuple[slice, slice]) -> list[tuple[FillSource, np.ndarray, np.ndarray, np.ndarray]]:
        """(source, colour, depth, known) of each fill source, in the order tried, cropped to ``box``."""
        if self._depth_avg is not None:  # rounded here, on the crop only (not the whole average each frame)
            past_depth = np.round(self._depth_avg.mean_m_crop(box)).astype(np.uint16)
        else:
            past_depth = self._past_depth[box]
        out = [(FillSource.PAST, self._past_rgb[box], past_depth, self._past_seen[box])]
        if self._first is not None:
            out.append((FillSource.FUTURE, self._first.rgb[box], self._first.depth_mm[box], self._first.seen[box]))
        if self._ref_rgb is not None:
            out.append((FillSource.REFERENCE, self._ref_rgb[box], self._ref_depth[box], self._ref_valid[box]))
        out.append((FillSource.SPATIAL, self._spatial_rgb[box], self._no_depth[box], self._spatial_done[box]))
        return out

    def __call__(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray) -> InpaintResult:
        """Fill ``mask`` (H, W) bool in ``rgb`` (H, W, 3) uint8 / ``depth_mm`` (H, W) uint16."""
        cfg = self.config
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        depth_mm = np.ascontiguousarray(depth_mm, dtype=np.uint16)
        mask = np.ascontiguousarray(mask, dtype=bool)
        still = None if self._still is None else self._still.update(depth_mm)
        visible = learnable(mask, cfg.observe_margin_px, still, cfg.still_frames)
        copy_where(self._past_rgb, rgb, visible)
        if self._depth_avg is not None:
            self._depth_avg.update(depth_mm, visible)
        else:
            copy_where(self._past_depth, depth_mm, visible)
        self._past_seen |= visible

        out_rgb = rgb.copy()
        out_depth = depth_mm.copy()
        source = np.zeros(mask.shape, dtype=np.uint8)
        box = bbox(mask)
        if box is None:
            return InpaintResult(out_rgb, out_depth, source)
        # Only masked pixels change: the candidate tests run on the mask's bounding box (views into
        # the outputs), not on the whole frame. Whole-image masked copies (cv2) beat gathering the
        # masked pixels (numpy fancy indexing).
        d_box = depth_mm[box]
        lower = d_box.astype(np.float32) * (1.0 - cfg.depth_tol_frac) - cfg.depth_tol_mm  # candidate must be behind
        cur_unknown = d_box == 0
        todo = mask[box].copy()
        rgb_box, depth_box, source_box = out_rgb[box], out_depth[box], source[box]
        for src, c_rgb, c_depth, c_seen in self._candidates(box):
            ok = todo & c_seen & (cur_unknown | (c_depth == 0) | (c_depth >= lower))
            if not ok.any():
                continue
            copy_where(rgb_box, c_rgb, ok)
            copy_where(depth_box, c_depth, ok)
            source_box[ok] = src
            todo &= ~ok
            if not todo.any():
                break
        if todo.any():
            holes = np.zeros(mask.shape, dtype=bool)
            holes[box] = todo
            out_rgb = spatial_inpaint(out_rgb, holes, cfg.spatial, cfg.spatial_radius_px)
            depth_box[todo] = 0
            source_box[todo] = FillSource.SPATIAL
            copy_where(self._spatial_rgb, out_rgb, holes)
            self._spatial_done |= holes
        # a spatially inpainted pixel may still get the reference *depth* (empty workspace behind it)
        if self._ref_rgb is None and self._ref_depth.any():
            ref = self._ref_depth[box]
            ref_ok = (source_box == FillSource.SPATIAL) & (ref > 0) & (cur_unknown | (ref >= lower))
            copy_where(depth_box, ref, ref_ok)
        return InpaintResult(out_rgb, out_depth, source)


def spatial_inpaint(rgb: np.ndarray, holes: np.ndarray, method: str = "telea", radius_px: int = 3) -> np.ndarray:
    """OpenCV inpainting of ``holes`` (bool) in ``rgb``, run on the holes' bounding box only (speed)."""
    box = bbox(holes, 2 * radius_px + 2)  # row/column scans: cheaper than listing the holes' pixels
    if box is None:
        return rgb
    flag = cv2.INPAINT_TELEA if method == "telea" else cv2.INPAINT_NS
    roi = np.ascontiguousarray(rgb[box])
    roi_mask = holes[box].astype(np.uint8)
    if roi_mask.all():
        return rgb  # nothing to propagate from: leave as is (the whole region was never visible)
    out = rgb.copy()
    out[box] = cv2.inpaint(roi, roi_mask, radius_px, flag)
    return out


class TorchScriptInpainter:
    """A learned video inpainter (ProPainter-style, exported to TorchScript) from a **local** file.

    The module is called as ``model(frames, masks) -> frames`` with ``frames`` (T, 3, H, W) float in
    [0, 1] and ``masks`` (T, 1, H, W) float (1 = fill), on a sliding window of the last ``window``
    frames (bounded memory); the last output frame's masked pixels are used. Learned inpainters give
    no depth, so depth (and the source map) come from the temporal inpainter run alongside.
    """

    def __init__(self, path: str, temporal: TemporalInpainter, window: int = 5, device: str = "cpu") -> None:
        from collections import deque
        from pathlib import Path

        import torch

        from schemas.errors import InputError

        if not Path(path).is_file():
            raise InputError("inpainter weights not found", file=Path(path))
        self._torch = torch
        self.model = torch.jit.load(path, map_location=device).eval()
        self.device = device
        self.temporal = temporal
        self._window: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max(1, int(window)))

    def __call__(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray) -> InpaintResult:
        torch = self._torch
        base = self.temporal(rgb, depth_mm, mask)
        self._window.append((np.asarray(rgb, dtype=np.uint8), np.asarray(mask, dtype=bool)))
        if not mask.any():
            return base
        frames = torch.from_numpy(np.stack([f for f, _ in self._window])).permute(0, 3, 1, 2).float() / 255.0
        masks = torch.from_numpy(np.stack([m for _, m in self._window]).astype(np.float32))[:, None]
        with torch.no_grad():
            out = self.model(frames.to(self.device), masks.to(self.device))[-1]
        out_rgb = (out.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)
        rgb_out = base.rgb.copy()
        copy_where(rgb_out, np.ascontiguousarray(out_rgb), np.ascontiguousarray(mask))
        return InpaintResult(rgb_out, base.depth_mm, base.source)


def make_inpainter(
    spec: str,
    height: int,
    width: int,
    config: InpaintConfig | None = None,
    first_seen: FirstSeen | None = None,
    reference_rgb: np.ndarray | None = None,
    reference_depth_mm: np.ndarray | None = None,
) -> Inpainter:
    """``temporal`` (default) or ``torchscript:<path>`` (a learned inpainter; depth still temporal)."""
    from schemas.errors import InputError

    temporal = TemporalInpainter(height, width, config, first_seen, reference_rgb, reference_depth_mm)
    if spec in ("", "temporal"):
        return temporal
    if spec.startswith("torchscript:"):
        return TorchScriptInpainter(spec.split(":", 1)[1], temporal)
    raise InputError(f"unknown inpainter {spec!r}; expected 'temporal' or 'torchscript:<path>'")
