"""``pipeline.bench``'s scaling and long-episode numbers are made of the runs they name (fake runs here;
``make bench`` measures the real ones)."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

import pipeline.bench as bench_mod
from pipeline.report import EpisodeRecord, RunReport


class FakeExecutor:
    def __init__(self, n: int | None) -> None:
        self.n_workers = n or 2
        self.description = f"LocalCluster, {self.n_workers} worker processes"

    def warm(self, *args: Any) -> None:
        pass


def _report(frames: int, worker_mb: list[float]) -> RunReport:
    report = RunReport(output="o", repo_id="r")
    report.episodes = [EpisodeRecord(index=0, label="e", frames_in=frames, frames_ingested=frames, kept=True,
                                     frames_out=frames)]
    report.peak_rss_mb = {"driver": 900.0, **{f"worker tcp://w{i}": mb for i, mb in enumerate(worker_mb)}}
    return report


@pytest.fixture
def fake_runs(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int | None]]:
    calls: list[tuple[str, int | None]] = []

    @contextmanager
    def make_executor(n: int | None = None) -> Any:
        yield FakeExecutor(n)

    def timed_run(dataset: Any, out: Path, executor: FakeExecutor, **kw: Any) -> dict[str, Any]:
        calls.append((str(dataset), executor.n_workers))
        long = str(dataset).endswith("long")
        frames = 7200 if long else 360
        wall = {1: 20.0, 2: 12.5}[executor.n_workers]
        return {"report": _report(frames, [150.0, 310.0] if long else [140.0, 280.0]), "wall_s": wall,
                "peak_rss_mb": 1400.0, "idle_rss_mb": 800.0}

    monkeypatch.setattr(bench_mod, "make_executor", make_executor)
    monkeypatch.setattr(bench_mod, "_timed_run", timed_run)
    return calls


def test_long_episode_ratio_is_largest_worker_peak_long_over_short(fake_runs: list, tmp_path: Path) -> None:
    out = bench_mod.long_episode_runs("ds/short", "ds/long", tmp_path, workers=2)
    assert out["short"]["worker_peak_rss_mb"] == 280.0 and out["long"]["worker_peak_rss_mb"] == 310.0
    assert out["ratio"] == pytest.approx(310 / 280, abs=1e-3)
    assert out["long"]["frames"] == 7200 and out["short"]["frames"] == 360
    assert fake_runs == [("ds/short", 2), ("ds/long", 2)]  # one fresh cluster each


def test_scaling_reuses_the_main_run_and_measures_the_other(fake_runs: list, tmp_path: Path) -> None:
    main = {"report": _report(360, [1.0]), "wall_s": 12.0}
    out = bench_mod.scaling_runs("ds/sample", tmp_path, {2: main}, visual="adapt", salvage=False)
    assert fake_runs == [("ds/sample", 1)]
    assert out["fps"] == {"1": 18.0, "2": 30.0} and out["speedup"] == pytest.approx(30 / 18, abs=1e-3)
