"""Sample pieces that need no rendering: encoder simulation, clocks, kinematics helpers, motion planning."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from kinematics.mapping import encoders_to_gripper_width, encoders_to_joints
from tools.sample import encoders, timing
from tools.sample.generate import ARM_JOINTS, TCP_LINK, TCP_OFFSET_M, plan_files
from tools.sample.ik import FastArmFk, solve_ik
from tools.sample.motion import SEED_Q_RAD, plan_episode
from tools.sample.scene import build_scene

HALF_TICK = encoders.ENCODER_RESOLUTION_RAD / 2


@pytest.fixture(scope="module")
def robot() -> tuple[ArmKinematics, FastArmFk]:
    urdf = resolve_urdf("builtin:rizon4")
    return (ArmKinematics(urdf, ARM_JOINTS, tcp_link=TCP_LINK, tcp_offset_m=TCP_OFFSET_M),
            FastArmFk(urdf, ARM_JOINTS, TCP_LINK, TCP_OFFSET_M))


def test_encoders_invert_through_mapping_within_half_a_tick(robot) -> None:
    kin, _ = robot
    rng = np.random.default_rng(1)
    lower, upper = kin.joint_lower_rad, kin.joint_upper_rad
    # Stay half a tick inside the limits: a reading rounded past the lower limit legitimately wraps.
    q = rng.uniform(lower + HALF_TICK, upper - HALF_TICK, size=(2000, 7))
    for _ in range(5):
        sign = encoders.random_joint_signs(rng)
        zero = encoders.random_encoder_zeros(rng, sign, np.zeros(7))
        enc = encoders.joints_to_encoders(q, zero, sign)
        assert enc.min() >= 0.0 and enc.max() < 2 * np.pi
        ticks = enc / encoders.ENCODER_RESOLUTION_RAD
        np.testing.assert_allclose(ticks, np.rint(ticks), atol=1e-6)  # 12-bit readings
        back = encoders_to_joints(enc, zero, sign, lower)
        assert np.abs(back - q).max() <= HALF_TICK + 1e-9
        exact = encoders_to_joints(encoders.joints_to_encoders(q, zero, sign, quantize=False), zero, sign, lower)
        np.testing.assert_allclose(exact, q, atol=1e-9)


def test_encoder_zeros_are_ticks_signs_mixed_and_seams_near_home() -> None:
    rng = np.random.default_rng(2)
    q_home = SEED_Q_RAD
    for _ in range(20):
        sign = encoders.random_joint_signs(rng)
        assert set(sign.tolist()) == {-1.0, 1.0}
        zero = encoders.random_encoder_zeros(rng, sign, q_home)
        ticks = zero / encoders.ENCODER_RESOLUTION_RAD
        np.testing.assert_allclose(ticks, np.rint(ticks), atol=1e-6)
        home = encoders.joints_to_encoders(q_home[None], zero, sign)[0]
        near_seam = np.minimum(home, 2 * np.pi - home) < 0.05
        assert near_seam.sum() >= encoders.N_WRAPPING_JOINTS


def test_gripper_encoder_round_trip_both_directions() -> None:
    rng = np.random.default_rng(3)
    width = rng.uniform(0.0, 0.1, 500)
    for inverted in (False, True):
        mapping = encoders.random_gripper_mapping(rng, inverted=inverted)
        assert (mapping.encoder_open_rad < mapping.encoder_closed_rad) == inverted
        enc = encoders.gripper_to_encoder(width, mapping)
        assert 0.0 < enc.min() and enc.max() < 2 * np.pi
        back = encoders_to_gripper_width(enc, mapping)
        span = abs(mapping.encoder_open_rad - mapping.encoder_closed_rad)
        assert np.abs(back - width).max() <= HALF_TICK / span * 0.1 + 1e-12


def test_stamps_increase_with_rate_and_bounded_jitter() -> None:
    rng = np.random.default_rng(4)
    start, end = 10**18, 10**18 + 3 * 10**9
    cam = timing.jittered_stamps_ns(start, end, timing.CAMERA_RATE_HZ, timing.CAMERA_JITTER_S, rng)
    enc = timing.jittered_stamps_ns(start, end, timing.ENCODER_RATE_HZ, timing.ENCODER_JITTER_S, rng)
    assert len(cam) == 37 and len(enc) == 301
    for stamps, rate in ((cam, timing.CAMERA_RATE_HZ), (enc, timing.ENCODER_RATE_HZ)):
        d = np.diff(stamps)
        assert d.min() > 0 and stamps[0] >= start and stamps[-1] <= end
        assert abs(np.median(d) / 1e9 - 1 / rate) < 0.1 / rate
        assert np.std(d) > 0  # jitter is there


def test_fast_fk_matches_pipeline_kinematics(robot) -> None:
    kin, fk = robot
    rng = np.random.default_rng(5)
    q = rng.uniform(kin.joint_lower_rad, kin.joint_upper_rad, size=(64, 7))
    T, J = fk.fk(q, jacobian=True)
    np.testing.assert_allclose(T, kin.tcp_pose(q), atol=1e-12)
    eps = 1e-7  # finite differences of the position rows
    for j in range(7):
        dq = q.copy()
        dq[:, j] += eps
        np.testing.assert_allclose((fk.fk(dq)[0][:, :3, 3] - T[:, :3, 3]) / eps, J[:, :3, j], atol=1e-5)


def test_ik_reaches_tool_down_targets(robot) -> None:
    _, fk = robot
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, :3, :3] = np.diag([-1.0, 1.0, -1.0])
    T[:, :3, 3] = [[0.45, -0.2, 0.05], [0.6, 0.1, 0.2], [0.5, 0.3, 0.1], [0.4, -0.1, 0.3], [0.7, 0.0, 0.05],
                   [0.55, -0.35, 0.12]]
    q, pos_err, rot_err = solve_ik(fk, T, SEED_Q_RAD, SEED_Q_RAD, iterations=200)
    assert pos_err.max() < 1e-3 and rot_err.max() < 1e-3
    assert np.all(q >= fk.lower_rad) and np.all(q <= fk.upper_rad)


@pytest.mark.parametrize("short", [True, False])
def test_plans_stay_inside_limits_and_wrap_some_encoders(robot, short: bool) -> None:
    kin, fk = robot
    for seed in range(3):
        scene = build_scene(np.random.default_rng([seed, 0]))
        files = plan_files(scene, {a: fk for a in scene.arms}, seed, 3, short)
        assert [len(f.slots) for f in files] == [2, 1] and files[0].markers and not files[1].markers
        for fp in files:
            for slot in fp.slots:
                t = np.linspace(0.0, slot.plan.duration_s, 400)
                for motion in slot.plan.arms.values():
                    q = motion.q(t)
                    assert np.all(q > kin.joint_lower_rad + 0.05) and np.all(q < kin.joint_upper_rad - 0.05)
                    w = motion.gripper_width_m(t)
                    assert 0.0 <= w.min() and w.max() <= 0.1
                    assert motion.grasp_t_s is not None and (short or motion.release_t_s is not None)
                    # The gripper closes on the object: a narrower width while holding it.
                    assert w.min() < w[0] - 0.01
    # Wrap-around really happens with the seams placed near home.
    scene = build_scene(np.random.default_rng([0, 0]))
    plan = plan_episode(scene, {a: fk for a in scene.arms}, 11.0, False, np.random.default_rng(7))
    q = plan.arms["left"].q(np.linspace(0, 11.0, 1100))
    sign = encoders.random_joint_signs(np.random.default_rng(8))
    zero = encoders.random_encoder_zeros(np.random.default_rng(9), sign, q[0])
    enc = encoders.joints_to_encoders(q, zero, sign)
    assert (np.abs(np.diff(enc, axis=0)) > np.pi).any()
