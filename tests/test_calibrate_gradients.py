"""Derivatives of the differentiable renderer against finite differences of the real thing.

* the twist of every link w.r.t. the calibration parameters (closed form) vs finite differences of FK;
* the tangent-plane depth derivative vs finite differences of the *ray caster's* depth;
* the silhouette residual's derivative vs finite differences of the residual;
* torch autograd of the tangent-plane depth (Adam path) vs the closed form (LM path);
* the soft silhouette's autograd vs finite differences (torch.autograd.gradcheck).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fixtures.calibrate_synthetic import make_case

from calibrate.diffrender import soft_silhouette, tangent_plane_depth
from calibrate.lm import (
    N_ARM_PARAMS,
    _bilinear,
    _contour_residuals,
    _depth_residuals,
    _frame_obs,
    _slot_poses_and_twists,
    _State,
)
from calibrate.refine import CalibrationScene, _level_obs

H_STEP = 2e-4  # metres / radians


@pytest.fixture(scope="module")
def case():
    c = make_case(n_frames=2, scale=0.5, seed=3, depth_noise_per_m2=0.0, spacing_m=0.004)
    scene = CalibrationScene(c.urdf, c.kin, c.frames, samples=c.samples)
    return c, scene, _State(c.truth, scene.arm_names)


def _twist(T1: np.ndarray, T0: np.ndarray) -> np.ndarray:
    """Left twist (v, w) with T1 = exp(twist) T0 (to first order), for stacks of transforms."""
    D = T1 @ np.linalg.inv(T0)
    R = D[..., :3, :3]
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1) / 2
    return np.concatenate([D[..., :3, 3], w], axis=-1)


def _step(k: int, h: float, n: int) -> np.ndarray:
    e = np.zeros(n)
    e[k] = h
    return e


def test_twist_jacobian_matches_fk_finite_differences(case) -> None:
    _, scene, state = case
    n = N_ARM_PARAMS * len(scene.arm_names)
    T0, Xi = _slot_poses_and_twists(scene, state)
    for k in range(n):
        Tp, _ = _slot_poses_and_twists(scene, state.moved(_step(k, 1e-6, n)))
        Tm, _ = _slot_poses_and_twists(scene, state.moved(_step(k, -1e-6, n)))
        fd = (_twist(Tp, T0) - _twist(Tm, T0)) / 2e-6
        assert np.abs(fd - Xi[..., k]).max() < 1e-6, k


def _params_to_check(scene) -> list[int]:
    # translation x and rotation about y of the left base, the left joint-2 and joint-6 zeros,
    # the right joint-1 zero (coupled with the base rotation, the weakest direction).
    return [0, 4, 6 + 1, 6 + 5, N_ARM_PARAMS + 6]


def test_depth_derivative_matches_ray_cast_finite_differences(case) -> None:
    c, scene, state = case
    obs = _level_obs(scene.frames, c.intrinsics, 1.0, 1)
    rc = scene.raycaster(obs.intrinsics, 1)
    n = N_ARM_PARAMS * len(scene.arm_names)
    T0, Xi = _slot_poses_and_twists(scene, state)
    hard = rc.render(T0[0])
    res = _depth_residuals(hard, obs, 0, scene.n_slots)
    # Pixels of the residuals (re-derived: the same selection as _depth_residuals).
    sel = np.flatnonzero((hard.mask & obs.depth_mask[0]).ravel())
    n_cam = hard.normal_camera.reshape(-1, 3)[sel]
    rays = obs.rays[sel]
    cos = np.abs(np.einsum("ij,ij->i", n_cam, rays)) / np.linalg.norm(rays, axis=1)
    pix = sel[cos >= 0.15]
    assert len(pix) == len(res.r) > 500
    J = np.einsum("ni,nik->nk", res.J, Xi.reshape(-1, 6, n)[res.key])
    for k in _params_to_check(scene):
        renders = [rc.render(_slot_poses_and_twists(scene, state.moved(_step(k, s * H_STEP, n)))[0][0])
                   for s in (1, -1)]
        same = np.all([r.slot.reshape(-1)[pix] == hard.slot.reshape(-1)[pix] for r in renders], axis=0)
        fd = (renders[0].depth_m.reshape(-1)[pix].astype(np.float64)
              - renders[1].depth_m.reshape(-1)[pix]) / (2 * H_STEP)
        err = np.abs(fd - J[:, k])[same]
        scale = np.abs(J[:, k]).max()
        assert scale > 0
        # Exact except where the hit moves onto another triangle (a mesh edge) within the step.
        assert np.median(err) < 1e-3 * scale + 1e-4, k
        assert np.mean(err < 0.02 * scale + 1e-3) > 0.95, k


def test_silhouette_derivative_matches_finite_differences(case) -> None:
    c, scene, state = case
    obs = _level_obs(scene.frames, c.intrinsics, 1.0, 1)
    fo = _frame_obs(obs, 0)
    # A linear field instead of the observed distance field: bilinear interpolation and central
    # differences are then exact, so what is checked is the chain projection x pose x parameters.
    H, W = fo.sdf.shape
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    fo.sdf = 0.6 * uu - 0.8 * vv + 3.0
    fo.gy, fo.gx = np.gradient(fo.sdf)
    rc = scene.raycaster(obs.intrinsics, 1)
    n = N_ARM_PARAMS * len(scene.arm_names)
    # Linearise away from the truth so that residuals are not all zero.
    off = state.moved(np.tile(np.r_[0.004, -0.002, 0.003, 0.01, -0.01, 0.005, np.full(7, 0.01)], 2))
    T0, Xi = _slot_poses_and_twists(scene, off)
    res = _contour_residuals(rc.render(T0[0]), T0[0], fo, obs.intrinsics, 0, scene.samples, 2, 1.5, 100000)
    assert res is not None and len(res.r) > 300
    J = np.einsum("ni,nik->nk", res.J, Xi.reshape(-1, 6, n)[res.key])
    slot = res.key % scene.n_slots
    K = obs.intrinsics.K

    def sdf_obs_at(T: np.ndarray) -> np.ndarray:
        p = np.einsum("nij,nj->ni", T[slot, :3, :3], res.p_link) + T[slot, :3, 3]
        return _bilinear(fo.sdf, K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2])

    h = 1e-5
    for k in _params_to_check(scene):
        Tp = _slot_poses_and_twists(scene, off.moved(_step(k, h, n)))[0][0]
        Tm = _slot_poses_and_twists(scene, off.moved(_step(k, -h, n)))[0][0]
        fd = (sdf_obs_at(Tp) - sdf_obs_at(Tm)) / (2 * h)
        assert np.abs(fd - J[:, k]).max() < 1e-4 * np.abs(J[:, k]).max(), k


def test_torch_tangent_plane_depth_matches_closed_form() -> None:
    rng = np.random.default_rng(0)
    N = 50
    R = torch.tensor(np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(N)]))
    R = R * torch.sign(torch.linalg.det(R))[:, None, None]
    t = torch.tensor(rng.normal(size=(N, 3)) * 0.1 + [0.0, 0.0, 1.0])
    rays = torch.tensor(np.column_stack([rng.uniform(-0.4, 0.4, (N, 2)), np.ones(N)]))
    n_link = torch.tensor(rng.normal(size=(N, 3)))
    n_link = n_link / torch.linalg.norm(n_link, dim=1, keepdim=True)
    # hit point: on the ray at depth ~1 m, expressed in the link frame
    p_cam = rays * torch.tensor(rng.uniform(0.8, 1.2, N))[:, None]
    p_link = torch.einsum("nji,nj->ni", R, p_cam - t)
    xi = torch.zeros(N, 6, dtype=torch.float64, requires_grad=True)
    W = torch.zeros(N, 3, 3, dtype=torch.float64)
    w = xi[:, 3:]
    W = torch.stack([torch.stack([torch.zeros(N, dtype=torch.float64), -w[:, 2], w[:, 1]], -1),
                     torch.stack([w[:, 2], torch.zeros(N, dtype=torch.float64), -w[:, 0]], -1),
                     torch.stack([-w[:, 1], w[:, 0], torch.zeros(N, dtype=torch.float64)], -1)], 1)
    Rn = (torch.eye(3, dtype=torch.float64) + W) @ R
    tn = t + torch.einsum("nij,nj->ni", W, t) + xi[:, :3]
    z = tangent_plane_depth(Rn, tn, p_link, n_link, rays)
    assert torch.allclose(z.detach(), p_cam[:, 2], atol=1e-12)
    z.sum().backward()
    n_cam = torch.einsum("nij,nj->ni", R, n_link).numpy()
    r = rays.numpy()
    dn = np.einsum("ij,ij->i", n_cam, r)
    closed = np.concatenate([n_cam / dn[:, None], -p_cam[:, 2:].numpy() * np.cross(n_cam, r) / dn[:, None]], 1)
    assert np.allclose(xi.grad.numpy(), closed, rtol=1e-9, atol=1e-9)


def test_soft_silhouette_gradcheck() -> None:
    rng = np.random.default_rng(1)
    uv = torch.tensor(rng.uniform(3, 12, (8, 2)), dtype=torch.float64, requires_grad=True)
    frame = torch.tensor(rng.integers(0, 2, 8))
    q_frame = torch.tensor([0, 0, 1, 1, 0, 1])
    q_pix = torch.tensor([5 * 16 + 5, 8 * 16 + 9, 6 * 16 + 7, 10 * 16 + 4, 3 * 16 + 12, 7 * 16 + 7])

    def f(x: torch.Tensor) -> torch.Tensor:
        return soft_silhouette(x, frame, q_frame, q_pix, (16, 16), sigma_px=1.3)

    out = f(uv)
    assert torch.all((out >= 0) & (out <= 1)) and out.max() > 0.1
    assert torch.autograd.gradcheck(f, (uv,), eps=1e-6, atol=1e-6)
