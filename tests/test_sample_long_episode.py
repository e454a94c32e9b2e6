"""``python -m tools.sample --long-minutes``: one episode of the asked length, a replayed loop with fresh stamps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.episode import episode_context, run_episode_stages, scan_sources
from tools.sample.__main__ import main
from tools.sample.long_episode import palindrome


def test_palindrome_runs_forward_then_back() -> None:
    np.testing.assert_allclose(palindrome(np.array([0.0, 1.0, 2.0, 3.0, 4.5, 6.0]), 2.0), [0, 1, 2, 1, 0.5, 2])


def test_long_episode_has_the_asked_length_and_converts(tmp_path: Path) -> None:
    out = tmp_path / "long"
    assert main(["--long-minutes", "0.2", "--long-scale", "0.25", "--out", str(out)]) == 0
    ctx = episode_context(out)
    sources = list(scan_sources(ctx))
    assert len(sources) == 1
    ingested = run_episode_stages(ctx, sources[0], upto="ingest")["ingest"]
    assert ingested.rgb.shape[1:] == (90, 160, 3)
    assert ingested.n_frames >= 0.2 * 60 * 12 - 2 and ingested.frames_in == 145
    span_s = (ingested.stamps_ns[-1] - ingested.stamps_ns[0]) / 1e9
    assert 11.5 < span_s <= 12.0
    # a loop of a few seconds replayed: frames repeat, stamps do not
    assert len({ingested.rgb[i].tobytes() for i in range(ingested.n_frames)}) < ingested.n_frames // 2
    assert np.all(np.diff(ingested.stamps_ns) > 0)
    assert not ingested.drops or sum(ingested.drops.values()) == 0
