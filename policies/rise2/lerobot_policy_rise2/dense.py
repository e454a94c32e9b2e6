"""Dense 2D encoders: DINOv2 (+ LoRA via peft) or ResNet-18, projected to `dense_out_dim` channels."""

from __future__ import annotations

import json
import logging
import os
import socket
from pathlib import Path
from urllib.parse import urlparse

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from .configuration_rise2 import DENSE_DEFAULT_WEIGHTS, RISE2Config

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Module-name suffixes that receive LoRA adapters (old and new transformers DINOv2 naming).
LORA_TARGET_SUFFIXES = ("q_proj", "k_proj", "v_proj", "o_proj", "query", "key", "value", "dense", "fc1", "fc2")

#: The patch-embedding projection (a Conv2d) that LoRA also adapts with `lora_patch_embed` (authors' code).
LORA_PATCH_EMBED_SUFFIX = "projection"

#: Seconds to wait for a TCP connection to a weight host before declaring it unreachable.
PROBE_TIMEOUT_S = 3.0


class MissingBackboneWeightsError(RuntimeError):
    """Pretrained dense-backbone weights are neither local nor downloadable; the message is one line."""


def _offline() -> bool:
    return any(os.environ.get(k, "").strip().lower() in ("1", "true", "yes", "on") for k in (
        "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"))


def _reachable(url: str, timeout: float = PROBE_TIMEOUT_S) -> bool:
    """One TCP connection attempt to the host of `url` (instead of a library's retry loop)."""
    u = urlparse(url)
    try:
        with socket.create_connection((u.hostname, u.port or (443 if u.scheme == "https" else 80)), timeout=timeout):
            return True
    except OSError:
        return False


def _missing(weight: str, why: str, backbone: str) -> MissingBackboneWeightsError:
    local = "a local save_pretrained folder" if backbone == "dinov2" else "a local state-dict file"
    return MissingBackboneWeightsError(
        f"RISE-2: {backbone} weights {weight!r} are {why}; use --policy.dense_weights=<{local}> or "
        "--policy.dense_weights=null (random initialisation)"
    )


def _load_dinov2(source: str):  # -> transformers.Dinov2Model
    """`Dinov2Model.from_pretrained(source)`, but a missing weight is one `MissingBackboneWeightsError` line."""
    from transformers import Dinov2Model

    if Path(source).exists():
        return Dinov2Model.from_pretrained(source)
    try:  # the Hugging Face cache first: no network at all
        return Dinov2Model.from_pretrained(source, local_files_only=True)
    except OSError:
        pass
    if _offline():
        raise _missing(source, "not in the Hugging Face cache and HF_HUB_OFFLINE=1", "dinov2") from None
    from huggingface_hub import constants

    if not _reachable(constants.ENDPOINT):
        raise _missing(source, f"not in the Hugging Face cache and {constants.ENDPOINT} is unreachable", "dinov2")
    try:
        return Dinov2Model.from_pretrained(source)
    except OSError as e:
        raise _missing(source, f"not downloadable ({type(e).__name__})", "dinov2") from e


def _load_resnet18_state(source: str) -> dict:
    """A ResNet-18 state dict from a file or torchvision's weight enum (cache, else one download attempt)."""
    import torchvision

    if Path(source).exists():
        return torch.load(source, map_location="cpu", weights_only=True)
    try:
        weights = torchvision.models.get_weight(f"ResNet18_Weights.{source}")
    except (KeyError, ValueError, AttributeError) as e:
        raise _missing(source, "not a file and not a torchvision ResNet18_Weights name", "resnet18") from e
    cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(weights.url).path).name
    if not cached.exists():
        if _offline():
            raise _missing(f"ResNet18_Weights.{source}", f"not in {cached.parent} and offline", "resnet18")
        if not _reachable(weights.url):
            raise _missing(f"ResNet18_Weights.{source}", f"not in {cached.parent} and "
                           f"{urlparse(weights.url).hostname} is unreachable", "resnet18")
    try:
        return weights.get_state_dict(progress=False)
    except OSError as e:
        raise _missing(f"ResNet18_Weights.{source}", f"not downloadable ({type(e).__name__})", "resnet18") from e


def _weights_source(config: RISE2Config) -> str | None:
    if config.dense_weights == "default":
        return DENSE_DEFAULT_WEIGHTS[config.dense_backbone]
    return config.dense_weights


class DinoV2Encoder(nn.Module):
    """`transformers.Dinov2Model`, patch tokens -> (B, out_dim, H/p, W/p)."""

    def __init__(self, config: RISE2Config, load_weights: bool = True) -> None:
        super().__init__()
        from transformers import Dinov2Config, Dinov2Model

        source = _weights_source(config)
        if config.dense_backbone_config_json is not None and (not load_weights or source is None):
            model = Dinov2Model(Dinov2Config.from_dict(json.loads(config.dense_backbone_config_json)))
        elif source is not None and load_weights:
            model = _load_dinov2(source)
        else:
            hidden = config.dino_hidden_size
            model = Dinov2Model(
                Dinov2Config(
                    hidden_size=hidden,
                    num_hidden_layers=config.dino_num_layers,
                    num_attention_heads=config.dino_num_heads,
                    intermediate_size=4 * hidden,
                    patch_size=config.dino_patch_size,
                    image_size=max(config.resolved_image_resize_wh),
                )
            )
        arch = model.config.to_dict()
        config.dense_backbone_config_json = json.dumps(
            {k: v for k, v in arch.items() if k not in ("transformers_version", "_name_or_path")}
        )
        self.patch_size = int(model.config.patch_size)
        w, h = config.resolved_image_resize_wh
        if w % self.patch_size or h % self.patch_size:
            raise ValueError(f"image_resize_wh {w}x{h} must be multiples of the DINOv2 patch size {self.patch_size}")
        mode = config.resolved_dense_finetune
        if mode == "lora":
            from peft import LoraConfig, inject_adapter_in_model

            wanted = set(LORA_TARGET_SUFFIXES)
            if config.lora_patch_embed:
                wanted.add(LORA_PATCH_EMBED_SUFFIX)
            targets = sorted(
                {n.split(".")[-1] for n, m in model.named_modules() if isinstance(m, (nn.Linear, nn.Conv2d))}
                & wanted
            )
            lora = LoraConfig(
                r=config.lora_rank,
                lora_alpha=config.lora_alpha,
                lora_dropout=config.lora_dropout,
                target_modules=targets,
                bias="none",
                use_rslora=True,
            )
            model = inject_adapter_in_model(lora, model)
            for name, p in model.named_parameters():
                p.requires_grad_("lora_" in name)
        elif mode == "frozen":
            model.requires_grad_(False)
        self.model = model
        self.proj = nn.Linear(int(model.config.hidden_size), config.dense_out_dim)

    def forward(self, img: Tensor) -> Tensor:
        B, _, H, W = img.shape
        h, w = H // self.patch_size, W // self.patch_size
        tokens = self.model(pixel_values=img).last_hidden_state[:, 1:]  # drop CLS
        tokens = tokens[:, -h * w :]  # drop register tokens if any
        feats = self.proj(tokens)
        return feats.transpose(1, 2).reshape(B, -1, h, w)


class ResNet18Encoder(nn.Module):
    """torchvision ResNet-18 (frozen batch norm) up to layer4, 1x1 projection to out_dim."""

    def __init__(self, config: RISE2Config, load_weights: bool = True) -> None:
        super().__init__()
        import torchvision
        from torchvision.ops.misc import FrozenBatchNorm2d

        net = torchvision.models.resnet18(weights=None, norm_layer=FrozenBatchNorm2d)
        source = _weights_source(config)
        if source is not None and load_weights:
            state = _load_resnet18_state(source)
            missing, unexpected = net.load_state_dict(state, strict=False)
            if [k for k in missing if not k.startswith("fc.")] or [k for k in unexpected if not k.startswith("fc.")]:
                raise ValueError(f"ResNet-18 weights mismatch: missing={missing}, unexpected={unexpected}")
        self.body = nn.Sequential(
            net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4
        )
        if config.resolved_dense_finetune == "frozen":
            self.body.requires_grad_(False)
        self.proj = nn.Conv2d(512, config.dense_out_dim, 1)

    def forward(self, img: Tensor) -> Tensor:
        return self.proj(self.body(img))


class DenseEncoder(nn.Module):
    """Resize + ImageNet-normalise the colour image, run the backbone; (B, 3, H, W) in [0, 1] -> (B, C, h, w)."""

    def __init__(self, config: RISE2Config, load_weights: bool = True) -> None:
        super().__init__()
        self.resize_wh = config.resolved_image_resize_wh
        if config.dense_backbone == "dinov2":
            self.backbone: nn.Module = DinoV2Encoder(config, load_weights)
        else:
            self.backbone = ResNet18Encoder(config, load_weights)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, rgb: Tensor) -> Tensor:
        w, h = self.resize_wh
        if rgb.shape[-2:] != (h, w):
            rgb = F.interpolate(rgb, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        return self.backbone((rgb - self.mean) / self.std)
