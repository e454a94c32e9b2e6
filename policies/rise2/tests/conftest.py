"""Fixtures of the RISE-2 plugin tests: a tiny synthetic LeRobot dataset and tiny policy configs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lerobot_policy_rise2.synthetic import SyntheticSpec, make_synthetic_dataset


@pytest.fixture(autouse=True)
def _few_threads():
    """The CI machine is shared: keep torch to one thread in tests."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-episode, 24-frame, 64x36 RGB-D dual-arm dataset with meta/airexo.json."""
    root = tmp_path_factory.mktemp("rise2") / "synth"
    make_synthetic_dataset(root, SyntheticSpec(width=64, height=36, episodes=3, frames=24, n_arms=2, seed=0))
    return root


@pytest.fixture(scope="session")
def synth_meta(synth_root: Path):
    from lerobot.datasets import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("local/rise2_synth", root=synth_root)
