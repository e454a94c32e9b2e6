"""The sample's robot *play* dataset: the robot itself moving at random in the empty workspace.

``python -m tools.sample.play --out DIR [--seed 0] [--short]`` writes a contract dataset folder::

    DIR/dataset.yaml               task "robot play"; robot and "exoskeleton" are both builtin:rizon4
    DIR/calibration.yaml           the sample's camera and TRUE T_camera_base; identity encoder mapping
    DIR/recordings/play_000.mcap   ~12.5 s (2.5 s with --short) of RGB-D frames + the robot's joints
    DIR/reference.mcap             a few frames of the empty workspace (no robot)
    DIR/ground_truth/play_000.npz  true joints at the colour stamps and the visible-robot masks
    DIR/ground_truth/info.json     what was written

It is the training data of a ControlNet refiner that turns our plain render of the robot into
the robot's real look (AirExo-2, Appendix A.3: the robot is teleoperated to move randomly in an
empty workspace while RGB-D images and joint states are recorded). A *robot play recording* is a
contract recording whose ``/exo/joint_states`` carries the robot's own joint angles under the
contract's joint names, with zero encoder offsets, +1 signs and an identity-like gripper mapping
in ``calibration.yaml``, so the pipeline's ingest hands back exactly the robot's joints.

Same seed, same session as ``python -m tools.sample``: the scene (camera pose, intrinsics, table, arm
mounts) is the sample's, but nothing task-related is in view (no toys, no basket, no operator,
no exoskeleton). The robot's geometry is exactly the URDF's at the recorded joints (so our render
overlaps it pixel for pixel), while its look is deliberately not our renderer's: brushed silver
shells with a per-link tint, bronze anodised joint rings, environment reflections and sharp
highlights (:class:`RealLook`), instead of the URDF's flat white/dark Lambertian colours.
Sensor model, clocks and MCAP writer are the sample's (``tools.sample.sensors``, ``tools.sample.timing``,
``recording.writer``); one seed gives the same bytes on every run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from recording.writer import RecordingWriter
from render.renderer import Renderer, RenderResult, part_poses_from_links
from render.urdf_visuals import load_visuals
from schemas.calibration import ArmCalibration, Calibration, GripperMapping
from schemas.recording import encoder_joint_names
from tools.sample import sensors, timing
from tools.sample.generate import (
    _RNG_SCENE,
    ARM_JOINTS,
    IMAGE_LATENCY_NS,
    JOINT_LATENCY_NS,
    ROBOT_URDF,
    TCP_LINK,
    TCP_OFFSET_M,
    dataset_yaml,
)
from tools.sample.io import save_npz, write_yaml
from tools.sample.motion import SEED_Q_RAD, KeyTrack
from tools.sample.render_frames import _texture, add_urdf_merged
from tools.sample.scene import Scene, build_scene
from tools.sample.seeds import seeded_rng
from tools.sample.shapes import invert

PLAY_TASK = "robot play"
RECORDING_NAME = "play_000.mcap"
PLAY_S = 12.5
SHORT_PLAY_S = 2.5
ENCODER_LEAD_S = 0.15
"""Joint readings start this long before the first colour frame and stop this long after the last."""
REFERENCE_FRAMES = 6
PLAY_T0_NS = timing.SESSION_START_NS - int(3600e9)
"""The play session is recorded an hour before the sample's task session (stamps stay realistic)."""

KEY_S = (0.8, 1.5)
"""Time between two random joint-space keys (the operator's "random motion" changes direction this often)."""
GRIPPER_KEY_S = (0.5, 1.3)
PLAY_CENTRE_RAD = SEED_Q_RAD + np.array([0.6, 0.2, 0.0, 0.6, 0.0, 0.0, 0.0])
"""Centre of the random keys (and the start pose): the ready pose turned away from the table's mid-line
(joint 1 sign flipped for the right arm, which is mounted mirrored), shoulder a little forward and elbow
bent more so the tool stays nearer its base: the ready pose itself puts both flanges past the mid-line,
and the two arms, which reach towards each other, must play without meeting."""
PLAY_AMPLITUDE_RAD = np.array([0.6, 0.4, 0.6, 0.5, 0.9, 0.55, 1.2])
"""Half-range of the random keys around the centre, per joint (a wide but visible workspace)."""
JOINT_SPEED_LIMIT_RAD_S = np.array([2.0944, 2.0944, 2.4435, 2.4435, 4.8869, 4.8869, 4.8869])
"""The builtin Rizon 4 URDF's joint velocity limits (``kinematics.urdf`` does not read them)."""
JOINT_SPEED_FRACTION = 0.6
"""Keys are spaced so that no joint exceeds this fraction of its velocity limit (min-jerk peak)."""
MIN_LINK_Z_M = 0.06
"""Every link origin stays this far above the table top (z = 0 in the world)."""
MIDLINE_MARGIN_M = 0.07
"""Each arm's links stay this far on their own side of the table's mid-line (the arms never cross)."""
IMAGE_MARGIN_PX = 25
"""The flange stays this far inside the image (the camera sees the whole tool)."""
ROBOT_JOINT_NOISE_RAD = 2e-5
"""Std of the robot's joint readings (high-resolution motor encoders: no quantisation to speak of)."""
ROBOT_GRIPPER_NOISE_M = 2e-5

IDENTITY_GRIPPER = GripperMapping(encoder_closed_rad=0.0, encoder_open_rad=0.1, width_closed_m=0.0,
                                  width_open_m=0.1)
"""The robot reports its gripper opening in metres on the gripper "encoder": reading = width."""

# Seed purposes of their own (the sample uses 0-5, teleop 100, the calibration session 100-104).
_RNG_PLAY_KEYS, _RNG_PLAY_CLOCK, _RNG_PLAY_FRAME, _RNG_PLAY_JOINT_NOISE, _RNG_PLAY_REFERENCE, _RNG_PLAY_LOOK = (
    range(200, 206))


# -- configuration files ---------------------------------------------------------------------------

def play_dataset_yaml(arms: list[str]) -> dict:
    """``dataset.yaml`` of the play dataset: the robot is its own "exoskeleton" (identical kinematics and geometry)."""
    return dataset_yaml(arms, task=PLAY_TASK, exoskeleton_urdf=ROBOT_URDF)


def play_calibration(scene: Scene) -> Calibration:
    """The sample camera and true T_camera_base; zero offsets, +1 signs, identity gripper (readings ARE joints)."""
    arms = {arm: ArmCalibration(T_camera_base=scene.T_camera_base(arm), encoder_zero_rad=np.zeros(7),
                                joint_sign=np.ones(7), gripper=IDENTITY_GRIPPER) for arm in scene.arms}
    return Calibration(arms=arms, camera=scene.intrinsics)


# -- motion ----------------------------------------------------------------------------------------

@dataclass
class PlayMotion:
    """One arm's true motion: joints (rad) and gripper width (m) as smooth functions of play time (s)."""

    joints: KeyTrack
    width: KeyTrack

    def q(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 7) joints at play times ``t_s`` (clamped to the keys' span: the robot rests before and after)."""
        return self.joints(np.clip(t_s, self.joints.times_s[0], self.joints.times_s[-1]))

    def gripper_width_m(self, t_s: np.ndarray) -> np.ndarray:
        """(N,) gripper opening at play times ``t_s``."""
        return self.width(np.clip(t_s, self.width.times_s[0], self.width.times_s[-1]))[:, 0]


class _Workspace:
    """Tells whether a joint configuration keeps an arm where the play must stay (visible, safe)."""

    def __init__(self, scene: Scene, arm: str, kin: ArmKinematics) -> None:
        self.kin = kin
        self.T_world_base = scene.T_world_base[arm]
        self.T_camera_base = scene.T_camera_base(arm)
        self.K = scene.intrinsics.K
        self.size = (scene.intrinsics.width, scene.intrinsics.height)
        self.side = -1.0 if self.T_world_base[0, 3] < 0 else 1.0  # which half of the table is this arm's

    def ok(self, q: np.ndarray) -> bool:
        """True when every configuration of ``q`` (N, 7) is inside the limits and the play workspace."""
        if np.any(q < self.kin.joint_lower_rad + 0.05) or np.any(q > self.kin.joint_upper_rad - 0.05):
            return False
        poses = self.kin.link_poses(q, np.full(len(q), 0.05))
        moving = [T for name, T in poses.items() if name not in ("base_link", "link1")]
        origins = np.stack([T[:, :3, 3] for T in moving], axis=1)  # (N, L, 3) base frame
        world = origins @ self.T_world_base[:3, :3].T + self.T_world_base[:3, 3]
        if world[..., 2].min() < MIN_LINK_Z_M or (self.side * world[..., 0]).min() < MIDLINE_MARGIN_M:
            return False
        flange = poses[TCP_LINK][:, :3, 3] @ self.T_camera_base[:3, :3].T + self.T_camera_base[:3, 3]
        if flange[:, 2].min() < 0.3:
            return False
        uv = flange[:, :2] / flange[:, 2:] * np.diag(self.K)[:2] + self.K[:2, 2]
        w, h = self.size
        return bool(np.all((uv >= IMAGE_MARGIN_PX) & (uv <= np.array([w, h]) - IMAGE_MARGIN_PX)))


def _key_gap_s(q0: np.ndarray, q1: np.ndarray, rng: np.random.Generator) -> float:
    """Time from key ``q0`` to ``q1``: random, but long enough for the joints' velocity limits."""
    # Minimum-jerk peak speed is 1.875 * distance / duration.
    need = float(np.max(1.875 * np.abs(q1 - q0) / (JOINT_SPEED_FRACTION * JOINT_SPEED_LIMIT_RAD_S)))
    return max(float(rng.uniform(*KEY_S)), need)


def plan_play(scene: Scene, kin: ArmKinematics, duration_s: float, rng: np.random.Generator) -> dict[str, PlayMotion]:
    """Both arms' random play: min-jerk moves between random joint keys, every move checked along its path.

    Each arm starts at the play centre; a candidate key is kept only if the whole move to it (sampled
    densely) stays inside the joint limits, in the arm's half of the workspace, above the table and
    in view. Keys run past ``duration_s`` (the recording ends mid-move, as a real one does).
    """
    motions: dict[str, PlayMotion] = {}
    s = np.linspace(0.0, 1.0, 9)[1:]
    blend = s * s * s * (10.0 + s * (-15.0 + 6.0 * s))  # min-jerk profile at the check points
    for arm in scene.arms:
        ws = _Workspace(scene, arm, kin)
        centre = PLAY_CENTRE_RAD.copy()
        centre[0] *= -ws.side  # left arm (side -1) turns by +0.6 rad, the mirrored right one by -0.6
        if not ws.ok(centre[None]):
            raise RuntimeError(f"{arm} arm: the play centre pose is outside the play workspace")
        times, keys = [0.0], [centre]
        while times[-1] < duration_s:
            for _ in range(500):
                q = centre + rng.uniform(-1.0, 1.0, 7) * PLAY_AMPLITUDE_RAD
                if ws.ok(keys[-1] + blend[:, None] * (q - keys[-1])):
                    break
            else:  # nowhere to go from here (never seen): hold still for a moment
                q = keys[-1]
            times.append(times[-1] + _key_gap_s(keys[-1], q, rng))
            keys.append(q)
        g_times = [0.0]
        while g_times[-1] < duration_s:
            g_times.append(g_times[-1] + float(rng.uniform(*GRIPPER_KEY_S)))
        # Fully open, fully closed (a grasp-like close) and in between.
        snap = rng.random(len(g_times)) < 0.35
        widths = np.where(snap, rng.choice([0.0, 0.1], len(g_times)), rng.uniform(0.01, 0.095, len(g_times)))
        motions[arm] = PlayMotion(joints=KeyTrack(np.asarray(times), np.stack(keys)),
                                  width=KeyTrack(np.asarray(g_times), widths[:, None]))
    return motions


# -- the real look ---------------------------------------------------------------------------------

class RealLook:
    """Deterministic "real camera" appearance of the robot, from the renderer's geometry buffers.

    Shells: brushed silver (streaks along each link's long axis), a slightly different metal tint
    per link, environment reflection (bright ceiling, dark floor), two sharp softbox highlights and
    a Fresnel rim. Joint rings and flange: bronze anodised metal; fingers: dark rubber-coated steel.
    Nothing of it matches the URDF material colours or the pipeline's Lambertian shading, which is
    the point: the refiner learns this difference.
    """

    SHELL_TINTS = np.array([[0.62, 0.66, 0.72], [0.68, 0.68, 0.70], [0.58, 0.63, 0.70], [0.66, 0.66, 0.66],
                            [0.60, 0.65, 0.74], [0.70, 0.69, 0.68], [0.62, 0.64, 0.69], [0.64, 0.67, 0.72]])
    RING_TINT = np.array([0.58, 0.36, 0.16])
    FINGER_TINT = np.array([0.18, 0.19, 0.22])
    N_BRUSH = 4

    def __init__(self, T_camera_world: np.ndarray, rng: np.random.Generator) -> None:
        up = T_camera_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
        self.up = (up / np.linalg.norm(up)).astype(np.float32)
        # Softboxes above and to the sides (world directions towards them), as a lab's ceiling lights.
        lights = np.array([[0.35, -0.25, 1.0], [-0.6, 0.3, 0.8]]) @ T_camera_world[:3, :3].T
        self.lights = (lights / np.linalg.norm(lights, axis=1, keepdims=True)).astype(np.float32)
        # Brushing: a few high-frequency sinusoids across the long axis (periods 2-9 mm), random phases.
        self.brush_freq = rng.uniform(2 * np.pi / 0.009, 2 * np.pi / 0.002, self.N_BRUSH).astype(np.float32)
        self.brush_angle = rng.uniform(0.0, np.pi, self.N_BRUSH)
        self.brush_phase = rng.uniform(0.0, 2 * np.pi, self.N_BRUSH).astype(np.float32)
        self.brush_amp = rng.uniform(0.025, 0.045, self.N_BRUSH).astype(np.float32)

    def shade(self, d: np.ndarray, normal: np.ndarray, across: np.ndarray, tint: np.ndarray,
              shell: np.ndarray) -> np.ndarray:
        """Colours (n, 3) uint8 of n robot pixels.

        ``d`` (n, 3) camera ray directions, ``normal`` (n, 3) unit normals facing the camera (camera
        frame), ``across`` (n, 2) the surface point's coordinates across its link's long axis (m),
        ``tint`` (n, 3) metal colour, ``shell`` (n,) True on shells (the rest are rings, fingers).
        Per-component float32 arithmetic: this runs on every robot pixel of every frame.
        """
        inv = 1.0 / np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
        vx, vy, vz = -d[:, 0] * inv, -d[:, 1] * inv, -d[:, 2] * inv  # towards the eye
        nx, ny, nz = normal[:, 0], normal[:, 1], normal[:, 2]
        ndv = np.clip(nx * vx + ny * vy + nz * vz, 0.0, 1.0)
        rx, ry, rz = 2 * ndv * nx - vx, 2 * ndv * ny - vy, 2 * ndv * nz - vz  # mirror direction
        ru = rx * self.up[0] + ry * self.up[1] + rz * self.up[2]
        # Environment: dark floor, a bright horizon band, a cool bright ceiling.
        t = np.clip((ru + 0.15) / 0.6, 0.0, 1.0)
        env = 0.18 + 0.72 * t * t * (3.0 - 2.0 * t) + 0.12 * np.exp(-((ru - 0.05) / 0.08) ** 2)
        glint = np.zeros_like(ru)
        for L in self.lights:
            g = np.clip(rx * L[0] + ry * L[1] + rz * L[2], 0.0, 1.0)
            for _ in range(6):  # g ** 64 by squaring: a sharp softbox reflection
                g = g * g
            glint += g
        # Brushed streaks: vary across the link's long axis, not along it.
        brush = np.ones_like(ru)
        for f, a, ph, amp in zip(self.brush_freq, self.brush_angle, self.brush_phase, self.brush_amp, strict=True):
            brush += amp * np.sin(f * (across[:, 0] * np.float32(np.cos(a)) + across[:, 1] * np.float32(np.sin(a)))
                                  + ph)
        fresnel = (1.0 - ndv) ** 4
        key = np.clip(nx * self.lights[0, 0] + ny * self.lights[0, 1] + nz * self.lights[0, 2], 0.0, 1.0)
        # Anodised rings and coated fingers reflect less of the room and of the lights than bare metal.
        dull = np.where(shell, np.float32(1.0), np.float32(0.7))
        metal = (0.95 * env * brush + 0.12 * key) * dull
        coat = (0.9 * glint * brush + 0.35 * fresnel) * np.where(shell, np.float32(1.0), np.float32(0.8))
        out = np.empty(tint.shape, np.uint8)
        for ch, warm in enumerate((1.0, 0.98, 0.95)):
            out[:, ch] = np.clip((tint[:, ch] * metal + np.float32(warm) * coat) * 255.0 + 0.5, 0.0, 255.0)
        return out


# -- rendering -------------------------------------------------------------------------------------

@dataclass
class RealLookFrame:
    """One clean (noise-free) render of the robot play scene: real-look colour, z-depth, normals, robot pixels.

    Not :class:`calibrate.refine.PlayFrame` (an observed sample of an exoskeleton play recording).
    """

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, 0 = nothing
    normal_camera: np.ndarray  # (H, W, 3) float32
    robot_mask: np.ndarray  # (H, W) bool


class PlayRenderer:
    """The empty workspace (rendered and textured once) and both robot arms with :class:`RealLook`."""

    def __init__(self, scene: Scene, robot_urdf: str, look: RealLook) -> None:
        self.scene = scene
        self.look = look
        intr = scene.intrinsics
        K = intr.K
        static = Renderer(intr, first_part_id=0)
        ids, texture_of = {}, {}
        for obj in scene.static:  # table, floor, wall, arm mounts; no basket, no toys
            pid = static.add_part(obj.name, *obj.mesh, obj.color_rgb)
            ids[pid] = scene.T_camera_world @ obj.T_world_object
            if obj.texture:
                texture_of[pid] = obj.texture
        bg = static.render(ids)
        rgb = bg.rgb.astype(np.float32)
        h, w = bg.depth_m.shape
        vs, us = np.mgrid[0:h, 0:w]
        T_world_camera = invert(scene.T_camera_world)
        for pid, name in texture_of.items():  # the sample's workspace textures, fixed in the world
            sel = bg.part_id == pid
            z = bg.depth_m[sel]
            p_cam = np.stack([(us[sel] - K[0, 2]) / K[0, 0] * z, (vs[sel] - K[1, 2]) / K[1, 1] * z, z], axis=1)
            rgb[sel] *= _texture(name, p_cam @ T_world_camera[:3, :3].T + T_world_camera[:3, 3])[:, None]
        self.background = RenderResult(depth_m=bg.depth_m, part_id=bg.part_id, normal_camera=bg.normal_camera,
                                       rgb=np.clip(rgb, 0, 255).astype(np.uint8))
        # ambient 1, no diffuse or specular: the robot renderer's colour output is the material albedo
        # (URDF light shell vs dark ring), which is all this look takes from the URDF colours.
        self.robot = Renderer(intr, first_part_id=0, ambient=1.0, diffuse=0.0, specular=0.0)
        self.links: dict[str, dict[str, list[int]]] = {}
        for arm in scene.arms:
            self.links[arm] = add_urdf_merged(self.robot, robot_urdf, f"{arm}_robot")
        part_link = {pid: link for arm in scene.arms for link, pids in self.links[arm].items() for pid in pids}
        n_parts = len(part_link)
        # Per part: the two principal axes across its long one (brushing frame), and its tints.
        self._across_link = np.zeros((n_parts, 2, 4))
        link_vertices: dict[str, list[np.ndarray]] = {}
        for vis in load_visuals(robot_urdf):  # what add_urdf_merged merged into each link's part
            link_vertices.setdefault(vis.link, []).append(vis.vertices_link)
        for pid, link in part_link.items():
            pts = np.concatenate(link_vertices[link])
            _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
            self._across_link[pid, :, :3] = vt[1:]
        finger = np.array(["finger" in part_link[k] for k in range(n_parts)])
        link_index = {link: i for i, link in enumerate(dict.fromkeys(part_link.values()))}
        self._shell_tint = np.stack([look.SHELL_TINTS[link_index[part_link[k]] % len(look.SHELL_TINTS)]
                                     for k in range(n_parts)]).astype(np.float32)
        self._other_tint = np.where(finger[:, None], look.FINGER_TINT, look.RING_TINT).astype(np.float32)
        self._finger = finger
        # Camera rays with z = 1 (the sample's camera has no distortion), flat like the renderer's buffers.
        rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones((h, w))], axis=-1)
        self._rays = rays.reshape(-1, 3).astype(np.float32)

    def render(self, link_poses: dict[str, dict[str, np.ndarray]]) -> RealLookFrame:
        """Both arms at ``link_poses[arm]`` (T_base_link per link) over the empty workspace."""
        poses: dict[int, np.ndarray] = {}
        for arm in self.scene.arms:
            poses.update(part_poses_from_links(self.links[arm], self.scene.T_camera_base(arm), link_poses[arm]))
        bg, rob = self.background, self.robot.render(poses)
        front = (rob.depth_m > 0) & ((rob.depth_m < bg.depth_m) | (bg.depth_m <= 0))
        rgb, depth, normal = bg.rgb.copy(), bg.depth_m.copy(), bg.normal_camera.copy()
        depth[front], normal[front] = rob.depth_m[front], rob.normal_camera[front]
        sel = np.flatnonzero(front)
        if sel.size:
            pid = rob.part_id.reshape(-1)[sel]
            shell = rob.rgb.reshape(-1, 3)[sel, 0] > 128
            shell &= ~self._finger[pid]
            # Coordinates across each link's long axis straight from camera-frame points: M = A @ T_link_camera.
            M = np.zeros((len(self._across_link), 2, 4))
            for k, T in poses.items():
                M[k] = self._across_link[k] @ invert(T)
            M = M.astype(np.float32)
            d = self._rays[sel]
            z = rob.depth_m.reshape(-1)[sel]
            px, py = d[:, 0] * z, d[:, 1] * z
            Mp = M[pid]
            across = np.stack([Mp[:, c, 0] * px + Mp[:, c, 1] * py + Mp[:, c, 2] * z + Mp[:, c, 3] for c in (0, 1)],
                              axis=1)
            tint = np.where(shell[:, None], self._shell_tint[pid], self._other_tint[pid])
            rgb.reshape(-1, 3)[sel] = self.look.shade(d, rob.normal_camera.reshape(-1, 3)[sel], across, tint, shell)
        return RealLookFrame(rgb=rgb, depth_m=depth, normal_camera=normal, robot_mask=front)


# -- files -----------------------------------------------------------------------------------------

def _joint_row_names(arms: list[str]) -> list[str]:
    return [name for arm in arms for name in encoder_joint_names(arm)]


def _write_frame(w: RecordingWriter, stamp_ns: int, rgb: np.ndarray, depth_m: np.ndarray, scene: Scene) -> None:
    """Colour (JPEG, as the rig's compressed topic), aligned 16UC1 depth and CameraInfo, with transport latency."""
    log = stamp_ns + IMAGE_LATENCY_NS
    w.write_color_compressed(stamp_ns, rgb, fmt="jpeg", jpeg_quality=sensors.JPEG_QUALITY, log_time_ns=log)
    w.write_depth(stamp_ns, sensors.depth_to_16uc1(depth_m), log_time_ns=log + 300_000)
    w.write_camera_info(stamp_ns, scene.intrinsics, log_time_ns=log + 400_000)


def generate_play(out: Path, seed: int = 0, short: bool = False) -> dict:
    """Write the robot play dataset folder to ``out`` (created; its play files replaced); returns a summary.

    ``short``: 2.5 s of play (for tests) instead of 12.5 s. The summary holds the paths written,
    the frame and reading counts, the duration and the seconds it took.
    """
    t_start = time.perf_counter()
    out = Path(out)
    scene = build_scene(seeded_rng(seed, _RNG_SCENE))  # the sample's scene: same camera, mounts, calibration
    arms = scene.arms
    robot_urdf = str(resolve_urdf(ROBOT_URDF))
    kin = ArmKinematics(robot_urdf, ARM_JOINTS, tcp_link=TCP_LINK, tcp_offset_m=TCP_OFFSET_M)
    play_s = SHORT_PLAY_S if short else PLAY_S
    motions = plan_play(scene, kin, play_s, seeded_rng(seed, _RNG_PLAY_KEYS))
    renderer = PlayRenderer(scene, robot_urdf, RealLook(scene.T_camera_world, seeded_rng(seed, _RNG_PLAY_LOOK)))
    noise = sensors.NoisePool(seeded_rng(seed, _RNG_PLAY_FRAME))
    calibration = play_calibration(scene)

    (out / "recordings").mkdir(parents=True, exist_ok=True)
    gt_dir = out / "ground_truth"
    gt_dir.mkdir(exist_ok=True)
    for stale in (out / "recordings").glob("*.mcap"):
        stale.unlink()
    write_yaml(out / "dataset.yaml", play_dataset_yaml(arms),
               header=f"Robot play session of the sample (python -m tools.sample.play, seed {seed}): "
                      "the robot itself,\n"
                      "teleoperated at random in the empty workspace; /exo/joint_states carries its joints.")
    write_yaml(out / "calibration.yaml", calibration.to_dict(),
               header="The robot's own calibration: the sample's true camera pose; joint readings are joint angles.")

    # Clocks: the camera and the robot's joint states, each with its own jitter; stamps are sampling times.
    clock = seeded_rng(seed, _RNG_PLAY_CLOCK)
    lead_ns = int(ENCODER_LEAD_S * 1e9)
    t0 = PLAY_T0_NS
    cam_ns = timing.jittered_stamps_ns(t0 + lead_ns, t0 + lead_ns + int(play_s * 1e9), timing.CAMERA_RATE_HZ,
                                       timing.CAMERA_JITTER_S, clock)
    enc_ns = timing.jittered_stamps_ns(t0, t0 + 2 * lead_ns + int(play_s * 1e9), timing.ENCODER_RATE_HZ,
                                       timing.ENCODER_JITTER_S, clock)
    cam_t = (cam_ns - t0 - lead_ns) / 1e9  # play time of each colour frame
    enc_t = (enc_ns - t0 - lead_ns) / 1e9
    jrng = seeded_rng(seed, _RNG_PLAY_JOINT_NOISE)
    readings = []
    for arm in arms:
        q = motions[arm].q(enc_t) + jrng.normal(0.0, ROBOT_JOINT_NOISE_RAD, (len(enc_t), 7))
        w = motions[arm].gripper_width_m(enc_t) + jrng.normal(0.0, ROBOT_GRIPPER_NOISE_M, len(enc_t))
        readings += [q, w[:, None]]
    positions = np.concatenate(readings, axis=1)  # identity calibration: reading = joint angle / width
    names = _joint_row_names(arms)
    true_q = {arm: motions[arm].q(cam_t) for arm in arms}
    true_w = {arm: motions[arm].gripper_width_m(cam_t) for arm in arms}
    links = {arm: kin.link_poses(true_q[arm], true_w[arm]) for arm in arms}

    events = [(int(s) + JOINT_LATENCY_NS, 0, i) for i, s in enumerate(enc_ns)]
    events += [(int(s) + IMAGE_LATENCY_NS, 1, i) for i, s in enumerate(cam_ns)]
    events.sort()
    masks = np.zeros((len(cam_ns), scene.intrinsics.height, scene.intrinsics.width), bool)
    recording = out / "recordings" / RECORDING_NAME

    def render(i: int) -> RealLookFrame:
        return renderer.render({arm: {name: T[i] for name, T in links[arm].items()} for arm in arms})

    # Frame i + 1 renders in a second thread while this one degrades, encodes and writes frame i
    # (ray casting and most numpy release the GIL).
    with RecordingWriter(recording, encoding="cdr") as w, ThreadPoolExecutor(max_workers=1) as pool:
        job = pool.submit(render, 0)
        for _, kind, i in events:
            if kind == 0:
                w.write_joints(int(enc_ns[i]), names, positions[i], log_time_ns=int(enc_ns[i]) + JOINT_LATENCY_NS)
                continue
            frame = job.result()
            if i + 1 < len(cam_ns):
                job = pool.submit(render, i + 1)
            nrng = seeded_rng(seed, _RNG_PLAY_FRAME, i)
            rgb = sensors.add_rgb_noise(frame.rgb, noise, nrng)
            depth = sensors.add_depth_noise(frame.depth_m, frame.normal_camera, scene.intrinsics.K, noise, nrng)
            _write_frame(w, int(cam_ns[i]), rgb, depth, scene)
            masks[i] = frame.robot_mask

    # The empty workspace without the robot (the contract's optional reference), a few frames.
    bg = renderer.background
    rrng = seeded_rng(seed, _RNG_PLAY_REFERENCE)
    r0 = t0 - int(30e9)
    ref_ns = timing.jittered_stamps_ns(r0, r0 + int((REFERENCE_FRAMES - 0.5) / timing.CAMERA_RATE_HZ * 1e9),
                                       timing.CAMERA_RATE_HZ, timing.CAMERA_JITTER_S, rrng)
    with RecordingWriter(out / "reference.mcap", encoding="cdr") as w:
        for i, stamp in enumerate(ref_ns):
            frng = seeded_rng(seed, _RNG_PLAY_REFERENCE, i)
            _write_frame(w, int(stamp), sensors.add_rgb_noise(bg.rgb, noise, frng),
                         sensors.add_depth_noise(bg.depth_m, bg.normal_camera, scene.intrinsics.K, noise, frng), scene)

    joints = np.concatenate([np.concatenate([true_q[arm], true_w[arm][:, None]], axis=1) for arm in arms], axis=1)
    save_npz(gt_dir / "play_000.npz", {"stamps_ns": cam_ns.astype(np.int64), "joints": joints, "robot_mask": masks})
    summary = {
        "out_dir": str(out), "recording": str(recording), "reference": str(out / "reference.mcap"),
        "ground_truth": str(gt_dir / "play_000.npz"), "seed": seed, "short": short, "arms": arms,
        "frames": int(len(cam_ns)), "joint_readings": int(len(enc_ns)),
        "duration_s": round(float(cam_ns[-1] - cam_ns[0]) / 1e9, 3),
        "width": int(scene.intrinsics.width), "height": int(scene.intrinsics.height),
        "mcap_bytes": recording.stat().st_size,
    }
    info = {**{k: summary[k] for k in ("seed", "short", "arms", "frames", "joint_readings", "duration_s")},
            "ground_truth": {
                "stamps_ns": "colour header stamps",
                "joints": "per arm (left first): true joints 1-7 (rad), gripper width (m) at each colour stamp",
                "robot_mask": "visible robot pixels of each recorded frame (noise-free render)"},
            "look": "brushed silver shells (tint per link), bronze anodised rings, environment reflections; "
                    "geometry exactly the URDF's at the recorded joints",
            "sensor_model": {"camera_rate_hz": timing.CAMERA_RATE_HZ, "encoder_rate_hz": timing.ENCODER_RATE_HZ,
                             "joint_noise_std_rad": ROBOT_JOINT_NOISE_RAD, "jpeg_quality": sensors.JPEG_QUALITY}}
    (gt_dir / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    summary["seconds"] = round(time.perf_counter() - t_start, 2)
    return summary


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.sample.play --out DIR [--seed 0] [--short]``."""
    p = argparse.ArgumentParser(prog="python -m tools.sample.play", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="dataset folder to write (created; play files replaced)")
    p.add_argument("--seed", type=int, default=0, help="the sample's seed (same seed, same scene and bytes)")
    p.add_argument("--short", action="store_true", help="2.5 s of play (for tests)")
    args = p.parse_args(argv)
    s = generate_play(args.out, seed=args.seed, short=args.short)
    print(f"wrote {s['out_dir']}: {s['frames']} frames ({s['width']}x{s['height']}), {s['joint_readings']} joint "
          f"readings, {s['duration_s']} s of play in {s['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
