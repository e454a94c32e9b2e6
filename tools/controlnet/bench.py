"""Time and memory of the diffusion refiner per frame, on whatever device is here.

``python -m tools.controlnet bench [--full-size] [--short-side 512] [--steps 2] [--batch 1]``: builds the
models from configs with random weights (compute and memory do not depend on the weights' values),
runs the real :class:`render.diffusion.ControlNetSampler` on 640x360 frames and reports seconds per
denoising step (classifier-free guidance included), the VAE decode, the extrapolation to the paper's
50 steps, and peak memory; with ``--train``, also seconds per training sample (forward + backward
through the frozen UNet + AdamW step of the ControlNet, at the same grid). ``--full-size`` is SD
1.5's architecture (UNet 860 M parameters, its
ControlNet, the 8x VAE, CLIP ViT-L text encoder); without it, the tiny test models.
"""

from __future__ import annotations

import json
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from render import diffusion as dm


def full_size_models(seed: int = 0) -> dm.DiffusionModels:
    """Stable Diffusion 1.5's architecture (configs as published), randomly initialised, + a 4-channel ControlNet."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(seed)
    tokenizer = dm.byte_level_tokenizer()
    text_encoder = CLIPTextModel(CLIPTextConfig(hidden_size=768, intermediate_size=3072, num_attention_heads=12,
                                                num_hidden_layers=12, vocab_size=49408, max_position_embeddings=77,
                                                projection_dim=768)).eval()
    vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2,
                        block_out_channels=(128, 256, 512, 512), down_block_types=("DownEncoderBlock2D",) * 4,
                        up_block_types=("UpDecoderBlock2D",) * 4, sample_size=512).eval()
    unet = UNet2DConditionModel(sample_size=64, cross_attention_dim=768, attention_head_dim=8,
                                block_out_channels=(320, 640, 1280, 1280), layers_per_block=2).eval()
    models = dm.DiffusionModels(tokenizer, text_encoder, vae, unet, dict(dm.SD15_SCHEDULER_CONFIG))
    models.controlnet = dm.controlnet_from_unet(unet, models.vae_scale_factor, 4).eval()
    return models


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench(full_size: bool = False, short_side: int = 512, steps: int = 2, batch: int = 1, device: str = "auto",
          dtype: str = "auto", height: int = 360, width: int = 640, train: bool = False) -> dict[str, Any]:
    """Measure the sampler on ``batch`` frames of ``height`` x ``width``; returns the numbers (see module doc)."""
    dev = dm.pick_device(device)
    dt = dm.pick_dtype(dtype, dev)
    t0 = time.perf_counter()
    models = (full_size_models() if full_size else dm.tiny_models()).to(dev, dt)
    build_s = time.perf_counter() - t0
    params = {name: sum(p.numel() for p in getattr(models, name).parameters())
              for name in ("unet", "controlnet", "vae", "text_encoder")}
    fit = dm.FrameFit.for_frame(height, width, models.size_multiple, short_side)
    sampler = dm.ControlNetSampler(models, steps=steps, guidance_scale=9.0, device=dev, dtype=dt)
    rng = np.random.default_rng(0)
    render = rng.integers(0, 256, (batch, height, width, 3), dtype=np.uint8)
    mask = np.ones((batch, height, width), bool)
    cond = dm.to_tensor(fit.to_model(dm.condition_pixels(render, mask, 4)), dev, dt) / 255.0
    noise = sampler.initial_noise(fit, 0)
    sampler.sample(cond, noise)  # warm-up (kernels, allocator)
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    sampler.sample(cond, noise)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    total_s = time.perf_counter() - t0
    # the decode alone, to split the total into per-step and fixed parts
    f = models.vae_scale_factor
    lat = torch.randn(batch, 4, fit.padded_height // f, fit.padded_width // f, device=dev, dtype=dt)
    t0 = time.perf_counter()
    with torch.no_grad():
        models.vae.decode(lat)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    decode_s = time.perf_counter() - t0
    step_s = max(total_s - decode_s, 0.0) / steps
    out = {
        "device": str(dev) + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else
                              f" ({torch.get_num_threads()} threads)"),
        "dtype": str(dt).replace("torch.", ""), "models": "sd15-architecture (random weights)" if full_size else "tiny",
        "parameters_m": {k: round(v / 1e6, 1) for k, v in params.items()},
        "frame": [width, height], "model_grid": [fit.padded_width, fit.padded_height], "batch": batch,
        "steps_timed": steps, "build_s": round(build_s, 2),
        "seconds_per_step_per_frame": round(step_s / batch, 4),
        "decode_seconds_per_frame": round(decode_s / batch, 4),
        "seconds_per_frame_at_50_steps": round((50 * step_s + decode_s) / batch, 3),
    }
    if train:
        out.update(_bench_train(models, fit, batch, dev))
    out["peak_rss_mb"] = round(peak_rss_mb(), 1)
    if dev.type == "cuda":
        out["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(dev) / 2**20, 1)
    return out


def _bench_train(models: dm.DiffusionModels, fit: dm.FrameFit, batch: int, dev: torch.device) -> dict[str, Any]:
    """Seconds per training sample: fp32 ControlNet (bf16 autocast on CUDA), frozen base, AdamW; 1 warm-up step."""
    models.to(dev, torch.float32)
    dm.freeze_base(models)
    models.controlnet.train()
    opt = torch.optim.AdamW(models.controlnet.parameters(), lr=1e-5)
    text = dm.encode_prompt(models, [dm.PAPER_PROMPT], dev).expand(batch, -1, -1)
    target = torch.rand(batch, 3, fit.padded_height, fit.padded_width, device=dev)
    cond = torch.rand(batch, 4, fit.padded_height, fit.padded_width, device=dev)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dev.type == "cuda"):
            loss = dm.training_loss(models, target, cond, text)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return {"train_batch": batch, "train_seconds_per_sample": round(times[-1] / batch, 3)}


def main(args: Any) -> int:
    result = bench(args.full_size, args.short_side, args.steps, args.batch, args.device, args.dtype, train=args.train)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0
