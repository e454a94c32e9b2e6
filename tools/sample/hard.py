"""The hard sample (``python -m tools.sample --hard``): extra people and objects that make adaptation difficult.

Cases (codes in ``ground_truth/info.json``; the existing operator is ``exo_arm``):

* ``border_hand``: a second person's hand, forearm and sleeve reaching in from the image's right
  edge, hovering over the table's front right, attached to no visible exoskeleton.
* ``torso_head``: the operator's shoulder, torso and head in the bottom-left corner, close to the
  camera, breathing and leaning a little.
* ``loose_sleeve``: a wide cloth cuff hanging off each exoskeleton-holding forearm.
* ``pushed``: a box sliding on the table along a scripted path (identical in both domains) to the
  image's bottom edge and back; it rests on the table top.
* ``held``: toys in a gripper are labelled apart; in the sample's camera a carried toy passes just
  beside the holding forearm and its sleeve (pixels within 2 px, ~0.25 m apart in depth).

In ``--hard`` the skin and cloth colours are close to the table's wood or the wall (see the
``*_RGB`` constants). Everything is drawn from the seeded generator the caller hands in, so one
seed gives the same cases on every run. Human-domain parts only appear in the recorded frames; the
pushed box is a scene object, so it appears in both domains (and in the reference frames, at rest).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from tools.sample import shapes
from tools.sample.motion import KeyTrack, min_jerk
from tools.sample.scene import Scene, SceneObject
from tools.sample.shapes import Mesh

HUMAN_CASES = {"exo_arm": 1, "border_hand": 2, "torso_head": 3, "loose_sleeve": 4}
"""``human_case`` codes (0 = not human); the exoskeleton's own pixels count as ``exo_arm``."""
OBJECT_CASES = {"toy": 1, "held": 2, "pushed": 3}
"""``object_case`` codes (0 = no object); ``held`` = a toy currently in a gripper."""

# Colours close to the scene's: the table's wood is (0.60, 0.45, 0.30), the wall (0.80, 0.78, 0.72).
HARD_HAND_RGB = (0.66, 0.50, 0.36)
HARD_SKIN_RGB = (0.64, 0.48, 0.34)
HARD_SLEEVE_RGB = (0.57, 0.43, 0.29)
"""The operator's upper-arm sleeve, seen against the table: nearly the wood's colour."""
LOOSE_SLEEVE_RGB = (0.62, 0.47, 0.32)
BORDER_SKIN_RGB = (0.63, 0.47, 0.33)
BORDER_SLEEVE_RGB = (0.79, 0.77, 0.70)
"""The second person's sleeve: the wall's colour."""
TORSO_SHIRT_RGB = (0.78, 0.76, 0.70)
HEAD_SKIN_RGB = (0.65, 0.49, 0.35)
PUSHED_RGB = (0.20, 0.58, 0.62)

PUSHED_NAME = "pushed_box"
PUSHED_SIZE_M = (0.075, 0.055, 0.05)
PUSHED_REST_XY_M = (0.0, 0.05)
"""The box starts every episode here (front centre of the table, between the two arms' toys)."""
PUSHED_BORDER_Y_M = -0.085
"""Box centre y where it meets the image's bottom edge (the edge crosses the table top at y ~ -0.08 m):
its front part leaves the picture, its back and top stay in it."""

BORDER_TARGET_WORLD_M = np.array([0.50, -0.03, 0.15])
"""Where the second person's hand hovers (front right of the table, 15 cm above it)."""
BORDER_SHOULDER_WORLD_M = np.array([1.15, -0.20, 0.42])
"""That person's shoulder: right of the table, outside the picture; the arm points from it to the hand."""
BORDER_RETRACT_M = 0.42
"""How far back along the arm the hand starts and ends (far enough to be out of the picture)."""

LOOSE_SLEEVE_SPAN_M = (0.085, 0.25)
"""Along the forearm (wrist -> elbow, m): where the loose sleeve starts (cuff) and ends (elbow)."""
LOOSE_SLEEVE_RADII_M = (0.056, 0.040)
"""Cuff and elbow radii of the loose sleeve (the forearm is 0.031 m): it stands clear of the arm."""
LOOSE_SLEEVE_HANG_M = 0.014
"""The sleeve sags this far below the forearm (world -z): cloth hangs."""

TORSO_CENTRE_CAMERA_M = np.array([-0.47, 0.39, 0.62])
"""Torso (shoulder) centre in the camera frame at rest: beyond the bottom-left corner, close to the lens."""
HEAD_CENTRE_TORSO_M = np.array([0.05, -0.31, 0.03])
"""Head centre relative to the torso centre (camera axes, y down): above the shoulder, at the left edge."""


@dataclass(frozen=True)
class HardPart:
    """A rigid human-domain part of the hard cases, in its own frame, with per-triangle colours."""

    name: str
    case: str  # a key of HUMAN_CASES
    mesh: Mesh
    face_rgb: np.ndarray  # (T, 3) in [0, 1]


@dataclass(frozen=True)
class BorderReach:
    """One reach of the second person's hand: in, hover, out (episode times, s)."""

    t_in_s: float  # starts entering
    t_hold_s: float  # arrived
    t_out_s: float  # starts leaving
    t_gone_s: float  # out of the picture again
    target_world_m: np.ndarray  # (3,)
    sway_phase: float

    def extension(self, tau_s: float) -> float:
        """0 (out of the picture) .. 1 (hovering at the target) at episode time ``tau_s``."""
        if tau_s <= self.t_in_s or tau_s >= self.t_gone_s:
            return 0.0
        if tau_s < self.t_out_s:
            return float(min_jerk(np.array((tau_s - self.t_in_s) / (self.t_hold_s - self.t_in_s))))
        return float(1.0 - min_jerk(np.array((tau_s - self.t_out_s) / (self.t_gone_s - self.t_out_s))))


@dataclass(frozen=True)
class HardEpisode:
    """The hard cases' motions over one episode (times from its first colour frame)."""

    reach: BorderReach
    push: KeyTrack  # (x_m, y_m, yaw_rad) of the pushed box on the table
    push_touch_s: tuple[float, float]  # the box rests at the bottom edge between these times


def _colored(mesh: Mesh, rgb: tuple[float, float, float]) -> tuple[Mesh, np.ndarray]:
    return mesh, np.broadcast_to(np.asarray(rgb, np.float64), (len(mesh[1]), 3))


def _merge_colored(parts: list[tuple[Mesh, np.ndarray]]) -> tuple[Mesh, np.ndarray]:
    return shapes.merge([m for m, _ in parts]), np.concatenate([c for _, c in parts])


def _along_minus_x(origin_x_m: float) -> np.ndarray:
    """Pose of a z-axis primitive whose axis runs from (origin_x_m, 0, 0) along -x (the arm's back)."""
    return shapes.frame_from_z(np.array([origin_x_m, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))


def border_hand_mesh() -> tuple[Mesh, np.ndarray]:
    """The second person's arm in its own frame: fingers along +x, back of the hand +y, arm along -x."""
    return _merge_colored([
        _colored(shapes.ellipsoid((0.056, 0.03, 0.046)), BORDER_SKIN_RGB),
        _colored(shapes.transformed(shapes.capsule_z(0.26, 0.03), _along_minus_x(-0.06)), BORDER_SKIN_RGB),
        _colored(shapes.transformed(shapes.capsule_z(0.55, 0.045), _along_minus_x(-0.27)), BORDER_SLEEVE_RGB),
    ])


def torso_head_mesh() -> tuple[Mesh, np.ndarray]:
    """Shoulder/torso (shirt), neck and head (skin) in a frame with the camera's axes, at the torso centre."""
    head = shapes.transformed(shapes.ellipsoid((0.085, 0.11, 0.095)), shapes.translation(HEAD_CENTRE_TORSO_M))
    neck = shapes.transformed(shapes.capsule_z(0.14, 0.05),
                              shapes.frame_from_z(HEAD_CENTRE_TORSO_M * [1.0, 0.35, 1.0],
                                                  np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0])))
    return _merge_colored([
        _colored(shapes.ellipsoid((0.26, 0.22, 0.14)), TORSO_SHIRT_RGB),
        _colored(neck, HEAD_SKIN_RGB),
        _colored(head, HEAD_SKIN_RGB),
    ])


def loose_sleeve_mesh() -> Mesh:
    """A wide cloth tube in the forearm's frame (z from the wrist to the elbow), cuff towards the wrist."""
    start, end = LOOSE_SLEEVE_SPAN_M
    return shapes.transformed(shapes.frustum_z(end - start, *LOOSE_SLEEVE_RADII_M), shapes.translation((0, 0, start)))


def hard_parts(arms: list[str]) -> list[HardPart]:
    """Every human-domain part of the hard cases (one rigid part each, so each costs one ray-cast a frame)."""
    parts = [HardPart("border_hand", "border_hand", *border_hand_mesh()),
             HardPart("torso_head", "torso_head", *torso_head_mesh())]
    sleeve = loose_sleeve_mesh()
    for arm in arms:
        parts.append(HardPart(f"{arm}_loose_sleeve", "loose_sleeve", *_colored(sleeve, LOOSE_SLEEVE_RGB)))
    return parts


def with_pushed_object(scene: Scene, rng: np.random.Generator) -> Scene:
    """The scene plus the pushed box (not graspable: no arm plans for it), at rest on the table top."""
    xy = np.asarray(PUSHED_REST_XY_M) + rng.uniform(-0.01, 0.01, 2)
    T_world_box = shapes.pose((*xy, 0.0), rng.uniform(-0.2, 0.2))
    box = SceneObject(PUSHED_NAME, shapes.box(PUSHED_SIZE_M), PUSHED_RGB, T_world_box, height_m=PUSHED_SIZE_M[2])
    return replace(scene, objects=[*scene.objects, box])


def plan_hard_episode(scene: Scene, duration_s: float, rng: np.random.Generator) -> HardEpisode:
    """The reach and the push of one episode, as fractions of its duration (so ``--short`` has them all)."""
    d = duration_s
    # The hand comes in early and leaves before the end; in between it hovers for ~40% of the episode.
    t_in = d * rng.uniform(0.05, 0.12)
    t_hold = t_in + d * rng.uniform(0.15, 0.2)
    t_out = t_hold + d * rng.uniform(0.35, 0.45)
    t_gone = min(t_out + d * rng.uniform(0.15, 0.2), 0.97 * d)
    target = BORDER_TARGET_WORLD_M + rng.uniform([-0.03, -0.03, 0.0], [0.03, 0.03, 0.03])
    reach = BorderReach(t_in, t_hold, t_out, t_gone, target, float(rng.uniform(0, 2 * np.pi)))

    rest = next(o for o in scene.objects if o.name == PUSHED_NAME).T_world_object
    x0, y0 = rest[:2, 3]
    yaw0 = float(np.arctan2(rest[1, 0], rest[0, 0]))
    # Push to the bottom edge (turning a little, as pushed boxes do), rest there, then back and aside.
    x1 = x0 + rng.uniform(-0.04, 0.04)
    y1 = PUSHED_BORDER_Y_M + rng.uniform(-0.008, 0.004)
    x2 = x1 + rng.choice([-1.0, 1.0]) * rng.uniform(0.03, 0.06)
    y2 = y0 - rng.uniform(0.06, 0.09)
    yaw1 = yaw0 + rng.uniform(-0.35, 0.35)
    times = d * np.array([0.0, rng.uniform(0.08, 0.14), rng.uniform(0.42, 0.48), rng.uniform(0.66, 0.72),
                          rng.uniform(0.9, 0.95), 1.0])
    keys = np.array([[x0, y0, yaw0], [x0, y0, yaw0], [x1, y1, yaw1], [x1, y1, yaw1],
                     [x2, y2, yaw1 + rng.uniform(-0.2, 0.2)], [x2, y2, 0.0]])
    keys[-1, 2] = keys[-2, 2]
    return HardEpisode(reach=reach, push=KeyTrack(times, keys), push_touch_s=(float(times[2]), float(times[3])))


def pushed_pose(ep: HardEpisode, tau_s: float) -> np.ndarray:
    """World pose of the pushed box at episode time ``tau_s``: on the table top (bottom face at z = 0)."""
    x, y, yaw = ep.push(np.array([tau_s]))[0]
    return shapes.pose((x, y, 0.0), yaw)


def border_hand_pose(ep: HardEpisode, tau_s: float) -> np.ndarray | None:
    """World pose of the second person's arm at episode time ``tau_s``; None while it is out of the picture."""
    r = ep.reach
    s = r.extension(tau_s)
    if s <= 0.0:
        return None
    back = BORDER_SHOULDER_WORLD_M - r.target_world_m
    back /= np.linalg.norm(back)
    # A hovering hand drifts a couple of centimetres (no one holds an arm still in the air).
    sway = 0.02 * s * np.array([np.sin(1.3 * tau_s + r.sway_phase), np.cos(0.9 * tau_s + r.sway_phase), 0.3])
    hand = r.target_world_m + (1.0 - s) * BORDER_RETRACT_M * back + sway
    fingers = -back + np.array([0.0, 0.0, -0.1])  # the wrist bends the fingers down a little
    # x along the fingers, z across the palm (horizontal), so y (the back of the hand) points up: palm down.
    return shapes.frame_from_z(hand, np.cross(fingers, [0.0, 0.0, 1.0]), fingers)


def torso_head_pose(scene: Scene, t_s: float, phase: float) -> np.ndarray:
    """World pose of the operator's torso and head at file time ``t_s``: breathing (~0.25 Hz) and a slow lean."""
    breath = np.sin(2 * np.pi * 0.25 * t_s + phase)
    lean = np.sin(2 * np.pi * 0.07 * t_s + 2.0 * phase)
    sway_m = np.array([0.012 * lean, -0.006 * breath, 0.004 * breath])
    T_camera_torso = shapes.translation(TORSO_CENTRE_CAMERA_M + sway_m)
    T_camera_torso[:3, :3] = shapes.rot_z(0.03 * lean)[:3, :3]
    return shapes.invert(scene.T_camera_world) @ T_camera_torso


def loose_sleeve_pose(T_world_forearm: np.ndarray, t_s: float, phase: float) -> np.ndarray:
    """World pose of a loose sleeve on a forearm at world pose ``T_world_forearm``: it sags and swings."""
    sag = shapes.translation((0.004 * np.sin(2 * np.pi * 0.6 * t_s + phase), 0.0, -LOOSE_SLEEVE_HANG_M))
    return sag @ T_world_forearm


def human_poses(scene: Scene, ep: HardEpisode, tau_s: float, t_s: float, forearms_world: dict[str, np.ndarray],
                phase: float) -> dict[str, np.ndarray]:
    """World poses of the hard parts visible at episode time ``tau_s`` / file time ``t_s`` (name -> 4x4)."""
    out = {"torso_head": torso_head_pose(scene, t_s, phase)}
    hand = border_hand_pose(ep, tau_s)
    if hand is not None:
        out["border_hand"] = hand
    for k, (arm, T) in enumerate(forearms_world.items()):
        out[f"{arm}_loose_sleeve"] = loose_sleeve_pose(T, t_s, phase + 1.7 * k)
    return out
