"""Train the ControlNet refiner on robot play pairs (AirExo-2 Appendix A.3), with ``diffusers``.

The ControlNet is initialised from the base model's UNet encoder; UNet, VAE and text encoder stay
frozen. Defaults are the paper's (batch 88, learning rate 1e-5, AdamW, its fixed prompt) and
diffusers' ControlNet recipe otherwise (noise prediction, uniform timesteps). The text embedding is
computed once (one prompt). Checkpoints are plain diffusers folders, loadable by
``ControlNetModel.from_pretrained`` and by ``refine: controlnet``:

    OUT/pairs/                        the fitted training pairs (re-used by --resume)
    OUT/checkpoint-<step>/controlnet/ every ``checkpoint_every`` steps (+ optimizer.pt, state.json)
    OUT/controlnet/                   the final ControlNet (+ airexo_refine.json: how it was trained)
    OUT/train_log.jsonl               step, loss, seconds
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from render import diffusion as dm
from schemas.errors import InputError

REFINE_META = dm.REFINE_META


@dataclass(frozen=True)
class TrainOptions:
    """steps: optimiser steps; batch_size: frames per step (the paper's 88), split into micro-batches of
    ``micro_batch`` (0 = all at once) with gradients accumulated; lr: AdamW learning rate (1e-5);
    short_side: working resolution's short side (0 = the frames' own; aspect kept, padded);
    conditioning_channels: 4 = render RGB + robot mask, 3 = RGB; frame_stride / max_pairs: which play
    frames become pairs; mixed_precision: ``auto`` = bf16 autocast on CUDA, none on CPU."""

    steps: int = 2000
    batch_size: int = 88
    micro_batch: int = 0
    lr: float = 1e-5
    weight_decay: float = 1e-2
    short_side: int = 512
    conditioning_channels: int = 4
    prompt: str = dm.PAPER_PROMPT
    frame_stride: int = 1
    max_pairs: int = 0
    checkpoint_every: int = 500
    seed: int = 0
    device: str = "auto"
    mixed_precision: str = "auto"
    gradient_checkpointing: bool = False
    init_controlnet: str = ""
    log_every: int = 10


@dataclass
class TrainResult:
    """Where the ControlNet went and how the loss went."""

    controlnet_dir: Path
    steps: int
    pairs: int
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0


def save_controlnet(controlnet: torch.nn.Module, folder: Path, meta: dict) -> Path:
    """``save_pretrained`` into a temporary sibling, then rename: a crash never leaves half a checkpoint."""
    import shutil
    import uuid

    folder = Path(folder)
    tmp = folder.parent / f".{folder.name}.tmp-{uuid.uuid4().hex[:8]}"
    net = getattr(controlnet, "_orig_mod", controlnet)
    net.save_pretrained(tmp)
    (tmp / REFINE_META).write_text(json.dumps(meta, indent=2) + "\n")
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder


def _latest_checkpoint(out: Path) -> Path | None:
    found = sorted(out.glob("checkpoint-*/state.json"))
    return found[-1].parent if found else None


def train_controlnet(play: Sequence[str | Path], base: str | Path | dm.DiffusionModels, out: str | Path,
                     options: TrainOptions | None = None, resume: bool = False,
                     log: bool = True) -> TrainResult:
    """Train a ControlNet for ``base`` (a local SD 1.5 folder, or models in memory) on ``play`` datasets."""
    from tools.controlnet.pairs import build_pairs

    opts = options or TrainOptions()
    if opts.steps < 1 or opts.batch_size < 1:
        raise InputError("steps and batch_size must be >= 1", key="train")
    t0 = time.perf_counter()
    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(opts.seed)
    rng = np.random.default_rng(opts.seed)
    device = dm.pick_device(opts.device)
    amp = (opts.mixed_precision == "bf16" or (opts.mixed_precision == "auto" and device.type == "cuda"))

    models = base if isinstance(base, dm.DiffusionModels) else dm.load_base(base)
    start_step = 0
    checkpoint = _latest_checkpoint(out) if resume else None
    if checkpoint is not None:
        models.controlnet = dm.load_controlnet(checkpoint / "controlnet")
        start_step = int(json.loads((checkpoint / "state.json").read_text())["step"])
    elif opts.init_controlnet:
        models.controlnet = dm.load_controlnet(opts.init_controlnet)
    elif models.controlnet is None:
        models.controlnet = dm.controlnet_from_unet(models.unet, models.vae_scale_factor, opts.conditioning_channels)
    channels = int(models.controlnet.config.conditioning_channels)

    pairs_dir = out / "pairs"
    if resume and (pairs_dir / "pairs.json").is_file():
        meta = json.loads((pairs_dir / "pairs.json").read_text())
        cond_all = np.memmap(pairs_dir / "condition.u8", np.uint8, "r", shape=tuple(meta["condition_shape"]))
        target_all = np.memmap(pairs_dir / "target.u8", np.uint8, "r", shape=tuple(meta["target_shape"]))
        frame_hw = tuple(meta["frame"])
    else:
        pairs = build_pairs(play, pairs_dir, models.size_multiple, channels, opts.short_side, opts.frame_stride,
                            opts.max_pairs)
        cond_all, target_all, frame_hw = pairs.condition, pairs.target, (pairs.frame_height, pairs.frame_width)
    n_pairs = int(cond_all.shape[0])
    if log:
        print(f"[controlnet] {n_pairs} pairs of {cond_all.shape[2]}x{cond_all.shape[1]} (from {frame_hw[1]}x"
              f"{frame_hw[0]} frames), device {device}{', bf16 autocast' if amp else ''}", flush=True)

    models.to(device)
    dm.freeze_base(models)
    models.controlnet.train()
    if opts.gradient_checkpointing:
        models.controlnet.enable_gradient_checkpointing()
        models.unet.enable_gradient_checkpointing()
    params = [p for p in models.controlnet.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    if checkpoint is not None and (checkpoint / "optimizer.pt").is_file():
        optimizer.load_state_dict(torch.load(checkpoint / "optimizer.pt", map_location=device))
    text = dm.encode_prompt(models, [opts.prompt], device)
    micro = opts.micro_batch if 0 < opts.micro_batch < opts.batch_size else opts.batch_size
    meta = {"short_side": opts.short_side, "frame": list(frame_hw), "conditioning_channels": channels,
            "prompt": opts.prompt, "trained_steps": 0, "pairs": n_pairs, "options": asdict(opts)}

    result = TrainResult(out / "controlnet", start_step, n_pairs)
    log_file = (out / "train_log.jsonl").open("a")
    try:
        for step in range(start_step + 1, opts.steps + 1):
            idx = rng.choice(n_pairs, size=opts.batch_size, replace=n_pairs < opts.batch_size)
            optimizer.zero_grad(set_to_none=True)
            total = 0.0
            for lo in range(0, len(idx), micro):
                part = np.sort(idx[lo:lo + micro])
                cond = dm.to_tensor(np.asarray(cond_all[part], np.float32) / 255.0, device, torch.float32)
                target = dm.to_tensor(np.asarray(target_all[part], np.float32) / 255.0, device, torch.float32)
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                    loss = dm.training_loss(models, target, cond, text.expand(len(part), -1, -1))
                (loss * (len(part) / len(idx))).backward()
                total += float(loss.detach()) * len(part) / len(idx)
            optimizer.step()
            result.losses.append(total)
            result.steps = step
            log_file.write(json.dumps({"step": step, "loss": total,
                                       "seconds": round(time.perf_counter() - t0, 3)}) + "\n")
            if log and (step % max(1, opts.log_every) == 0 or step == opts.steps):
                print(f"[controlnet] step {step}/{opts.steps} loss {total:.4f}", flush=True)
            if opts.checkpoint_every and step % opts.checkpoint_every == 0 and step < opts.steps:
                ck = out / f"checkpoint-{step:06d}"
                ck.mkdir(exist_ok=True)
                save_controlnet(models.controlnet, ck / "controlnet", {**meta, "trained_steps": step})
                torch.save(optimizer.state_dict(), ck / "optimizer.pt")
                (ck / "state.json").write_text(json.dumps({"step": step}) + "\n")
    finally:
        log_file.close()
    models.controlnet.eval()
    save_controlnet(models.controlnet, result.controlnet_dir, {**meta, "trained_steps": result.steps})
    result.seconds = time.perf_counter() - t0
    if log:
        print(f"[controlnet] wrote {result.controlnet_dir} ({result.steps} steps, {result.seconds:.1f} s)", flush=True)
    return result
