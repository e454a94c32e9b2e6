"""The sha256 of a file's bytes: one definition for the stage cache, the worker checks and the mesh cache.

It lives in the bottom layer (stdlib only) so that ``render`` and ``pipeline`` can both use it
without ``render`` importing ``pipeline``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file's bytes, read ``chunk`` bytes at a time (the digest does not depend on it)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
