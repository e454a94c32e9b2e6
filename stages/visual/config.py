"""The visual chain's options (:class:`VisualConfig`): what ``visual:`` of dataset.yaml and ``--visual-set`` set."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from schemas.errors import InputError
from stages.camera_match import CameraMatchConfig
from stages.depth_adapt import DepthConfig
from stages.inpaint import InpaintConfig
from stages.masks import MaskConfig
from stages.overlay import OverlayConfig
from stages.refine import ControlNetConfig


@dataclass(frozen=True)
class VisualConfig:
    """Everything the visual chain can be told. Users mostly change ``refine`` and ``segmenter``.

    refine: ``harmonise`` (default, classical), ``mask-only`` (flat silhouette), ``none`` (raw render),
        ``controlnet`` (ControlNet-guided Stable Diffusion from local weights; options in ``controlnet``).
    segmenter: ``none`` (geometry only, default: fast and needs nothing), ``mediapipe``,
        ``mediapipe+hands`` (bundled models), ``sam2:<checkpoint>`` (local SAM-2).
    inpainter: ``temporal`` (default) or ``torchscript:<path>`` (a local learned video inpainter).
    depth_fill: where the depth behind the human comes from: ``temporal`` (the inpainter's per-pixel
        nearest visible frame) or ``reference`` (the paper's rule: first frame + empty workspace).
    background_samples: frames used for the static background depth (bounded memory);
        background_quantile: which order statistic of them is "behind the human" (see
        :func:`stages.masks.static_background_depth`).
    camera_match: the pasted robot gets the recording camera's noise, blur, depth noise and silhouette
        holes, estimated from the episode (:mod:`stages.camera_match`; ``camera_match.enabled=false``
        turns it off, ``camera_match.color`` / ``camera_match.depth`` each half).
    seed_links: exoskeleton links the hands hold (the handle is on ``link7`` of the builtin AirExo-2);
        hands/arms are grown from there. grip_links: its gripper fingers (a held object near them
        is protected from the mask); links missing from the URDF are ignored.
    """

    masks: MaskConfig = field(default_factory=MaskConfig)
    inpaint: InpaintConfig = field(default_factory=InpaintConfig)
    overlay: OverlayConfig = field(default_factory=OverlayConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    controlnet: ControlNetConfig = field(default_factory=ControlNetConfig)
    camera_match: CameraMatchConfig = field(default_factory=CameraMatchConfig)
    refine: str = "harmonise"
    segmenter: str = "none"
    inpainter: str = "temporal"
    depth_fill: Literal["temporal", "reference"] = "temporal"
    background_samples: int = 24
    background_quantile: float = 0.9
    seed_links: tuple[str, ...] = ("link7",)
    grip_links: tuple[str, ...] = ("left_finger", "right_finger")

    _NESTED = {"masks": MaskConfig, "inpaint": InpaintConfig, "overlay": OverlayConfig, "depth": DepthConfig,
               "controlnet": ControlNetConfig, "camera_match": CameraMatchConfig}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> VisualConfig:
        """Build from plain data (a YAML/CLI mapping), e.g. ``{"refine": "none", "masks": {"exo_dilate_px": 4}}``.

        Unknown keys are an InputError naming the key.
        """
        if not data:
            return cls()
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in known:
                raise InputError(f"unknown visual option {key!r}; expected one of {sorted(known)}", key=key)
            sub = cls._NESTED.get(key)
            if sub is not None and isinstance(value, Mapping):
                sub_known = {f.name for f in dataclasses.fields(sub)}
                bad = sorted(set(value) - sub_known)
                if bad:
                    raise InputError(f"unknown option {bad[0]!r}; expected one of {sorted(sub_known)}",
                                     key=f"{key}.{bad[0]}")
                value = sub(**value)
            elif key in ("seed_links", "grip_links"):
                value = tuple(value)
            kwargs[key] = value
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for fingerprints and run reports); ``from_dict(to_dict())`` round-trips."""
        return dataclasses.asdict(self)
