"""RISE2Policy through LeRobot's factory: discovery, construction from dataset metadata, training, inference,
save/load."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_policy_rise2.testing import make_batch, run_tiny_lerobot_train, tiny_config


@pytest.mark.slow
def test_plugin_discovered_by_lerobot_factory():
    """A fresh interpreter finds `rise2` only through LeRobot's third-party plugin discovery."""
    code = """
from lerobot.configs.policies import PreTrainedConfig
assert "rise2" not in PreTrainedConfig.get_known_choices()
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
assert "rise2" in PreTrainedConfig.get_known_choices()
from lerobot.policies.factory import get_policy_class, make_policy_config, _make_processors_from_policy_config
cls = get_policy_class("rise2")
assert cls.__name__ == "RISE2Policy" and cls.__module__ == "lerobot_policy_rise2.modeling_rise2", cls
cfg = make_policy_config("rise2", device="cpu")
assert type(cfg).__name__ == "RISE2Config"
pre, post = _make_processors_from_policy_config(cfg)
print("OK", cls.__module__)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK lerobot_policy_rise2.modeling_rise2" in out.stdout


def test_make_policy_reads_dataset_meta(synth_root: Path, synth_meta):
    from lerobot.policies.factory import make_policy

    cfg = tiny_config()
    policy = make_policy(cfg, ds_meta=synth_meta)
    airexo = json.loads((synth_root / "meta" / "airexo.json").read_text())["camera"]
    assert cfg.camera_K == airexo["K"] and (cfg.camera_width, cfg.camera_height) == (64, 36)
    assert cfg.depth_key == "observation.images.global_depth" and cfg.rgb_key == "observation.images.global"
    assert cfg.depth_unit == "mm"
    assert policy.model.action_dim == 20
    # Without a dataset, intrinsics given in the config are enough.
    from lerobot_policy_rise2.modeling_rise2 import RISE2Policy

    cfg2 = tiny_config(camera_K=airexo["K"], camera_width=64, camera_height=36)
    cfg2.input_features, cfg2.output_features = cfg.input_features, cfg.output_features
    RISE2Policy(cfg2)
    assert cfg2.depth_key == cfg.depth_key and cfg2.depth_unit == "mm"  # resolved from the feature shapes


def test_depth_unit_auto_detects_metres(synth_root: Path):
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_policy

    ds = LeRobotDataset("local/rise2_synth", root=synth_root, depth_output_unit="m")
    cfg = tiny_config()
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert cfg.depth_unit == "m" and policy.model.depth_scale == 1.0
    d_m = ds[3]["observation.images.global_depth"]
    assert 0.5 < float(d_m.max()) < 2.0


def test_forward_and_select_action_loop(synth_root: Path, synth_meta):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = tiny_config()
    policy = make_policy(cfg, ds_meta=synth_meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=synth_meta.stats)
    batch = pre(make_batch(synth_root, cfg.horizon, batch_size=2))
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and info["num_tokens"] > 0
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (2,)
    loss.backward()
    assert any(p.grad is not None for p in policy.model.sparse_encoder.parameters())
    assert any(p.grad is not None for p in policy.model.dense_encoder.parameters() if p.requires_grad)

    policy.eval()
    calls = []
    original = policy.predict_action_chunk

    def counting(b, noise=None):
        calls.append(1)
        return original(b, noise=noise)

    policy.predict_action_chunk = counting
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    actions = [post(policy.select_action(obs)) for _ in range(cfg.n_action_steps + 1)]
    assert all(a.shape == (2, 20) for a in actions)
    assert len(calls) == 2  # one chunk per n_action_steps actions
    chunk = original(obs)
    assert chunk.shape == (2, cfg.horizon, 20)
    xyz = chunk.view(2, cfg.horizon, 2, 10)[..., :3]
    # clipped DDIM stays in the action normalisation box (resolved at construction, here the "airexo" one)
    lo, hi = (torch.tensor(v) for v in policy.config.translation_bounds)
    assert policy.config.translation_bounds == ((-0.9, -0.5, 0.45), (0.9, 0.65, 1.6))
    assert torch.all(xyz >= lo - 1e-4) and torch.all(xyz <= hi + 1e-4)

    policy.predict_action_chunk = original
    policy.config.temporal_ensemble_coeff = 0.01
    policy.reset()
    a = policy.select_action(obs)
    assert a.shape == (2, 20)
    policy.config.temporal_ensemble_coeff = None


@pytest.mark.slow
def test_tiny_policy_overfits_one_batch(synth_root: Path, synth_meta):
    """Loss on a fixed batch (fixed noise and steps for the measurement) falls at least 10x."""
    from lerobot.policies.factory import make_policy

    torch.manual_seed(0)
    # No augmentation: the same batch must stay the same batch (the random rigid motions move its targets).
    cfg = tiny_config(dropout=0.0, color_jitter_prob=0.0, prediction_type="sample", point_aug=False)
    policy = make_policy(cfg, ds_meta=synth_meta)
    batch = make_batch(synth_root, cfg.horizon, batch_size=2)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3, weight_decay=0.0)

    def fixed_loss() -> float:
        state = torch.random.get_rng_state()
        torch.manual_seed(123)
        with torch.no_grad():
            value = policy.forward(batch)[0].item()
        torch.random.set_rng_state(state)
        return value

    first = fixed_loss()
    for _ in range(40):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = fixed_loss()
    assert last <= first / 10, (first, last)



@pytest.mark.slow
def test_sampled_chunk_lands_on_the_overfitted_actions(synth_root: Path, synth_meta):
    """Training and inference agree: after overfitting one batch, DDIM sampling (clipping, un-normalisation,
    the timestep schedule) returns that batch's own action chunk. A training-only check cannot see a sampler
    that diverges from the training objective; this one fails if it does.

    ``prediction_type="sample"``: epsilon prediction needs far more than a test's budget before its samples
    mean anything (on this batch its fixed-noise loss is still ~1.0 after 300 steps, for LeRobot's U-Net too).
    """
    from lerobot.policies.factory import make_policy

    torch.manual_seed(0)
    cfg = tiny_config(dropout=0.0, color_jitter_prob=0.0, prediction_type="sample", point_aug=False)
    policy = make_policy(cfg, ds_meta=synth_meta)
    batch = make_batch(synth_root, cfg.horizon, batch_size=2)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3, weight_decay=0.0)
    for _ in range(60):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    with torch.no_grad():
        chunk = policy.predict_action_chunk(obs)
    target = batch["action"][:, : chunk.shape[1]]
    per_arm = (chunk - target).abs().view(*chunk.shape[:2], -1, 10)
    spread_m = target.view(*target.shape[:2], -1, 10)[..., :3].std().item()
    assert spread_m > 0.2  # the targets differ: predicting their mean would fail below
    assert per_arm[..., :3].mean().item() < 0.1 * spread_m, per_arm[..., :3].mean().item()
    assert per_arm[..., 3:9].mean().item() < 0.1  # rot6d entries lie in [-1, 1]
    assert per_arm[..., 9].mean().item() < 0.01  # gripper width (m)

def test_save_load_roundtrip_identical_actions(tmp_path: Path, synth_root: Path, synth_meta):
    from lerobot.policies.factory import make_policy

    from lerobot_policy_rise2.modeling_rise2 import RISE2Policy

    torch.manual_seed(0)
    cfg = tiny_config()
    policy = make_policy(cfg, ds_meta=synth_meta)
    # A few steps so that batch-norm statistics and weights differ from their initial values.
    batch = make_batch(synth_root, cfg.horizon, batch_size=2)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    for _ in range(2):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.save_pretrained(tmp_path / "ckpt")
    # The checkpoint must not need the original backbone weights: point them somewhere that does not exist.
    conf = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert conf["type"] == "rise2" and conf["camera_K"] == cfg.camera_K
    conf["dense_weights"] = str(tmp_path / "does-not-exist")
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(conf))

    loaded = RISE2Policy.from_pretrained(tmp_path / "ckpt")
    policy.eval()
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    torch.manual_seed(7)
    a = policy.predict_action_chunk(obs)
    torch.manual_seed(7)
    b = loaded.predict_action_chunk(obs)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    sd_a, sd_b = policy.state_dict(), loaded.state_dict()
    assert sd_a.keys() == sd_b.keys()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)


@pytest.mark.slow
def test_lerobot_train_two_steps(tmp_path: Path, synth_root: Path):
    """`lerobot-train --policy.type=rise2` runs 2 steps, writes a checkpoint that loads and acts."""
    out_dir = tmp_path / "train"
    res = run_tiny_lerobot_train(synth_root, out_dir, 2)
    assert res.returncode == 0, (res.stdout[-3000:], res.stderr[-5000:])
    ckpt = out_dir / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").exists() and (ckpt / "config.json").exists()

    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_rise2.modeling_rise2 import RISE2Policy

    policy = RISE2Policy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    batch = pre(make_batch(synth_root, policy.config.horizon, batch_size=1))
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    assert post(policy.select_action(obs)).shape == (1, 20)
