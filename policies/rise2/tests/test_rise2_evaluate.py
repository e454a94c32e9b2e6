"""evaluate.py: error metrics, ground-truth alignment, and runs on RISE-2 and built-in (ACT) checkpoints."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_policy_rise2.augmentation import matrix_to_rot6d_rows, rot6d_rows_to_matrix
from lerobot_policy_rise2.evaluate import (
    action_errors,
    evaluate_checkpoint,
    ground_truth_chunk,
    load_episode_actions,
    rot6d_to_matrix,
)
from lerobot_policy_rise2.testing import tiny_config

KEYS = ("translation_err_mm", "rotation_err_deg", "gripper_err_mm")


def _pose(xyz, angle_z: float, grip: float) -> np.ndarray:
    c, s = math.cos(angle_z), math.sin(angle_z)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return np.concatenate([xyz, R[:2].reshape(6), [grip]])


def test_action_errors_known_values():
    gt = np.concatenate([_pose([0, 0, 1], 0.0, 0.05), _pose([0.1, 0, 1], 0.2, 0.0)])
    pred = np.concatenate([_pose([0.003, 0.004, 1], math.radians(30), 0.052), _pose([0.1, 0, 1], 0.2, 0.0)])
    e = action_errors(pred[None], gt[None])
    np.testing.assert_allclose(e["translation_err_mm"][0], [5.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(e["rotation_err_deg"][0], [30.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(e["gripper_err_mm"][0], [2.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError):
        action_errors(np.zeros((1, 7)), np.zeros((1, 7)))


def test_rot6d_numpy_and_torch_forms_agree():
    """evaluate's numpy Gram-Schmidt and augmentation's torch rows form read rot6d the same way."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(32, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
    r6 = R[:, :2, :].reshape(-1, 6)  # the dataset's convention: first two rows
    np.testing.assert_array_equal(matrix_to_rot6d_rows(torch.from_numpy(R)).numpy(), r6)
    np.testing.assert_allclose(rot6d_to_matrix(r6), R, atol=1e-12)
    np.testing.assert_allclose(rot6d_rows_to_matrix(torch.from_numpy(r6)).numpy(), R, atol=1e-12)
    for dtype in (np.float32, np.float64):
        a = r6.astype(dtype)
        np.testing.assert_allclose(rot6d_rows_to_matrix(torch.from_numpy(a)).numpy(), rot6d_to_matrix(a), atol=1e-5)


def test_ground_truth_matches_lerobot_action_chunks(synth_root: Path):
    from lerobot.datasets import LeRobotDataset

    H = 8
    ds = LeRobotDataset("local/rise2_synth", root=synth_root, delta_timestamps={"action": [i / 10 for i in range(H)]})
    acts = load_episode_actions(ds)
    for idx in (0, 5, 23, 30, len(ds) - 1):
        item = ds[idx]
        gt = ground_truth_chunk(acts, int(item["episode_index"]), int(item["frame_index"]), H)
        valid = ~item["action_is_pad"]
        assert len(gt) == int(valid.sum())
        np.testing.assert_allclose(gt, item["action"][valid].double().numpy(), atol=1e-6)


def _save(policy, pre, post, path: Path) -> Path:
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


def _check(result: dict, ckpt: Path, horizon: int) -> None:
    saved = json.loads((ckpt / "eval.json").read_text())
    assert saved == result
    for k in KEYS:
        assert len(result[k]) == horizon and all(np.isfinite(result[k]))
    assert (ckpt / "eval.png").exists()


@pytest.mark.slow
def test_evaluate_rise2_checkpoint(tmp_path: Path, synth_meta, synth_root: Path):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = tiny_config()
    policy = make_policy(cfg, ds_meta=synth_meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=synth_meta.stats)
    ckpt = _save(policy, pre, post, tmp_path / "rise2")
    res = evaluate_checkpoint(ckpt, synth_root, repo_id="local/rise2_synth", episodes=[2], frame_stride=6)
    _check(res, ckpt, cfg.horizon)
    assert res["policy_type"] == "rise2" and res["episodes"] == [2] and res["num_frames"] == 4


@pytest.mark.slow
def test_evaluate_builtin_act_checkpoint(tmp_path: Path, synth_meta, synth_root: Path):
    """Any LeRobot policy works: a tiny built-in ACT on RGB + state."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    torch.manual_seed(0)
    cfg = ACTConfig(
        device="cpu",
        chunk_size=6,
        n_action_steps=6,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        pretrained_backbone_weights=None,
    )
    cfg.input_features = {
        "observation.images.global": PolicyFeature(FeatureType.VISUAL, (3, 36, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (20,)),
    }
    policy = make_policy(cfg, ds_meta=synth_meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=synth_meta.stats)
    ckpt = _save(policy, pre, post, tmp_path / "act")
    res = evaluate_checkpoint(ckpt, synth_root, repo_id="local/rise2_synth", episodes=[1, 2], frame_stride=8)
    _check(res, ckpt, 6)
    assert res["policy_type"] == "act" and res["num_frames"] == 6


@pytest.mark.slow
def test_evaluate_builtin_diffusion_checkpoint(tmp_path: Path, synth_meta, synth_root: Path):
    """The built-in Diffusion Policy (needs `diffusers`, an optional LeRobot extra) with 2 observation steps."""
    pytest.importorskip("diffusers")
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    torch.manual_seed(0)
    cfg = DiffusionConfig(
        device="cpu",
        n_obs_steps=2,
        horizon=8,
        n_action_steps=4,
        drop_n_last_frames=3,
        down_dims=(32, 64),
        diffusion_step_embed_dim=32,
        spatial_softmax_num_keypoints=8,
        pretrained_backbone_weights=None,
        use_group_norm=True,
        num_inference_steps=3,
    )
    cfg.input_features = {
        "observation.images.global": PolicyFeature(FeatureType.VISUAL, (3, 36, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (20,)),
    }
    policy = make_policy(cfg, ds_meta=synth_meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=synth_meta.stats)
    ckpt = _save(policy, pre, post, tmp_path / "diffusion")
    res = evaluate_checkpoint(ckpt, synth_root, repo_id="local/rise2_synth", episodes=[2], frame_stride=8)
    _check(res, ckpt, cfg.n_action_steps)
    assert res["policy_type"] == "diffusion"
