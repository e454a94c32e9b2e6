"""Per-stage timing of the visual chain (:class:`Profile`): wall clock and CPU seconds per named step."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class Profile:
    """Seconds per named stage, summed over frames: wall clock and process CPU time (all threads).

    CPU time is what "frames/s per core" needs, and it is also far less disturbed than wall time
    by other jobs sharing the machine.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}
        self.frames = 0

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            self.cpu_seconds[name] = self.cpu_seconds.get(name, 0.0) + time.process_time() - c0

    def merge(self, other: Profile) -> None:
        """Add another profile's seconds and frames into this one."""
        for mine, theirs in ((self.seconds, other.seconds), (self.cpu_seconds, other.cpu_seconds)):
            for k, v in theirs.items():
                mine[k] = mine.get(k, 0.0) + v
        self.frames += other.frames

    def ms_per_frame(self, cpu: bool = False) -> dict[str, float]:
        """Stage -> milliseconds per frame (total included); ``cpu=True``: CPU ms (core-ms) per frame."""
        n = max(self.frames, 1)
        src = self.cpu_seconds if cpu else self.seconds
        out = {k: 1000.0 * v / n for k, v in src.items()}
        out["total"] = sum(out.values())
        return out
