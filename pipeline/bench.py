"""``bench``: frames/s per stage and end to end, the decode + write floor, and peak memory.

Two runs on the same dataset folder, each into a temporary output with a cold (temporary) cache,
on one executor started beforehand (so cluster start-up is in neither number):

* **full**: the production DAG; ``end_to_end_fps`` = frames written / wall time of the run;
* **floor**: ingest then write only (decode + encode, zero state), ``floor_fps`` likewise: the
  fastest any DAG over these inputs and this writer can be.

``stages[name]`` is the frames a stage processed divided by its compute time summed over tasks,
i.e. frames per worker-second (with N workers, stages overlap and the wall rate can be higher).
Peak RSS is sampled every 50 ms over this process and all its children (the cluster's workers).
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

from pipeline.executor import make_executor
from pipeline.registry import default_pipeline, floor_pipeline
from pipeline.report import RunReport
from pipeline.resources import warm_up
from pipeline.run import AdaptOptions, adapt


class PeakRSS:
    """Samples the resident memory of this process plus all descendants; ``peak_mb`` is the maximum sum."""

    def __init__(self, interval_s: float = 0.05) -> None:
        self.interval_s = interval_s
        self.peak_bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="peak-rss", daemon=True)

    def sample(self) -> int:
        me = psutil.Process(os.getpid())
        total = 0
        for proc in [me, *me.children(recursive=True)]:
            try:
                total += proc.memory_info().rss
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue  # a worker that just exited
        self.peak_bytes = max(self.peak_bytes, total)
        return total

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval_s)

    def __enter__(self) -> PeakRSS:
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.sample()

    @property
    def peak_mb(self) -> float:
        return self.peak_bytes / 2**20


@dataclass
class BenchResult:
    """What ``outputs/bench.json`` holds (plus details)."""

    end_to_end_fps: float
    floor_fps: float
    peak_rss_mb: float
    stages: dict[str, float]
    details: dict[str, Any] = field(default_factory=dict)
    worker_peak_rss_mb: float | None = None  # the largest worker's peak (None: no worker processes)

    def to_dict(self) -> dict[str, Any]:
        return {"end_to_end_fps": round(self.end_to_end_fps, 3), "floor_fps": round(self.floor_fps, 3),
                "peak_rss_mb": round(self.peak_rss_mb, 1), "worker_peak_rss_mb": self.worker_peak_rss_mb,
                "stages": {k: round(v, 3) for k, v in self.stages.items()},
                "details": self.details}

    def text(self) -> str:
        lines = [f"end to end {self.end_to_end_fps:.2f} frames/s   floor (decode + write) {self.floor_fps:.2f} "
                 f"frames/s   peak RSS {self.peak_rss_mb:.0f} MB"]
        lines += [f"  {name:<16} {fps:10.1f} frames/s" for name, fps in self.stages.items()]
        return "\n".join(lines)


def _stage_fps(report: RunReport) -> dict[str, float]:
    return {name: float(t.fps) for name, t in report.stages.items() if t.fps is not None}


def _warm_imports() -> None:
    """Import the heavy libraries before timing (several seconds on a cold start, not pipeline work)."""
    import lerobot.datasets.lerobot_dataset  # noqa: F401


def bench(dataset: str | Path, *, workers: int | None = None, json_path: str | Path | None = None,
          visual: str = "passthrough", salvage: bool = False) -> BenchResult:
    """Run the full DAG and the floor on ``dataset``; write ``json_path`` (if given) and return the numbers."""
    _warm_imports()
    runs: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="airexo-bench-") as tmp, make_executor(workers) as executor:
        # Imports and kinematics chains are built once per worker process; keep that out of the numbers.
        executor.warm(warm_up, str(Path(dataset).absolute()))
        for name, spec in (("full", default_pipeline(visual)), ("floor", floor_pipeline())):
            opts = AdaptOptions(workers=workers, use_cache=False, salvage=salvage, visual=visual, quiet=True)
            idle_mb = PeakRSS().sample() / 2**20
            with PeakRSS() as rss:
                t0 = time.perf_counter()
                report = adapt(dataset, Path(tmp) / name, opts, spec=spec, log=None, executor=executor)
                wall = time.perf_counter() - t0
            runs[name] = {"report": report, "wall_s": wall, "peak_rss_mb": rss.peak_mb, "idle_rss_mb": idle_mb}
        description = executor.description
    full, floor = runs["full"], runs["floor"]
    full_report: RunReport = full["report"]
    floor_report: RunReport = floor["report"]
    result = BenchResult(
        end_to_end_fps=full_report.frames_out / full["wall_s"],
        floor_fps=floor_report.frames_out / floor["wall_s"],
        peak_rss_mb=full["peak_rss_mb"],
        stages=_stage_fps(full_report),
        worker_peak_rss_mb=max((v for k, v in full_report.peak_rss_mb.items() if k.startswith("worker")),
                               default=None),
        details={
            "dataset": str(Path(dataset).absolute()),
            "executor": description,
            "cpu_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "visual": visual,
            "frames_in": full_report.frames_in,
            "frames_out": full_report.frames_out,
            "episodes_out": sum(e.kept for e in full_report.episodes),
            "fps": full_report.fps,
            "wall_s": round(full["wall_s"], 3),
            "floor_wall_s": round(floor["wall_s"], 3),
            "floor_frames_out": floor_report.frames_out,
            "floor_peak_rss_mb": round(floor["peak_rss_mb"], 1),
            "idle_rss_mb": round(full["idle_rss_mb"], 1),  # driver + warm workers before the run
            "peak_rss_mb_per_process": full_report.peak_rss_mb,
            "floor_stages": {k: round(v, 3) for k, v in _stage_fps(floor_report).items()},
            "stage_seconds": {k: round(t.seconds, 3) for k, t in full_report.stages.items()},
        },
    )
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    return result
