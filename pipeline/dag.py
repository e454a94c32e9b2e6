"""The stage registry and the dask task graph: scan per file, then one chain of stages per episode.

A stage declares its name, the stages it reads (``inputs``), a function, a config fingerprint
(the part of the run's configuration it depends on) and its code (version string + the source of
its modules). Its cache key is the hash of those and of its inputs' keys, so keys are known before
anything runs, a change anywhere upstream changes every key downstream, and a rerun finds finished
work by key. Tasks pass small :class:`StageResult` handles; the data itself lives in the
:class:`~pipeline.cache.StageCache` (memory-mapped ``.npy``), so workers never ship frames through dask.

Stage functions are called as ``fn(ctx, source, *input_values)``: ``ctx`` is the run's
:class:`RunContext`, ``source`` the episode's :class:`EpisodeSource`. They must be module-level
functions (dask pickles them into worker processes).
"""

from __future__ import annotations

import hashlib
import importlib.util
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dask
import numpy as np
from dask.delayed import Delayed

from pipeline.cache import StageCache, digest
from schemas.calibration import Calibration
from schemas.config import DatasetConfig

SCAN = "scan"


@dataclass(frozen=True)
class RunContext:
    """What every stage may read: the parsed inputs and the run's options. Small and picklable."""

    dataset_root: Path
    config: DatasetConfig
    calibration: Calibration
    salvage: bool = False
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EpisodeSource:
    """One episode: its position in the output order, its span in a recording, and the span's key."""

    index: int
    label: str
    file: Path
    span: Any  # schemas.recording.EpisodeSpan (or a fake's span in tests)
    root_key: str


@dataclass(frozen=True)
class StageSpec:
    """A per-episode stage. ``fingerprint(ctx)`` returns the JSON-able config the output depends on."""

    name: str
    inputs: tuple[str, ...]
    fn: Callable[..., Any]
    fingerprint: Callable[[RunContext], Any] | None = None
    version: str = "1"
    code_modules: tuple[str, ...] = ()
    summarize: Callable[[Any], dict[str, Any]] | None = None


@dataclass(frozen=True)
class ScanSpec:
    """The per-file stage that lists a recording's episodes: ``fn(ctx, path) -> list[span]``."""

    fn: Callable[[RunContext, Path], list[Any]]
    fingerprint: Callable[[RunContext], Any] | None = None
    version: str = "1"
    code_modules: tuple[str, ...] = ()
    label: Callable[[Any], str] | None = None  # span -> "<file>#<k>"; default: span.label


@dataclass(frozen=True)
class PipelineSpec:
    """Scan, the per-episode stages in dependency order, and which outputs the writer reads."""

    scan: ScanSpec
    stages: tuple[StageSpec, ...]
    write_inputs: dict[str, str]  # "ingested" / "pose" / "visual" / "verdict" -> stage name

    def stage(self, name: str) -> StageSpec:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [SCAN] + [s.name for s in self.stages]

    def validate(self) -> None:
        seen = {SCAN}
        for s in self.stages:
            if s.name in seen:
                raise ValueError(f"stage {s.name!r} declared twice")
            for dep in s.inputs:
                if dep not in seen:
                    raise ValueError(f"stage {s.name!r} reads {dep!r}, which is not declared before it")
            seen.add(s.name)
        for role, name in self.write_inputs.items():
            if name not in seen:
                raise ValueError(f"the writer's {role!r} comes from unknown stage {name!r}")

    def downstream(self, names: Iterable[str]) -> set[str]:
        """``names`` and every stage that reads them, directly or not."""
        out = set(names)
        if SCAN in out:
            out |= {s.name for s in self.stages}
        changed = True
        while changed:
            changed = False
            for s in self.stages:
                if s.name not in out and any(d in out for d in s.inputs):
                    out.add(s.name)
                    changed = True
        return out


@dataclass(frozen=True)
class StageResult:
    """A finished task: where its output is cached, whether it was already there, how long it took."""

    stage: str
    episode: int  # -1 for scan tasks
    label: str
    key: str
    cached: bool
    seconds: float
    summary: dict[str, Any]

    @property
    def frames(self) -> int:
        return int(self.summary.get("frames", 0))


# ── code versions ───────────────────────────────────────────────────

_code_digests: dict[tuple[str, ...], str] = {}


def code_digest(modules: Sequence[str]) -> str:
    """sha256 over the source files of ``modules`` (a module that cannot be found counts as absent).

    A package counts with every ``.py`` file under its folder (sorted by relative path), so a stage
    that is a package (``stages.ingest``) re-runs when any of its files changes.
    """
    key = tuple(modules)
    if key not in _code_digests:
        h = hashlib.sha256()
        for mod in modules:
            h.update(mod.encode())
            try:
                spec = importlib.util.find_spec(mod)
            except (ImportError, ValueError):
                spec = None
            origin = getattr(spec, "origin", None)
            if not (origin and Path(origin).is_file()):
                continue
            if spec.submodule_search_locations:  # a package: all of its source files
                folder = Path(origin).parent
                for f in sorted(folder.rglob("*.py"), key=lambda f: f.relative_to(folder).as_posix()):
                    h.update(f.relative_to(folder).as_posix().encode())
                    h.update(f.read_bytes())
            else:
                h.update(Path(origin).read_bytes())
        _code_digests[key] = h.hexdigest()
    return _code_digests[key]


def stage_key(spec: StageSpec, ctx: RunContext, source_key: str, input_keys: Sequence[str]) -> str:
    """The cache key of one stage of one episode."""
    fingerprint = spec.fingerprint(ctx) if spec.fingerprint is not None else None
    return digest({"stage": spec.name, "version": spec.version, "code": code_digest(spec.code_modules),
                   "config": fingerprint, "inputs": list(input_keys), "source": source_key})


def scan_key(scan: ScanSpec, ctx: RunContext, path: Path, file_sha256: str) -> str:
    """The cache key of one recording's scan: its path and content, the scan's code and config."""
    fingerprint = scan.fingerprint(ctx) if scan.fingerprint is not None else None
    return digest({"stage": SCAN, "version": scan.version, "code": code_digest(scan.code_modules),
                   "config": fingerprint, "file": str(Path(path).resolve()), "sha256": file_sha256})


# ── tasks (run inside dask workers) ─────────────────────────────────

def default_summary(value: Any) -> dict[str, Any]:
    """Frames in a stage output: the first dimension of its first array field."""
    n = getattr(value, "n_frames", None)
    if n is None:
        for name in ("state", "rgb", "frame_keep", "stamps_ns"):
            arr = getattr(value, name, None)
            if isinstance(arr, np.ndarray) and arr.ndim >= 1:
                n = arr.shape[0]
                break
    return {"frames": int(n or 0)}


def run_scan(scan_fn: Callable[[RunContext, Path], list[Any]], cache: StageCache, ctx: RunContext, path: Path,
             key: str, force: bool) -> StageResult:
    """List one recording's episodes (cached by file content)."""
    if not force and cache.has(SCAN, key):
        return StageResult(SCAN, -1, Path(path).name, key, True, 0.0, cache.summary(SCAN, key))
    t0 = time.perf_counter()
    spans = list(scan_fn(ctx, Path(path)))
    seconds = time.perf_counter() - t0
    summary = {"episodes": len(spans)}
    cache.save(SCAN, key, spans, summary)
    return StageResult(SCAN, -1, Path(path).name, key, False, seconds, summary)


def run_stage(
    stage: str,
    fn: Callable[..., Any],
    summarize: Callable[[Any], dict[str, Any]] | None,
    cache: StageCache,
    ctx: RunContext,
    source: EpisodeSource,
    key: str,
    force: bool,
    *inputs: StageResult,
) -> StageResult:
    """One stage of one episode: reuse the cached output, or load the inputs, call ``fn``, store."""
    if not force and cache.has(stage, key):
        return StageResult(stage, source.index, source.label, key, True, 0.0, cache.summary(stage, key))
    values = [cache.load(r.stage, r.key) for r in inputs]
    t0 = time.perf_counter()
    value = fn(ctx, source, *values)
    seconds = time.perf_counter() - t0
    summary = (summarize or default_summary)(value)
    cache.save(stage, key, value, summary)
    return StageResult(stage, source.index, source.label, key, False, seconds, summary)


# ── graphs ──────────────────────────────────────────────────────────

def build_scan_graph(
    scan: ScanSpec, ctx: RunContext, cache: StageCache, files: Sequence[Path], file_hashes: dict[Path, str],
    force: bool,
) -> list[tuple[str, Delayed]]:
    """One task per recording, with its cache key (results are matched to files by key)."""
    out = []
    for k, path in enumerate(files):
        key = scan_key(scan, ctx, path, file_hashes[path])
        out.append((key, dask.delayed(run_scan, pure=False)(scan.fn, cache, ctx, path, key, force,
                                                           dask_key_name=f"{SCAN}#{k:04d}")))
    return out


def episode_sources(scan: ScanSpec, cache: StageCache, results: Sequence[StageResult], files: Sequence[Path]
                    ) -> list[EpisodeSource]:
    """The episodes of all recordings, in file-name order then span order (the output order)."""
    sources: list[EpisodeSource] = []
    for path, res in zip(files, results, strict=True):
        for k, span in enumerate(cache.load(SCAN, res.key)):
            label = scan.label(span) if scan.label is not None else str(getattr(span, "label", f"{path.name}#{k}"))
            root = digest({"scan": res.key, "episode": k})
            sources.append(EpisodeSource(index=len(sources), label=label, file=Path(path), span=span, root_key=root))
    return sources


@dataclass
class EpisodeGraph:
    """The delayed tasks of one episode, by stage name (dependency order)."""

    source: EpisodeSource
    nodes: dict[str, Delayed]
    keys: dict[str, str]

    @property
    def tasks(self) -> list[Delayed]:
        return list(self.nodes.values())


def build_episode_graphs(
    spec: PipelineSpec, ctx: RunContext, cache: StageCache, sources: Sequence[EpisodeSource],
    force: Iterable[str] = (),
) -> list[EpisodeGraph]:
    """One task chain per episode; stages in ``force`` (and, by key, nothing else) are recomputed."""
    spec.validate()
    forced = set(force)
    graphs = []
    for src in sources:
        nodes: dict[str, Delayed] = {}
        keys: dict[str, str] = {}
        for stage in spec.stages:
            key = stage_key(stage, ctx, src.root_key, [keys[d] for d in stage.inputs])
            keys[stage.name] = key
            nodes[stage.name] = dask.delayed(run_stage, pure=False)(
                stage.name, stage.fn, stage.summarize, cache, ctx, src, key, stage.name in forced,
                *[nodes[d] for d in stage.inputs], dask_key_name=f"{stage.name}#{src.index:04d}",
            )
        graphs.append(EpisodeGraph(source=src, nodes=nodes, keys=keys))
    return graphs
