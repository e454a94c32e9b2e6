"""Image adaptor, step 3: make the rendered robot look like it belongs in the recorded scene.

The paper refines the render with a ControlNet-guided Stable Diffusion model trained on robot play
data: :class:`ControlNetRefiner` (``refine: controlnet``, local weights, :mod:`render.diffusion`;
trained with ``python -m tools.controlnet train``). The default is a **classical harmonisation** that
follows the camera, not a learned appearance:

* *exposure*: the render's brightness is scaled with the scene's mean luminance relative to the
  episode's first frame, so auto-exposure drifts and lighting changes during an episode carry over
  to the robot as they would to a real one;
* *colour cast*: a fraction of the scene's grey-world colour cast is applied to the robot (a warm
  lamp makes a grey robot warm), clamped, because grey-world also mistakes a wooden table for a warm
  light;
* both are smoothed over time so the robot does not flicker when the human leaves the frame.

``mask-only`` paints the robot as a flat silhouette (the Shadow-style variant, for ablations), and
``none`` keeps the shaded render as is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import cv2
import numpy as np

from schemas.errors import InputError

_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
_SAMPLE_STEP = 4  # scene statistics on every 4th pixel each way: 16x cheaper, same means


class Refiner(Protocol):
    """Turns the rendered robot into the robot drawn in the frame (only pixels in ``robot_mask`` matter)."""

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class HarmoniseConfig:
    """exposure_strength: 0 = fixed render brightness, 1 = follow the scene's exposure changes fully.
    cast_strength: fraction of the grey-world cast applied; max_cast: clamp on each channel gain
    (relative); smoothing: EMA factor of the gains between frames (0 = no smoothing)."""

    exposure_strength: float = 1.0
    cast_strength: float = 0.25
    max_cast: float = 0.08
    smoothing: float = 0.8


class Harmoniser:
    """Classical colour/exposure harmonisation (default refiner); one per episode, frames in order."""

    def __init__(self, config: HarmoniseConfig | None = None) -> None:
        self.config = config or HarmoniseConfig()
        self._ref_luma: float | None = None
        self._gain: np.ndarray | None = None

    def gains(self, scene_rgb: np.ndarray, robot_mask: np.ndarray) -> np.ndarray:
        """Per-channel gains (3,) for this frame from the scene outside the robot, smoothed over time."""
        cfg = self.config
        sub = scene_rgb[::_SAMPLE_STEP, ::_SAMPLE_STEP].reshape(-1, 3).astype(np.float32)
        keep = ~robot_mask[::_SAMPLE_STEP, ::_SAMPLE_STEP].reshape(-1)
        if keep.sum() < 16:
            return self._gain if self._gain is not None else np.ones(3, dtype=np.float32)
        mean = sub[keep].mean(axis=0) + 1e-3
        luma = float(mean @ _LUMA)
        if self._ref_luma is None:
            self._ref_luma = luma
        exposure = (luma / self._ref_luma) ** cfg.exposure_strength
        cast = 1.0 + np.clip(cfg.cast_strength * (mean / luma - 1.0), -cfg.max_cast, cfg.max_cast)
        cast /= float(cast @ _LUMA)  # a cast changes hue, not brightness
        gain = (exposure * cast).astype(np.float32)
        if self._gain is not None and cfg.smoothing > 0:
            gain = cfg.smoothing * self._gain + (1.0 - cfg.smoothing) * gain
        self._gain = gain.astype(np.float32)
        return self._gain

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        gain = self.gains(scene_rgb, robot_mask)
        if np.allclose(gain, 1.0, atol=1e-3):
            return robot_rgb
        # per-channel lookup table over the whole render: black (no robot) stays black, and a LUT is
        # ~50x cheaper than gathering the robot's pixels into float
        levels = np.arange(256, dtype=np.float32)[:, None] * gain[None, :]
        lut = np.clip(levels + 0.5, 0, 255).astype(np.uint8).reshape(256, 1, 3)
        return cv2.LUT(np.ascontiguousarray(robot_rgb), lut)


class MaskOnly:
    """The robot as a flat silhouette of one colour (ablation: geometry without appearance)."""

    def __init__(self, color_rgb: tuple[int, int, int] = (0, 0, 0)) -> None:
        self.color = np.asarray(color_rgb, dtype=np.uint8)

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        out = np.array(robot_rgb, copy=True)
        out[robot_mask] = self.color
        return out


class NoRefine:
    """The shaded render unchanged."""

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        return robot_rgb


@dataclass(frozen=True)
class ControlNetConfig:
    """Options of ``refine: controlnet`` (the ``controlnet:`` mapping of dataset.yaml's ``visual:``).

    base_model: local Stable Diffusion 1.5 folder in diffusers' layout; controlnet: local ControlNet
    folder (``python -m tools.controlnet train``'s ``controlnet/``). Relative paths in dataset.yaml are
    relative to it. steps / guidance_scale / scheduler: the paper's 50 DDPM steps at guidance 9.0.
    short_side: working resolution's short side in px (0 = as the ControlNet was trained, from its
    ``airexo_refine.json``, else the frame's own; -1 = the frame's own), aspect ratio kept and padded
    to the UNet's multiple; prompt: "" = as trained, else the paper's. seed: the episode's shared
    initial (and per-step) noise; shared_noise: False draws each frame's noise independently (the
    official code's behaviour, kept as an ablation: it flickers). blend:
    weight of the previous frame's latent at each of the first ``blend_until`` of the steps (0 = off).
    batch_size: frames per UNet call. device / dtype: ``auto`` = CUDA + fp16 when present, else CPU +
    fp32; compile: ``torch.compile`` the UNet and ControlNet (``auto`` = on CUDA only).
    """

    base_model: str = ""
    controlnet: str = ""
    prompt: str = ""  # "" = the paper's prompt (render.diffusion.PAPER_PROMPT)
    negative_prompt: str = ""
    steps: int = 50
    guidance_scale: float = 9.0
    scheduler: str = "ddpm"
    conditioning_scale: float = 1.0
    short_side: int = 0
    seed: int = 0
    shared_noise: bool = True
    blend: float = 0.3
    blend_until: float = 0.7
    batch_size: int = 4
    device: str = "auto"
    dtype: str = "auto"
    compile: str = "auto"

    WEIGHT_KEYS = ("base_model", "controlnet")
    """The options that name weight folders (resolved as paths, checked, fingerprinted)."""

    def check_weights(self) -> None:
        """InputError naming the option (and the path) unless both weight folders are given and exist."""
        what = {"base_model": "a local Stable Diffusion 1.5 folder",
                "controlnet": "a local ControlNet folder (python -m tools.controlnet train writes one)"}
        for key in self.WEIGHT_KEYS:
            folder = getattr(self, key)
            if not folder:
                raise InputError(f"refine 'controlnet' needs controlnet.{key}: {what[key]}",
                                 key=f"visual.controlnet.{key}")
            if not Path(folder).expanduser().is_dir():
                raise InputError("weights folder not found (nothing is downloaded)", file=folder,
                                 key=f"visual.controlnet.{key}")


class DiffusionResources(NamedTuple):
    """The ControlNet refiner's loaded models and where they run (built by :func:`load_diffusion`)."""

    models: Any  # render.diffusion.DiffusionModels (base + controlnet, moved to device/dtype, maybe compiled)
    device: Any  # torch.device
    dtype: Any  # torch.dtype


def _placement(cfg: ControlNetConfig) -> tuple[Any, Any, bool]:
    """(device, dtype, compile) that ``cfg`` asks for on this machine."""
    from render import diffusion as dm

    device = dm.pick_device(cfg.device)
    dtype = dm.pick_dtype(cfg.dtype, device)
    return device, dtype, cfg.compile == "on" or (cfg.compile == "auto" and device.type == "cuda")


def diffusion_key(cfg: ControlNetConfig) -> tuple:
    """What the loaded models of ``cfg`` depend on: (base, controlnet, device, dtype, compile); a process
    that keeps loaded models reuses them for every config with the same key."""
    device, dtype, compile_on = _placement(cfg)
    return (cfg.base_model, cfg.controlnet, str(device), str(dtype), compile_on)


def load_diffusion(cfg: ControlNetConfig) -> DiffusionResources:
    """Load Stable Diffusion + the ControlNet of ``cfg`` from its local weights (InputError if missing).

    Takes seconds and gigabytes: callers that adapt many episodes load once and pass the result to
    :class:`ControlNetRefiner` (the pipeline keeps it per process).
    """
    import torch

    from render import diffusion as dm

    cfg.check_weights()
    device, dtype, compile_on = _placement(cfg)
    models = dm.load_base(cfg.base_model)
    models.controlnet = dm.load_controlnet(cfg.controlnet)
    models.to(device, dtype)
    if compile_on:
        models.unet = torch.compile(models.unet)
        models.controlnet = torch.compile(models.controlnet)
    return DiffusionResources(models, device, dtype)


class ControlNetRefiner:
    """The paper's refiner: ControlNet-guided Stable Diffusion on the robot render, composited in the robot mask.

    One per episode, frames in order (its temporal state is the episode's noise and the previous
    refined frame's latent trajectory). Only frames flagged ``selected`` (those the dataset keeps)
    are generated; the others get the classical :class:`Harmoniser` so QA videos stay complete.
    The returned image equals the render outside the robot mask, so the overlay's z-test decides alone
    what of the generated robot shows. ``diffusion``: the loaded models (:func:`load_diffusion`); None
    loads them for this refiner alone.
    """

    def __init__(self, config: ControlNetConfig | None = None, diffusion: DiffusionResources | None = None
                 ) -> None:
        from render import diffusion as dm

        self.config = cfg = config or ControlNetConfig()
        self.batch_size = max(1, int(cfg.batch_size))
        # loaded models from the caller (the pipeline keeps them per process), else loaded here
        self.models, self.device, self.dtype = diffusion if diffusion is not None else load_diffusion(cfg)
        trained = dm.read_refine_meta(cfg.controlnet)
        self.short_side = int(trained.get("short_side", 0)) if cfg.short_side == 0 else max(0, cfg.short_side)
        self.sampler = dm.ControlNetSampler(
            self.models, prompt=cfg.prompt or trained.get("prompt") or dm.PAPER_PROMPT,
            negative_prompt=cfg.negative_prompt,
            steps=cfg.steps, guidance_scale=cfg.guidance_scale, scheduler=cfg.scheduler, device=self.device,
            dtype=self.dtype, conditioning_scale=cfg.conditioning_scale)
        self.fallback = Harmoniser()
        self._fit: Any = None
        self._noise: Any = None
        self._previous: list[Any] | None = None
        self.frames_generated = 0

    def __call__(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray) -> np.ndarray:
        return self.refine_batch(robot_rgb[None], robot_mask[None], scene_rgb[None], np.ones(1, bool))[0]

    def refine_batch(self, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray,
                     selected: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) renders, (B, H, W) robot masks, (B, H, W, 3) inpainted scenes, (B,) bool -> (B, H, W, 3)."""
        import torch

        from render import diffusion as dm

        robot_rgb = np.asarray(robot_rgb, dtype=np.uint8)
        robot_mask = np.asarray(robot_mask, dtype=bool)
        out = np.stack([self.fallback(robot_rgb[j], robot_mask[j], scene_rgb[j]) for j in range(len(robot_rgb))])
        todo = np.flatnonzero(np.asarray(selected, dtype=bool) & robot_mask.reshape(len(robot_mask), -1).any(axis=1))
        if todo.size == 0:
            return out
        h, w = robot_rgb.shape[1:3]
        if self._fit is None or (self._fit.height, self._fit.width) != (h, w):
            self._fit = dm.FrameFit.for_frame(h, w, self.models.size_multiple, self.short_side)
            self._noise = self.sampler.initial_noise(self._fit, self.config.seed)
            self._previous = None
        fit = self._fit
        # fitted as uint8, like the training pairs (and 4x less to resize than float)
        cond = dm.condition_pixels(robot_rgb[todo], robot_mask[todo], self.models.conditioning_channels)
        cond_t = dm.to_tensor(fit.to_model(cond, interpolation="area"), self.device, self.dtype) / 255.0
        if self.config.shared_noise:
            noise, seeds = self._noise, self.config.seed
        else:  # a different draw for every frame of the episode
            seeds = [self.config.seed + 1 + self.frames_generated + k for k in range(todo.size)]
            noise = torch.cat([self.sampler.initial_noise(fit, x) for x in seeds])
        images, self._previous = self.sampler.sample(
            cond_t, noise, seed=seeds, blend=self.config.blend,
            blend_until=self.config.blend_until, previous=self._previous)
        gen = np.moveaxis(images.cpu().numpy(), 1, -1)
        gen = fit.from_model(np.clip(gen * 255.0 + 0.5, 0, 255).astype(np.uint8))
        for k, j in enumerate(todo):
            m = robot_mask[j]
            frame = robot_rgb[j].copy()
            frame[m] = gen[k][m]
            out[j] = frame
        self.frames_generated += int(todo.size)
        return out


def refine_frames(refiner: Refiner, robot_rgb: np.ndarray, robot_mask: np.ndarray, scene_rgb: np.ndarray,
                  selected: np.ndarray) -> np.ndarray:
    """Refine a run of consecutive frames (stacked arrays) with any refiner; ``selected`` marks the frames
    the dataset keeps (batch refiners may skip the rest; per-frame refiners see every frame in order)."""
    batch = getattr(refiner, "refine_batch", None)
    if batch is not None:
        return batch(robot_rgb, robot_mask, scene_rgb, selected)
    return np.stack([refiner(robot_rgb[j], robot_mask[j], scene_rgb[j]) for j in range(len(robot_rgb))])


REFINERS = ("harmonise", "mask-only", "none", "controlnet")


def make_refiner(name: str, controlnet: ControlNetConfig | None = None,
                 diffusion: DiffusionResources | None = None) -> Refiner:
    """A fresh refiner (per episode: the harmoniser and the ControlNet keep temporal state) by name.

    ``diffusion``: loaded models for ``controlnet`` (:func:`load_diffusion`), reused across episodes.
    """
    if name == "harmonise":
        return Harmoniser()
    if name == "mask-only":
        return MaskOnly()
    if name == "none":
        return NoRefine()
    if name == "controlnet":
        return ControlNetRefiner(controlnet, diffusion)
    raise InputError(f"unknown refine mode {name!r}; expected one of {REFINERS}")
