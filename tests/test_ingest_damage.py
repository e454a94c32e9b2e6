"""Truncated and corrupt recordings: a clear error that says where, or a salvaged prefix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.mcap_writers import (
    T0_NS,
    calibration,
    config,
    depth_pattern_mm,
    lower_limits,
    rgb_pattern,
    write_recording,
)
from mcap.reader import make_reader

from schemas.errors import InputError
from schemas.recording import EpisodeSpan
from stages.ingest import ingest_episode, read_reference, scan_episodes

MS = 1_000_000
N = 20


def chunk_indexes(path: Path) -> list:
    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda ci: ci.chunk_start_offset)


def intact(tmp_path: Path, encoding: str) -> Path:
    return write_recording(tmp_path / f"intact_{encoding}.mcap", encoding=encoding, n_frames=N,
                           writer_options={"chunk_size": 700}).path


def cut(src: Path, dst: Path, n_bytes: int) -> Path:
    dst.write_bytes(src.read_bytes()[:n_bytes])
    return dst


def run(path: Path, salvage: bool = False, span: EpisodeSpan | None = None):
    span = span or scan_episodes(path, salvage=salvage)[0]
    return ingest_episode(span, config(), calibration(), lower_limits(), salvage)


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_truncated_file_raises_with_location_and_salvages_the_prefix(tmp_path: Path, encoding: str) -> None:
    src = intact(tmp_path, encoding)
    size = src.stat().st_size
    n_cut = int(size * 0.6)
    bad = cut(src, tmp_path / "cut.mcap", n_cut)
    chunks = chunk_indexes(src)
    assert len(chunks) > 10
    # Readable data ends where the chunk that the cut goes through begins.
    first_broken = next(ci for ci in chunks if ci.chunk_start_offset + ci.chunk_length > n_cut)
    complete = [ci for ci in chunks if ci.chunk_start_offset < first_broken.chunk_start_offset]
    last_good = max(ci.message_end_time for ci in complete)
    for fn in (scan_episodes, run):
        with pytest.raises(InputError) as exc:
            fn(bad)
        err = exc.value
        assert err.file == str(bad)
        assert f"readable data ends at byte {first_broken.chunk_start_offset} of {n_cut}" in err.what
        assert "file ends inside a Chunk record" in err.what
        assert f"at log time {last_good} ns" in err.what and "salvage" in err.what
        assert err.topic is not None and err.frame is not None  # the last good message

    ep = run(bad, salvage=True)
    m = ep.n_frames
    assert 5 <= m < N
    np.testing.assert_array_equal(ep.source_frame_index, np.arange(m))  # a prefix, nothing skipped
    np.testing.assert_array_equal(ep.rgb, np.stack([rgb_pattern(k) for k in range(m)]))
    np.testing.assert_array_equal(ep.depth_mm, np.stack([depth_pattern_mm(k) for k in range(m)]))
    assert ep.stamps_ns[-1] <= last_good
    info = ep.encoder_stats["truncated"]
    assert info["byte_offset"] == first_broken.chunk_start_offset and info["file_size"] == n_cut
    assert info["last_good_log_time_ns"] == last_good
    assert "truncated" in ep.drops  # the flag, with the frames the cut left incomplete
    assert m + sum(ep.drops.values()) == ep.frames_in
    assert ep.drops["no_depth"] == 0 and ep.drops["joint_gap"] == 0  # what the cut broke is "truncated"


def test_salvage_estimates_lost_frames_when_the_stop_is_known(tmp_path: Path) -> None:
    src = intact(tmp_path, "cdr")
    bad = cut(src, tmp_path / "cut.mcap", int(src.stat().st_size * 0.5))
    span = EpisodeSpan(file=bad, index_in_file=0, start_ns=T0_NS, stop_ns=T0_NS + (N - 1) * 100 * MS)
    ep = run(bad, salvage=True, span=span)
    # 100 ms frames: the frames after the last colour frame read, up to the stop, are estimated lost,
    # so the span counts all N frames in.
    assert ep.frames_in == N
    assert ep.n_frames + ep.drops["truncated"] == N


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_corrupt_chunk_behind_an_intact_index(tmp_path: Path, encoding: str) -> None:
    src = intact(tmp_path, encoding)
    chunks = chunk_indexes(src)
    target = chunks[len(chunks) // 2]
    data = bytearray(src.read_bytes())
    pos = target.chunk_start_offset + target.chunk_length - 20  # inside the compressed records
    data[pos:pos + 8] = bytes(b ^ 0x5A for b in data[pos:pos + 8])
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(InputError) as exc:
        run(bad)
    assert f"readable data ends at byte {target.chunk_start_offset} of {len(data)}" in exc.value.what
    assert "corrupt Chunk record" in exc.value.what
    ep = run(bad, salvage=True)
    assert 3 <= ep.n_frames < N
    np.testing.assert_array_equal(ep.source_frame_index, np.arange(ep.n_frames))
    np.testing.assert_array_equal(ep.rgb[-1], rgb_pattern(ep.n_frames - 1))


def test_damage_only_in_the_summary_loses_nothing(tmp_path: Path) -> None:
    src = intact(tmp_path, "json")
    ref = run(src)
    for n_drop in (3, 40):  # the closing magic, then part of the summary section too
        bad = cut(src, tmp_path / f"tail{n_drop}.mcap", src.stat().st_size - n_drop)
        ep = run(bad)  # no salvage needed: every message is there
        np.testing.assert_array_equal(ep.rgb, ref.rgb)
        np.testing.assert_array_equal(ep.joints_rad["left"], ref.joints_rad["left"])
        assert ep.drops == ref.drops and "truncated" not in ep.encoder_stats


def test_cut_at_a_record_boundary_and_in_the_header(tmp_path: Path) -> None:
    src = intact(tmp_path, "cdr")
    chunks = chunk_indexes(src)
    boundary = chunks[5].chunk_start_offset
    with pytest.raises(InputError, match=f"readable data ends at byte {boundary} of {boundary}: "
                                         "the file ends without a footer"):
        run(cut(src, tmp_path / "b.mcap", boundary))
    with pytest.raises(InputError, match="no message could be read before it"):
        scan_episodes(cut(src, tmp_path / "h.mcap", 20))
    with pytest.raises(InputError, match="not an MCAP file"):
        scan_episodes(cut(src, tmp_path / "m.mcap", 5))


def test_truncated_reference(tmp_path: Path) -> None:
    src = intact(tmp_path, "json")
    full = read_reference(src)
    assert full.shape == (N, 6, 8)
    bad = cut(src, tmp_path / "ref.mcap", int(src.stat().st_size * 0.5))
    with pytest.raises(InputError, match="truncated or corrupt MCAP"):
        read_reference(bad)
    part = read_reference(bad, salvage=True)
    assert 3 <= part.shape[0] < N
    np.testing.assert_array_equal(part, full[:part.shape[0]])
