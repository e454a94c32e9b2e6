"""Tiny RISE-2 configurations and batches for tests, CI and quick experiments on a CPU."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

from .configuration_rise2 import RISE2Config

#: A RISE-2 small enough for CPU tests (random-initialised DINOv2, 64x36 depth, 8-32 channels).
TINY: dict[str, Any] = {
    "depth_resize_wh": (64, 36),
    "dense_weights": None,
    "dino_hidden_size": 32,
    "dino_num_layers": 2,
    "dino_num_heads": 2,
    "dino_patch_size": 8,
    "image_resize_wh": (64, 32),
    "dense_out_dim": 16,
    "lora_rank": 4,
    "lora_alpha": 4.0,
    "sparse_init_dim": 8,
    "sparse_planes": (8, 16, 16, 16),
    "sparse_out_dim": 16,
    "aligner_mlp": (32, 32, 32),
    "aligner_planes": (32, 32, 32, 32),
    "d_model": 32,
    "n_heads": 2,
    "n_layers": 2,
    "dim_feedforward": 64,
    "unet_down_dims": (32, 64),
    "diffusion_step_embed_dim": 32,
    "max_num_tokens": 64,
    "horizon": 8,
    "n_action_steps": 4,
    "num_inference_steps": 5,
    "scheduler_warmup_steps": 0,
}


def tiny_cli_args(prefix: str = "--policy.") -> list[str]:
    """TINY as `lerobot-train` command-line overrides."""
    out = []
    for k, v in TINY.items():
        if v is None:
            v = "null"
        elif isinstance(v, tuple):
            v = "[" + ",".join(str(x) for x in v) + "]"
        out.append(f"{prefix}{k}={v}")
    return out


def tiny_config(**overrides: Any) -> RISE2Config:
    """A CPU-sized RISE2Config (TINY plus `overrides`)."""
    return RISE2Config(device="cpu", **{**TINY, **overrides})


def make_batch(root: Path, horizon: int, batch_size: int = 4, start: int = 0) -> dict[str, torch.Tensor]:
    """A training batch as lerobot-train builds it (float RGB in [0, 1], depth in mm, action chunk)."""
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rise2_synth", root=root, delta_timestamps={"action": [i / 10 for i in range(horizon)]})
    items = [ds[start + i * 7] for i in range(batch_size)]
    return {k: torch.stack([it[k] for it in items]) for k, v in items[0].items() if isinstance(v, torch.Tensor)}


def run_tiny_lerobot_train(dataset_root: Path, out_dir: Path, steps: int, *extra: str,
                           timeout_s: float = 900) -> subprocess.CompletedProcess[str]:
    """`lerobot-train --policy.type=rise2` with the TINY config on a CPU, offline, one thread, batch 2,
    saving at the last step; ``extra`` overrides are appended. Returns the finished process (not checked)."""
    cmd = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--policy.type=rise2",
        "--dataset.repo_id=local/rise2_synth",
        f"--dataset.root={dataset_root}",
        "--policy.device=cpu",
        "--env_eval_freq=0",
        "--policy.push_to_hub=false",
        f"--steps={steps}",
        "--batch_size=2",
        "--num_workers=0",
        f"--save_freq={steps}",
        "--log_freq=1",
        f"--output_dir={out_dir}",
        *tiny_cli_args(),
        *extra,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
