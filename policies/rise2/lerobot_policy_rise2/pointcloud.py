"""Depth -> camera-frame point cloud, workspace crop, voxelisation, and the reference point map."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from .sparse import hash_coords, unhash_coords

#: Far-away coordinate given to point-map cells without any valid depth (never a nearest neighbour).
INVALID_COORD_M = 1.0e4


def scale_intrinsics(K: Tensor, from_wh: tuple[int, int], to_wh: tuple[int, int]) -> Tensor:
    """Intrinsics of the same camera after resizing the image from `from_wh` to `to_wh` (pixel-centre model)."""
    sx = to_wh[0] / from_wh[0]
    sy = to_wh[1] / from_wh[1]
    K = K.clone().to(torch.float32)
    K[..., 0, 0] *= sx
    K[..., 0, 1] *= sx
    K[..., 1, 1] *= sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def resize_depth(depth: Tensor, wh: tuple[int, int]) -> Tensor:
    """Nearest (pixel-centre aligned) resize of (B, 1, H, W) depth to (B, 1, wh[1], wh[0]); no depth mixing."""
    if depth.shape[-1] == wh[0] and depth.shape[-2] == wh[1]:
        return depth
    return F.interpolate(depth, size=(wh[1], wh[0]), mode="nearest-exact")


def depth_to_points(depth_m: Tensor, K: Tensor) -> Tensor:
    """Back-project (B, H, W) metric depth with (3, 3) or (B, 3, 3) intrinsics -> (B, H, W, 3) camera-frame xyz."""
    B, H, W = depth_m.shape
    if K.dim() == 2:
        K = K.expand(B, 3, 3)
    v, u = torch.meshgrid(
        torch.arange(H, device=depth_m.device, dtype=depth_m.dtype),
        torch.arange(W, device=depth_m.device, dtype=depth_m.dtype),
        indexing="ij",
    )
    fx, fy = K[:, 0, 0].view(B, 1, 1), K[:, 1, 1].view(B, 1, 1)
    cx, cy = K[:, 0, 2].view(B, 1, 1), K[:, 1, 2].view(B, 1, 1)
    skew = K[:, 0, 1].view(B, 1, 1)
    y = (v - cy) / fy * depth_m
    x = ((u - cx) - skew * (v - cy) / fy) / fx * depth_m
    return torch.stack([x, y, depth_m], dim=-1)


def crop_mask(points: Tensor, lo: tuple[float, ...], hi: tuple[float, ...], valid: Tensor | None = None) -> Tensor:
    """Boolean mask of points inside the closed box [lo, hi] (and `valid`)."""
    lo_t = points.new_tensor(lo)
    hi_t = points.new_tensor(hi)
    m = ((points >= lo_t) & (points <= hi_t)).all(dim=-1)
    return m if valid is None else m & valid


def voxelize(points: Tensor, mask: Tensor, voxel_size: float) -> tuple[Tensor, Tensor, Tensor]:
    """Quantise the masked points of a (B, H, W, 3) point map into voxels.

    Returns `coords` (N, 4) int64 `(b, i, j, k)` sorted lexicographically, the mean xyz of the points of each
    voxel (N, 3), and the number of points per voxel (N,).
    """
    B = points.shape[0]
    b = torch.arange(B, device=points.device).view(B, 1, 1).expand(mask.shape)[mask]
    pts = points[mask]
    vox = torch.floor(pts / voxel_size).long()
    keys = hash_coords(torch.cat([b[:, None], vox], dim=1))
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    n = uniq.numel()
    count = torch.zeros(n, device=points.device, dtype=pts.dtype).index_add_(0, inverse, torch.ones_like(pts[:, 0]))
    mean = torch.zeros(n, 3, device=points.device, dtype=pts.dtype).index_add_(0, inverse, pts) / count[:, None]
    return unhash_coords(uniq), mean, count


def pooled_point_map(points: Tensor, valid: Tensor, hw: tuple[int, int]) -> Tensor:
    """Adaptive average pooling of a (B, H, W, 3) point map to (B, h*w, 3), ignoring invalid pixels.

    Cells without any valid pixel get `INVALID_COORD_M` so that they are never chosen as neighbours.
    """
    m = valid.to(points.dtype).unsqueeze(1)  # (B, 1, H, W)
    p = points.permute(0, 3, 1, 2) * m
    s = F.adaptive_avg_pool2d(p, hw)
    c = F.adaptive_avg_pool2d(m, hw)
    ref = s / c.clamp(min=1e-12)
    ref = torch.where(c > 0, ref, torch.full_like(ref, INVALID_COORD_M))
    return ref.flatten(2).transpose(1, 2)
