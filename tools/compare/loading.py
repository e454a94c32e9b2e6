"""Opening a dataset (local root or hub repo id), reading its low-dimensional columns, sampling frames.

Everything goes through LeRobot's own reader (``LeRobotDatasetMetadata`` / ``LeRobotDataset``):
it knows the v3 file layout, the per-episode video offsets and how depth is dequantised, so we do
not re-implement any of it. Memory stays bounded because

* low-dimensional columns are read straight from the memory-mapped Arrow table (no video decoding),
  and only for at most ``max_episodes`` episodes;
* frames are decoded one sampled index at a time (``dataset[i]`` decodes just that timestamp) and
  turned into small statistics/feature vectors right away; only a handful of thumbnails are kept.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas.errors import InputError

logger = logging.getLogger(__name__)

LOWDIM_DTYPES = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "bool")
"""Non-visual dtypes whose values we can treat as numbers (strings, images and videos are not)."""

BOOKKEEPING_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
"""LeRobot's own per-frame columns: they describe the recording, not the robot, so we never compare them."""


@dataclass
class LoadedDataset:
    """One side of the comparison: the LeRobot dataset, the episodes we use and their low-dim data."""

    label: str
    spec: str  # what the user passed (path or repo id)
    dataset: Any  # lerobot.datasets.lerobot_dataset.LeRobotDataset (episode subset when sampled)
    episodes: list[int]  # episode indices read (all episodes unless max_episodes cut them)
    episode_index: np.ndarray  # (N,) episode of every row read
    frame_index: np.ndarray  # (N,) frame index inside its episode
    timestamp: np.ndarray  # (N,) seconds from the episode's start (where its video frame is)
    lowdim: dict[str, np.ndarray] = field(default_factory=dict)  # key -> (N, D) float64

    @property
    def meta(self) -> Any:
        """LeRobot's ``LeRobotDatasetMetadata`` (covers every episode, also those not read)."""
        return self.dataset.meta

    @property
    def fps(self) -> float:
        return float(self.meta.fps)

    @property
    def features(self) -> dict[str, dict]:
        return self.meta.features

    @property
    def n_rows(self) -> int:
        return int(self.episode_index.shape[0])

    def names(self, key: str) -> list[str]:
        """Per-dimension names of a feature (``key[i]`` where the dataset gives none)."""
        return feature_names(self.features.get(key, {}), key)

    def episode_slices(self) -> list[tuple[int, slice]]:
        """``(episode, rows)`` for every episode read, in row order (rows of one episode are contiguous)."""
        if self.n_rows == 0:
            return []
        change = np.flatnonzero(np.diff(self.episode_index)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [self.n_rows]])
        return [(int(self.episode_index[s]), slice(int(s), int(e))) for s, e in zip(starts, ends, strict=True)]


def feature_names(ft: dict, key: str) -> list[str]:
    """Flat per-dimension names of a 1-D feature; LeRobot allows a list, a ``{"axis": [...]}`` dict or None."""
    shape = tuple(ft.get("shape") or (1,))
    n = int(np.prod(shape)) if shape else 1
    names = ft.get("names")
    flat: list[str] = []
    if isinstance(names, dict):
        for value in names.values():
            flat.extend(str(v) for v in (value if isinstance(value, list | tuple) else [value]))
    elif isinstance(names, list | tuple):
        flat = [str(v) for v in names]
    if len(flat) != n:
        # Image-style names (height/width/channels) or a mismatch: index names are honest.
        flat = [f"{key}[{i}]" for i in range(n)]
    return flat


def lowdim_keys(features: dict[str, dict]) -> list[str]:
    """Numeric, non-visual, 1-D features (state, action, joints, ...), LeRobot's bookkeeping left out."""
    keys = []
    for key, ft in features.items():
        if key in BOOKKEEPING_KEYS or ft.get("dtype") not in LOWDIM_DTYPES:
            continue
        if len(tuple(ft.get("shape") or (1,))) != 1:
            continue
        keys.append(key)
    return keys


def rgb_keys(features: dict[str, dict]) -> list[str]:
    """Colour camera features (video or image, three channels, not depth)."""
    return [k for k, ft in features.items() if ft.get("dtype") in ("video", "image") and not is_depth(ft)
            and _channels(ft) == 3]


def depth_keys(features: dict[str, dict]) -> list[str]:
    """Depth camera features (LeRobot marks them with ``info.is_depth_map``)."""
    return [k for k, ft in features.items() if ft.get("dtype") in ("video", "image") and is_depth(ft)]


def is_depth(ft: dict) -> bool:
    info = ft.get("info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map"))


def _channels(ft: dict) -> int:
    shape = tuple(ft.get("shape") or ())
    names = ft.get("names") or []
    if len(shape) != 3:
        return 0
    # LeRobot stores (H, W, C) with names; a few old datasets store (C, H, W).
    if isinstance(names, list) and len(names) == 3 and names[0] in ("channel", "channels", "c"):
        return int(shape[0])
    return int(shape[-1]) if shape[-1] in (1, 3, 4) else int(shape[0])


def depth_range_mm(ft: dict) -> tuple[float, float]:
    """The ``[min, max]`` (mm) a depth feature can encode; decoded values at either end are out-of-range.

    LeRobot clips decoded depth into ``[depth_min, depth_max]``: with ``depth_min > 0`` an invalid
    (0) reading comes back as ``depth_min``, and a too-far one as ``depth_max``, so both ends must
    count as invalid (our own writer uses ``depth_min = 0`` where 0 stays 0).
    """
    info = ft.get("info") or {}
    lo = info.get("video.depth_min", info.get("depth_min"))
    hi = info.get("video.depth_max", info.get("depth_max"))
    lo_mm = 0.0 if lo is None else float(lo) * 1000.0
    hi_mm = float("inf") if hi is None else float(hi) * 1000.0
    return lo_mm, hi_mm


def evenly_spaced(n: int, k: int | None) -> np.ndarray:
    """``k`` indices spread evenly over ``range(n)`` (all of them when ``k`` is None or >= n)."""
    if k is None or k >= n:
        return np.arange(n)
    if k <= 0:
        return np.zeros(0, dtype=int)
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


def _column(table: Any, key: str, n: int) -> np.ndarray:
    """One Arrow column as an ``(n, D)`` float64 array (fixed-size lists flattened without Python loops)."""
    import pyarrow as pa

    col = table.column(key)
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        values = arr.flatten().to_numpy(zero_copy_only=False)
        return values.astype(np.float64).reshape(n, -1)
    return arr.to_numpy(zero_copy_only=False).astype(np.float64).reshape(n, 1)


def open_dataset(source: Any, *, label: str | None = None, max_episodes: int | None = None) -> LoadedDataset:
    """Open ``source`` (a local root, a hub repo id or an open ``LeRobotDataset``) and read its low-dim columns.

    With ``max_episodes`` only that many episodes (spread evenly over the dataset) are read; for a
    hub dataset only their files are downloaded.
    """
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if isinstance(source, LeRobotDataset):
        ds = source
        spec = str(ds.root)
        if ds.episodes is not None:
            episodes = [int(e) for e in ds.episodes]
        else:
            episodes = list(range(ds.meta.total_episodes))
    else:
        spec = str(source)
        path = Path(spec).expanduser()
        if path.exists():
            if not (path / "meta" / "info.json").is_file():
                raise InputError("not a LeRobot dataset (no meta/info.json)", file=path)
            repo_id, root = f"local/{path.resolve().name}", path
        elif spec.count("/") == 1 and not spec.startswith((".", "/", "~")):
            repo_id, root = spec, None
        else:
            raise InputError("no such dataset folder (and not a hub repo id 'owner/name')", file=spec)
        try:
            if root is not None:  # info.json is enough to count episodes; LeRobotDataset reads the rest once
                total = int(json.loads((root / "meta" / "info.json").read_text())["total_episodes"])
            else:  # fetches only meta/ from the hub, so the episode subset is known before any download
                total = int(LeRobotDatasetMetadata(repo_id).total_episodes)
        except Exception as exc:  # the hub client raises many types; one clear line is what the user needs
            raise InputError(f"cannot read dataset metadata ({type(exc).__name__}: {exc})", file=spec) from exc
        all_eps = list(range(total))
        picked = [all_eps[i] for i in evenly_spaced(len(all_eps), max_episodes)]
        episodes = picked
        # return_uint8: RGB frames stay uint8 (4x less memory than float); depth comes back in mm.
        try:
            ds = LeRobotDataset(repo_id, root=root, episodes=None if picked == all_eps else picked,
                                return_uint8=True, depth_output_unit="mm")
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise InputError(f"cannot open dataset ({type(exc).__name__}: {exc})", file=spec) from exc
    table = ds.hf_dataset.data
    n = int(table.num_rows)
    episode_index = _column(table, "episode_index", n)[:, 0].astype(np.int64)
    frame_index = _column(table, "frame_index", n)[:, 0].astype(np.int64)
    timestamp = _column(table, "timestamp", n)[:, 0]
    lowdim = {key: _column(table, key, n) for key in lowdim_keys(ds.meta.features) if key in table.column_names}
    return LoadedDataset(label=label or Path(spec).name or spec, spec=spec, dataset=ds, episodes=episodes,
                         episode_index=episode_index, frame_index=frame_index, timestamp=timestamp,
                         lowdim=lowdim)


def sample_rows(data: LoadedDataset, max_frames: int | None) -> np.ndarray:
    """Row positions of the frames whose images we decode: evenly over the rows, so every episode is seen."""
    return evenly_spaced(data.n_rows, max_frames)


DECODE_CHUNK = 8
"""Frames of one episode decoded per call: amortises seeking, and bounds memory (8 full-HD frames)."""


def iter_frames(data: LoadedDataset, rows: np.ndarray, keys: list[str]) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """``(row, {key: image})`` for each sampled row; RGB as (H, W, 3) uint8, depth as (H, W) float32 mm.

    Video features are decoded with LeRobot's own ``decode_video_frames`` (and ``dequantize_depth``
    for depth, with the feature's stored quantiser settings), a few timestamps of one episode per
    call: that is what ``dataset[i]`` does for one frame, minus a thread pool per frame.
    Image-typed features (stored in the parquet) come from ``dataset[i]``.
    """
    from lerobot.configs.video import DepthEncoderConfig
    from lerobot.datasets.depth_utils import dequantize_depth
    from lerobot.datasets.video_utils import decode_video_frames

    ds, meta, features = data.dataset, data.meta, data.features
    video = [k for k in keys if features[k].get("dtype") == "video"]
    other = [k for k in keys if k not in video]
    backend = getattr(ds, "_video_backend", None)
    tolerance = float(getattr(ds, "tolerance_s", 1e-4))
    depth_cfg = {k: DepthEncoderConfig.from_video_info(features[k].get("info")) for k in video
                 if is_depth(features[k])}
    rows = np.sort(np.asarray(rows, dtype=int))
    if rows.size == 0:
        return
    # Rows of one episode are contiguous, so sorted rows split into per-episode runs.
    for ep_rows in np.split(rows, np.flatnonzero(np.diff(data.episode_index[rows])) + 1):
        ep = int(data.episode_index[ep_rows[0]])
        ep_meta = meta.episodes[ep]
        for c in range(0, ep_rows.size, DECODE_CHUNK):
            chunk = ep_rows[c:c + DECODE_CHUNK]
            decoded: dict[str, np.ndarray] = {}
            for key in video:
                ts = [float(ep_meta[f"videos/{key}/from_timestamp"]) + float(data.timestamp[r]) for r in chunk]
                path = Path(meta.root) / meta.get_video_file_path(ep, key)
                frames = decode_video_frames(path, ts, tolerance, backend, return_uint8=True,
                                             is_depth=key in depth_cfg)
                if key in depth_cfg:
                    cfg = depth_cfg[key]
                    frames = dequantize_depth(frames, depth_min=cfg.depth_min, depth_max=cfg.depth_max,
                                              shift=cfg.shift, use_log=cfg.use_log, output_unit="mm")
                decoded[key] = frames.numpy() if hasattr(frames, "numpy") else np.asarray(frames)
            for i, row in enumerate(chunk):
                out = {key: _to_hwc(decoded[key][i], depth=key in depth_cfg) for key in video}
                if other:
                    item = ds[int(row)]
                    out.update({key: _to_hwc(item[key], depth=is_depth(features[key])) for key in other if key in item})
                yield int(row), out


def _to_hwc(value: Any, *, depth: bool) -> np.ndarray:
    """A decoded LeRobot frame (C, H, W tensor, uint8 or float in [0, 1]) as (H, W, C) uint8 / (H, W) mm."""
    arr = value.numpy() if hasattr(value, "numpy") else np.asarray(value)
    if arr.ndim == 3 and arr.shape[0] in (1, 3, 4):  # LeRobot hands out channel-first frames
        arr = np.moveaxis(arr, 0, -1)
    if depth:
        return arr.reshape(arr.shape[0], arr.shape[1]).astype(np.float32)
    if arr.dtype != np.uint8:  # float frames are in [0, 1]
        arr = np.clip(arr.astype(np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if arr.shape[-1] == 4:
        arr = arr[..., :3]
    return np.ascontiguousarray(arr)
