"""Issue 12 item 1: sharded writing. Workers write shard datasets, the driver merges them with LeRobot's
aggregation; the merged dataset is the single writer's whatever the number of workers or shards.

"The same" here: the data parquet tables equal (values and schema, LeRobot's renumbered index columns
included), every video decodes to the same frames (the files are even byte-equal: LeRobot concatenates
without re-encoding), info.json, tasks and meta/airexo.json equal, LeRobotDataset returns the same items.
and meta/episodes equal, per-episode stats included (those of the renumbered columns recomputed as
LeRobot's writer computes them). Two things are equal only up to floating-point rounding, with stated
tolerances: the per-episode video timestamps (sums of the same durations in another grouping, 4e-16 s
seen; 1e-12 s allowed, far below a frame) and meta/stats.json (folded from per-episode stats read back
from parquet: ``std`` 1e-10 relative seen, 2e-8 where it is small against the mean; rtol 1e-6 allowed).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fixtures.fakes import fake_pipeline, write_fake_dataset
from test_reliability_kill import decoded_frames

from pipeline.run import AdaptOptions, adapt
from pipeline.shards import plan_shards
from schemas.errors import InputError

STATS_RTOL = 1e-6  # std where it is small against the mean: 2e-8 relative seen (sum-of-squares cancellation)
STATS_ATOL = 1e-9
TIMESTAMP_ATOL_S = 1e-12


def _table(root: Path, folder: str) -> pa.Table:
    return pa.concat_tables([pq.read_table(f) for f in sorted((root / folder).glob("*/*.parquet"))])


def _close(a: Any, b: Any, what: str, atol: float = STATS_ATOL) -> None:
    np.testing.assert_allclose(np.asarray(np.asarray(a).tolist(), dtype=float),
                               np.asarray(np.asarray(b).tolist(), dtype=float), rtol=STATS_RTOL, atol=atol,
                               err_msg=what)


def _plain(value: Any) -> Any:
    """A parquet cell as plain Python (arrays, nested ones too, as lists) for an exact comparison."""
    return value.tolist() if hasattr(value, "tolist") else value


def assert_same_dataset(a: Path, b: Path) -> None:
    """``b`` is the dataset ``a`` is (see the module docstring for what equal means)."""
    data_a, data_b = _table(a, "data"), _table(b, "data")
    assert data_a.schema.equals(data_b.schema, check_metadata=True)
    assert data_a.equals(data_b)
    for name in ("info.json", "airexo.json"):
        assert json.loads((a / "meta" / name).read_text()) == json.loads((b / "meta" / name).read_text()), name
    assert pq.read_table(a / "meta" / "tasks.parquet").equals(pq.read_table(b / "meta" / "tasks.parquet"))
    ep_a, ep_b = _table(a, "meta/episodes").to_pandas(), _table(b, "meta/episodes").to_pandas()
    assert list(ep_a.columns) == list(ep_b.columns) and len(ep_a) == len(ep_b)
    for column in ep_a.columns:
        if column.endswith("_timestamp"):
            _close(ep_a[column], ep_b[column], column, atol=TIMESTAMP_ATOL_S)
        else:
            for x, y in zip(ep_a[column], ep_b[column], strict=True):
                assert _plain(x) == _plain(y), column
    stats_a, stats_b = (json.loads((r / "meta" / "stats.json").read_text()) for r in (a, b))
    assert stats_a.keys() == stats_b.keys()
    for key in stats_a:
        assert stats_a[key].keys() == stats_b[key].keys()
        for stat in stats_a[key]:
            _close(stats_a[key][stat], stats_b[key][stat], f"{key}/{stat}")
    frames_a, frames_b = decoded_frames(a), decoded_frames(b)
    assert frames_a.keys() == frames_b.keys()
    for name in frames_a:
        np.testing.assert_array_equal(frames_a[name], frames_b[name], err_msg=name)


def records(report: Any) -> list[tuple[Any, ...]]:
    """The run report's per-episode records (what each episode became), without timings."""
    return [(e.index, e.label, e.frames_in, e.frames_ingested, e.frames_out, e.kept, tuple(e.reasons),
             e.dataset_episode) for e in report.episodes]


def test_plan_shards() -> None:
    assert plan_shards(5, None, 4) is None  # the default: the single in-order writer
    assert plan_shards(5, 0, 1) is None  # as suits one worker: one writer too
    assert plan_shards(1, 0, 4) is None
    assert plan_shards(5, 2, 1) == [range(0, 2), range(2, 4), range(4, 5)]
    assert plan_shards(8, 0, 2) == [range(0, 2), range(2, 4), range(4, 6), range(6, 8)]
    with pytest.raises(InputError, match="at least one episode"):
        plan_shards(5, -1, 2)


def _fake(dataset: Path, out: Path, **opts: Any) -> Any:
    return adapt(dataset, out, AdaptOptions(workers=0, quiet=True, **opts), spec=fake_pipeline(), log=None)


def test_shards_merge_to_the_single_writers_dataset(tmp_path: Path) -> None:
    """In process (shard tasks after their episodes): shard sizes 1 and 2 against one writer, with a
    rejected episode inside a shard and one more task text, so indices and tasks must be renumbered."""
    dataset = write_fake_dataset(tmp_path / "ds", [[8, 2], [6], [5, 7]])
    one = _fake(dataset, tmp_path / "one")
    assert [r[-1] for r in records(one)] == [0, None, 1, 2, 3]
    for size in (1, 2):
        out = tmp_path / f"shards{size}"
        report = _fake(dataset, out, shard_episodes=size)
        assert records(report) == records(one)
        assert report.frames_in == one.frames_in and report.frames_out == one.frames_out
        assert report.stage("write").computed == one.stage("write").computed == 4
        assert report.fps == one.fps
        assert_same_dataset(tmp_path / "one", out)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["ds", ".airexo-cache", "one", *[f"shards{s}" for s in range(1, size + 1)]])  # no staging left


def test_a_failing_shard_leaves_no_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A shard whose writer fails fails the run in its own words; no OUT, no staging folder, no shard."""
    from stages.write import LeRobotWriter

    dataset = write_fake_dataset(tmp_path / "ds", [[8], [6], [5]])
    original = LeRobotWriter.add_episode

    def add_episode(self: LeRobotWriter, ep: Any) -> Any:
        if ep.label == "rec_002.mcap#0":
            raise RuntimeError("encoder broke")
        return original(self, ep)

    monkeypatch.setattr(LeRobotWriter, "add_episode", add_episode)
    with pytest.raises(RuntimeError, match="encoder broke"):
        _fake(dataset, tmp_path / "out", shard_episodes=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".airexo-cache", "ds"]


@pytest.mark.slow
def test_short_sample_one_worker_two_workers_small_shards(short_sample: dict[str, Path]) -> None:
    """The short sample (its stage outputs cached by the fixture's runs): the single writer's dataset
    (``raw``, one process) against a LocalCluster of two workers (shards as suit them: two) and one-episode
    shards in process; LeRobotDataset reads the same items from all of them."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, raw = short_sample["root"], short_sample["raw"]
    common = {"visual": "passthrough", "qa": False, "quiet": True, "repo_id": "local/raw"}
    two = adapt(short_sample["recorded"], root / "two-workers", AdaptOptions(workers=2, shard_episodes=0, **common),
                log=None)
    assert two.executor.startswith("LocalCluster, 2 worker")
    small = adapt(short_sample["recorded"], root / "small-shards", AdaptOptions(workers=0, shard_episodes=1, **common),
                  log=None)
    single = json.loads((raw / "report.json").read_text())
    for report in (two, small):
        assert [(e.label, e.frames_out, e.dataset_episode) for e in report.episodes] == [
            (e["label"], e["frames_out"], e["dataset_episode"]) for e in single["episodes"]]
    for out in ("two-workers", "small-shards"):
        assert_same_dataset(raw, root / out)
    datasets = [LeRobotDataset("local/raw", root=r) for r in (raw, root / "two-workers", root / "small-shards")]
    assert len({len(d) for d in datasets}) == 1
    lengths = pd.read_parquet(next((raw / "meta" / "episodes").rglob("*.parquet")))["length"].tolist()
    boundaries = sorted({0, lengths[0] - 1, lengths[0], len(datasets[0]) - 1})  # both sides of the seam
    for i in boundaries:
        items = [d[i] for d in datasets]
        for item in items[1:]:
            assert item.keys() == items[0].keys()
            for key, value in items[0].items():
                if hasattr(value, "numpy"):
                    np.testing.assert_array_equal(item[key].numpy(), value.numpy(), err_msg=f"item {i} {key}")
                else:
                    assert item[key] == value, f"item {i} {key}"


@pytest.mark.slow
def test_short_sample_adapted_in_small_shards(short_sample: dict[str, Path]) -> None:
    """``--visual adapt`` in one-episode shards, with QA (moved to the merged episode numbers), against the
    fixture's single-writer ``adapted`` (its stage outputs are cached, so this is the writing only)."""
    root = short_sample["root"]
    adapted = adapt(short_sample["recorded"], root / "adapted-shards",
                    AdaptOptions(workers=0, shard_episodes=1, visual="adapt", quiet=True, repo_id="local/adapted"),
                    log=None)
    assert_same_dataset(short_sample["adapted"], root / "adapted-shards")
    assert [q["episode"] for q in adapted.qa] == [0, 1]
    for q in adapted.qa:
        assert q["video"] == f"qa/episode_{q['episode']:03d}.mp4"
        assert (root / "adapted-shards" / q["video"]).is_file() and (root / "adapted-shards" / q["sheet"]).is_file()
