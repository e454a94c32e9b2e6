"""The foundation end to end: the short embedded sample -> ``pipeline adapt`` -> LeRobotDataset -> lerobot-train.

``observation.state`` is checked against the sample's ground truth (TCP poses from the true,
continuous joint angles at each colour stamp). The sample's encoders are 12-bit like the rig's
(one tick = 2 pi / 4096 = 1.53 mrad), so the recovered TCP carries up to about one tick times the
arm's reach of error (~1.2 mm at 0.8 m): that physical bound, not 0.1 mm, is what is asserted.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas.features import KEY_ACTION, KEY_STATE

pytestmark = pytest.mark.slow

TICK_RAD = 2 * math.pi / 4096
REACH_M = 0.9  # base to TCP, fully stretched Rizon 4 + gripper
TCP_BOUND_M = 7 * TICK_RAD * REACH_M / 2  # all 7 joints off by half a tick, levers at most the reach


def _episodes(root: Path) -> list[dict[str, np.ndarray]]:
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((root / "data").rglob("*.parquet")))
    episode = np.asarray(table["episode_index"])
    state = np.stack(table[KEY_STATE].to_numpy(zero_copy_only=False))
    action = np.stack(table[KEY_ACTION].to_numpy(zero_copy_only=False))
    return [{"state": state[episode == e], "action": action[episode == e]} for e in np.unique(episode)]


def test_state_matches_ground_truth(short_sample: dict[str, Path]) -> None:
    from lerobot.datasets import LeRobotDataset

    adapted = short_sample["adapted"]
    ds = LeRobotDataset("local/adapted", root=adapted)
    gt_dir = short_sample["recorded"] / "ground_truth"
    episodes = _episodes(adapted)
    assert ds.num_episodes == len(episodes) == len(sorted(gt_dir.glob("episode_*.npz")))
    for k, ep in enumerate(episodes):
        gt = np.load(gt_dir / f"episode_{k}.npz")
        assert ep["state"].shape == gt["state"].shape  # every colour frame kept, in order
        for arm in range(ep["state"].shape[1] // 10):
            xyz = slice(10 * arm, 10 * arm + 3)
            err_m = np.linalg.norm(ep["state"][:, xyz] - gt["state"][:, xyz], axis=1)
            assert err_m.max() < TCP_BOUND_M, (k, arm, err_m.max())
            assert np.median(err_m) < 0.5e-3, (k, arm, np.median(err_m))
            grip = 10 * arm + 9
            np.testing.assert_allclose(ep["state"][:, grip], gt["state"][:, grip], atol=1e-3)
        # action = next frame's state; the last frame repeats its own
        np.testing.assert_array_equal(ep["action"][:-1], ep["state"][1:])
        np.testing.assert_array_equal(ep["action"][-1], ep["state"][-1])
    # a sample frame decodes with RGB and depth at its own timestamp
    item = ds[len(ds) // 2]
    assert item["observation.images.global"].shape[0] == 3
    assert item["observation.images.global_depth"].shape[0] == 1


def test_builtin_policy_trains_two_steps(short_sample: dict[str, Path], tmp_path: Path) -> None:
    """LeRobot's own training command, a built-in policy (ACT) at tiny sizes, 2 steps, on our dataset."""
    adapted = short_sample["adapted"]
    info = json.loads((adapted / "meta" / "info.json").read_text())
    h, w, _ = info["features"]["observation.images.global"]["shape"]
    feats = {"observation.images.global": {"type": "VISUAL", "shape": [3, h, w]},
             "observation.state": {"type": "STATE", "shape": info["features"][KEY_STATE]["shape"]}}
    out = tmp_path / "train"
    cmd = [str(Path(sys.executable).with_name("lerobot-train")), "--policy.type=act",
           "--dataset.repo_id=local/adapted", f"--dataset.root={adapted}", "--policy.device=cpu",
           "--env_eval_freq=0", "--policy.push_to_hub=false", "--steps=2", "--batch_size=2", "--num_workers=0",
           "--save_freq=2", f"--output_dir={out}", "--policy.input_features=" + json.dumps(feats),
           "--policy.chunk_size=4", "--policy.n_action_steps=4", "--policy.dim_model=32", "--policy.n_heads=2",
           "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
           "--policy.use_vae=false", "--policy.pretrained_backbone_weights=null", "--wandb.enable=false"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    checkpoints = list(out.rglob("model.safetensors"))
    assert checkpoints, "lerobot-train wrote no checkpoint"
