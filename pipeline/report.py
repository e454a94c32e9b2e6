"""The run report: frames in/out, drops by reason, rejected episodes, time per stage, output path."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class EpisodeRecord:
    """One input episode's fate."""

    index: int
    label: str
    frames_in: int = 0  # colour frames in the span, before drops
    frames_ingested: int = 0  # after ingest's drops
    frames_out: int = 0  # written (after keyframe sampling); 0 if rejected
    drops: dict[str, int] = field(default_factory=dict)
    kept: bool = False
    reasons: list[str] = field(default_factory=list)
    dataset_episode: int | None = None  # its episode_index in the output
    robot_flicker: float | None = None  # grey levels: pipeline.qa.temporal_flicker of the written robot
    camera_model: dict[str, Any] | None = None  # the recording camera as estimated (stages.camera_match)
    uncertain: dict[str, Any] | None = None  # kept foreground the masks were unsure of: see uncertain_summary


@dataclass
class StageTiming:
    """Compute time of one stage summed over episodes (cached tasks cost nothing)."""

    seconds: float = 0.0
    frames: int = 0  # frames processed by computed (not cached) tasks
    computed: int = 0
    cached: int = 0

    @property
    def fps(self) -> float | None:
        return self.frames / self.seconds if self.seconds > 0 and self.frames else None


@dataclass
class RunReport:
    """Everything ``report.json`` holds; ``to_text`` renders ``report.txt``."""

    output: str
    repo_id: str
    fps: int | None = None
    executor: str = ""
    cache_dir: str | None = None
    wall_s: float = 0.0
    episodes: list[EpisodeRecord] = field(default_factory=list)
    stages: dict[str, StageTiming] = field(default_factory=dict)
    depth_px_beyond_range: int = 0
    qa: list[dict[str, Any]] = field(default_factory=list)  # per episode: QA video and contact sheet paths
    peak_rss_mb: dict[str, float] = field(default_factory=dict)  # per process: driver, each worker (MB)
    cache: dict[str, Any] | None = None  # the stage cache after the run: size_gb, max_gb, evicted_* (None: --no-cache)

    @property
    def frames_in(self) -> int:
        return sum(e.frames_in for e in self.episodes)

    @property
    def frames_out(self) -> int:
        return sum(e.frames_out for e in self.episodes)

    @property
    def rejected(self) -> list[EpisodeRecord]:
        return [e for e in self.episodes if not e.kept]

    def drops(self) -> dict[str, int]:
        """Frames lost, by reason: ingest's reasons, plus keyframe sampling and rejected episodes."""
        out: dict[str, int] = {}
        for e in self.episodes:
            for reason, n in e.drops.items():
                if n:
                    out[reason] = out.get(reason, 0) + int(n)
            if e.kept:
                lost = e.frames_ingested - e.frames_out
                if lost:
                    out["keyframe_sampling"] = out.get("keyframe_sampling", 0) + lost
            elif e.frames_ingested:
                out["episode_rejected"] = out.get("episode_rejected", 0) + e.frames_ingested
        return out

    def stage(self, name: str) -> StageTiming:
        return self.stages.setdefault(name, StageTiming())

    def to_dict(self) -> dict[str, Any]:
        return {
            "output": self.output,
            "repo_id": self.repo_id,
            "fps": self.fps,
            "executor": self.executor,
            "cache_dir": self.cache_dir,
            "wall_s": round(self.wall_s, 3),
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "episodes_in": len(self.episodes),
            "episodes_out": sum(e.kept for e in self.episodes),
            "drops": self.drops(),
            "depth_px_beyond_range": self.depth_px_beyond_range,
            "rejected": [{"label": e.label, "reasons": e.reasons} for e in self.rejected],
            "stages": {name: {**asdict(t), "seconds": round(t.seconds, 3),
                              "fps": None if t.fps is None else round(t.fps, 2)}
                       for name, t in self.stages.items()},
            "episodes": [asdict(e) for e in self.episodes],
            "qa": self.qa,
            "peak_rss_mb": self.peak_rss_mb,
            "cache": self.cache,
        }

    def summary_lines(self) -> list[str]:
        """The short version printed at the end of a run."""
        kept = sum(e.kept for e in self.episodes)
        lines = [
            f"wrote {self.output}",
            f"  episodes {kept}/{len(self.episodes)} kept, frames {self.frames_in} in -> {self.frames_out} out"
            + (f" at {self.fps} fps" if self.fps else "") + f", {self.wall_s:.1f} s",
        ]
        drops = self.drops()
        if drops:
            lines.append("  drops: " + ", ".join(f"{k} {v}" for k, v in sorted(drops.items())))
        for e in self.rejected:
            lines.append(f"  rejected {e.label}: {'; '.join(e.reasons)}")
        unsure = [e for e in self.episodes if e.uncertain and e.uncertain.get("frames")]
        if unsure:
            frames = sum(e.uncertain["frames"] for e in unsure)
            lines.append(f"  masks unsure (kept foreground that may be a person) in {frames} frames of "
                         f"{len(unsure)} episode(s): yellow on the QA sheets, frames in report.json")
        if self.qa:
            lines.append(f"  QA (input | masks | adapted): {self.output}/qa/ ({len(self.qa)} videos + contact sheets)")
        return lines

    def to_text(self) -> str:
        lines = self.summary_lines()
        lines.append("")
        lines.append(f"executor: {self.executor}")
        if self.cache_dir:
            lines.append(f"cache: {self.cache_dir}" + (f" ({cache_text(self.cache)})" if self.cache else ""))
        if self.peak_rss_mb:
            lines.append("peak RSS (MB): " + ", ".join(f"{k} {v:.0f}" for k, v in self.peak_rss_mb.items()))
        lines.append("")
        lines.append(f"{'stage':<18}{'computed':>9}{'cached':>8}{'seconds':>10}{'frames/s':>10}")
        for name, t in self.stages.items():
            fps = f"{t.fps:.1f}" if t.fps is not None else "-"
            lines.append(f"{name:<18}{t.computed:>9}{t.cached:>8}{t.seconds:>10.2f}{fps:>10}")
        lines.append("")
        lines.append(f"{'episode':<28}{'in':>6}{'ingested':>10}{'out':>6}  status")
        for e in self.episodes:
            status = f"-> episode {e.dataset_episode}" if e.kept else "rejected: " + "; ".join(e.reasons)
            if e.robot_flicker is not None:
                status += f" (robot flicker {e.robot_flicker:.2f})"
            if e.uncertain and e.uncertain.get("frames"):
                u = e.uncertain
                status += (f" [masks unsure in {u['frames']} frames, most at frame {u['worst_frames'][0]}: "
                           f"{u['max_px']} px; see the QA sheet]")
            lines.append(f"{e.label:<28}{e.frames_in:>6}{e.frames_ingested:>10}{e.frames_out:>6}  {status}")
        return "\n".join(lines) + "\n"

    def write(self, folder: Path) -> None:
        """``report.json`` and ``report.txt`` into ``folder``."""
        (folder / "report.json").write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        (folder / "report.txt").write_text(self.to_text())


def uncertain_summary(uncertain_mask: Any, top: int = 5) -> dict[str, Any]:
    """Per-episode summary of :attr:`VisualEpisode.uncertain_mask` (N, H, W) bool for the run report:
    frames with any unsure pixel, their share, total and largest pixel counts, the worst frames."""
    import numpy as np

    counts = np.count_nonzero(np.asarray(uncertain_mask), axis=(1, 2)).astype(np.int64)
    n = len(counts)
    worst = [int(i) for i in np.argsort(-counts, kind="stable")[:top] if counts[i] > 0]
    frames = int(np.count_nonzero(counts))
    return {"frames": frames, "frames_frac": round(frames / max(n, 1), 4), "px_total": int(counts.sum()),
            "max_px": int(counts.max(initial=0)), "worst_frames": worst}


def cache_text(cache: dict[str, Any]) -> str:
    """The stage cache's numbers in words: ``4.21 GB, limit 50 GB; evicted 12 entries (1.3 GB)``."""
    limit = "no limit" if cache.get("max_gb") is None else f"limit {cache['max_gb']:g} GB"
    text = f"{_size(cache['size_bytes'])}, {limit}"
    if cache.get("evicted_entries"):
        text += f"; evicted {cache['evicted_entries']} entries ({_size(cache['evicted_bytes'])})"
    return text


def _size(nbytes: int) -> str:
    """Bytes in decimal units (as ``--cache-max-gb`` counts them), three significant digits."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.3g} {unit}"
    return f"{nbytes} B"
