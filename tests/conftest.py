"""Shared test fixtures: paths to the real robot models in ../shared (skipped when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# The team's shared robot models sit beside the checkout; AIREXO_SHARED_ROBOTS points elsewhere.
SHARED_ROBOTS = Path(os.environ.get("AIREXO_SHARED_ROBOTS", REPO_ROOT.parent / "shared" / "robots"))


@pytest.fixture(scope="session")
def shared_robots() -> Path:
    """``../shared/robots`` (Flexiv Rizon 4 and Grav URDF + meshes); skip the test if missing."""
    if not SHARED_ROBOTS.is_dir():
        pytest.skip("../shared/robots not available")
    return SHARED_ROBOTS


@pytest.fixture(scope="session")
def short_sample(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The short embedded sample (seed 0), its teleop-like twin, and two conversions of it.

    Keys: ``recorded`` (contract folder with ``ground_truth/``), ``teleop`` (LeRobot dataset in the
    robot domain), ``raw`` (``--visual passthrough``) and ``adapted`` (``--visual adapt``), ``root``.
    Built once per session (about a minute): the compare ordering and the end-to-end tests share it.
    """
    from pipeline.cli import main as pipeline_main
    from tools.sample.generate import generate_sample

    root = tmp_path_factory.mktemp("short_sample")
    paths = {"root": root, "recorded": root / "recorded", "teleop": root / "teleop"}
    generate_sample(paths["recorded"], seed=0, short=True)
    generate_sample(paths["teleop"], seed=0, short=True, mode="teleop")
    for name, visual in (("raw", "passthrough"), ("adapted", "adapt")):
        paths[name] = root / name
        rc = pipeline_main(["adapt", str(paths["recorded"]), str(paths[name]), "--visual", visual,
                            "--workers", "0", "--no-qa", "--quiet"])
        assert rc == 0, f"pipeline adapt --visual {visual} failed"
    return paths
