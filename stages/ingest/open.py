"""Opening a recording for one of ingest's passes, with the fallback for an index that lies."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from recording.reader import IndexedReadError, McapRecording

log = logging.getLogger("stages.ingest")  # one logger for the whole stage (the name its lines always had)


def with_recording[T](path: Path, salvage: bool, fn: Callable[[McapRecording], T]) -> T:
    """Run ``fn`` on the opened recording; if the index turns out to lie (corrupt chunk behind an
    intact summary), run it again reading the file front to back, which locates the damage."""
    try:
        with McapRecording(path, salvage=salvage) as rec:
            return fn(rec)
    except IndexedReadError as exc:
        log.warning("%s: reading through the index failed (%s); reading the file sequentially", path, exc)
        with McapRecording(path, salvage=salvage, force_sequential=True) as rec:
            return fn(rec)
