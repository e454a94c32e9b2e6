"""The LeRobot v3 writer: kept episodes, in order, into one dataset (streaming video encoding, native depth).

Everything here is plain LeRobot 0.6 API plus two guarded looks at its streaming encoder (see
``LeRobotWriter._feed``): with ``streaming_encoding=True`` LeRobot *drops* a frame when its
per-camera queue stays full for 0.1 s, which silently shifts every later video frame in time
against the parquet rows. The writer therefore sizes the queue to the episode, paces its own
feeding, checks LeRobot's drop counter after every episode, and finally checks that every
episode's video is exactly as long as its parquet rows.

Depth is LeRobot's native depth stream: 12-bit linear codes in lossless HEVC. With
``depth_min = 0`` and ``depth_max = 4 m`` one code is 0.977 mm, so every integer millimetre in
0..4000 maps to its own code and decodes back to itself; in particular the invalid value 0
decodes to exactly 0. (LeRobot clips decoded depth to ``[depth_min, depth_max]``: a ``depth_min``
of 10 mm would turn invalid pixels into valid-looking 10 mm ones.) Readings beyond 4000 mm cannot
be represented and are written as invalid (0) rather than as a false 4 m surface.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas.calibration import Calibration, CameraIntrinsics
from schemas.episode import FilterVerdict, IngestedEpisode, PoseEpisode, VisualEpisode
from schemas.features import (
    CAMERA_FEATURES,
    KEY_ACTION,
    KEY_DEPTH,
    KEY_JOINTS,
    KEY_RGB,
    KEY_STATE,
    camera_feature_info,
    output_features,
)

logger = logging.getLogger(__name__)

DEPTH_MIN_M = 0.0
DEPTH_MAX_M = 4.0
DEPTH_MAX_MM = int(round(DEPTH_MAX_M * 1000))
DEPTH_PRESET = "ultrafast"

STATE_LAYOUT = "per arm: tcp xyz (m, camera frame), rot6d, gripper width (m)"
AIREXO_META_PATH = Path("meta") / "airexo.json"

PACE_FRAMES = 32
"""Frames we let LeRobot's encoder queue hold before waiting: bounds memory without risking a drop."""

MIN_EPISODE_FRAMES = 2
"""LeRobot 0.6 cannot store a one-frame episode (its streaming encoder computes no video stats for it)."""

STALL_TIMEOUT_S = 300.0
"""How long the encoder may make no progress before the writer gives up (a hung codec, not a slow one)."""


def depth_encoder_config() -> Any:
    """LeRobot's depth encoder settings for the output (linear 12-bit codes, lossless HEVC)."""
    from lerobot.configs.video import DepthEncoderConfig

    # lossless=1 is LeRobot's default for depth (we must keep it: the codes must survive exactly).
    # bframes=0: with B-frames, a two-frame episode gets timestamps that LeRobot's concatenation of
    # episode videos rejects ("non monotonically increasing dts"); without them dts == pts.
    # log-level=error stops x265 printing a banner per episode.
    return DepthEncoderConfig(depth_min=DEPTH_MIN_M, depth_max=DEPTH_MAX_M, use_log=False, preset=DEPTH_PRESET,
                              extra_options={"x265-params": "lossless=1:bframes=0:log-level=error"})


@dataclass
class WriteEpisode:
    """One episode as written: the kept frames only, in output order."""

    label: str
    task: str
    rgb: np.ndarray  # (N, H, W, 3) uint8
    depth_mm: np.ndarray  # (N, H, W) uint16, 0 = invalid
    state: np.ndarray  # (N, 10 * arms) float32
    joints: np.ndarray  # (N, 8 * arms) float32

    @property
    def n_frames(self) -> int:
        return int(self.state.shape[0])


@dataclass
class EpisodeWritten:
    """What one ``add_episode`` did (for the run report)."""

    label: str
    episode_index: int
    frames: int
    depth_px_beyond_range: int
    seconds: float


@dataclass
class WriteSummary:
    """The finished dataset."""

    root: Path
    fps: int
    episodes: list[EpisodeWritten] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)


def next_state_actions(state: np.ndarray) -> np.ndarray:
    """The contract's action: the next kept frame's state; the last frame repeats its own."""
    state = np.asarray(state)
    if state.shape[0] == 0:
        return state.copy()
    return np.concatenate([state[1:], state[-1:]], axis=0)


def episode_to_write(
    ingested: IngestedEpisode,
    pose: PoseEpisode | None = None,
    visual: VisualEpisode | None = None,
    verdict: FilterVerdict | None = None,
) -> WriteEpisode:
    """Assemble the written episode from the stage outputs, keeping ``verdict.frame_keep`` frames.

    ``pose`` / ``visual`` / ``verdict`` may be None (the benchmark's decode + write floor): then the
    state is zeros, the frames are the recorded ones and every frame is kept.
    """
    n = ingested.n_frames
    keep = np.ones(n, dtype=bool) if verdict is None else np.asarray(verdict.frame_keep, dtype=bool)
    if keep.shape != (n,):
        raise ValueError(f"{ingested.label}: frame_keep has shape {keep.shape}, expected ({n},)")
    idx = np.flatnonzero(keep)
    n_arms = len(ingested.joints_rad)
    if pose is None:
        state = np.zeros((n, 10 * n_arms), dtype=np.float32)
        joints = np.zeros((n, 8 * n_arms), dtype=np.float32)
    else:
        state, joints = pose.state, pose.joints
    rgb, depth = (ingested.rgb, ingested.depth_mm) if visual is None else (visual.rgb, visual.depth_mm)
    for name, arr in (("state", state), ("joints", joints), ("rgb", rgb), ("depth_mm", depth)):
        if arr.shape[0] != n:
            raise ValueError(f"{ingested.label}: {name} has {arr.shape[0]} frames, the episode {n}")
    # Fancy indexing of a memory map reads only the kept frames; when all are kept, keep the map.
    all_kept = idx.size == n
    return WriteEpisode(
        label=ingested.label,
        task=ingested.task,
        rgb=rgb if all_kept else rgb[idx],
        depth_mm=depth if all_kept else depth[idx],
        state=np.asarray(state[idx], dtype=np.float32),
        joints=np.asarray(joints[idx], dtype=np.float32),
    )


def airexo_metadata(
    intrinsics: CameraIntrinsics, calibration: Calibration, arms: list[str], provenance: dict[str, Any]
) -> dict[str, Any]:
    """The ``meta/airexo.json`` document: intrinsics, per-arm T_camera_base, state layout, provenance."""
    return {
        "camera": {
            "width": int(intrinsics.width),
            "height": int(intrinsics.height),
            "K": np.asarray(intrinsics.K, dtype=float).tolist(),
            "D": np.asarray(intrinsics.D, dtype=float).reshape(-1).tolist(),
        },
        "arms": {arm: {"T_camera_base": calibration.arms[arm].T_camera_base.tolist()} for arm in arms},
        "state_layout": STATE_LAYOUT,
        "depth": {
            "unit": "mm",
            "invalid_value": 0,
            "exact_range_mm": [0, DEPTH_MAX_MM],
            "beyond_range": "written as invalid (0)",
        },
        "provenance": provenance,
    }


class LeRobotWriter:
    """Writes episodes, one after another, into a new LeRobot v3 dataset at ``root``.

    ``root`` must not exist (LeRobot creates it). Use as a context manager or call
    ``finalize`` / ``abort``; on ``abort`` the caller removes ``root`` (the pipeline writes into a
    temporary directory and renames it into place only after ``finalize``).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        repo_id: str,
        fps: int,
        arms: list[str],
        height: int,
        width: int,
        max_episode_frames: int = 0,
        encoder_threads: int | None = None,
        robot_type: str | None = None,
    ) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        # SVT-AV1 prints a banner per episode unless told otherwise (1 = errors only); a user's setting wins.
        os.environ.setdefault("SVT_LOG", "1")
        with contextlib.suppress(Exception):  # libav's mp4 muxer reports every faststart pass at info level
            import av

            # LeRobot switches back to libav's own stderr logger after each video, so set libav's level.
            av.logging.set_libav_level(av.logging.WARNING)
        self.root = Path(root)
        self.fps = int(fps)
        self.arms = list(arms)
        self.height, self.width = int(height), int(width)
        self.features = self.features_for(self.arms, self.height, self.width)
        # Sized to the longest episode we know of (and grown per episode in ``add_episode``):
        # a queue that can hold a whole episode never makes LeRobot drop a frame.
        self._ds = LeRobotDataset.create(
            repo_id=repo_id,
            fps=self.fps,
            features=self.features,
            root=self.root,
            robot_type=robot_type,
            use_videos=True,
            streaming_encoding=True,
            encoder_queue_maxsize=max(int(max_episode_frames), PACE_FRAMES) + 1,
            encoder_threads=encoder_threads,
            depth_encoder=depth_encoder_config(),
        )
        self.summary = WriteSummary(root=self.root, fps=self.fps)
        self._finalized = False

    @staticmethod
    def features_for(arms: list[str], height: int, width: int) -> dict[str, dict[str, Any]]:
        """The dataset's LeRobot features (the contract's table)."""
        return output_features(list(arms), int(height), int(width))

    # ── context manager ──────────────────────────────────────────────
    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self.abort()

    # ── writing ──────────────────────────────────────────────────────
    @property
    def _encoder(self) -> Any:
        """LeRobot's StreamingVideoEncoder (None if this LeRobot version hides it)."""
        writer = getattr(self._ds, "writer", None)
        return getattr(writer, "_streaming_encoder", None)

    def _check_shape(self, ep: WriteEpisode) -> None:
        n = ep.n_frames
        expected = {
            "rgb": (n, self.height, self.width, 3),
            "depth_mm": (n, self.height, self.width),
            "state": (n, 10 * len(self.arms)),
            "joints": (n, 8 * len(self.arms)),
        }
        for name, shape in expected.items():
            got = tuple(getattr(ep, name).shape)
            if got != shape:
                raise ValueError(f"{ep.label}: {name} has shape {got}, the dataset expects {shape}")
        if ep.rgb.dtype != np.uint8:
            raise ValueError(f"{ep.label}: rgb must be uint8, got {ep.rgb.dtype}")
        if ep.depth_mm.dtype != np.uint16:
            raise ValueError(f"{ep.label}: depth_mm must be uint16 millimetres, got {ep.depth_mm.dtype}")

    def _wait_for_encoder(self) -> None:
        """Wait while LeRobot's queues hold PACE_FRAMES frames, so a put never meets a full queue."""
        enc = self._encoder
        queues = getattr(enc, "_frame_queues", None)
        threads = getattr(enc, "_threads", None)
        if not queues:
            return
        last_sizes: tuple[int, ...] = ()
        last_progress = time.monotonic()
        while True:
            sizes = tuple(q.qsize() for q in queues.values())
            if max(sizes) < PACE_FRAMES:
                return
            # A dead encoder thread never drains its queue; let add_frame raise LeRobot's error.
            if threads and not all(t.is_alive() for t in threads.values()):
                return
            now = time.monotonic()
            if sizes != last_sizes:
                last_sizes, last_progress = sizes, now
            elif now - last_progress > STALL_TIMEOUT_S:
                raise RuntimeError(f"video encoder made no progress for {STALL_TIMEOUT_S:.0f} s")
            time.sleep(0.002)

    def add_episode(self, ep: WriteEpisode) -> EpisodeWritten:
        """Append one episode (its frames, action = next state, its task text) and save it."""
        if self._finalized:
            raise RuntimeError("writer already finalized")
        self._check_shape(ep)
        n = ep.n_frames
        if n < MIN_EPISODE_FRAMES:
            raise ValueError(f"{ep.label}: {n} frame(s); LeRobot needs at least {MIN_EPISODE_FRAMES} per episode")
        t0 = time.perf_counter()
        enc = self._encoder
        if enc is not None and getattr(enc, "queue_maxsize", n + 1) < n + 1:
            enc.queue_maxsize = n + 1  # read by start_episode() on this episode's first frame
        action = next_state_actions(ep.state)
        beyond = 0
        episode_index = self._ds.meta.total_episodes
        for i in range(n):
            depth = np.asarray(ep.depth_mm[i])
            far = depth > DEPTH_MAX_MM
            n_far = int(np.count_nonzero(far))
            if n_far:
                beyond += n_far
                depth = np.where(far, np.uint16(0), depth)
            self._wait_for_encoder()
            self._ds.add_frame(
                {
                    KEY_RGB: np.asarray(ep.rgb[i]),
                    KEY_DEPTH: depth[..., None],
                    KEY_STATE: np.asarray(ep.state[i], dtype=np.float32),
                    KEY_JOINTS: np.asarray(ep.joints[i], dtype=np.float32),
                    KEY_ACTION: np.asarray(action[i], dtype=np.float32),
                    "task": ep.task,
                }
            )
        self._ds.save_episode()
        dropped = {k: v for k, v in dict(getattr(enc, "_dropped_frames", None) or {}).items() if v}
        if dropped:
            raise RuntimeError(f"{ep.label}: LeRobot's video encoder dropped frames {dropped}; the videos would be "
                               "out of step with the data")
        written = EpisodeWritten(label=ep.label, episode_index=episode_index, frames=n,
                                 depth_px_beyond_range=beyond, seconds=time.perf_counter() - t0)
        self.summary.episodes.append(written)
        return written

    # ── finishing ────────────────────────────────────────────────────
    def finalize(self, airexo_meta: dict[str, Any]) -> WriteSummary:
        """Flush LeRobot, check every video's length, name every feature, store the camera geometry.

        The geometry goes both into the camera features' ``info`` in ``meta/info.json`` (which
        LeRobot's dataset tools keep) and into ``meta/airexo.json`` (with the provenance).
        """
        if self._finalized:
            return self.summary
        if not self.summary.episodes:
            raise ValueError("no episodes were written")
        self.finalize_shard()
        finish_metadata(self.root, airexo_meta)
        return self.summary

    def finalize_shard(self) -> WriteSummary:
        """Flush LeRobot and check every video's length, but add none of our metadata: a shard of a
        sharded run, which :func:`merge_shards` merges (and completes) with the others."""
        if self._finalized:
            return self.summary
        if not self.summary.episodes:
            raise ValueError("no episodes were written")
        self._ds.finalize()
        self._finalized = True
        check_video_lengths(self.root)
        return self.summary

    def abort(self) -> None:
        """Stop the encoder threads and close LeRobot's files; the caller deletes ``root``.

        Finalizing (rather than just dropping the object) matters: LeRobot flushes its buffers from
        ``__del__`` otherwise, which could write into ``root`` again after the caller removed it.
        An episode in progress is not saved.
        """
        if self._finalized:
            return
        self._finalized = True
        try:
            self._ds.finalize()
        except Exception:  # noqa: BLE001 - aborting after an error already; root is deleted anyway
            logger.debug("LeRobot finalize during abort failed", exc_info=True)


def finish_metadata(root: Path, airexo_meta: dict[str, Any]) -> None:
    """Our part of a finished dataset's metadata: every feature named, the camera geometry in the
    camera features' ``info``, and ``meta/airexo.json``."""
    name_all_features(root)
    store_camera_info(root, airexo_meta)
    path = root / AIREXO_META_PATH
    path.write_text(json.dumps(airexo_meta, indent=2, sort_keys=False) + "\n")


def check_video_lengths(root: Path) -> None:
    """Raise unless every episode's video spans exactly its number of parquet rows (no dropped frames)."""
    import pandas as pd

    info = json.loads((root / "meta" / "info.json").read_text())
    fps = float(info["fps"])
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    episodes = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    for _, row in episodes.iterrows():
        for key in video_keys:
            span = float(row[f"videos/{key}/to_timestamp"]) - float(row[f"videos/{key}/from_timestamp"])
            if abs(span * fps - float(row["length"])) > 0.5:
                raise RuntimeError(
                    f"episode {int(row['episode_index'])}: {key} video holds {span * fps:.1f} frames, the data "
                    f"{int(row['length'])}"
                )


def name_all_features(root: Path) -> None:
    """Give LeRobot's own scalar features (timestamp, index, ...) ``names`` too: the contract wants them all."""
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    changed = False
    for key, feat in info["features"].items():
        if feat.get("names") is None:
            feat["names"] = [key] if tuple(feat.get("shape", ())) == (1,) else None
            changed = changed or feat["names"] is not None
    if changed:
        path.write_text(json.dumps(info, indent=4) + "\n")


def store_camera_info(root: Path, airexo_meta: dict[str, Any]) -> None:
    """Put the camera intrinsics and each arm's ``T_camera_base`` into the camera features' ``info``."""
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    entries = camera_feature_info(airexo_meta)
    for key in CAMERA_FEATURES:
        if key in info["features"]:
            # update, not replace: LeRobot's own entries (video.*, is_depth_map, depth_unit) stay
            info["features"][key].setdefault("info", {}).update(entries)
    path.write_text(json.dumps(info, indent=4) + "\n")


def write_dataset(
    root: str | Path,
    episodes: Iterable[WriteEpisode],
    *,
    repo_id: str,
    fps: int,
    arms: list[str],
    airexo_meta: dict[str, Any],
    encoder_threads: int | None = None,
) -> WriteSummary:
    """Write a whole list of episodes (convenience over ``LeRobotWriter``; shapes from the first one)."""
    episodes = list(episodes)
    if not episodes:
        raise ValueError("no episodes to write")
    first = episodes[0]
    height, width = first.rgb.shape[1:3]
    with LeRobotWriter(root, repo_id=repo_id, fps=fps, arms=arms, height=height, width=width,
                       max_episode_frames=max(e.n_frames for e in episodes),
                       encoder_threads=encoder_threads) as writer:
        for ep in episodes:
            writer.add_episode(ep)
        return writer.finalize(airexo_meta)


def merge_shards(shards: Sequence[Path], root: str | Path, *, repo_id: str, airexo_meta: dict[str, Any]) -> None:
    """Merge shard datasets (each finalized with ``LeRobotWriter.finalize_shard``), in order, into a new
    dataset at ``root`` with LeRobot's own aggregation, then add our metadata as ``finalize`` does.

    LeRobot concatenates the shards' videos without re-encoding them (the packets a single writer
    would have written) and renumbers ``index``/``episode_index``/``task_index`` (tasks numbered in
    order of first appearance, as a single writer does). Two things it gets wrong are put right
    here: it writes the data parquet through pandas, dropping the ``fixed_size_list`` types and the
    ``huggingface`` schema metadata LeRobot's writer gives them (:func:`_restore_data_schema`), and it
    aggregates ``meta/stats.json`` from the shards' own stats, whose ``index``/``episode_index``
    describe each shard's numbering, not the merged one (:func:`_stats_from_episodes`).
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    root = Path(root)
    shards = [Path(s) for s in shards]
    if not shards:
        raise ValueError("no shards to merge")
    with _quiet_tqdm():
        aggregate_datasets(repo_ids=[repo_id] * len(shards), aggr_repo_id=repo_id, roots=shards, aggr_root=root)
    _restore_data_schema(root, shards[0])
    _renumbered_episode_stats(root)
    _stats_from_episodes(root)
    check_video_lengths(root)
    finish_metadata(root, airexo_meta)


def _restore_data_schema(root: Path, like: Path) -> None:
    """Rewrite the data parquet files of ``root`` with the schema LeRobot's writer gave ``like``'s
    (same features): same values, one row group per episode as before."""
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    schema = pq.read_schema(next(iter(sorted((like / "data").glob("*/*.parquet")))))
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        if table.schema.equals(schema, check_metadata=True):
            continue
        tmp = path.with_name(path.name + ".tmp")
        write_table_one_row_group_per_episode(table.select(schema.names).cast(schema), tmp)
        os.replace(tmp, path)


RENUMBERED = ("index", "episode_index", "task_index")
"""The columns LeRobot's aggregation renumbers (their per-episode stats describe the shard's numbering)."""


def _renumbered_episode_stats(root: Path) -> None:
    """The per-episode stats of the renumbered columns, computed from the merged values as LeRobot's
    writer computes them (``compute_episode_stats``). LeRobot's aggregation shifts the shard's stats
    instead, which is not the same: its quantiles are approximate and not shift-invariant (an
    episode's ``index`` median moves by 0.007), and it recomputes ``task_index`` per task, not per frame."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import compute_episode_stats

    info = json.loads((root / "meta" / "info.json").read_text())
    features = {k: info["features"][k] for k in RENUMBERED if k in info["features"]}
    data = pd.concat([pq.read_table(f, columns=list(features)).to_pandas()
                      for f in sorted((root / "data").glob("*/*.parquet"))], ignore_index=True)
    by_episode = {int(k): g for k, g in data.groupby("episode_index", sort=False)}
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.read_table(path)
        columns: dict[str, list[Any]] = {}
        for episode in table.column("episode_index").to_pylist():
            values = by_episode[int(episode)]
            stats = compute_episode_stats({k: values[k].to_numpy() for k in features}, features)
            for key, per_stat in stats.items():
                for stat, value in per_stat.items():
                    columns.setdefault(f"stats/{key}/{stat}", []).append(np.asarray(value).reshape(-1).tolist())
        for name, cells in columns.items():
            i = table.schema.get_field_index(name)
            if i >= 0:
                table = table.set_column(i, table.schema.field(i), pa.array(cells, type=table.schema.field(i).type))
        pq.write_table(table, path)


def _stats_from_episodes(root: Path) -> None:
    """``meta/stats.json`` as a single writer makes it: LeRobot's ``aggregate_stats`` folded over the
    per-episode stats of ``meta/episodes`` in episode order (those LeRobot's aggregation shifted to the
    merged numbering). Equal to a single writer's up to floating-point rounding (the stored
    per-episode stats are read back from parquet; about 1e-9 relative, on ``std``)."""
    import pandas as pd
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import write_stats

    info = json.loads((root / "meta" / "info.json").read_text())
    pictures = {k for k, f in info["features"].items() if f.get("dtype") in ("video", "image")}
    episodes = pd.concat([pd.read_parquet(f) for f in sorted((root / "meta" / "episodes").glob("*/*.parquet"))],
                         ignore_index=True).sort_values("episode_index")
    columns = [c for c in episodes.columns if c.startswith("stats/")]
    stats: dict[str, dict[str, np.ndarray]] | None = None
    for row in episodes[columns].to_dict("records"):
        ep: dict[str, dict[str, np.ndarray]] = {}
        for column, value in row.items():
            _, key, stat = column.split("/", 2)
            # parquet gives nested lists back as object arrays of arrays: make them one array
            arr = np.array(np.asarray(value).tolist(), dtype=np.int64 if stat == "count" else np.float64)
            if key in pictures and stat != "count":
                arr = arr.reshape(-1, 1, 1)  # per channel, as LeRobot's image stats are shaped
            ep.setdefault(key, {})[stat] = arr
        stats = ep if stats is None else aggregate_stats([stats, ep])
    if stats is not None:
        write_stats(stats, root)


@contextlib.contextmanager
def _quiet_tqdm() -> Iterator[None]:
    """No progress bars from LeRobot's aggregation (it draws three per merge on stderr)."""
    import tqdm

    original = tqdm.tqdm.__init__

    def quiet(self: Any, *args: Any, **kwargs: Any) -> None:
        kwargs["disable"] = True
        original(self, *args, **kwargs)

    tqdm.tqdm.__init__ = quiet  # type: ignore[method-assign]
    try:
        yield
    finally:
        tqdm.tqdm.__init__ = original  # type: ignore[method-assign]
