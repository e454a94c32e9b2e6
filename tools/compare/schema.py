"""Schema and episode-level comparison: which features, shapes, names, units and fps each side has."""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from tools.compare.loading import BOOKKEEPING_KEYS, LoadedDataset, feature_names, is_depth

UNIT_SUFFIXES = {
    "m": "m", "mm": "mm", "cm": "cm", "rad": "rad", "deg": "deg", "ns": "ns", "s": "s", "ms": "ms",
    "mps": "m/s", "radps": "rad/s", "n": "N", "nm": "N·m",
}
"""Unit suffixes of the team's naming rule (``left_tcp_x_m``); other datasets rarely follow it."""

_UNIT_RE = re.compile(r"_(" + "|".join(sorted(UNIT_SUFFIXES, key=len, reverse=True)) + r")$", re.IGNORECASE)

VIDEO_INFO_KEYS = ("video.codec", "video.pix_fmt", "video.fps", "video.height", "video.width", "video.depth_min",
                   "video.depth_max", "video.use_log", "unit")


def units_of(ft: dict, key: str) -> dict[str, int]:
    """Units a feature declares: ``info.unit`` or the ``_<unit>`` suffixes of its names (unit -> count)."""
    info = ft.get("info") or {}
    if isinstance(info.get("unit"), str):
        return {info["unit"]: 1}
    if ft.get("dtype") in ("video", "image"):
        return {}
    counts: dict[str, int] = {}
    for name in feature_names(ft, key):
        m = _UNIT_RE.search(name)
        unit = UNIT_SUFFIXES[m.group(1).lower()] if m else "none"  # e.g. rot6d entries are unitless
        counts[unit] = counts.get(unit, 0) + 1
    return counts


def _describe(ft: dict, key: str) -> dict[str, Any]:
    info = ft.get("info") or {}
    out: dict[str, Any] = {
        "dtype": ft.get("dtype"),
        "shape": list(ft.get("shape") or []),
        "names": feature_names(ft, key) if ft.get("dtype") not in ("video", "image") else ft.get("names"),
        "units": units_of(ft, key),
        "is_depth_map": is_depth(ft),
    }
    video = {k: info[k] for k in VIDEO_INFO_KEYS if k in info}
    if video:
        out["video"] = video
    return out


def compare_schema(a: LoadedDataset, b: LoadedDataset) -> dict[str, Any]:
    """Feature-by-feature schema diff, plus the dataset-level facts (fps, robot type, version)."""
    fa = {k: v for k, v in a.features.items() if k not in BOOKKEEPING_KEYS}
    fb = {k: v for k, v in b.features.items() if k not in BOOKKEEPING_KEYS}
    features: dict[str, Any] = {}
    differences: list[str] = []
    for key in list(fa) + [k for k in fb if k not in fa]:
        da = _describe(fa[key], key) if key in fa else None
        db = _describe(fb[key], key) if key in fb else None
        entry: dict[str, Any] = {"a": da, "b": db, "only_in": None, "mismatch": []}
        if da is None or db is None:
            entry["only_in"] = "a" if db is None else "b"
            differences.append(f"{key}: only in {entry['only_in'].upper()}")
        else:
            for field in ("dtype", "shape", "names", "units", "is_depth_map"):
                if da[field] != db[field]:
                    entry["mismatch"].append(field)
            if da.get("video", {}).get("video.codec") != db.get("video", {}).get("video.codec"):
                entry["mismatch"].append("codec")
            if entry["mismatch"]:
                differences.append(f"{key}: {', '.join(entry['mismatch'])} differ")
        features[key] = entry

    def facts(d: LoadedDataset) -> dict[str, Any]:
        info = d.meta.info if hasattr(d.meta, "info") else {}
        return {"fps": d.fps, "robot_type": d.meta.robot_type, "codebase_version": info.get("codebase_version"),
                "total_episodes": int(d.meta.total_episodes), "total_frames": int(d.meta.total_frames),
                "total_tasks": int(d.meta.total_tasks)}

    ka, kb = facts(a), facts(b)
    if ka["fps"] != kb["fps"]:
        differences.insert(0, f"fps: {ka['fps']:g} vs {kb['fps']:g}")
    if ka["robot_type"] != kb["robot_type"]:
        differences.append(f"robot_type: {ka['robot_type']} vs {kb['robot_type']}")
    return {
        "a": ka,
        "b": kb,
        "features": features,
        "only_in_a": [k for k, e in features.items() if e["only_in"] == "a"],
        "only_in_b": [k for k, e in features.items() if e["only_in"] == "b"],
        "mismatched": [k for k, e in features.items() if e["mismatch"]],
        "differences": differences,
    }


def _quantiles(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {}
    q = np.quantile(x, [0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0])
    return {"min": float(q[0]), "p05": float(q[1]), "p25": float(q[2]), "median": float(q[3]),
            "p75": float(q[4]), "p95": float(q[5]), "max": float(q[6]), "mean": float(x.mean())}


def episode_stats(d: LoadedDataset) -> dict[str, Any]:
    """Episode counts, lengths and durations from LeRobot's episode table (all episodes, not just those read)."""
    eps = d.meta.episodes
    lengths = np.asarray(eps["length"], dtype=np.int64) if eps is not None and len(eps) else np.zeros(0, np.int64)
    durations = lengths / d.fps if d.fps > 0 else lengths.astype(float)
    tasks: dict[str, int] = {}
    if eps is not None and "tasks" in eps.column_names:
        for row in eps["tasks"]:
            for task in row if isinstance(row, list | tuple) else [row]:
                tasks[str(task)] = tasks.get(str(task), 0) + 1
    return {
        "episodes": int(lengths.size),
        "episodes_read": len(d.episodes),
        "frames": int(lengths.sum()),
        "fps": d.fps,
        "duration_s_total": float(durations.sum()),
        "length_frames": _quantiles(lengths.astype(float)),
        "duration_s": _quantiles(durations),
        "lengths": lengths.tolist(),
        "tasks": tasks,
    }
