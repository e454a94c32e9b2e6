"""The learning proof's pieces: the reach task (sample.reach_task) and the rise2_learning.json summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lerobot_policy_rise2.learning import summarise


def _fake_results(r2: float, dp: float, hold: float) -> dict:
    ev = lambda v: {"mean_translation_err_mm": v, "mean_rotation_err_deg": 1.0, "mean_gripper_err_mm": 2.0,  # noqa: E731
                    "translation_err_mm": [v, v]}
    return {
        "setup": {"source_dataset": "x", "train_episodes": [0, 1], "eval_episodes": [2], "steps": 10,
                  "batch_size": 2, "preset": "light", "seed": 0, "threads": "1", "args": {}},
        "policies": {"rise2": {"eval": ev(r2), "train": {"wall_s": 1.0}}, "diffusion": {"eval": ev(dp)}},
        "references": {"hold_current_pose": ev(hold), "train_mean_action": ev(99.0)},
    }


@pytest.mark.parametrize(("r2", "met"), [(40.0, True), (60.0, False), (120.0, False)])
def test_summary_target(r2: float, met: bool):
    s = summarise(_fake_results(r2, dp=50.0, hold=100.0), wall_s=3.0)
    assert s["target"]["met"] is met
    assert s["target"]["rise2_below_hold_pose"] is (r2 < 100.0)
    assert s["target"]["rise2_below_diffusion"] is (r2 < 50.0)
    assert s["results"]["hold_current_pose"]["translation_err_mm"] == 100.0 and s["budget"]["steps"] == 10


@pytest.mark.slow
def test_reach_task_grasp_follows_the_toy(tmp_path: Path):
    """Two episodes: the toys stand at different 3-D positions and each arm's TCP goes to its toy's grasp point."""
    from tools.sample.reach_task import generate_reach_task

    out = tmp_path / "reach"
    summary = generate_reach_task(out, seed=3, n_episodes=2)
    assert (out / "dataset.yaml").exists() and len(list((out / "recordings").glob("*.mcap"))) == 2
    info = json.loads((out / "ground_truth" / "info.json").read_text())
    grasps = []
    for ep in info["episodes"]:
        state = np.load(out / "ground_truth" / ep["file"])["state"].reshape(ep["frames"], 2, 10)
        g = np.array([ep["layout"][arm]["grasp_xyz_camera_m"] for arm in ("left", "right")])
        for a in range(2):  # the TCP passes through its toy's grasp point (to the IK / wobble tolerance)
            assert np.linalg.norm(state[:, a, :3] - g[a], axis=1).min() < 0.02
        grasps.append(g)
    moved = np.linalg.norm(grasps[0] - grasps[1], axis=1)
    assert (moved > 0.01).all(), moved  # a new 3-D position per episode
    assert summary.episodes[0]["task"] == "pick up the red block and the yellow block"
