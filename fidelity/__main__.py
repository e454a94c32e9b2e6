"""``python -m fidelity DATASET_DIR CONVERTED_DATASET [--out outputs/fidelity.json]``: the fidelity table."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from fidelity.evaluate import evaluate_dataset
from fidelity.metrics import TARGETS, meets
from schemas.errors import InputError

ROWS = (
    ("psnr_db", "PSNR, whole image", "dB", "{:.2f}"),
    ("psnr_region_db", "PSNR, human/exo region", "dB", "{:.2f}"),
    ("psnr_robot_db", "PSNR, true robot pixels", "dB", "{:.2f}"),
    ("ssim", "SSIM, whole image", "", "{:.4f}"),
    ("ssim_region", "SSIM, human/exo region", "", "{:.4f}"),
    ("robot_iou", "robot silhouette IoU", "", "{:.4f}"),
    ("depth_median_mm", "depth error, median", "mm", "{:.1f}"),
    ("depth_p95_mm", "depth error, 95th percentile", "mm", "{:.1f}"),
    ("depth_region_median_mm", "depth error in region, median", "mm", "{:.1f}"),
    ("depth_region_p95_mm", "depth error in region, p95", "mm", "{:.1f}"),
)


def format_table(result: dict) -> str:
    """The printed table: metric, value, target, met."""
    lines = [f"{'metric':<32} {'value':>10}  {'target':<10} met", "-" * 60]
    for key, label, unit, fmt in ROWS:
        v = result.get(key)
        value = "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)
        target = f"{TARGETS[key][0]} {TARGETS[key][1]:g}" if key in TARGETS else ""
        ok = meets(key, v)
        lines.append(f"{label:<32} {value + (' ' + unit if unit and value != 'n/a' else ''):>10}  {target:<10} "
                     f"{'' if ok is None else ('yes' if ok else 'NO')}")
    lines.append(f"{result.get('frames', 0)} frames over {len(result.get('episodes', []))} episodes")
    return "\n".join(lines)


def _json_safe(obj):
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fidelity", description=__doc__)
    parser.add_argument("dataset_dir", type=Path, help="the source dataset folder (with ground_truth/)")
    parser.add_argument("converted", type=Path, help="the converted LeRobot dataset")
    parser.add_argument("--out", type=Path, default=Path("outputs") / "fidelity.json")
    parser.add_argument("--max-episodes", type=int, default=None)
    args = parser.parse_args(argv)
    try:
        result = evaluate_dataset(args.dataset_dir, args.converted, args.max_episodes)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(result))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(_json_safe(result), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
