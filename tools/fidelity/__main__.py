"""``python -m tools.fidelity DATASET_DIR CONVERTED_DATASET [--out outputs/fidelity.json]``: the fidelity table.

Writes the metrics (:meth:`tools.fidelity.metrics.FidelityAccumulator.summary`) with ``met`` (target key ->
bool, null without a value) and ``episodes``. ``psnr_region_db`` is the PSNR where the human/exoskeleton
was and the robot is not (the former ``psnr_inpaint_db``); the former ``psnr_region_db`` (the whole
human/exoskeleton region) is ``psnr_human_db``. Several scenes in one file, converting first where needed:
``python -m tools.fidelity.suite`` (``make fidelity``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from schemas.errors import InputError
from tools.fidelity.evaluate import evaluate_dataset
from tools.fidelity.metrics import TARGETS, meets

ROWS = (
    ("psnr_db", "PSNR, whole image", "dB", "{:.2f}"),
    ("psnr_region_db", "PSNR, human/exo minus robot", "dB", "{:.2f}"),
    ("psnr_human_db", "PSNR, all human/exo px *", "dB", "{:.2f}"),
    ("psnr_robot_db", "PSNR, true robot pixels", "dB", "{:.2f}"),
    ("ssim", "SSIM, whole image", "", "{:.4f}"),
    ("ssim_region", "SSIM, all human/exo px", "", "{:.4f}"),
    ("robot_iou", "robot silhouette IoU", "", "{:.4f}"),
    ("depth_median_mm", "depth error, median", "mm", "{:.1f}"),
    ("depth_p95_mm", "depth error, 95th percentile", "mm", "{:.1f}"),
    ("depth_region_median_mm", "depth error, human/exo, median", "mm", "{:.1f}"),
    ("depth_region_p95_mm", "depth error, human/exo, p95", "mm", "{:.1f}"),
    ("human_left_frac", "human pixels left", "", "{:.5f}"),
    ("human_left_strict_frac", "  judged vs sharp renders", "", "{:.5f}"),
    ("human_indistinct_px", "human pixels indistinct", "px", "{:d}"),
    ("human_other_px", "human pixels now something else", "px", "{:d}"),
    ("human_hidden_px", "human px hiding an object (apart)", "px", "{:d}"),
    ("object_kept_frac", "object pixels kept", "", "{:.4f}"),
    ("object_kept_depth_px", "  of them kept by depth only", "px", "{:d}"),
)
RENAME_NOTE = ("* psnr_human_db is the former psnr_region_db (whole human/exo region); psnr_region_db is now\n"
               "  human/exo minus the true robot (the issue's definition; the former psnr_inpaint_db)")
"""Printed under the table: the keys were renamed, and old reports carry the old meanings."""
CASE_ROWS = {"human": ("human_left_frac", "left", "{:.5f}"), "object": ("object_kept_frac", "kept", "{:.4f}")}
"""Per kind of case: the fraction shown per case in the table (and judged against its target)."""


def _is_missing(v: object) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _row(label: str, key: str, v: object, unit: str, fmt: str) -> str:
    value = "n/a" if _is_missing(v) else fmt.format(v)
    target = f"{TARGETS[key][0]} {TARGETS[key][1]:g}" if key in TARGETS else ""
    ok = meets(key, v)
    return (f"{label:<32} {value + (' ' + unit if unit and value != 'n/a' else ''):>10}  {target:<10} "
            f"{'' if ok is None else ('yes' if ok else 'NO')}")


def format_table(result: dict) -> str:
    """The printed table: metric, value, target, met; then the human/object fractions per scene case."""
    lines = [f"{'metric':<32} {'value':>10}  {'target':<10} met", "-" * 60]
    for key, label, unit, fmt in ROWS:
        lines.append(_row(label, key, result.get(key), unit, fmt))
    for kind, cases in (result.get("cases") or {}).items():
        key, word, fmt = CASE_ROWS[kind]
        for name, case in (cases or {}).items():
            strict = case.get("human_left_strict_frac") if kind == "human" else None
            extra = f", sharp {strict:.5f}" if isinstance(strict, float) and not math.isnan(strict) else ""
            lines.append(_row(f"  {kind} {word}: {name}", key, case.get(key), "", fmt) + f"  ({case['px']} px{extra})")
    lines.append(RENAME_NOTE)
    lines.append(f"{result.get('frames', 0)} frames over {len(result.get('episodes', []))} episodes")
    return "\n".join(lines)


def with_targets_met(result: dict) -> dict:
    """``result`` with ``met`` (target key -> bool | None) at the top and ``met`` in each case entry."""
    out = dict(result)
    out["met"] = {key: meets(key, result.get(key)) for key in TARGETS}
    cases = result.get("cases")
    if cases:
        out["cases"] = {kind: None if entries is None else
                        {name: {**case, "met": meets(CASE_ROWS[kind][0], case.get(CASE_ROWS[kind][0]))}
                         for name, case in entries.items()}
                        for kind, entries in cases.items()}
    return out


def _json_safe(obj):
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.fidelity", description=__doc__)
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
    args.out.write_text(json.dumps(_json_safe(with_targets_met(result)), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
