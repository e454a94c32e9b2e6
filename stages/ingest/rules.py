"""The contract's rules as ingest checks them while reading (``../shared/contract/RECORDING.md``).

Required topics and their types, which colour topic is read, per-topic time order (equal stamps
are duplicates, earlier ones an ``InputError``), one image size per topic, and intrinsics that
match the images.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from recording.decode import (
    MessageDecoder,
    Where,
    check_topic_type,
    color_to_rgb,
    compressed_to_rgb,
    decode_compressed,
    decode_image,
    depth_to_mm,
    stamp_ns,
)
from recording.reader import McapRecording, RawMessage
from schemas.calibration import CameraIntrinsics
from schemas.errors import InputError
from schemas.recording import TOPIC_COLOR, TOPIC_COLOR_COMPRESSED, TYPE_COMPRESSED_IMAGE, TYPE_IMAGE

log = logging.getLogger("stages.ingest")  # one logger for the whole stage (the name its lines always had)


def fmt_s(t_ns: int) -> str:
    """A time for error messages: ns and seconds."""
    return f"{t_ns} ns ({t_ns / 1e9:.3f} s)"


def require_topic(rec: McapRecording, topic: str, type_name: str, what: str) -> None:
    """InputError unless ``topic`` has messages; InputError if its schema is not ``type_name``."""
    if not rec.has_messages(topic):
        present = ", ".join(sorted(t for t in rec.topics if rec.has_messages(t))) or "none"
        raise InputError(f"missing required topic ({what}); topics with messages: {present}", file=rec.path,
                         topic=topic)
    check_topic_type(rec.topics[topic], type_name, rec.path)


def choose_color_topic(rec: McapRecording) -> str:
    """The raw colour topic if it has messages, else the compressed one; InputError if neither."""
    raw, comp = rec.has_messages(TOPIC_COLOR), rec.has_messages(TOPIC_COLOR_COMPRESSED)
    if raw and comp:
        log.info("%s: both colour topics present; using the raw one (%s)", rec.path, TOPIC_COLOR)
    if raw or not comp:
        require_topic(rec, TOPIC_COLOR, TYPE_IMAGE, f"colour images; or {TOPIC_COLOR_COMPRESSED}")
        return TOPIC_COLOR
    require_topic(rec, TOPIC_COLOR_COMPRESSED, TYPE_COMPRESSED_IMAGE, "compressed colour images")
    return TOPIC_COLOR_COMPRESSED


class Clock:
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
                    f"time goes backwards: stamp {fmt_s(t_ns)} is {(self.last_ns - t_ns) / 1e6:.3f} ms before "
                    f"frame {self.last_index}'s {fmt_s(self.last_ns)}",
                    file=self.file, topic=self.topic, frame=index, key="header.stamp",
                )
            if t_ns == self.last_ns:
                self.duplicates += 1
                return False
        self.last_ns, self.last_index = t_ns, index
        return True


class ImageReader:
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


def check_intrinsics(intr: CameraIntrinsics, hw: tuple[int, int], where: Where, source: str) -> None:
    """InputError when the intrinsics (from ``source``) are not for images of size ``hw`` (H, W)."""
    if (intr.height, intr.width) != hw:
        raise where.error(f"{source} is {intr.width}x{intr.height} (WxH) but the images are {hw[1]}x{hw[0]}",
                          key="width")
