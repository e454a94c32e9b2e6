"""Camera geometry of a converted dataset, read from the dataset's own metadata files."""

from __future__ import annotations

import json
from pathlib import Path


def read_camera_intrinsics(root: str | Path) -> tuple[int, int, list[list[float]]] | None:
    """(width, height, K) of the dataset's camera, or None when the dataset does not say.

    Reads `<root>/meta/airexo.json` (written by the converter).
    """
    path = Path(root) / "meta" / "airexo.json"
    if not path.exists():
        return None
    cam = json.loads(path.read_text())["camera"]
    K = [[float(v) for v in row] for row in cam["K"]]
    return int(cam["width"]), int(cam["height"]), K
