"""Shapes and behaviour of every RISE-2 module."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lerobot_policy_rise2 import WORKSPACE_PRESETS, RISE2Config
from lerobot_policy_rise2.dense import DenseEncoder
from lerobot_policy_rise2.diffusion import ConditionalUnet1D, DDIMSchedule, make_betas
from lerobot_policy_rise2.modeling_rise2 import ReadoutTransformer, TemporalEnsembler
from lerobot_policy_rise2.pointcloud import (
    INVALID_COORD_M,
    crop_mask,
    depth_to_points,
    pooled_point_map,
    resize_depth,
    scale_intrinsics,
    voxelize,
)
from lerobot_policy_rise2.testing import TINY, tiny_config


def project(K: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    uvw = K @ p
    return uvw[:2] / uvw[2]


def test_workspace_presets_are_the_papers():
    assert WORKSPACE_PRESETS["teleop"] == ((-0.70, -0.30, 0.90), (0.70, 0.55, 1.55))
    assert WORKSPACE_PRESETS["airexo"] == ((-0.70, -0.30, 0.75), (0.70, 0.45, 1.40))


def test_scale_intrinsics_maps_pixel_regions():
    K = torch.tensor([[600.0, 0, 639.5], [0, 600.0, 359.5], [0, 0, 1]])
    K2 = scale_intrinsics(K, (1280, 720), (640, 360))
    p = torch.tensor([0.1, -0.05, 1.2])
    uv, uv2 = project(K, p), project(K2, p)
    # Pixel-centre model: u' + 0.5 = (u + 0.5) * s.
    torch.testing.assert_close(uv2 + 0.5, (uv + 0.5) * 0.5)


def test_depth_backprojection_and_crop_and_voxelize():
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 17.5], [0, 0, 1]])
    depth = torch.full((2, 36, 64), 1.0)
    depth[1, :, :32] = 0.0  # invalid half
    pts = depth_to_points(depth, K)
    assert pts.shape == (2, 36, 64, 3)
    uv = project(K, pts[0, 10, 20])
    torch.testing.assert_close(uv, torch.tensor([20.0, 10.0]))
    lo, hi = WORKSPACE_PRESETS["airexo"]
    m = crop_mask(pts, lo, hi, depth > 0)
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    manual = (pts >= lo_t).all(-1) & (pts <= hi_t).all(-1) & (depth > 0)
    assert torch.equal(m, manual) and m[0].any() and not m[1, :, :32].any()
    coords, mean, count = voxelize(pts, m, 0.005)
    assert coords.shape[1] == 4 and mean.shape == (coords.shape[0], 3)
    assert int(count.sum()) == int(m.sum())
    np.testing.assert_array_equal(torch.floor(mean / 0.005).long().numpy(), coords[:, 1:].numpy())
    ref = pooled_point_map(pts, depth > 0, (4, 8))
    assert ref.shape == (2, 32, 3)
    assert torch.all(ref[1].view(4, 8, 3)[:, :4] == INVALID_COORD_M)
    assert resize_depth(depth[:, None], (32, 18)).shape == (2, 1, 18, 32)


@pytest.mark.parametrize("backbone", ["dinov2", "resnet18"])
def test_dense_encoders(backbone: str):
    extra = {"image_resize_wh": (64, 32)} if backbone == "dinov2" else {"image_resize_wh": (96, 64)}
    cfg = tiny_config(dense_backbone=backbone, **extra)
    enc = DenseEncoder(cfg)
    out = enc(torch.rand(2, 3, 36, 64))
    expect = (4, 8) if backbone == "dinov2" else (2, 3)
    assert out.shape == (2, TINY["dense_out_dim"], *expect)
    trainable = {n for n, p in enc.named_parameters() if p.requires_grad}
    if backbone == "dinov2":
        backbone_trainable = {n for n in trainable if n.startswith("backbone.model.")}
        assert backbone_trainable and all("lora_" in n for n in backbone_trainable)
        assert cfg.dense_backbone_config_json is not None
    else:
        assert any(n.startswith("backbone.body.") for n in trainable)


def test_dense_encoder_rebuilds_from_stored_architecture():
    cfg = tiny_config()
    a = DenseEncoder(cfg)
    b = DenseEncoder(cfg, load_weights=False)
    b.load_state_dict(a.state_dict())
    x = torch.rand(1, 3, 36, 64)
    a.eval(), b.eval()
    torch.testing.assert_close(a(x), b(x))


@pytest.mark.parametrize("kind", ["cross", "self"])
def test_transformer_masks(kind: str):
    torch.manual_seed(0)
    tr = ReadoutTransformer(16, 2, 2, 32, 0.0, kind).eval()
    tokens, pos = torch.randn(2, 5, 16), torch.randn(2, 5, 16)
    pad = torch.tensor([[False] * 5, [False, False, True, True, True]])
    out = tr(tokens, pos, pad)
    assert out.shape == (2, 16) and torch.isfinite(out).all()
    # Padded tokens do not influence the readout.
    t2 = tokens.clone()
    t2[1, 3:] += 100.0
    torch.testing.assert_close(tr(t2, pos, pad)[1], out[1])
    # Every token influences it.
    t3 = tokens.clone()
    t3[0, 4] += 1.0
    assert not torch.allclose(tr(t3, pos, pad)[0], out[0])
    # A sample without any token still gives a finite readout.
    assert torch.isfinite(tr(tokens, pos, torch.ones(2, 5, dtype=torch.bool))).all()


def test_unet_shapes():
    net = ConditionalUnet1D(20, 32, (32, 64, 64), 5, 8, 16)
    x = torch.randn(3, 20, 20)
    assert net(x, torch.tensor([0, 5, 99]), torch.randn(3, 32)).shape == x.shape


def test_ddim_oracle_recovers_sample():
    """With an oracle noise prediction, deterministic DDIM maps x_T back to x_0 at any step count."""
    sched = DDIMSchedule(100, "squaredcos_cap_v2", clip_sample=False)
    x0 = torch.rand(2, 8, 4) * 1.6 - 0.8
    eps = torch.randn_like(x0)
    for n in (20, 7, 1):
        ts = sched.timesteps(n)
        assert ts[0] == (n - 1) * (100 // n) and ts[-1] == 0 and len(ts) == n
        x = sched.add_noise(x0, eps, torch.full((2,), ts[0]))
        for t in ts:
            a = sched.alphas_cumprod[t]
            oracle = (x - a.sqrt() * x0) / (1 - a).sqrt()
            x = sched.step(oracle.float(), t, x, n)
        torch.testing.assert_close(x, x0, rtol=1e-4, atol=1e-4)
    betas = make_betas("squaredcos_cap_v2", 100)
    assert betas.shape == (100,) and float(betas.max()) <= 0.999 and float(betas.min()) > 0
    assert math.isclose(float(make_betas("linear", 10, 1e-4, 0.02)[-1]), 0.02)


def test_temporal_ensembler_weights():
    ens = TemporalEnsembler(0.5, horizon=3)
    c1 = torch.arange(3.0).view(1, 3, 1)  # predicts 0, 1, 2
    c2 = torch.full((1, 3, 1), 10.0)
    assert ens.update(c1).item() == 0.0
    w0, w1 = 1.0, math.exp(-0.5)
    assert abs(ens.update(c2).item() - (w0 * 1.0 + w1 * 10.0) / (w0 + w1)) < 1e-6
    ens.update(c2)
    out = ens.update(c2)  # c1 has expired after `horizon` steps
    assert abs(out.item() - 10.0) < 1e-6


def test_config_validation():
    with pytest.raises(ValueError):
        RISE2Config(device="cpu", n_obs_steps=2)
    with pytest.raises(ValueError):
        RISE2Config(device="cpu", workspace="custom")
    with pytest.raises(ValueError):
        RISE2Config(device="cpu", aligner_mlp=(100, 256, 256))
    with pytest.raises(ValueError):
        RISE2Config(device="cpu", dense_backbone="resnet18", dense_finetune="lora")
    cfg = RISE2Config(device="cpu", workspace="teleop", workspace_max=(0.7, 0.55, 2.0))
    assert cfg.workspace_bounds == ((-0.70, -0.30, 0.90), (0.7, 0.55, 2.0))
    assert cfg.resolved_image_resize_wh == (448, 252) and cfg.resolved_dense_finetune == "lora"
    assert RISE2Config(device="cpu", dense_backbone="resnet18").resolved_image_resize_wh == (640, 360)
    assert cfg.action_delta_indices == list(range(20)) and cfg.observation_delta_indices is None


def test_ddim_matches_diffusers_if_installed():
    diffusers = pytest.importorskip("diffusers")
    ref = diffusers.DDIMScheduler(
        num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type="epsilon",
    )
    ref.set_timesteps(20)
    ours = DDIMSchedule(100, "squaredcos_cap_v2", clip_sample=True)
    assert [int(t) for t in ref.timesteps] == ours.timesteps(20)
    torch.testing.assert_close(ours.alphas_cumprod.float(), ref.alphas_cumprod.float())
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 8, 4, generator=g)
    x_ref = x.clone()
    for t in ours.timesteps(20):
        eps = torch.randn(2, 8, 4, generator=g) * 0.5 + 0.1 * x
        x_ref = ref.step(eps, t, x_ref).prev_sample
        x = ours.step(eps, t, x, 20)
    torch.testing.assert_close(x, x_ref, rtol=1e-4, atol=1e-5)
