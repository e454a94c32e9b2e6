"""``python -m tools.fidelity.suite [--scene NAME DATASET_DIR CONVERTED]... [--out outputs/fidelity.json]
[--workers N]``

Fidelity of several scenes in one report (``make fidelity``). Default scenes: ``default`` (``data/sample`` ->
``outputs/sample``) and ``hard`` (``data/sample_hard`` -> ``outputs/sample_hard``). A scene whose converted
dataset is missing (no ``meta/info.json``) is converted first with ``python -m pipeline adapt DATASET_DIR
CONVERTED --overwrite`` (what ``make adapt`` runs); the dataset folders themselves must exist (``make
fidelity`` generates the two samples).

Output layout::

    {"scenes": {"default": {<metrics>, "met": {...}, "cases": {...}, "episodes": [...]}, "hard": {...}},
     "scene_inputs": {"default": {"dataset": "data/sample", "converted": "outputs/sample"}, ...},
     "targets": {"psnr_region_db": [">=", 28.0], ...},
     <the first scene's metrics, met, cases and episodes, as ``python -m tools.fidelity`` writes them>}

so readers of the one-dataset layout keep working (the top level is the default scene's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from schemas.errors import InputError
from tools.fidelity.__main__ import _json_safe, format_table, with_targets_met
from tools.fidelity.evaluate import evaluate_dataset
from tools.fidelity.metrics import TARGETS

DEFAULT_SCENES: tuple[tuple[str, Path, Path], ...] = (
    ("default", Path("data/sample"), Path("outputs/sample")),
    ("hard", Path("data/sample_hard"), Path("outputs/sample_hard")),
)
"""(name, dataset folder, converted dataset) evaluated when no ``--scene`` is given."""


def ensure_converted(dataset_dir: Path, converted: Path, workers: int | None) -> bool:
    """Convert ``dataset_dir`` into ``converted`` unless a LeRobot dataset is there; True if it converted."""
    if (converted / "meta" / "info.json").is_file():
        return False
    if not (dataset_dir / "dataset.yaml").is_file():
        raise InputError("no dataset.yaml: nothing to convert (make fidelity generates the default and hard "
                         "samples; else python -m tools.sample [--hard] --out DIR)", file=dataset_dir)
    cmd = [sys.executable, "-m", "pipeline", "adapt", str(dataset_dir), str(converted), "--overwrite"]
    if workers:
        cmd += ["--workers", str(workers)]
    print(f"fidelity: no converted dataset at {converted}; converting: {' '.join(cmd[1:])}", flush=True)
    # a subprocess, as `make adapt` runs it: the conversion's worker pool and memory end with it
    rc = subprocess.call(cmd)
    if rc != 0:
        raise InputError(f"conversion failed (exit status {rc})", file=dataset_dir)
    return True


def run_suite(scenes: list[tuple[str, Path, Path]], workers: int | None = None, max_episodes: int | None = None,
              convert: bool = True) -> dict[str, Any]:
    """Convert where needed, evaluate each scene; returns the report (layout in the module docstring)."""
    results: dict[str, dict[str, Any]] = {}
    for name, dataset_dir, converted in scenes:
        if convert:
            ensure_converted(dataset_dir, converted, workers)
        results[name] = with_targets_met(evaluate_dataset(dataset_dir, converted, max_episodes))
        print(f"\nscene {name}: {dataset_dir} -> {converted}")
        print(format_table(results[name]))
    first = results[scenes[0][0]]
    return {
        **first,
        "scenes": results,
        "scene_inputs": {n: {"dataset": str(d), "converted": str(c)} for n, d, c in scenes},
        "targets": {k: list(v) for k, v in TARGETS.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.fidelity.suite", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", nargs=3, action="append", metavar=("NAME", "DATASET_DIR", "CONVERTED"),
                        help="a scene to evaluate (repeatable; default: the default and hard samples)")
    parser.add_argument("--out", type=Path, default=Path("outputs") / "fidelity.json")
    parser.add_argument("--workers", type=int, default=None, help="conversion workers (pipeline adapt --workers)")
    parser.add_argument("--max-episodes", type=int, default=None)
    parser.add_argument("--no-convert", action="store_true", help="fail instead of converting a missing dataset")
    args = parser.parse_args(argv)
    scenes = [(n, Path(d), Path(c)) for n, d, c in args.scene] if args.scene else list(DEFAULT_SCENES)
    if len({n for n, _, _ in scenes}) != len(scenes):
        parser.error("scene names must differ")
    try:
        report = run_suite(scenes, args.workers, args.max_episodes, convert=not args.no_convert)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(_json_safe(report), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
