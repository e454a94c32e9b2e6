"""Ingest of well-formed recordings: encodings, image formats, pairing, joint interpolation."""

from __future__ import annotations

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

from recording.decode import ImageMsg, Where, depth_to_mm
from schemas.calibration import Calibration, CameraIntrinsics
from schemas.episode import IngestedEpisode
from schemas.recording import TOPIC_COLOR, TOPIC_COLOR_COMPRESSED, EpisodeSpan, encoder_joint_names
from stages.ingest import ingest_episode, scan_episodes

MS = 1_000_000


def ingest(path: Path, arms=("left",), cal=None, salvage: bool = False, **cfg) -> IngestedEpisode:
    spans = scan_episodes(path)
    assert len(spans) == 1
    return ingest_episode(spans[0], config(arms, **cfg), cal or calibration(arms), lower_limits(arms), salvage)


def assert_same_episode(a: IngestedEpisode, b: IngestedEpisode, *, rgb: bool = True) -> None:
    assert a.n_frames == b.n_frames
    np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns)
    np.testing.assert_array_equal(a.source_frame_index, b.source_frame_index)
    if rgb:
        np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
    assert a.joints_rad.keys() == b.joints_rad.keys()
    for arm in a.joints_rad:
        np.testing.assert_array_equal(a.joints_rad[arm], b.joints_rad[arm])
        np.testing.assert_array_equal(a.gripper_width_m[arm], b.gripper_width_m[arm])
    assert (a.frames_in, a.drops, a.task) == (b.frames_in, b.drops, b.task)
    assert a.intrinsics.to_dict() == b.intrinsics.to_dict()
    assert a.encoder_stats == b.encoder_stats


def test_whole_file_episode_real_values(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "a.mcap", n_frames=5)
    ep = ingest(w.path)
    assert ep.label == "a.mcap#0" and ep.task == "stack the cups" and ep.source_file == str(w.path)
    assert ep.n_frames == 5 and ep.frames_in == 5 and ep.drops == {"no_depth": 0, "joint_gap": 0}
    np.testing.assert_array_equal(ep.stamps_ns, T0_NS + np.arange(5) * 100 * MS)
    np.testing.assert_array_equal(ep.source_frame_index, np.arange(5))
    np.testing.assert_array_equal(ep.rgb, np.stack(w.rgb))
    np.testing.assert_array_equal(ep.depth_mm, np.stack(w.depth_mm))
    assert ep.rgb.dtype == np.uint8 and ep.depth_mm.dtype == np.uint16
    # linear_encoders: joint i (1-based) = 0.1 i + (0.2 i - 0.7) t; gripper = 0.3 + 0.5 t -> width 0.1 (enc - 0.2)
    t_s = np.arange(5) * 0.1
    i = np.arange(1, 8)
    np.testing.assert_allclose(ep.joints_rad["left"], 0.1 * i + (0.2 * i - 0.7) * t_s[:, None], atol=1e-12)
    np.testing.assert_allclose(ep.gripper_width_m["left"], 0.1 * (0.3 + 0.5 * t_s - 0.2), atol=1e-12)
    assert ep.intrinsics.to_dict() == intrinsics().to_dict()  # from calibration.yaml


def test_cdr_and_json_give_identical_episodes(tmp_path: Path) -> None:
    cdr = ingest(write_recording(tmp_path / "c.mcap", encoding="cdr", arms=("left", "right")).path, ("left", "right"))
    js = ingest(write_recording(tmp_path / "j.mcap", encoding="json", arms=("left", "right")).path, ("left", "right"))
    assert_same_episode(cdr, js)
    # The two arms get their own readings (right = left + 0.05 in linear_encoders).
    np.testing.assert_allclose(cdr.joints_rad["right"] - cdr.joints_rad["left"], 0.05, atol=1e-12)


@pytest.mark.parametrize("options", [{"chunked": False}, {"indexed": False}, {"compression": "none"},
                                     {"compression": "lz4"}])
def test_unindexed_and_unchunked_files_read_the_same(tmp_path: Path, options: dict) -> None:
    ref = ingest(write_recording(tmp_path / "ref.mcap", encoding="json").path)
    other = ingest(write_recording(tmp_path / "o.mcap", encoding="json", writer_options=options).path)
    assert_same_episode(ref, other)


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_bgr8_and_row_padding(tmp_path: Path, encoding: str) -> None:
    ref = ingest(write_recording(tmp_path / "rgb.mcap", encoding=encoding).path)
    bgr = ingest(write_recording(tmp_path / "bgr.mcap", encoding=encoding, color="bgr8", row_padding_bytes=5).path)
    assert_same_episode(ref, bgr)
    np.testing.assert_array_equal(bgr.rgb[2], rgb_pattern(2))


def test_raw_vs_compressed_colour(tmp_path: Path) -> None:
    raw = ingest(write_recording(tmp_path / "raw.mcap").path)
    png = ingest(write_recording(tmp_path / "png.mcap", color="png").path)
    assert png.encoder_stats["colour_topic"] == TOPIC_COLOR_COMPRESSED
    png.encoder_stats["colour_topic"] = raw.encoder_stats["colour_topic"]
    assert_same_episode(raw, png)  # png is lossless: bit-identical
    jpeg = ingest(write_recording(tmp_path / "jpg.mcap", color="jpeg", encoding="json").path)
    jpeg.encoder_stats["colour_topic"] = raw.encoder_stats["colour_topic"]
    assert_same_episode(raw, jpeg, rgb=False)
    err = np.abs(jpeg.rgb.astype(int) - raw.rgb.astype(int))
    assert jpeg.rgb.shape == raw.rgb.shape and err.mean() < 12  # lossy, but the same picture


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_16uc1_vs_32fc1_depth(tmp_path: Path, encoding: str) -> None:
    mm = ingest(write_recording(tmp_path / "mm.mcap", encoding=encoding).path)
    m = ingest(write_recording(tmp_path / "m.mcap", encoding=encoding, depth="32FC1", row_padding_bytes=4).path)
    assert_same_episode(mm, m)
    assert m.depth_mm[3, 0, 0] == 0  # NaN in metres -> 0 (no reading)
    np.testing.assert_array_equal(m.depth_mm[3], depth_pattern_mm(3))


def test_32fc1_special_values_and_big_endian() -> None:
    metres = np.array([[np.nan, np.inf, -np.inf, -1.0, 0.0, 0.0004], [0.0006, 70.0, 1.2344, 0.01, 4.0, 65.535]],
                      dtype=np.float32)
    where = Where(Path("x.mcap"), "/depth", 0)
    for big in (False, True):
        data = metres.astype(">f4" if big else "<f4").tobytes()
        img = ImageMsg(stamp_ns=0, height=2, width=6, encoding="32FC1", is_bigendian=big, step=24, data=data)
        np.testing.assert_array_equal(depth_to_mm(img, where),
                                      [[0, 0, 0, 0, 0, 0], [1, 65535, 1234, 10, 4000, 65535]])
    mm = np.array([[0, 10, 4000, 65535]], dtype=np.uint16)
    img = ImageMsg(stamp_ns=0, height=1, width=4, encoding="16UC1", is_bigendian=True, step=8,
                   data=mm.astype(">u2").tobytes())
    np.testing.assert_array_equal(depth_to_mm(img, where), mm)


def test_interpolation_at_stamps_hand_computed(tmp_path: Path) -> None:
    # Readings (ms from t0) -> joint1 raw value and gripper raw value; other joints = joint1 + 0.01 k.
    table = {-15: (0.10, 0.2), 25: (0.30, 1.0), 85: (0.50, 1.5), 115: (0.20, 0.7), 170: (0.0, 0.2), 230: (0.0, 0.2)}

    def enc(t_rel_ns: int) -> np.ndarray:
        j1, g = table[t_rel_ns // MS]
        return np.r_[j1 + 0.01 * np.arange(7), g]

    w = write_recording(tmp_path / "i.mcap", n_frames=3, encoders=enc,
                        joint_times_ns=[T0_NS + k * MS for k in sorted(table)])
    cal = calibration(zero_rad=0.05, sign=-1.0)
    ep = ingest(w.path, cal=cal)
    # Frame 0 (t=0) between -15 and 25 (40 ms): w = 15/40 -> raw 0.175, q = -(0.175 - 0.05) = -0.125.
    # Frame 1 (t=100) between 85 and 115 (30 ms): w = 0.5 -> raw 0.35, q = -0.30.
    # Frame 2 (t=200) between 170 and 230: 60 ms > 50 ms -> dropped (joint_gap).
    assert ep.n_frames == 2 and ep.frames_in == 3 and ep.drops == {"no_depth": 0, "joint_gap": 1}
    np.testing.assert_array_equal(ep.source_frame_index, [0, 1])
    np.testing.assert_allclose(ep.joints_rad["left"][:, 0], [-0.125, -0.30], atol=1e-12)
    np.testing.assert_allclose(ep.joints_rad["left"][:, 6], [-0.125 - 0.06, -0.30 - 0.06], atol=1e-12)
    # Gripper: mapped THEN interpolated. Frame 0: 0 m and 0.08 m -> 0.375 * 0.08 = 0.03.
    # Frame 1: enc 1.5 -> 0.1 m (clipped), enc 0.7 -> 0.05 m -> 0.075 (raw-first would give 0.09).
    np.testing.assert_allclose(ep.gripper_width_m["left"], [0.03, 0.075], atol=1e-12)
    # A wider gap limit keeps frame 2: between 0.0 and 0.0 -> q = 0.05.
    wide = ingest(w.path, cal=cal, max_joint_gap_ms=60.0)
    assert wide.n_frames == 3 and wide.drops["joint_gap"] == 0
    np.testing.assert_allclose(wide.joints_rad["left"][2, 0], 0.05, atol=1e-12)


def test_joint_gap_boundaries_and_exact_hits(tmp_path: Path) -> None:
    # Frame 0 sits exactly on a reading: kept with that reading's value although the next is 200 ms away.
    # Frame 1 (100 ms) between 60 and 110 ms: exactly 50 ms -> kept. Frame 2 (200 ms) between 160 and
    # 210 ms + 1 ns -> dropped. Frame 3 (300 ms): no reading after it -> dropped. Frame 4: none at all.
    times = [0, 60 * MS, 110 * MS, 160 * MS, 210 * MS + 1, 260 * MS]

    def enc(t_rel_ns: int) -> np.ndarray:
        return np.full(8, 0.3 + t_rel_ns / 1e9)

    w = write_recording(tmp_path / "g.mcap", n_frames=5, encoders=enc, joint_times_ns=[T0_NS + t for t in times])
    ep = ingest(w.path)
    assert ep.n_frames == 2 and ep.drops == {"no_depth": 0, "joint_gap": 3} and ep.frames_in == 5
    np.testing.assert_array_equal(ep.source_frame_index, [0, 1])
    np.testing.assert_allclose(ep.joints_rad["left"][:, 3], [0.3, 0.4], atol=1e-12)
    assert ep.encoder_stats["left"]["max_gap_ms"] == pytest.approx(60.0)


def test_wrap_around_readings(tmp_path: Path) -> None:
    # Zero 6.20 rad: reading 0.05 is +0.1332 rad (contract example), reading 6.25 is +0.05.
    lower = np.full(7, -np.pi)
    lower[5] = -1.396  # Rizon 4 joint 6 goes above pi
    q6 = 4.0
    raw6 = 6.20 + q6 - 2 * np.pi  # the encoder reads this when the robot joint is at 4.0 rad

    def enc(t_rel_ns: int) -> np.ndarray:
        v = np.full(8, 6.25 if t_rel_ns < 0 else 0.05)
        v[5] = raw6
        v[7] = 0.7
        return v

    w = write_recording(tmp_path / "w.mcap", n_frames=1, encoders=enc, joint_times_ns=[T0_NS - 10 * MS,
                                                                                        T0_NS + 10 * MS])
    spans = scan_episodes(w.path)
    ep = ingest_episode(spans[0], config(), calibration(zero_rad=6.20), {"left": lower})
    contract_example = 0.05 - 6.20 + 2 * np.pi
    assert contract_example == pytest.approx(0.13318530717958605)
    # Interpolated after mapping: midway between +0.05 and +0.1332 (not between 6.25 and 0.05 raw).
    np.testing.assert_allclose(ep.joints_rad["left"][0, 0], (0.05 + contract_example) / 2, atol=1e-12)
    np.testing.assert_allclose(ep.joints_rad["left"][0, 5], q6, atol=1e-12)
    np.testing.assert_allclose(ep.gripper_width_m["left"], [0.05])


def test_pairing_tolerance(tmp_path: Path) -> None:
    offsets = {0: 999_999, 1: -1_000_000, 2: 1_000_001, 3: None, 4: 0}
    w = write_recording(tmp_path / "p.mcap", n_frames=5, depth_offset_ns=offsets.get)
    ep = ingest(w.path)
    assert ep.frames_in == 5 and ep.drops == {"no_depth": 2, "joint_gap": 0}
    np.testing.assert_array_equal(ep.source_frame_index, [0, 1, 4])
    np.testing.assert_array_equal(ep.stamps_ns, T0_NS + np.array([0, 100, 400]) * MS)  # colour stamps
    np.testing.assert_array_equal(ep.depth_mm, np.stack([depth_pattern_mm(k) for k in (0, 1, 4)]))
    np.testing.assert_array_equal(ep.rgb, np.stack([rgb_pattern(k) for k in (0, 1, 4)]))


def test_intrinsics_from_camera_info(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "ci.mcap", encoding="json")
    ep = ingest(w.path, cal=calibration(camera=False))
    np.testing.assert_array_equal(ep.intrinsics.K, intrinsics().K)
    np.testing.assert_array_equal(ep.intrinsics.D, intrinsics().D)
    assert (ep.intrinsics.width, ep.intrinsics.height) == (8, 6)
    # calibration.yaml's camera wins over CameraInfo.
    K2 = np.array([[20.0, 0, 4], [0, 20.0, 3], [0, 0, 1]])
    cal = Calibration(arms=calibration().arms, camera=CameraIntrinsics(width=8, height=6, K=K2))
    assert ingest(w.path, cal=cal).intrinsics.K[0, 0] == 20.0


def test_single_arm_config_reads_two_arm_file(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "two.mcap", arms=("left", "right"))
    ep = ingest(w.path, arms=("right",))
    assert list(ep.joints_rad) == ["right"]
    np.testing.assert_allclose(ep.joints_rad["right"][0], 0.1 * np.arange(1, 8) + 0.05, atol=1e-12)


def test_frame_index_is_file_wide_for_windowed_reads(tmp_path: Path) -> None:
    # 40 frames over 4 s, small chunks: the second episode is read through a time window yet its
    # frames keep their index in the whole file.
    markers = [(T0_NS - 5 * MS, "start"), (T0_NS + 450 * MS, "stop"), (T0_NS + 3450 * MS, "start"),
               (T0_NS + 3850 * MS, "stop")]
    for options in ({"chunk_size": 600}, {"chunk_size": 600, "indexed": False}):
        w = write_recording(tmp_path / f"f{len(options)}.mcap", encoding="json", n_frames=40, markers=markers,
                            writer_options=options)
        spans = scan_episodes(w.path)
        assert [(s.start_ns, s.stop_ns) for s in spans] == [(m[0], n[0]) for m, n in zip(markers[::2],
                                                                                          markers[1::2], strict=True)]
        ep = ingest_episode(spans[1], config(), calibration(), lower_limits())
        np.testing.assert_array_equal(ep.source_frame_index, np.arange(35, 39))
        np.testing.assert_array_equal(ep.rgb, np.stack([rgb_pattern(k) for k in range(35, 39)]))


def test_log_time_lag_beyond_the_window_margin(tmp_path: Path) -> None:
    # Log time 5 s after the stamps: a window on log time alone would miss the episode's last frames.
    start, stop = T0_NS - 5 * MS, T0_NS + 950 * MS
    w = write_recording(tmp_path / "lag.mcap", n_frames=12, log_lag_ns=5_000 * MS,
                        markers=[(start, "start:late rig"), (stop, "stop")])
    span = scan_episodes(w.path)[0]
    assert (span.start_ns, span.stop_ns, span.task) == (start, stop, "late rig")
    ep = ingest_episode(span, config(), calibration(), lower_limits())
    assert ep.frames_in == 10 and ep.n_frames == 10 and ep.task == "late rig"
    np.testing.assert_array_equal(ep.source_frame_index, np.arange(10))


def test_explicit_span_without_markers(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "s.mcap", n_frames=6)
    span = EpisodeSpan(file=w.path, index_in_file=0, start_ns=T0_NS + 100 * MS, stop_ns=T0_NS + 300 * MS)
    ep = ingest_episode(span, config(), calibration(), lower_limits())
    np.testing.assert_array_equal(ep.source_frame_index, [1, 2, 3])  # start <= stamp <= stop
    assert ep.frames_in == 3


def test_frames_spanning_several_storage_blocks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Tiny blocks (3 colour frames each) so that draining crosses block boundaries with drops in between.
    import stages.ingest.pairing

    monkeypatch.setattr(stages.ingest.pairing.FrameStore, "BLOCK_BYTES", 400)
    missing = {2, 3, 7, 11}
    w = write_recording(tmp_path / "b.mcap", n_frames=13, depth_offset_ns=lambda k: None if k in missing else 0)
    ep = ingest(w.path)
    kept = [k for k in range(13) if k not in missing]
    assert ep.drops == {"no_depth": 4, "joint_gap": 0}
    np.testing.assert_array_equal(ep.source_frame_index, kept)
    np.testing.assert_array_equal(ep.rgb, np.stack([rgb_pattern(k) for k in kept]))
    np.testing.assert_array_equal(ep.depth_mm, np.stack([depth_pattern_mm(k) for k in kept]))


def test_raw_colour_wins_when_both_topics_are_present(tmp_path: Path) -> None:
    p = tmp_path / "both.mcap"
    with RecordingWriter(p, "json") as w:
        for j in range(12):
            w.write_joints(T0_NS - 40 * MS + 20 * MS * j, encoder_joint_names("left"), np.full(8, 0.5))
            if j % 5 == 2:
                k = j // 5
                t = T0_NS + 100 * MS * k
                w.write_color_compressed(t, np.zeros((6, 8, 3), np.uint8), "png")
                w.write_color(t, rgb_pattern(k))
                w.write_depth(t, depth_pattern_mm(k))
    ep = ingest(p)
    assert ep.n_frames == 2 and ep.encoder_stats["colour_topic"] == TOPIC_COLOR
    np.testing.assert_array_equal(ep.rgb, np.stack([rgb_pattern(0), rgb_pattern(1)]))


def test_interpolation_takes_the_short_way_across_the_wrap_seam(tmp_path: Path) -> None:
    """Readings either side of a limitless joint's seam (+-pi): the frame between them lies at the seam."""
    lower = np.full(7, -np.pi)

    def enc(t_rel_ns: int) -> np.ndarray:
        v = np.full(8, np.pi - 0.02 if t_rel_ns < 0 else -np.pi + 0.02)  # 0.04 rad apart across the seam
        v[7] = 0.7
        return v

    w = write_recording(tmp_path / "w.mcap", n_frames=1, encoders=enc, joint_times_ns=[T0_NS - 10 * MS,
                                                                                        T0_NS + 10 * MS])
    ep = ingest_episode(scan_episodes(w.path)[0], config(), calibration(zero_rad=0.0), {"left": lower})
    # Midway the short way round is the seam itself (+-pi); a plain blend of the mapped values gives 0.
    np.testing.assert_allclose(np.abs(ep.joints_rad["left"][0]), np.pi, atol=1e-12)
