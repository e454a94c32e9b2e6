"""``adapt``: one dataset folder -> one LeRobot dataset, through the cached stage DAG.

Order of work: validate inputs and OUT, hash the input files, scan recordings (tasks), build one
task chain per episode, run them on the executor and write each finished episode as soon as all
episodes before it are written (the writer is sequential: LeRobot appends), then finalize, write
the run report and rename the dataset into place.

Atomicity: everything is written into a staging directory next to OUT (same filesystem, so the
final rename is atomic); on any failure the staging directory is removed and OUT is untouched.
With ``overwrite`` an existing OUT is swapped out only after the new dataset is complete.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from pipeline.cache import StageCache, _json_default
from pipeline.dag import (
    SCAN,
    EpisodeGraph,
    PipelineSpec,
    RunContext,
    StageResult,
    build_episode_graphs,
    build_scan_graph,
    code_digest,
    episode_sources,
)
from pipeline.executor import Executor, make_executor
from pipeline.report import EpisodeRecord, RunReport, uncertain_summary
from schemas.calibration import load_calibration
from schemas.config import DatasetConfig, DatasetPaths, load_dataset_config
from schemas.errors import InputError
from stages.write import MIN_EPISODE_FRAMES, LeRobotWriter, airexo_metadata, episode_to_write

DEFAULT_CACHE_NAME = ".airexo-cache"
PROJECT = "airexo-adapt"


@dataclass
class AdaptOptions:
    """The ``adapt`` command's options (see ``pipeline.cli``)."""

    workers: int | None = None  # None: one per core; 0: synchronous
    scheduler: str | None = None
    overwrite: bool = False
    salvage: bool = False
    repo_id: str | None = None
    stages: tuple[str, ...] = ()  # force these (and everything downstream)
    from_stage: str | None = None
    cache_dir: Path | None = None
    use_cache: bool = True
    visual: str = "passthrough"
    encoder_threads: int | None = None
    quiet: bool = False
    calibration: Path | None = None  # e.g. `make calibrate`'s result; default DATASET/calibration.yaml
    visual_options: tuple[str, ...] = ()  # KEY=VALUE overrides of the dataset.yaml `visual:` section
    qa: bool = True  # per kept episode: qa/episode_<k>.mp4 (input | masks | adapted) and a contact sheet


# ── inputs and output checks ────────────────────────────────────────

def check_output(out: Path, dataset: Path, overwrite: bool) -> None:
    """Refuse an OUT that exists (without ``overwrite``), that is not ours to replace, or that holds the inputs."""
    if out == dataset or dataset.is_relative_to(out):
        raise InputError("the output would replace or contain the input dataset", file=out)
    if not out.exists() and not out.is_symlink():
        return
    if not overwrite:
        raise InputError("output already exists; pass --overwrite to replace it", file=out)
    if not out.is_dir() or out.is_symlink():
        raise InputError("output exists and is not a directory; refusing to replace it", file=out)
    if any(out.iterdir()) and not (out / "meta" / "info.json").is_file():
        raise InputError("output exists and is not a LeRobot dataset; refusing to replace it", file=out)


def input_files(paths: DatasetPaths, calibration_yaml: Path) -> list[Path]:
    """Every file the conversion reads: the two YAMLs, the recordings, the reference if any."""
    files = [paths.dataset_yaml, calibration_yaml, *paths.recordings()]
    if paths.reference_mcap is not None:
        files.append(paths.reference_mcap)
    return files


def project_version() -> str:
    """Package version, plus the git commit when running from a checkout (read-only git call)."""
    try:
        version = importlib.metadata.version(PROJECT)
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    repo = Path(__file__).resolve().parents[1]
    if (repo / ".git").exists():
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True, timeout=5, check=True).stdout.strip()
            dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            if commit:
                version += f"+g{commit}" + (".dirty" if dirty else "")
    return version


def visual_config(config: DatasetConfig, overrides: Sequence[str], root: Path | None = None) -> dict[str, Any]:
    """The visual adaptor's options: dataset.yaml's ``visual:`` mapping, then ``KEY=VALUE`` overrides.

    Dotted keys reach nested options (``masks.exo_dilate_px=4``); values parse as YAML scalars
    (``refine=mask-only``, ``depth.denoise=true``). Checked here, so a typo fails before any work.
    Weight paths (``controlnet.base_model``, ``controlnet.controlnet``) in dataset.yaml are relative to
    its folder ``root``, those given on the command line to the working directory; with
    ``refine: controlnet`` both must exist.
    """
    import yaml

    from stages.refine import ControlNetConfig
    from stages.visual import VisualConfig

    weight_keys = ControlNetConfig.WEIGHT_KEYS
    merged: dict[str, Any] = copy.deepcopy(dict(config.extra.get("visual") or {}))
    cn = merged.get("controlnet")
    if isinstance(cn, dict) and root is not None:
        for k in weight_keys:
            if cn.get(k):
                cn[k] = str((root / str(cn[k])).expanduser().absolute())
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise InputError(f"expected KEY=VALUE, got {item!r}", key="--visual-set")
        value = yaml.safe_load(raw)
        *parents, leaf = key.split(".")
        if parents == ["controlnet"] and leaf in weight_keys and value:
            value = str(Path(str(value)).expanduser().absolute())
        node = merged
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    vcfg = VisualConfig.from_dict(merged)
    if vcfg.refine == "controlnet":
        vcfg.controlnet.check_weights()  # before any work, not in the first worker that needs them
    return vcfg.to_dict()


def jsonable(obj: Any) -> Any:
    """A config object as plain JSON (numpy, paths, dataclasses unfolded)."""
    return json.loads(json.dumps(obj, default=_json_default))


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


# ── the sequential writer side ──────────────────────────────────────

class EpisodeSink:
    """Collects finished tasks; writes episodes in order as soon as each one and all before it are done."""

    def __init__(self, spec: PipelineSpec, graphs: Sequence[EpisodeGraph], cache: StageCache, report: RunReport,
                 root: Path, repo_id: str, config: DatasetConfig, encoder_threads: int | None,
                 log: IO[str] | None, qa_dir: Path | None = None) -> None:
        self.spec, self.graphs, self.cache, self.report = spec, graphs, cache, report
        self.root, self.repo_id, self.config = root, repo_id, config
        self.encoder_threads = encoder_threads
        self.log = log
        self.qa_dir = qa_dir
        self.done: dict[int, dict[str, StageResult]] = {g.source.index: {} for g in graphs}
        self.n_stages = len(spec.stages)
        self.next = 0
        self.writer: LeRobotWriter | None = None
        self.intrinsics: Any = None

    def _print(self, text: str) -> None:
        if self.log is not None:
            print(text, file=self.log, flush=True)

    def on_result(self, res: StageResult) -> None:
        timing = self.report.stage(res.stage)
        if res.cached:
            timing.cached += 1
        else:
            timing.computed += 1
            timing.seconds += res.seconds
            timing.frames += res.frames
        n = len(self.graphs)
        what = "cached" if res.cached else f"{res.seconds:.2f} s"
        self._print(f"[{res.stage:<15} {res.episode + 1:>3}/{n}] {res.label}: {res.frames} frames, {what}")
        self.done[res.episode][res.stage] = res
        while self.next < n and len(self.done[self.next]) == self.n_stages:
            self._write(self.graphs[self.next])
            self.done[self.next] = {}  # drop the handles; the data stays in the cache
            self.next += 1

    def _value(self, graph: EpisodeGraph, role: str) -> Any:
        stage = self.spec.write_inputs.get(role)
        return None if stage is None else self.cache.load(stage, graph.keys[stage])

    def _write(self, graph: EpisodeGraph) -> None:
        src = graph.source
        ingested = self._value(graph, "ingested")
        verdict = self._value(graph, "verdict")
        rec = EpisodeRecord(index=src.index, label=src.label, frames_in=int(ingested.frames_in),
                            frames_ingested=int(ingested.n_frames),
                            drops={k: int(v) for k, v in ingested.drops.items()})
        self.report.episodes.append(rec)
        if verdict is not None and not verdict.keep:
            rec.reasons = list(verdict.reasons)
            self._print(f"[{'write':<15} {src.index + 1:>3}/{len(self.graphs)}] {src.label}: rejected "
                        f"({'; '.join(rec.reasons)})")
            return
        visual = self._value(graph, "visual")
        ep = episode_to_write(ingested, self._value(graph, "pose"), visual, verdict)
        if ep.n_frames < MIN_EPISODE_FRAMES:
            rec.reasons = [f"{ep.n_frames} frame(s) left after sampling; a LeRobot episode needs "
                           f"{MIN_EPISODE_FRAMES}"]
            self._print(f"[{'write':<15} {src.index + 1:>3}/{len(self.graphs)}] {src.label}: rejected "
                        f"({rec.reasons[0]})")
            return
        if self.writer is None:
            self._open(ingested, ep.rgb.shape[1:3])
        elif ep.rgb.shape[1:3] != (self.writer.height, self.writer.width):
            raise InputError(f"frames are {ep.rgb.shape[2]}x{ep.rgb.shape[1]} (WxH) but earlier episodes are "
                             f"{self.writer.width}x{self.writer.height}", file=ingested.source_file)
        assert self.writer is not None
        written = self.writer.add_episode(ep)
        rec.kept, rec.frames_out, rec.dataset_episode = True, written.frames, written.episode_index
        self.report.depth_px_beyond_range += written.depth_px_beyond_range
        timing = self.report.stage("write")
        timing.computed += 1
        timing.seconds += written.seconds
        timing.frames += written.frames
        self._print(f"[{'write':<15} {src.index + 1:>3}/{len(self.graphs)}] {src.label}: {written.frames} frames, "
                    f"{written.seconds:.2f} s -> episode {written.episode_index}")
        if visual is not None and visual.robot_mask is not None and len(visual.robot_mask) == ingested.n_frames:
            # how much the pasted robot changes between written frames (a learned refiner's flicker shows here)
            from fidelity.metrics import temporal_flicker

            kept = np.flatnonzero(verdict.frame_keep) if verdict is not None else None
            rec.robot_flicker = round(temporal_flicker(visual.rgb, visual.robot_mask, kept), 3)
        if visual is not None:
            rec.camera_model = getattr(visual, "camera_model", None)
        uncertain = getattr(visual, "uncertain_mask", None)
        if uncertain is not None and len(uncertain) == ingested.n_frames:
            rec.uncertain = uncertain_summary(uncertain)
        if self.qa_dir is not None and visual is not None and visual.human_mask is not None:
            self._write_qa(written.episode_index, ingested, visual)

    def _write_qa(self, episode_index: int, ingested: Any, visual: Any) -> None:
        """The episode's QA video and contact sheet (every ingested frame, before keyframe sampling)."""
        from fidelity.qa import EpisodeQA

        qa = EpisodeQA(self.qa_dir, f"episode_{episode_index:03d}", fps=self.report.fps or 10,
                       n_frames=visual.rgb.shape[0])
        uncertain = visual.uncertain_mask
        if uncertain is not None and len(uncertain) != visual.rgb.shape[0]:
            uncertain = None
        for i in range(visual.rgb.shape[0]):
            robot = None if visual.robot_mask is None else visual.robot_mask[i]
            qa.add(i, ingested.rgb[i], visual.rgb[i], visual.human_mask[i], robot, visual.depth_mm[i],
                   None if uncertain is None else uncertain[i])
        video, sheet = qa.close()
        self.report.qa.append({"episode": episode_index, "video": str(video.relative_to(self.qa_dir.parent)),
                               "sheet": str(sheet.relative_to(self.qa_dir.parent))})

    def _open(self, ingested: Any, hw: tuple[int, int]) -> None:
        fps = output_fps(self.config, ingested.stamps_ns)
        self.report.fps = fps
        self.intrinsics = ingested.intrinsics
        # Longest episode of the run, from ingest (the queue must hold a whole episode).
        longest = max((int(self.cache.summary("ingest", g.keys["ingest"]).get("frames", 0))
                       for g in self.graphs if "ingest" in g.keys), default=0)
        self.writer = LeRobotWriter(self.root, repo_id=self.repo_id, fps=fps, arms=self.config.arm_names,
                                    height=hw[0], width=hw[1], max_episode_frames=longest,
                                    encoder_threads=self.encoder_threads, robot_type=self.config.robot_type)

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()


# ── adapt ───────────────────────────────────────────────────────────

def resolve_forced(spec: PipelineSpec, stages: Sequence[str], from_stage: str | None) -> set[str]:
    """Stage names to recompute: the named ones and everything downstream of them."""
    names = list(stages) + ([from_stage] if from_stage else [])
    for name in names:
        if name not in spec.names:
            raise InputError(f"unknown stage {name!r}; the stages are {', '.join(spec.names)}", key="--stages")
    return spec.downstream(names) if names else set()


def adapt(dataset: str | Path, out: str | Path, options: AdaptOptions | None = None,
          spec: PipelineSpec | None = None, log: IO[str] | None = sys.stderr,
          executor: Executor | None = None) -> RunReport:
    """Convert the dataset folder ``dataset`` into a LeRobot dataset at ``out``; returns the run report.

    ``spec`` replaces the production DAG (tests, the benchmark's floor); ``executor`` an already
    started executor (left open), else one is made from ``options`` and closed at the end.
    """
    from pipeline.registry import default_pipeline

    opts = options or AdaptOptions()
    t_start = time.perf_counter()
    _quiet_libraries()
    dataset = Path(dataset).absolute()
    out = Path(out).absolute()
    if not dataset.is_dir():
        raise InputError("dataset folder not found", file=dataset)
    check_output(out, dataset, opts.overwrite)
    paths = DatasetPaths(dataset)
    config = load_dataset_config(paths.dataset_yaml)
    calibration_yaml = Path(opts.calibration).absolute() if opts.calibration else paths.calibration_yaml
    calibration = load_calibration(calibration_yaml)
    files = input_files(paths, calibration_yaml)
    recordings = paths.recordings()
    spec = spec or default_pipeline(opts.visual)
    forced = resolve_forced(spec, opts.stages, opts.from_stage)
    repo_id = opts.repo_id or f"local/{out.name}"

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    sink: EpisodeSink | None = None
    try:
        cache_dir = (opts.cache_dir or out.parent / DEFAULT_CACHE_NAME) if opts.use_cache else staging / "cache"
        cache = StageCache(cache_dir)
        hashes = {f: cache.file_sha256(f) for f in files}
        ctx = RunContext(dataset_root=dataset, config=config, calibration=calibration, salvage=opts.salvage,
                         options={"visual": opts.visual,
                                  "visual_config": visual_config(config, opts.visual_options, dataset),
                                  "reference_sha256": hashes.get(paths.reference_mcap) if paths.reference_mcap
                                  else None})
        report = RunReport(output=str(out), repo_id=repo_id, cache_dir=str(cache_dir) if opts.use_cache else None)
        own = executor is None
        ex = executor if executor is not None else make_executor(opts.workers, opts.scheduler)
        try:
            report.executor = ex.description
            _print(log, f"adapting {dataset} -> {out} ({ex.description})", opts.quiet)
            scan_results: dict[str, StageResult] = {}

            def on_scan(res: StageResult) -> None:
                scan_results[res.key] = res
                timing = report.stage(SCAN)
                timing.cached += res.cached
                timing.computed += not res.cached
                timing.seconds += res.seconds
                _print(log, f"[{SCAN:<15}] {res.label}: {res.summary.get('episodes', '?')} episode(s)"
                       + (", cached" if res.cached else f", {res.seconds:.2f} s"), opts.quiet)

            scan_tasks = build_scan_graph(spec.scan, ctx, cache, recordings, hashes, SCAN in forced)
            ex.run([[task for _, task in scan_tasks]], on_scan)
            ordered = [scan_results[key] for key, _ in scan_tasks]
            sources = episode_sources(spec.scan, cache, ordered, recordings)
            if not sources:
                raise InputError("the recordings hold no episodes", file=paths.recordings_dir)
            graphs = build_episode_graphs(spec, ctx, cache, sources, forced)
            root = staging / "dataset"
            sink = EpisodeSink(spec, graphs, cache, report, root, repo_id, config, opts.encoder_threads,
                               None if opts.quiet else log, qa_dir=root / "qa" if opts.qa else None)
            ex.run([g.tasks for g in graphs], sink.on_result)
        finally:
            if own:
                ex.close()
        if sink.writer is None:
            reasons = "; ".join(f"{e.label}: {', '.join(e.reasons)}" for e in report.rejected)
            raise InputError(f"no episode was kept ({reasons})")
        provenance = {
            "inputs": {(str(f.relative_to(dataset)) if f.is_relative_to(dataset) else str(f)): hashes[f]
                       for f in files},
            "config": {"dataset": jsonable(config), "calibration": calibration.to_dict(),
                       "options": {"salvage": opts.salvage, "visual": opts.visual},
                       "stages": {s.name: code_digest(s.code_modules) for s in spec.stages}},
            "project_version": project_version(),
        }
        meta = airexo_metadata(sink.intrinsics, calibration, config.arm_names, provenance)
        t_fin = time.perf_counter()
        sink.writer.finalize(meta)
        report.stage("write").seconds += time.perf_counter() - t_fin
        report.wall_s = time.perf_counter() - t_start
        report.write(root)
        _swap_into_place(root, out, staging, opts.overwrite)
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    report.wall_s = time.perf_counter() - t_start
    if not opts.quiet:
        for line in report.summary_lines():
            _print(log, line, False)
    return report


def _swap_into_place(root: Path, out: Path, staging: Path, overwrite: bool) -> None:
    """Rename the finished dataset to OUT; an old OUT (``--overwrite``) is moved aside first, then deleted."""
    if out.exists() or out.is_symlink():
        if not overwrite:  # appeared while we were converting
            raise InputError("output appeared during the run; pass --overwrite to replace it", file=out)
        os.replace(out, staging / "previous")
    os.replace(root, out)


def _quiet_libraries() -> None:
    """No per-episode progress bars from ``datasets`` (LeRobot maps every saved episode)."""
    with contextlib.suppress(Exception):
        import datasets

        datasets.disable_progress_bars()


def _print(log: IO[str] | None, text: str, quiet: bool) -> None:
    if log is not None and not quiet:
        print(text, file=log, flush=True)
