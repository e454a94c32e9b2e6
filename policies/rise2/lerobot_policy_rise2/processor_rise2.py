"""Pre/post-processors of RISE-2: LeRobot's standard pipeline steps with identity normalisation.

RISE-2 normalises inside the model (ImageNet statistics for colour, the workspace box for translations,
the gripper range for widths), and depth must stay metric, so the normaliser steps are configured with
`normalization_mapping` (IDENTITY by default) and only rename / batch / move the data.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_rise2 import RISE2Config


def make_rise2_pre_post_processors(
    config: RISE2Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> add batch dim -> device -> (identity) normalise; (identity) unnormalise -> cpu."""
    return make_default_pre_post_processors(config, dataset_stats)
