"""Visual QA a person can look at: per episode an MP4 (input | masks | adapted) and a contact sheet PNG.

The masks panel shows the recorded frame dimmed, the human/exoskeleton region tinted red, the
visible robot (after the z-test) outlined in green and kept foreground the masks were unsure of
(:attr:`stages.masks.MaskResult.uncertain`) tinted yellow: a glance tells whether the hands were
caught, whether a held object survived and whether the robot hides behind what is in front of it.
The contact sheet has one row per sampled frame and a fourth column with the adapted depth, plus a
last row for the frame with the most uncertain pixels (where a miss is likeliest), if any.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import av
import cv2
import numpy as np

if TYPE_CHECKING:
    from stages.visual import AdaptedFrame

PANEL_SCALE = 0.5
"""Each panel is drawn at this fraction of the frame size (640x360 -> 320x180; three panels per row)."""


def mask_panel(rgb: np.ndarray, human_mask: np.ndarray, robot_mask: np.ndarray | None,
               uncertain_mask: np.ndarray | None = None) -> np.ndarray:
    """The frame dimmed, the human region tinted red, uncertain kept foreground yellow, the robot's
    visible silhouette outlined in green."""
    out = (rgb.astype(np.float32) * 0.6).astype(np.uint8)
    red = np.array([255, 40, 40], np.float32)
    out[human_mask] = (0.45 * out[human_mask] + 0.55 * red).astype(np.uint8)
    if uncertain_mask is not None and uncertain_mask.any():
        yellow = np.array([255, 230, 0], np.float32)
        out[uncertain_mask] = (0.35 * out[uncertain_mask] + 0.65 * yellow).astype(np.uint8)
    if robot_mask is not None and robot_mask.any():
        contours, _ = cv2.findContours(robot_mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, (40, 255, 40), 1)
    return out


def depth_panel(depth_mm: np.ndarray, max_mm: float = 2000.0) -> np.ndarray:
    """Depth as a turbo colour map (near = blue), invalid (0) black."""
    d = np.clip(depth_mm.astype(np.float32) / max_mm, 0, 1)
    vis = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    vis[depth_mm == 0] = 0
    return vis


def _label(img: np.ndarray, text: str) -> np.ndarray:
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _small(img: np.ndarray, scale: float) -> np.ndarray:
    h, w = img.shape[:2]
    return cv2.resize(img, (int(w * scale) // 2 * 2, int(h * scale) // 2 * 2), interpolation=cv2.INTER_AREA)


class EpisodeQA:
    """Collects an episode's frames into ``<stem>.mp4`` and ``<stem>_sheet.png`` (call :meth:`add` in order)."""

    def __init__(self, out_dir: str | Path, stem: str, fps: float, n_frames: int, sheet_rows: int = 4,
                 scale: float = PANEL_SCALE) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.video_path = self.out_dir / f"{stem}.mp4"
        self.sheet_path = self.out_dir / f"{stem}_sheet.png"
        self.scale = scale
        self.fps = max(1, int(round(fps)))
        picks = np.linspace(0, max(n_frames - 1, 0), min(sheet_rows, max(n_frames, 1)))
        self._sheet_at = {int(i) for i in picks.round()}
        self._rows: list[np.ndarray] = []
        self._most_uncertain: tuple[int, int, np.ndarray] | None = None  # (pixels, frame, sheet row)
        self._container: av.container.OutputContainer | None = None
        self._stream = None

    def _open(self, width: int, height: int) -> None:
        self._container = av.open(str(self.video_path), mode="w")
        self._stream = self._container.add_stream("libx264", rate=self.fps)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = {"crf": "23", "preset": "veryfast"}

    def add(self, index: int, input_rgb: np.ndarray, adapted_rgb: np.ndarray, human_mask: np.ndarray,
            robot_mask: np.ndarray | None, adapted_depth_mm: np.ndarray | None = None,
            uncertain_mask: np.ndarray | None = None) -> None:
        """Add frame ``index`` (its recorded colour, adapted colour, masks and adapted depth)."""
        n_uncertain = 0 if uncertain_mask is None else int(np.count_nonzero(uncertain_mask))
        panels = [
            _label(_small(input_rgb, self.scale), f"input #{index}"),
            _label(_small(mask_panel(input_rgb, human_mask, robot_mask, uncertain_mask), self.scale),
                   f"masks ({n_uncertain} px unsure)" if n_uncertain else "masks"),
            _label(_small(adapted_rgb, self.scale), "adapted"),
        ]
        row = np.concatenate(panels, axis=1)
        if self._container is None:
            self._open(row.shape[1], row.shape[0])
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(row), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        best = self._most_uncertain
        wanted = index in self._sheet_at
        if wanted or (n_uncertain > 0 and (best is None or n_uncertain > best[0])):
            extra = _small(depth_panel(adapted_depth_mm), self.scale) if adapted_depth_mm is not None else None
            sheet_row = row if extra is None else np.concatenate([row, _label(extra, "depth")], axis=1)
            if wanted:
                self._rows.append(sheet_row)
            if n_uncertain > 0 and (best is None or n_uncertain > best[0]):
                self._most_uncertain = (n_uncertain, index, sheet_row)

    def callback(self, input_rgb: np.ndarray) -> Callable[[AdaptedFrame], None]:
        """An ``on_frame`` for :func:`stages.visual.visual_episode`: ``input_rgb`` is the episode's (N, H, W, 3)."""

        def on_frame(fr: AdaptedFrame) -> None:
            self.add(fr.index, input_rgb[fr.index], fr.rgb, fr.human_mask, fr.robot_mask, fr.depth_mm,
                     fr.uncertain_mask)

        return on_frame

    def close(self) -> tuple[Path, Path]:
        """Finish the MP4 and write the contact sheet; returns (mp4 path, png path)."""
        if self._container is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            self._container = None
        rows = list(self._rows)
        if self._most_uncertain is not None and self._most_uncertain[1] not in self._sheet_at:
            rows.append(self._most_uncertain[2])  # where a miss is likeliest: worth a look
        if rows:
            sheet = np.concatenate(rows, axis=0)
            cv2.imwrite(str(self.sheet_path), sheet[..., ::-1])
        return self.video_path, self.sheet_path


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
