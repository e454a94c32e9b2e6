"""``adapt``: one dataset folder -> one LeRobot dataset, through the cached stage DAG.

Order of work: validate inputs and OUT, hash the input files, check that every dask worker sees the
dataset and the stage cache (:func:`_preflight`), scan recordings (tasks), build one
task chain per episode, run them on the executor and write each finished episode as soon as all
episodes before it are written (the writer is sequential: LeRobot appends), then finalize, write
the run report and rename the dataset into place.

Atomicity: everything is written into a staging directory next to OUT (same filesystem, so the
final rename is atomic); on any failure the staging directory is removed and OUT is untouched.
With ``overwrite`` an existing OUT is swapped out only after the new dataset is complete.

Reliability (issue 16): the input folder is never written (an OUT or cache inside it is refused);
everything that dataset.yaml and calibration.yaml can tell together is checked before any work; a
run holds ``.<OUT name>.lock`` beside OUT (``fcntl.flock``: the kernel drops it when the process
dies, so a killed run never leaves it stuck) and a second run into the same OUT is refused at
once; holding it, a run removes the staging folders (``.<OUT name>.partial-*``) and cache
temporaries that killed runs left behind.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import json
import os
import re
import shutil
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from pipeline.cache import StageCache, _json_default, pid_alive
from pipeline.dag import (
    SCAN,
    EpisodeGraph,
    EpisodeSource,
    PipelineSpec,
    RunContext,
    StageResult,
    build_episode_graphs,
    build_scan_graph,
    code_digest,
    episode_sources,
)
from pipeline.executor import Executor, PathCheck, make_executor, peak_rss_mb
from pipeline.progress import WRITE, ProgressDisplay
from pipeline.registry import FRAMES_DIR_OPTION
from pipeline.report import RunReport
from pipeline.shards import (
    EpisodeOutcome,
    ShardPlan,
    ShardWritten,
    check_frame_size,
    output_fps,
    plan_shards,
    shard_plans,
    shard_tasks,
    write_episode,
    write_shard,
)
from pipeline.version import project_version
from schemas.calibration import load_calibration
from schemas.config import DatasetConfig, DatasetPaths, load_dataset_config
from schemas.errors import InputError
from stages.write import LeRobotWriter, airexo_metadata, merge_shards

DEFAULT_CACHE_NAME = ".airexo-cache"
OWNER_FILE = "owner.json"
"""In a staging folder: the pid (and its start time) of the run writing it."""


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
    cache_max_gb: float | None = None  # stage cache limit, enforced at the end of a run (None: 50 GB; inf: none)
    visual: str = "passthrough"
    encoder_threads: int | None = None
    quiet: bool = False
    calibration: Path | None = None  # e.g. `make calibrate`'s result; default DATASET/calibration.yaml
    visual_options: tuple[str, ...] = ()  # KEY=VALUE overrides of the dataset.yaml `visual:` section
    qa: bool = True  # per kept episode: qa/episode_<k>.mp4 (input | masks | adapted) and a contact sheet
    # Sharded writing: episodes per shard dataset (each written by a worker, merged by LeRobot's
    # aggregation); 0: about two shards per worker; None: the single in-order writer in this process.
    # The output is the same either way (see pipeline.shards.plan_shards for why None is the default).
    shard_episodes: int | None = None


# ── inputs and output checks ────────────────────────────────────────

def check_output(out: Path, dataset: Path, overwrite: bool) -> None:
    """Refuse an OUT that exists (without ``overwrite``), that is not ours to replace, or that holds the inputs."""
    if out == dataset or dataset.is_relative_to(out) or dataset.resolve().is_relative_to(out.resolve()):
        raise InputError("the output would replace or contain the input dataset", file=out)
    if not out.exists() and not out.is_symlink():
        return
    if not overwrite:
        raise InputError("output already exists; pass --overwrite to replace it", file=out)
    if not out.is_dir() or out.is_symlink():
        raise InputError("output exists and is not a directory; refusing to replace it", file=out)
    if any(out.iterdir()) and not (out / "meta" / "info.json").is_file():
        raise InputError("output exists and is not a LeRobot dataset; refusing to replace it", file=out)


def check_not_inside_inputs(path: Path, what: str, dataset: Path, files: Sequence[Path]) -> None:
    """Refuse ``path`` (OUT or the cache) inside the dataset folder, its recordings folder, or an input file.

    Compared both as given and with symlinks resolved, so a link cannot smuggle a write into the inputs
    (a ``recordings/`` that links to another disk is an input folder too).
    """
    inside = {dataset, dataset.resolve(), (dataset / "recordings").resolve()}
    for f in files:
        inside |= {f, f.resolve()}
    for p in (path, path.resolve()):
        for root in inside:
            if p == root or p.is_relative_to(root):
                raise InputError(f"{what} lies inside the input dataset ({root}); inputs are never written, "
                                 f"choose a folder outside {dataset}", file=path)


def input_files(paths: DatasetPaths, calibration_yaml: Path) -> list[Path]:
    """Every file the conversion reads: the two YAMLs, the recordings, the reference if any."""
    files = [paths.dataset_yaml, calibration_yaml, *paths.recordings()]
    if paths.reference_mcap is not None:
        files.append(paths.reference_mcap)
    return files


def check_config_together(config: DatasetConfig, calibration: Any, dataset_yaml: Path, calibration_yaml: Path) -> None:
    """Everything dataset.yaml and calibration.yaml can tell together, before any work; names the file.

    Every arm of dataset.yaml has a calibration; both URDFs exist with all their meshes; every arm's
    joints are movable joints of both URDFs and its ``tcp_link`` a link of the robot's.
    """
    from kinematics.descriptions import resolve_urdf
    from kinematics.urdf import load_urdf
    from schemas.validate import nearest

    for arm in config.arm_names:
        if arm not in calibration.arms:
            raise InputError(f"no calibration for arm {arm!r}, which {dataset_yaml.name} lists under robot.arms",
                             file=calibration_yaml, key=f"arms.{arm}")
    models = {}
    for section, spec in (("robot", config.robot_urdf), ("exoskeleton", config.exoskeleton_urdf)):
        try:
            path = resolve_urdf(spec)  # also: every mesh file exists (error names link and path)
        except InputError as exc:
            raise InputError(str(exc), file=dataset_yaml, key=f"{section}.urdf") from None
        models[section] = (path, load_urdf(path))
    for arm, arm_spec in config.arms.items():
        for section, (path, model) in models.items():
            for k, joint in enumerate(arm_spec.joints):
                j = model.joints.get(joint)
                if j is None or not j.movable:
                    hint = nearest(joint, [n for n, jj in model.joints.items() if jj.movable])
                    raise InputError(f"{section} URDF {path} has no movable joint {joint!r}"
                                     + (f"; did you mean {hint!r}?" if hint else ""), file=dataset_yaml,
                                     key=f"robot.arms.{arm}.joints[{k}]")
        path, model = models["robot"]
        if arm_spec.tcp_link not in model.links:
            hint = nearest(arm_spec.tcp_link, model.links)
            raise InputError(f"robot URDF {path} has no link {arm_spec.tcp_link!r}"
                             + (f"; did you mean {hint!r}?" if hint else ""), file=dataset_yaml,
                             key=f"robot.arms.{arm}.tcp_link")


# ── one run per OUT: the lock, and what killed runs left behind ─────

def _process_start(pid: int) -> str | None:
    """The start time of ``pid`` (Linux ``/proc``), to tell a live owner from a reused pid."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _owner_record() -> dict[str, Any]:
    import socket

    return {"pid": os.getpid(), "start": _process_start(os.getpid()), "host": socket.gethostname()}


def _owner_alive(record: dict[str, Any]) -> bool:
    import socket

    if record.get("host") != socket.gethostname():
        return True  # cannot tell from here
    pid = int(record.get("pid", -1))
    if pid <= 0 or not pid_alive(pid):
        return False
    start = _process_start(pid)
    return start is None or record.get("start") in (None, start)


class OutputLock:
    """``.<OUT name>.lock`` beside OUT, held with ``fcntl.flock`` for the whole run.

    ``flock`` is released by the kernel when its holder dies (``kill -9`` included), so the lock never
    stays stuck; the file itself is removed on release. A second run finds it held and is refused
    at once, naming the holder's pid.
    """

    def __init__(self, out: Path) -> None:
        self.path = out.parent / f".{out.name}.lock"
        self.fd: int | None = None

    def acquire(self) -> None:
        """Take the lock, or raise InputError if another live run holds it."""
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
                os.close(fd)
                pid = json.loads(holder).get("pid", "?") if holder.startswith("{") else "?"
                raise InputError(f"another run (pid {pid}) is writing this output; wait for it to finish or "
                                 f"choose another OUT", file=self.path.parent / self.path.name[1:-5]) from None
            # The holder before us may have removed the file after we opened it: lock the file that is there.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(_owner_record()).encode(), 0)
        self.fd = fd

    def release(self) -> None:
        """Remove the lock file (while still holding it), then unlock."""
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def staging_pattern(out: Path) -> re.Pattern[str]:
    """Names of OUT's staging folders (``.<name>.partial-<8 hex>``)."""
    return re.compile(rf"^\.{re.escape(out.name)}\.partial-[0-9a-f]{{8}}$")


def remove_stale_staging(out: Path) -> list[Path]:
    """Remove the staging folders of OUT whose run is dead. Call with OUT's lock held.

    Holding the lock already proves their owners gone (a run creates its staging folder only while
    holding it); the owner file is checked too, so a folder of a live run is never touched.
    """
    pattern = staging_pattern(out)
    removed = []
    for p in out.parent.iterdir():
        if not pattern.match(p.name) or not p.is_dir() or p.is_symlink():
            continue
        try:
            record = json.loads((p / OWNER_FILE).read_text())
        except (OSError, ValueError):
            record = {}
        if record and _owner_alive(record) and int(record.get("pid", -1)) != os.getpid():
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def _environment(exc: OSError, what: str, path: Path) -> InputError:
    """An OSError of the filesystem (read-only, full, permission) as a one-line InputError."""
    reason = exc.strerror or str(exc)
    if isinstance(exc, (FileExistsError, NotADirectoryError)):
        reason = "a file is in the way (not a folder)"
    return InputError(f"cannot {what}: {reason}", file=exc.filename or path)


_ANNOTATION_TYPES: dict[str, tuple[type, ...]] = {
    "bool": (bool,), "int": (int,), "float": (int, float), "str": (str,), "tuple": (list, tuple),
    "list": (list, tuple), "dict": (dict,), "Mapping": (dict,),
}
_TYPE_WORDS = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
               tuple: "a list", dict: "a mapping"}


def check_option_types(cls: type, data: Any, *, file: Path | None, prefix: str) -> None:
    """Check a YAML/CLI mapping against an options dataclass: known keys (nearest one named), and each
    value of the type its field is annotated with (nested option dataclasses recursively).

    Fields whose annotation names no plain type (``Literal``, ``Any``, a class) are left to the class.
    """
    import dataclasses
    import typing

    from schemas.validate import check_keys, describe

    if not isinstance(data, dict):
        raise InputError(f"expected a mapping, got {describe(data)}", file=file, key=prefix.rstrip(".") or None)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    check_keys(data, fields, file=file, prefix=prefix)
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve: check the keys only, below by name
        hints = {}
    for name, value in data.items():
        key = f"{prefix}{name}"
        hint = hints.get(name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            check_option_types(hint, value, file=file, prefix=f"{key}.")
            continue
        words = set(re.findall(r"[A-Za-z_]+", str(fields[name].type)))
        if words & {"Literal", "Any", "Callable"}:
            continue
        allowed = tuple(t for w in words for t in _ANNOTATION_TYPES.get(w, ()))
        if not allowed:
            continue
        if value is None and "None" in words:
            continue
        bad = not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed)
        if bad:
            wanted = " or ".join(sorted({_TYPE_WORDS[t] for t in allowed if t is not int or float not in allowed}))
            # YAML reads unquoted on/off/yes/no as booleans: say how to write the string
            hint = " (quote it, e.g. 'on')" if isinstance(value, bool) and str in allowed else ""
            raise InputError(f"expected {wanted}, got {describe(value)}{hint}", file=file, key=key)


def visual_config(config: DatasetConfig, overrides: Sequence[str], root: Path | None = None) -> dict[str, Any]:
    """The visual adaptor's options: dataset.yaml's ``visual:`` mapping, then ``KEY=VALUE`` overrides.

    Dotted keys reach nested options (``masks.exo_dilate_px=4``); values parse as YAML scalars
    (``refine=mask-only``, ``depth.denoise=true``). Checked here (keys, with the nearest known one, and
    value types), so a typo fails before any work. Weight paths (``controlnet.base_model``,
    ``controlnet.controlnet``) in dataset.yaml are relative to its folder ``root``, those given on the
    command line to the working directory; with ``refine: controlnet`` both must exist.
    """
    import yaml

    from stages.refine import ControlNetConfig
    from stages.visual import VisualConfig

    weight_keys = ControlNetConfig.WEIGHT_KEYS
    dataset_yaml = root / "dataset.yaml" if root is not None else None
    section = config.extra.get("visual") or {}
    check_option_types(VisualConfig, section, file=dataset_yaml, prefix="visual.")
    merged: dict[str, Any] = copy.deepcopy(dict(section))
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
        one: dict[str, Any] = {leaf: value}
        for part in reversed(parents):
            one = {part: one}
        check_option_types(VisualConfig, one, file=None, prefix="--visual-set ")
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


# ── the writer side: in order in this process, or shards written by the workers ──

class EpisodeSink:
    """Collects finished tasks and accounts for every episode at the writer, in episode order.

    Without shards it writes each episode as soon as it and all before it are done (one writer,
    LeRobot appends). With shards (``plans``) the workers write; each finished shard
    (:class:`~pipeline.shards.ShardWritten`) is accounted for once all shards before it are, its
    episodes renumbered to their place in the merged dataset and its QA files renamed to match.
    """

    def __init__(self, spec: PipelineSpec, graphs: Sequence[EpisodeGraph], cache: StageCache, report: RunReport,
                 root: Path, repo_id: str, config: DatasetConfig, encoder_threads: int | None,
                 log: IO[str] | None, qa_dir: Path | None = None, display: ProgressDisplay | None = None,
                 plans: Sequence[ShardPlan] | None = None) -> None:
        self.spec, self.graphs, self.cache, self.report = spec, graphs, cache, report
        self.root, self.repo_id, self.config = root, repo_id, config
        self.encoder_threads = encoder_threads
        # stage lines (and, on a terminal, the progress bar) go through the display
        self.display = display or ProgressDisplay(log, [s.name for s in spec.stages] + [WRITE], bar=False)
        self.qa_dir = qa_dir
        self.done: dict[int, dict[str, StageResult]] = {g.source.index: {} for g in graphs}
        self.n_stages = len(spec.stages)
        self.next = 0
        self.writer: LeRobotWriter | None = None
        self.intrinsics: Any = None
        self.kept = 0  # episodes written so far (in order)
        self.plans = list(plans) if plans is not None else None
        self.shards: dict[int, ShardWritten] = {}
        self.written_shards: list[ShardWritten] = []  # accounted for, in order, with episodes
        self.fps: int | None = None
        self.hw: tuple[int, int] | None = None

    def _print(self, text: str) -> None:
        self.display.line(text)

    def _written(self, src: Any, frames: int, seconds: float) -> None:
        """The writer's share of the progress: one episode written (or rejected: 0 s)."""
        self.display.observe(StageResult(WRITE, src.index, src.label, "", False, seconds, {"frames": frames}))

    def on_result(self, res: StageResult | ShardWritten) -> None:
        if isinstance(res, ShardWritten):
            self._shard_done(res)
            return
        self.display.observe(res)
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
        if self.plans is not None:
            return  # the shard's write task writes it
        self.done[res.episode][res.stage] = res
        while self.next < n and len(self.done[self.next]) == self.n_stages:
            self._write(self.graphs[self.next])
            self.done[self.next] = {}  # drop the handles; the data stays in the cache
            self.next += 1

    def _write(self, graph: EpisodeGraph) -> None:
        outcome = write_episode(self.spec.write_inputs, self.cache, graph.source, graph.keys, self._writer_for,
                                self.qa_dir)
        self._account(graph.source, outcome)

    def _account(self, src: EpisodeSource, outcome: EpisodeOutcome) -> None:
        """One episode at the writer: its report record, the write timing, its progress line, its QA."""
        rec = outcome.record
        self.report.episodes.append(rec)
        n = len(self.graphs)
        written = outcome.written
        if written is None:
            self._print(f"[{'write':<15} {src.index + 1:>3}/{n}] {src.label}: rejected ({'; '.join(rec.reasons)})")
            self._written(src, 0, 0.0)
            return
        self.kept += 1
        self.report.depth_px_beyond_range += written.depth_px_beyond_range
        timing = self.report.stage("write")
        timing.computed += 1
        timing.seconds += written.seconds
        timing.frames += written.frames
        self._print(f"[{'write':<15} {src.index + 1:>3}/{n}] {src.label}: {written.frames} frames, "
                    f"{written.seconds:.2f} s -> episode {rec.dataset_episode}")
        self._written(src, written.frames, written.seconds)
        if outcome.qa is not None and self.qa_dir is not None:
            video, sheet = outcome.qa
            self.report.qa.append({"episode": rec.dataset_episode, "video": str(video.relative_to(self.qa_dir.parent)),
                                   "sheet": str(sheet.relative_to(self.qa_dir.parent))})

    def _writer_for(self, ingested: Any, hw: tuple[int, int]) -> LeRobotWriter:
        """The single writer, opened on the first kept episode (its rate and frame size are the dataset's)."""
        if self.writer is not None:
            check_frame_size(self.writer, hw, ingested.source_file)
            return self.writer
        fps = output_fps(self.config, ingested.stamps_ns)
        self.report.fps = fps
        self.intrinsics = ingested.intrinsics
        # Longest episode of the run, from ingest (the queue must hold a whole episode).
        longest = max((int(self.cache.summary("ingest", g.keys["ingest"]).get("frames", 0))
                       for g in self.graphs if "ingest" in g.keys), default=0)
        self.writer = LeRobotWriter(self.root, repo_id=self.repo_id, fps=fps, arms=self.config.arm_names,
                                    height=hw[0], width=hw[1], max_episode_frames=longest,
                                    encoder_threads=self.encoder_threads, robot_type=self.config.robot_type)
        return self.writer

    # ── shards ──────────────────────────────────────────────────────
    def _shard_done(self, shard: ShardWritten) -> None:
        assert self.plans is not None
        self.shards[shard.index] = shard
        while self.next < len(self.plans) and self.next in self.shards:
            self._account_shard(self.shards.pop(self.next))
            self.next += 1

    def _account_shard(self, shard: ShardWritten) -> None:
        """A finished shard, after all before it: check it against the run, renumber its episodes."""
        assert self.plans is not None
        if shard.fps is not None:
            if self.fps is None:  # the run's first kept episode: the dataset's rate, size, camera
                self.fps, self.hw, self.intrinsics = shard.fps, shard.hw, shard.intrinsics
                self.report.fps = shard.fps
            elif shard.hw != self.hw:
                assert shard.hw is not None and self.hw is not None
                raise InputError(f"frames are {shard.hw[1]}x{shard.hw[0]} (WxH) but earlier episodes are "
                                 f"{self.hw[1]}x{self.hw[0]}", file=shard.source_file)
            elif shard.fps != self.fps:
                # Its own first episode gave another rate (dataset.yaml sets none): a single writer would
                # have written it at the run's rate; so does this rewrite (rare; here, in the driver).
                self._print(f"[{'write':<15}] shard {shard.index}: rewriting at {self.fps} fps (its first episode "
                            f"runs at {shard.fps})")
                shard = write_shard(self.plans[shard.index], self.spec.write_inputs, self.cache, self.repo_id,
                                    self.config, self.encoder_threads, self.fps)
        offset = self.kept
        for (src, _), outcome in zip(self.plans[shard.index].episodes, shard.outcomes, strict=True):
            if outcome.written is not None:
                assert outcome.record.dataset_episode is not None
                final = offset + outcome.record.dataset_episode
                outcome.record.dataset_episode = outcome.written.episode_index = final
                if outcome.qa is not None and self.qa_dir is not None:
                    outcome.qa = self._move_qa(outcome.qa, final)
            self._account(src, outcome)
        if shard.kept:
            self.written_shards.append(shard)
            self.report.stage("write").seconds += shard.finalize_seconds

    def _move_qa(self, files: tuple[Path, Path], episode: int) -> tuple[Path, Path]:
        """A shard's QA files, named by the episode's index in the merged dataset."""
        assert self.qa_dir is not None
        self.qa_dir.mkdir(parents=True, exist_ok=True)
        stem = f"episode_{episode:03d}"
        video, sheet = self.qa_dir / f"{stem}.mp4", self.qa_dir / f"{stem}_sheet.png"
        os.replace(files[0], video)
        os.replace(files[1], sheet)
        return video, sheet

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
    # Everything below up to the lock only reads: a bad input fails here, before any work or write.
    paths = DatasetPaths(dataset)
    config = load_dataset_config(paths.dataset_yaml)
    calibration_yaml = Path(opts.calibration).absolute() if opts.calibration else paths.calibration_yaml
    calibration = load_calibration(calibration_yaml)
    files = input_files(paths, calibration_yaml)
    recordings = paths.recordings()
    check_not_inside_inputs(out, "the output", dataset, files)
    cache_dir: Path | None = None
    if opts.use_cache:
        cache_dir = Path(opts.cache_dir).absolute() if opts.cache_dir else out.parent / DEFAULT_CACHE_NAME
        check_not_inside_inputs(cache_dir, "the stage cache", dataset, files)
        if cache_dir == out or cache_dir.is_relative_to(out):
            raise InputError("the stage cache lies inside the output; choose another --cache-dir", file=cache_dir)
    check_config_together(config, calibration, paths.dataset_yaml, calibration_yaml)
    visual_options = visual_config(config, opts.visual_options, dataset)
    spec = spec or default_pipeline(opts.visual)
    forced = resolve_forced(spec, opts.stages, opts.from_stage)
    repo_id = opts.repo_id or f"local/{out.name}"

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        lock = OutputLock(out)
        lock.acquire()
    except OSError as exc:
        raise _environment(exc, "create the output", out.parent) from None
    try:
        return _adapt_locked(dataset, out, opts, spec, log, executor, t_start=t_start, paths=paths, config=config,
                             calibration=calibration, files=files, recordings=recordings, cache_dir=cache_dir,
                             visual_options=visual_options, forced=forced, repo_id=repo_id)
    finally:
        lock.release()


def _adapt_locked(dataset: Path, out: Path, opts: AdaptOptions, spec: PipelineSpec, log: IO[str] | None,
                  executor: Executor | None, *, t_start: float, paths: DatasetPaths, config: DatasetConfig,
                  calibration: Any, files: list[Path], recordings: list[Path], cache_dir: Path | None,
                  visual_options: dict[str, Any], forced: set[str], repo_id: str) -> RunReport:
    """The run proper, with OUT's lock held (see :func:`adapt`)."""
    check_output(out, dataset, opts.overwrite)  # again: another run may have finished OUT while we checked
    remove_stale_staging(out)
    staging = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    try:
        staging.mkdir()
        (staging / OWNER_FILE).write_text(json.dumps(_owner_record()))
    except OSError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise _environment(exc, "create the output", out.parent) from None
    sink: EpisodeSink | None = None
    try:
        cache_dir = cache_dir if cache_dir is not None else staging / "cache"
        try:
            cache = StageCache(cache_dir)
        except OSError as exc:
            raise _environment(exc, "create the stage cache", cache_dir) from None
        cache.sweep_stale()
        hashes = {f: cache.file_sha256(f) for f in files}
        ctx = RunContext(dataset_root=dataset, config=config, calibration=calibration, salvage=opts.salvage,
                         options={"visual": opts.visual,
                                  "visual_config": visual_options,
                                  "reference_sha256": hashes.get(paths.reference_mcap) if paths.reference_mcap
                                  else None,
                                  # stages write their frames into files the cache adopts (memory flat in
                                  # episode length; with --no-cache too: that cache is the staging one)
                                  FRAMES_DIR_OPTION: str(cache.frames_dir)})
        report = RunReport(output=str(out), repo_id=repo_id, cache_dir=str(cache_dir) if opts.use_cache else None)
        own = executor is None
        ex = executor if executor is not None else make_executor(opts.workers, opts.scheduler)
        display = ProgressDisplay(None if opts.quiet else log, [s.name for s in spec.stages] + [WRITE])
        try:
            report.executor = ex.description
            display.line(f"adapting {dataset} -> {out} ({ex.description})")
            link = getattr(ex, "dashboard_link", None)
            if link:
                display.line(f"dask dashboard: {link}")
            _preflight(ex, cache_dir, paths, recordings, hashes)
            scan_results: dict[str, StageResult] = {}

            def on_scan(res: StageResult) -> None:
                scan_results[res.key] = res
                timing = report.stage(SCAN)
                timing.cached += res.cached
                timing.computed += not res.cached
                timing.seconds += res.seconds
                display.line(f"[{SCAN:<15}] {res.label}: {res.summary.get('episodes', '?')} episode(s)"
                             + (", cached" if res.cached else f", {res.seconds:.2f} s"))

            scan_tasks = build_scan_graph(spec.scan, ctx, cache, recordings, hashes, SCAN in forced)
            cache.claim((SCAN, key) for key, _ in scan_tasks)  # in use: no other run's eviction takes them
            ex.run([[task for _, task in scan_tasks]], on_scan)
            ordered = [scan_results[key] for key, _ in scan_tasks]
            sources = episode_sources(spec.scan, cache, ordered, recordings)
            if not sources:
                raise InputError("the recordings hold no episodes", file=paths.recordings_dir)
            graphs = build_episode_graphs(spec, ctx, cache, sources, forced)
            cache.claim((stage, key) for g in graphs for stage, key in g.keys.items())
            root = staging / "dataset"
            shards = plan_shards(len(graphs), opts.shard_episodes, getattr(ex, "n_workers", 1))
            if shards is not None and not _workers_write_staging(ex, staging, forced=bool(opts.shard_episodes)):
                display.line("the dask workers cannot write beside OUT; writing the dataset in this process")
                shards = None
            plans = None if shards is None else shard_plans(
                shards, [(g.source, g.keys) for g in graphs], staging / "shards", opts.qa)
            # Shards: their QA files are gathered beside the merged dataset and moved in after the merge.
            qa_dir = None if not opts.qa else root / "qa" if plans is None else staging / "qa"
            sink = EpisodeSink(spec, graphs, cache, report, root, repo_id, config, opts.encoder_threads,
                               None if opts.quiet else log, qa_dir=qa_dir, display=display, plans=plans)
            display.start(len(graphs))
            groups = [g.tasks for g in graphs]
            if plans is not None:
                # The rate is the run's when dataset.yaml sets it; else each shard takes its own and the
                # sink rewrites one that differs from the run's first kept episode.
                fps = output_fps(config, np.zeros(0)) if config.fps is not None else None
                groups += [[task] for task in shard_tasks(plans, graphs, spec.write_inputs, cache, repo_id, config,
                                                           opts.encoder_threads, fps)]
            ex.run(groups, sink.on_result)
            measure = getattr(ex, "peak_rss_mb", None)  # while the workers are still there
            report.peak_rss_mb = dict(measure()) if measure is not None else {}
        finally:
            display.close()
            if own:
                ex.close()
        if not sink.kept:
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
        if sink.writer is not None:
            sink.writer.finalize(meta)
        else:
            merge_shards([s.root for s in sink.written_shards], root, repo_id=repo_id, airexo_meta=meta)
            for shard in sink.written_shards:  # merged: free their space before the report and the rename
                shutil.rmtree(shard.root, ignore_errors=True)
            if qa_dir is not None and qa_dir.is_dir():
                os.replace(qa_dir, root / "qa")
        report.stage("write").seconds += time.perf_counter() - t_fin
        report.wall_s = time.perf_counter() - t_start
        report.peak_rss_mb = {"driver": peak_rss_mb(), **report.peak_rss_mb}
        if opts.use_cache:  # least recently used entries of other runs go; its size into the report
            report.cache = cache.finish_run(opts.cache_max_gb)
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


def _preflight(ex: Executor, cache_dir: Path, paths: DatasetPaths, recordings: Sequence[Path],
               hashes: dict[Path, str]) -> None:
    """Before any work: every worker sees the dataset and the stage cache as this process does.

    The cache is what workers write (with ``--no-cache`` it lies in the staging folder beside OUT, so
    OUT's folder is checked then); OUT itself is written by this process only. A probe file written
    here proves a worker's folder is this one, not a same-named folder on its own disk.
    """
    check = getattr(ex, "preflight", None)
    if check is None:  # an executor of a test, or one that runs here
        return
    probe = cache_dir / f".airexo-probe-{uuid.uuid4().hex[:8]}"
    try:
        probe.write_text("probe")
    except OSError as exc:
        raise _environment(exc, "write into the stage cache", cache_dir) from None
    try:
        check(PathCheck(writable={"stage cache": (str(cache_dir), probe.name)},
                        readable={"dataset.yaml": (str(paths.dataset_yaml), hashes[paths.dataset_yaml])},
                        sized=tuple(("recording", str(r), r.stat().st_size)
                                    for r in [*recordings, *([paths.reference_mcap] if paths.reference_mcap else [])])))
    finally:
        probe.unlink(missing_ok=True)


def _workers_write_staging(ex: Executor, staging: Path, *, forced: bool) -> bool:
    """Whether every worker can write shards into the staging folder beside OUT (a probe, as in
    :func:`_preflight`). Without sharding OUT is written by this process only, so a cluster that does
    not see OUT's folder still converts (with one writer); unless shards were asked for: then it fails."""
    check = getattr(ex, "preflight", None)
    if check is None:
        return True
    probe = staging / f".airexo-probe-{uuid.uuid4().hex[:8]}"
    probe.write_text("probe")
    try:
        check(PathCheck(writable={"staging folder beside OUT": (str(staging), probe.name)}))
    except InputError:
        if forced:
            raise
        return False
    finally:
        probe.unlink(missing_ok=True)
    return True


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
