"""Small synthetic calibration problems with known truth (tests, benchmarks, experiments).

A camera looks at two exoskeleton arms standing on a table edge each (the sample's layout, without
the rest of the scene); frames show random poses around the ready pose, rendered with the true
calibration by the same ray caster the refinement uses, with depth noise growing as z^2.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from calibrate.diffrender import ExoRaycaster, scaled_intrinsics
from calibrate.geometry import SurfaceSamples, sample_surfaces
from calibrate.refine import PlayFrame
from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from schemas.calibration import ArmCalibration, Calibration, CameraIntrinsics, GripperMapping

READY_Q_RAD = np.array([0.0, -0.6, 0.0, 1.7, 0.0, 0.75, 0.0])
JOINTS = tuple(f"joint{i}" for i in range(1, 8))


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_camera of an OpenCV camera at ``eye`` looking at ``target`` (world z up)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


def _base(xyz: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = xyz
    return T


@dataclass
class SyntheticCase:
    intrinsics: CameraIntrinsics
    urdf: str
    kin: dict[str, ArmKinematics]
    samples: SurfaceSamples
    truth: Calibration
    true_joints: list[dict[str, np.ndarray]]  # per frame, arm -> (7,)
    frames: list[PlayFrame]  # joints_rad still the TRUE joints; see ``read_with``


def make_case(n_frames: int = 6, scale: float = 0.5, seed: int = 0, arms: tuple[str, ...] = ("left", "right"),
              depth_noise_per_m2: float = 0.003, spacing_m: float = 0.004) -> SyntheticCase:
    """A two-arm scene at 640x360 * ``scale``; random poses within +-0.5 rad of the ready pose."""
    rng = np.random.default_rng(seed)
    full = CameraIntrinsics(640, 360, np.array([[460.0, 0.0, 319.5], [0.0, 460.0, 179.5], [0.0, 0.0, 1.0]]))
    intr = scaled_intrinsics(full, scale)
    T_world_camera = _look_at(np.array([0.0, -0.78, 0.98]), np.array([0.0, 0.32, 0.08]))
    T_camera_world = np.linalg.inv(T_world_camera)
    bases = {"left": _base((-0.52, 0.30, 0.0), -10.0), "right": _base((0.52, 0.30, 0.0), 190.0)}
    urdf = str(resolve_urdf("builtin:airexo2"))
    kin = {a: ArmKinematics(urdf, JOINTS) for a in arms}
    samples = sample_surfaces(urdf, spacing_m)
    cal = {}
    for a in arms:
        sign = rng.choice([-1.0, 1.0], 7)
        cal[a] = ArmCalibration(T_camera_base=T_camera_world @ bases[a], encoder_zero_rad=rng.uniform(0, 2 * np.pi, 7),
                                joint_sign=sign, gripper=GripperMapping(0.0, 1.0))
    truth = Calibration(arms=cal, camera=intr)
    rc = ExoRaycaster(intr, urdf, list(arms), samples.link_names, n_threads=1)
    frames, true_q = [], []
    for _ in range(n_frames):
        q = {a: READY_Q_RAD + rng.uniform(-0.5, 0.5, 7) for a in arms}
        w = {a: float(rng.uniform(0.0, 0.1)) for a in arms}
        T = []
        for a in arms:
            lp = kin[a].link_poses(q[a][None], np.array([w[a]]))
            T.append(np.stack([cal[a].T_camera_base @ lp[n][0] for n in samples.link_names]))
        hard = rc.render(np.concatenate(T))
        d = hard.depth_m.astype(np.float64)
        if depth_noise_per_m2 > 0:
            d = np.where(d > 0, d + rng.normal(0.0, 1.0, d.shape) * depth_noise_per_m2 * d**2, 0.0)
        d = np.round(d * 1000.0) / 1000.0  # millimetre quantisation, as 16UC1 depth
        frames.append(PlayFrame(stamp_ns=len(frames), depth_m=d.astype(np.float32), mask=hard.mask.copy(),
                                ignore=np.zeros(hard.mask.shape, bool), joints_rad=q, gripper_width_m=w,
                                rgb=np.full((*hard.mask.shape, 3), 90, np.uint8)))
        true_q.append(q)
    return SyntheticCase(intr, urdf, kin, samples, truth, true_q, frames)


def perturb(calibration: Calibration, rng: np.random.Generator, translation_m: float, rotation_rad: float,
            joint_rad: float) -> Calibration:
    """Each arm moved by exactly ``translation_m`` and ``rotation_rad`` (random direction and axis),
    every encoder zero off by ``+-joint_rad``."""
    arms = {}
    for a, c in calibration.arms.items():
        d = rng.normal(size=3)
        ax = rng.normal(size=3)
        T = c.T_camera_base.copy()
        T[:3, :3] = cv2.Rodrigues((ax / np.linalg.norm(ax) * rotation_rad).reshape(3, 1))[0] @ T[:3, :3]
        T[:3, 3] += d / np.linalg.norm(d) * translation_m
        arms[a] = replace(c, T_camera_base=T, encoder_zero_rad=c.encoder_zero_rad + rng.choice([-1, 1], 7) * joint_rad)
    return Calibration(arms=arms, camera=calibration.camera)


def read_with(case: SyntheticCase, initial: Calibration) -> list[PlayFrame]:
    """The frames with joints as the encoders read them under ``initial`` (what ingest would give)."""
    out = []
    for fr, q in zip(case.frames, case.true_joints, strict=True):
        joints = {}
        for a in q:
            t, i = case.truth.arms[a], initial.arms[a]
            enc = t.encoder_zero_rad + t.joint_sign * q[a]
            joints[a] = t.joint_sign * (enc - i.encoder_zero_rad)
        out.append(replace(fr, joints_rad=joints))
    return out
