"""``bench``: frames/s per stage and end to end, the decode + write floor, and peak memory.

Two runs on the same dataset folder, each into a temporary output with a cold (temporary) cache,
on one executor started beforehand (so cluster start-up is in neither number):

* **full**: the production DAG; ``end_to_end_fps`` = frames written / wall time of the run;
* **floor**: ingest then write only (decode + encode, zero state), ``floor_fps`` likewise: the
  fastest any DAG over these inputs and this writer can be.

``stages[name]`` is the frames a stage processed divided by its compute time summed over tasks,
i.e. frames per worker-second (with N workers, stages overlap and the wall rate can be higher).
Peak RSS is sampled every 50 ms over this process and all its children (the cluster's workers).

Two more measurements (issue 12):

* **scaling** (on for a LocalCluster run unless ``scaling=False``): the full run's frames/s with 1 and
  with 2 worker processes (the main run counts for its own worker count; the other one is one more full
  run on a fresh cluster) and the speed-up. With few episodes and cores it is bounded by them: 3 episodes on 2 workers
  leave one worker idle for the last one, and two workers on two cores share them with the driver's
  writer.
* **long_episode_rss_ratio** (only with ``long_episode=(short, long)``: two dataset folders of one episode
  each, ``python -m tools.sample --long-minutes 0.5`` and ``--long-minutes 10``, same seed and scale):
  the largest worker's peak RSS (``VmHWM``) converting the long episode divided by that of the short
  one. Each conversion gets a fresh cluster (a high-water mark never goes down, so reusing workers would
  carry the first one's peak into the second) and runs the visual stage ``long_visual`` (passthrough by
  default: the adaptor chain would take hours on a 10-minute episode on a small machine).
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

from pipeline.executor import Executor, make_executor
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
    scaling: dict[str, Any] | None = None  # frames/s with 1 and 2 workers, speed-up (see the module docstring)
    long_episode_rss_ratio: float | None = None  # worker peak RSS, long / 30-s episode
    long_episode: dict[str, Any] | None = None  # what that ratio is made of

    def to_dict(self) -> dict[str, Any]:
        out = {"end_to_end_fps": round(self.end_to_end_fps, 3), "floor_fps": round(self.floor_fps, 3),
               "peak_rss_mb": round(self.peak_rss_mb, 1), "worker_peak_rss_mb": self.worker_peak_rss_mb,
               "stages": {k: round(v, 3) for k, v in self.stages.items()}}
        if self.scaling is not None:
            out["scaling"] = self.scaling
        if self.long_episode is not None:
            out["long_episode_rss_ratio"] = self.long_episode_rss_ratio
            out["long_episode"] = self.long_episode
        out["details"] = self.details
        return out

    def text(self) -> str:
        lines = [f"end to end {self.end_to_end_fps:.2f} frames/s   floor (decode + write) {self.floor_fps:.2f} "
                 f"frames/s   peak RSS {self.peak_rss_mb:.0f} MB"]
        lines += [f"  {name:<16} {fps:10.1f} frames/s" for name, fps in self.stages.items()]
        if self.scaling is not None:
            fps = self.scaling["fps"]
            lines.append(f"scaling: {fps.get('1', float('nan')):.2f} frames/s with 1 worker, "
                         f"{fps.get('2', float('nan')):.2f} with 2: x{self.scaling['speedup']}")
        if self.long_episode is not None:
            le = self.long_episode
            lines.append(f"long episode: worker peak RSS {le['short']['worker_peak_rss_mb']:.0f} MB "
                         f"({le['short']['frames']} frames) -> {le['long']['worker_peak_rss_mb']:.0f} MB "
                         f"({le['long']['frames']} frames): ratio {self.long_episode_rss_ratio}")
        return "\n".join(lines)


def _stage_fps(report: RunReport) -> dict[str, float]:
    return {name: float(t.fps) for name, t in report.stages.items() if t.fps is not None}


def _warm_imports() -> None:
    """Import the heavy libraries before timing (several seconds on a cold start, not pipeline work)."""
    import lerobot.datasets.lerobot_dataset  # noqa: F401


def _timed_run(dataset: str | Path, out: Path, executor: Executor, *, visual: str, salvage: bool,
               spec: Any = None, workers: int | None = None) -> dict[str, Any]:
    """One conversion on a started executor, into ``out``, with a cold cache: its report, wall time, RSS."""
    opts = AdaptOptions(workers=workers, use_cache=False, salvage=salvage, visual=visual, quiet=True)
    idle_mb = PeakRSS().sample() / 2**20
    with PeakRSS() as rss:
        t0 = time.perf_counter()
        report = adapt(dataset, out, opts, spec=spec or default_pipeline(visual), log=None, executor=executor)
        wall = time.perf_counter() - t0
    return {"report": report, "wall_s": wall, "peak_rss_mb": rss.peak_mb, "idle_rss_mb": idle_mb}


def _worker_peak(report: RunReport) -> float | None:
    return max((v for k, v in report.peak_rss_mb.items() if k.startswith("worker")), default=None)


def scaling_runs(dataset: str | Path, tmp: Path, known: dict[int, dict[str, Any]], *, visual: str,
                 salvage: bool) -> dict[str, Any]:
    """Frames/s of the full run with 1 and 2 workers (``known``: runs already made, by worker count)."""
    runs = dict(known)
    for n in (1, 2):
        if n not in runs:
            with make_executor(n) as ex:
                ex.warm(warm_up, str(Path(dataset).absolute()))
                runs[n] = _timed_run(dataset, tmp / f"scaling-{n}", ex, visual=visual, salvage=salvage, workers=n)
    fps = {str(n): round(runs[n]["report"].frames_out / runs[n]["wall_s"], 3) for n in (1, 2)}
    return {"fps": fps, "speedup": round(fps["2"] / fps["1"], 3) if fps["1"] else None,
            "wall_s": {str(n): round(runs[n]["wall_s"], 3) for n in (1, 2)},
            "frames": runs[1]["report"].frames_out, "episodes": len(runs[1]["report"].episodes),
            "cpu_cores": _cores(), "visual": visual,
            "note": "bounded by the episodes and cores at hand: an episode runs on one worker, so with 3 episodes "
                    "the second worker idles during the last one, and on 2 cores both workers share them with the "
                    "driver's writer (the issue's 1.8 needs more episodes than workers and a core per worker)"}


def long_episode_runs(short: str | Path, long: str | Path, tmp: Path, *, workers: int | None,
                      visual: str = "passthrough", salvage: bool = False) -> dict[str, Any]:
    """Convert a short and a long one-episode dataset, each on a fresh cluster; their per-process peak RSS."""
    out: dict[str, Any] = {"visual": visual}
    for name, dataset in (("short", short), ("long", long)):
        with make_executor(workers) as ex:  # fresh workers: VmHWM is a high-water mark of a process's life
            ex.warm(warm_up, str(Path(dataset).absolute()))
            run = _timed_run(dataset, tmp / f"long-{name}", ex, visual=visual, salvage=salvage, workers=workers)
            description = ex.description
        report: RunReport = run["report"]
        out[name] = {"dataset": str(Path(dataset).absolute()), "frames": report.frames_out,
                     "wall_s": round(run["wall_s"], 3), "worker_peak_rss_mb": _worker_peak(report),
                     "peak_rss_mb_per_process": report.peak_rss_mb,
                     "sampled_peak_rss_mb_all_processes": round(run["peak_rss_mb"], 1), "executor": description}
    s, lg = out["short"]["worker_peak_rss_mb"], out["long"]["worker_peak_rss_mb"]
    out["ratio"] = round(lg / s, 3) if s and lg else None
    out["note"] = ("worker peak = the largest worker's VmHWM (file pages of memory maps included); the driver's "
                   "VmHWM is this benchmark's whole life, so only the workers' figures compare")
    return out


def _cores() -> int | None:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def bench(dataset: str | Path, *, workers: int | None = None, json_path: str | Path | None = None,
          visual: str = "passthrough", salvage: bool = False, scaling: bool | None = None,
          long_episode: tuple[str | Path, str | Path] | None = None, long_visual: str = "passthrough",
          ) -> BenchResult:
    """Run the full DAG and the floor on ``dataset``; write ``json_path`` (if given) and return the numbers.

    ``scaling``: also the 1- vs 2-worker frames/s (None: when the main run is on a LocalCluster, not for
    ``workers=0``); ``long_episode``: (30-s, long) dataset folders whose worker peak RSS ratio is measured
    (see the module docstring).
    """
    _warm_imports()
    runs: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="airexo-bench-") as tmp, make_executor(workers) as executor:
        # Imports and kinematics chains are built once per worker process; keep that out of the numbers.
        executor.warm(warm_up, str(Path(dataset).absolute()))
        for name, spec in (("full", default_pipeline(visual)), ("floor", floor_pipeline())):
            runs[name] = _timed_run(dataset, Path(tmp) / name, executor, visual=visual, salvage=salvage, spec=spec,
                                    workers=workers)
        description = executor.description
        n_main = executor.n_workers if description.startswith("LocalCluster") else None
    extra: dict[str, Any] = {}
    if scaling or (scaling is None and n_main is not None):
        with tempfile.TemporaryDirectory(prefix="airexo-bench-") as tmp:
            extra["scaling"] = scaling_runs(dataset, Path(tmp), {n_main: runs["full"]} if n_main else {},
                                            visual=visual, salvage=salvage)
    if long_episode is not None:
        with tempfile.TemporaryDirectory(prefix="airexo-bench-") as tmp:
            extra["long"] = long_episode_runs(*long_episode, Path(tmp), workers=workers, visual=long_visual,
                                              salvage=salvage)
    full, floor = runs["full"], runs["floor"]
    full_report: RunReport = full["report"]
    floor_report: RunReport = floor["report"]
    result = BenchResult(
        end_to_end_fps=full_report.frames_out / full["wall_s"],
        floor_fps=floor_report.frames_out / floor["wall_s"],
        peak_rss_mb=full["peak_rss_mb"],
        stages=_stage_fps(full_report),
        worker_peak_rss_mb=_worker_peak(full_report),
        scaling=extra.get("scaling"),
        long_episode_rss_ratio=extra["long"]["ratio"] if "long" in extra else None,
        long_episode=extra.get("long"),
        details={
            "dataset": str(Path(dataset).absolute()),
            "executor": description,
            "cpu_cores": _cores(),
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
