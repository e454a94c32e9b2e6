"""Calibration refinement by differentiable rendering (paper Appendix A.2, second stage).

Parameters, as in the paper: per arm, ``delta_t`` (3) added to the initial ``T_camera_base``
translation, the rotation of ``T_camera_base`` in 6D (initialised from the initial rotation), and
``delta_q`` (7) added to the initial encoder zeros. Robot joints follow
``q = sign * (enc - (zero0 + delta_q)) = q0 - sign * delta_q``, with ``q0`` the joints under the
initial calibration, so the recording is read once.

Objective per frame i, as in the paper,
``beta * |M_i - M^_i|^2 + |d_i - d^_i|^2 o M^d_i``, with two changes we can justify:

* Normalisation: both sums are divided by the number of observed exoskeleton pixels, so ``beta``
  means the same at every pyramid level and image size; depth residuals are measured in units of
  ``depth_scale_m`` (1 cm) through a pseudo-Huber ``sqrt(1 + (r/s)^2) - 1`` (quadratic below 1 cm,
  linear above), because where the initial pose puts link A over the image of link B the depth
  residual is decimetres and would otherwise dominate the gradient.
* Schedule: a coarse-to-fine pyramid (1/4, 1/2, then full resolution) with Adam restarted and
  cosine-decayed at each level. At 1/4 resolution the 20-30 px initial misalignment is 5-8 px,
  inside the splat's reach, and a step costs 1/16 of a full-resolution one; the last level runs
  at full resolution with a small learning rate for the sub-pixel finish.

Pixels marked "ignore" in the observed mask (hands, which the paper avoids by keeping them
below the exoskeleton) count in neither term.

Measured (synthetic two-arm case, 12 frames, 20 mm / 2 deg / 2 deg start): after 190 Adam steps
the mask mismatch is down from 4.8 % to 0.23 % of the image but the parameters are still 2-3 mm
and 1.2-1.8 deg off, drifting slowly along the valley where a base rotation about joint 1's axis
trades against joint 1's zero (only the base link's own outline separates them). A diagonal
preconditioner (Adam) does not fix a correlated valley; Gauss-Newton does. So
``calibrate.lm`` (Levenberg-Marquardt on the same evidence) is the default and reaches the
targets in ~20 renders; this module stays as the paper's method for comparison
(``python -m calibrate --optimizer adam``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from calibrate.diffrender import (
    MIN_COS_INCIDENCE,
    ExoRaycaster,
    HardRender,
    pixel_rays,
    project_torch,
    soft_silhouette,
    tangent_plane_depth,
)
from calibrate.geometry import SurfaceSamples, sample_surfaces
from kinematics.chain import ArmKinematics
from schemas.calibration import ArmCalibration, Calibration, CameraIntrinsics

log = logging.getLogger(__name__)

DTYPE = torch.float64



def link_poses_torch_fk(kin: ArmKinematics, q_rad: np.ndarray, gripper_width_m: np.ndarray | None = None
                        ) -> dict[str, np.ndarray]:
    """``kin.link_poses`` computed by the differentiable (pytorch-kinematics) chain, as float64 arrays.

    Calibration's residuals, Jacobians and metrics use the same chain as its gradients (Adam), and the
    synthetic sessions it is tested on were rendered with it: the numpy FK the pipeline uses agrees to
    ~1e-16, but the 6-frame, low-resolution fits sit at the pixel floor of the targets, where such a
    difference flips ray hits at silhouette edges and moves the result by a few hundredths of a degree.
    """
    with torch.no_grad():
        width = None if gripper_width_m is None else torch.from_numpy(np.array(gripper_width_m, np.float64))
        poses = kin.link_poses_torch(torch.from_numpy(np.array(q_rad, dtype=np.float64)), width)
    return {name: T.numpy() for name, T in poses.items()}

@dataclass
class PlayFrame:
    """One sample of the play recording: observation plus joints under the *initial* calibration."""

    stamp_ns: int
    depth_m: np.ndarray  # (H, W) float32, 0 = no reading
    mask: np.ndarray  # (H, W) bool, observed exoskeleton pixels (the paper's M^a)
    ignore: np.ndarray  # (H, W) bool, pixels to leave out of both terms (hands, unknown)
    joints_rad: dict[str, np.ndarray]  # arm -> (7,) robot joints under the initial calibration
    gripper_width_m: dict[str, float]
    rgb: np.ndarray | None = None  # (H, W, 3) uint8, for overlays


@dataclass(frozen=True)
class Level:
    """One pyramid level: image scale, Adam steps, and learning rates (metres / 6D units / radians)."""

    scale: float
    steps: int
    lr_translation: float
    lr_rotation: float
    lr_joint: float
    sigma_px: float = 1.0
    point_stride: int = 1


DEFAULT_LEVELS: tuple[Level, ...] = (
    Level(0.25, 90, 2e-3, 2e-3, 2e-3, sigma_px=1.0, point_stride=16),
    Level(0.5, 70, 6e-4, 6e-4, 6e-4, sigma_px=1.0, point_stride=4),
    Level(1.0, 50, 2e-4, 2e-4, 2e-4, sigma_px=1.0, point_stride=1),
)


@dataclass(frozen=True)
class RefineOptions:
    """Knobs of the refinement; the defaults are what the sample's numbers were measured with."""

    beta: float = 5.0  # weight of the mask term (the paper's beta)
    levels: tuple[Level, ...] = DEFAULT_LEVELS
    final_lr_fraction: float = 0.05  # cosine decay within a level down to this fraction of its lr
    depth_scale_m: float = 0.01  # pseudo-Huber scale of the depth residual
    use_mask: bool = True
    use_depth: bool = True
    spacing_m: float = 0.003  # surface sample spacing for the soft silhouette
    depth_erode_px: int = 1  # observed-mask erosion for the depth mask M^d (edge depth is unreliable)
    n_threads: int = 2


@dataclass
class RefineResult:
    """The refined calibration, the parameters' deltas, and the per-step loss history."""

    calibration: Calibration
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0


def rotation_from_6d_torch(r6: torch.Tensor) -> torch.Tensor:
    """(6,) -> (3, 3): Gram-Schmidt on the two ROWS (the contract's 6D convention), third row = cross."""
    a1, a2 = r6[0:3], r6[3:6]
    b1 = a1 / torch.linalg.norm(a1)
    a2 = a2 - (b1 * a2).sum() * b1
    b2 = a2 / torch.linalg.norm(a2)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], dim=0)


class CalibParams(torch.nn.Module):
    """The paper's p: per arm delta_t (3), rotation in 6D (6), delta_q of the encoder zeros (7)."""

    def __init__(self, calibration: Calibration, arms: list[str]) -> None:
        super().__init__()
        self.arms = list(arms)
        self.delta_t = torch.nn.ParameterDict()
        self.rot6d = torch.nn.ParameterDict()
        self.delta_q = torch.nn.ParameterDict()
        self._t0: dict[str, torch.Tensor] = {}
        self._sign: dict[str, torch.Tensor] = {}
        self._initial = calibration
        for arm in self.arms:
            T0 = np.asarray(calibration.arms[arm].T_camera_base, dtype=np.float64)
            self._t0[arm] = torch.tensor(T0[:3, 3], dtype=DTYPE)
            self._sign[arm] = torch.tensor(calibration.arms[arm].joint_sign, dtype=DTYPE)
            self.delta_t[arm] = torch.nn.Parameter(torch.zeros(3, dtype=DTYPE))
            self.rot6d[arm] = torch.nn.Parameter(torch.tensor(T0[:2, :3].reshape(6), dtype=DTYPE))
            self.delta_q[arm] = torch.nn.Parameter(torch.zeros(7, dtype=DTYPE))

    def T_camera_base(self, arm: str) -> torch.Tensor:
        T = torch.eye(4, dtype=DTYPE)
        T[:3, :3] = rotation_from_6d_torch(self.rot6d[arm])
        T[:3, 3] = self._t0[arm] + self.delta_t[arm]
        return T

    def joints(self, arm: str, q0: torch.Tensor) -> torch.Tensor:
        """Robot joints for initial-calibration joints ``q0`` (F, 7): ``q0 - sign * delta_q``."""
        return q0 - self._sign[arm] * self.delta_q[arm]

    def calibration(self) -> Calibration:
        """The current parameters as a :class:`Calibration` (signs, gripper, intrinsics kept)."""
        arms = {}
        with torch.no_grad():
            for arm, cal in self._initial.arms.items():
                if arm not in self.arms:
                    arms[arm] = cal
                    continue
                arms[arm] = ArmCalibration(
                    T_camera_base=self.T_camera_base(arm).numpy().copy(),
                    encoder_zero_rad=np.asarray(cal.encoder_zero_rad, dtype=np.float64) + self.delta_q[arm].numpy(),
                    joint_sign=cal.joint_sign, gripper=cal.gripper)
        return Calibration(arms=arms, camera=self._initial.camera)


# ------------------------------------------------------------------------------------------------
# Observations per pyramid level


@dataclass
class _LevelObs:
    intrinsics: CameraIntrinsics
    mask: np.ndarray  # (F, H, W) bool
    valid: np.ndarray  # (F, H, W) bool (not ignored)
    depth: np.ndarray  # (F, H, W) float64, 0 = none
    depth_mask: np.ndarray  # (F, H, W) bool, M^d
    rays: np.ndarray  # (H*W, 3)
    n_norm: float  # observed exoskeleton pixels (the normaliser)


def _downsample_depth(depth: np.ndarray, k: int, max_spread_m: float = 0.02) -> np.ndarray:
    """Block mean over k x k blocks where all readings exist and lie within ``max_spread_m``.

    The mean of a planar patch is the depth at the block centre, which is where the low-resolution
    pixel's ray goes; blocks straddling a depth edge (spread beyond sensor noise) are dropped.
    """
    H, W = depth.shape
    blocks = depth[: H // k * k, : W // k * k].reshape(H // k, k, W // k, k).transpose(0, 2, 1, 3).reshape(
        H // k, W // k, k * k)
    ok = np.all(blocks > 0, axis=-1) & (np.ptp(blocks, axis=-1) <= max_spread_m)
    return np.where(ok, blocks.mean(axis=-1), 0.0)


def _level_obs(frames: list[PlayFrame], intrinsics: CameraIntrinsics, scale: float, erode_px: int) -> _LevelObs:
    intr = intrinsics.scaled(scale)
    k = round(1.0 / scale)
    if abs(k * scale - 1.0) > 1e-9:
        raise ValueError(f"pyramid scale must be 1/integer, got {scale}")
    size = (intr.width, intr.height)
    masks, valids, depths, dmasks = [], [], [], []
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    for fr in frames:
        if k == 1:
            m = fr.mask.astype(bool)
            v = ~fr.ignore.astype(bool)
            d = fr.depth_m.astype(np.float64)
        else:
            m = cv2.resize(fr.mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) >= 0.5
            v = cv2.resize((~fr.ignore.astype(bool)).astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.999
            d = _downsample_depth(fr.depth_m.astype(np.float64), k)[: intr.height, : intr.width]
        eroded = cv2.erode(m.astype(np.uint8), kernel).astype(bool) if erode_px > 0 else m
        masks.append(m)
        valids.append(v)
        depths.append(d)
        dmasks.append(eroded & (d > 0) & v)
    mask = np.stack(masks)
    valid = np.stack(valids)
    return _LevelObs(intrinsics=intr, mask=mask, valid=valid, depth=np.stack(depths), depth_mask=np.stack(dmasks),
                     rays=pixel_rays(intr), n_norm=float(max((mask & valid).sum(), 1)))


# ------------------------------------------------------------------------------------------------
# The differentiable scene


class CalibrationScene:
    """Everything fixed during refinement: exoskeleton geometry, kinematics, frames' joints."""

    def __init__(self, exo_urdf: str | Path, arms: dict[str, ArmKinematics], frames: list[PlayFrame],
                 samples: SurfaceSamples | None = None, spacing_m: float = 0.003) -> None:
        self.exo_urdf = Path(exo_urdf)
        self.arm_names = list(arms)
        self.kin = arms
        self.frames = frames
        self.samples = samples if samples is not None else sample_surfaces(self.exo_urdf, spacing_m)
        self.link_names = self.samples.link_names
        self.q0 = {a: torch.tensor(np.stack([f.joints_rad[a] for f in frames]), dtype=DTYPE) for a in self.arm_names}
        self.width = {a: torch.tensor([f.gripper_width_m[a] for f in frames], dtype=DTYPE) for a in self.arm_names}
        self._raycasters: dict[tuple[int, int], ExoRaycaster] = {}
        self._structure: dict[str, tuple] = {}  # arm -> joint structure, filled by calibrate.lm

    @property
    def n_slots(self) -> int:
        return len(self.arm_names) * len(self.link_names)

    def raycaster(self, intrinsics: CameraIntrinsics, n_threads: int = 0) -> ExoRaycaster:
        key = (intrinsics.width, intrinsics.height)
        if key not in self._raycasters:
            self._raycasters[key] = ExoRaycaster(intrinsics, self.exo_urdf, self.arm_names, self.link_names,
                                                 n_threads=n_threads)
        return self._raycasters[key]

    def camera_link_poses(self, params: CalibParams) -> torch.Tensor:
        """(F, n_slots, 4, 4) T_camera_link for every frame, arm and link (differentiable)."""
        per_arm = []
        for arm in self.arm_names:
            q = params.joints(arm, self.q0[arm])
            poses = self.kin[arm].link_poses_torch(q, self.width[arm])
            T_cb = params.T_camera_base(arm)
            stacked = torch.stack([poses[name] for name in self.link_names], dim=1)  # (F, L, 4, 4)
            per_arm.append(T_cb @ stacked)
        return torch.cat(per_arm, dim=1)


def _depth_inputs(hard: HardRender, T_np: np.ndarray, obs: _LevelObs, f: int) -> dict[str, np.ndarray] | None:
    """Per depth pixel of frame f: slot, hit point and normal in the link frame, ray, observed depth."""
    sel = hard.mask & obs.depth_mask[f]
    idx = np.flatnonzero(sel.ravel())
    if idx.size == 0:
        return None
    rays = obs.rays[idx]
    n_cam = hard.normal_camera.reshape(-1, 3)[idx].astype(np.float64)
    cos = np.abs(np.einsum("ij,ij->i", n_cam, rays)) / np.linalg.norm(rays, axis=1)
    keep = cos >= MIN_COS_INCIDENCE
    idx, rays, n_cam = idx[keep], rays[keep], n_cam[keep]
    slot = hard.slot.reshape(-1)[idx]
    z = hard.depth_m.reshape(-1)[idx].astype(np.float64)
    p_cam = rays * z[:, None]
    R = T_np[slot, :3, :3]
    t = T_np[slot, :3, 3]
    p_link = np.einsum("nji,nj->ni", R, p_cam - t)  # R^T (p - t)
    n_link = np.einsum("nji,nj->ni", R, n_cam)
    return {"frame": np.full(idx.size, f), "slot": slot, "p_link": p_link, "n_link": n_link, "rays": rays,
            "obs": obs.depth[f].reshape(-1)[idx]}


def _mask_inputs(hard: HardRender, T_np: np.ndarray, obs: _LevelObs, f: int, points: np.ndarray,
                 point_link: np.ndarray, n_links: int, n_arms: int, radius: int) -> dict[str, np.ndarray] | None:
    """Residual pixels of frame f (sign +1 extra, -1 missing) and the surface points splatting near them."""
    H, W = obs.mask.shape[1:]
    resid = (hard.mask != obs.mask[f]) & obs.valid[f]
    idx = np.flatnonzero(resid.ravel())
    if idx.size == 0:
        return None
    sign = np.where(hard.mask.reshape(-1)[idx], 1.0, -1.0)
    near = cv2.dilate(resid.astype(np.uint8), np.ones((2 * radius + 3, 2 * radius + 3), np.uint8)).astype(bool)
    sel_pts, sel_slot = [], []
    K = obs.intrinsics.K
    for a in range(n_arms):
        slots = a * n_links + point_link
        R = T_np[slots, :3, :3]
        t = T_np[slots, :3, 3]
        pc = np.einsum("nij,nj->ni", R, points) + t
        z = pc[:, 2]
        front = z > 1e-3
        u = np.round(K[0, 0] * pc[:, 0] / np.where(front, z, 1.0) + K[0, 2]).astype(np.int64)
        v = np.round(K[1, 1] * pc[:, 1] / np.where(front, z, 1.0) + K[1, 2]).astype(np.int64)
        ok = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        ok[ok] = near[v[ok], u[ok]]
        sel_pts.append(np.flatnonzero(ok))
        sel_slot.append(slots[ok])
    pts_idx = np.concatenate(sel_pts)
    return {"q_frame": np.full(idx.size, f), "q_pixel": idx, "q_sign": sign,
            "p_frame": np.full(pts_idx.size, f), "p_index": pts_idx, "p_slot": np.concatenate(sel_slot)}


def _cat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray] | None:
    parts = [p for p in parts if p is not None]
    if not parts:
        return None
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@dataclass
class StepTerms:
    """What one evaluation of the objective found (hard values, for logging and metrics)."""

    mask_mismatch_px: float
    depth_px: int
    depth_abs_mean_m: float
    loss: float


def objective(scene: CalibrationScene, params: CalibParams, obs: _LevelObs, level: Level,
              options: RefineOptions, *, with_grad: bool = True) -> tuple[torch.Tensor | None, StepTerms]:
    """Ray-cast every frame at the current parameters and build the differentiable loss."""
    rc = scene.raycaster(obs.intrinsics, options.n_threads)
    T_slot = scene.camera_link_poses(params) if with_grad else None
    if T_slot is None:
        with torch.no_grad():
            T_np = scene.camera_link_poses(params).numpy()
    else:
        T_np = T_slot.detach().numpy()
    points = scene.samples.subset(level.point_stride)
    radius = int(np.ceil(2.5 * level.sigma_px))
    depth_parts, mask_parts = [], []
    mismatch = 0.0
    for f in range(len(scene.frames)):
        hard = rc.render(T_np[f])
        mismatch += float(((hard.mask != obs.mask[f]) & obs.valid[f]).sum())
        if options.use_depth:
            depth_parts.append(_depth_inputs(hard, T_np[f], obs, f))
        if options.use_mask and with_grad:
            mask_parts.append(_mask_inputs(hard, T_np[f], obs, f, points.points_link, points.link_index,
                                           len(scene.link_names), len(scene.arm_names), radius))
    dep = _cat(depth_parts)
    msk = _cat(mask_parts)
    mask_value = mismatch / obs.n_norm
    depth_value = 0.0
    depth_abs = 0.0
    n_depth = 0
    loss = torch.zeros((), dtype=DTYPE) if with_grad else None
    s = options.depth_scale_m
    if dep is not None:
        n_depth = len(dep["obs"])
        if with_grad:
            f_idx = torch.as_tensor(dep["frame"])
            s_idx = torch.as_tensor(dep["slot"])
            T = T_slot[f_idx, s_idx]
            z = tangent_plane_depth(T[:, :3, :3], T[:, :3, 3], torch.as_tensor(dep["p_link"]),
                                    torch.as_tensor(dep["n_link"]), torch.as_tensor(dep["rays"]))
            r = z - torch.as_tensor(dep["obs"])
            rho = torch.sqrt(1.0 + (r / s) ** 2) - 1.0
            depth_term = rho.sum() / obs.n_norm
            loss = loss + depth_term
            depth_value = float(depth_term.detach())
            depth_abs = float(r.detach().abs().mean())
        else:
            # Without gradients the tangent-plane depth is just the ray-cast depth.
            z = _raycast_depth(dep, T_np)
            r = z - dep["obs"]
            depth_value = float((np.sqrt(1.0 + (r / s) ** 2) - 1.0).sum() / obs.n_norm)
            depth_abs = float(np.abs(r).mean())
    if with_grad and msk is not None and len(msk["p_index"]):
        H, W = obs.mask.shape[1:]
        f_idx = torch.as_tensor(msk["p_frame"])
        T = T_slot[f_idx, torch.as_tensor(msk["p_slot"])]
        p_link = torch.as_tensor(points.points_link[msk["p_index"]])
        pc = torch.einsum("nij,nj->ni", T[:, :3, :3], p_link) + T[:, :3, 3]
        uv = project_torch(pc, obs.intrinsics)
        soft = soft_silhouette(uv, f_idx, torch.as_tensor(msk["q_frame"]), torch.as_tensor(msk["q_pixel"]),
                               (H, W), level.sigma_px)
        # Straight-through: d/dM of (M - M_obs)^2 is 2 (M_hard - M_obs) = 2 * sign at residual pixels.
        surrogate = (2.0 * torch.as_tensor(msk["q_sign"]) * (soft - soft.detach())).sum() / obs.n_norm
        loss = loss + options.beta * surrogate
    total = options.beta * mask_value * float(options.use_mask) + depth_value
    terms = StepTerms(mask_mismatch_px=mismatch, depth_px=n_depth, depth_abs_mean_m=depth_abs, loss=total)
    return loss, terms


def _raycast_depth(dep: dict[str, np.ndarray], T_np: np.ndarray) -> np.ndarray:
    T = T_np[dep["frame"], dep["slot"]]
    p = np.einsum("nij,nj->ni", T[:, :3, :3], dep["p_link"]) + T[:, :3, 3]
    n = np.einsum("nij,nj->ni", T[:, :3, :3], dep["n_link"])
    return np.einsum("ij,ij->i", n, p) / np.einsum("ij,ij->i", n, dep["rays"])


def refine(scene: CalibrationScene, initial: Calibration, intrinsics: CameraIntrinsics,
           options: RefineOptions = RefineOptions(),
           on_step: Callable[[int, CalibParams, dict[str, float]], None] | None = None) -> RefineResult:
    """Run the coarse-to-fine Adam refinement from ``initial``; returns the refined calibration."""
    t_start = time.perf_counter()
    torch.set_num_threads(max(1, options.n_threads))
    params = CalibParams(initial, scene.arm_names)
    history: list[dict[str, float]] = []
    step = 0
    for li, level in enumerate(options.levels):
        obs = _level_obs(scene.frames, intrinsics, level.scale, options.depth_erode_px)
        groups = [
            {"params": list(params.delta_t.values()), "lr": level.lr_translation, "base": level.lr_translation},
            {"params": list(params.rot6d.values()), "lr": level.lr_rotation, "base": level.lr_rotation},
            {"params": list(params.delta_q.values()), "lr": level.lr_joint, "base": level.lr_joint},
        ]
        opt = torch.optim.Adam(groups)
        for k in range(level.steps):
            frac = options.final_lr_fraction + (1 - options.final_lr_fraction) * 0.5 * (
                1 + np.cos(np.pi * k / max(level.steps - 1, 1)))
            for g in opt.param_groups:
                g["lr"] = g["base"] * frac
            opt.zero_grad()
            loss, terms = objective(scene, params, obs, level, options)
            if loss.requires_grad:
                loss.backward()
                opt.step()
            record = {"step": step, "level": li, "scale": level.scale, "loss": terms.loss,
                      "mask_mismatch_pct": 100.0 * terms.mask_mismatch_px / obs.valid.sum(),
                      "depth_abs_mean_mm": 1000.0 * terms.depth_abs_mean_m, "depth_px": terms.depth_px}
            if on_step is not None:
                on_step(step, params, record)
            history.append(record)
            step += 1
    return RefineResult(calibration=params.calibration(), history=history,
                        seconds=time.perf_counter() - t_start)


def with_options(options: RefineOptions, **changes: object) -> RefineOptions:
    """A copy of ``options`` with some fields changed (convenience for the CLI and tests)."""
    return replace(options, **changes)
