"""Episode splitting with ``/episode`` markers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.mcap_writers import T0_NS, calibration, config, lower_limits, rgb_pattern, write_recording

from schemas.errors import InputError
from schemas.recording import TOPIC_COLOR, TOPIC_EPISODE, EpisodeSpan
from stages.ingest import ingest_episode, scan_episodes

MS = 1_000_000


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_two_episodes_split_by_markers(tmp_path: Path, encoding: str) -> None:
    markers = [(T0_NS - 50 * MS, "start: pick the red cube "), (T0_NS + 250 * MS, "stop"),
               (T0_NS + 350 * MS, "start"), (T0_NS + 1000 * MS, " stop ")]
    w = write_recording(tmp_path / "rec.mcap", encoding=encoding, n_frames=10, markers=markers)
    spans = scan_episodes(w.path)
    assert spans == [
        EpisodeSpan(file=w.path, index_in_file=0, start_ns=T0_NS - 50 * MS, stop_ns=T0_NS + 250 * MS,
                    task="pick the red cube"),
        EpisodeSpan(file=w.path, index_in_file=1, start_ns=T0_NS + 350 * MS, stop_ns=T0_NS + 1000 * MS, task=None),
    ]
    eps = [ingest_episode(s, config(), calibration(), lower_limits()) for s in spans]
    assert [e.label for e in eps] == ["rec.mcap#0", "rec.mcap#1"]
    assert [e.task for e in eps] == ["pick the red cube", "stack the cups"]
    # Frame 3 (300 ms) lies between the episodes: in neither, and counted in neither.
    np.testing.assert_array_equal(eps[0].source_frame_index, [0, 1, 2])
    np.testing.assert_array_equal(eps[1].source_frame_index, [4, 5, 6, 7, 8, 9])
    assert [e.frames_in for e in eps] == [3, 6]
    np.testing.assert_array_equal(eps[1].rgb[0], rgb_pattern(4))
    # Encoder statistics cover the readings inside the span only (50 Hz over 300 / 650 ms).
    assert eps[0].encoder_stats["left"]["n_readings"] == 15
    assert eps[1].encoder_stats["left"]["n_readings"] == 33


def test_no_markers_is_one_whole_file_episode(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "whole.mcap", n_frames=2)
    assert scan_episodes(w.path) == [EpisodeSpan(file=w.path, index_in_file=0)]


@pytest.mark.parametrize(
    ("markers", "frame", "text"),
    [
        ([(0, "stop")], 0, "'stop' at 0 ns (0.000 s) without a 'start'"),
        ([(0, "start"), (5, "start:again"), (9, "stop")], 1, "while the episode started at 0 ns"),
        ([(0, "start"), (5, "stop"), (7, "start")], 2, "has no 'stop' before the end of the file"),
        ([(0, "start"), (0, "stop")], 1, "empty episode"),
        ([(0, "begin")], 0, "unknown episode marker 'begin'"),
        ([(0, "start"), (9, "stop:now")], 1, "unknown episode marker"),
    ],
)
def test_marker_errors(tmp_path: Path, markers: list, frame: int, text: str) -> None:
    w = write_recording(tmp_path / "bad.mcap", n_frames=1, markers=markers)
    with pytest.raises(InputError) as exc:
        scan_episodes(w.path)
    err = exc.value
    assert (err.file, err.topic, err.frame, err.key) == (str(w.path), TOPIC_EPISODE, frame, "data")
    assert text in err.what


def test_episode_without_colour_frames_is_an_error(tmp_path: Path) -> None:
    w = write_recording(tmp_path / "gap.mcap", n_frames=3,
                        markers=[(T0_NS + 110 * MS, "start"), (T0_NS + 150 * MS, "stop")])
    span = scan_episodes(w.path)[0]
    with pytest.raises(InputError, match="empty episode: no colour frames between its start and stop") as exc:
        ingest_episode(span, config(), calibration(), lower_limits())
    assert exc.value.topic == TOPIC_COLOR and exc.value.file == str(w.path)
