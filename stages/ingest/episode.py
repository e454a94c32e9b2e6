"""One episode's ingest: one pass over its messages (``collect``), then pairing, joint interpolation
and drop counting (``assemble``); ``ingest_episode`` is the entry point."""

from __future__ import annotations

import logging
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recording.decode import MessageDecoder, Where, decode_camera_info, decode_joint_state
from recording.reader import McapRecording
from schemas.calibration import Calibration, CameraIntrinsics
from schemas.config import DatasetConfig
from schemas.episode import FrameAllocator, IngestedEpisode
from schemas.errors import InputError
from schemas.recording import (
    N_ARM_JOINTS,
    PAIR_TOLERANCE_NS,
    TOPIC_CAMERA_INFO,
    TOPIC_DEPTH,
    TOPIC_JOINTS,
    TYPE_CAMERA_INFO,
    TYPE_IMAGE,
    TYPE_JOINT_STATE,
    EpisodeSpan,
    encoder_joint_names,
)
from stages.ingest.joints import JointColumns, arm_at_frames, arm_stats, bracket_frames, interpolation_weights
from stages.ingest.open import with_recording
from stages.ingest.pairing import FrameStore, pair_by_stamp
from stages.ingest.rules import Clock, ImageReader, check_intrinsics, choose_color_topic, require_topic

log = logging.getLogger("stages.ingest")  # one logger for the whole stage (the name its lines always had)

LOG_WINDOW_MARGIN_NS = 3_000_000_000
"""An episode's messages are fetched by *log* time from ``start - margin`` to ``stop + margin``
(plus ``max_joint_gap_ms``), while the contract's times are header stamps. Transport latency
between stamp and log time is far below this on real rigs."""

MAX_WINDOW_LAG_NS = 1_000_000_000
"""If any message fetched shows ``|log time - stamp|`` above this (or the window holds no colour
frame of the span), the window might have missed messages stamped inside the episode, so the
episode is read again without a window."""


@dataclass
class _Collected:
    """What one pass over an episode's messages gathered (kept frames only, in stamp order)."""

    color_ns: list[int] = field(default_factory=list)
    color_index: list[int] = field(default_factory=list)
    rgb: FrameStore = field(default_factory=lambda: FrameStore(np.uint8))
    depth_ns: list[int] = field(default_factory=list)
    depth: FrameStore = field(default_factory=lambda: FrameStore(np.uint16))
    depth_index: list[int] = field(default_factory=list)
    # Flat machine arrays, not lists of objects: a 10-minute episode has 60 000 readings, and a list of
    # small arrays would cost ~30 times their bytes (memory flat in episode length, issue 12).
    joint_ns: array = field(default_factory=lambda: array("q"))
    joint_raw: array = field(default_factory=lambda: array("d"))  # n_arms * 8 values per reading
    frames_in: int = 0
    duplicate_color: int = 0
    duplicates: dict[str, int] = field(default_factory=dict)
    nan_readings: dict[str, int] = field(default_factory=dict)
    last_depth_ns: int | None = None
    last_joint_ns: int | None = None
    last_color_ns: int | None = None
    max_lag_ns: int = 0


class _EpisodeIngest:
    """One episode's ingest over an opened recording (see ``ingest_episode``)."""

    def __init__(self, rec: McapRecording, span: EpisodeSpan, config: DatasetConfig, calibration: Calibration,
                 joint_lower_rad: dict[str, np.ndarray], salvage: bool, allocate: FrameAllocator | None = None,
                 ) -> None:
        self.rec, self.span, self.config, self.calibration = rec, span, config, calibration
        self.salvage = salvage
        self.allocate = allocate
        self.arms = config.arm_names
        self.lower = {a: np.asarray(joint_lower_rad[a], dtype=np.float64) for a in self.arms}
        self.required = [name for a in self.arms for name in encoder_joint_names(a)]
        self.gap_ns = int(round(config.max_joint_gap_ms * 1e6))
        self.decoder = MessageDecoder(rec.path)
        self.images = ImageReader(rec, self.decoder)
        self.joint_columns = JointColumns(self.required)

    # --- the pass ---------------------------------------------------------------------------------

    def _in_span(self, t: int, pad: int = 0) -> bool:
        s = self.span
        return (s.start_ns is None or t >= s.start_ns - pad) and (s.stop_ns is None or t <= s.stop_ns + pad)

    def collect(self, window: tuple[int, int] | None) -> _Collected:
        rec = self.rec
        c = _Collected(rgb=FrameStore(np.uint8, self.allocate), depth=FrameStore(np.uint16, self.allocate))
        color_topic = self.color_topic
        clocks = {t: Clock(rec.path, t) for t in (color_topic, TOPIC_DEPTH, TOPIC_JOINTS)}
        start, end = window if window is not None else (None, None)
        for raw in rec.messages([color_topic, TOPIC_DEPTH, TOPIC_JOINTS], start_log_ns=start, end_log_ns=end):
            msg, t, where = self.images.decode(raw)
            c.max_lag_ns = max(c.max_lag_ns, abs(raw.log_time_ns - t))
            fresh = clocks[raw.topic].accept(t, raw.index)
            if raw.topic == color_topic:
                c.last_color_ns = t
                if not self._in_span(t):
                    continue
                c.frames_in += 1
                if not fresh:
                    c.duplicate_color += 1
                    continue
                c.color_ns.append(t)
                c.color_index.append(raw.index)
                c.rgb.append(self.images.color(raw, msg, where))
            elif raw.topic == TOPIC_DEPTH:
                c.last_depth_ns = t
                if fresh and self._in_span(t, PAIR_TOLERANCE_NS):
                    c.depth_ns.append(t)
                    c.depth_index.append(raw.index)
                    c.depth.append(self.images.depth(raw, msg, where))
            else:
                c.last_joint_ns = t
                if fresh and self._in_span(t, self.gap_ns):
                    self._add_reading(c, decode_joint_state(msg, raw.log_time_ns, where), t, where)
        c.duplicates = {t: clk.duplicates for t, clk in clocks.items() if clk.duplicates}
        return c

    def _add_reading(self, c: _Collected, js: Any, t: int, where: Where) -> None:
        values = np.asarray(js.positions, dtype=np.float64)[self.joint_columns(js.names, where)]
        bad = ~np.isfinite(values)
        if bad.any():
            names = [self.required[i] for i in np.flatnonzero(bad)]
            if not self.salvage:
                raise where.error(f"encoder reading is {values[bad][0]} for joint {names[0]}"
                                  + (f" (also {names[1:]})" if len(names) > 1 else ""), key=names[0])
            for name in names:
                arm = name.split("_", 1)[0]
                c.nan_readings[arm] = c.nan_readings.get(arm, 0) + 1
            return
        c.joint_ns.append(t)
        c.joint_raw.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())

    # --- assembling -------------------------------------------------------------------------------

    def intrinsics(self, hw: tuple[int, int]) -> CameraIntrinsics:
        cam = self.calibration.camera
        if cam is not None:
            check_intrinsics(cam, hw, Where(self.rec.path, self.color_topic), "calibration.yaml camera")
            return cam
        messages = self.rec.messages([TOPIC_CAMERA_INFO])
        try:
            raw = next(messages, None)  # the first CameraInfo of the file; intrinsics are static
        finally:
            messages.close()
        if raw is None:  # only possible in a salvaged file whose camera_info lay beyond the damage
            raise InputError("no CameraInfo before the damage and calibration.yaml has no camera", file=self.rec.path,
                             topic=TOPIC_CAMERA_INFO)
        where = Where(self.rec.path, raw.topic, raw.index)
        intr = decode_camera_info(self.decoder.fields(raw), where)
        check_intrinsics(intr, hw, where, "CameraInfo")
        return intr

    def run(self) -> IngestedEpisode:
        rec, span = self.rec, self.span
        self.color_topic = choose_color_topic(rec)
        require_topic(rec, TOPIC_DEPTH, TYPE_IMAGE, "aligned depth images")
        require_topic(rec, TOPIC_JOINTS, TYPE_JOINT_STATE, "exoskeleton joint states")
        if self.calibration.camera is None:
            require_topic(rec, TOPIC_CAMERA_INFO, TYPE_CAMERA_INFO,
                          "camera intrinsics; calibration.yaml has no camera section")
        window = None
        if span.start_ns is not None or span.stop_ns is not None:
            pad = LOG_WINDOW_MARGIN_NS + self.gap_ns
            window = (span.start_ns - pad if span.start_ns is not None else None,
                      span.stop_ns + pad if span.stop_ns is not None else None)
        c = self.collect(window)
        if window is not None and (c.max_lag_ns > MAX_WINDOW_LAG_NS or c.frames_in == 0):
            # The window is on log time, the span on stamps: if they disagree by a lot (or the window
            # found nothing at all), the window may have missed frames; read everything instead.
            log.info("%s: log times differ from stamps by up to %.3f s (%d frames in the window); re-reading "
                     "without a time window", span.label, c.max_lag_ns / 1e9, c.frames_in)
            c = None  # free the first pass's frames before the second
            c = self.collect(None)
        return self.assemble(c)

    def assemble(self, c: _Collected) -> IngestedEpisode:
        rec, span = self.rec, self.span
        damage = rec.damage
        color_ns = np.asarray(c.color_ns, dtype=np.int64)
        if c.frames_in == 0:
            where = "between its start and stop" if span.start_ns is not None else "in the file"
            extra = f"; {damage.describe()}" if damage is not None else ""
            raise InputError(f"empty episode: no colour frames {where}{extra}", file=rec.path, topic=self.color_topic)

        # Colour <-> depth: equal stamps within 1 ms.
        depth_ns = np.asarray(c.depth_ns, dtype=np.int64)
        match = pair_by_stamp(color_ns, depth_ns)
        paired = match >= 0
        if paired.any():
            hw_c = self.images.size[self.color_topic]
            hw_d = self.images.size[TOPIC_DEPTH]
            if hw_c != hw_d:
                first = int(np.flatnonzero(paired)[0])
                raise InputError(f"depth is {hw_d[1]}x{hw_d[0]} (WxH) but colour is {hw_c[1]}x{hw_c[0]}; depth "
                                 "must be registered to colour", file=rec.path, topic=TOPIC_DEPTH,
                                 frame=c.depth_index[int(match[first])], key="width")
        truncated = np.zeros(color_ns.shape[0], dtype=bool)
        if damage is not None and c.last_depth_ns is not None:
            # Depth for these may simply lie beyond the damage.
            truncated |= ~paired & (color_ns > c.last_depth_ns - PAIR_TOLERANCE_NS)
        elif damage is not None:
            truncated |= ~paired

        # Joints: map every reading, then interpolate at colour stamps between bracketing readings.
        joint_ns = np.asarray(c.joint_ns, dtype=np.int64)
        n_read = joint_ns.shape[0]
        raw = np.asarray(c.joint_raw, dtype=np.float64).reshape(n_read, 8 * len(self.arms))
        c.joint_raw = array("d")
        br = bracket_frames(joint_ns, color_ns, self.gap_ns)
        if damage is not None and c.last_joint_ns is not None:
            truncated |= ~br.bracketed & (br.lo >= 0) & ~br.has_hi & (color_ns > c.last_joint_ns)

        no_depth = ~paired & ~truncated
        joint_gap = paired & ~br.bracketed & ~truncated
        keep = np.flatnonzero(paired & br.bracketed)
        drops = {"no_depth": int(no_depth.sum()), "joint_gap": int(joint_gap.sum())}
        if c.duplicate_color:
            drops["duplicate_stamp"] = c.duplicate_color
        frames_in = c.frames_in
        stats: dict[str, Any] = {"colour_topic": self.color_topic}
        if c.duplicates:
            stats["duplicate_stamps"] = dict(c.duplicates)
        if damage is not None:
            lost = self._estimate_lost(color_ns, c.last_color_ns)
            drops["truncated"] = int(truncated.sum()) + lost
            frames_in += lost
            stats["truncated"] = {**damage.to_dict(), "estimated_lost_frames": lost}

        # Interpolate at kept stamps (float64 ns differences; exact hits use the reading itself).
        t = color_ns[keep]
        a, b = br.lo_c[keep], br.hi_c[keep]
        w = interpolation_weights(joint_ns, t, a, b)
        joints_rad: dict[str, np.ndarray] = {}
        gripper_width_m: dict[str, np.ndarray] = {}
        for k, arm in enumerate(self.arms):
            enc = raw[:, 8 * k:8 * k + 8]
            joints_rad[arm], gripper_width_m[arm] = arm_at_frames(enc, self.calibration.arms[arm], self.lower[arm],
                                                                  a, b, w)
            stats[arm] = arm_stats(self.span, joint_ns, enc, c.nan_readings.get(arm, 0))

        hw = self.images.size[self.color_topic]
        intrinsics = self.intrinsics(hw)
        rgb = c.rgb.drain(keep, (*hw, 3))
        depth = c.depth.drain(match[keep], hw)
        if any(drops.values()):
            log.info("%s: %d of %d frames kept; drops %s", span.label, keep.size, frames_in, drops)
        return IngestedEpisode(
            label=span.label,
            source_file=str(rec.path),
            task=span.task or self.config.task,
            intrinsics=intrinsics,
            stamps_ns=t.astype(np.int64),
            source_frame_index=np.asarray(c.color_index, dtype=np.int64)[keep],
            rgb=rgb,
            depth_mm=depth,
            joints_rad=joints_rad,
            gripper_width_m=gripper_width_m,
            frames_in=frames_in,
            drops=drops,
            encoder_stats=stats,
        )

    def _estimate_lost(self, color_ns: np.ndarray, last_color_ns: int | None) -> int:
        """Colour frames the span would still have held after the damage, at the observed rate."""
        stop = self.span.stop_ns
        if stop is None or color_ns.shape[0] < 2 or last_color_ns is None or stop <= last_color_ns:
            return 0
        period = float(np.median(np.diff(color_ns)))
        return int((stop - last_color_ns) // period) if period > 0 else 0


def ingest_episode(
    span: EpisodeSpan,
    config: DatasetConfig,
    calibration: Calibration,
    joint_lower_rad: dict[str, np.ndarray],
    salvage: bool = False,
    allocate: FrameAllocator | None = None,
) -> IngestedEpisode:
    """Stream one episode of a recording into paired RGB-D frames with robot joints at colour stamps.

    ``joint_lower_rad[arm]`` (7,) are the robot URDF's lower joint limits (the wrap-around range
    starts there). Required topics: colour (raw or compressed), aligned depth, joint states, and
    CameraInfo when ``calibration.camera`` is None. Kept frames have depth paired within 1 ms and
    two joint readings around them at most ``config.max_joint_gap_ms`` apart; the others are
    counted in ``drops`` (``no_depth``, ``joint_gap``, ``duplicate_stamp``, ``truncated``).
    ``encoder_stats[arm]`` holds raw-encoder statistics over the span (``n_readings``,
    ``nan_readings``, ``ptp_rad``, ``std_rad``, gripper ptp/std, ``max_gap_ms``, ``rate_hz``).

    Every bad input is an ``InputError`` naming file, topic, frame (message index within its topic)
    and key. ``salvage=True`` converts what precedes damage in a truncated or corrupt file.

    ``allocate``: where the frames go while collected and the output's ``rgb`` / ``depth_mm`` (None:
    RAM). The pipeline passes one that maps files of its stage cache, so an episode of any length
    keeps about two 8 MB blocks of frames resident instead of all of them (see ``FrameStore``).
    """
    for arm in config.arm_names:
        if arm not in calibration.arms:
            raise InputError(f"no calibration for arm {arm!r} (dataset.yaml has it)", key=f"arms.{arm}")
        lower = np.asarray(joint_lower_rad.get(arm, np.zeros(0)))
        if lower.shape != (N_ARM_JOINTS,):
            raise ValueError(f"joint_lower_rad[{arm!r}] must have shape (7,), got {lower.shape}")
    return with_recording(Path(span.file), salvage,
                          lambda rec: _EpisodeIngest(rec, span, config, calibration, joint_lower_rad, salvage,
                                                            allocate).run())
