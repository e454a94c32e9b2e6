"""Levenberg-Marquardt refinement: the default optimiser (faster and more exact than Adam on 2 cores).

Same parameters and the same two kinds of evidence as the paper (mask and masked depth), posed as a
robust least-squares problem and solved to convergence in ~10-20 exact renders instead of
hundreds of Adam steps:

* **Depth residuals** ``d^ - d`` (metres) on the pixels of the depth mask M^d that the exoskeleton
  covers in the render, with the tangent-plane depth of ``calibrate.diffrender`` (exact value, exact
  first-order derivative w.r.t. the hit link's pose).
* **Silhouette residuals** (pixels): the L2 analogue of the mask difference. For surface samples
  that project within ``band`` pixels of the rendered outline (and belong to the link drawing that
  part of it), ``r = SDF_obs(u) - SDF_render(u)`` with SDF the signed distance to a mask's outline
  (negative inside). The sample moves with its link, and so does the rendered outline near it, so
  ``SDF_render(u)`` is constant to first order and the derivative is ``grad SDF_obs . du/dtheta``.
  ``r`` is the local normal offset between rendered and observed outlines: zero exactly when the
  render matches the observation (no splat-width bias), with a basin as wide as the distance field
  (tens of pixels), which is what a 20 mm / 2 degree start needs.

Both are weighted robustly (Huber, scales ``depth_sigma_m`` / ``contour_sigma_px``), averaged per
kind and combined as ``depth + beta * silhouette`` (``beta`` plays the paper's role).

Jacobians: each residual's derivative w.r.t. a twist of its link's pose (6-vector, camera frame)
is analytic, and so is the twist's derivative w.r.t. the 13 parameters of each arm (translation
delta, rotation increment, 7 encoder-zero deltas: a joint's twist is its axis through its origin,
taken from the FK link frames). Forward-mode autodiff through pytorch-kinematics gives the same
numbers (the tests check both against finite differences) but costs ~1.5 s a step on two cores,
the closed form milliseconds. The normal equations are accumulated per (frame, link) as 6x6
blocks, so a step costs little beyond the ray casting.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from calibrate.diffrender import MIN_COS_INCIDENCE, HardRender
from calibrate.geometry import SurfaceSamples
from calibrate.refine import CalibrationScene, PlayFrame, RefineResult, _level_obs, _LevelObs, link_poses_torch_fk
from schemas.calibration import ArmCalibration, Calibration, CameraIntrinsics

N_ARM_PARAMS = 13  # translation delta (3), rotation increment (3), encoder-zero deltas (7)


@dataclass(frozen=True)
class LMOptions:
    """Knobs of the LM refinement (defaults measured on the sample)."""

    beta: float = 5.0  # silhouette term weight against the depth term
    depth_sigma_m: float = 0.004  # Huber scale of depth residuals (about the sensor noise at 1 m)
    contour_sigma_px: float = 0.5  # Huber scale of silhouette residuals (full-resolution pixels)
    levels: tuple[tuple[float, int], ...] = ((0.5, 8), (1.0, 10))  # (image scale, max iterations)
    point_strides: tuple[int, ...] = (4, 1)  # surface-sample thinning per level
    coarse_sigma_factor: float = 4.0  # Huber scales x this on all but the last level
    # (a 20 mm start puts most residuals far beyond the final scales, where Huber's IRLS weights
    # shrink every step; wide scales first let Gauss-Newton take full steps)
    band_px: float = 1.5  # samples this close to the rendered outline give silhouette residuals
    max_contour_points: int = 3000  # per frame (evenly thinned beyond)
    depth_erode_px: int = 1
    lambda_init: float = 1e-3
    min_step: float = 1e-7  # stop when no parameter moves more than this (m or rad)
    prior_sigma: tuple[float, float, float] | None = None  # (m, rad, rad): Gaussian prior on the deltas
    # from the initial calibration (translation, rotation, each joint zero); None = none. It keeps
    # parameters the data cannot see (a wrist hidden by hands in every frame) where they started.
    rel_tol: float = 0.0  # ... or when a step lowers the cost by less than this fraction (0: off; the weak
    # base-yaw / joint-1 direction keeps improving by tiny cost decrements, so we run the iterations)
    n_threads: int = 2


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _exp_so3(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))[0]


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed distance (px) to the outline of a binary mask: negative inside, 0 midway between pixel centres."""
    m = mask.astype(np.uint8)
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(mask, 0.5 - inside, outside - 0.5).astype(np.float64)


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at continuous pixel coordinates (integer = pixel centre), clamped."""
    H, W = img.shape[:2]
    u = np.clip(u, 0.0, W - 1.000001)
    v = np.clip(v, 0.0, H - 1.000001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    a, b = u - u0, v - v0
    return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1]
            + (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])


@dataclass
class _FrameObs:
    sdf: np.ndarray  # (H, W) observed signed distance
    gx: np.ndarray  # its gradient (central differences)
    gy: np.ndarray
    near_ignore: np.ndarray  # (H, W) bool: ignored pixels dilated (silhouette residuals unknown there)


def _frame_obs(obs: _LevelObs, f: int) -> _FrameObs:
    sdf = signed_distance(obs.mask[f])
    gy, gx = np.gradient(sdf)
    bad = ~obs.valid[f]
    bad[:2, :] = bad[-2:, :] = True  # the outline is unknown beyond the image border
    bad[:, :2] = bad[:, -2:] = True
    near = cv2.dilate(bad.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    return _FrameObs(sdf=sdf, gx=gx, gy=gy, near_ignore=near)


class _State:
    """Current calibration: per arm T_camera_base (4, 4) and encoder-zero delta (7,) from the initial zeros."""

    def __init__(self, initial: Calibration, arms: list[str]) -> None:
        self.arms = arms
        self.T = {a: np.asarray(initial.arms[a].T_camera_base, dtype=np.float64).copy() for a in arms}
        self.dz = {a: np.zeros(7) for a in arms}
        self.initial = initial

    def moved(self, step: np.ndarray) -> _State:
        new = _State.__new__(_State)
        new.arms, new.initial = self.arms, self.initial
        new.T, new.dz = {}, {}
        for i, a in enumerate(self.arms):
            d = step[i * N_ARM_PARAMS:(i + 1) * N_ARM_PARAMS]
            T = self.T[a].copy()
            T[:3, :3] = _exp_so3(d[3:6]) @ T[:3, :3]
            T[:3, 3] = T[:3, 3] + d[0:3]
            new.T[a] = T
            new.dz[a] = self.dz[a] + d[6:13]
        return new

    def calibration(self) -> Calibration:
        arms = dict(self.initial.arms)
        for a in self.arms:
            cal = self.initial.arms[a]
            arms[a] = ArmCalibration(T_camera_base=self.T[a].copy(),
                                     encoder_zero_rad=np.asarray(cal.encoder_zero_rad, np.float64) + self.dz[a],
                                     joint_sign=cal.joint_sign, gripper=cal.gripper)
        return Calibration(arms=arms, camera=self.initial.camera)


def _arm_structure(scene: CalibrationScene, arm: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """For one arm: child link of each of its joints, their axes (child frame), and which of the
    scene's links each joint moves (``upstream[l, j]``: joint j lies on the path root -> link l)."""
    kin = scene.kin[arm]
    joints = [kin.model.joints[name] for name in kin.joint_names]
    by_child = {j.child: j for j in kin.model.joints.values()}
    upstream = np.zeros((len(scene.link_names), len(joints)), dtype=bool)
    for li, link in enumerate(scene.link_names):
        node = link
        while node in by_child:
            joint = by_child[node]
            if joint.name in kin.joint_names:
                upstream[li, kin.joint_names.index(joint.name)] = True
            node = joint.parent
    return [j.child for j in joints], np.stack([j.axis for j in joints]), upstream


def _slot_poses_and_twists(scene: CalibrationScene, state: _State) -> tuple[np.ndarray, np.ndarray]:
    """T_camera_slot (F, S, 4, 4) and d(twist of each slot)/d(params) (F, S, 6, n_params), twist = (v, w).

    Left twists in the camera frame (``p' = p + w x p + v``). Per arm, with ``T_camera_base = [R | t]``:
    a translation delta moves every link by it (v = e_k); a rotation increment ``R <- exp(w) R``
    gives ``w = e_k, v = t x e_k``; an encoder-zero delta of joint j turns joint j by ``-sign_j``
    and so moves every link beyond it with ``w = axis_j, v = o_j x axis_j`` (axis and origin of the
    joint in the camera frame). Checked against finite differences of the FK in the tests.
    """
    F, S, L = len(scene.frames), scene.n_slots, len(scene.link_names)
    n_params = N_ARM_PARAMS * len(scene.arm_names)
    T = np.zeros((F, S, 4, 4))
    Xi = np.zeros((F, S, 6, n_params))
    for a, arm in enumerate(scene.arm_names):
        if arm not in scene._structure:
            scene._structure[arm] = _arm_structure(scene, arm)
        child_links, axes, upstream = scene._structure[arm]
        sign = np.asarray(state.initial.arms[arm].joint_sign, dtype=np.float64)
        q = scene.q0[arm].numpy() - sign * state.dz[arm]
        poses = link_poses_torch_fk(scene.kin[arm], q, scene.width[arm].numpy())
        T_cb = state.T[arm]
        sl = slice(a * L, (a + 1) * L)
        T[:, sl] = np.einsum("ij,fljk->flik", T_cb, np.stack([poses[n] for n in scene.link_names], axis=1))
        c0 = a * N_ARM_PARAMS
        t_cb = T_cb[:3, 3]
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1.0
            Xi[:, sl, 0:3, c0 + k] = e
            Xi[:, sl, 0:3, c0 + 3 + k] = np.cross(t_cb, e)
            Xi[:, sl, 3:6, c0 + 3 + k] = e
        joint_T = np.einsum("ij,fnjk->fnik", T_cb, np.stack([poses[n] for n in child_links], axis=1))
        w = np.einsum("fnij,nj->fni", joint_T[..., :3, :3], axes)  # (F, 7, 3) joint axes, camera frame
        v = np.cross(joint_T[..., :3, 3], w)
        for j in range(len(child_links)):
            moved = np.flatnonzero(upstream[:, j]) + a * L
            col = Xi[..., c0 + 6 + j]  # a view (F, S, 6)
            col[:, moved, 0:3] = -sign[j] * v[:, None, j]
            col[:, moved, 3:6] = -sign[j] * w[:, None, j]
    return T, Xi


@dataclass
class _Residuals:
    key: np.ndarray  # (N,) frame * S + slot
    J: np.ndarray  # (N, 6) derivative w.r.t. the slot's twist
    r: np.ndarray  # (N,)
    p_link: np.ndarray | None = None  # (N, 3) silhouette samples in their link frame (for tests)


def _depth_residuals(hard: HardRender, obs: _LevelObs, f: int, n_slots: int) -> _Residuals | None:
    sel = hard.mask & obs.depth_mask[f]
    idx = np.flatnonzero(sel.ravel())
    if idx.size == 0:
        return None
    rays = obs.rays[idx]
    n = hard.normal_camera.reshape(-1, 3)[idx].astype(np.float64)
    dn = np.einsum("ij,ij->i", n, rays)
    keep = np.abs(dn) / np.linalg.norm(rays, axis=1) >= MIN_COS_INCIDENCE
    idx, rays, n, dn = idx[keep], rays[keep], n[keep], dn[keep]
    z = hard.depth_m.reshape(-1)[idx].astype(np.float64)
    J = np.concatenate([n / dn[:, None], -z[:, None] * np.cross(n, rays) / dn[:, None]], axis=1)
    slot = hard.slot.reshape(-1)[idx]
    return _Residuals(key=f * n_slots + slot, J=J, r=z - obs.depth[f].reshape(-1)[idx])


def _contour_residuals(hard: HardRender, T_f: np.ndarray, fo: _FrameObs, intr: CameraIntrinsics, f: int,
                       samples: SurfaceSamples, n_arms: int, band: float, max_points: int) -> _Residuals | None:
    H, W = hard.slot.shape
    if not hard.mask.any():
        return None
    sdf_r = signed_distance(hard.mask)
    # Nearest rendered pixel of every pixel, to know which slot draws the outline near a sample.
    outside = (~hard.mask).astype(np.uint8)
    _, labels = cv2.distanceTransformWithLabels(outside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    lut_slot = np.full(labels.max() + 1, -1, np.int64)
    lut_depth = np.zeros(labels.max() + 1)
    lut_slot[labels[hard.mask]] = hard.slot[hard.mask]
    lut_depth[labels[hard.mask]] = hard.depth_m[hard.mask]
    K = intr.K
    keys, Js, rs, p_links = [], [], [], []
    n_links = len(samples.link_names)
    for a in range(n_arms):
        slots = a * n_links + samples.link_index
        p = samples.transformed(T_f[a * n_links:(a + 1) * n_links])
        z = p[:, 2]
        front = z > 0.05
        p, slots, z = p[front], slots[front], z[front]
        u = K[0, 0] * p[:, 0] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
        ok = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        ui, vi = np.rint(u[ok]).astype(np.int64), np.rint(v[ok]).astype(np.int64)
        # Cheap integer pre-selection (most samples are far from the outline), exact test below.
        ok[ok] = (np.abs(sdf_r[vi, ui]) <= band + 1.0) & ~fo.near_ignore[vi, ui]
        p, slots, z, u, v = p[ok], slots[ok], z[ok], u[ok], v[ok]
        s_r = _bilinear(sdf_r, u, v)
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        lab = labels[vi, ui]
        ok = (np.abs(s_r) <= band) & (lut_slot[lab] == slots) & (z <= lut_depth[lab] + 0.03)
        if not ok.any():
            continue
        p, slots, z, u, v, s_r = p[ok], slots[ok], z[ok], u[ok], v[ok], s_r[ok]
        g = np.stack([_bilinear(fo.gx, u, v), _bilinear(fo.gy, u, v)], axis=1)
        x, y = p[:, 0], p[:, 1]
        # a = grad_u SDF . du/dp (pinhole Jacobian; distortion is ignored in the derivative only).
        a_vec = np.stack([g[:, 0] * K[0, 0] / z, g[:, 1] * K[1, 1] / z,
                          -(g[:, 0] * K[0, 0] * x + g[:, 1] * K[1, 1] * y) / z**2], axis=1)
        keys.append(f * n_links * n_arms + slots)
        Js.append(np.concatenate([a_vec, np.cross(p, a_vec)], axis=1))
        rs.append(_bilinear(fo.sdf, u, v) - s_r)
        T_s = T_f[slots]
        p_links.append(np.einsum("nji,nj->ni", T_s[:, :3, :3], p - T_s[:, :3, 3]))
    if not keys:
        return None
    key, J, r, pl = np.concatenate(keys), np.concatenate(Js), np.concatenate(rs), np.concatenate(p_links)
    if len(r) > max_points:
        pick = np.linspace(0, len(r) - 1, max_points).round().astype(np.int64)
        key, J, r, pl = key[pick], J[pick], r[pick], pl[pick]
    return _Residuals(key=key, J=J, r=r, p_link=pl)


def _cat(parts: list[_Residuals | None]) -> _Residuals | None:
    parts = [p for p in parts if p is not None]
    if not parts:
        return None
    return _Residuals(np.concatenate([p.key for p in parts]), np.concatenate([p.J for p in parts]),
                      np.concatenate([p.r for p in parts]))


def _huber(r: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber cost (in units of s^2 / 2 ... normalised to r^2/2s^2 inside) and IRLS weights."""
    a = np.abs(r) / s
    cost = np.where(a <= 1.0, 0.5 * a**2, a - 0.5)
    weight = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
    return cost, weight


@dataclass
class _Linearisation:
    cost: float
    H: np.ndarray
    g: np.ndarray
    mask_mismatch_px: float
    depth_abs_mean_m: float
    n_depth: int
    n_contour: int
    contour_rms_px: float


def _prior_terms(state: _State, sigma: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Deltas from the initial calibration in the increment parametrisation, and their prior weights."""
    xs, ws = [], []
    for a in state.arms:
        T0 = np.asarray(state.initial.arms[a].T_camera_base, dtype=np.float64)
        dt = state.T[a][:3, 3] - T0[:3, 3]
        dr = cv2.Rodrigues(state.T[a][:3, :3] @ T0[:3, :3].T)[0].reshape(3)
        xs.append(np.concatenate([dt, dr, state.dz[a]]))
        ws.append(np.concatenate([np.full(3, sigma[0] ** -2), np.full(3, sigma[1] ** -2), np.full(7, sigma[2] ** -2)]))
    return np.concatenate(xs), np.concatenate(ws)


def _linearise(scene: CalibrationScene, state: _State, obs: _LevelObs, fobs: list[_FrameObs],
               options: LMOptions, stride: int, need_jacobian: bool = True) -> _Linearisation:
    rc = scene.raycaster(obs.intrinsics, options.n_threads)
    T, Xi = _slot_poses_and_twists(scene, state)
    if not need_jacobian:
        Xi = None
    pts = scene.samples.subset(stride)
    S = scene.n_slots
    dparts, cparts = [], []
    mismatch = 0.0
    for f in range(len(scene.frames)):
        hard = rc.render(T[f])
        mismatch += float(((hard.mask != obs.mask[f]) & obs.valid[f]).sum())
        dparts.append(_depth_residuals(hard, obs, f, S))
        cparts.append(_contour_residuals(hard, T[f], fobs[f], obs.intrinsics, f, pts, len(scene.arm_names),
                                         options.band_px, options.max_contour_points))
    n_params = N_ARM_PARAMS * len(scene.arm_names)
    H = np.zeros((n_params, n_params))
    g = np.zeros(n_params)
    cost = 0.0
    stats = {"depth_abs": 0.0, "n_depth": 0, "n_contour": 0, "contour_rms": 0.0}
    for res, sigma, weight, name in ((_cat(dparts), options.depth_sigma_m, 1.0, "depth"),
                                     (_cat(cparts), options.contour_sigma_px, options.beta, "contour")):
        if res is None or len(res.r) == 0:
            continue
        c, w = _huber(res.r, sigma)
        scale = weight / len(res.r)
        cost += scale * float(c.sum())
        if name == "depth":
            stats["depth_abs"] = float(np.abs(res.r).mean())
            stats["n_depth"] = len(res.r)
        else:
            stats["n_contour"] = len(res.r)
            stats["contour_rms"] = float(np.sqrt(np.mean(res.r**2)))
        if Xi is None:
            continue
        # Per (frame, slot): A = sum w J J^T / s^2, b = sum w J r / s^2, then chain with the twist Jacobian.
        wj = res.J * (w / sigma**2)[:, None]
        n_keys = len(scene.frames) * S
        outer = (wj[:, :, None] * res.J[:, None, :]).reshape(-1, 36)
        A = np.stack([np.bincount(res.key, outer[:, i], n_keys) for i in range(36)], axis=1).reshape(-1, 6, 6)
        b = np.stack([np.bincount(res.key, wj[:, i] * res.r, n_keys) for i in range(6)], axis=1)
        Xf = Xi.reshape(-1, 6, n_params)
        used = np.unique(res.key)
        H += scale * np.einsum("kin,kij,kjm->nm", Xf[used], A[used], Xf[used])
        g += scale * np.einsum("kin,ki->n", Xf[used], b[used])
    if options.prior_sigma is not None:
        x, w = _prior_terms(state, options.prior_sigma)
        cost += 0.5 * float(np.sum(w * x**2))
        H += np.diag(w)
        g += w * x
    return _Linearisation(cost=cost, H=H, g=g, mask_mismatch_px=mismatch, depth_abs_mean_m=stats["depth_abs"],
                          n_depth=int(stats["n_depth"]), n_contour=int(stats["n_contour"]),
                          contour_rms_px=stats["contour_rms"])


def refine_lm(scene: CalibrationScene, initial: Calibration, intrinsics: CameraIntrinsics,
              options: LMOptions = LMOptions(),
              on_step: Callable[[int, Calibration, dict[str, float]], None] | None = None) -> RefineResult:
    """Robust Levenberg-Marquardt refinement of every arm's T_camera_base and encoder zeros."""
    t_start = time.perf_counter()
    torch.set_num_threads(max(1, options.n_threads))
    state = _State(initial, scene.arm_names)
    history: list[dict[str, float]] = []
    step_no = 0
    base_options = options
    for li, ((scale, iters), stride) in enumerate(zip(base_options.levels, base_options.point_strides, strict=True)):
        wide = base_options.coarse_sigma_factor if li < len(base_options.levels) - 1 else 1.0
        # contour residuals are in this level's pixels: the same scale in full-resolution pixels
        options = replace(base_options, depth_sigma_m=base_options.depth_sigma_m * wide,
                          contour_sigma_px=base_options.contour_sigma_px * wide * scale)
        obs = _level_obs(scene.frames, intrinsics, scale, options.depth_erode_px)
        fobs = [_frame_obs(obs, f) for f in range(len(scene.frames))]
        lam = options.lambda_init
        lin = _linearise(scene, state, obs, fobs, options, stride)
        for _ in range(iters):
            record = {"step": step_no, "level": li, "scale": scale, "loss": lin.cost, "lambda": lam,
                      "mask_mismatch_pct": 100.0 * lin.mask_mismatch_px / obs.valid.sum(),
                      "depth_abs_mean_mm": 1000.0 * lin.depth_abs_mean_m, "depth_px": lin.n_depth,
                      "contour_points": lin.n_contour, "contour_rms_px": lin.contour_rms_px}
            history.append(record)
            if on_step is not None:
                on_step(step_no, state.calibration(), record)
            step_no += 1
            accepted = False
            cost_before = lin.cost
            for _ in range(6):
                D = np.diag(np.diag(lin.H)) + 1e-12 * np.eye(len(lin.g))
                step = np.linalg.solve(lin.H + lam * D, -lin.g)
                cand = state.moved(step)
                lin_c = _linearise(scene, cand, obs, fobs, options, stride)
                if lin_c.cost < lin.cost:
                    state, lin, accepted = cand, lin_c, True
                    lam = max(lam / 3.0, 1e-7)
                    break
                lam *= 4.0
            if (not accepted or np.abs(step).max() < options.min_step
                    or cost_before - lin.cost < options.rel_tol * cost_before):
                break
    return RefineResult(calibration=state.calibration(), history=history, seconds=time.perf_counter() - t_start)


__all__ = ["LMOptions", "PlayFrame", "refine_lm", "signed_distance"]
