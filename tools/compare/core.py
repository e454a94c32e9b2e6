"""``compare_datasets``: run every comparison, write ``compare.json`` and the HTML report."""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tools.compare.c2st import c2st, torch_threads
from tools.compare.distances import dimension_distance, feature_distances, paired_columns
from tools.compare.images import (
    DepthAccumulator,
    ImageAccumulator,
    WorkspaceBox,
    depth_features,
    depth_valid,
    rgb_features,
)
from tools.compare.kinematics import kinematic_stats
from tools.compare.loading import (
    LoadedDataset,
    depth_keys,
    depth_range_mm,
    evenly_spaced,
    iter_frames,
    open_dataset,
    rgb_keys,
    sample_rows,
)
from tools.compare.report import write_report
from tools.compare.schema import compare_schema, episode_stats

logger = logging.getLogger(__name__)

STATE_KEY = "observation.state"
ACTION_KEY = "action"
MAX_LOWDIM_C2ST = 5000
"""Rows per side the state/action classifier sees (evenly spread; more adds time, not information)."""
SHEET_ROWS = 6
SHEET_HEIGHT = 120
"""Contact-sheet cells are resized to this height (px), so huge frames make a readable sheet."""
DEFAULT_MARGIN_M = 0.15
"""Workspace box = the TCP positions' extent (1st..99th percentile) grown by this much on every side."""


def pair_keys(ka: list[str], kb: list[str]) -> list[tuple[str, str]]:
    """Cameras to compare: same key on both sides; failing that, the i-th camera of each side."""
    same = [(k, k) for k in ka if k in kb]
    if same:
        return same
    return list(zip(ka, kb, strict=False))


def _lowdim_c2st(a: LoadedDataset, b: LoadedDataset, key: str, seed: int, permutations: int) -> dict[str, Any]:
    cols = paired_columns(a, b, key)
    if cols is None:
        return {"accuracy": None, "reason": f"{key} missing on one side or no dimensions in common"}
    ra, rb = evenly_spaced(a.n_rows, MAX_LOWDIM_C2ST), evenly_spaced(b.n_rows, MAX_LOWDIM_C2ST)
    res = c2st(cols[0][ra], cols[1][rb], a.episode_index[ra], b.episode_index[rb], seed=seed,
               permutations=permutations)
    names = cols[2]
    res["top_feature_names"] = [names[i] for i in res.get("top_features", []) if i < len(names)]
    return res


@dataclass
class SideFrames:
    """What one pass over one side's sampled frames leaves behind (small, fixed size per frame)."""

    rows: np.ndarray
    rgb_feats: dict[str, list[np.ndarray]] = field(default_factory=dict)
    depth_feats: dict[str, list[np.ndarray]] = field(default_factory=dict)
    rgb_stats: dict[str, ImageAccumulator] = field(default_factory=dict)
    depth_stats: dict[str, DepthAccumulator] = field(default_factory=dict)
    sheet: dict[str, list[np.ndarray]] = field(default_factory=dict)
    seconds: float = 0.0


def depth_vis(depth_mm: np.ndarray, valid: np.ndarray, max_mm: float) -> np.ndarray:
    """Turbo colour map (near = blue), invalid pixels black: the same mapping for both sides."""
    d = np.clip(depth_mm / max(max_mm, 1.0), 0, 1)
    vis = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    vis[~valid] = 0
    return vis


def _thumb(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    return cv2.resize(img, (max(1, round(w * SHEET_HEIGHT / h)), SHEET_HEIGHT), interpolation=cv2.INTER_AREA)


def scan_frames(d: LoadedDataset, rows: np.ndarray, rgb: list[str], depth: list[str], box: WorkspaceBox | None,
                depth_hist_mm: dict[str, tuple[tuple[float, float], tuple[float, float]]]) -> SideFrames:
    """One streaming pass: decode each sampled frame once, keep features, statistics and a few thumbnails."""
    t0 = time.perf_counter()
    out = SideFrames(rows=rows)
    sheet_rows = set(rows[evenly_spaced(len(rows), SHEET_ROWS)].tolist())
    ranges = {k: depth_range_mm(d.features[k]) for k in depth}
    for key in rgb:
        out.rgb_feats[key], out.sheet[key], out.rgb_stats[key] = [], [], ImageAccumulator()
    for key in depth:
        out.depth_feats[key], out.sheet[key] = [], []
        out.depth_stats[key] = DepthAccumulator(range_mm=ranges[key], hist_range_mm=depth_hist_mm[key][0],
                                                box_range_mm=depth_hist_mm[key][1])
    for row, frames in iter_frames(d, rows, rgb + depth):
        for key in rgb:
            img = frames[key]
            out.rgb_feats[key].append(rgb_features(img))
            out.rgb_stats[key].add(img)
            if row in sheet_rows:
                out.sheet[key].append(_thumb(img))
        for key in depth:
            dm = frames[key]
            valid = depth_valid(dm, ranges[key])
            in_box = box.mask(dm) if box is not None else None
            out.depth_feats[key].append(depth_features(dm, valid, depth_hist_mm[key][1]))
            out.depth_stats[key].add(dm, valid, in_box)
            if row in sheet_rows:  # colour scale: the box's far end when there is a box (the scene's depth)
                out.sheet[key].append(_thumb(depth_vis(dm, valid, depth_hist_mm[key][1][1] * 1.2)))
    out.seconds = time.perf_counter() - t0
    return out


def _airexo_meta(d: LoadedDataset) -> dict[str, Any] | None:
    path = Path(d.meta.root) / "meta" / "airexo.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def workspace_box(a: LoadedDataset, b: LoadedDataset, kin: dict[str, Any], margin_m: float,
                  explicit: tuple[Any, Any] | None) -> tuple[WorkspaceBox | None, str]:
    """The box depth histograms are restricted to, and a sentence saying where it came from.

    Our state gives TCP positions in the camera frame, so the region the arms worked in is the
    extent of those positions (both sides pooled, so the two histograms count the same region)
    plus a margin for the gripper and the object. Intrinsics come from ``meta/airexo.json``.
    """
    meta = _airexo_meta(a) or _airexo_meta(b)
    K, calib_hw = None, None
    if meta and "camera" in meta:
        cam = meta["camera"]
        K = np.asarray(cam.get("K"), dtype=np.float64) if cam.get("K") is not None else None
        if cam.get("height") and cam.get("width"):
            calib_hw = (int(cam["height"]), int(cam["width"]))
    if explicit is not None:
        return WorkspaceBox(np.asarray(explicit[0]), np.asarray(explicit[1]), K, calib_hw), "given by the caller"
    pts = []
    for arm in kin.get("arms", []):
        series = arm.get("_series", {})
        layout_ok = all(x.get("how") == "airexo names" for side in ("a", "b") for x in kin["layout"][side])
        if "pos_a" in series and layout_ok:
            pts += [series["pos_a"], series["pos_b"]]
    if not pts:
        return None, "no TCP positions in the camera frame (airexo state names) on both sides: whole frame used"
    p = np.concatenate(pts)
    lo = np.quantile(p, 0.01, axis=0) - margin_m
    hi = np.quantile(p, 0.99, axis=0) + margin_m
    lo[2] = max(lo[2], 0.0)
    how = f"TCP extent (1st-99th percentile, both sides) + {margin_m:g} m"
    how += (", back-projected with meta/airexo.json intrinsics" if K is not None
            else ", depth range only (no intrinsics)")
    return WorkspaceBox(lo, hi, K, calib_hw), how


def _image_distances(sa: ImageAccumulator, sb: ImageAccumulator) -> dict[str, Any]:
    return {name: dimension_distance(np.asarray(getattr(sa, name)), np.asarray(getattr(sb, name)))
            for name in ("brightness", "sharpness", "saturation")}


def _jsonable(value: Any) -> Any:
    """Plain JSON: no NumPy types, no NaN/inf (strict parsers reject them), no private ``_series``."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items() if not str(k).startswith("_")}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def distinct_labels(label: str, spec_a: str, spec_b: str) -> tuple[str, str]:
    """Two different names for two datasets that would both be called ``label`` (e.g. two ``sample`` folders).

    The parent folders when they tell the two apart (``outputs/sample`` vs ``teleop/sample``), else the
    sides: ``sample (A)`` / ``sample (B)`` (captions add no second "A:" to these).
    """
    pa, pb = Path(spec_a).parent.name, Path(spec_b).parent.name
    if pa and pb and pa != pb:
        return f"{pa}/{label}", f"{pb}/{label}"
    return f"{label} (A)", f"{label} (B)"


def compare_datasets(a: Any, b: Any, out_dir: str | Path, *, max_frames: int = 400, max_episodes: int | None = None,
                     seed: int = 0, label_a: str | None = None, label_b: str | None = None, report: bool = True,
                     workspace_margin_m: float = DEFAULT_MARGIN_M,
                     workspace: tuple[Any, Any] | None = None, permutations: int = 20) -> dict[str, Any]:
    """Compare datasets ``a`` and ``b``; write ``out_dir/compare.json`` (+ ``report.html``, ``figures/``).

    Args:
        a, b: local dataset roots, hub repo ids (``owner/name``) or open ``LeRobotDataset`` objects.
        out_dir: created if missing; existing report files are overwritten.
        max_frames: frames per side decoded for image/depth statistics and the image classifier
            (spread evenly over the rows read, so every episode contributes).
        max_episodes: read at most this many episodes per side (evenly spread); None = all.
        seed: seeds the classifier's fold assignment (results are deterministic for a seed).
        label_a, label_b: names used in the report (default: the folder / repo names).
        report: write the HTML report and figures (off: JSON only, faster).
        workspace_margin_m: margin around the TCP extent for the depth workspace box.
        workspace: explicit ``(min_xyz_m, max_xyz_m)`` camera-frame box instead of the TCP-derived one.
        permutations: relabellings for each classifier test's null (interval and p-value); more =
            a steadier interval, linearly more time (0 = frame-level Wilson interval only).

    Returns:
        The ``compare.json`` document; headline keys ``c2st_image_acc``, ``c2st_depth_acc``,
        ``c2st_state_acc``, ``c2st_action_acc`` (None where not computable), each with a ``*_ci95``,
        and ``distances`` (per feature, per dimension) with ``top_distances`` (most different first).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    da = open_dataset(a, label=label_a, max_episodes=max_episodes)
    db = open_dataset(b, label=label_b, max_episodes=max_episodes)
    if da.label == db.label:
        da.label, db.label = distinct_labels(da.label, da.spec, db.spec)
    logger.info("compare: %s (%d rows) vs %s (%d rows)", da.label, da.n_rows, db.label, db.n_rows)

    schema = compare_schema(da, db)
    episodes = {"a": episode_stats(da), "b": episode_stats(db)}
    state_key = STATE_KEY if STATE_KEY in da.lowdim and STATE_KEY in db.lowdim else next(
        (k for k in da.lowdim if k in db.lowdim and k.startswith("observation.")), STATE_KEY)
    kin = kinematic_stats(da, db, state_key, ACTION_KEY)
    dist = feature_distances(da, db)
    c2st_state = _lowdim_c2st(da, db, state_key, seed, permutations)
    c2st_action = _lowdim_c2st(da, db, ACTION_KEY, seed, permutations)

    rgb_pairs = pair_keys(rgb_keys(da.features), rgb_keys(db.features))
    depth_pairs = pair_keys(depth_keys(da.features), depth_keys(db.features))
    box, box_how = workspace_box(da, db, kin, workspace_margin_m, workspace)
    # One histogram range per depth pair, shared by both sides (else the histograms do not line up):
    # the encodable range for all pixels, the box's depth range for the pixels inside it.
    hist_a: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {}
    hist_b: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {}
    for ka, kb in depth_pairs:
        tops = [r[1] for r in (depth_range_mm(da.features[ka]), depth_range_mm(db.features[kb])) if np.isfinite(r[1])]
        full = (0.0, max(tops) if tops else 10_000.0)
        in_box = (float(box.lo[2]) * 1000.0, float(box.hi[2]) * 1000.0) if box is not None else full
        hist_a[ka] = hist_b[kb] = (full, in_box)
    with torch_threads(1):
        frames_a = scan_frames(da, sample_rows(da, max_frames), [k for k, _ in rgb_pairs],
                               [k for k, _ in depth_pairs], box, hist_a)
        frames_b = scan_frames(db, sample_rows(db, max_frames), [k for _, k in rgb_pairs],
                               [k for _, k in depth_pairs], box, hist_b)
    groups_a = da.episode_index[frames_a.rows]
    groups_b = db.episode_index[frames_b.rows]

    def frame_c2st(pairs: list[tuple[str, str]], fa: dict[str, list], fb: dict[str, list]) -> dict[str, Any]:
        if not pairs:
            return {"accuracy": None, "reason": "no camera of this kind on both sides"}
        xa = np.concatenate([np.asarray(fa[ka]) for ka, _ in pairs], axis=1) if fa[pairs[0][0]] else np.zeros((0, 1))
        xb = np.concatenate([np.asarray(fb[kb]) for _, kb in pairs], axis=1) if fb[pairs[0][1]] else np.zeros((0, 1))
        if xa.shape[0] == 0 or xb.shape[0] == 0:
            return {"accuracy": None, "reason": "no frames decoded"}
        res = c2st(xa, xb, groups_a, groups_b, seed=seed, permutations=permutations)
        res["cameras"] = [list(p) for p in pairs]
        return res

    c2st_image = frame_c2st(rgb_pairs, frames_a.rgb_feats, frames_b.rgb_feats)
    c2st_depth = frame_c2st(depth_pairs, frames_a.depth_feats, frames_b.depth_feats)
    images = [{"a": ka, "b": kb, "stats_a": frames_a.rgb_stats[ka].summary(),
               "stats_b": frames_b.rgb_stats[kb].summary(),
               "distances": _image_distances(frames_a.rgb_stats[ka], frames_b.rgb_stats[kb])} for ka, kb in rgb_pairs]
    depth = [{"a": ka, "b": kb, "stats_a": frames_a.depth_stats[ka].summary(),
              "stats_b": frames_b.depth_stats[kb].summary()} for ka, kb in depth_pairs]

    result: dict[str, Any] = {
        "a": {"label": da.label, "source": da.spec, "rows_read": da.n_rows, "frames_sampled": int(len(frames_a.rows))},
        "b": {"label": db.label, "source": db.spec, "rows_read": db.n_rows, "frames_sampled": int(len(frames_b.rows))},
        "c2st_image_acc": c2st_image.get("accuracy"),
        "c2st_image_ci95": c2st_image.get("ci95"),
        "c2st_depth_acc": c2st_depth.get("accuracy"),
        "c2st_depth_ci95": c2st_depth.get("ci95"),
        "c2st_state_acc": c2st_state.get("accuracy"),
        "c2st_state_ci95": c2st_state.get("ci95"),
        "c2st_action_acc": c2st_action.get("accuracy"),
        "c2st_action_ci95": c2st_action.get("ci95"),
        "c2st": {"image": c2st_image, "depth": c2st_depth, "state": c2st_state, "action": c2st_action},
        "distances": dist["features"],
        "top_distances": dist["ranking"][:10],
        "distances_skipped": dist["skipped"],
        "schema": schema,
        "episodes": episodes,
        "kinematics": kin,
        "images": images,
        "depth": depth,
        "workspace_box": {**box.as_dict(), "how": box_how} if box is not None else {"how": box_how},
        "settings": {"max_frames": max_frames, "max_episodes": max_episodes, "seed": seed, "permutations": permutations,
                     "state_key": state_key, "action_key": ACTION_KEY},
        "timing_s": {"frames_a": frames_a.seconds, "frames_b": frames_b.seconds},
    }
    if report:
        result["report"] = str(write_report(result, out_dir, frames_a, frames_b, da, db))
    result["timing_s"]["total"] = time.perf_counter() - t0
    doc = _jsonable(result)
    (out_dir / "compare.json").write_text(json.dumps(doc, indent=1))
    return doc
