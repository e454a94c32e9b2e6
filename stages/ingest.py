"""Ingest stage: MCAP recording -> episodes of paired RGB-D frames with robot joints at colour stamps.

Implements ``../shared/contract/RECORDING.md`` (MCAP topics, time rules, episodes):

* ``scan_episodes(path)`` finds the episodes of a file from its ``/episode`` markers.
* ``ingest_episode(span, ...)`` streams one episode: colour (raw ``rgb8``/``bgr8`` or compressed
  ``jpeg``/``png``), depth (``16UC1`` mm or ``32FC1`` m, -> uint16 mm), joint states; pairs colour
  and depth by equal stamps (within 1 ms), maps every encoder reading to robot joints and gripper
  width, then interpolates them linearly at each colour stamp. Frames that cannot be completed
  are dropped and counted by reason.
* ``read_reference(path)`` reads the depth (and optionally colour) frames of ``reference.mcap``.

Both message encodings (ROS 2 CDR and JSON) are read; time is ``header.stamp`` where a message
has a header, else its log time. Files are never loaded whole: an indexed file is read through
its chunk index restricted to the episode's time window, others front to back.

Decisions where the contract is silent (also in the docstrings below):

* ``/episode``: a second ``start`` before ``stop``, a ``stop`` without ``start``, a ``start`` never
  stopped, a zero-length span and unknown commands are ``InputError`` (the rig's markers are
  ambiguous; we do not guess). Commands are matched after stripping whitespace, case-insensitive;
  ``start:<task>`` takes the text after the first ``:`` (stripped; empty means the default task).
* A span is ``start <= stamp <= stop``. A colour frame exactly at a joint reading's stamp is
  bracketed by that reading alone (gap 0); otherwise the readings just before and just after it
  must be at most ``max_joint_gap_ms`` apart (inclusive).
* If both colour topics carry messages, the raw one is used (lossless).
* Equal stamps twice on a topic: the later message is ignored, whatever it holds (a colour one
  counts as the drop ``duplicate_stamp``; joint and depth ones are counted per topic in
  ``encoder_stats['duplicate_stamps']``); a stamp *smaller* than the previous one is ``InputError``.
  For encoders this keeps the reading the rig stamped first: a re-sent message repeats it, and
  two different readings at one instant cannot both be right (averaging would invent a third).
* ``salvage=True`` converts what precedes damage in a truncated or corrupt file; frames that the
  damage left incomplete, plus (when the span's ``stop`` is known) the colour frames the lost tail
  would have held at the observed frame rate, are counted in ``drops['truncated']`` and in
  ``frames_in``; ``encoder_stats['truncated']`` says where the data ends. In salvage mode a
  joint reading with NaN is skipped and counted (``encoder_stats[arm]['nan_readings']``) instead
  of raising.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.mapping import encoders_to_joints, wrap_to_range
from recording.decode import (
    MessageDecoder,
    Where,
    check_topic_type,
    color_to_rgb,
    compressed_to_rgb,
    decode_camera_info,
    decode_compressed,
    decode_image,
    decode_joint_state,
    decode_string,
    depth_to_mm,
    stamp_ns,
)
from recording.reader import IndexedReadError, McapRecording, RawMessage
from schemas.calibration import Calibration, CameraIntrinsics
from schemas.config import DatasetConfig
from schemas.episode import IngestedEpisode
from schemas.errors import InputError
from schemas.recording import (
    N_ARM_JOINTS,
    PAIR_TOLERANCE_NS,
    TOPIC_CAMERA_INFO,
    TOPIC_COLOR,
    TOPIC_COLOR_COMPRESSED,
    TOPIC_DEPTH,
    TOPIC_EPISODE,
    TOPIC_JOINTS,
    TYPE_CAMERA_INFO,
    TYPE_COMPRESSED_IMAGE,
    TYPE_IMAGE,
    TYPE_JOINT_STATE,
    TYPE_STRING,
    EpisodeSpan,
    encoder_joint_names,
)

log = logging.getLogger(__name__)

LOG_WINDOW_MARGIN_NS = 3_000_000_000
"""An episode's messages are fetched by *log* time from ``start - margin`` to ``stop + margin``
(plus ``max_joint_gap_ms``), while the contract's times are header stamps. Transport latency
between stamp and log time is far below this on real rigs."""

MAX_WINDOW_LAG_NS = 1_000_000_000
"""If any message fetched shows ``|log time - stamp|`` above this (or the window holds no colour
frame of the span), the window might have missed messages stamped inside the episode, so the
episode is read again without a window."""

def _with_recording[T](path: Path, salvage: bool, fn: Callable[[McapRecording], T]) -> T:
    """Run ``fn`` on the opened recording; if the index turns out to lie (corrupt chunk behind an
    intact summary), run it again reading the file front to back, which locates the damage."""
    try:
        with McapRecording(path, salvage=salvage) as rec:
            return fn(rec)
    except IndexedReadError as exc:
        log.warning("%s: reading through the index failed (%s); reading the file sequentially", path, exc)
        with McapRecording(path, salvage=salvage, force_sequential=True) as rec:
            return fn(rec)


def _fmt_s(t_ns: int) -> str:
    return f"{t_ns} ns ({t_ns / 1e9:.3f} s)"


def _require_topic(rec: McapRecording, topic: str, type_name: str, what: str) -> None:
    if not rec.has_messages(topic):
        present = ", ".join(sorted(t for t in rec.topics if rec.has_messages(t))) or "none"
        raise InputError(f"missing required topic ({what}); topics with messages: {present}", file=rec.path,
                         topic=topic)
    check_topic_type(rec.topics[topic], type_name, rec.path)


def _color_topic(rec: McapRecording) -> str:
    """The raw colour topic if it has messages, else the compressed one; InputError if neither."""
    raw, comp = rec.has_messages(TOPIC_COLOR), rec.has_messages(TOPIC_COLOR_COMPRESSED)
    if raw and comp:
        log.info("%s: both colour topics present; using the raw one (%s)", rec.path, TOPIC_COLOR)
    if raw or not comp:
        _require_topic(rec, TOPIC_COLOR, TYPE_IMAGE, f"colour images; or {TOPIC_COLOR_COMPRESSED}")
        return TOPIC_COLOR
    _require_topic(rec, TOPIC_COLOR_COMPRESSED, TYPE_COMPRESSED_IMAGE, "compressed colour images")
    return TOPIC_COLOR_COMPRESSED


class _Clock:
    """Per-topic time order: equal stamps are duplicates (ignored), earlier stamps an InputError."""

    def __init__(self, file: Path, topic: str) -> None:
        self.file, self.topic = file, topic
        self.last_ns: int | None = None
        self.last_index: int | None = None
        self.duplicates = 0

    def accept(self, t_ns: int, index: int) -> bool:
        if self.last_ns is not None:
            if t_ns < self.last_ns:
                raise InputError(
                    f"time goes backwards: stamp {_fmt_s(t_ns)} is {(self.last_ns - t_ns) / 1e6:.3f} ms before "
                    f"frame {self.last_index}'s {_fmt_s(self.last_ns)}",
                    file=self.file, topic=self.topic, frame=index, key="header.stamp",
                )
            if t_ns == self.last_ns:
                self.duplicates += 1
                return False
        self.last_ns, self.last_index = t_ns, index
        return True


class _ImageReader:
    """Decodes colour / depth messages to arrays, checking that every frame has one size."""

    def __init__(self, rec: McapRecording, decoder: MessageDecoder) -> None:
        self.rec, self.decoder = rec, decoder
        self.size: dict[str, tuple[int, int]] = {}  # topic -> (height, width)

    def decode(self, raw: RawMessage) -> tuple[Any, int, Where]:
        """The decoded message, its time (contract rule) and where it is, for errors."""
        where = Where(self.rec.path, raw.topic, raw.index)
        msg = self.decoder.fields(raw)
        return msg, stamp_ns(msg, raw.log_time_ns, where), where

    def color(self, raw: RawMessage, msg: Any, where: Where) -> np.ndarray:
        if raw.topic == TOPIC_COLOR_COMPRESSED:
            rgb = compressed_to_rgb(decode_compressed(msg, raw.log_time_ns, where), where)
        else:
            rgb = color_to_rgb(decode_image(msg, raw.log_time_ns, where), where)
        self._check_size(raw.topic, rgb.shape[:2], where)
        return rgb

    def depth(self, raw: RawMessage, msg: Any, where: Where) -> np.ndarray:
        depth = depth_to_mm(decode_image(msg, raw.log_time_ns, where), where)
        self._check_size(raw.topic, depth.shape[:2], where)
        return depth

    def _check_size(self, topic: str, hw: tuple[int, ...], where: Where) -> None:
        first = self.size.setdefault(topic, (int(hw[0]), int(hw[1])))
        if tuple(hw) != first:
            raise where.error(f"image size changed from {first[1]}x{first[0]} to {hw[1]}x{hw[0]} (WxH)", key="width")


def _check_intrinsics(intr: CameraIntrinsics, hw: tuple[int, int], where: Where, source: str) -> None:
    if (intr.height, intr.width) != hw:
        raise where.error(f"{source} is {intr.width}x{intr.height} (WxH) but the images are {hw[1]}x{hw[0]}",
                          key="width")


def _pair_by_stamp(color_ns: np.ndarray, depth_ns: np.ndarray, tol_ns: int = PAIR_TOLERANCE_NS) -> np.ndarray:
    """For each colour stamp, the index of the depth stamp within ``tol_ns`` (nearest), or -1.

    Both inputs strictly increasing; each depth frame pairs at most once, in order.
    """
    match = np.full(color_ns.shape[0], -1, dtype=np.int64)
    j, nd = 0, depth_ns.shape[0]
    for i, c in enumerate(color_ns.tolist()):
        while j < nd and depth_ns[j] < c - tol_ns:
            j += 1
        best, k = -1, j
        while k < nd and depth_ns[k] <= c + tol_ns:
            if best < 0 or abs(int(depth_ns[k]) - c) < abs(int(depth_ns[best]) - c):
                best = k
            k += 1
        if best >= 0:
            match[i] = best
            j = best + 1
    return match


class _FrameStore:
    """Append-only frame storage in large preallocated blocks, drained into one output array.

    Why blocks: a list of per-frame arrays followed by one big output array needs twice the
    episode's memory, because freed small arrays stay in the allocator's heap. Blocks of at least
    ``BLOCK_BYTES`` are separate mappings that go back to the OS as soon as they are drained, so the
    peak is the output plus about one block.
    """

    BLOCK_BYTES = 40 * 2**20  # above glibc's largest mmap threshold (32 MiB): freed blocks leave the heap
    MAX_BLOCK_FRAMES = 1024

    def __init__(self, dtype: type) -> None:
        self.dtype = np.dtype(dtype)
        self.shape: tuple[int, ...] | None = None
        self._blocks: list[np.ndarray | None] = []
        self._per_block = 1
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, frame: np.ndarray) -> None:
        if self.shape is None:
            self.shape = tuple(frame.shape)
            nbytes = max(1, int(np.prod(self.shape)) * self.dtype.itemsize)
            self._per_block = int(min(self.MAX_BLOCK_FRAMES, max(1, -(-self.BLOCK_BYTES // nbytes))))
        if frame.shape != self.shape:  # callers check sizes first; this guards the store itself
            raise ValueError(f"frame shape {frame.shape} != {self.shape}")
        block, row = divmod(self._n, self._per_block)
        if row == 0:
            self._blocks.append(np.empty((self._per_block, *self.shape), dtype=self.dtype))
        self._blocks[block][row] = frame
        self._n += 1

    def drain(self, indices: np.ndarray, empty_shape: tuple[int, ...]) -> np.ndarray:
        """Frames at ``indices`` (strictly increasing) as one array; the store is emptied as it goes."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size > 1 and np.any(np.diff(idx) <= 0):
            raise ValueError("drain indices must be strictly increasing")
        out = np.empty((idx.size, *(self.shape or empty_shape)), dtype=self.dtype)
        blocks = idx // self._per_block
        bounds = np.searchsorted(blocks, np.arange(len(self._blocks) + 1))  # indices sorted -> one run per block
        for b in range(len(self._blocks)):
            i0, i1 = int(bounds[b]), int(bounds[b + 1])
            if i1 > i0:
                # Straight into the output: fancy indexing, or take's default mode="raise", would first
                # build a block-sized temporary. The indices are valid by construction.
                np.take(self._blocks[b], idx[i0:i1] - b * self._per_block, axis=0, out=out[i0:i1], mode="clip")
            self._blocks[b] = None  # every later index is in a later block
        self._blocks.clear()
        self._n = 0
        return out


# --- episodes -----------------------------------------------------------------------------------

def scan_episodes(mcap_path: str | Path, *, salvage: bool = False) -> list[EpisodeSpan]:
    """The episodes of one recording, from its ``/episode`` markers (time = log time).

    No markers: one whole-file episode (``start_ns = stop_ns = None``). Otherwise one span per
    ``start`` / ``start:<task>`` ... ``stop`` pair. InputError for a ``stop`` without ``start``, a
    second ``start`` before ``stop``, a ``start`` with no ``stop`` before the end of the file, a span
    of zero length, or an unknown command. With ``salvage`` a span cut off by damage ends at the
    damage (``stop_ns = None``).
    """
    path = Path(mcap_path)

    def scan(rec: McapRecording) -> list[EpisodeSpan]:
        if not rec.has_messages(TOPIC_EPISODE):
            return [EpisodeSpan(file=path, index_in_file=0)]
        check_topic_type(rec.topics[TOPIC_EPISODE], TYPE_STRING, path)
        decoder = MessageDecoder(path)
        clock = _Clock(path, TOPIC_EPISODE)
        spans: list[EpisodeSpan] = []
        open_start: tuple[int, str | None, int] | None = None  # (time, task, message index)
        for raw in rec.messages([TOPIC_EPISODE]):
            where = Where(path, raw.topic, raw.index)
            msg = decoder.fields(raw)
            t = stamp_ns(msg, raw.log_time_ns, where)
            clock.accept(t, raw.index)  # equal times are fine for markers; only backwards is an error
            text = decode_string(msg, where).strip()
            command, _, rest = text.partition(":")
            command = command.strip().lower()
            if command == "start":
                if open_start is not None:
                    raise where.error(f"'start' at {_fmt_s(t)} while the episode started at {_fmt_s(open_start[0])} "
                                      f"(frame {open_start[2]}) has no 'stop'", key="data")
                open_start = (t, rest.strip() or None, raw.index)
            elif command == "stop" and not rest.strip():
                if open_start is None:
                    raise where.error(f"'stop' at {_fmt_s(t)} without a 'start'", key="data")
                if t <= open_start[0]:
                    raise where.error(f"empty episode: 'stop' at {_fmt_s(t)} is not after its 'start' "
                                      f"(frame {open_start[2]})", key="data")
                spans.append(EpisodeSpan(file=path, index_in_file=len(spans), start_ns=open_start[0], stop_ns=t,
                                         task=open_start[1]))
                open_start = None
            else:
                raise where.error(f"unknown episode marker {text!r}; expected 'start', 'start:<task>' or 'stop'",
                                  key="data")
        if open_start is not None:
            if rec.damage is None:
                raise InputError(f"'start' at {_fmt_s(open_start[0])} has no 'stop' before the end of the file",
                                 file=path, topic=TOPIC_EPISODE, frame=open_start[2], key="data")
            spans.append(EpisodeSpan(file=path, index_in_file=len(spans), start_ns=open_start[0], stop_ns=None,
                                     task=open_start[1]))
        return spans

    return _with_recording(path, salvage, scan)


@dataclass
class _Collected:
    """What one pass over an episode's messages gathered (kept frames only, in stamp order)."""

    color_ns: list[int] = field(default_factory=list)
    color_index: list[int] = field(default_factory=list)
    rgb: _FrameStore = field(default_factory=lambda: _FrameStore(np.uint8))
    depth_ns: list[int] = field(default_factory=list)
    depth: _FrameStore = field(default_factory=lambda: _FrameStore(np.uint16))
    depth_index: list[int] = field(default_factory=list)
    joint_ns: list[int] = field(default_factory=list)
    joint_raw: list[np.ndarray] = field(default_factory=list)  # (n_arms * 8,) per reading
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
                 joint_lower_rad: dict[str, np.ndarray], salvage: bool) -> None:
        self.rec, self.span, self.config, self.calibration = rec, span, config, calibration
        self.salvage = salvage
        self.arms = config.arm_names
        self.lower = {a: np.asarray(joint_lower_rad[a], dtype=np.float64) for a in self.arms}
        self.required = [name for a in self.arms for name in encoder_joint_names(a)]
        self.gap_ns = int(round(config.max_joint_gap_ms * 1e6))
        self.decoder = MessageDecoder(rec.path)
        self.images = _ImageReader(rec, self.decoder)
        self._name_maps: dict[tuple[str, ...], np.ndarray] = {}

    # --- the pass ---------------------------------------------------------------------------------

    def _in_span(self, t: int, pad: int = 0) -> bool:
        s = self.span
        return (s.start_ns is None or t >= s.start_ns - pad) and (s.stop_ns is None or t <= s.stop_ns + pad)

    def _joint_columns(self, names: list[str], where: Where) -> np.ndarray:
        key = tuple(names)
        cols = self._name_maps.get(key)
        if cols is None:
            if len(set(names)) != len(names):
                dup = sorted({n for n in names if names.count(n) > 1})
                raise where.error(f"duplicate joint names {dup}", key="name")
            missing = [n for n in self.required if n not in names]
            if missing:
                raise where.error(f"joint names do not match: missing {missing}; the message has {list(names)}",
                                  key="name")
            cols = np.array([names.index(n) for n in self.required], dtype=np.int64)
            self._name_maps[key] = cols
        return cols

    def collect(self, window: tuple[int, int] | None) -> _Collected:
        rec = self.rec
        c = _Collected()
        color_topic = self.color_topic
        clocks = {t: _Clock(rec.path, t) for t in (color_topic, TOPIC_DEPTH, TOPIC_JOINTS)}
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
        values = np.asarray(js.positions, dtype=np.float64)[self._joint_columns(js.names, where)]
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
        c.joint_raw.append(values)

    # --- assembling -------------------------------------------------------------------------------

    def intrinsics(self, hw: tuple[int, int]) -> CameraIntrinsics:
        cam = self.calibration.camera
        if cam is not None:
            _check_intrinsics(cam, hw, Where(self.rec.path, self.color_topic), "calibration.yaml camera")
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
        _check_intrinsics(intr, hw, where, "CameraInfo")
        return intr

    def run(self) -> IngestedEpisode:
        rec, span = self.rec, self.span
        self.color_topic = _color_topic(rec)
        _require_topic(rec, TOPIC_DEPTH, TYPE_IMAGE, "aligned depth images")
        _require_topic(rec, TOPIC_JOINTS, TYPE_JOINT_STATE, "exoskeleton joint states")
        if self.calibration.camera is None:
            _require_topic(rec, TOPIC_CAMERA_INFO, TYPE_CAMERA_INFO,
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
        match = _pair_by_stamp(color_ns, depth_ns)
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
        c.joint_raw = []
        lo = np.searchsorted(joint_ns, color_ns, side="right") - 1  # last reading at or before the frame
        exact = (lo >= 0) & (joint_ns[np.clip(lo, 0, None)] == color_ns) if n_read else np.zeros_like(paired)
        hi = lo + 1
        has_hi = (lo >= 0) & (hi < n_read)
        lo_c, hi_c = np.clip(lo, 0, max(n_read - 1, 0)), np.clip(hi, 0, max(n_read - 1, 0))
        gap = joint_ns[hi_c] - joint_ns[lo_c] if n_read else np.zeros_like(color_ns)
        bracketed = exact | (has_hi & (gap <= self.gap_ns))
        if damage is not None and c.last_joint_ns is not None:
            truncated |= ~bracketed & (lo >= 0) & ~has_hi & (color_ns > c.last_joint_ns)

        no_depth = ~paired & ~truncated
        joint_gap = paired & ~bracketed & ~truncated
        keep = np.flatnonzero(paired & bracketed)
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
        a, b = lo_c[keep], hi_c[keep]
        span_ns = (joint_ns[b] - joint_ns[a]).astype(np.float64) if n_read else np.zeros(0)
        w = np.where(span_ns > 0, (t - joint_ns[a]) / np.where(span_ns > 0, span_ns, 1.0), 0.0)[:, None]
        joints_rad: dict[str, np.ndarray] = {}
        gripper_width_m: dict[str, np.ndarray] = {}
        for k, arm in enumerate(self.arms):
            arm_cal = self.calibration.arms[arm]
            enc = raw[:, 8 * k:8 * k + 8]
            q = encoders_to_joints(enc[:, :N_ARM_JOINTS], arm_cal.encoder_zero_rad, arm_cal.joint_sign,
                                   self.lower[arm])
            width = arm_cal.gripper.width_m(enc[:, N_ARM_JOINTS])
            if n_read and keep.size:
                # Interpolate along the shorter way round: two readings either side of the 2 pi seam
                # of a joint's range must not sweep through the whole circle between them.
                step = wrap_to_range(q[b] - q[a], np.full(N_ARM_JOINTS, -np.pi))
                joints_rad[arm] = wrap_to_range(q[a] + w * step, self.lower[arm])
                gripper_width_m[arm] = width[a] + w[:, 0] * (width[b] - width[a])
            else:
                joints_rad[arm] = np.zeros((keep.size, N_ARM_JOINTS))
                gripper_width_m[arm] = np.zeros(keep.size)
            stats[arm] = self._arm_stats(joint_ns, enc, c.nan_readings.get(arm, 0))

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

    def _arm_stats(self, joint_ns: np.ndarray, enc: np.ndarray, nan_readings: int) -> dict[str, Any]:
        """Raw-encoder statistics over the readings inside the span, for the filter (frozen / NaN checks)."""
        s = self.span
        inside = np.ones(joint_ns.shape[0], dtype=bool)
        if s.start_ns is not None:
            inside &= joint_ns >= s.start_ns
        if s.stop_ns is not None:
            inside &= joint_ns <= s.stop_ns
        e, ts = enc[inside], joint_ns[inside]
        n = int(e.shape[0])
        out: dict[str, Any] = {"n_readings": n, "nan_readings": int(nan_readings)}
        if n:
            out["ptp_rad"] = [float(x) for x in np.ptp(e[:, :N_ARM_JOINTS], axis=0)]
            out["std_rad"] = [float(x) for x in np.std(e[:, :N_ARM_JOINTS], axis=0)]
            out["gripper_ptp_rad"] = float(np.ptp(e[:, N_ARM_JOINTS]))
            out["gripper_std_rad"] = float(np.std(e[:, N_ARM_JOINTS]))
        if n >= 2:
            d = np.diff(ts)
            out["max_gap_ms"] = float(d.max() / 1e6)
            out["rate_hz"] = float(1e9 / np.median(d))
        return out


def robot_joint_lower_rad(config: DatasetConfig) -> dict[str, np.ndarray]:
    """Each arm's lower joint limits (7,) from the robot URDF: the ``joint_lower_rad`` of :func:`ingest_episode`."""
    from kinematics.chain import ArmKinematics
    from kinematics.descriptions import resolve_urdf

    urdf = resolve_urdf(config.robot_urdf)
    return {arm: ArmKinematics(urdf, list(spec.joints)).joint_lower_rad for arm, spec in config.arms.items()}


def ingest_episode(
    span: EpisodeSpan,
    config: DatasetConfig,
    calibration: Calibration,
    joint_lower_rad: dict[str, np.ndarray],
    salvage: bool = False,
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
    """
    for arm in config.arm_names:
        if arm not in calibration.arms:
            raise InputError(f"no calibration for arm {arm!r} (dataset.yaml has it)", key=f"arms.{arm}")
        lower = np.asarray(joint_lower_rad.get(arm, np.zeros(0)))
        if lower.shape != (N_ARM_JOINTS,):
            raise ValueError(f"joint_lower_rad[{arm!r}] must have shape (7,), got {lower.shape}")
    return _with_recording(Path(span.file), salvage,
                           lambda rec: _EpisodeIngest(rec, span, config, calibration, joint_lower_rad, salvage).run())


# --- reference ----------------------------------------------------------------------------------

def read_reference(
    mcap_path: str | Path,
    intrinsics: CameraIntrinsics | None = None,
    *,
    with_color: bool = False,
    salvage: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Depth frames (M, H, W) uint16 mm of ``reference.mcap`` (the empty workspace).

    Every depth frame of the file is returned (``with_color=False``); with ``with_color=True`` only
    frames with a colour frame at the same stamp (within 1 ms), as ``(depth_mm, rgb (M, H, W, 3))``.
    ``intrinsics`` (the recordings' camera) makes a frame size mismatch an InputError.
    """
    path = Path(mcap_path)

    def read(rec: McapRecording) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        _require_topic(rec, TOPIC_DEPTH, TYPE_IMAGE, "aligned depth images of the empty workspace")
        topics = [TOPIC_DEPTH]
        color_topic = None
        if with_color:
            color_topic = _color_topic(rec)
            topics.append(color_topic)
        decoder = MessageDecoder(path)
        images = _ImageReader(rec, decoder)
        clocks = {t: _Clock(path, t) for t in topics}
        stamps: dict[str, list[int]] = {t: [] for t in topics}
        stores = {t: _FrameStore(np.uint16 if t == TOPIC_DEPTH else np.uint8) for t in topics}
        for raw in rec.messages(topics):
            msg, t, where = images.decode(raw)
            if not clocks[raw.topic].accept(t, raw.index):
                continue
            img = images.depth(raw, msg, where) if raw.topic == TOPIC_DEPTH else images.color(raw, msg, where)
            if intrinsics is not None:
                _check_intrinsics(intrinsics, img.shape[:2], where, "the recordings' camera")
            stamps[raw.topic].append(t)
            stores[raw.topic].append(img)
        depth_store = stores[TOPIC_DEPTH]
        if not len(depth_store):
            raise InputError("no depth frames could be read", file=path, topic=TOPIC_DEPTH)
        hw = images.size[TOPIC_DEPTH]
        if color_topic is None:
            return depth_store.drain(np.arange(len(depth_store)), hw)
        match = _pair_by_stamp(np.asarray(stamps[color_topic], dtype=np.int64),
                               np.asarray(stamps[TOPIC_DEPTH], dtype=np.int64))
        keep = np.flatnonzero(match >= 0)
        if keep.size == 0:
            raise InputError("no colour frame has a depth frame at the same stamp", file=path, topic=color_topic)
        hw_c = images.size[color_topic]
        if hw_c != hw:
            raise InputError(f"colour is {hw_c[1]}x{hw_c[0]} (WxH) but depth is {hw[1]}x{hw[0]}", file=path,
                             topic=color_topic, key="width")
        depth = depth_store.drain(match[keep], hw)
        rgb = stores[color_topic].drain(keep, (*hw, 3))
        return depth, rgb

    return _with_recording(path, salvage, read)


__all__ = ["scan_episodes", "ingest_episode", "read_reference"]
