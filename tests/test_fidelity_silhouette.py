"""Recovering the visible robot from a converted dataset's depth when the robot carries camera depth noise."""

from __future__ import annotations

import numpy as np

from tools.fidelity.evaluate import visible_robot
from tools.fidelity.metrics import iou


def test_visible_robot_with_camera_matched_depth_noise() -> None:
    rng = np.random.default_rng(0)
    h, w = 120, 160
    robot_m = np.zeros((h, w), np.float32)
    robot_m[20:100, 30:130] = np.linspace(1.2, 2.0, 100, dtype=np.float32)[None, :]  # 1.2 .. 2 m away
    rendered = robot_m > 0
    truth = rendered.copy()
    truth[40:60, 50:90] = False  # an object 150 mm in front of the robot hides this part
    sigma_mm = 3.0 * robot_m**2  # k = 0.003 m / m^2, as a D4xx-like sensor: 4.3 .. 12 mm
    adapted = np.full((h, w), 2600, np.int32)  # the table behind
    adapted[rendered] = np.round(robot_m[rendered] * 1000 + sigma_mm[rendered] * rng.standard_normal(rendered.sum()))
    adapted[40:60, 50:90] = np.round(robot_m[40:60, 50:90] * 1000) - 150
    holes = rng.random((h, w)) < 0.01  # dropouts on the robot: its colour still shows it
    adapted[holes & truth] = 0
    got = visible_robot(robot_m, adapted.astype(np.uint16))
    assert iou(got, truth) > 0.995
    assert not got[40:60, 50:90].any()  # the occluder stays in front
    # without noise the test is the exact one (2 mm): 3 mm off is not the robot
    exact = np.where(rendered, np.round(robot_m * 1000), 2600).astype(np.int32)
    exact[30, 40] += 3
    got = visible_robot(robot_m, exact.astype(np.uint16))
    assert not got[30, 40] and got.sum() == rendered.sum() - 1
