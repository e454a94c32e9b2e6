"""The sample's robot play dataset (``tools.sample.play``): a contract folder whose joints are the robot's own.

Checked with the pipeline's own code: the folder validates, ingest returns the true joints, our
render of the robot at the ingested joints covers exactly the robot in the recorded frames, and
the robot there looks clearly different from that render while the rest of the frame is the
empty workspace plus sensor noise. Numbers measured on the short play, seed 0 (31 frames):
mask IoU >= 0.9998, joint error <= 8e-5 rad, in-mask mean |RGB difference| 98-106 levels,
outside the robot 1.2-3.4 levels against the reference, robot depth median error ~4 mm.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from pipeline.resources import episode_renders
from schemas.calibration import Calibration, load_calibration
from schemas.config import DatasetConfig, DatasetPaths, load_dataset_config
from schemas.episode import IngestedEpisode
from stages.ingest import ingest_episode, read_reference, scan_episodes
from stages.visual import EpisodeRenders
from tools.sample.generate import _RNG_SCENE, ARM_JOINTS
from tools.sample.play import PLAY_TASK, RECORDING_NAME, generate_play
from tools.sample.scene import build_scene
from tools.sample.seeds import seeded_rng as _rng

IN_MASK_MIN_LEVELS = 40.0
"""Our render vs the recorded robot: measured >= 98 levels per frame; a plain look would be ~3 (noise)."""
OUTSIDE_MAX_LEVELS = 6.0
"""Recorded frame vs the reference's median outside the robot: measured <= 3.4 (noise, JPEG, exposure)."""


@pytest.fixture(scope="module")
def play(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The short play written inside a sample-like folder (``<root>/sample/play``), ingested once."""
    root = tmp_path_factory.mktemp("play")
    out = root / "sample" / "play"
    summary = generate_play(out, seed=0, short=True)
    config = load_dataset_config(out / "dataset.yaml")
    calibration = load_calibration(out / "calibration.yaml")
    lower = {arm: ArmKinematics(resolve_urdf(config.robot_urdf), spec.joints).joint_lower_rad
             for arm, spec in config.arms.items()}
    spans = scan_episodes(out / "recordings" / RECORDING_NAME)
    episode = ingest_episode(spans[0], config, calibration, lower)
    return {"root": root, "out": out, "summary": summary, "config": config, "calibration": calibration,
            "spans": spans, "episode": episode, "truth": dict(np.load(out / "ground_truth" / "play_000.npz"))}


def _renders(ep: IngestedEpisode, config: DatasetConfig, calibration: Calibration) -> EpisodeRenders:
    return episode_renders(joints_rad=ep.joints_rad, gripper_width_m=ep.gripper_width_m, intrinsics=ep.intrinsics,
                          T_camera_base={a: calibration.arms[a].T_camera_base for a in ep.joints_rad},
                          robot_urdf=config.robot_urdf, exo_urdf=config.exoskeleton_urdf,
                          joint_names={a: config.arms[a].joints for a in ep.joints_rad})


def test_folder_validates_as_a_robot_play_dataset(play: dict) -> None:
    config, calibration, summary = play["config"], play["calibration"], play["summary"]
    assert config.task == PLAY_TASK
    assert config.robot_urdf == config.exoskeleton_urdf == "builtin:rizon4"
    assert config.arm_names == ["left", "right"] and config.fps is None  # like the sample: the camera's rate
    assert all(spec.joints == ARM_JOINTS for spec in config.arms.values())
    scene = build_scene(_rng(0, _RNG_SCENE))  # the sample's scene for seed 0: its true camera pose
    assert calibration.camera is not None
    np.testing.assert_allclose(calibration.camera.K, scene.intrinsics.K)
    for arm, cal in calibration.arms.items():
        np.testing.assert_allclose(cal.T_camera_base, scene.T_camera_base(arm), atol=1e-12)
        np.testing.assert_array_equal(cal.encoder_zero_rad, np.zeros(7))
        np.testing.assert_array_equal(cal.joint_sign, np.ones(7))
        np.testing.assert_allclose(cal.gripper.width_m(np.array([0.0, 0.03, 0.1])), [0.0, 0.03, 0.1])
    assert 25 <= summary["frames"] <= 40 and (summary["width"], summary["height"]) == (640, 360)
    assert (play["out"] / "reference.mcap").is_file()


def test_play_folder_is_not_a_recording_of_the_sample(play: dict) -> None:
    """``<sample>/play`` sits beside ``<sample>/recordings``; the sample's recordings are only that folder's."""
    sample = play["out"].parent
    (sample / "recordings").mkdir()
    own = sample / "recordings" / "session_000.mcap"
    own.write_bytes(b"")
    assert DatasetPaths(sample).recordings() == [own]


def test_ingest_returns_the_true_joints(play: dict) -> None:
    ep, truth = play["episode"], play["truth"]
    assert len(play["spans"]) == 1  # no /episode markers: the file is one episode
    assert ep.task == PLAY_TASK and ep.n_frames == ep.frames_in == play["summary"]["frames"]
    assert sum(ep.drops.values()) == 0
    np.testing.assert_array_equal(ep.stamps_ns, truth["stamps_ns"])
    for k, arm in enumerate(play["config"].arm_names):
        q_err = np.abs(ep.joints_rad[arm] - truth["joints"][:, 8 * k:8 * k + 7])
        w_err = np.abs(ep.gripper_width_m[arm] - truth["joints"][:, 8 * k + 7])
        assert q_err.max() < 1e-3, (arm, q_err.max())
        assert w_err.max() < 1e-3, (arm, w_err.max())
        # The play really moves: the joints travel (tenths of a radian in 2.5 s) and the gripper works.
        travel = np.ptp(ep.joints_rad[arm], axis=0)
        assert travel.max() > 0.3 and travel.mean() > 0.15, travel
        assert np.ptp(ep.gripper_width_m[arm]) > 0.01


def test_our_render_covers_the_recorded_robot_and_looks_different(play: dict) -> None:
    ep, truth = play["episode"], play["truth"]
    renders = _renders(ep, play["config"], play["calibration"])
    _, ref_rgb = read_reference(play["out"] / "reference.mcap", ep.intrinsics, with_color=True)
    empty = np.median(ref_rgb.astype(np.float32), axis=0)  # the workspace without the robot
    kernel = np.ones((3, 3), np.uint8)
    for i in range(0, ep.n_frames, 5):
        ours = renders.robot(i)
        mask = ours.depth_m > 0
        gt = truth["robot_mask"][i]
        assert mask.sum() > 5000  # both arms in view
        assert (mask & gt).sum() / (mask | gt).sum() > 0.99, i
        # Recorded depth on the robot is the robot's surface, up to the sensor's noise.
        depth_mm = ep.depth_mm[i].astype(np.float32)
        on = mask & (depth_mm > 0)
        assert on.sum() > 0.9 * mask.sum()
        assert np.median(np.abs(depth_mm[on] - 1000.0 * ours.depth_m[on])) < 10.0, i
        # The look: far from our plain render inside the robot (JPEG-blurred edges left out) ...
        rec = ep.rgb[i].astype(np.float32)
        inner = cv2.erode(mask.astype(np.uint8), kernel, iterations=2).astype(bool)
        inside = np.abs(ours.rgb[inner].astype(np.float32) - rec[inner]).mean()
        assert inside > IN_MASK_MIN_LEVELS, (i, inside)
        # ... and only sensor noise away from it (no shadows, no objects: the empty workspace).
        outer = ~cv2.dilate(mask.astype(np.uint8), kernel, iterations=4).astype(bool)
        outside = np.abs(rec[outer] - empty[outer]).mean()
        assert outside < OUTSIDE_MAX_LEVELS, (i, outside)


def test_same_seed_same_bytes(play: dict, tmp_path: Path) -> None:
    again = tmp_path / "again"
    generate_play(again, seed=0, short=True)
    for rel in (f"recordings/{RECORDING_NAME}", "reference.mcap", "dataset.yaml", "calibration.yaml",
                "ground_truth/play_000.npz"):
        assert (again / rel).read_bytes() == (play["out"] / rel).read_bytes(), rel
