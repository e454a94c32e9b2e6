"""Write the sample: a contract dataset folder of a synthetic AirExo-2 session, plus its ground truth.

Layout written to ``out``::

    dataset.yaml, calibration.yaml, reference.mcap
    recordings/session_000.mcap ...   (file 0 holds episodes 0 and 1 between /episode markers)
    ground_truth/calibration.yaml, episode_<k>.npz, info.json

Recording variants rotate over the files so both readers' paths are exercised: CDR with JPEG
colour and 16UC1 depth (file 0), JSON with raw rgb8 and 32FC1 depth (file 1), CDR with bgr8,
JSON with PNG; the reference is JSON with bgr8 and 16UC1. Everything is drawn from seeded
generators keyed by purpose (scene, calibration, episode k, file k, frame k), so one seed gives
the same bytes on every run.

``hard=True`` (``--hard``) adds the cases of :mod:`tools.sample.hard` (border hand, torso and head, loose
sleeves, a pushed box, scene-like colours) and :data:`sensors.HARD_SENSOR`; the default sample's
recordings are unchanged by it, its ground truth gains only the per-pixel case keys.

``mode="teleop"`` (:func:`generate_teleop`) writes the same tasks in the robot domain as a LeRobot
dataset instead.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from kinematics.descriptions.build import TCP_Z_M
from kinematics.mapping import rotation_to_6d
from recording.writer import RecordingWriter
from schemas.calibration import ArmCalibration, Calibration
from schemas.config import robot_type_of
from schemas.recording import encoder_joint_names
from stages.write import LeRobotWriter, WriteEpisode, airexo_metadata
from tools.sample import encoders, human, sensors, timing
from tools.sample import hard as hard_cases
from tools.sample.ik import FastArmFk
from tools.sample.io import save_npz, write_yaml
from tools.sample.motion import EpisodePlan, min_jerk, plan_episode
from tools.sample.render_frames import DomainFrame, SampleRenderer
from tools.sample.scene import TASK_TEXT, Scene, build_scene
from tools.sample.seeds import seeded_rng

ROBOT_URDF = "builtin:rizon4"
EXO_URDF = "builtin:airexo2"
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
TCP_LINK = "flange"
TCP_OFFSET_M = (0.0, 0.0, TCP_Z_M)
"""The builtin gripper's pads' centre, between the fingertips, along the flange z axis."""

DEFAULT_EPISODES = 3
SHORT_EPISODES = 2
EPISODE_S = (10.5, 12.5)
SHORT_EPISODE_S = (2.8, 3.3)
ENCODER_LEAD_S = 0.15
"""Encoders start this long before the camera and stop this long after it (the rig starts them first)."""
MARKER_MARGIN_S = 0.03
"""``/episode`` start is sent this long before an episode's first frame, stop this long after its last."""
REFERENCE_FRAMES = 6
TELEOP_REPO_ID = "local/airexo2_sample_teleop"
"""``repo_id`` of the ``mode="teleop"`` LeRobot dataset."""

# Transport latency: log time = header stamp + this (readers must use header stamps).
IMAGE_LATENCY_NS = 9_000_000
JOINT_LATENCY_NS = 1_200_000

# Purposes of the seeded generators (the second entry of each seed sequence).
_RNG_SCENE, _RNG_CALIB, _RNG_EPISODE, _RNG_FILE, _RNG_FRAME, _RNG_REFERENCE, _RNG_HARD = range(7)
_RNG_TELEOP = 100

HELD_NEAR_PX = 2
"""A held object "meets" a person in the picture when their pixels are within this distance."""


@dataclass(frozen=True)
class RecordingVariant:
    """How one MCAP file encodes its messages."""

    encoding: Literal["cdr", "json"]
    color: Literal["jpeg", "png", "rgb8", "bgr8"]
    depth: Literal["16UC1", "32FC1"]
    right_first: bool = False  # joint-state entries listed right arm first (names decide, not order)


RECORDING_VARIANTS = (
    RecordingVariant("cdr", "jpeg", "16UC1"),
    RecordingVariant("json", "rgb8", "32FC1", right_first=True),
    RecordingVariant("cdr", "bgr8", "16UC1", right_first=True),
    RecordingVariant("json", "png", "16UC1"),
)
REFERENCE_VARIANT = RecordingVariant("json", "bgr8", "16UC1")


@dataclass
class EpisodeSlot:
    """One episode placed on its file's timeline (seconds from the file's first encoder reading)."""

    index: int  # output order = ground_truth/episode_<index>.npz
    plan: EpisodePlan
    start_s: float
    task: str  # the episode's effective task text
    hard: hard_cases.HardEpisode | None = None  # the hard cases' motions (``--hard`` only)

    @property
    def end_s(self) -> float:
        return self.start_s + self.plan.duration_s


@dataclass
class FilePlan:
    """One recording: its episodes, encoding, whether it carries /episode markers, and its clock."""

    index: int
    name: str
    variant: RecordingVariant
    slots: list[EpisodeSlot]
    markers: bool
    t0_ns: int
    camera_start_s: float
    camera_end_s: float

    @property
    def end_s(self) -> float:
        return self.camera_end_s + ENCODER_LEAD_S


@dataclass
class SampleSummary:
    """What :func:`generate_sample` wrote."""

    out_dir: Path
    recordings: list[Path]
    episodes: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def _pretty(name: str) -> str:
    return name.replace("_", " ")


def make_calibration(scene: Scene, q_home: dict[str, np.ndarray], rng: np.random.Generator) -> Calibration:
    """The true calibration: each arm's T_camera_base, random whole-tick encoder zeros, mixed signs, gripper map."""
    arms = {}
    for arm in scene.arms:
        sign = encoders.random_joint_signs(rng)
        zero = encoders.random_encoder_zeros(rng, sign, q_home[arm])
        gripper = encoders.random_gripper_mapping(rng, inverted=(arm == "right"))
        arms[arm] = ArmCalibration(T_camera_base=scene.T_camera_base(arm), encoder_zero_rad=zero, joint_sign=sign,
                                   gripper=gripper)
    return Calibration(arms=arms, camera=scene.intrinsics)


def pipeline_calibration(true_calibration: Calibration) -> Calibration:
    """The calibration handed to the pipeline (``DIR/calibration.yaml``); for now exactly the true one."""
    return true_calibration


def dataset_yaml(arms: list[str], task: str = TASK_TEXT, exoskeleton_urdf: str = EXO_URDF) -> dict:
    """The ``dataset.yaml`` mapping of the sample (the robot play dataset passes its own task and "exoskeleton")."""
    return {
        "task": task,
        "robot": {
            "urdf": ROBOT_URDF,
            "arms": {arm: {"joints": list(ARM_JOINTS), "tcp_link": TCP_LINK, "tcp_offset_m": list(TCP_OFFSET_M)}
                     for arm in arms},
        },
        "exoskeleton": {"urdf": exoskeleton_urdf},
        "sampling": "none",
    }


def plan_files(scene: Scene, fks: dict[str, FastArmFk], seed: int, n_episodes: int, short: bool,
               hard: bool = False) -> list[FilePlan]:
    """Episodes and their files: file 0 holds episodes 0 and 1 between markers, every other file one episode.

    ``hard``: each episode also gets its hard cases' motions (from their own generator, so the
    episodes' timing and arm motions are those of the default sample).
    """
    groups: list[list[int]] = [[0, 1]] if n_episodes >= 2 else [[0]]
    groups += [[k] for k in range(len(groups[0]), n_episodes)]
    lo, hi = SHORT_EPISODE_S if short else EPISODE_S
    files: list[FilePlan] = []
    t_session_ns = timing.SESSION_START_NS
    for f, group in enumerate(groups):
        frng = seeded_rng(seed, _RNG_FILE, f)
        markers = len(group) > 1
        slots = []
        # Marker files run a little before, between and after their episodes (frames the pipeline drops).
        t = ENCODER_LEAD_S + (frng.uniform(0.5, 0.9) if markers else 0.0)
        for k in group:
            erng = seeded_rng(seed, _RNG_EPISODE, k)
            plan = plan_episode(scene, fks, float(erng.uniform(lo, hi)), short, erng)
            left, right = (_pretty(plan.grasped[a]) for a in ("left", "right"))
            task = f"put the {left} and the {right} into the basket" if markers else TASK_TEXT
            hard_ep = (hard_cases.plan_hard_episode(scene, plan.duration_s, seeded_rng(seed, _RNG_HARD, k)) if hard
                       else None)
            slots.append(EpisodeSlot(index=k, plan=plan, start_s=t, task=task, hard=hard_ep))
            t = slots[-1].end_s + (frng.uniform(1.0, 1.4) if markers else 0.0)
        camera_start = ENCODER_LEAD_S
        camera_end = slots[-1].end_s + (frng.uniform(0.3, 0.6) if markers else 0.0)
        variant = RECORDING_VARIANTS[f % len(RECORDING_VARIANTS)]
        files.append(FilePlan(index=f, name=f"session_{f:03d}.mcap", variant=variant, slots=slots, markers=markers,
                              t0_ns=t_session_ns, camera_start_s=camera_start, camera_end_s=camera_end))
        t_session_ns += int((camera_end + 2 * ENCODER_LEAD_S + frng.uniform(15.0, 40.0)) * 1e9)
    return files


def true_joints(fp: FilePlan, arm: str, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The arm's true joints (N, 7) and gripper width (N,) at file times ``t_s``.

    Inside an episode this is its plan; between two episodes of a file the operator drifts from
    one episode's last pose to the next one's first (minimum-jerk blend), so readings stay continuous.
    """
    q = fp.slots[0].plan.arms[arm].q(t_s - fp.slots[0].start_s)
    w = fp.slots[0].plan.arms[arm].gripper_width_m(t_s - fp.slots[0].start_s)
    for prev, nxt in zip(fp.slots[:-1], fp.slots[1:], strict=True):
        s = min_jerk((t_s - prev.end_s) / (nxt.start_s - prev.end_s))
        motion = nxt.plan.arms[arm]
        q = (1 - s)[:, None] * q + s[:, None] * motion.q(t_s - nxt.start_s)
        w = (1 - s) * w + s * motion.gripper_width_m(t_s - nxt.start_s)
    return q, w


def active_slot(fp: FilePlan, t_s: float) -> EpisodeSlot:
    """The episode whose scene state holds at file time ``t_s`` (the scene is reset mid-gap)."""
    for prev, nxt in zip(fp.slots[:-1], fp.slots[1:], strict=True):
        if t_s < (prev.end_s + nxt.start_s) / 2:
            return prev
    return fp.slots[-1]


def held_objects(slot: EpisodeSlot, t_s: float) -> set[str]:
    """Names of the toys in a gripper at file time ``t_s`` (between its grasp and its release)."""
    tau = t_s - slot.start_s
    return {m.object_name for m in slot.plan.arms.values() if m.grasp_t_s is not None and tau >= m.grasp_t_s
            and (m.release_t_s is None or tau < m.release_t_s)}


def object_poses(scene: Scene, slot: EpisodeSlot, fks: dict[str, FastArmFk], t_s: float) -> dict[str, np.ndarray]:
    """World poses of the toys at file time ``t_s``: at rest, carried by a gripper, or dropped in the basket.

    In the hard sample the pushed box follows its scripted path (the same in both domains).
    """
    poses = {o.name: o.T_world_object for o in scene.objects}
    tau = t_s - slot.start_s
    if slot.hard is not None:
        poses[hard_cases.PUSHED_NAME] = hard_cases.pushed_pose(slot.hard, tau)
    for arm, motion in slot.plan.arms.items():
        if motion.grasp_t_s is None or tau < motion.grasp_t_s:
            continue
        fk, T_wb = fks[arm], scene.T_world_base[arm]
        rest = poses[motion.object_name]
        T_world_tcp_grasp = T_wb @ fk.fk(motion.q(np.array([motion.grasp_t_s])))[0][0]
        T_tcp_obj = np.linalg.inv(T_world_tcp_grasp) @ rest
        held_until = motion.release_t_s if motion.release_t_s is not None else np.inf
        t_eval = min(tau, held_until)
        T = T_wb @ fk.fk(motion.q(np.array([t_eval])))[0][0] @ T_tcp_obj
        if tau >= held_until:
            # Dropped: it settles upright on the basket floor, keeping its heading.
            yaw = np.arctan2(T[1, 0], T[0, 0])
            settled = np.eye(4)
            settled[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            settled[:3, 3] = [T[0, 3], T[1, 3], scene.basket_floor_z_m]
            T = settled
        poses[motion.object_name] = T
    return poses


class FrameWriter:
    """A RecordingWriter plus the variant's choice of colour and depth messages (the sample's and the long
    episode's recordings: one camera timing, one message layout)."""

    def __init__(self, path: Path, variant: RecordingVariant, scene: Scene,
                 compression: Literal["zstd", "lz4", "none"] = "zstd") -> None:
        self.w = RecordingWriter(path, encoding=variant.encoding, compression=compression)
        self.variant = variant
        self.scene = scene

    def depth_message(self, depth_m: np.ndarray) -> np.ndarray:
        """The variant's depth image (16UC1 mm or 32FC1 m) of ``depth_m``."""
        return sensors.depth_to_16uc1(depth_m) if self.variant.depth == "16UC1" else sensors.depth_to_32fc1(depth_m)

    def frame(self, stamp_ns: int, rgb: np.ndarray, depth_m: np.ndarray) -> None:
        self.encoded_frame(stamp_ns, rgb, self.depth_message(depth_m))

    def encoded_frame(self, stamp_ns: int, rgb: np.ndarray, depth: np.ndarray) -> None:
        """Colour, depth (already :meth:`depth_message`) and camera info of one frame, at the rig's latencies."""
        log = stamp_ns + IMAGE_LATENCY_NS
        v = self.variant
        if v.color in ("jpeg", "png"):
            self.w.write_color_compressed(stamp_ns, rgb, fmt=v.color, jpeg_quality=sensors.JPEG_QUALITY,
                                          log_time_ns=log)
        else:
            self.w.write_color(stamp_ns, rgb, encoding=v.color, log_time_ns=log)
        self.w.write_depth(stamp_ns, depth, log_time_ns=log + 300_000)
        self.w.write_camera_info(stamp_ns, self.scene.intrinsics, log_time_ns=log + 400_000)

    def close(self) -> None:
        self.w.close()


@dataclass
class _GtAccumulator:
    """Per-frame ground truth of one episode, stacked when the episode ends."""

    slot: EpisodeSlot
    label: str
    stamps: list[int] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    joints: list[np.ndarray] = field(default_factory=list)
    robot_rgb: list[np.ndarray] = field(default_factory=list)
    robot_depth_mm: list[np.ndarray] = field(default_factory=list)
    robot_mask: list[np.ndarray] = field(default_factory=list)
    human_mask: list[np.ndarray] = field(default_factory=list)
    human_case: list[np.ndarray] = field(default_factory=list)
    object_case: list[np.ndarray] = field(default_factory=list)
    recorded_rgb: list[np.ndarray] = field(default_factory=list)
    hidden_object: list[np.ndarray] = field(default_factory=list)
    held_near_human: int = 0  # frames whose held-object pixels are within HELD_NEAR_PX of human pixels
    held_near_arm: int = 0  # ... of the operator's arms' pixels (skin, sleeves; not the exoskeleton)
    held_gap_m: list[float] = field(default_factory=list)  # per such frame: depth gap across the meeting

    def save(self, path: Path) -> dict:
        """Write the episode's ``.npz``; returns its ``info.json`` summary (with per-case pixel counts)."""
        n = len(self.stamps)
        human_case = np.stack(self.human_case)
        object_case = np.stack(self.object_case)
        save_npz(path, {
            "stamps_ns": np.asarray(self.stamps, dtype=np.int64),
            "state": np.asarray(self.state, dtype=np.float32).reshape(n, -1),
            "joints": np.asarray(self.joints, dtype=np.float32).reshape(n, -1),
            "robot_rgb": np.stack(self.robot_rgb),
            "robot_depth_mm": np.stack(self.robot_depth_mm),
            "robot_mask": np.stack(self.robot_mask),
            "human_mask": np.stack(self.human_mask),
            "human_case": human_case,
            "object_case": object_case,
            "object_mask": object_case > 0,
            "recorded_rgb": np.stack(self.recorded_rgb),
            "hidden_object_mask": np.stack(self.hidden_object),
            "task": np.array(self.slot.task),
            "source": np.array(self.label),
        })
        return {"index": self.slot.index, "file": path.name, "source": self.label, "task": self.slot.task,
                "frames": n, "duration_s": round((self.stamps[-1] - self.stamps[0]) / 1e9, 3),
                "human_case_pixels": _case_counts(human_case, hard_cases.HUMAN_CASES),
                "object_case_pixels": _case_counts(object_case, hard_cases.OBJECT_CASES),
                "held_near_human_frames": self.held_near_human, "held_near_arm_frames": self.held_near_arm,
                "held_near_depth_gap_m": (round(float(np.median(self.held_gap_m)), 4) if self.held_gap_m
                                          else None)}


def _case_counts(case: np.ndarray, legend: dict[str, int]) -> dict[str, dict[str, int]]:
    """Per case: pixels summed over the episode's frames, and the number of frames it appears in."""
    flat = case.reshape(len(case), -1)
    per_frame = np.stack([np.count_nonzero(flat == code, axis=1) for code in legend.values()])
    return {name: {"pixels": int(per_frame[j].sum()), "frames": int(np.count_nonzero(per_frame[j]))}
            for j, name in enumerate(legend)}


_NEAR_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * HELD_NEAR_PX + 1, 2 * HELD_NEAR_PX + 1))


def held_meeting(held: np.ndarray, human_mask: np.ndarray, arm: np.ndarray,
                 depth_m: np.ndarray) -> tuple[bool, bool, float | None]:
    """Whether held-object pixels lie within ``HELD_NEAR_PX`` of human / of the operator's arm pixels.

    Also the median depth gap (m) between those arm pixels and the nearest held-object depth
    around them: a gap of centimetres means the two only meet in the picture, not in 3-D.
    """
    if not held.any():
        return False, False, None
    near = cv2.dilate(held.view(np.uint8), _NEAR_KERNEL).view(bool)
    near_human, near_arm = near & human_mask, near & arm
    gap = None
    if near_arm.any():
        held_z = cv2.erode(np.where(held, depth_m, np.float32(1e3)).astype(np.float32), _NEAR_KERNEL)
        gap = float(np.median(np.abs(held_z[near_arm] - depth_m[near_arm])))
    return bool(near_human.any()), bool(near_arm.any()), gap


class SampleGenerator:
    """Holds the session (scene, kinematics, calibration, renderers) and writes its files."""

    def __init__(self, seed: int = 0, quantize_encoders: bool = True, hard: bool = False) -> None:
        self.seed = seed
        self.quantize_encoders = quantize_encoders  # False: ideal (continuous) encoders, for accuracy tests
        self.hard = hard
        self.sensor = sensors.HARD_SENSOR if hard else sensors.DEFAULT_SENSOR
        self.torso_phase = 0.0  # breathing phase of the hard sample's torso
        self.scene = build_scene(seeded_rng(seed, _RNG_SCENE))
        if hard:
            # Its own generator: the default scene's draws (and so its layout) stay as they are.
            hrng = seeded_rng(seed, _RNG_HARD)
            self.scene = hard_cases.with_pushed_object(self.scene, hrng)
            self.torso_phase = float(hrng.uniform(0.0, 2 * np.pi))
        self.robot_urdf = str(resolve_urdf(ROBOT_URDF))
        self.exo_urdf = str(resolve_urdf(EXO_URDF))
        self.arms = self.scene.arms
        fk = FastArmFk(self.robot_urdf, ARM_JOINTS, TCP_LINK, TCP_OFFSET_M)
        self.fks = {arm: fk for arm in self.arms}
        self.kin = ArmKinematics(self.robot_urdf, ARM_JOINTS, tcp_link=TCP_LINK, tcp_offset_m=TCP_OFFSET_M)
        self.calibration: Calibration | None = None
        self.renderer = SampleRenderer(self.scene, self.robot_urdf, self.exo_urdf, hard=hard)
        self.noise = sensors.NoisePool(seeded_rng(seed, _RNG_FRAME))

    def calibrate(self, files: list[FilePlan]) -> Calibration:
        """Draw the session's true calibration; encoder seams are placed near the first episode's home pose."""
        first = files[0].slots[0].plan
        q_home = {arm: first.arms[arm].q(np.zeros(1))[0] for arm in self.arms}
        self.calibration = make_calibration(self.scene, q_home, seeded_rng(self.seed, _RNG_CALIB))
        return self.calibration

    # -- per-frame pieces ------------------------------------------------------------------------

    def link_poses(self, fp: FilePlan, t_s: np.ndarray) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
        """Per arm: FK link poses (T_base_link, (N, 4, 4)) at file times, and the true joints/widths."""
        poses, truth = {}, {}
        for arm in self.arms:
            q, w = true_joints(fp, arm, t_s)
            poses[arm] = self.kin.link_poses(q, w)
            truth[arm] = (q, w)
        return poses, truth

    def state_rows(self, truth: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Contract state (10 per arm) and joints (8 per arm) of frame ``i`` from the true joints."""
        state, joints = [], []
        for arm in self.arms:
            q, w = truth[arm][0][i:i + 1], truth[arm][1][i]
            T = self.scene.T_camera_base(arm) @ self.kin.tcp_pose(q)[0]
            state += [T[:3, 3], rotation_to_6d(T[:3, :3]), [w]]
            joints += [q[0], [w]]
        return np.concatenate(state), np.concatenate(joints)

    def encoder_positions(self, fp: FilePlan, t_s: np.ndarray) -> tuple[list[str], np.ndarray]:
        """Joint-state names and (N, 8 * arms) encoder readings at file times ``t_s``."""
        names, cols = [], []
        order = self.arms[::-1] if fp.variant.right_first else self.arms
        for arm in order:
            cal = self.calibration.arms[arm]
            q, w = true_joints(fp, arm, t_s)
            names += encoder_joint_names(arm)
            quant = self.quantize_encoders
            cols += [encoders.joints_to_encoders(q, cal.encoder_zero_rad, cal.joint_sign, quantize=quant),
                     encoders.gripper_to_encoder(w, cal.gripper, quantize=quant)[:, None]]
        return names, np.concatenate(cols, axis=1)

    # -- files -----------------------------------------------------------------------------------

    def write_recording(self, path: Path, fp: FilePlan, gt_dir: Path, saver: ThreadPoolExecutor) -> list[Future]:
        """One MCAP file (messages in log-time order); its episodes' ground truth is saved by ``saver``.

        Compressing the ground truth takes about as long as rendering it; zlib releases the GIL,
        so a saver thread overlaps it with the next frames. Returns the futures of the summaries.
        """
        frng = seeded_rng(self.seed, _RNG_FILE, 1000 + fp.index)
        cam_ns = timing.jittered_stamps_ns(fp.t0_ns + int(fp.camera_start_s * 1e9),
                                           fp.t0_ns + int(fp.camera_end_s * 1e9), timing.CAMERA_RATE_HZ,
                                           timing.CAMERA_JITTER_S, frng)
        enc_ns = timing.jittered_stamps_ns(fp.t0_ns, fp.t0_ns + int(fp.end_s * 1e9), timing.ENCODER_RATE_HZ,
                                           timing.ENCODER_JITTER_S, frng)
        cam_t = (cam_ns - fp.t0_ns) / 1e9
        names, positions = self.encoder_positions(fp, (enc_ns - fp.t0_ns) / 1e9)
        links, truth = self.link_poses(fp, cam_t)

        # Which episode (if any) each colour frame belongs to: markers bound the spans exactly.
        spans = []
        for slot in fp.slots:
            if fp.markers:
                start_ns = fp.t0_ns + int((slot.start_s - MARKER_MARGIN_S) * 1e9)
                stop_ns = fp.t0_ns + int((slot.end_s + MARKER_MARGIN_S) * 1e9)
            else:
                start_ns, stop_ns = int(cam_ns[0]), int(cam_ns[-1])
            spans.append((slot, start_ns, stop_ns))
        events: list[tuple[int, int, str, int]] = [(int(s) + JOINT_LATENCY_NS, 1, "joints", i)
                                                   for i, s in enumerate(enc_ns)]
        events += [(int(s) + IMAGE_LATENCY_NS, 2, "frame", i) for i, s in enumerate(cam_ns)]
        if fp.markers:
            for k, (_, start_ns, stop_ns) in enumerate(spans):
                events += [(start_ns, 0, "start", k), (stop_ns, 0, "stop", k)]
        events.sort()

        accs = {k: _GtAccumulator(slot, f"{fp.name}#{k}") for k, (slot, _, _) in enumerate(spans)}
        summaries = []
        writer = FrameWriter(path, fp.variant, self.scene)
        render_pool = ThreadPoolExecutor(max_workers=1)
        try:
            for _, _, kind, i in events:
                if kind == "joints":
                    stamp = int(enc_ns[i])
                    writer.w.write_joints(stamp, names, positions[i], log_time_ns=stamp + JOINT_LATENCY_NS)
                elif kind == "start":
                    writer.w.write_episode(spans[i][1], f"start:{spans[i][0].task}")
                elif kind == "stop":
                    writer.w.write_episode(spans[i][2], "stop")
                else:
                    self._frame(writer, fp, spans, accs, links, truth, cam_ns, cam_t, i, render_pool)
                    for k in [k for k in accs if cam_ns[i] > spans[k][2]]:  # episode k is complete
                        summaries.append(saver.submit(accs.pop(k).save, gt_dir / f"episode_{spans[k][0].index}.npz"))
        finally:
            render_pool.shutdown()
            writer.close()
        for k in list(accs):
            summaries.append(saver.submit(accs.pop(k).save, gt_dir / f"episode_{spans[k][0].index}.npz"))
        return summaries

    def _frame(self, writer: FrameWriter, fp: FilePlan, spans: list, accs: dict, links: dict, truth: dict,
               cam_ns: np.ndarray, cam_t: np.ndarray, i: int, render_pool: ThreadPoolExecutor) -> None:
        t = float(cam_t[i])
        slot = active_slot(fp, t)
        objs = object_poses(self.scene, slot, self.fks, t)
        lp = {arm: {name: T[i] for name, T in links[arm].items()} for arm in self.arms}
        hp = {arm: {name: T[0] for name, T in human.human_arm_poses(
            arm, (self.scene.T_world_base[arm] @ links[arm]["link7"][i])[None]).items()} for arm in self.arms}
        extra = None
        if slot.hard is not None:
            forearms = {arm: hp[arm][f"{arm}_forearm"] for arm in self.arms}
            extra = hard_cases.human_poses(self.scene, slot.hard, t - slot.start_s, t, forearms, self.torso_phase)
        in_spans = [k for k, (_, start_ns, stop_ns) in enumerate(spans) if start_ns <= cam_ns[i] <= stop_ns]
        # The robot-domain render runs in a second thread while this one renders and degrades the
        # recorded frame (the renderer is thread-safe; ray casting and numpy release the GIL).
        robot_job = render_pool.submit(self.renderer.render_robot, objs, lp) if in_spans else None
        rec = self.renderer.render_recorded(objs, lp, hp, extra)
        nrng = seeded_rng(self.seed, _RNG_FRAME, fp.index, i)
        rgb, depth = sensors.degrade(rec.rgb, rec.depth_m, rec.normal_camera, self.scene.intrinsics.K, self.noise,
                                     nrng, self.sensor)
        writer.frame(int(cam_ns[i]), rgb, depth)
        if robot_job is not None:
            robot = robot_job.result()
            object_case = self.object_case(rec, robot, held_objects(slot, t))
            held = object_case == hard_cases.OBJECT_CASES["held"]
            meets = held_meeting(held, rec.human_mask, self.renderer.arm_mask(rec.part_id), rec.depth_m)
            for k in in_spans:
                acc = accs[k]
                state, joints = self.state_rows(truth, i)
                acc.stamps.append(int(cam_ns[i]))
                acc.state.append(state)
                acc.joints.append(joints)
                acc.robot_rgb.append(robot.rgb)
                acc.robot_depth_mm.append(sensors.depth_to_16uc1(robot.depth_m))
                acc.robot_mask.append(robot.robot_mask)
                acc.human_mask.append(rec.human_mask)
                acc.human_case.append(rec.human_case)
                acc.object_case.append(object_case)
                acc.recorded_rgb.append(rec.rgb)
                # an object the robot frame shows where the recording shows the operator: no adaptor can
                # know it from this frame (the fidelity tool keeps it out of human_left_frac)
                acc.hidden_object.append((self.renderer.object_index(robot.part_id) >= 0) & rec.human_mask)
                acc.held_near_human += meets[0]
                acc.held_near_arm += meets[1]
                if meets[2] is not None:
                    acc.held_gap_m.append(meets[2])

    def object_case(self, rec: DomainFrame, robot: DomainFrame, held: set[str]) -> np.ndarray:
        """(H, W) uint8 ``OBJECT_CASES`` codes of the objects seen in both the recorded and the robot frame."""
        codes = np.array([hard_cases.OBJECT_CASES["pushed" if o.name == hard_cases.PUSHED_NAME else
                                                  "held" if o.name in held else "toy"]
                          for o in self.scene.objects], np.uint8)
        seen = self.renderer.object_index(rec.part_id)
        same = (seen >= 0) & (seen == self.renderer.object_index(robot.part_id))
        return np.where(same, codes[np.maximum(seen, 0)], np.uint8(0)).astype(np.uint8)

    def write_reference(self, path: Path) -> None:
        """The empty workspace (toys at rest; no operator, no exoskeleton, no robot), a few frames."""
        rrng = seeded_rng(self.seed, _RNG_REFERENCE)
        t0 = timing.SESSION_START_NS - int(60e9)
        stamps = timing.jittered_stamps_ns(t0, t0 + int((REFERENCE_FRAMES - 0.5) / timing.CAMERA_RATE_HZ * 1e9),
                                           timing.CAMERA_RATE_HZ, timing.CAMERA_JITTER_S, rrng)
        clean = self.renderer.render_reference({o.name: o.T_world_object for o in self.scene.objects})
        writer = FrameWriter(path, REFERENCE_VARIANT, self.scene)
        try:
            for i, stamp in enumerate(stamps):
                nrng = seeded_rng(self.seed, _RNG_REFERENCE, i)
                rgb, depth = sensors.degrade(clean.rgb, clean.depth_m, clean.normal_camera, self.scene.intrinsics.K,
                                             self.noise, nrng, self.sensor)
                writer.frame(int(stamp), rgb, depth)
        finally:
            writer.close()



def prepare_output(out: Path) -> Path:
    """Make ``out/recordings`` and ``out/ground_truth``, removing a previous run's recordings and truth there
    (nothing else); returns the ground-truth folder."""
    (out / "recordings").mkdir(parents=True, exist_ok=True)
    gt_dir = out / "ground_truth"
    gt_dir.mkdir(exist_ok=True)
    for stale in [*(out / "recordings").glob("*.mcap"), *gt_dir.glob("episode_*.npz")]:
        stale.unlink()
    return gt_dir

def generate_sample(out_dir: str | Path, seed: int = 0, n_episodes: int | None = None, short: bool = False,
                    mode: Literal["recorded", "teleop"] = "recorded", ideal_encoders: bool = False,
                    hard: bool = False) -> SampleSummary:
    """Write the sample dataset folder (and ``ground_truth/``) to ``out_dir``; returns what was written.

    ``short``: episodes of ~3 s that pick and lift only (for tests); ``n_episodes`` defaults to 3
    (2 when short). ``mode="teleop"`` writes the same tasks in the robot domain as a LeRobot dataset.
    ``ideal_encoders``: readings not rounded to the rig's 12-bit ticks (everything else unchanged), so
    the pipeline's own accuracy can be tested below the quantisation bound. ``hard``: the hard
    cases of :mod:`tools.sample.hard` and :data:`sensors.HARD_SENSOR` (in both modes).
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    n = n_episodes if n_episodes is not None else (SHORT_EPISODES if short else DEFAULT_EPISODES)
    if n < 1:
        raise ValueError("need at least one episode")
    if mode == "teleop":
        return generate_teleop(out, seed=seed, n_episodes=n, short=short, hard=hard)
    gen = SampleGenerator(seed, quantize_encoders=not ideal_encoders, hard=hard)
    files = plan_files(gen.scene, gen.fks, seed, n, short, hard=hard)
    gen.calibrate(files)
    gt_dir = prepare_output(out)

    kind = "hard sample" if hard else "sample"
    write_yaml(out / "dataset.yaml", dataset_yaml(gen.arms),
               header=f"AirExo-2 {kind} session (python -m tools.sample, seed {seed}): synthetic, with ground truth.")
    calib_header = "True calibration of the sample session (camera intrinsics, T_camera_base, encoders)."
    write_yaml(out / "calibration.yaml", pipeline_calibration(gen.calibration).to_dict(),
               header="Calibration the pipeline uses (for now identical to ground_truth/calibration.yaml).")
    write_yaml(gt_dir / "calibration.yaml", gen.calibration.to_dict(), header=calib_header)
    gen.write_reference(out / "reference.mcap")

    summary = SampleSummary(out_dir=out, recordings=[])
    futures: list[Future] = []
    with ThreadPoolExecutor(max_workers=1) as saver:
        for fp in files:
            path = out / "recordings" / fp.name
            futures += gen.write_recording(path, fp, gt_dir, saver)
            summary.recordings.append(path)
    summary.episodes = sorted((f.result() for f in futures), key=lambda e: e["index"])
    info = {
        "seed": seed, "short": short, "hard": hard,
        "human_cases": hard_cases.HUMAN_CASES, "object_cases": hard_cases.OBJECT_CASES,
        "episodes": summary.episodes,
        "recordings": {fp.name: {"encoding": fp.variant.encoding, "color": fp.variant.color,
                                 "depth": fp.variant.depth, "episode_markers": fp.markers,
                                 "episodes": [s.index for s in fp.slots]} for fp in files},
        "reference": {"encoding": REFERENCE_VARIANT.encoding, "color": REFERENCE_VARIANT.color,
                      "depth": REFERENCE_VARIANT.depth, "frames": REFERENCE_FRAMES},
        "ground_truth": {
            "state": "per arm (left first): TCP xyz (m, camera frame), rot6d = R[:2, :].reshape(6), gripper width "
                     "(m), from the true continuous joints at each colour stamp",
            "joints": "per arm: joints 1-7 (rad), gripper width (m)",
            "robot_rgb": "robot domain (builtin:rizon4 instead of operator and exoskeleton), noise-free render",
            "robot_depth_mm": "robot domain z-depth, noise-free, millimetres (0 = nothing)",
            "robot_mask": "visible robot pixels (after occlusion by the scene)",
            "human_mask": "operator + exoskeleton pixels of the recorded frame (noise-free render); "
                          "== human_case > 0",
            "human_case": "uint8 per pixel of the recorded frame: human_cases code of the person/part seen "
                          "(exo_arm = operator's hands, forearms, upper arms and the exoskeleton itself; "
                          "border_hand = a second person's arm from the right edge; torso_head = operator's "
                          "torso and head in the bottom-left corner; loose_sleeve = cuffs hanging off the "
                          "forearms), 0 = not human",
            "object_case": "uint8 per pixel: object_cases code (toy; held = in a gripper now; pushed = the box "
                           "sliding to the bottom edge) of object pixels seen in BOTH the robot-domain frame and "
                           "the recorded frame (the same object; not hidden by robot, person or exoskeleton)",
            "object_mask": "object_case > 0",
            "hidden_object_mask": "bool per pixel: an object in the robot frame where the recorded frame shows the "
                                  "operator or exoskeleton (hidden in the recording; not recoverable from the frame)",
            "recorded_rgb": "the recorded (human-domain) frame as rendered, before the sensor model (no blur, "
                            "no noise, no JPEG)",
            "per_episode": "episodes[k].human_case_pixels / object_case_pixels: pixels summed over frames and "
                           f"frames present; held_near_*_frames: frames with held-object pixels within {HELD_NEAR_PX} "
                           "px of human pixels (any case, exoskeleton included) / of the operator's arms (hands, "
                           "forearms, upper arms, loose sleeves); held_near_depth_gap_m: median depth gap "
                           "between the two there (m; separated in 3-D)",
        },
        "sensor_model": {
            "camera_rate_hz": timing.CAMERA_RATE_HZ, "camera_jitter_s": timing.CAMERA_JITTER_S,
            "encoder_rate_hz": timing.ENCODER_RATE_HZ, "encoder_jitter_s": timing.ENCODER_JITTER_S,
            "encoder_resolution_rad": encoders.ENCODER_RESOLUTION_RAD,
            "rgb_noise": {"read": sensors.RGB_READ_NOISE, "shot": sensors.RGB_SHOT_NOISE},
            "jpeg_quality": sensors.JPEG_QUALITY,
            "depth_noise_std_m": f"{sensors.DEPTH_NOISE_PER_M2} * z^2",
            "depth_holes": "discontinuities (+ stereo shadow), grazing angles, dropouts, out of range",
            **gen.sensor.describe(),
        },
    }
    (gt_dir / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    summary.seconds = time.perf_counter() - t_start
    return summary


def generate_teleop(out: Path, seed: int = 0, n_episodes: int = 3, short: bool = False,
                    hard: bool = False) -> SampleSummary:
    """``mode="teleop"``: the sample's tasks as if teleoperated on the real robot, as a LeRobot dataset at ``out``.

    ``out`` must not exist yet (LeRobot creates it). Same seed, same session: the scene, calibration
    and episode motions are those of the recorded sample (episode k here is episode k there), but
    the camera sees the robot itself (no operator, no exoskeleton), so this is the robot-domain
    dataset an adapted sample should resemble. Frames are rendered on the uniform ``fps`` grid
    (LeRobot's timeline), with the same colour and depth sensor model as the recordings; state and
    joints come from the true joints, as a robot's own encoders would give them. Written with
    ``stages.write.LeRobotWriter`` (video RGB, native depth). ``hard=True``: the hard sample's robot
    domain (the pushed box on its path, held toys, the hard sensor model with blur and flying
    pixels; no people, since the robot replaces them all).
    """
    t_start = time.perf_counter()
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; the teleop dataset is written to a new folder")
    gen = SampleGenerator(seed, hard=hard)
    files = plan_files(gen.scene, gen.fks, seed, n_episodes, short, hard=hard)
    calibration = gen.calibrate(files)
    fps = int(round(timing.CAMERA_RATE_HZ))
    intr = gen.scene.intrinsics
    slots = [(fp, slot) for fp in files for slot in fp.slots]
    max_frames = max(int(slot.plan.duration_s * fps) + 1 for _, slot in slots)
    summary = SampleSummary(out_dir=out, recordings=[])
    with LeRobotWriter(out, repo_id=TELEOP_REPO_ID, fps=fps, arms=gen.arms, height=intr.height, width=intr.width,
                       max_episode_frames=max_frames, robot_type=robot_type_of(ROBOT_URDF)) as writer:
        for fp, slot in slots:
            t = slot.start_s + np.arange(int(slot.plan.duration_s * fps) + 1) / fps
            links, truth = gen.link_poses(fp, t)
            n = len(t)
            rgb = np.empty((n, intr.height, intr.width, 3), np.uint8)
            depth = np.empty((n, intr.height, intr.width), np.uint16)
            state = np.empty((n, 10 * len(gen.arms)), np.float32)
            joints = np.empty((n, 8 * len(gen.arms)), np.float32)
            for i in range(n):
                lp = {arm: {name: T[i] for name, T in links[arm].items()} for arm in gen.arms}
                frame = gen.renderer.render_robot(object_poses(gen.scene, slot, gen.fks, float(t[i])), lp)
                nrng = seeded_rng(seed, _RNG_TELEOP, slot.index, i)
                rgb[i], depth_m = sensors.degrade(frame.rgb, frame.depth_m, frame.normal_camera, intr.K, gen.noise,
                                                  nrng, gen.sensor)
                depth[i] = sensors.depth_to_16uc1(depth_m)
                state[i], joints[i] = gen.state_rows(truth, i)
            label = f"teleop#{slot.index}"
            writer.add_episode(WriteEpisode(label=label, task=slot.task, rgb=rgb, depth_mm=depth, state=state,
                                            joints=joints))
            summary.episodes.append({"index": slot.index, "file": None, "source": label, "task": slot.task,
                                     "frames": n, "duration_s": round((n - 1) / fps, 3)})
        config = {"generator": "python -m tools.sample --mode teleop", "seed": seed, "episodes": n_episodes,
                  "short": short}
        if hard:  # only then: the default dataset's metadata stays byte for byte what it was
            config |= {"hard": True, "sensor_model": gen.sensor.describe()}
        provenance = {"inputs": {}, "config": config, "project_version": _project_version()}
        writer.finalize(airexo_metadata(intr, calibration, gen.arms, provenance))
    summary.seconds = time.perf_counter() - t_start
    return summary


def _project_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("airexo-adapt")
    except PackageNotFoundError:
        return "unknown"
