"""RISE-2 as published (issue 13): default network, point-cloud augmentation, action range, AMP, offline errors."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from lerobot_policy_rise2.configuration_rise2 import ACTION_RANGE_PRESETS, RISE2Config
from lerobot_policy_rise2.testing import make_batch, run_tiny_lerobot_train, tiny_config


def _policy(synth_meta, **overrides):
    from lerobot.policies.factory import make_policy

    return make_policy(tiny_config(**overrides), ds_meta=synth_meta)


def test_defaults_are_the_published_network():
    from lerobot_policy_rise2.diffusion import ConditionalUnet1D

    c = RISE2Config()
    assert c.transformer_type == "cross" and c.n_layers == 4 and c.d_model == 512 and c.dim_feedforward == 2048
    assert tuple(c.unet_down_dims) == (256, 512) and c.lora_patch_embed and c.lora_rank == 16
    assert c.point_aug and tuple(c.point_aug_translation_m) == (0.2,) * 3
    assert tuple(c.point_aug_rotation_deg) == (30,) * 3
    # The authors' normalisation boxes, larger than the crop boxes.
    assert c.translation_bounds == ((-0.9, -0.5, 0.45), (0.9, 0.65, 1.6))
    assert RISE2Config(workspace="teleop").translation_bounds == ((-0.9, -0.5, 0.6), (0.9, 0.75, 1.75))
    assert RISE2Config(action_range="workspace").translation_bounds == c.workspace_bounds
    # Head size of the authors' code (dual arm): 19.6 M parameters, Diffusion Policy's (256, 512, 1024): 72.6 M.
    n = sum(p.numel() for p in ConditionalUnet1D(20, 512, c.unet_down_dims, 5, 8, 256).parameters())
    assert abs(n / 1e6 - 19.6) < 0.05, n


@pytest.mark.parametrize("kind", ["cross", "self"])
def test_cross_attention_readout_sees_only_the_original_tokens(kind: str):
    """Cross: the readout query evolves against the fixed tokens (+ position on keys), then a LayerNorm.

    The reference runs the readout query alone (no point-token queries exist in it): equal for "cross",
    different for "self", where the point tokens themselves evolve and carry their position into the values.
    """
    from lerobot_policy_rise2.modeling_rise2 import ReadoutTransformer

    torch.manual_seed(0)
    tr = ReadoutTransformer(16, 2, 3, 32, 0.0, kind).eval()
    tokens, pos = torch.randn(2, 5, 16), torch.randn(2, 5, 16)
    pad = torch.tensor([[False] * 5, [False, False, False, True, True]])
    out = tr(tokens, pos, pad)
    B, T, D = tokens.shape
    mem = torch.cat([tokens, torch.zeros(B, 1, D)], 1)
    keys = mem + torch.cat([pos, tr.readout_pos.view(1, 1, D).expand(B, 1, D)], 1)
    key_pad = torch.cat([pad, torch.zeros(B, 1, dtype=torch.bool)], 1)
    q = torch.zeros(B, 1, D)
    for layer in tr.layers:
        a = layer.attn(q, keys, mem, key_padding_mask=key_pad, need_weights=False)[0]
        q = layer.norm1(q + a)
        q = layer.norm2(q + layer.ff(q))
    ref = nn.functional.layer_norm(q[:, 0], (D,), tr.norm.weight, tr.norm.bias) if kind == "cross" else q[:, 0]
    if kind == "cross":
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
        assert isinstance(tr.norm, nn.LayerNorm)
    else:
        assert (out - ref).abs().max() > 1e-2


def test_lora_adapts_the_patch_embedding():
    from lerobot_policy_rise2.dense import DinoV2Encoder

    for flag in (True, False):
        enc = DinoV2Encoder(tiny_config(lora_patch_embed=flag))
        names = [n for n, p in enc.named_parameters() if p.requires_grad and "patch_embeddings.projection" in n]
        assert bool(names) is flag, names
        if flag:
            assert any("lora_A" in n for n in names) and any("lora_B" in n for n in names)
            # frozen base weight, trainable adapters
            assert not enc.model.embeddings.patch_embeddings.projection.base_layer.weight.requires_grad


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion with b ~ R a + t."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1, 1, d]) @ u.T
    return R, cb - R @ ca


def test_point_augmentation_is_one_rigid_motion_of_points_references_and_actions(synth_root: Path, synth_meta):
    from lerobot_policy_rise2.augmentation import rot6d_rows_to_matrix
    from lerobot_policy_rise2.pointcloud import pooled_point_map

    policy = _policy(synth_meta)
    model = policy.model
    batch = make_batch(synth_root, policy.config.horizon, batch_size=3)
    depth, actions = batch[policy.config.depth_key], batch["action"]
    torch.manual_seed(5)
    p1, valid, m1, a1 = model.observe(depth, actions, augment=True)
    R, t, c = model.last_motion
    p0, valid0, m0, a0 = model.observe(depth, actions, augment=False)
    assert model.last_motion is None and torch.equal(a0, actions)
    assert torch.equal(m1, m0) and torch.equal(valid, valid0)  # cropped before the motion: same points kept
    refs0 = pooled_point_map(p0, valid, (4, 8)).double().numpy()
    refs1 = pooled_point_map(p1, valid, (4, 8)).double().numpy()
    lo, hi = model.tr_lo.numpy(), model.tr_hi.numpy()
    for b in range(3):
        v = valid[b].numpy()
        pa, pb = p0[b].double().numpy()[v], p1[b].double().numpy()[v]
        Rk, tk = _kabsch(pa, pb)
        assert np.abs(pa @ Rk.T + tk - pb).max() < 1e-4  # the point map moved rigidly
        angle = np.degrees(np.arccos(np.clip((np.trace(Rk) - 1) / 2, -1, 1)))
        assert 0.5 < angle < 60.0 and np.abs(tk).max() > 1e-3  # a real, bounded motion
        np.testing.assert_allclose(Rk, R[b].double().numpy(), atol=1e-5)
        # About the cloud centre: c -> c + t.
        np.testing.assert_allclose(Rk @ c[b].double().numpy() + tk, (c[b] + t[b]).double().numpy(), atol=1e-5)
        # Reference coordinates of the dense features: the same motion.
        ok = refs0[b, :, 2] < 100
        np.testing.assert_allclose(refs0[b, ok] @ Rk.T + tk, refs1[b, ok], atol=1e-4)
        # Actions: TCP positions and rotations by the same motion, gripper unchanged.
        g0 = a0[b].double().numpy().reshape(-1, 10)
        g1 = a1[b].double().numpy().reshape(-1, 10)
        np.testing.assert_allclose(g0[:, :3] @ Rk.T + tk, g1[:, :3], atol=1e-4)
        r0 = rot6d_rows_to_matrix(torch.from_numpy(g0[:, 3:9])).numpy()
        np.testing.assert_allclose((Rk @ r0)[:, :2, :].reshape(-1, 6), g1[:, 3:9], atol=1e-4)
        np.testing.assert_allclose(g0[:, 9], g1[:, 9])
        assert (g1[:, :3] >= lo - 1e-6).all() and (g1[:, :3] <= hi + 1e-6).all()  # targets stay reachable


def test_augmented_targets_stay_in_a_tight_box(synth_root: Path, synth_meta):
    """Draws that would leave the normalisation box are drawn again (else no motion): no target is lost."""
    policy = _policy(synth_meta)
    model = policy.model
    batch = make_batch(synth_root, policy.config.horizon, batch_size=4)
    xyz = batch["action"].reshape(4, -1, 10)[..., :3].reshape(-1, 3)
    model.tr_lo = xyz.min(0).values - 0.03  # 3 cm around the targets: most 0.2 m / 30 deg draws leave it
    model.tr_hi = xyz.max(0).values + 0.03
    torch.manual_seed(0)
    moved = 0
    for _ in range(10):
        _, _, _, a = model.observe(batch[policy.config.depth_key], batch["action"], augment=True)
        p = a.reshape(4, -1, 10)[..., :3]
        assert (p >= model.tr_lo - 1e-6).all() and (p <= model.tr_hi + 1e-6).all()
        moved += int((a - batch["action"]).abs().flatten(1).max(1).values.gt(1e-6).sum())
    assert moved > 0  # some draws were accepted: the box check is not "never augment"


def test_augmentation_is_training_only(synth_root: Path, synth_meta):
    torch.manual_seed(0)
    on = _policy(synth_meta)
    off = _policy(synth_meta, point_aug=False)
    off.load_state_dict(on.state_dict())
    batch = make_batch(synth_root, on.config.horizon, batch_size=2)
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    on.eval(), off.eval()
    noise = torch.randn(2, on.config.horizon, 20)
    a, b = on.predict_action_chunk(obs, noise=noise), off.predict_action_chunk(obs, noise=noise)
    assert torch.equal(a, b)
    torch.manual_seed(1)
    la = on.forward(batch)[0]
    torch.manual_seed(1)
    lb = off.forward(batch)[0]
    assert torch.equal(la, lb)  # eval-mode forward: no augmentation either
    on.train(), off.train()
    torch.manual_seed(1)
    la = on.forward(batch)[0]
    torch.manual_seed(1)
    lb = off.forward(batch)[0]
    assert not torch.allclose(la, lb)  # training: the motion changes what the network sees


class _OracleHead(nn.Module):
    """A diffusion head that always predicts the clean sample `x0` (prediction_type='sample')."""

    def __init__(self, x0: torch.Tensor) -> None:
        super().__init__()
        self.x0 = x0

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.x0.expand_as(x)


@pytest.mark.parametrize("mode", ["auto", "workspace"])
def test_target_outside_the_crop_box_is_reachable(synth_root: Path, synth_meta, mode: str):
    """A TCP 15 cm above the crop's far z (1.40 m) is generated exactly with the authors' box; the crop box
    (the old normalisation) clips DDIM's sample to the crop."""
    policy = _policy(synth_meta, prediction_type="sample", action_range=mode).eval()
    batch = make_batch(synth_root, policy.config.horizon, batch_size=1)
    target = batch["action"].clone()
    target[..., 2] = 1.55  # arm 0 z: outside the airexo crop box (z <= 1.40), inside its action box (<= 1.60)
    model = policy.model
    model.head = _OracleHead(model.normalize_actions(target))
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    out = policy.predict_action_chunk(obs)
    if mode == "auto":
        assert policy.config.translation_bounds == ACTION_RANGE_PRESETS["airexo"]
        torch.testing.assert_close(out, target, rtol=0, atol=2e-5)
    else:
        torch.testing.assert_close(out[..., 2], torch.full_like(out[..., 2], 1.40), rtol=0, atol=2e-5)


def test_dataset_action_range_contains_every_training_target(synth_meta):
    from lerobot_policy_rise2.modeling_rise2 import _action_xyz_range

    pol = _policy(synth_meta, workspace="custom", workspace_min=(-0.2, -0.2, 0.8), workspace_max=(0.2, 0.2, 1.0))
    lo, hi = np.asarray(pol.config.action_translation_min), np.asarray(pol.config.action_translation_max)
    amin, amax = _action_xyz_range(synth_meta.stats)
    np.testing.assert_allclose(lo, amin - 0.25, atol=1e-9)  # margin 5 cm + augmentation 20 cm
    np.testing.assert_allclose(hi, amax + 0.25, atol=1e-9)
    assert pol.model.tr_lo.tolist() == pytest.approx(lo.tolist()) and pol.model.tr_hi.tolist() == pytest.approx(
        hi.tolist()
    )
    assert amax[0] > 0.2  # a target outside this crop box, inside the normalisation box


def test_bf16_autocast_forward_backward(synth_root: Path, synth_meta):
    """The CPU AMP path (what lerobot-train --policy.use_amp=true runs): bf16 activations, float32 geometry."""
    policy = _policy(synth_meta).train()
    batch = make_batch(synth_root, policy.config.horizon, batch_size=2)
    seen = {}
    def hook(module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        seen.setdefault("dense", output.dtype)

    policy.model.dense_encoder.register_forward_hook(hook)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = policy.forward(batch)
    loss.backward()
    assert seen["dense"] == torch.bfloat16 and loss.dtype == torch.float32 and torch.isfinite(loss)
    grads = [p.grad for p in policy.get_optim_params() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    policy.eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = policy.predict_action_chunk({k: v for k, v in batch.items() if k.startswith("observation.")})
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


@pytest.mark.slow
def test_lerobot_train_with_amp_on_cpu(tmp_path: Path, synth_root: Path):
    """`lerobot-train --policy.use_amp=true` on a CPU (bf16 autocast) trains a step and saves a checkpoint."""
    out_dir = tmp_path / "train"
    # one optimiser step under autocast is the point; bf16 on a CPU is slow
    res = run_tiny_lerobot_train(synth_root, out_dir, 1, "--policy.use_amp=true")
    assert res.returncode == 0, (res.stdout[-3000:], res.stderr[-5000:])
    conf = json.loads((out_dir / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert conf["use_amp"] is True
    losses = [float(x) for x in __import__("re").findall(r"loss:([\d.]+)", res.stdout + res.stderr)]
    assert losses and all(np.isfinite(losses))


def _no_network(*args, **kwargs):
    raise AssertionError(f"network access attempted: {args}")


def test_missing_dinov2_weight_offline_is_one_line(monkeypatch: pytest.MonkeyPatch):
    from lerobot_policy_rise2.dense import DinoV2Encoder, MissingBackboneWeightsError

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(socket, "create_connection", _no_network)
    cfg = tiny_config(dense_weights="rise2-tests/certainly-not-cached")
    t0 = time.perf_counter()
    with pytest.raises(MissingBackboneWeightsError) as e:
        DinoV2Encoder(cfg)
    assert time.perf_counter() - t0 < 10.0
    msg = str(e.value)
    assert "\n" not in msg and "'rise2-tests/certainly-not-cached'" in msg and "HF_HUB_OFFLINE=1" in msg
    assert "--policy.dense_weights=null" in msg and "--policy.dense_weights=<" in msg


def test_missing_dinov2_weight_without_network_is_one_line(monkeypatch: pytest.MonkeyPatch):
    """No offline flag, no network: one connection probe, then the same one line (no hub retry loop)."""
    from transformers import Dinov2Model

    from lerobot_policy_rise2 import dense

    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    probes = []

    def refuse(addr, timeout=None):
        probes.append(addr)
        raise OSError("network is unreachable")

    def cached_only(source, local_files_only=False, **kw):
        assert local_files_only, "a download was attempted although the hub is unreachable"
        raise OSError("not cached")

    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(Dinov2Model, "from_pretrained", staticmethod(cached_only))
    with pytest.raises(dense.MissingBackboneWeightsError) as e:
        dense.DinoV2Encoder(tiny_config(dense_weights="default"))
    msg = str(e.value)
    assert len(probes) == 1 and "\n" not in msg and "'facebook/dinov2-base'" in msg and "unreachable" in msg
    assert "--policy.dense_weights=null" in msg


def test_missing_resnet_weight_offline_is_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    from lerobot_policy_rise2.dense import MissingBackboneWeightsError, ResNet18Encoder

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(socket, "create_connection", _no_network)
    old = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path))  # an empty torch hub cache
    try:
        with pytest.raises(MissingBackboneWeightsError) as e:
            ResNet18Encoder(tiny_config(dense_backbone="resnet18", dense_weights="default", image_resize_wh=None))
    finally:
        torch.hub.set_dir(old)
    msg = str(e.value)
    assert "\n" not in msg and "ResNet18_Weights.IMAGENET1K_V1" in msg and "--policy.dense_weights=null" in msg
