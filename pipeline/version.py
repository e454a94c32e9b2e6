"""The project's version string (package version + git commit), for ``--version`` and the run's provenance.

Its own module so that :mod:`pipeline.run` and :mod:`pipeline.cli` both read it without importing each other.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import subprocess
from pathlib import Path

PROJECT = "airexo-adapt"


def project_version() -> str:
    """Package version, plus the git commit when running from a checkout (read-only git call)."""
    try:
        version = importlib.metadata.version(PROJECT)
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    repo = Path(__file__).resolve().parents[1]
    if (repo / ".git").exists():
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True, timeout=5, check=True).stdout.strip()
            dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            if commit:
                version += f"+g{commit}" + (".dirty" if dirty else "")
    return version
