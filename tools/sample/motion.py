"""Plausible pick-and-place motions of the two arms, in joint space, as continuous functions of time.

Each arm's episode is a sequence of key poses (home, above the toy, at the toy, lifted, above its
basket slot, lowered into the basket, retreat, home) solved by IK with the gripper pointing down
and its fingers across the toy's narrow side. Between keys the joints follow minimum-jerk
profiles (rest to rest, C2 at the keys), the way a person slows down to grasp; on top, a few
tenths of a degree of smooth wobble, since no hand holds still. The gripper width follows its own
minimum-jerk keys (open, close on the toy's width, open to release). The right arm starts later so
the two grippers never meet above the basket. ``--short`` episodes pick and lift only.

The true joints are these continuous functions; the encoders sample them at 100 Hz and the
ground truth evaluates them at the colour stamps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tools.sample import shapes
from tools.sample.ik import FastArmFk, solve_ik
from tools.sample.scene import Scene, SceneObject

GRIPPER_HOME_WIDTH_M = 0.085
WOBBLE_RAD = 0.0025
"""Amplitude of each of the three sinusoids of the per-joint wobble."""
SEED_Q_RAD = np.array([0.0, -0.6, 0.0, 1.7, 0.0, 0.75, 0.0])
"""A Rizon 4 "ready" pose: elbow up, tool pointing down in front of the base (IK seed and rest posture)."""

# Nominal phase durations (s) of a full pick-and-place; scaled to the episode length.
PHASES_FULL = (("reach", 1.9), ("descend", 0.8), ("close", 0.5), ("lift", 0.8), ("transport", 1.9),
               ("lower", 0.7), ("open", 0.4), ("retreat", 0.7), ("home", 1.8))
PHASES_SHORT = (("reach", 1.0), ("descend", 0.45), ("close", 0.3), ("lift", 0.5))


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 10s^3 - 15s^4 + 6s^5 on [0, 1] (zero velocity and acceleration at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


@dataclass
class KeyTrack:
    """Rest-to-rest minimum-jerk interpolation through keys ``values`` (K, D) at strictly increasing ``times_s``."""

    times_s: np.ndarray  # (K,)
    values: np.ndarray  # (K, D)

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)
        i = np.clip(np.searchsorted(self.times_s, t, side="right") - 1, 0, len(self.times_s) - 2)
        t0, t1 = self.times_s[i], self.times_s[i + 1]
        s = min_jerk((t - t0) / (t1 - t0))
        return self.values[i] + s[:, None] * (self.values[i + 1] - self.values[i])


@dataclass
class ArmMotion:
    """One arm's true motion over an episode: joints (rad) and gripper width (m) as functions of time (s)."""

    joints: KeyTrack
    width: KeyTrack
    wobble_amp: np.ndarray  # (7, 3)
    wobble_freq_hz: np.ndarray  # (7, 3)
    wobble_phase: np.ndarray  # (7, 3)
    grasp_t_s: float | None = None  # gripper closed on the object
    release_t_s: float | None = None  # gripper opened above the basket (None: still held at the end)
    object_name: str | None = None

    def q(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 7) joints at times ``t_s`` (N,)."""
        t = np.asarray(t_s, dtype=np.float64)
        wob = np.sum(self.wobble_amp[None] * np.sin(2 * np.pi * self.wobble_freq_hz[None] * t[:, None, None]
                                                    + self.wobble_phase[None]), axis=2)
        return self.joints(t) + wob

    def gripper_width_m(self, t_s: np.ndarray) -> np.ndarray:
        """(N,) gripper opening at times ``t_s``."""
        return self.width(np.asarray(t_s, dtype=np.float64))[:, 0]


@dataclass
class EpisodePlan:
    """Both arms' motions over ``duration_s`` (time 0 = first colour frame of the episode)."""

    duration_s: float
    arms: dict[str, ArmMotion]
    grasped: dict[str, str] = field(default_factory=dict)  # arm -> object name


def _tool_down(yaw_rad: float, R_world_base: np.ndarray) -> np.ndarray:
    """World rotation of a downward tool: the seed pose's orientation turned by ``yaw_rad`` about world z."""
    R_base_tcp_seed = np.diag([-1.0, 1.0, -1.0])  # tool z down, fingers' axis (tcp y) along base y
    return shapes.rot_z(yaw_rad)[:3, :3] @ R_world_base @ R_base_tcp_seed


def _grasp_yaw(obj: SceneObject, R_world_base: np.ndarray, rng: np.random.Generator) -> float:
    """Yaw (about world z, relative to the seed orientation) that puts the fingers across the toy's narrow side."""
    closing_seed = (R_world_base @ np.array([0.0, 1.0, 0.0]))[:2]
    seed_angle = np.arctan2(closing_seed[1], closing_seed[0])
    R = obj.T_world_object[:3, :3]
    size = np.ptp(obj.mesh[0], axis=0)
    if abs(size[0] - size[1]) < 1e-6:  # round or square: any yaw grasps it; pick a natural one
        return float(rng.uniform(-0.25, 0.25))
    narrow = R[:, 1] if size[1] <= size[0] else R[:, 0]
    want = np.arctan2(narrow[1], narrow[0])
    # Fingers are symmetric: the closing axis may point either way; take the smaller turn.
    yaw = np.angle(np.exp(1j * (want - seed_angle)))
    if abs(yaw) > np.pi / 2:
        yaw = np.angle(np.exp(1j * (yaw + np.pi)))
    return float(yaw)


def _T(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def plan_arm(scene: Scene, arm: str, fk: FastArmFk, obj: SceneObject, start_s: float, duration_s: float,
             short: bool, rng: np.random.Generator) -> ArmMotion:
    """Key poses for picking ``obj`` (and, unless ``short``, placing it in the basket), solved by IK."""
    T_world_base = scene.T_world_base[arm]
    R_wb = T_world_base[:3, :3]
    T_base_world = shapes.invert(T_world_base)
    obj_xy = obj.T_world_object[:2, 3]
    grasp_z = max(obj.height_m - 0.022, 0.018)
    yaw_g = _grasp_yaw(obj, R_wb, rng)
    R_grasp = _tool_down(yaw_g, R_wb)
    home_xy = T_world_base[:2, 3] + R_wb[:2, :2] @ np.array([0.33, -0.05]) + rng.uniform(-0.02, 0.02, 2)
    R_home = _tool_down(rng.uniform(-0.15, 0.15), R_wb)
    home = _T(R_home, np.array([*home_xy, 0.30 + rng.uniform(-0.02, 0.03)]))
    above = _T(R_grasp, np.array([*obj_xy, grasp_z + 0.12 + rng.uniform(0.0, 0.04)]))
    at = _T(R_grasp, np.array([*obj_xy, grasp_z]))
    lifted = _T(R_grasp, np.array([*obj_xy, grasp_z + 0.16 + rng.uniform(0.0, 0.04)]))
    poses = [("home", home), ("reach", above), ("descend", at), ("close", at), ("lift", lifted)]
    if not short:
        slot = scene.place_xy_world[arm] + rng.uniform(-0.01, 0.01, 2)
        R_place = _tool_down(yaw_g + rng.uniform(-0.3, 0.3), R_wb)
        place_z = scene.basket_floor_z_m + 0.004 + grasp_z
        over = _T(R_place, np.array([*slot, scene.basket.height_m + grasp_z + 0.08]))
        down = _T(R_place, np.array([*slot, place_z]))
        poses += [("transport", over), ("lower", down), ("open", down),
                  ("retreat", _T(R_place, over[:3, 3] + [0.0, 0.0, 0.03])), ("home", home)]
    targets = np.stack([T_base_world @ T for _, T in poses])
    q, pos_err, rot_err = solve_ik(fk, targets, SEED_Q_RAD, SEED_Q_RAD, iterations=200)
    if pos_err.max() > 2e-3 or rot_err.max() > 0.01:
        raise RuntimeError(f"{arm} arm cannot reach its key poses (error {pos_err.max():.4f} m, "
                           f"{rot_err.max():.4f} rad); the scene layout is out of reach")

    phases = PHASES_SHORT if short else PHASES_FULL
    nominal = np.array([d for _, d in phases])
    scale = duration_s / nominal.sum()
    times = start_s + np.concatenate([[0.0], np.cumsum(nominal * scale * rng.uniform(0.9, 1.1, len(nominal)))])
    open_w = GRIPPER_HOME_WIDTH_M + rng.uniform(-0.005, 0.01)
    release_w = min(obj.grasp_width_m + 0.035, 0.1)
    widths = {"home": open_w, "reach": open_w, "descend": open_w, "close": obj.grasp_width_m,
              "lift": obj.grasp_width_m, "transport": obj.grasp_width_m, "lower": obj.grasp_width_m,
              "open": release_w, "retreat": release_w}
    names = [name for name, _ in poses]
    w_keys = np.array([widths[name] for name in names])
    grasp_t = float(times[names.index("close")])
    release_t = float(times[names.index("open")]) if "open" in names else None
    return ArmMotion(
        joints=KeyTrack(times, q), width=KeyTrack(times, w_keys[:, None]),
        wobble_amp=WOBBLE_RAD * rng.uniform(0.5, 1.0, (7, 3)),
        wobble_freq_hz=rng.uniform(0.15, 0.9, (7, 3)), wobble_phase=rng.uniform(0, 2 * np.pi, (7, 3)),
        grasp_t_s=grasp_t, release_t_s=release_t, object_name=obj.name)


def plan_episode(scene: Scene, fks: dict[str, FastArmFk], duration_s: float, short: bool,
                 rng: np.random.Generator) -> EpisodePlan:
    """Both arms: each picks one toy from its side; the right arm lags so they take turns at the basket."""
    arms: dict[str, ArmMotion] = {}
    grasped: dict[str, str] = {}
    lead_s = rng.uniform(0.15, 0.4) if short else rng.uniform(0.3, 0.8)
    lag_s = rng.uniform(0.1, 0.3) if short else 0.24 * duration_s
    tail_s = rng.uniform(0.25, 0.4) if short else rng.uniform(0.4, 0.9)
    for arm in scene.arms:
        candidates = scene.objects_for(arm)
        obj = candidates[int(rng.integers(len(candidates)))]
        start = lead_s + (lag_s if arm == "right" else 0.0)
        motion_s = duration_s - lead_s - lag_s - tail_s
        arms[arm] = plan_arm(scene, arm, fks[arm], obj, start, motion_s, short, rng)
        grasped[arm] = obj.name
    return EpisodePlan(duration_s=duration_s, arms=arms, grasped=grasped)
