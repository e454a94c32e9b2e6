"""One progress bar over frames for the whole run, with an ETA (issue 12 item 5, issue 15 item 5).

:class:`RunProgress` is the accounting, with no terminal in it (tested on its own): every episode
has its frame count (known once ingest reports it; estimated from the episodes already known
before that), and each of its stages, the writer included, does that many frames of work. Stages
do not cost the same per frame (the visual adaptor is ~100x ingest), so a stage's frames weigh
its measured seconds per frame (equal weights until a stage has been measured). ``done`` is the
frame-equivalents finished, ``total`` all of them; the rate is measured on work actually computed
since the run started (cached work counts as done but not towards the rate, so a partly cached
rerun does not promise too early an end), and ``eta_s = (total - done) / rate`` as of the last
finished task, counting down between tasks (a 40-s visual task does not freeze it).

:class:`ProgressDisplay` draws it with tqdm on a terminal (stderr a TTY, not ``--quiet``) and keeps
the per-stage lines printed above the bar; on a pipe or a file it is only the stage lines, as
before (logs stay line oriented).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import IO, Any

from pipeline.dag import StageResult

WRITE = "write"
TICK_S = 1.0


class RunProgress:
    """Frames done / total over every (episode, stage), an ETA from the measured rate."""

    def __init__(self, stages: Sequence[str], episodes: int = 0, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.stages = list(stages)
        self.clock = clock
        self.t0 = clock()
        self.frames: dict[int, int] = {}  # episode -> frames (ingest's count)
        self.finished: dict[int, dict[str, bool]] = {}  # episode -> stage -> cached?
        self._cost: dict[str, list[float]] = {s: [0.0, 0.0] for s in self.stages}  # stage -> [seconds, frames]
        self._computed_done = 0.0
        self._high = 0.0  # done never goes back, although weights move as stages are measured
        self._t_last = self.t0  # when the last task finished: the rate is measured up to there
        self.n_episodes = episodes

    def set_episodes(self, n: int) -> None:
        """The number of episodes of the run (known after scan)."""
        self.n_episodes = n
        self.t0 = self._t_last = self.clock()  # the rate counts from the start of the episode work

    def observe(self, res: StageResult) -> None:
        """A finished task (or the writer's episode, with stage ``write``)."""
        if res.episode < 0 or res.stage not in self._cost:
            return  # scan: before the frames are known, and not per frame
        self._t_last = self.clock()
        if res.episode not in self.frames and res.frames > 0:
            self.frames[res.episode] = res.frames
        self.finished.setdefault(res.episode, {})[res.stage] = res.cached
        if not res.cached and res.seconds > 0:
            n = self.frames.get(res.episode, res.frames)
            if n > 0:
                cost = self._cost[res.stage]
                cost[0] += res.seconds
                cost[1] += n

    # ── the numbers ─────────────────────────────────────────────────
    def weight(self, stage: str) -> float:
        """Seconds per frame of ``stage`` as measured; the mean of the measured stages until it is."""
        measured = {s: c[0] / c[1] for s, c in self._cost.items() if c[1] > 0}
        if stage in measured:
            return measured[stage]
        return sum(measured.values()) / len(measured) if measured else 1.0

    def episode_frames(self, episode: int) -> float:
        """Frames of ``episode``: its own count, else the mean of the known ones (0 when none is known)."""
        if episode in self.frames:
            return float(self.frames[episode])
        return sum(self.frames.values()) / len(self.frames) if self.frames else 0.0

    def _sums(self) -> tuple[float, float, float]:
        weights = {s: self.weight(s) for s in self.stages}
        per_frame = sum(weights.values())
        if per_frame <= 0:
            return 0.0, 0.0, 0.0
        total = done = computed = 0.0
        for ep in range(self.n_episodes):
            n = self.episode_frames(ep)
            total += n
            for stage, cached in self.finished.get(ep, {}).items():
                share = n * weights[stage] / per_frame
                done += share
                computed += 0.0 if cached else share
        return total, done, computed

    @property
    def total(self) -> float:
        """Frames of the run (an estimate until every episode has been ingested)."""
        return self._sums()[0]

    @property
    def done(self) -> float:
        """Frame-equivalents finished (each stage's share by its cost); never decreases."""
        total, done, _ = self._sums()
        self._high = min(max(self._high, done), total)
        return self._high

    @property
    def known(self) -> bool:
        """Whether every episode's frame count is known (the total is exact)."""
        return self.n_episodes > 0 and len(self.frames) >= self.n_episodes

    def rate(self) -> float | None:
        """Computed frame-equivalents per second of wall time, from the start of the episodes to the last
        finished task."""
        _, _, computed = self._sums()
        elapsed = self._t_last - self.t0
        return computed / elapsed if computed > 0 and elapsed > 0 else None

    def eta_s(self) -> float | None:
        """Seconds left at the measured rate, less the time since the last task finished; None before
        anything was computed."""
        total, done, _ = self._sums()
        rate = self.rate()
        if rate is None or total <= 0:
            return None
        at_last = max(0.0, total - max(done, self._high)) / rate
        return max(0.0, at_last - (self.clock() - self._t_last))


def format_eta(seconds: float | None) -> str:
    """``1:05`` / ``12 s`` / ``?``."""
    if seconds is None:
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else (
        f"{s // 60}:{s % 60:02d}" if s >= 60 else f"{s} s")


class ProgressDisplay:
    """The run's stage lines, and on a terminal a tqdm bar below them (``log`` None: nothing at all)."""

    def __init__(self, log: IO[str] | None, stages: Sequence[str], *, bar: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.log = log
        self.progress = RunProgress(stages, clock=clock)
        if bar is None:
            bar = log is not None and _isatty(log)
        self._bar: Any = None
        self._want_bar = bar and log is not None
        self._lock = threading.Lock()  # the ticker redraws while the run thread observes
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None

    def start(self, episodes: int) -> None:
        """Episodes are known: open the bar (on a terminal)."""
        self.progress.set_episodes(episodes)
        if self._want_bar and self._bar is None:
            from tqdm import tqdm

            # Our own counts and ETA (weighted by stage cost) in the description; tqdm's own rate would
            # count frames of cheap stages and of expensive ones alike.
            self._bar = tqdm(total=1, file=self.log, unit="frame", dynamic_ncols=True, leave=False,
                             bar_format="frames {percentage:3.0f}%|{bar}| {desc} [{elapsed}]")
            self._refresh()
            # Redraw every second between tasks, so elapsed time and ETA move during a long one.
            self._ticker = threading.Thread(target=self._tick, name="airexo-progress", daemon=True)
            self._ticker.start()

    def _tick(self) -> None:
        while not self._stop.wait(TICK_S):
            with self._lock:
                self._refresh()

    def line(self, text: str) -> None:
        """A stage line (above the bar on a terminal)."""
        if self.log is None:
            return
        with self._lock:
            if self._bar is not None:
                self._bar.write(text, file=self.log)
            else:
                print(text, file=self.log, flush=True)

    def observe(self, res: StageResult) -> None:
        """Account a finished task (or written episode) and redraw the bar."""
        with self._lock:
            self.progress.observe(res)
            self._refresh()

    def _refresh(self) -> None:
        if self._bar is None:
            return
        p = self.progress
        total, done = p.total, p.done
        self._bar.total = max(total, 1e-9)
        self._bar.n = done
        approx = "" if p.known else "~"
        self._bar.set_description_str(f"{done:.0f}/{approx}{total:.0f}, ETA {format_eta(p.eta_s())}", refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        """Remove the bar (the summary lines follow)."""
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()
            self._ticker = None
        with self._lock:
            if self._bar is not None:
                self._bar.close()
                self._bar = None


def _isatty(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
