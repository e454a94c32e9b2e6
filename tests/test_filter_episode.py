"""Episode filter rejections and the RISE-2 keyframe rule (against a plain reference loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.calibration import CameraIntrinsics
from schemas.config import ArmSpec, DatasetConfig, KeyframeThresholds
from schemas.episode import IngestedEpisode, PoseEpisode
from stages.filter import episode_duration_s, filter_episode, keyframe_mask

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))


def reference_keyframes(state: np.ndarray, n_arms: int, t: KeyframeThresholds) -> np.ndarray:
    """The rule as written: compare every frame with the last kept one, arm by arm."""
    keep = np.zeros(len(state), bool)
    keep[0] = True
    last = 0
    for i in range(1, len(state)):
        for a in range(n_arms):
            s, r = state[i, 10 * a:10 * a + 10].astype(float), state[last, 10 * a:10 * a + 10].astype(float)
            moved = np.linalg.norm(s[:3] - r[:3]) > t.translation_m
            Ri = np.vstack([s[3:6], s[6:9], np.cross(s[3:6], s[6:9])])
            Rl = np.vstack([r[3:6], r[6:9], np.cross(r[3:6], r[6:9])])
            turned = np.arccos(np.clip((np.trace(Rl.T @ Ri) - 1) / 2, -1, 1)) > t.rotation_rad
            gripped = abs(s[9] - r[9]) > t.gripper_m
            if moved or turned or gripped:
                keep[i] = True
                last = i
                break
    return keep


def random_walk_state(n: int, n_arms: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    blocks = []
    for _ in range(n_arms):
        xyz = np.cumsum(rng.normal(scale=0.002, size=(n, 3)), axis=0)
        rotvec_steps = rng.normal(scale=0.03, size=(n, 3))
        R = [Rotation.identity()]
        for step in rotvec_steps[1:]:
            R.append(Rotation.from_rotvec(step) * R[-1])
        m = Rotation.concatenate(R).as_matrix()
        grip = np.clip(np.cumsum(rng.normal(scale=0.002, size=n)), 0, 0.1)
        blocks.append(np.concatenate([xyz, m[:, :2, :].reshape(n, 6), grip[:, None]], axis=1))
    return np.concatenate(blocks, axis=1).astype(np.float32)


@pytest.mark.parametrize(("n_arms", "seed"), [(1, 0), (2, 1), (2, 2)])
def test_keyframes_match_reference(n_arms: int, seed: int) -> None:
    state = random_walk_state(600, n_arms, seed)
    t = KeyframeThresholds()
    mask = keyframe_mask(state, n_arms, t)
    ref = reference_keyframes(state, n_arms, t)
    np.testing.assert_array_equal(mask, ref)
    assert 0.1 < mask.mean() < 0.9  # the thresholds actually bite


def test_keyframes_each_criterion() -> None:
    t = KeyframeThresholds(translation_m=0.005, rotation_rad=math.pi / 24, gripper_m=0.005)
    base = np.concatenate([np.zeros(3), np.eye(3)[:2].reshape(6), [0.0]])
    state = np.tile(base, (8, 1))
    state[1, 0] = 0.004  # below 5 mm: dropped
    state[2:, 0] = 0.0051  # 5.1 mm from frame 0: kept; no further move until frame 6
    state[3:, 3:9] = Rotation.from_rotvec([0, 0, math.pi / 24 + 1e-3]).as_matrix()[:2].reshape(6)  # kept
    state[4:, 9] = 0.004  # gripper 4 mm: dropped
    state[5:, 9] = 0.0095  # 9.5 mm from frame 3's 0: kept
    state[6:, 0] = 0.0051 + 0.003  # accumulates with 7 (last kept is 5): 3 mm then 6 mm
    state[7:, 0] = 0.0051 + 0.006
    assert keyframe_mask(state, 1, t).tolist() == [True, False, True, True, False, True, False, True]
    assert keyframe_mask(np.zeros((0, 10)), 1, t).shape == (0,)


def make(n: int = 30, *, fps: float = 10.0, frames_in: int | None = None, drops: dict[str, int] | None = None,
         joints: np.ndarray | None = None, violations: int = 0, sampling: str = "none"
         ) -> tuple[IngestedEpisode, PoseEpisode, DatasetConfig]:
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (n, 7)) if joints is None else joints
    ep = IngestedEpisode(
        label="x.mcap#0", source_file="x.mcap", task="t",
        intrinsics=CameraIntrinsics(width=2, height=2, K=np.eye(3)),
        stamps_ns=(np.arange(n) * 1e9 / fps).astype(np.int64), source_frame_index=np.arange(n),
        rgb=np.zeros((n, 2, 2, 3), np.uint8), depth_mm=np.zeros((n, 2, 2), np.uint16),
        joints_rad={"left": q}, gripper_width_m={"left": np.full(n, 0.05)},
        frames_in=n if frames_in is None else frames_in, drops=drops or {})
    pose = PoseEpisode(T_camera_tcp={"left": np.tile(np.eye(4), (n, 1, 1))},
                       state=random_walk_state(n, 1, 3), joints=np.zeros((n, 8), np.float32),
                       joint_limit_violations={"left": violations})
    config = DatasetConfig(task="t", robot_urdf="builtin:rizon4", exoskeleton_urdf="builtin:airexo2",
                           arms={"left": ArmSpec(joints=ARM_JOINTS)}, sampling=sampling)  # type: ignore[arg-type]
    return ep, pose, config


def test_good_episode_kept() -> None:
    verdict = filter_episode(*make(20))  # 20 frames at 10 Hz = exactly 2 s
    assert verdict.keep and verdict.reasons == []
    assert verdict.frame_keep.all() and verdict.frame_keep.shape == (20,)


def test_keyframe_sampling_in_verdict() -> None:
    ep, pose, config = make(300, sampling="keyframes")
    verdict = filter_episode(ep, pose, config)
    np.testing.assert_array_equal(verdict.frame_keep, keyframe_mask(pose.state, 1, config.keyframes))
    assert not verdict.frame_keep.all()


def test_rejections() -> None:
    assert episode_duration_s(np.array([0, 100_000_000, 200_000_000])) == pytest.approx(0.3)
    short = filter_episode(*make(19))
    assert not short.keep and "too short" in short.reasons[0] and "1.90 s" in short.reasons[0]

    dropped = filter_episode(*make(30, frames_in=40, drops={"no depth": 6, "joint gap": 4}))
    assert not dropped.keep and "10 of 40 frames dropped" in dropped.reasons[0] and "no depth: 6" in dropped.reasons[0]
    assert filter_episode(*make(30, frames_in=40, drops={"no depth": 8})).keep  # 20 % is allowed

    limits = filter_episode(*make(violations=3))
    assert limits.reasons == ["left arm: joint limits exceeded in 3 of 30 frames"]

    q = np.random.default_rng(1).uniform(-1, 1, (30, 7))
    q[5, 2] = np.nan
    nan = filter_episode(*make(joints=q))
    assert not nan.keep and "NaN" in nan.reasons[0] and "1 of 30 frames" in nan.reasons[0]

    frozen = filter_episode(*make(joints=np.tile(np.linspace(-1, 1, 7), (30, 1))))
    assert not frozen.keep and "frozen" in frozen.reasons[0]
    # One joint moving is enough to count as alive.
    alive = np.tile(np.linspace(-1, 1, 7), (30, 1))
    alive[:, 6] += np.linspace(0, 1e-3, 30)
    assert filter_episode(*make(joints=alive)).keep

    ep, pose, config = make()
    ep.encoder_stats = {"left": {"nan_readings": 2, "ptp_rad": [0.0] * 7}}
    reasons = filter_episode(ep, pose, config).reasons
    assert any("2 raw readings" in r for r in reasons) and any("frozen" in r for r in reasons)

    several = filter_episode(*make(10, frames_in=20, drops={"gap": 10}, violations=1))
    assert len(several.reasons) == 3
