"""Writing the dataset: one episode at the writer, and sharded writing (issue 12).

:func:`write_episode` is what the writer does with one finished episode (kept or rejected, its
record for the run report, its QA video); the driver's in-order writer (``pipeline.run.EpisodeSink``)
and a shard's write task both call it, so both paths write the same episodes the same way.

Sharded writing: the kept episodes, in output order, are cut into shards (contiguous runs of the
episode order, :func:`plan_shards`); a dask task per shard (:func:`write_shard`, depending on its
episodes' stage results) writes a shard dataset with LeRobot's writer under the run's staging
folder, and the driver merges the shards in order with LeRobot's own aggregation
(``stages.write.merge_shards``). So no run converts slower than its workers can encode, instead of
every frame going through one encoder in the driver. The merged dataset is the one a single writer
writes (see ``stages.write.merge_shards`` for what is restored after LeRobot's aggregation).

Two things a single writer decides from the run's first kept episode are decided per shard here and
put right by the driver: the frame rate (when dataset.yaml sets none, the first kept episode's
median rate; a shard whose own first episode gives another is rewritten at the run's rate, see
``pipeline.run``) and the frame size (another size is the same InputError as in a single writer).
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dask
import numpy as np
from dask.delayed import Delayed

from pipeline.cache import StageCache, hold_for_tests
from pipeline.dag import EpisodeSource, StageResult
from pipeline.report import EpisodeRecord, uncertain_summary
from schemas.config import DatasetConfig
from schemas.errors import InputError
from stages.write import MIN_EPISODE_FRAMES, EpisodeWritten, LeRobotWriter, episode_to_write

WriterFor = Callable[[Any, tuple[int, int]], LeRobotWriter]
"""``(ingested, (height, width)) -> writer``: the open writer (opened on the first kept episode)."""


def output_fps(config: DatasetConfig, stamps_ns: np.ndarray) -> int:
    """The dataset's (integer) rate: ``fps`` from dataset.yaml, else the colour stream's median rate."""
    if config.fps is not None:
        return max(1, int(round(config.fps)))
    dt = np.diff(np.asarray(stamps_ns, dtype=np.int64))
    dt = dt[dt > 0]
    if dt.size == 0:
        raise InputError("cannot tell the frame rate of a single-frame episode; set fps in dataset.yaml",
                         key="fps")
    return max(1, int(round(1e9 / float(np.median(dt)))))


def check_frame_size(writer: LeRobotWriter, hw: tuple[int, int], file: Path | None) -> None:
    """Every episode of a dataset has the frame size of its first (LeRobot's features are fixed)."""
    if tuple(hw) != (writer.height, writer.width):
        raise InputError(f"frames are {hw[1]}x{hw[0]} (WxH) but earlier episodes are "
                         f"{writer.width}x{writer.height}", file=file)


# ── one episode at the writer ───────────────────────────────────────

@dataclass
class EpisodeOutcome:
    """What the writer did with one episode: its report record (``dataset_episode`` is the index in
    the dataset it was written to: a shard's own index until the driver renumbers it), what was
    written (None: rejected) and its QA files."""

    record: EpisodeRecord
    written: EpisodeWritten | None = None
    qa: tuple[Path, Path] | None = None  # (video, contact sheet)


def _value(write_inputs: dict[str, str], cache: StageCache, keys: dict[str, str], role: str) -> Any:
    stage = write_inputs.get(role)
    return None if stage is None else cache.load(stage, keys[stage])


def write_episode(write_inputs: dict[str, str], cache: StageCache, src: EpisodeSource, keys: dict[str, str],
                  writer_for: WriterFor, qa_dir: Path | None) -> EpisodeOutcome:
    """Write one finished episode (or reject it) from its cached stage outputs.

    ``write_inputs`` maps the writer's roles to stage names (``PipelineSpec.write_inputs``), ``keys``
    the episode's stage names to cache keys. QA files go to ``qa_dir`` as ``episode_<k>`` with ``k``
    the writer's episode index.
    """
    ingested = _value(write_inputs, cache, keys, "ingested")
    verdict = _value(write_inputs, cache, keys, "verdict")
    rec = EpisodeRecord(index=src.index, label=src.label, frames_in=int(ingested.frames_in),
                        frames_ingested=int(ingested.n_frames),
                        drops={k: int(v) for k, v in ingested.drops.items()})
    if verdict is not None and not verdict.keep:
        rec.reasons = list(verdict.reasons)
        return EpisodeOutcome(rec)
    visual = _value(write_inputs, cache, keys, "visual")
    ep = episode_to_write(ingested, _value(write_inputs, cache, keys, "pose"), visual, verdict)
    if ep.n_frames < MIN_EPISODE_FRAMES:
        rec.reasons = [f"{ep.n_frames} frame(s) left after sampling; a LeRobot episode needs {MIN_EPISODE_FRAMES}"]
        return EpisodeOutcome(rec)
    writer = writer_for(ingested, ep.rgb.shape[1:3])
    written = writer.add_episode(ep)
    hold_for_tests("write")
    rec.kept, rec.frames_out, rec.dataset_episode = True, written.frames, written.episode_index
    if visual is not None and visual.robot_mask is not None and len(visual.robot_mask) == ingested.n_frames:
        # how much the pasted robot changes between written frames (a learned refiner's flicker shows here)
        from pipeline.qa import temporal_flicker

        kept = np.flatnonzero(verdict.frame_keep) if verdict is not None else None
        rec.robot_flicker = round(temporal_flicker(visual.rgb, visual.robot_mask, kept), 3)
    if visual is not None:
        rec.camera_model = getattr(visual, "camera_model", None)
    uncertain = getattr(visual, "uncertain_mask", None)
    if uncertain is not None and len(uncertain) == ingested.n_frames:
        rec.uncertain = uncertain_summary(uncertain)
    qa = None
    if qa_dir is not None and visual is not None and visual.human_mask is not None:
        qa = write_qa(qa_dir, f"episode_{written.episode_index:03d}", writer.fps, ingested, visual)
    return EpisodeOutcome(rec, written, qa)


def write_qa(qa_dir: Path, stem: str, fps: int, ingested: Any, visual: Any) -> tuple[Path, Path]:
    """The episode's QA video and contact sheet (every ingested frame, before keyframe sampling)."""
    from pipeline.qa import EpisodeQA

    qa = EpisodeQA(qa_dir, stem, fps=fps or 10, n_frames=visual.rgb.shape[0])
    uncertain = visual.uncertain_mask
    if uncertain is not None and len(uncertain) != visual.rgb.shape[0]:
        uncertain = None
    for i in range(visual.rgb.shape[0]):
        robot = None if visual.robot_mask is None else visual.robot_mask[i]
        qa.add(i, ingested.rgb[i], visual.rgb[i], visual.human_mask[i], robot, visual.depth_mm[i],
               None if uncertain is None else uncertain[i])
    video, sheet = qa.close()
    return Path(video), Path(sheet)


# ── shards ──────────────────────────────────────────────────────────

def plan_shards(n_episodes: int, shard_episodes: int | None, workers: int) -> list[range] | None:
    """The shards (runs of episode positions), or None for the single in-order writer.

    ``shard_episodes``: None, the single writer (the default: a worker that writes imports LeRobot and
    torch, which a classical conversion's workers otherwise never load); N >= 1, shards of N episodes;
    0, about two shards per worker (so writing a shard overlaps computing the next), and the single
    writer with one worker, where shards would only add the merge.
    """
    if shard_episodes is None:
        return None
    if shard_episodes < 0:
        raise InputError(f"a shard holds at least one episode (0: as many as suit the workers), got "
                         f"{shard_episodes}", key="--shard-episodes")
    if shard_episodes > 0:
        size = shard_episodes
    elif workers <= 1 or n_episodes <= 1:
        return None
    else:
        size = max(1, math.ceil(n_episodes / (2 * workers)))
    return [range(start, min(start + size, n_episodes)) for start in range(0, n_episodes, size)]


@dataclass(frozen=True)
class ShardPlan:
    """One shard's write task: where it writes and which episodes (with their stage keys), in order."""

    index: int
    root: Path  # the shard's LeRobot dataset (created by the task)
    qa_dir: Path | None
    episodes: tuple[tuple[EpisodeSource, dict[str, str]], ...]


@dataclass
class ShardWritten:
    """A finished shard: its episodes' outcomes (shard-local ``dataset_episode``), and what the
    driver checks across shards (rate, frame size) and needs for the metadata (intrinsics)."""

    index: int
    root: Path
    outcomes: list[EpisodeOutcome] = field(default_factory=list)
    fps: int | None = None  # None: no episode kept, no dataset written
    hw: tuple[int, int] | None = None
    intrinsics: Any = None
    source_file: Path | None = None  # of the shard's first kept episode (names the file in a size error)
    finalize_seconds: float = 0.0

    @property
    def kept(self) -> int:
        return sum(o.written is not None for o in self.outcomes)


def write_shard(plan: ShardPlan, write_inputs: dict[str, str], cache: StageCache, repo_id: str,
                config: DatasetConfig, encoder_threads: int | None, fps: int | None,
                *after: StageResult) -> ShardWritten:
    """A dask task: write the shard's kept episodes into a new LeRobot dataset at ``plan.root``.

    ``after`` are the episodes' stage results, only so the task runs after them (the data is read
    from the cache). ``fps`` forces the rate; None takes it as a single writer would, from the
    shard's first kept episode. A task rerun (its worker was lost) starts over from nothing.
    """
    for path in (plan.root, plan.qa_dir):
        if path is not None:
            shutil.rmtree(path, ignore_errors=True)
    out = ShardWritten(index=plan.index, root=plan.root)
    writer: LeRobotWriter | None = None

    def writer_for(ingested: Any, hw: tuple[int, int]) -> LeRobotWriter:
        nonlocal writer
        if writer is not None:
            check_frame_size(writer, hw, ingested.source_file)
            return writer
        longest = max((int(cache.summary(write_inputs["ingested"], keys[write_inputs["ingested"]]).get("frames", 0))
                       for _, keys in plan.episodes), default=0)
        writer = LeRobotWriter(plan.root, repo_id=repo_id, fps=fps or output_fps(config, ingested.stamps_ns),
                               arms=config.arm_names, height=hw[0], width=hw[1], max_episode_frames=longest,
                               encoder_threads=encoder_threads, robot_type=config.robot_type)
        out.fps, out.hw = writer.fps, (writer.height, writer.width)
        out.intrinsics, out.source_file = ingested.intrinsics, ingested.source_file
        return writer

    try:
        for src, keys in plan.episodes:
            out.outcomes.append(write_episode(write_inputs, cache, src, keys, writer_for, plan.qa_dir))
        if writer is not None:
            t0 = time.perf_counter()
            writer.finalize_shard()
            out.finalize_seconds = time.perf_counter() - t0
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    return out


def shard_plans(shards: Sequence[range], sources: Sequence[tuple[EpisodeSource, dict[str, str]]], folder: Path,
                qa: bool) -> list[ShardPlan]:
    """One plan per shard, writing under ``folder`` (the run's staging folder)."""
    return [ShardPlan(index=k, root=folder / f"shard-{k:04d}", qa_dir=folder / f"qa-{k:04d}" if qa else None,
                      episodes=tuple(sources[i] for i in shard)) for k, shard in enumerate(shards)]


def shard_tasks(plans: Sequence[ShardPlan], graphs: Sequence[Any], write_inputs: dict[str, str], cache: StageCache,
                repo_id: str, config: DatasetConfig, encoder_threads: int | None, fps: int | None) -> list[Delayed]:
    """One write task per shard, after every stage task of its episodes (``graphs``: ``EpisodeGraph``)."""
    by_index = {g.source.index: g for g in graphs}
    tasks = []
    for plan in plans:
        after = [node for src, _ in plan.episodes for node in by_index[src.index].tasks]
        tasks.append(dask.delayed(write_shard, pure=False)(plan, write_inputs, cache, repo_id, config, encoder_threads,
                                                          fps, *after, dask_key_name=f"write#{plan.index:04d}"))
    return tasks
