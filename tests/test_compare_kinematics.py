"""Kinematic statistics on hand-made state arrays: layout detection, derivatives, gripper events, consistency."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from schemas.features import state_names
from tools.compare.distances import feature_distances
from tools.compare.kinematics import (
    action_consistency,
    derivatives,
    detect_layout,
    gripper_events,
    kinematic_stats,
    ldlj,
    pair_arms,
)
from tools.compare.loading import LoadedDataset


def _loaded(state: np.ndarray, episode: np.ndarray, names: list[str], fps: float = 10.0,
            action: np.ndarray | None = None) -> LoadedDataset:
    """A LoadedDataset over arrays (no LeRobot dataset behind it: only ``meta.fps/features`` are read)."""
    features = {"observation.state": {"dtype": "float32", "shape": (state.shape[1],), "names": names},
                "action": {"dtype": "float32", "shape": (state.shape[1],), "names": names}}
    fake = SimpleNamespace(meta=SimpleNamespace(fps=fps, features=features))
    lowdim = {"observation.state": state, "action": state if action is None else action}
    n = state.shape[0]
    return LoadedDataset(label="x", spec="x", dataset=fake, episodes=sorted(set(episode.tolist())),
                         episode_index=episode, frame_index=np.zeros(n, int), timestamp=np.zeros(n), lowdim=lowdim)


def test_detects_our_layout_for_two_arms() -> None:
    names = state_names(["left", "right"])
    layout = detect_layout(names)
    assert [x.arm for x in layout] == ["left", "right"]
    left, right = layout
    assert left.pos == [0, 1, 2] and left.rot6d == list(range(3, 9)) and left.gripper == 9
    assert right.pos == [10, 11, 12] and right.gripper == 19 and left.how == "airexo names"


def test_generic_names_and_graceful_fallback() -> None:
    generic = detect_layout(["ee_pos_x", "ee_pos_y", "ee_pos_z", "gripper_pos"])
    assert len(generic) == 1 and generic[0].pos == [0, 1, 2] and generic[0].gripper == 3
    assert generic[0].how == "generic xyz names"
    # Joint-space datasets have no position: nothing, not a guess.
    assert detect_layout([f"joint{i}" for i in range(7)]) == []
    only_gripper = detect_layout(["shoulder", "elbow", "gripper"])
    assert only_gripper[0].pos is None and only_gripper[0].gripper == 2
    # One arm each but named differently: still paired.
    a = detect_layout(state_names(["left"]))
    assert len(pair_arms(a, generic)) == 1


def test_derivatives_of_constant_velocity() -> None:
    n = 30
    pos = np.zeros((n, 3))
    pos[:, 0] = 0.01 * np.arange(n)  # 1 cm a frame at 10 fps = 0.1 m/s
    d = _loaded(pos, np.zeros(n, int), ["a", "b", "c"])
    out = derivatives(d, pos)
    np.testing.assert_allclose(out["speed"], 0.1, atol=1e-12)
    np.testing.assert_allclose(out["accel"], 0.0, atol=1e-9)
    assert out["jerk"].size == n - 3
    # Episodes are differentiated separately: a jump between episodes is no speed.
    two = _loaded(np.concatenate([pos, pos + 5.0]), np.repeat([0, 1], n), ["a", "b", "c"])
    assert derivatives(two, two.lowdim["observation.state"])["speed"].max() == pytest.approx(0.1)


def test_ldlj_prefers_smooth_motion() -> None:
    n = 60
    t = np.linspace(0, 1, n)
    smooth = np.stack([0.2 * (10 * t**3 - 15 * t**4 + 6 * t**5), np.zeros(n), np.zeros(n)], axis=1)  # min-jerk
    rough = smooth + np.random.default_rng(0).normal(0, 0.002, smooth.shape)
    d = _loaded(smooth, np.zeros(n, int), ["a", "b", "c"])
    assert ldlj(d, smooth)[0] > ldlj(d, rough)[0]


def test_gripper_events_with_hysteresis() -> None:
    width = np.concatenate([np.full(10, 0.08), np.full(10, 0.01), np.full(10, 0.08)])
    # Chatter just around the middle must not count as events.
    width[5:8] = [0.045, 0.047, 0.044]
    d = _loaded(width[:, None], np.zeros(width.size, int), ["g"])
    ev = gripper_events(d, width, 0.01, 0.08)
    assert ev["closes"] == 1 and ev["opens"] == 1
    assert ev["events_per_minute"] == pytest.approx(2 / (30 / 10 / 60))


def test_action_consistency_tells_next_state_from_other_actions() -> None:
    n = 40
    state = np.cumsum(np.random.default_rng(1).normal(0, 0.01, (n, 3)), axis=0)
    nxt = np.concatenate([state[1:], state[-1:]])
    ep = np.zeros(n, int)
    good = action_consistency(_loaded(state, ep, list("abc"), action=nxt), "observation.state", "action")
    assert good["looks_like_next_state"] and max(good["mae_next"]) < 1e-12
    bad = action_consistency(_loaded(state, ep, list("abc"), action=state), "observation.state", "action")
    assert not bad["looks_like_next_state"]


def test_kinematic_stats_and_distances_on_two_sides() -> None:
    rng = np.random.default_rng(2)
    names = state_names(["left"])
    n, eps = 50, np.repeat(np.arange(4), 50)

    def side(z: float) -> np.ndarray:
        s = rng.normal(0, 0.02, (4 * n, 10))
        s[:, 2] += z
        s[:, 9] = np.where((np.arange(4 * n) % n) < n // 2, 0.08, 0.01)
        return s

    a, b = _loaded(side(0.7), eps, names), _loaded(side(0.9), eps, names)
    kin = kinematic_stats(a, b, "observation.state", "action")
    arm = kin["arms"][0]
    assert arm["arm_a"] == "left" and arm["workspace"]["a"]["mean"][2] == pytest.approx(0.7, abs=0.01)
    assert arm["gripper"]["a"]["closes"] == 4 and set(arm["smoothness"]) == {"speed", "accel", "jerk"}
    dist = feature_distances(a, b)
    top = dist["ranking"][0]
    assert top["dim"] == "left_tcp_z_m" and top["w1"] == pytest.approx(0.2, abs=0.01)
    # Missing state on one side: a note, no crash.
    c = _loaded(side(0.7), eps, names)
    c.lowdim.pop("observation.state")
    assert kinematic_stats(a, c, "observation.state", "action")["notes"]
