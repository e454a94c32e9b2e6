"""Proof that RISE-2 learns: the reach task, RISE-2 vs LeRobot's Diffusion Policy vs holding the pose.

`make rise2-learning` writes the reach task (`python -m tools.sample --reach`: each arm grasps and lifts a toy
whose 3-D position is drawn per episode), converts it with `python -m pipeline adapt`, then runs this module:
both policies are trained by `lerobot-train` with the same step budget, batch size and seed on the first
episodes (`compare_baselines.cmd_run`, CPU-sized `light` preset) and evaluated on the held-out last
episodes (translation / rotation / gripper error of every step of the predicted 20-step chunk against the
recorded actions), next to the trivial "hold the current TCP pose" predictor. The summary goes to
`outputs/rise2_learning.json` (the full comparison, logs and checkpoints to `--work`).

    python -m lerobot_policy_rise2.learning --dataset-root outputs/reach [--steps 2000] [--batch-size 8] \
        [--eval-episodes 6] [--json outputs/rise2_learning.json] [--work outputs/rise2_learning] \
        [--rise2-arg=--policy.point_aug=true ...]

Target (issue 13): RISE-2's held-out translation error below hold-the-pose and below the Diffusion Policy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from .compare_baselines import METRICS, SAMPLE_WORKSPACE_MAX, SAMPLE_WORKSPACE_MIN
from .compare_baselines import main as compare_main

#: RISE-2 arguments of the learning run on top of the `light` preset. The head predicts the clean chunk
#: (`sample`) instead of the noise (`epsilon`, as published): at a CPU budget of a few hundred steps an
#: epsilon head has not begun to denoise, and its DDIM samples are noise (measured at 300 steps: 310 mm /
#: 120 deg held-out error, i.e. random rotations; `sample`: 139 mm / 19 deg with the published point-cloud
#: augmentation on). Pass --rise2-arg=--policy.prediction_type=epsilon for the published objective.
DEFAULT_RISE2_ARGS = ("--policy.prediction_type=sample",)


def summarise(results: dict[str, Any], wall_s: float) -> dict[str, Any]:
    """The `rise2_learning.json` summary of a `compare_baselines` results dict."""
    s = results["setup"]
    rows: dict[str, dict[str, float]] = {}
    for name, entry in results["policies"].items():
        rows[name] = {k: round(float(entry["eval"][f"mean_{k}"]), 3) for k in METRICS}
        rows[name]["train_wall_s"] = round(float(entry.get("train", {}).get("wall_s", float("nan"))), 1)
        rows[name]["learnable_params_m"] = round(float(entry.get("train", {}).get("learnable_params_m", 0.0)), 2)
        rows[name]["loss_first_last"] = entry.get("train", {}).get("loss_first_last")
    hold = results["references"]["hold_current_pose"]
    rows["hold_current_pose"] = {k: round(float(hold[f"mean_{k}"]), 3) for k in METRICS}
    mean = results["references"]["train_mean_action"]
    rows["train_mean_action"] = {k: round(float(mean[f"mean_{k}"]), 3) for k in METRICS}
    tr = "translation_err_mm"
    r2 = rows.get("rise2", {}).get(tr)
    checks = {
        "rise2_below_hold_pose": r2 is not None and r2 < rows["hold_current_pose"][tr],
        "rise2_below_diffusion": r2 is not None and "diffusion" in rows and r2 < rows["diffusion"][tr],
    }
    return {
        "task": "reach: each arm grasps and lifts its toy; toy x, y (+-8 cm) and height (1-7 cm) drawn per episode",
        "dataset_root": s["source_dataset"],
        "train_episodes": s["train_episodes"],
        "eval_episodes": s["eval_episodes"],
        "budget": {
            "steps": s["steps"],
            "batch_size": s["batch_size"],
            "preset": s["preset"],
            "seed": s["seed"],
            "torch_threads": s["threads"],
            "wall_s": round(wall_s, 1),
        },
        "metric": "mean over held-out frames, arms and the 20 steps of each predicted chunk",
        "results": rows,
        "per_step_translation_err_mm": {
            **{n: [round(v, 1) for v in e["eval"][tr]] for n, e in results["policies"].items()},
            "hold_current_pose": [round(v, 1) for v in hold[tr]],
        },
        "target": {**checks, "met": all(checks.values())},
        "args": s["args"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset-root", default="outputs/reach", help="converted reach task (make rise2-learning)")
    p.add_argument("--json", default="outputs/rise2_learning.json", help="summary to write")
    p.add_argument("--work", default="outputs/rise2_learning", help="folder for runs, logs and checkpoints")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--preset", default="light", choices=("light", "reduced"))
    p.add_argument("--eval-episodes", type=int, default=6, help="how many of the last episodes are held out")
    p.add_argument("--eval-frame-stride", type=int, default=1)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--skip-train", action="store_true", help="re-evaluate the checkpoints in --work")
    p.add_argument("--rise2-arg", action="append", default=None, help="extra RISE-2 lerobot-train argument")
    p.add_argument("--diffusion-arg", action="append", default=[], help="extra diffusion lerobot-train argument")
    a = p.parse_args(argv)
    root = Path(a.dataset_root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        print(f"no converted reach task at {root} (make rise2-learning converts it)", file=sys.stderr)
        return 2
    n = int(json.loads(info_path.read_text())["total_episodes"])
    if not 0 < a.eval_episodes < n:
        print(f"--eval-episodes must be in 1..{n - 1}", file=sys.stderr)
        return 2
    train = list(range(n - a.eval_episodes))
    held = list(range(n - a.eval_episodes, n))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    rise2_args = list(DEFAULT_RISE2_ARGS) if a.rise2_arg is None else a.rise2_arg
    args = [
        "run",
        "--dataset-root", str(root),
        "--repo-id", "local/reach",
        "--out", a.work,
        "--steps", str(a.steps),
        "--batch-size", str(a.batch_size),
        "--preset", a.preset,
        "--seed", str(a.seed),
        "--train-episodes", *map(str, train),
        "--eval-episodes", *map(str, held),
        "--eval-frame-stride", str(a.eval_frame_stride),
        "--fit-episodes",
        "--bench-frames", "0",
        "--workspace-min", *map(str, SAMPLE_WORKSPACE_MIN),
        "--workspace-max", *map(str, SAMPLE_WORKSPACE_MAX),
        *[f"--rise2-arg={x}" for x in rise2_args],
        *[f"--diffusion-arg={x}" for x in a.diffusion_arg],
    ]
    if a.skip_train:
        args.append("--skip-train")
    t0 = time.perf_counter()
    compare_main(args)
    results = json.loads((Path(a.work) / "results.json").read_text())
    summary = summarise(results, time.perf_counter() - t0)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(summary, indent=2) + "\n")
    tr = "translation_err_mm"
    line = ", ".join(f"{k} {v[tr]:.1f} mm" for k, v in summary["results"].items())
    print(f"held-out translation error: {line}; target met: {summary['target']['met']} -> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
