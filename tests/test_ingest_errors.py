"""Bad input: every problem is one InputError naming file, topic, frame (message index) and key."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fixtures.mcap_writers import (
    T0_NS,
    RecordingWriter,
    calibration,
    config,
    depth_pattern_mm,
    intrinsics,
    lower_limits,
    rgb_pattern,
    write_recording,
)
from mcap.writer import Writer as McapWriter

from schemas.errors import InputError
from schemas.recording import (
    TOPIC_CAMERA_INFO,
    TOPIC_COLOR,
    TOPIC_COLOR_COMPRESSED,
    TOPIC_DEPTH,
    TOPIC_JOINTS,
    encoder_joint_names,
)
from stages.ingest import ingest_episode, read_reference, scan_episodes

MS = 1_000_000
NAMES = encoder_joint_names("left")
Hook = Callable[[RecordingWriter, int, int], None]


def std_color(w: RecordingWriter, t: int, k: int) -> None:
    w.write_color(t, rgb_pattern(k))


def std_depth(w: RecordingWriter, t: int, k: int) -> None:
    w.write_depth(t, depth_pattern_mm(k))


def std_joints(w: RecordingWriter, t: int, k: int) -> None:
    w.write_joints(t, NAMES, np.full(8, 0.5 + 0.01 * k))


def write_file(path: Path, encoding: str = "cdr", *, n: int = 3, color: Hook | None = std_color,
               depth: Hook | None = std_depth, joints: Hook | None = std_joints, camera_info: bool = True) -> Path:
    """Frames k at t0 + 100 ms k, joints every 20 ms from t0 - 40 ms; a hook of None leaves a topic out."""
    with RecordingWriter(path, encoding) as w:
        if camera_info:
            w.write_camera_info(T0_NS - 1, intrinsics())
        events = [(T0_NS + 100 * MS * k, 1, k) for k in range(n)]
        events += [(T0_NS - 40 * MS + 20 * MS * j, 0, j) for j in range(5 * n + 4)]
        for t, kind, k in sorted(events):
            if kind == 0 and joints is not None:
                joints(w, t, k)
            elif kind == 1:
                if color is not None:
                    color(w, t, k)
                if depth is not None:
                    depth(w, t, k)
    return path


def run(path: Path, *, arms=("left",), camera: bool = True, salvage: bool = False):
    span = scan_episodes(path)[0]
    return ingest_episode(span, config(arms), calibration(arms, camera=camera), lower_limits(arms), salvage)


def expect(path: Path, topic: str | None, frame: int | None, key: str | None, text: str, **kw) -> InputError:
    with pytest.raises(InputError) as exc:
        run(path, **kw)
    err = exc.value
    assert (err.file, err.topic, err.frame, err.key) == (str(path), topic, frame, key), str(err)
    assert text in err.what, err.what
    assert "\n" not in str(err)
    return err


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_missing_required_topics(tmp_path: Path, encoding: str) -> None:
    p = write_file(tmp_path / "nocolor.mcap", encoding, color=None)
    err = expect(p, TOPIC_COLOR, None, None, "missing required topic")
    assert TOPIC_COLOR_COMPRESSED in err.what and TOPIC_DEPTH in err.what  # says what is there
    expect(write_file(tmp_path / "nodepth.mcap", encoding, depth=None), TOPIC_DEPTH, None, None,
           "missing required topic")
    expect(write_file(tmp_path / "nojoints.mcap", encoding, joints=None), TOPIC_JOINTS, None, None,
           "missing required topic")
    p = write_file(tmp_path / "noinfo.mcap", encoding, camera_info=False)
    assert run(p, camera=True).n_frames == 3  # CameraInfo is only needed without a calibrated camera
    expect(p, TOPIC_CAMERA_INFO, None, None, "calibration.yaml has no camera section", camera=False)


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_unsupported_image_encodings(tmp_path: Path, encoding: str) -> None:
    def mono(w: RecordingWriter, t: int, k: int) -> None:
        if k < 1:
            std_color(w, t, k)
        else:
            w.write_image(TOPIC_COLOR, t, height=6, width=8, encoding="mono8", step=8, data=bytes(48))

    expect(write_file(tmp_path / "mono.mcap", encoding, color=mono), TOPIC_COLOR, 1, "encoding",
           "unsupported colour encoding 'mono8'")

    def depth8(w: RecordingWriter, t: int, k: int) -> None:
        w.write_image(TOPIC_DEPTH, t, height=6, width=8, encoding="8UC1", step=8, data=bytes(48))

    expect(write_file(tmp_path / "d8.mcap", encoding, depth=depth8), TOPIC_DEPTH, 0, "encoding",
           "unsupported depth encoding '8UC1'")

    def tiff(w: RecordingWriter, t: int, k: int) -> None:
        w.write_compressed(t, "tiff", b"II*\x00")

    expect(write_file(tmp_path / "tiff.mcap", encoding, color=tiff), TOPIC_COLOR_COMPRESSED, 0, "format",
           "unsupported compressed format 'tiff'")

    def garbage_jpeg(w: RecordingWriter, t: int, k: int) -> None:
        w.write_compressed(t, "jpeg", b"\xff\xd8 not really a jpeg")

    expect(write_file(tmp_path / "gj.mcap", encoding, color=garbage_jpeg), TOPIC_COLOR_COMPRESSED, 0, "data",
           "could not be decoded as jpeg")


def test_bad_image_geometry(tmp_path: Path) -> None:
    def short(w: RecordingWriter, t: int, k: int) -> None:
        w.write_image(TOPIC_COLOR, t, height=6, width=8, encoding="rgb8", step=24, data=bytes(24 * 6 - 1))

    expect(write_file(tmp_path / "short.mcap", color=short), TOPIC_COLOR, 0, "data", "143 bytes of pixel data")

    def small_step(w: RecordingWriter, t: int, k: int) -> None:
        w.write_image(TOPIC_COLOR, t, height=6, width=8, encoding="bgr8", step=20, data=bytes(20 * 6))

    expect(write_file(tmp_path / "step.mcap", color=small_step), TOPIC_COLOR, 0, "step", "less than width*3")

    def bigger(w: RecordingWriter, t: int, k: int) -> None:
        w.write_color(t, rgb_pattern(k, 6, 8) if k < 2 else rgb_pattern(k, 12, 16))

    expect(write_file(tmp_path / "resize.mcap", color=bigger), TOPIC_COLOR, 2, "width",
           "image size changed from 8x6 to 16x12")

    def small_depth(w: RecordingWriter, t: int, k: int) -> None:
        w.write_depth(t, depth_pattern_mm(k, 3, 4))

    expect(write_file(tmp_path / "dsize.mcap", depth=small_depth), TOPIC_DEPTH, 0, "width",
           "depth is 4x3 (WxH) but colour is 8x6")


def test_camera_size_mismatch(tmp_path: Path) -> None:
    p = tmp_path / "info.mcap"
    with RecordingWriter(p) as w:  # the standard content, but a CameraInfo for a 16x12 camera
        w.write_camera_info(T0_NS - 1, intrinsics(12, 16))
        for j in range(10):
            std_joints(w, T0_NS - 40 * MS + 20 * MS * j, j)
            if j % 5 == 2:
                k = j // 5
                std_color(w, T0_NS + 100 * MS * k, k)
                std_depth(w, T0_NS + 100 * MS * k, k)
    expect(p, TOPIC_CAMERA_INFO, 0, "width", "CameraInfo is 16x12 (WxH) but the images are 8x6", camera=False)
    with pytest.raises(InputError, match=r"calibration.yaml camera is 16x12 \(WxH\) but the images are 8x6") as exc:
        span = scan_episodes(p)[0]
        ingest_episode(span, config(), calibration(height=12, width=16), lower_limits())
    assert exc.value.key == "width"


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_nan_encoder_reading(tmp_path: Path, encoding: str) -> None:
    def nan_joints(w: RecordingWriter, t: int, j: int) -> None:
        values = np.full(8, 0.5)
        if j == 7:
            values[NAMES.index("left_joint3")] = np.nan
        w.write_joints(t, NAMES[::-1], values[::-1])  # order in the message is free

    p = write_file(tmp_path / "nan.mcap", encoding, joints=nan_joints)
    expect(p, TOPIC_JOINTS, 7, "left_joint3", "encoder reading is nan for joint left_joint3")
    # salvage skips the reading and reports it for the filter.
    ep = run(p, salvage=True)
    assert ep.n_frames == 3 and ep.encoder_stats["left"]["nan_readings"] == 1


@pytest.mark.parametrize("topic", [TOPIC_COLOR, TOPIC_DEPTH, TOPIC_JOINTS])
def test_time_going_backwards(tmp_path: Path, topic: str) -> None:
    # Messages arrive (log time) in order, but one's header stamp is 150 ms earlier than its predecessor's.
    bad_index = 2 if topic != TOPIC_JOINTS else 5

    def stamp(t: int, k: int) -> int:
        return t - 150 * MS if k == bad_index else t

    hooks = {
        TOPIC_COLOR: {"color": lambda w, t, k: w.write_color(stamp(t, k), rgb_pattern(k), log_time_ns=t)},
        TOPIC_DEPTH: {"depth": lambda w, t, k: w.write_depth(stamp(t, k), depth_pattern_mm(k), log_time_ns=t)},
        TOPIC_JOINTS: {"joints": lambda w, t, k: w.write_joints(stamp(t, k), NAMES, np.full(8, 0.5), log_time_ns=t)},
    }
    p = write_file(tmp_path / "back.mcap", **hooks[topic])
    err = expect(p, topic, bad_index, "header.stamp", "time goes backwards")
    assert f"before frame {bad_index - 1}'s" in err.what


def test_joint_names_do_not_match(tmp_path: Path) -> None:
    def renamed(w: RecordingWriter, t: int, j: int) -> None:
        w.write_joints(t, [n.replace("left_", "l_") for n in NAMES], np.full(8, 0.5))

    err = expect(write_file(tmp_path / "names.mcap", joints=renamed), TOPIC_JOINTS, 0, "name",
                 "joint names do not match")
    assert "left_joint1" in err.what and "l_gripper" in err.what  # what was wanted and what was found
    # A two-arm config on a one-arm file.
    err = expect(write_file(tmp_path / "onearm.mcap"), TOPIC_JOINTS, 0, "name", "missing ['right_joint1'",
                 arms=("left", "right"))

    def short(w: RecordingWriter, t: int, j: int) -> None:
        w.write_message(TOPIC_JOINTS, "sensor_msgs/msg/JointState",
                        {"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}}, "name": NAMES,
                         "position": [0.5] * 7, "velocity": [], "effort": []}, t)

    expect(write_file(tmp_path / "short.mcap", joints=short), TOPIC_JOINTS, 0, "position", "8 joint names but 7")


def test_wrong_type_and_encoding(tmp_path: Path) -> None:
    def string_on_color(w: RecordingWriter, t: int, k: int) -> None:
        w.write_message(TOPIC_COLOR, "std_msgs/msg/String", {"data": "hello"}, t)

    expect(write_file(tmp_path / "type.mcap", color=string_on_color), TOPIC_COLOR, None, None,
           "expected message type sensor_msgs/msg/Image, found std_msgs/msg/String")
    # A colour channel in protobuf, as another tool might write.
    p2 = tmp_path / "proto2.mcap"
    with open(p2, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("sensor_msgs.Image", "protobuf", b"\x00")
        cid = w.register_channel(TOPIC_COLOR, "protobuf", sid)
        w.add_message(cid, log_time=T0_NS, data=b"\x01", publish_time=T0_NS)
        w.finish()
    with pytest.raises(InputError, match="unsupported message encoding 'protobuf'"):
        run(p2)


def test_corrupt_messages(tmp_path: Path) -> None:
    def cut_json(w: RecordingWriter, t: int, k: int) -> None:
        if k == 1:
            w.write_raw_json(TOPIC_COLOR, "sensor_msgs/msg/Image", b'{"header": {"stamp": {"sec": 1, ', t)
        else:
            std_color(w, t, k)

    expect(write_file(tmp_path / "cut.mcap", "json", color=cut_json), TOPIC_COLOR, 1, None, "not valid JSON")

    def no_encoding(w: RecordingWriter, t: int, k: int) -> None:
        w.write_raw_json(TOPIC_COLOR, "sensor_msgs/msg/Image",
                         b'{"header": {"stamp": {"sec": 1, "nanosec": 0}}, "height": 6, "width": 8}', t)

    expect(write_file(tmp_path / "noenc.mcap", "json", color=no_encoding), TOPIC_COLOR, 0, "encoding",
           "missing field")

    def bad_base64(w: RecordingWriter, t: int, k: int) -> None:
        w.write_raw_json(TOPIC_DEPTH, "sensor_msgs/msg/Image",
                         b'{"header": {"stamp": {"sec": 1, "nanosec": 0}}, "height": 6, "width": 8, '
                         b'"encoding": "16UC1", "is_bigendian": 0, "step": 16, "data": "abc"}', t)

    expect(write_file(tmp_path / "b64.mcap", "json", depth=bad_base64), TOPIC_DEPTH, 0, "data", "base64")


def test_not_an_mcap(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"definitely not an mcap file")
    with pytest.raises(InputError, match="not an MCAP file") as exc:
        scan_episodes(p)
    assert exc.value.file == str(p)
    with pytest.raises(InputError, match="recording not found"):
        scan_episodes(tmp_path / "missing.mcap")


def test_reference_errors(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "ref.mcap", n_frames=3)
    with pytest.raises(InputError, match="the recordings' camera is 16x12") as exc:
        read_reference(w.path, intrinsics(12, 16))
    assert (exc.value.topic, exc.value.frame, exc.value.key) == (TOPIC_DEPTH, 0, "width")
    p = write_file(tmp_path / "nodepth.mcap", depth=None)
    with pytest.raises(InputError, match="missing required topic") as exc:
        read_reference(p)
    assert exc.value.topic == TOPIC_DEPTH


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_duplicate_encoder_stamps_keep_the_first_reading(tmp_path: Path, encoding: str) -> None:
    """Decision (issue 16): a second joint message with the same header stamp is ignored, whatever it
    holds (the first reading at a stamp wins), and counted in ``encoder_stats['duplicate_stamps']``."""

    def twice(w: RecordingWriter, t: int, k: int) -> None:
        std_joints(w, t, k)
        w.write_joints(t, NAMES, np.full(8, 3.0))  # same stamp, other values: must not be used

    clean = run(write_file(tmp_path / "clean.mcap", encoding))
    dup = run(write_file(tmp_path / "dup.mcap", encoding, joints=twice))
    assert dup.n_frames == clean.n_frames == 3
    np.testing.assert_array_equal(dup.joints_rad["left"], clean.joints_rad["left"])
    np.testing.assert_array_equal(dup.gripper_width_m["left"], clean.gripper_width_m["left"])
    n_joint_messages = 5 * 3 + 4
    assert dup.encoder_stats["duplicate_stamps"] == {TOPIC_JOINTS: n_joint_messages}
    assert "duplicate_stamps" not in clean.encoder_stats
    assert dup.drops == clean.drops  # no frame is dropped for it
