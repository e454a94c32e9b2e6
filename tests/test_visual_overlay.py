"""Robot overlay z-test, feathering, refiners and the depth adaptor on synthetic cases (known answers)."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.errors import InputError
from stages.depth_adapt import (
    DepthConfig,
    adapt_depth,
    episode_reference_depth,
    median_valid_depth,
    reference_scene,
)
from stages.overlay import OverlayConfig, composite_robot, feather_alpha
from stages.refine import Harmoniser, MaskOnly, make_refiner

H, W = 40, 60


def _robot() -> tuple[np.ndarray, np.ndarray]:
    rgb = np.zeros((H, W, 3), np.uint8)
    depth = np.zeros((H, W), np.float32)
    rgb[10:30, 10:50] = (200, 30, 30)
    depth[10:30, 10:50] = 0.8
    return rgb, depth


def test_object_in_front_of_robot_stays_in_front() -> None:
    scene = np.full((H, W, 3), 100, np.uint8)
    scene_depth = np.full((H, W), 1000, np.uint16)  # table behind the robot
    cup = np.zeros((H, W), bool)
    cup[15:25, 20:30] = True
    scene[cup] = (10, 200, 10)
    scene_depth[cup] = 500  # in front of the robot (800 mm)
    scene_depth[0:5, :] = 0  # no reading: the robot wins there (none here, robot starts at row 10)
    robot_rgb, robot_depth = _robot()
    out, visible = composite_robot(scene, scene_depth, robot_rgb, robot_depth, OverlayConfig(feather_px=0))
    assert (out[cup] == (10, 200, 10)).all()
    assert not visible[cup].any()
    robot_px = (robot_depth > 0) & ~cup
    assert visible[robot_px].all()
    assert (out[robot_px] == (200, 30, 30)).all()
    assert (out[robot_depth == 0] == 100).all()


def test_robot_wins_where_scene_depth_unknown_and_within_margin() -> None:
    scene = np.full((H, W, 3), 100, np.uint8)
    scene_depth = np.full((H, W), 796, np.uint16)  # 4 mm in front of the robot (contact)
    scene_depth[:, :20] = 0
    robot_rgb, robot_depth = _robot()
    _, visible = composite_robot(scene, scene_depth, robot_rgb, robot_depth, OverlayConfig(z_margin_mm=5))
    assert visible[robot_depth > 0].all()
    _, visible = composite_robot(scene, scene_depth, robot_rgb, robot_depth, OverlayConfig(z_margin_mm=0))
    assert visible[robot_depth > 0].sum() == visible[:, :20][robot_depth[:, :20] > 0].sum()


def test_feather_is_inward_only() -> None:
    m = np.zeros((9, 9), bool)
    m[2:7, 2:7] = True
    a = feather_alpha(m, 1)
    assert (a[~m] == 0).all()
    assert a[4, 4] == 1.0
    assert 0 < a[2, 4] < 1.0


def test_depth_adaptor_keeps_invalid_invalid_and_fills_human_region() -> None:
    depth = np.full((H, W), 1000, np.uint16)
    depth[0:4, 0:4] = 0  # invalid reading outside the human: stays 0
    human = np.zeros((H, W), bool)
    human[20:40, 0:10] = True
    depth[human] = 600
    background = np.full((H, W), 1000, np.uint16)
    background[35:40, 0:10] = 0  # never seen behind the human: stays invalid, not invented
    out, robot = adapt_depth(depth, human, background, None)
    assert (out[0:4, 0:4] == 0).all()
    assert (out[20:35, 0:10] == 1000).all()
    assert (out[35:40, 0:10] == 0).all()
    assert not robot.any()
    # robot merged by z-test: nearer than the scene wins, and by default over invalid pixels too
    robot_depth = np.zeros((H, W), np.float32)
    robot_depth[0:30, 0:10] = 0.7004
    out, robot = adapt_depth(depth, human, background, robot_depth)
    assert (out[0:30, 0:10] == 700).all() and robot[0:30, 0:10].all()
    assert out.dtype == np.uint16
    out, robot = adapt_depth(depth, human, background, robot_depth, DepthConfig(robot_over_invalid=False))
    assert (out[0:4, 0:4] == 0).all() and not robot[0:4, 0:4].any()


def test_reference_depth_median_and_episode_reference() -> None:
    frames = [np.full((2, 2), v, np.uint16) for v in (1000, 1010, 0, 990)]
    frames[1][0, 0] = 0
    med = median_valid_depth(frames)
    assert med[1, 1] == 1000 and med[0, 0] == 995  # invalid readings are not votes
    assert (median_valid_depth([np.zeros((2, 2), np.uint16)]) == 0).all()
    ref = reference_scene(frames, [np.full((2, 2, 3), 9, np.uint8)] * 4)
    assert ref.rgb is not None and (ref.rgb == 9).all()
    first = np.array([[800, 0], [700, 700]], np.uint16)
    mask = np.array([[False, False], [True, False]])
    ep = episode_reference_depth(first, mask, np.full((2, 2), 1000, np.uint16))
    assert ep.tolist() == [[800, 1000], [1000, 700]]


def test_refiners() -> None:
    robot_rgb, robot_depth = _robot()
    m = robot_depth > 0
    scene = np.full((H, W, 3), 128, np.uint8)
    h = Harmoniser()
    first = h(robot_rgb, m, scene)  # neutral grey scene, first frame: no change
    np.testing.assert_array_equal(first, robot_rgb)
    darker = h(robot_rgb, m, (scene * 0.5).astype(np.uint8))  # exposure halves; smoothing -> partial
    assert darker[m][:, 0].mean() < robot_rgb[m][:, 0].mean()
    assert (darker[~m] == 0).all()
    flat = MaskOnly((5, 6, 7))(robot_rgb, m, scene)
    assert (flat[m] == (5, 6, 7)).all()
    with pytest.raises(InputError):
        make_refiner("controlnet")
    with pytest.raises(InputError):
        make_refiner("bogus")


def test_temporal_depth_filter_averages_static_keeps_invalid_and_follows_changes() -> None:
    from stages.depth_adapt import TemporalDepthFilter

    rng = np.random.default_rng(0)
    f = TemporalDepthFilter(1, 3, max_frames=16, sigma_per_m2=0.003)
    outs = []
    for t in range(16):
        d = np.array([[1000 + rng.normal(0, 3), 0 if t % 2 else 1000, 1000 if t < 8 else 600]])
        outs.append(f(np.round(d).astype(np.uint16)))
    # static pixel: the average of 16 readings is within ~1 mm of the truth (a reading is ~3 mm off)
    assert abs(int(outs[-1][0, 0]) - 1000) <= 2
    assert [int(o[0, 1]) for o in outs[:4]] == [1000, 0, 1000, 0]  # invalid stays invalid
    assert int(outs[8][0, 2]) == 600  # the surface moved: restart, no smearing between 1000 and 600
