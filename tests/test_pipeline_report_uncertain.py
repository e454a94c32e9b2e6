"""The run report's summary of where the masks were unsure (pipeline.report.uncertain_summary)."""

from __future__ import annotations

import numpy as np

from pipeline.report import EpisodeRecord, RunReport, uncertain_summary


def test_uncertain_summary_by_hand() -> None:
    masks = np.zeros((5, 4, 4), bool)
    masks[1, 0, :2] = True  # 2 px
    masks[3, :, :] = True  # 16 px, the worst
    masks[4, 2, 2] = True  # 1 px
    s = uncertain_summary(masks, top=2)
    assert s == {"frames": 3, "frames_frac": 0.6, "px_total": 19, "max_px": 16, "worst_frames": [3, 1]}
    assert uncertain_summary(np.zeros((2, 3, 3), bool)) == {"frames": 0, "frames_frac": 0.0, "px_total": 0,
                                                            "max_px": 0, "worst_frames": []}


def test_report_text_names_the_unsure_frames() -> None:
    masks = np.zeros((3, 2, 2), bool)
    masks[2] = True
    rec = EpisodeRecord(index=0, label="a.mcap#0", kept=True, dataset_episode=0, uncertain=uncertain_summary(masks))
    report = RunReport(output="out", repo_id="local/x", episodes=[rec])
    text = report.to_text()
    assert "masks unsure (kept foreground that may be a person) in 1 frames of 1 episode(s)" in text
    assert "[masks unsure in 1 frames, most at frame 2: 4 px; see the QA sheet]" in text
    assert report.to_dict()["episodes"][0]["uncertain"]["worst_frames"] == [2]
