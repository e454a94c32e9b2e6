"""``python -m calibrate DATASET [--out calibration.yaml]``: two-stage calibration of a dataset folder.

1. Initial (unless ``--init FILE``): T_camera_base from the ArUco board recording, encoder zeros
   from the zero-pose recording (``calibration_board`` / ``calibration_session`` in dataset.yaml).
   Joint signs, gripper mappings and intrinsics come from the dataset's calibration.yaml.
2. Refinement by differentiable rendering on ~40 frames of the play recording against their
   masks (``calibrate.session`` for the mask format).

Writes the refined ``calibration.yaml`` (the contract's format) and, next to it,
``calibration_report.json``, ``overlay_before.png`` / ``overlay_after.png`` and ``loss_curve.png``.
With ``DATASET/ground_truth/calibration.yaml`` present, the report has the errors against it.
Bad input is one line on stderr and exit code 2 (``--debug`` for a traceback).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from calibrate.config import parse_board_spec, parse_session_spec
from calibrate.initial import initial_calibration, session_available
from calibrate.lm import LMOptions, refine_lm
from calibrate.metrics import calibration_errors, render_differences, summarise_errors
from calibrate.refine import CalibrationScene, RefineOptions, refine
from calibrate.report import PAPER, summary_text, write_loss_curve, write_overlays, write_report
from calibrate.session import load_play
from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from schemas.calibration import load_calibration, save_calibration
from schemas.config import DatasetPaths, load_dataset_config
from schemas.errors import InputError

EXIT_INPUT_ERROR = 2
log = logging.getLogger("calibrate")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path, help="dataset folder (dataset.yaml, calibration.yaml, calibration/...)")
    p.add_argument("--out", type=Path, default=None,
                   help="where to write the refined calibration.yaml (default: outputs/calibration/<dataset>/"
                        "calibration.yaml); the report and images go next to it")
    p.add_argument("--init", type=Path, default=None,
                   help="start the refinement from this calibration.yaml instead of the board/zero-pose stage")
    p.add_argument("--masks", default=None,
                   help="masks folder (default: calibration_session.masks), or 'auto': masks from depth against "
                        "the static background and reference.mcap (calibrate.automask; less exact)")
    p.add_argument("--frames", type=int, default=40, help="play frames used for the refinement (paper: 40)")
    p.add_argument("--optimizer", choices=("lm", "adam"), default="lm",
                   help="lm: robust Levenberg-Marquardt (default, converges in ~20 renders); "
                        "adam: the paper's optimiser with a coarse-to-fine schedule (slower)")
    p.add_argument("--beta", type=float, default=5.0,
                   help="weight of the mask (silhouette) term against the depth term (paper: 5); lower it "
                        "when masks are rougher than the depth")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for ray casting and torch")
    p.add_argument("--debug", action="store_true", help="tracebacks and progress logging")
    return p


def _arms_kinematics(config, urdf: Path) -> dict[str, ArmKinematics]:
    return {arm: ArmKinematics(urdf, config.arms[arm].joints, tcp_link=config.arms[arm].tcp_link,
                               tcp_offset_m=config.arms[arm].tcp_offset_m) for arm in config.arm_names}


def run(args: argparse.Namespace) -> dict:
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    paths = DatasetPaths(args.dataset)
    config = load_dataset_config(paths.dataset_yaml)
    template = load_calibration(paths.calibration_yaml)
    session = parse_session_spec(config.extra.get("calibration_session"), file=paths.dataset_yaml)
    out = args.out or Path("outputs") / "calibration" / args.dataset.resolve().name / "calibration.yaml"
    out.parent.mkdir(parents=True, exist_ok=True)
    report: dict = {"dataset": str(args.dataset), "optimizer": args.optimizer, "beta": args.beta}

    # Stage 1: board + zero-pose jig (or a given starting calibration).
    if args.init is not None:
        initial = load_calibration(args.init)
        report["initial_source"] = str(args.init)
    elif "calibration_board" in config.extra and session_available(session):
        board = parse_board_spec(config.extra["calibration_board"], file=paths.dataset_yaml)
        res = initial_calibration(board, session, template, config.arm_names)
        initial = res.calibration
        report["initial_source"] = "board + zero-pose capture"
        report["board"] = {"frames_seen": res.board.frames_seen, "frames_used": res.board.frames_used,
                           "corners": res.board.n_points, "reprojection_rms_px": res.board.rms_px,
                           "per_frame_spread_mm": res.board.spread_mm, "per_frame_spread_deg": res.board.spread_deg}
        report["zero_pose"] = {arm: {"readings": z.n_readings, "spread_deg": np.degrees(z.spread_rad).tolist()}
                               for arm, z in res.zeros.items()}
    else:
        initial = template
        report["initial_source"] = str(paths.calibration_yaml)
        log.warning("no board/zero-pose session (calibration_board in dataset.yaml and %s, %s): refining %s",
                    session.board_mcap, session.zero_pose_mcap, paths.calibration_yaml)
    timings["initial"] = time.perf_counter() - t0

    # Stage 2: refinement on the play recording.
    t1 = time.perf_counter()
    exo_urdf = resolve_urdf(config.exoskeleton_urdf)
    kin = _arms_kinematics(config, exo_urdf)
    lower = {arm: k.joint_lower_rad for arm, k in kin.items()}
    auto = args.masks == "auto"
    masks_dir = None if auto else Path(args.masks) if args.masks else session.masks_dir
    play = load_play(session.play_mcap, masks_dir, config, initial, lower, n_frames=args.frames)
    intr = initial.camera or play.intrinsics
    scene = CalibrationScene(exo_urdf, kin, play.train)
    if auto:
        from calibrate.automask import auto_masks
        from stages.ingest import read_reference

        ref_depth = ref_rgb = None
        if paths.reference_mcap is not None:
            depths, colors = read_reference(paths.reference_mcap, intr, with_color=True)
            ref_depth = np.median(depths, axis=0).astype(np.uint16)
            ref_rgb = np.median(colors, axis=0).astype(np.uint8)
        scene = CalibrationScene(exo_urdf, kin, auto_masks(scene, initial, intr, ref_depth, ref_rgb),
                                 samples=scene.samples)
        if play.heldout:
            held = CalibrationScene(exo_urdf, kin, play.heldout, samples=scene.samples)
            play.heldout = auto_masks(held, initial, intr, ref_depth, ref_rgb)
        report["masks"] = "auto (depth foreground, calibrate.automask)"
    timings["load_play"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    if args.optimizer == "lm":
        # Automatic masks leave whole links unseen (the wrist behind the hands): hold what the data
        # cannot see near its start with a prior twice as wide as the expected initial error.
        prior = (0.04, np.radians(4.0), np.radians(4.0)) if auto else None
        result = refine_lm(scene, initial, intr, LMOptions(n_threads=args.threads, prior_sigma=prior,
                                                           beta=args.beta))
    else:
        result = refine(scene, initial, intr, RefineOptions(n_threads=args.threads, beta=args.beta))
    refined = result.calibration
    timings["refine"] = time.perf_counter() - t2
    save_calibration(refined, out)

    # Numbers, images.
    t3 = time.perf_counter()
    before = render_differences(scene, initial, initial, intr)
    after = render_differences(scene, initial, refined, intr)
    report.update({"mask_diff_pct": after["mask_diff_pct"], "depth_diff_mm": after["depth_diff_mm"]})
    report["initial"] = {"mask_diff_pct": before["mask_diff_pct"], "depth_diff_mm": before["depth_diff_mm"]}
    report["frames"] = {"refinement": len(play.train), "heldout": len(play.heldout),
                        "with_masks": play.frames_with_masks}
    if play.heldout:
        report["heldout"] = {"initial": render_differences(scene, initial, initial, intr, frames=play.heldout),
                             "refined": render_differences(scene, initial, refined, intr, frames=play.heldout)}
    truth_path = paths.ground_truth_dir / "calibration.yaml"
    if truth_path.is_file():
        truth = load_calibration(truth_path)
        per_arm_initial = calibration_errors(initial, truth)
        per_arm = calibration_errors(refined, truth)
        report.update(summarise_errors(per_arm))
        report["initial"].update(summarise_errors(per_arm_initial))
        report["per_arm"] = {"initial": per_arm_initial, "refined": per_arm}
        report["truth"] = str(truth_path)
    write_overlays(out.parent, scene, initial, {"before": initial, "after": refined}, intr)
    write_loss_curve(out.parent / "loss_curve.png", result.history)
    timings["report"] = time.perf_counter() - t3
    report["paper"] = PAPER
    report["history"] = result.history
    report["seconds_by_stage"] = timings
    report["seconds"] = time.perf_counter() - t0
    report["calibration"] = str(out)
    write_report(out.parent / "calibration_report.json", report)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.debug else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    try:
        report = run(args)
    except InputError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    print(summary_text(report), file=sys.stderr)
    print(f"wrote {report['calibration']} (+ calibration_report.json, overlays, loss_curve.png)", file=sys.stderr)
    return 0
