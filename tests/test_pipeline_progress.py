"""Issue 12 item 5 / issue 15 item 5: one progress bar over frames with an ETA; stage lines in logs.

The accounting (:class:`pipeline.progress.RunProgress`) runs on a fake clock, with no terminal; the
display is checked on a stream that says it is a terminal and on one that does not.
"""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from fixtures.fakes import fake_pipeline, write_fake_dataset

from pipeline.dag import StageResult
from pipeline.progress import ProgressDisplay, RunProgress, format_eta
from pipeline.run import AdaptOptions, adapt


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def result(stage: str, episode: int, frames: int, seconds: float, cached: bool = False) -> StageResult:
    return StageResult(stage, episode, f"ep{episode}", "k", cached, seconds, {"frames": frames})


def test_frames_done_total_and_eta_from_the_measured_rate() -> None:
    clock = Clock()
    p = RunProgress(["ingest", "visual", "write"], clock=clock)
    p.set_episodes(2)
    assert p.total == 0 and p.done == 0 and p.eta_s() is None and not p.known

    clock.t = 1.0
    p.observe(result("ingest", 0, 10, 1.0))  # 0.1 s/frame; the others unmeasured: weigh the mean (0.1)
    assert p.total == pytest.approx(20)  # episode 1 estimated from episode 0
    assert p.done == pytest.approx(10 / 3)
    assert p.rate() == pytest.approx(10 / 3)  # frames per wall second
    assert p.eta_s() == pytest.approx((20 - 10 / 3) / (10 / 3))

    clock.t = 10.0
    p.observe(result("visual", 0, 10, 9.0))  # 0.9 s/frame: write weighs the mean, 0.5
    share = 10 * (0.1 + 0.9) / 1.5
    assert p.done == pytest.approx(share)
    assert p.eta_s() == pytest.approx((20 - share) / (share / 10.0))

    clock.t = 11.0
    p.observe(result("ingest", 1, 30, 3.0))  # now known: episode 1 has 30 frames
    assert p.known and p.total == pytest.approx(40)

    p.observe(result("write", 0, 10, 1.0))
    p.observe(result("visual", 1, 30, 27.0))
    p.observe(result("write", 1, 30, 3.0))
    assert p.done == pytest.approx(p.total) and p.eta_s() == pytest.approx(0.0)


def test_cached_work_is_done_but_not_rate() -> None:
    clock = Clock()
    p = RunProgress(["ingest", "visual"], clock=clock)
    p.set_episodes(2)
    clock.t = 2.0
    p.observe(result("ingest", 0, 10, 0.0, cached=True))
    p.observe(result("visual", 0, 10, 0.0, cached=True))
    assert p.done == pytest.approx(10) and p.rate() is None and p.eta_s() is None  # nothing computed yet
    p.observe(result("ingest", 1, 10, 1.0))
    assert p.done == pytest.approx(15)
    assert p.rate() == pytest.approx(5 / 2.0)  # only the computed half-episode counts
    assert p.eta_s() == pytest.approx(5 / 2.5)
    clock.t = 3.0  # a second with no task finished: the ETA counts down, the rate stays
    assert p.rate() == pytest.approx(5 / 2.0) and p.eta_s() == pytest.approx(1.0)
    clock.t = 10.0
    assert p.eta_s() == 0.0


def test_done_never_goes_back_when_weights_move() -> None:
    p = RunProgress(["ingest", "visual"], clock=Clock())
    p.set_episodes(2)
    p.observe(result("ingest", 0, 10, 10.0))  # ingest looks expensive at first...
    first = p.done
    p.observe(result("ingest", 1, 10, 0.0, cached=True))
    p.observe(result("visual", 0, 10, 0.1))  # ...then visual is cheap: weights shift toward ingest
    assert p.done >= first


def test_format_eta() -> None:
    assert format_eta(None) == "?" and format_eta(4.4) == "4 s" and format_eta(65) == "1:05"
    assert format_eta(3725) == "1:02:05"


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_fake_dataset(tmp_path / "ds", [[8, 6], [7]])


def run(dataset: Path, out: Path, log: io.StringIO, **opts: object) -> None:
    adapt(dataset, out, AdaptOptions(workers=0, **opts), spec=fake_pipeline(), log=log)  # type: ignore[arg-type]


def test_a_log_file_gets_the_stage_lines_and_no_bar(dataset: Path, tmp_path: Path) -> None:
    log = io.StringIO()
    run(dataset, tmp_path / "out", log)
    text = log.getvalue()
    assert "\r" not in text and "ETA" not in text  # line oriented
    assert "[ingest            1/3] rec_000.mcap#0: 8 frames" in text
    assert "[write             3/3]" in text and "\nwrote " in text


def test_a_terminal_gets_the_bar_with_eta_above_which_lines_stay(dataset: Path, tmp_path: Path) -> None:
    log = Terminal()
    run(dataset, tmp_path / "out", log)
    text = log.getvalue()
    assert "\r" in text and "ETA" in text and "frames" in text
    assert "/21, ETA" in text  # 8 + 6 + 7 frames, known once all are ingested
    assert "[write             3/3]" in text and "wrote " in text


def test_quiet_prints_nothing(dataset: Path, tmp_path: Path) -> None:
    log = Terminal()
    run(dataset, tmp_path / "out", log, quiet=True)
    assert log.getvalue() == ""


def test_display_without_log_is_silent() -> None:
    d = ProgressDisplay(None, ["ingest"], bar=True)
    d.start(1)
    d.line("x")
    d.observe(result("ingest", 0, 3, 1.0))
    d.close()
