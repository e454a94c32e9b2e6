"""Point-cloud augmentation of RISE-2 training samples (authors' code, `train.augmentation.point`).

One random rigid motion per sample moves the whole observed scene: a rotation (Euler angles about x, y, z,
each uniform in +-bound) about the centre of the cropped cloud, then a translation (uniform in +-bound per
axis). The same motion is applied to the point map (so to the voxels and to the dense features' reference
coordinates) and to the action targets (TCP translation and rotation), so the scene-to-action geometry is
unchanged and the policy learns it independently of where the camera saw the scene.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def euler_to_matrix(angles: Tensor) -> Tensor:
    """(B, 3) angles (rad, about x, y, z) -> (B, 3, 3) rotations R = Rz @ Ry @ Rx."""
    cx, cy, cz = angles.cos().unbind(-1)
    sx, sy, sz = angles.sin().unbind(-1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).view(-1, 3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).view(-1, 3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).view(-1, 3, 3)
    return rz @ ry @ rx


def random_rigid_motions(
    n: int, translation_m: tuple[float, ...], rotation_deg: tuple[float, ...], device: torch.device | str = "cpu"
) -> tuple[Tensor, Tensor]:
    """`n` random motions: rotations (n, 3, 3) and translations (n, 3), uniform within the per-axis bounds."""
    t_max = torch.tensor(translation_m, dtype=torch.float32, device=device)
    r_max = torch.tensor(rotation_deg, dtype=torch.float32, device=device) * (math.pi / 180.0)
    t = (torch.rand(n, 3, device=device) * 2 - 1) * t_max
    ang = (torch.rand(n, 3, device=device) * 2 - 1) * r_max
    return euler_to_matrix(ang), t


def transform_points(points: Tensor, R: Tensor, t: Tensor, centre: Tensor) -> Tensor:
    """Apply p -> R (p - c) + c + t per sample; `points` (B, ..., 3), `R` (B, 3, 3), `t` and `centre` (B, 3)."""
    B = points.shape[0]
    flat = points.reshape(B, -1, 3) - centre[:, None]
    out = flat @ R.transpose(1, 2) + (centre + t)[:, None]
    return out.reshape(points.shape)


def rot6d_rows_to_matrix(r6: Tensor) -> Tensor:
    """(..., 6) first two rows of a rotation -> (..., 3, 3) (third row = row1 x row2; no re-orthonormalisation).

    The plugin's torch form of the dataset's rot6d convention (``R[..., :2, :]`` row-major, as
    airexo-adapt's ``kinematics.mapping.rotation_to_6d`` writes it; the plugin is its own distribution
    and cannot import it). Not Gram-Schmidt on purpose: augmentation moves the recorded targets and
    must not re-project them; :func:`lerobot_policy_rise2.evaluate.rot6d_to_matrix` is the numpy
    projection of noisy predictions, and the two agree on rotations (tests/test_rise2_evaluate.py).
    """
    a, b = r6[..., :3], r6[..., 3:6]
    return torch.stack([a, b, torch.linalg.cross(a, b)], dim=-2)


def matrix_to_rot6d_rows(R: Tensor) -> Tensor:
    """(..., 3, 3) rotations -> (..., 6): the first two rows, row-major (inverse of :func:`rot6d_rows_to_matrix`)."""
    return R[..., :2, :].flatten(-2)


def transform_actions(actions: Tensor, R: Tensor, t: Tensor, centre: Tensor) -> Tensor:
    """Move (B, T, 10 n_arms) absolute camera-frame actions by the rigid motions (gripper widths unchanged).

    TCP position p -> R (p - c) + c + t; TCP rotation R_tcp -> R @ R_tcp, written back as its first two rows.
    """
    B = actions.shape[0]
    a = actions.reshape(B, -1, 10)
    xyz = transform_points(a[..., :3], R, t, centre)
    rot = rot6d_rows_to_matrix(a[..., 3:9])  # (B, n, 3, 3)
    rot = R[:, None] @ rot
    out = torch.cat([xyz, matrix_to_rot6d_rows(rot), a[..., 9:]], dim=-1)
    return out.reshape(actions.shape)


def cloud_centres(points: Tensor, mask: Tensor) -> Tensor:
    """(B, 3) mean of the masked points of a (B, H, W, 3) point map (zeros for an empty cloud)."""
    m = mask.to(points.dtype)[..., None]
    n = m.flatten(1).sum(1).clamp(min=1)[:, None]
    return (points * m).flatten(1, 2).sum(1) / n


def draw_motions(
    actions: Tensor,
    centre: Tensor,
    lo: Tensor,
    hi: Tensor,
    translation_m: tuple[float, ...],
    rotation_deg: tuple[float, ...],
    max_tries: int,
) -> tuple[Tensor, Tensor]:
    """Per-sample motions that keep every moved action translation inside the box [lo, hi].

    Samples whose draws all leave the box keep the identity (so every training target stays reachable).
    """
    B = actions.shape[0]
    dev = actions.device
    R = torch.eye(3, device=dev).expand(B, 3, 3).clone()
    t = torch.zeros(B, 3, device=dev)
    todo = torch.ones(B, dtype=torch.bool, device=dev)
    for _ in range(max(0, max_tries)):
        if not bool(todo.any()):
            break
        Rc, tc = random_rigid_motions(B, translation_m, rotation_deg, dev)
        xyz = transform_points(actions.reshape(B, -1, 10)[..., :3].float(), Rc, tc, centre)
        ok = ((xyz >= lo) & (xyz <= hi)).flatten(1).all(1) & todo
        R[ok], t[ok] = Rc[ok], tc[ok]
        todo &= ~ok
    return R, t
