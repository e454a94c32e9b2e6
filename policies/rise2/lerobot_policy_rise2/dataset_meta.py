"""Camera geometry of a converted dataset, read from the dataset's own metadata files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

# The converter's keys in a camera feature's `info` (schemas/features.py; the plugin does not import the
# converter, so they are spelled out here).
_INFO_K = "camera.K"
_INFO_WIDTH = "camera.width"
_INFO_HEIGHT = "camera.height"


def _geometry(width: Any, height: Any, K: Any) -> tuple[int, int, list[list[float]]]:
    K = [[float(v) for v in row] for row in K]
    if len(K) != 3 or any(len(row) != 3 for row in K):
        raise ValueError(f"camera K must be 3x3, got {K}")
    return int(width), int(height), K


def _from_info_json(path: Path) -> tuple[int, int, list[list[float]]] | None:
    """The camera geometry from the video features' `info` in meta/info.json (depth feature first)."""
    if not path.exists():
        return None
    features = json.loads(path.read_text()).get("features") or {}
    videos = [ft for ft in features.values() if ft.get("dtype") in ("video", "image")]
    # The depth camera's K is the one point clouds are built with; colour is aligned to it anyway.
    videos.sort(key=lambda ft: not (ft.get("info") or {}).get("is_depth_map", False))
    for ft in videos:
        info = ft.get("info") or {}
        if _INFO_K in info:
            width = info.get(_INFO_WIDTH, ft["shape"][1])
            height = info.get(_INFO_HEIGHT, ft["shape"][0])
            return _geometry(width, height, info[_INFO_K])
    return None


def read_camera_intrinsics(root: str | Path) -> tuple[int, int, list[list[float]]] | None:
    """(width, height, K) of the dataset's camera, or None when the dataset does not say.

    Reads the camera features' `info` in `<root>/meta/info.json` first: LeRobot's dataset tools
    (`lerobot-edit-dataset` split / merge / delete_episodes / remove_feature) keep it, while they drop
    the converter's own `<root>/meta/airexo.json`, which is read second (datasets written before the
    geometry moved into info.json, and hand-made ones).
    """
    meta = Path(root) / "meta"
    geometry = _from_info_json(meta / "info.json")
    if geometry is not None:
        return geometry
    path = meta / "airexo.json"
    if not path.exists():
        return None
    cam = json.loads(path.read_text())["camera"]
    return _geometry(cam["width"], cam["height"], cam["K"])
