"""ControlNet-guided Stable Diffusion for the robot render (AirExo-2, Appendix A.3), on ``diffusers``.

A library: it knows models, tensors and frame geometry, nothing of episodes or the pipeline.
:mod:`stages.refine` drives it frame by frame at inference; :mod:`controlnet` trains with it.

* **Models** come from local folders in diffusers' layout (``unet/``, ``vae/``, ``text_encoder/``,
  ``tokenizer/``, ``scheduler/`` of a Stable Diffusion 1.5 checkout; a ControlNet folder with its
  ``config.json``). Nothing is downloaded; a missing folder is an :class:`InputError` naming it.
  :func:`tiny_models` builds the same architecture tiny and random (tests, CPU demos).
* **Geometry** (:class:`FrameFit`): frames keep their aspect ratio. They are scaled (optionally)
  to a working short side and padded at the bottom/right to the multiple the UNet needs, never
  squashed to a square; the same fit is used for training pairs and for inference.
* **Sampling** (:class:`ControlNetSampler`): classifier-free guidance, DDPM (the paper's) or DDIM.
  For video, every frame of an episode starts from the *same* initial noise and, with DDPM, draws the
  same per-step noise; and at each step the frame's latent is blended with its predecessor's latent
  at the same step, so consecutive frames agree on what they do not have to change.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from schemas.errors import InputError

PAPER_PROMPT = (
    "robotic arms, dual arm, industrial robotic manipulator, metallic silver color, mechanical joints, precise "
    "mechanical details, gripper end effector, high-quality photo, photorealistic, clear and sharp details"
)
"""The paper's fixed prompt for its dual-arm Flexiv platform (Appendix A.3)."""

REFINE_META = "airexo_refine.json"
"""Written next to a trained ControlNet's config.json by ``python -m tools.controlnet train``: the working
resolution, conditioning channels and prompt it was trained with (inference defaults to them)."""
BASE_PARTS = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")
SCHEDULERS = ("ddpm", "ddim")


# ── models ──────────────────────────────────────────────────────────

@dataclass
class DiffusionModels:
    """The parts of a Stable Diffusion checkpoint, plus (optionally) a ControlNet."""

    tokenizer: Any
    text_encoder: Any
    vae: Any
    unet: Any
    scheduler_config: dict[str, Any]
    controlnet: Any = None

    @property
    def vae_scale_factor(self) -> int:
        """Pixels per latent cell (8 for SD 1.5)."""
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def size_multiple(self) -> int:
        """Frame sizes must be multiples of this (latent downsampled once per UNet level but the last)."""
        return self.vae_scale_factor * 2 ** (len(self.unet.config.down_block_types) - 1)

    @property
    def conditioning_channels(self) -> int:
        """3 (render RGB) or 4 (render RGB + robot mask), as the ControlNet was built."""
        if self.controlnet is None:
            raise ValueError("no ControlNet loaded")
        return int(self.controlnet.config.conditioning_channels)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> DiffusionModels:
        """Move every network (in place) and return self."""
        for net in (self.text_encoder, self.vae, self.unet, self.controlnet):
            if net is not None:
                net.to(device=device, dtype=dtype)
        return self

    def save_base(self, path: str | Path) -> Path:
        """Write the base model (not the ControlNet) in diffusers' layout, loadable by :func:`load_base`."""
        from diffusers import DDPMScheduler

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        _quiet_loading()
        self.unet.save_pretrained(path / "unet")
        self.vae.save_pretrained(path / "vae")
        self.text_encoder.save_pretrained(path / "text_encoder")
        self.tokenizer.save_pretrained(path / "tokenizer")
        DDPMScheduler.from_config(self.scheduler_config).save_pretrained(path / "scheduler")
        # what diffusers' own StableDiffusionPipeline.from_pretrained looks for
        index = {"_class_name": "StableDiffusionPipeline", "unet": ["diffusers", "UNet2DConditionModel"],
                 "vae": ["diffusers", "AutoencoderKL"], "text_encoder": ["transformers", "CLIPTextModel"],
                 "tokenizer": ["transformers", "CLIPTokenizer"], "scheduler": ["diffusers", "DDPMScheduler"],
                 "safety_checker": [None, None], "feature_extractor": [None, None],
                 "requires_safety_checker": False}
        (path / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")
        return path


def _quiet_loading() -> None:
    """No per-file progress bars in the pipeline's log (they are noise in a multi-episode run)."""
    import diffusers.utils.logging as diffusers_logging
    import transformers.utils.logging as transformers_logging

    diffusers_logging.disable_progress_bar()
    transformers_logging.disable_progress_bar()


def _require_dir(path: Path, what: str) -> None:
    if not path.is_dir():
        raise InputError(f"{what} not found (a local folder in diffusers' layout is needed; nothing is "
                         "downloaded)", file=path)


def load_base(path: str | Path) -> DiffusionModels:
    """The Stable Diffusion parts from a local folder (e.g. a copy of ``stable-diffusion-v1-5``)."""
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    root = Path(path).expanduser()
    _require_dir(root, "base model folder")
    _quiet_loading()
    for part in BASE_PARTS:
        _require_dir(root / part, f"base model part {part!r}")
    try:
        return DiffusionModels(
            tokenizer=CLIPTokenizer.from_pretrained(root / "tokenizer"),
            text_encoder=CLIPTextModel.from_pretrained(root / "text_encoder").eval(),
            vae=AutoencoderKL.from_pretrained(root / "vae").eval(),
            unet=UNet2DConditionModel.from_pretrained(root / "unet").eval(),
            scheduler_config=dict(DDPMScheduler.load_config(root / "scheduler")),
        )
    except (OSError, ValueError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot load the base model: {exc}".replace("\n", " "), file=root) from None


def load_controlnet(path: str | Path) -> Any:
    """A ControlNet saved with ``save_pretrained`` (our training's ``controlnet/`` folder, or any diffusers one)."""
    from diffusers import ControlNetModel

    root = Path(path).expanduser()
    _require_dir(root, "ControlNet folder")
    _quiet_loading()
    if not (root / "config.json").is_file():
        raise InputError("not a diffusers ControlNet folder: config.json missing", file=root)
    try:
        return ControlNetModel.from_pretrained(root).eval()
    except (OSError, ValueError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot load the ControlNet: {exc}".replace("\n", " "), file=root) from None


def read_refine_meta(controlnet_dir: str | Path) -> dict[str, Any]:
    """The ``airexo_refine.json`` of a ControlNet folder ({} for a ControlNet trained elsewhere)."""
    path = Path(controlnet_dir) / REFINE_META
    return json.loads(path.read_text()) if path.is_file() else {}


def controlnet_from_unet(unet: Any, vae_scale_factor: int = 8, conditioning_channels: int = 4) -> Any:
    """A new ControlNet initialised from the base UNet's encoder (the ControlNet paper's recipe).

    Its hint encoder downsamples the condition image to the latent grid: one stride-2 stage per
    factor of 2 in ``vae_scale_factor`` (SD 1.5's (16, 32, 96, 256) for 8x).
    """
    from diffusers import ControlNetModel

    n = int(round(math.log2(vae_scale_factor))) + 1
    channels = (16, 32, 96, 256, 256)[:n]
    return ControlNetModel.from_unet(unet, conditioning_channels=conditioning_channels,
                                     conditioning_embedding_out_channels=channels)


SD15_SCHEDULER_CONFIG: dict[str, Any] = {
    "num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear",
    "prediction_type": "epsilon", "clip_sample": False, "set_alpha_to_one": False, "steps_offset": 1}
"""Stable Diffusion 1.5's noise schedule (for models built from configs rather than loaded)."""


def byte_level_tokenizer() -> Any:
    """A CLIP tokenizer over single byte-level symbols (no merges): tokenises any text, needs no download."""
    from transformers import CLIPTokenizer

    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    symbols = [chr(b) for b in printable] + [chr(256 + k) for k in range(256 - len(printable))]
    vocab: dict[str, int] = {}
    for suffix in ("", "</w>"):
        for s in symbols:
            vocab[s + suffix] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[])


def tiny_models(seed: int = 0, conditioning_channels: int | None = 4, width: int = 32) -> DiffusionModels:
    """SD-1.5-shaped models, tiny and random: an 8x VAE with 4 latent channels, a two-level UNet with
    cross-attention, a CLIP text encoder and a byte-level tokenizer; ``conditioning_channels=None``: no
    ControlNet. Built offline from configs, for tests and CPU demos of the real code paths."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(seed)
    tokenizer = byte_level_tokenizer()
    text_cfg = CLIPTextConfig(hidden_size=width, intermediate_size=2 * width, num_attention_heads=4,
                              num_hidden_layers=2, vocab_size=len(tokenizer), max_position_embeddings=77,
                              bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                              pad_token_id=tokenizer.eos_token_id)
    text_encoder = CLIPTextModel(text_cfg).eval()
    # 4 levels: an 8x VAE like SD's, so latents of a 640x360 frame stay 80x45 (attention is quadratic in them)
    vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1, norm_num_groups=8,
                        block_out_channels=(8, 8, width // 2, width),
                        down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4).eval()
    unet = UNet2DConditionModel(sample_size=32, in_channels=4, out_channels=4, layers_per_block=1, norm_num_groups=8,
                                block_out_channels=(width, 2 * width), cross_attention_dim=width, attention_head_dim=4,
                                down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                up_block_types=("UpBlock2D", "CrossAttnUpBlock2D")).eval()
    models = DiffusionModels(tokenizer, text_encoder, vae, unet, dict(SD15_SCHEDULER_CONFIG))
    if conditioning_channels is not None:
        models.controlnet = controlnet_from_unet(unet, models.vae_scale_factor, conditioning_channels).eval()
    return models


def make_scheduler(name: str, config: dict[str, Any]) -> Any:
    """A fresh sampling scheduler of the checkpoint's noise schedule (each sampler owns its own state)."""
    from diffusers import DDIMScheduler, DDPMScheduler

    if name == "ddpm":
        return DDPMScheduler.from_config(config)
    if name == "ddim":
        return DDIMScheduler.from_config(config)
    raise InputError(f"unknown scheduler {name!r}; expected one of {SCHEDULERS}", key="controlnet.scheduler")


@torch.no_grad()
def encode_prompt(models: DiffusionModels, prompts: Sequence[str], device: torch.device | str) -> torch.Tensor:
    """(len(prompts), 77, D) text embeddings (the last hidden state, as SD 1.5 uses).

    Prompts are padded / truncated to the text encoder's positions (77 for CLIP), not to the
    tokenizer's ``model_max_length``, which a tokenizer built in memory leaves unset."""
    tok = models.tokenizer(list(prompts), padding="max_length",
                           max_length=models.text_encoder.config.max_position_embeddings, truncation=True,
                           return_tensors="pt")
    dtype = next(models.text_encoder.parameters()).dtype
    return models.text_encoder(tok.input_ids.to(device)).last_hidden_state.to(dtype)


# ── frame geometry ──────────────────────────────────────────────────

@dataclass(frozen=True)
class FrameFit:
    """How an (H, W) frame maps onto the model's grid: scale, then pad bottom/right (aspect kept).

    ``short_side``: the working resolution's short side in pixels (0 = the frame's own size).
    """

    height: int
    width: int
    scaled_height: int
    scaled_width: int
    padded_height: int
    padded_width: int

    @classmethod
    def for_frame(cls, height: int, width: int, multiple: int, short_side: int = 0) -> FrameFit:
        """The fit of an (height, width) frame onto multiples of ``multiple``."""
        scale = 1.0 if short_side <= 0 else short_side / min(height, width)
        sh, sw = max(1, round(height * scale)), max(1, round(width * scale))
        return cls(height, width, sh, sw, math.ceil(sh / multiple) * multiple, math.ceil(sw / multiple) * multiple)

    def to_model(self, images: np.ndarray, interpolation: str = "area", pad: str = "zero") -> np.ndarray:
        """(B, H, W, C) -> (B, padded_H, padded_W, C), same dtype. ``pad``: ``zero`` or ``edge``."""
        import cv2

        images = np.asarray(images)
        if (self.scaled_height, self.scaled_width) != (self.height, self.width):
            flag = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}[interpolation]
            resized = [cv2.resize(im, (self.scaled_width, self.scaled_height), interpolation=flag) for im in images]
            images = np.stack([r.reshape(self.scaled_height, self.scaled_width, -1) for r in resized])
        ph, pw = self.padded_height - self.scaled_height, self.padded_width - self.scaled_width
        if ph or pw:
            mode = "constant" if pad == "zero" else "edge"
            images = np.pad(images, ((0, 0), (0, ph), (0, pw), (0, 0)), mode=mode)
        return images

    def from_model(self, images: np.ndarray) -> np.ndarray:
        """(B, padded_H, padded_W, C) -> (B, H, W, C): crop the padding, scale back."""
        import cv2

        crop = np.asarray(images)[:, : self.scaled_height, : self.scaled_width]
        if (self.scaled_height, self.scaled_width) == (self.height, self.width):
            return np.ascontiguousarray(crop)
        out = [cv2.resize(im, (self.width, self.height), interpolation=cv2.INTER_LINEAR) for im in crop]
        return np.stack([o.reshape(self.height, self.width, -1) for o in out])


def condition_pixels(render_rgb: np.ndarray, robot_mask: np.ndarray, channels: int) -> np.ndarray:
    """(B, H, W, channels) uint8: the render's RGB, plus the robot mask as 0/255 when channels == 4.

    Training pairs store these and inference fits them the same way (``FrameFit.to_model`` on uint8),
    so the ControlNet sees at inference exactly the kind of condition it was trained on."""
    rgb = np.asarray(render_rgb, dtype=np.uint8)
    if channels == 3:
        return rgb
    if channels == 4:
        mask = np.asarray(robot_mask, dtype=bool).astype(np.uint8) * np.uint8(255)
        return np.concatenate([rgb, mask[..., None]], axis=-1)
    raise ValueError(f"a ControlNet conditioned on {channels} channels is not supported (3: RGB, 4: RGB + mask)")


def condition_images(render_rgb: np.ndarray, robot_mask: np.ndarray, channels: int) -> np.ndarray:
    """(B, H, W, channels) float32 in [0, 1]: :func:`condition_pixels` scaled."""
    return condition_pixels(render_rgb, robot_mask, channels).astype(np.float32) / 255.0


def to_tensor(images: np.ndarray, device: torch.device | str, dtype: torch.dtype) -> torch.Tensor:
    """(B, H, W, C) numpy -> (B, C, H, W) tensor."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(images, -1, 1))).to(device=device, dtype=dtype)


# ── sampling ────────────────────────────────────────────────────────

class ControlNetSampler:
    """Generates frames from condition images with a base model + ControlNet (no state between calls
    except what the caller passes: the episode's initial noise and the previous frame's trajectory)."""

    def __init__(self, models: DiffusionModels, prompt: str = PAPER_PROMPT, negative_prompt: str = "",
                 steps: int = 50, guidance_scale: float = 9.0, scheduler: str = "ddpm",
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                 conditioning_scale: float = 1.0) -> None:
        if models.controlnet is None:
            raise ValueError("the sampler needs a ControlNet")
        if steps < 1:
            raise InputError(f"steps must be >= 1, got {steps}", key="controlnet.steps")
        self.models, self.steps, self.guidance_scale = models, int(steps), float(guidance_scale)
        self.scheduler_name, self.device, self.dtype = scheduler, torch.device(device), dtype
        self.conditioning_scale = float(conditioning_scale)
        make_scheduler(scheduler, models.scheduler_config)  # fail early on a bad name
        emb = encode_prompt(models, [negative_prompt, prompt], self.device)
        self._uncond, self._cond = emb[:1], emb[1:]
        self.latent_scale = float(getattr(models.vae.config, "scaling_factor", 0.18215))

    @property
    def use_guidance(self) -> bool:
        return self.guidance_scale > 1.0

    def initial_noise(self, fit: FrameFit, seed: int) -> torch.Tensor:
        """(1, C, h, w) initial latent noise for a fit, reproducible from ``seed`` (shared by an episode's frames)."""
        f = self.models.vae_scale_factor
        shape = (1, self.models.unet.config.in_channels, fit.padded_height // f, fit.padded_width // f)
        return torch.randn(shape, generator=torch.Generator("cpu").manual_seed(seed), dtype=torch.float32)

    @torch.no_grad()
    def sample(
        self,
        condition: torch.Tensor,
        noise: torch.Tensor,
        seed: int | Sequence[int] = 0,
        blend: float = 0.0,
        blend_until: float = 1.0,
        previous: list[torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Generate a batch of consecutive frames.

        condition: (B, C, H, W) in [0, 1]; noise: (1 or B, c, h, w) initial latents (expanded to B);
        seed: the per-step DDPM noise, drawn identically for every frame (or one seed per frame:
        independent noise, the ablation); blend: weight of the
        previous frame's latent at each step, applied during the first ``blend_until`` of the steps;
        previous: the latent trajectory (one tensor per step) of the frame before this batch.
        Returns images (B, 3, H, W) in [0, 1] and this batch's last frame's trajectory.
        """
        m = self.models
        b = condition.shape[0]
        sched = make_scheduler(self.scheduler_name, m.scheduler_config)
        sched.set_timesteps(self.steps, device=self.device)
        latents = noise.to(self.device, torch.float32).expand(b, -1, -1, -1).clone()
        latents = latents * float(getattr(sched, "init_noise_sigma", 1.0))
        cond = condition.to(self.device, self.dtype)
        text = self._cond.expand(b, -1, -1)
        if self.use_guidance:
            text = torch.cat([self._uncond.expand(b, -1, -1), text])
            cond = torch.cat([cond, cond])
        seeds = [int(seed)] * b if isinstance(seed, int) else [int(x) for x in seed]
        if len(seeds) != b:
            raise ValueError(f"{len(seeds)} seeds for {b} frames")
        gens = [torch.Generator("cpu").manual_seed(x) for x in seeds]
        step_kwargs: dict[str, Any] = {"generator": gens} if self.scheduler_name == "ddpm" else {"eta": 0.0}
        n_blend = int(round(blend_until * len(sched.timesteps))) if blend > 0 else 0
        trajectory: list[torch.Tensor] = []
        for k, t in enumerate(sched.timesteps):
            x = torch.cat([latents, latents]) if self.use_guidance else latents
            x = sched.scale_model_input(x, t).to(self.dtype)
            down, mid = m.controlnet(x, t, encoder_hidden_states=text, controlnet_cond=cond,
                                     conditioning_scale=self.conditioning_scale, return_dict=False)
            eps = m.unet(x, t, encoder_hidden_states=text, down_block_additional_residuals=down,
                         mid_block_additional_residual=mid, return_dict=False)[0].float()
            if self.use_guidance:
                e_u, e_c = eps.chunk(2)
                eps = e_u + self.guidance_scale * (e_c - e_u)
            latents = sched.step(eps, t, latents, **step_kwargs, return_dict=False)[0]
            if k < n_blend:
                # chained through the batch: frame j leans on frame j-1 as already blended at this step
                prev = previous[k].to(latents) if previous is not None and k < len(previous) else None
                rows = []
                for j in range(b):
                    cur = latents[j]
                    ref = prev if j == 0 else rows[-1]
                    rows.append(cur if ref is None else (1.0 - blend) * cur + blend * ref)
                latents = torch.stack(rows)
            trajectory.append(latents[-1].detach().clone())
        images = m.vae.decode((latents / self.latent_scale).to(self.dtype), return_dict=False)[0]
        return ((images.float() + 1.0) / 2.0).clamp(0.0, 1.0), trajectory


# ── training step (shared by controlnet/ and the tests) ─────────────

def freeze_base(models: DiffusionModels) -> None:
    """Only the ControlNet learns: the UNet, VAE and text encoder get no gradients (the ControlNet recipe)."""
    for net in (models.unet, models.vae, models.text_encoder):
        net.requires_grad_(False)
        net.eval()


def training_loss(models: DiffusionModels, target: torch.Tensor, condition: torch.Tensor, text: torch.Tensor,
                  noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None,
                  noise_scheduler: Any = None) -> torch.Tensor:
    """The ControlNet objective: predict the noise (or v) added to the real frame's latents.

    target: (B, 3, H, W) real frames in [0, 1]; condition: (B, C, H, W) in [0, 1]; text: (B, 77, D).
    ``noise`` / ``timesteps`` may be fixed (tests); otherwise drawn.
    """
    from diffusers import DDPMScheduler

    sched = noise_scheduler or DDPMScheduler.from_config(models.scheduler_config)
    scale = float(getattr(models.vae.config, "scaling_factor", 0.18215))
    with torch.no_grad():
        latents = models.vae.encode(target * 2.0 - 1.0).latent_dist.sample() * scale
    b = latents.shape[0]
    noise = torch.randn_like(latents) if noise is None else noise.to(latents)
    if timesteps is None:
        timesteps = torch.randint(0, sched.config.num_train_timesteps, (b,), device=latents.device)
    noisy = sched.add_noise(latents, noise, timesteps)
    down, mid = models.controlnet(noisy, timesteps, encoder_hidden_states=text, controlnet_cond=condition,
                                  return_dict=False)
    pred = models.unet(noisy, timesteps, encoder_hidden_states=text, down_block_additional_residuals=down,
                       mid_block_additional_residual=mid, return_dict=False)[0]
    if sched.config.prediction_type == "v_prediction":
        goal = sched.get_velocity(latents, noise, timesteps)
    else:
        goal = noise
    return torch.nn.functional.mse_loss(pred.float(), goal.float())


def pick_device(name: str = "auto") -> torch.device:
    """``auto``: CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def pick_dtype(name: str, device: torch.device) -> torch.dtype:
    """``auto``: fp16 on CUDA (the paper's setting for SD 1.5 inference), fp32 on CPU."""
    if name == "auto":
        return torch.float16 if device.type == "cuda" else torch.float32
    table = {"fp32": torch.float32, "float32": torch.float32, "fp16": torch.float16, "float16": torch.float16,
             "bf16": torch.bfloat16, "bfloat16": torch.bfloat16}
    if name not in table:
        raise InputError(f"unknown dtype {name!r}; expected auto, fp32, fp16 or bf16", key="controlnet.dtype")
    return table[name]
