"""``read_reference`` and the recording writer it is tested with."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from fixtures.mcap_writers import RecordingWriter, depth_pattern_mm, intrinsics, rgb_pattern, write_recording
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from schemas.recording import (
    TOPIC_CAMERA_INFO,
    TOPIC_COLOR,
    TOPIC_COLOR_COMPRESSED,
    TOPIC_DEPTH,
    TOPIC_EPISODE,
    TOPIC_JOINTS,
)
from stages.ingest import read_reference

MS = 1_000_000


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_read_reference_depth_and_colour(tmp_path: Path, encoding: str) -> None:
    offsets = {0: 0, 1: 3 * MS, 2: 0, 3: 0}  # frame 1's depth is 3 ms off: no pair
    w = write_recording(tmp_path / "reference.mcap", encoding=encoding, n_frames=4, depth_offset_ns=offsets.get,
                        depth="32FC1")
    depth = read_reference(w.path, intrinsics())
    assert depth.dtype == np.uint16 and depth.shape == (4, 6, 8)
    np.testing.assert_array_equal(depth, np.stack([depth_pattern_mm(k) for k in range(4)]))
    depth2, rgb = read_reference(w.path, with_color=True)
    np.testing.assert_array_equal(depth2, depth[[0, 2, 3]])
    np.testing.assert_array_equal(rgb, np.stack([rgb_pattern(k) for k in (0, 2, 3)]))


def test_reference_with_compressed_colour(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "reference.mcap", n_frames=3, color="png")
    _, rgb = read_reference(w.path, with_color=True)
    np.testing.assert_array_equal(rgb, np.stack([rgb_pattern(k) for k in range(3)]))


def messages(path: Path) -> list[tuple[str, str, str, int, object]]:
    """(topic, schema encoding, message encoding, log time, decoded) for every message."""
    out = []
    factory = DecoderFactory()
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding == "cdr":
                decoded = factory.decoder_for("cdr", schema)(msg.data)
            else:
                decoded = json.loads(msg.data)
            out.append((channel.topic, schema.encoding, channel.message_encoding, msg.log_time, decoded))
    return out


def test_writer_cdr_messages_decode_to_what_was_written(tmp_path: Path) -> None:
    p = tmp_path / "w.mcap"
    rgb = rgb_pattern(1)
    with RecordingWriter(p, "cdr") as w:
        w.write_color(1_500_000_001, rgb, "bgr8", row_padding_bytes=2, log_time_ns=1_500_000_900)
        w.write_depth(1_500_000_001, depth_pattern_mm(0))
        w.write_camera_info(7, intrinsics())
        w.write_joints(9, ["b", "a"], [0.5, np.nan])
        w.write_episode(11, "start:go")
    got = {m[0]: m for m in messages(p)}
    topic, schema_enc, msg_enc, log_time, img = got[TOPIC_COLOR]
    assert (schema_enc, msg_enc, log_time) == ("ros2msg", "cdr", 1_500_000_900)
    assert (img.header.stamp.sec, img.header.stamp.nanosec) == (1, 500_000_001)
    assert (img.height, img.width, img.encoding, img.step) == (6, 8, "bgr8", 26)
    rows = np.frombuffer(img.data, np.uint8).reshape(6, 26)
    np.testing.assert_array_equal(rows[:, :24].reshape(6, 8, 3), rgb[..., ::-1])
    depth = got[TOPIC_DEPTH][4]
    assert (depth.encoding, depth.step) == ("16UC1", 16)
    np.testing.assert_array_equal(np.frombuffer(depth.data, "<u2").reshape(6, 8), depth_pattern_mm(0))
    info = got[TOPIC_CAMERA_INFO][4]
    np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), intrinsics().K)
    assert list(info.d) == list(intrinsics().D) and info.distortion_model == "plumb_bob"
    js = got[TOPIC_JOINTS][4]
    assert js.name == ["b", "a"] and js.position[0] == 0.5 and np.isnan(js.position[1])
    assert got[TOPIC_EPISODE][4].data == "start:go" and got[TOPIC_EPISODE][3] == 11


def test_writer_json_messages(tmp_path: Path) -> None:
    p = tmp_path / "w.mcap"
    with RecordingWriter(p, "json") as w:
        w.write_color(5, rgb_pattern(0))
        w.write_color_compressed(6, rgb_pattern(0), "jpeg")
        w.write_depth(7, (depth_pattern_mm(0) / 1000).astype(np.float32), big_endian=True)
        w.write_joints(9, ["a"], [np.nan])
    got = {m[0]: m for m in messages(p)}
    topic, schema_enc, msg_enc, log_time, img = got[TOPIC_COLOR]
    assert (schema_enc, msg_enc, log_time) == ("jsonschema", "json", 5)
    assert img["header"]["stamp"] == {"sec": 0, "nanosec": 5}
    np.testing.assert_array_equal(np.frombuffer(base64.b64decode(img["data"]), np.uint8).reshape(6, 8, 3),
                                  rgb_pattern(0))
    comp = got[TOPIC_COLOR_COMPRESSED][4]
    assert comp["format"] == "jpeg" and base64.b64decode(comp["data"])[:2] == b"\xff\xd8"
    depth = got[TOPIC_DEPTH][4]
    assert (depth["encoding"], depth["is_bigendian"], depth["step"]) == ("32FC1", 1, 32)
    np.testing.assert_allclose(np.frombuffer(base64.b64decode(depth["data"]), ">f4").reshape(6, 8),
                               depth_pattern_mm(0) / 1000, rtol=1e-6)
    assert got[TOPIC_JOINTS][4]["position"] == [None]  # JSON has no NaN
