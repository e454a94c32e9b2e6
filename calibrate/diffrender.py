"""Differentiable rendering of the exoskeleton's mask and depth, on the CPU, for calibration refinement.

Choice: **exact forward pass, analytic gradients.** The paper renders with redner on a GPU; on
two CPU cores we need something cheaper that still has the right fixed point.

* Forward (values, no gradient): the project's Open3D ray caster (``render.renderer.Renderer``)
  renders the exoskeleton exactly as the adaptation pipeline will overlay it: per pixel the hit
  link, its z-depth and the face normal. So the mask and depth differences we minimise (and
  report) are the real ones, with no splat blur or point-cloud holes to bias the optimum.
* Depth gradient (exact to first order): a ray through pixel direction ``r`` (z = 1) hits link
  ``l`` at ``p`` with normal ``n``. Holding the hit point and normal fixed in the link frame, the
  depth along that ray is the intersection with the tangent plane,
  ``z(theta) = (n(theta) . p(theta)) / (n(theta) . r)`` with ``p = T_camera_link(theta) p_link``.
  At the current parameters this *equals* the ray-cast depth, and its derivative is the true
  derivative of the depth w.r.t. the link pose for every pixel not on a silhouette edge (tested
  against finite differences of the ray caster). Grazing pixels (``|n . r|`` small) are dropped.
* Mask gradient (a smooth surrogate, straight-through): silhouette edges carry no derivative in
  a ray caster, so we borrow one from a soft silhouette of densely sampled surface points
  (``calibrate.geometry``) splatted with Gaussians:
  ``M_soft(x) = 1 - exp(-sum_k a exp(-|x - pi(p_k)|^2 / 2 sigma^2))``.
  The loss uses ``M_hard + (M_soft - stop_grad(M_soft))``: its value is the exact hard mask, its
  gradient is the soft one. The gradient vanishes exactly when the hard render matches the
  observation, so the splat's blur (which dilates the soft silhouette by about sigma) cannot shift
  the optimum, unlike a fully soft renderer whose optimum is biased by the splat width.
  Only pixels where the hard render and the observation disagree have a non-zero residual, so the
  soft mask is evaluated only there, from the points that splat near them.

Everything differentiable (FK with ``kinematics.chain.ArmKinematics.link_poses_torch``, the
camera transform, projection, splats, tangent planes) is plain PyTorch, so gradients reach
``T_camera_base`` (translation and 6D rotation) and the encoder-zero offsets of every joint.
That is the Adam path (``calibrate.refine``). The default optimiser (``calibrate.lm``) uses the
same exact forward pass and tangent-plane depth, in closed form, and replaces the splat surrogate
by a distance-field residual along the rendered outline, which is a least-squares residual
(Gauss-Newton needs one) with the same unbiased fixed point and a much wider basin.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from render.renderer import Renderer
from schemas.calibration import CameraIntrinsics

MIN_COS_INCIDENCE = 0.15
"""Depth pixels whose surface is seen this obliquely (|n . r| / |r|) or worse are dropped: their
tangent-plane depth derivative blows up like 1 / cos."""


def pixel_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H*W, 3) float64 camera-frame ray directions with z = 1 through each pixel centre (distortion undone)."""
    W, H = intrinsics.width, intrinsics.height
    K = np.asarray(intrinsics.K, dtype=np.float64)
    D = np.asarray(intrinsics.D, dtype=np.float64).reshape(-1)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    if np.any(D != 0):
        pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        xy = cv2.undistortPointsIter(pix, K, D, None, None,
                                     (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)).reshape(-1, 2)
    else:
        xy = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1]], axis=1)
    return np.column_stack([xy, np.ones(len(xy))])


def project_torch(points_camera: torch.Tensor, intrinsics: CameraIntrinsics) -> torch.Tensor:
    """(..., 3) camera-frame points -> (..., 2) pixel coordinates (OpenCV model, plumb_bob distortion)."""
    K = intrinsics.K
    x = points_camera[..., 0] / points_camera[..., 2]
    y = points_camera[..., 1] / points_camera[..., 2]
    D = np.asarray(intrinsics.D, dtype=np.float64).reshape(-1)
    if np.any(D != 0):
        k1, k2, p1, p2 = (float(d) for d in D[:4])
        k3 = float(D[4]) if len(D) > 4 else 0.0
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    return torch.stack([K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]], dim=-1)


def tangent_plane_depth(R: torch.Tensor, t: torch.Tensor, p_link: torch.Tensor, n_link: torch.Tensor,
                        rays: torch.Tensor) -> torch.Tensor:
    """z-depth where each ray meets its hit surface's tangent plane, moved with its link.

    ``R`` (N, 3, 3), ``t`` (N, 3): T_camera_link of the hit link (differentiable); ``p_link``,
    ``n_link`` (N, 3): hit point and face normal in the link frame (constants); ``rays`` (N, 3)
    with z = 1. Equals the ray-cast depth at the parameters the hits were taken at.
    """
    p = torch.einsum("nij,nj->ni", R, p_link) + t
    n = torch.einsum("nij,nj->ni", R, n_link)
    return (n * p).sum(-1) / (n * rays).sum(-1)


def soft_silhouette(uv: torch.Tensor, point_frame: torch.Tensor, query_frame: torch.Tensor,
                    query_pixel: torch.Tensor, shape: tuple[int, int], sigma_px: float,
                    amplitude: float = 0.5) -> torch.Tensor:
    """Soft coverage ``1 - exp(-sum_k a exp(-d_k^2 / 2 sigma^2))`` of Gaussian splats at query pixels.

    ``uv`` (P, 2) projected points (differentiable), ``point_frame`` (P,) their frame index;
    ``query_frame``/``query_pixel`` (Q,) the frame and flat pixel index (row * W + col) asked for
    (distinct pairs). Each splat reaches a (2r+1)^2 window, r = ceil(2.5 sigma) (beyond that its
    weight is under 4 %). Only (point, pixel) pairs that land on a query pixel are differentiated:
    the pairs are found with integer arithmetic first, which keeps the autograd graph to the
    pixels that matter (a thin band along the silhouette once the fit is close).
    """
    H, W = shape
    radius = int(np.ceil(2.5 * sigma_px))
    offs = torch.arange(-radius, radius + 1, dtype=torch.long)
    dv, du = torch.meshgrid(offs, offs, indexing="ij")
    du, dv = du.reshape(1, -1), dv.reshape(1, -1)
    n_frames = int(max(int(point_frame.max()) if point_frame.numel() else 0,
                       int(query_frame.max()) if query_frame.numel() else 0)) + 1
    # Query slot of every image pixel (-1 elsewhere), to test window pixels with one lookup.
    slot_of_pixel = torch.full((n_frames * H * W,), -1, dtype=torch.long)
    slot_of_pixel[query_frame * (H * W) + query_pixel] = torch.arange(query_pixel.numel())
    with torch.no_grad():
        base = torch.round(uv).long()
        cu = base[:, :1] + du  # (P, K) window pixel columns
        cv = base[:, 1:] + dv
        inside = (cu >= 0) & (cu < W) & (cv >= 0) & (cv < H)
        flat = point_frame.reshape(-1, 1) * (H * W) + cv.clamp(0, H - 1) * W + cu.clamp(0, W - 1)
        q = torch.where(inside, slot_of_pixel[flat], -1)
        p_idx, k_idx = torch.nonzero(q >= 0, as_tuple=True)
        q_idx = q[p_idx, k_idx]
        target = torch.stack([cu[p_idx, k_idx], cv[p_idx, k_idx]], dim=-1).to(uv.dtype)
    d2 = ((uv[p_idx] - target) ** 2).sum(-1)
    w = amplitude * torch.exp(-d2 / (2.0 * sigma_px**2))
    tau = torch.zeros(query_pixel.numel(), dtype=uv.dtype).index_add(0, q_idx, w)
    return 1.0 - torch.exp(-tau)


@dataclass(frozen=True)
class HardRender:
    """One frame ray-cast: which (arm, link) slot each pixel shows, its depth and face normal."""

    slot: np.ndarray  # (H, W) int32, -1 = background
    depth_m: np.ndarray  # (H, W) float32, 0 = background
    normal_camera: np.ndarray  # (H, W, 3) float32, facing the camera

    @property
    def mask(self) -> np.ndarray:
        return self.slot >= 0


class ExoRaycaster:
    """Ray caster of every arm's exoskeleton in one scene; pixels report (arm, link) *slots*.

    Slot ``a * n_links + l`` is link ``link_names[l]`` of arm ``arms[a]``, so FK results stacked
    per slot index straight into the per-pixel transforms.
    """

    def __init__(self, intrinsics: CameraIntrinsics, urdf_path: str | Path, arms: list[str],
                 link_names: tuple[str, ...], n_threads: int = 0) -> None:
        self.intrinsics = intrinsics
        self.arms = list(arms)
        self.link_names = tuple(link_names)
        # Flat face normals: the tangent-plane depth gradient needs the plane actually hit.
        self.renderer = Renderer(intrinsics, smooth_normals=False, n_threads=n_threads)
        self._parts: list[tuple[int, int]] = []  # (part id, slot)
        for a in range(len(self.arms)):
            for link, ids in self.renderer.add_urdf(urdf_path).items():
                if link not in self.link_names:
                    raise ValueError(f"link {link!r} of {urdf_path} has visuals but no surface samples")
                slot = a * len(self.link_names) + self.link_names.index(link)
                self._parts.extend((pid, slot) for pid in ids)
        n_parts = max(pid for pid, _ in self._parts) + 1
        self._slot_of_part = np.full(n_parts + 1, -1, dtype=np.int32)  # index -1 -> -1 (background)
        for pid, slot in self._parts:
            self._slot_of_part[pid] = slot

    @property
    def n_slots(self) -> int:
        return len(self.arms) * len(self.link_names)

    def render(self, T_camera_slot: np.ndarray) -> HardRender:
        """``T_camera_slot`` (n_slots, 4, 4) -> the frame's hard render."""
        poses = {pid: T_camera_slot[slot] for pid, slot in self._parts}
        res = self.renderer.render(poses, shade=True)
        return HardRender(slot=self._slot_of_part[res.part_id], depth_m=res.depth_m, normal_camera=res.normal_camera)
