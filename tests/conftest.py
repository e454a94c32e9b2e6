"""Shared test fixtures: paths to the real robot models in ../shared (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_ROBOTS = REPO_ROOT.parent / "shared" / "robots"


@pytest.fixture(scope="session")
def shared_robots() -> Path:
    """``../shared/robots`` (Flexiv Rizon 4 and Grav URDF + meshes); skip the test if missing."""
    if not SHARED_ROBOTS.is_dir():
        pytest.skip("../shared/robots not available")
    return SHARED_ROBOTS
