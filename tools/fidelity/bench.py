"""Adapt a dataset folder's episodes in process: per-stage timing, fidelity against ground truth, QA files.

``python -m tools.fidelity.bench DATASET_DIR [--out outputs/visual] [--episodes K] [--segmenter S] [--refine R]``

No LeRobot writing here: this isolates the visual chain (ingest -> render x2 -> masks -> inpaint
-> refine -> overlay -> depth), prints milliseconds per frame for each stage, the fidelity table
(when the folder has ``ground_truth/``) and writes per-episode QA (MP4 + contact sheet) and
``visual_bench.json`` under ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.qa import EpisodeQA
from tools.fidelity.__main__ import _json_safe, format_table
from tools.fidelity.evaluate import align_monotone, case_legends, evaluate_visual, ground_truth_files
from tools.fidelity.metrics import FidelityAccumulator


def run(dataset_dir: Path, out_dir: Path, episodes: int | None, visual_cfg: Any) -> dict[str, Any]:
    """Ingest, adapt and evaluate; returns the JSON-able report."""
    from pipeline.episode import episode_context, run_episode_stages, scan_sources
    from pipeline.registry import adapt_ingested
    from pipeline.resources import reference_scene
    from schemas.config import DatasetPaths
    from stages.visual import Profile

    ctx = episode_context(dataset_dir)
    paths = DatasetPaths(Path(dataset_dir))
    config = ctx.config
    t0 = time.perf_counter()
    reference = reference_scene(ctx)
    t_ref = time.perf_counter() - t0
    sources = list(scan_sources(ctx))
    gt_files = ground_truth_files(paths.root) if paths.ground_truth_dir.is_dir() else []
    legends = case_legends(paths.root)
    total = FidelityAccumulator(human_legend=legends[0], object_legend=legends[1])
    profile = Profile()
    per_episode = []
    wall = 0.0
    for k, source in enumerate(sources[:episodes]):
        t0 = time.perf_counter()
        ep = run_episode_stages(ctx, source, upto="ingest")["ingest"]
        t_ingest = time.perf_counter() - t0
        qa = EpisodeQA(out_dir, f"episode_{k:03d}", fps=config.fps or 10.0, n_frames=ep.n_frames)
        on_frame = qa.callback(ep.rgb)
        ep_prof = Profile()
        t0 = time.perf_counter()
        vis = adapt_ingested(ctx, ep, visual_cfg, reference, profile=ep_prof, on_frame=on_frame)
        t_vis = time.perf_counter() - t0
        t0 = time.perf_counter()
        qa.close()
        t_qa = time.perf_counter() - t0
        wall += t_vis
        profile.merge(ep_prof)
        row: dict[str, Any] = {"label": ep.label, "frames": ep.n_frames, "ingest_s": t_ingest, "visual_s": t_vis,
                               "qa_s": t_qa, "visual_fps": ep.n_frames / t_vis, "ms_per_frame": ep_prof.ms_per_frame(),
                               "cpu_ms_per_frame": ep_prof.ms_per_frame(cpu=True),
                               "qa": [str(p) for p in (qa.video_path, qa.sheet_path)]}
        if k < len(gt_files):
            gt = dict(np.load(gt_files[k]))
            frames = align_monotone(np.concatenate([np.concatenate([ep.joints_rad[a], ep.gripper_width_m[a][:, None]],
                                                                   axis=1) for a in config.arm_names], axis=1),
                                    gt["joints"].astype(np.float64))
            acc = evaluate_visual(vis, gt, frames, FidelityAccumulator(human_legend=legends[0],
                                                                       object_legend=legends[1]), input_rgb=ep.rgb)
            total.merge(acc)
            row["fidelity"] = acc.summary()
        per_episode.append(row)
    report = {"dataset": str(dataset_dir), "reference_s": t_ref, "frames": profile.frames,
              "visual_fps": profile.frames / wall if wall else None, "ms_per_frame": profile.ms_per_frame(),
              "cpu_ms_per_frame": profile.ms_per_frame(cpu=True),
              "visual_config": dataclasses.asdict(visual_cfg), "episodes": per_episode}
    if gt_files:
        report["fidelity"] = total.summary()
    return report


def main(argv: list[str] | None = None) -> int:
    from stages.visual import VisualConfig

    parser = argparse.ArgumentParser(prog="python -m tools.fidelity.bench", description=__doc__)
    parser.add_argument("dataset_dir", type=Path)
    parser.add_argument("--out", type=Path, default=Path("outputs") / "visual")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--segmenter", default="none")
    parser.add_argument("--refine", default="harmonise")
    parser.add_argument("--depth-fill", default="temporal", choices=("temporal", "reference"))
    parser.add_argument("--denoise-depth", action="store_true", help="temporal depth denoising of the static scene")
    args = parser.parse_args(argv)
    from stages.depth_adapt import DepthConfig

    cfg = VisualConfig(segmenter=args.segmenter, refine=args.refine, depth_fill=args.depth_fill,
                       depth=DepthConfig(denoise=args.denoise_depth))
    report = run(args.dataset_dir, args.out, args.episodes, cfg)
    ms, cpu = report["ms_per_frame"], report["cpu_ms_per_frame"]
    print("per-stage wall ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()))
    print("per-stage CPU ms/frame:  " + ", ".join(f"{k} {v:.1f}" for k, v in cpu.items()))
    print("per-stage frames/s per core: " + ", ".join(f"{k} {1000.0 / v:.0f}" for k, v in cpu.items() if v > 0))
    print(f"visual chain: {report['visual_fps']:.1f} frames/s over {report['frames']} frames")
    if "fidelity" in report:
        print(format_table({**report["fidelity"], "episodes": report["episodes"]}))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "visual_bench.json").write_text(json.dumps(_json_safe(report), indent=2, default=str) + "\n")
    print(f"wrote {args.out / 'visual_bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
