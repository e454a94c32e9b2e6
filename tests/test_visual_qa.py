"""QA files: the MP4 has every frame, the contact sheet has the sampled rows (fidelity.qa)."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np

from fidelity.qa import EpisodeQA, mask_panel


def test_episode_qa_writes_video_and_sheet(tmp_path: Path) -> None:
    n, h, w = 7, 72, 128
    qa = EpisodeQA(tmp_path, "episode_000", fps=10, n_frames=n, sheet_rows=3)
    for i in range(n):
        rgb = np.full((h, w, 3), 20 * i, np.uint8)
        human = np.zeros((h, w), bool)
        human[10:30, 10:40] = True
        robot = np.zeros((h, w), bool)
        robot[40:60, 60:100] = True
        qa.add(i, rgb, rgb, human, robot, np.full((h, w), 1000, np.uint16))
    video, sheet = qa.close()
    with av.open(str(video)) as c:
        frames = list(c.decode(video=0))
    assert len(frames) == n and frames[0].width == 3 * (w // 2)
    img = cv2.imread(str(sheet))
    assert img.shape == (3 * (h // 2), 4 * (w // 2), 3)


def test_mask_panel_tints_human_and_outlines_robot() -> None:
    rgb = np.full((20, 20, 3), 100, np.uint8)
    human = np.zeros((20, 20), bool)
    human[2:6, 2:6] = True
    robot = np.zeros((20, 20), bool)
    robot[10:18, 10:18] = True
    p = mask_panel(rgb, human, robot)
    assert p[3, 3, 0] > p[3, 3, 1]  # red tint
    assert tuple(p[10, 12]) == (40, 255, 40) and tuple(p[14, 14]) == (60, 60, 60)  # outline only
