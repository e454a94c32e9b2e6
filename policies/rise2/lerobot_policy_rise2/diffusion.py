"""Diffusion head: a DDIM noise schedule (no diffusers dependency) and Diffusion Policy's 1-D conditional U-Net."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


def make_betas(schedule: str, num_steps: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> Tensor:
    """Beta schedules with the same definitions as diffusers' DDPM/DDIM schedulers (float64)."""
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float64)
    if schedule == "scaled_linear":
        return torch.linspace(beta_start**0.5, beta_end**0.5, num_steps, dtype=torch.float64) ** 2
    if schedule == "squaredcos_cap_v2":

        def alpha_bar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), 0.999) for i in range(num_steps)]
        return torch.tensor(betas, dtype=torch.float64)
    raise ValueError(f"unknown beta schedule {schedule!r}")


class DDIMSchedule:
    """Deterministic DDIM (eta = 0) with "leading" timestep spacing and `set_alpha_to_one`, as in diffusers.

    Training uses `add_noise` with t ~ U{0..T-1}; sampling runs `num_inference_steps` steps
    t = (n-1)k, ..., k, 0 with k = T // n.
    """

    def __init__(
        self,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        prediction_type: str = "epsilon",
        clip_sample: bool = True,
        clip_sample_range: float = 1.0,
    ) -> None:
        self.num_train_timesteps = num_train_timesteps
        betas = make_betas(beta_schedule, num_train_timesteps, beta_start, beta_end)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)
        self.prediction_type = prediction_type
        self.clip_sample = clip_sample
        self.clip_sample_range = clip_sample_range

    def timesteps(self, num_inference_steps: int) -> list[int]:
        step = self.num_train_timesteps // num_inference_steps
        return [i * step for i in reversed(range(num_inference_steps))]

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        ac = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype).view(-1, *([1] * (x0.dim() - 1)))
        return ac.sqrt() * x0 + (1 - ac).sqrt() * noise

    def step(self, model_output: Tensor, t: int, sample: Tensor, num_inference_steps: int) -> Tensor:
        """One DDIM update x_t -> x_{t - T/n}."""
        prev_t = t - self.num_train_timesteps // num_inference_steps
        a_t = float(self.alphas_cumprod[t])
        a_prev = float(self.alphas_cumprod[prev_t]) if prev_t >= 0 else 1.0
        if self.prediction_type == "epsilon":
            x0 = (sample - math.sqrt(1 - a_t) * model_output) / math.sqrt(a_t)
            eps = model_output
        else:
            x0 = model_output
            eps = (sample - math.sqrt(a_t) * x0) / math.sqrt(1 - a_t)
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        return math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal diffusion-step embedding (B,) -> (B, dim)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1))
    arg = t.float()[:, None] * freq[None]
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int, kernel: int, n_groups: int) -> None:
        super().__init__(
            nn.Conv1d(in_ch, out_ch, kernel, padding=kernel // 2), nn.GroupNorm(n_groups, out_ch), nn.Mish()
        )


class CondResBlock1d(nn.Module):
    """Two conv blocks with FiLM (scale and bias) conditioning after the first, plus a residual path."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.block0 = Conv1dBlock(in_ch, out_ch, kernel, n_groups)
        self.block1 = Conv1dBlock(out_ch, out_ch, kernel, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.residual = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()
        self.out_ch = out_ch

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.block0(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(h * scale + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's CNN noise predictor: (B, T, A) noisy actions, (B,) steps, (B, G) condition -> (B, T, A)."""

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 256,
    ) -> None:
        super().__init__()
        self.step_embed_dim = step_embed_dim
        self.step_mlp = nn.Sequential(
            nn.Linear(step_embed_dim, 4 * step_embed_dim), nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim)
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = [action_dim, *down_dims]
        n = len(down_dims)
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == n - 1
            self.down.append(
                nn.ModuleList(
                    [
                        CondResBlock1d(a, b, cond_dim, kernel_size, n_groups),
                        CondResBlock1d(b, b, cond_dim, kernel_size, n_groups),
                        nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([CondResBlock1d(mid, mid, cond_dim, kernel_size, n_groups) for _ in range(2)])
        self.up = nn.ModuleList()
        rev = list(reversed(down_dims))
        for a, b in zip(rev[:-1], rev[1:], strict=True):
            self.up.append(
                nn.ModuleList(
                    [
                        CondResBlock1d(2 * a, b, cond_dim, kernel_size, n_groups),
                        CondResBlock1d(b, b, cond_dim, kernel_size, n_groups),
                        nn.ConvTranspose1d(b, b, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, x: Tensor, t: Tensor, global_cond: Tensor) -> Tensor:
        h = x.transpose(1, 2)
        cond = torch.cat([self.step_mlp(timestep_embedding(t, self.step_embed_dim)), global_cond], dim=-1)
        skips = []
        for res0, res1, down in self.down:
            h = res1(res0(h, cond), cond)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, cond)
        for res0, res1, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res1(res0(h, cond), cond)
            h = up(h)
        return self.final(h).transpose(1, 2)


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor | None) -> Tensor:
    """Per-sample MSE (B,), optionally ignoring rows where `mask` (B, T) is False."""
    err = F.mse_loss(pred, target, reduction="none").mean(dim=-1)  # (B, T)
    if mask is None:
        return err.mean(dim=-1)
    m = mask.to(err.dtype)
    return (err * m).sum(-1) / m.sum(-1).clamp(min=1.0)
