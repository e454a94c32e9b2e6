"""Byte-reproducible writers: ``.npz`` archives and YAML files.

``np.savez_compressed`` stamps every archive member with the current wall-clock time, so two runs
with the same seed would differ in a few bytes. :func:`save_npz` writes the same format (a ZIP of
``.npy`` members, DEFLATE-compressed, readable by ``np.load``) with a fixed member timestamp.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

_FIXED_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # the earliest time a ZIP entry can carry
NPZ_COMPRESSLEVEL = 1
"""DEFLATE level: renders are mostly flat colour, so level 1 already gets most of the gain, fast."""


def save_npz(path: str | Path, arrays: dict[str, np.ndarray], compresslevel: int = NPZ_COMPRESSLEVEL) -> None:
    """Like ``np.savez_compressed(path, **arrays)`` but deterministic (fixed timestamps, given order)."""
    with zipfile.ZipFile(path, mode="w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel,
                         allowZip64=True) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with zf.open(info, mode="w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def write_yaml(path: str | Path, data: dict[str, Any], header: str | None = None) -> None:
    """YAML in block style with short lists (matrix rows) inline, keys in the given order."""
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120)
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + text
    Path(path).write_text(text)
