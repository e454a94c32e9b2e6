"""QA files: the MP4 has every frame, the contact sheet has the sampled rows (pipeline.qa)."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np

from pipeline.qa import EpisodeQA, mask_panel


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


def test_sheet_gets_a_row_for_the_most_unsure_frame(tmp_path: Path) -> None:
    """Sampled rows are frames 0, 3, 6; frame 4 has the most unsure pixels and gets a last row, yellow."""
    n, h, w = 7, 72, 128
    qa = EpisodeQA(tmp_path, "episode_000", fps=10, n_frames=n, sheet_rows=3)
    for i in range(n):
        rgb = np.full((h, w, 3), 100, np.uint8)
        unsure = np.zeros((h, w), bool)
        if i in (2, 4):
            unsure[20:40 if i == 4 else 24, 20:60] = True  # frame 4: 800 px, frame 2: 160 px
        qa.add(i, rgb, rgb, np.zeros((h, w), bool), None, np.full((h, w), 1000, np.uint16), unsure)
    _, sheet = qa.close()
    img = cv2.imread(str(sheet))[..., ::-1]
    assert img.shape == (4 * (h // 2), 4 * (w // 2), 3)
    last = img[3 * (h // 2):, w // 2:w]  # the masks panel of the extra row
    r, g, b = (int(v) for v in last[18, 25])
    assert r > 150 and g > 140 and b < 100  # yellow where unsure
    p = mask_panel(np.full((8, 8, 3), 100, np.uint8), np.zeros((8, 8), bool), None, np.ones((8, 8), bool))
    assert p[0, 0, 0] > 150 and p[0, 0, 2] < 100
