"""Reading ``reference.mcap`` (the empty workspace): its depth frames, optionally with colour."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recording.decode import MessageDecoder
from recording.reader import McapRecording
from schemas.calibration import CameraIntrinsics
from schemas.errors import InputError
from schemas.recording import TOPIC_DEPTH, TYPE_IMAGE
from stages.ingest.open import with_recording
from stages.ingest.pairing import FrameStore, pair_by_stamp
from stages.ingest.rules import Clock, ImageReader, check_intrinsics, choose_color_topic, require_topic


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
        require_topic(rec, TOPIC_DEPTH, TYPE_IMAGE, "aligned depth images of the empty workspace")
        topics = [TOPIC_DEPTH]
        color_topic = None
        if with_color:
            color_topic = choose_color_topic(rec)
            topics.append(color_topic)
        decoder = MessageDecoder(path)
        images = ImageReader(rec, decoder)
        clocks = {t: Clock(path, t) for t in topics}
        stamps: dict[str, list[int]] = {t: [] for t in topics}
        stores = {t: FrameStore(np.uint16 if t == TOPIC_DEPTH else np.uint8) for t in topics}
        for raw in rec.messages(topics):
            msg, t, where = images.decode(raw)
            if not clocks[raw.topic].accept(t, raw.index):
                continue
            img = images.depth(raw, msg, where) if raw.topic == TOPIC_DEPTH else images.color(raw, msg, where)
            if intrinsics is not None:
                check_intrinsics(intrinsics, img.shape[:2], where, "the recordings' camera")
            stamps[raw.topic].append(t)
            stores[raw.topic].append(img)
        depth_store = stores[TOPIC_DEPTH]
        if not len(depth_store):
            raise InputError("no depth frames could be read", file=path, topic=TOPIC_DEPTH)
        hw = images.size[TOPIC_DEPTH]
        if color_topic is None:
            return depth_store.drain(np.arange(len(depth_store)), hw)
        match = pair_by_stamp(np.asarray(stamps[color_topic], dtype=np.int64),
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

    return with_recording(path, salvage, read)
