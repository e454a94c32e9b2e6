"""``--mode teleop``: the sample's tasks in the robot domain, written as a loadable LeRobot dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from schemas.features import KEY_DEPTH, KEY_JOINTS, KEY_RGB, KEY_STATE
from tools.sample.generate import TELEOP_REPO_ID, generate_sample

pytestmark = pytest.mark.slow


def test_teleop_dataset_loads(tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "teleop"
    summary = generate_sample(out, seed=1, n_episodes=1, short=True, mode="teleop")
    assert len(summary.episodes) == 1
    ds = LeRobotDataset(TELEOP_REPO_ID, root=out)
    assert ds.num_episodes == 1 and ds.fps == 12 and len(ds) == summary.episodes[0]["frames"]
    item = ds[len(ds) // 2]
    assert tuple(item[KEY_RGB].shape) == (3, 360, 640) and tuple(item[KEY_DEPTH].shape) == (1, 360, 640)
    assert item[KEY_STATE].shape[0] == 20 and item[KEY_JOINTS].shape[0] == 16
    depth_mm = item[KEY_DEPTH].numpy()
    assert (depth_mm == 0).mean() > 0.001 and 500 < np.median(depth_mm[depth_mm > 0]) < 4000
    meta = json.loads((out / "meta" / "airexo.json").read_text())
    assert set(meta["arms"]) == {"left", "right"} and meta["camera"]["width"] == 640
