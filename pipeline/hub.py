"""``push``: upload a converted dataset to the Hugging Face Hub with LeRobot's own ``push_to_hub``."""

from __future__ import annotations

import json
import re
from pathlib import Path

from schemas.errors import InputError

REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[A-Za-z0-9][\w.-]*$")


def check_local_dataset(root: Path) -> dict:
    """Raise InputError unless ``root`` is a complete local LeRobot dataset; return its info.json.

    Checked up front because LeRobot, finding a local dataset incomplete, silently falls back to
    downloading it from the Hub under the same repo id.
    """
    info_path = root / "meta" / "info.json"
    if not root.is_dir():
        raise InputError("dataset folder not found", file=root)
    if not info_path.is_file():
        raise InputError("not a LeRobot dataset (no meta/info.json)", file=root)
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON: {exc}", file=info_path) from None
    if not any((root / "data").glob("*/*.parquet")):
        raise InputError("no data/*/*.parquet files: the dataset is incomplete", file=root)
    return info


def upload_files(root: Path) -> list[str]:
    """The files ``push_to_hub`` uploads (everything but LeRobot's ``images/`` scratch)."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                  if p.is_file() and not str(p.relative_to(root)).startswith("images/"))


def push(dataset_dir: str | Path, repo_id: str, private: bool = False, branch: str | None = None) -> list[str]:
    """Upload ``dataset_dir`` as the Hub dataset ``repo_id``; returns the uploaded files' paths."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(dataset_dir).absolute()
    if not REPO_ID.match(repo_id):
        raise InputError(f"expected a repo id like 'user/name', got {repo_id!r}", key="REPO")
    check_local_dataset(root)
    dataset = LeRobotDataset(repo_id, root=root)
    files = upload_files(root)
    dataset.push_to_hub(branch=branch, private=private, tags=["airexo-2", "pseudo-robot"])
    return files
