"""Camera matching (stages.camera_match): estimates from synthetic recordings with known sensor settings,
and the application's statistics on a flat synthetic robot.

The synthetic sensors here are written independently of the module (plain numpy/OpenCV), so the tests
check the estimators against ground truth rather than against themselves.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from schemas.errors import InputError
from stages.camera_match import (
    CameraMatchConfig,
    CameraMatcher,
    CameraModel,
    apply_to_robot_depth,
    apply_to_robot_rgb,
    estimate_blur_sigma,
    estimate_camera_model,
    frame_rng,
)
from stages.visual import VisualConfig

K, H, W = 8, 120, 160


def _scene_rgb(rng: np.random.Generator) -> np.ndarray:
    """A clean static scene: 10 x 10 px tiles of random levels 10..245 (many step edges), 3 channels."""
    tiles = rng.integers(10, 246, (H // 10 + 1, W // 10 + 1, 3)).astype(np.float32)
    return np.repeat(np.repeat(tiles, 10, 0), 10, 1)[:H, :W]


def _record_rgb(clean: np.ndarray, read: float, shot: float, blur_px: float, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
    """K noisy frames of ``clean`` (blurred first) with a moving 'human' rectangle; returns (rgb, human)."""
    img = cv2.GaussianBlur(clean, (0, 0), blur_px) if blur_px > 0 else clean
    frames, human = [], np.zeros((K, H, W), bool)
    for t in range(K):
        f = img * (1.0 + rng.normal(0, 0.005))  # exposure wobble
        f = f + np.sqrt(read**2 + shot * np.clip(f, 0, None)) * rng.standard_normal(f.shape)
        x = 10 + 15 * t
        human[t, 30:90, x:x + 25] = True
        f[human[t]] = rng.integers(0, 256, (int(human[t].sum()), 3))  # anything: it is excluded
        frames.append(np.clip(np.rint(f), 0, 255).astype(np.uint8))
    return np.stack(frames), human


def _record_depth(rng: np.random.Generator, k_per_m2: float, shadow_px: int, dropout: float,
                  flying: float = 0.0, smooth: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """K depth frames: a wall at 2 m, a box at 1.2 m; stereo holes: every far pixel with a nearer
    pixel within ``shadow_px`` to its right or a nearer 4-neighbour; dropouts; noise std k z^2
    (white, or half of the variance from blurred white noise); ``flying`` of the box's edge pixels
    read a mix. Returns (depth uint16 mm, clean mm)."""
    z = np.full((H, W), 2000.0)
    z[40:80, 60:110] = 1200.0
    near_right = np.full((H, W), np.inf)
    for k in range(1, shadow_px + 1):
        near_right[:, :-k] = np.minimum(near_right[:, :-k], z[:, k:])
    near4 = np.full((H, W), np.inf)
    near4[:, 1:] = np.minimum(near4[:, 1:], z[:, :-1])
    near4[:, :-1] = np.minimum(near4[:, :-1], z[:, 1:])
    near4[1:] = np.minimum(near4[1:], z[:-1])
    near4[:-1] = np.minimum(near4[:-1], z[1:])
    shadow = (z - np.minimum(near_right, near4)) > 100
    box_edge = (z == 1200.0) & (np.maximum.reduce([np.roll(z, s, a) for s in (-1, 1) for a in (0, 1)]) > 1500)
    frames = []
    for _ in range(K):
        sigma = k_per_m2 * (z / 1000.0) ** 2 * 1000.0
        if smooth:
            s = cv2.GaussianBlur(rng.standard_normal((H, W)), (0, 0), 4.0)
            s /= s.std()
            n = np.sqrt(0.5) * rng.standard_normal((H, W)) + np.sqrt(0.5) * s
        else:
            n = rng.standard_normal((H, W))
        d = z + sigma * n
        mix = box_edge & (rng.random((H, W)) < flying)
        d[mix] = 1200.0 + rng.uniform(0.25, 0.75, int(mix.sum())) * 800.0
        d[shadow | (rng.random((H, W)) < dropout)] = 0
        frames.append(np.rint(d).astype(np.uint16))
    return np.stack(frames), z


def test_estimates_colour_noise_curve() -> None:
    rng = np.random.default_rng(0)
    rgb, human = _record_rgb(_scene_rgb(rng), read=1.5, shot=0.02, blur_px=0.0, rng=rng)
    depth = np.full((K, H, W), 1000, np.uint16)
    m = estimate_camera_model(rgb, depth, human, CameraMatchConfig(depth=False))
    for level in (40.0, 128.0, 220.0):
        true = np.sqrt(1.5**2 + 0.02 * level)
        assert abs(float(m.rgb_sigma(level)) - true) < 0.1 * true, (level, float(m.rgb_sigma(level)), true)
    assert m.rgb_blur_sigma_px < 0.2  # sharp tiles: no blur found


@pytest.mark.parametrize("blur_px", [0.8, 1.5])
def test_estimates_colour_blur(blur_px: float) -> None:
    rng = np.random.default_rng(1)
    rgb, human = _record_rgb(_scene_rgb(rng), read=1.0, shot=0.01, blur_px=blur_px, rng=rng)
    m = estimate_camera_model(rgb, np.full((K, H, W), 1000, np.uint16), human, CameraMatchConfig(depth=False))
    assert abs(m.rgb_blur_sigma_px - blur_px) < 0.15, m.stats["rgb_blur"]
    # and the blur does not leak into the noise estimate (residuals are against the frames' own median)
    assert abs(float(m.rgb_sigma(128.0)) - np.sqrt(1.0 + 1.28)) < 0.2


def test_blur_estimator_on_single_edges_with_subpixel_offsets() -> None:
    """Edges at random sub-pixel positions, pixel-integrated (a real sensor, not a point-sampled render)."""
    rng = np.random.default_rng(2)
    xs = np.arange(W) + 0.5
    for true in (0.0, 1.0):
        img = np.zeros((H, W), np.float32)
        for r in range(H):
            x0 = 40.0 + rng.uniform(0, 1) + 40 * (r % 3)
            fine = np.linspace(-0.5, 0.5, 21)  # integrate the pixel's width numerically
            step = (xs[:, None] + fine[None] >= x0).mean(axis=1)
            img[r] = 40 + 150 * step
        if true > 0:
            img = cv2.GaussianBlur(img, (0, 0), true)
        sigma, _ = estimate_blur_sigma([img + rng.normal(0, 0.5, img.shape).astype(np.float32)])
        assert abs(sigma - true) < 0.15, (true, sigma)


def test_estimates_depth_noise_holes_and_shadow() -> None:
    rng = np.random.default_rng(3)
    depth, _ = _record_depth(rng, k_per_m2=0.003, shadow_px=3, dropout=0.005)
    rgb = np.full((K, H, W, 3), 128, np.uint8)
    m = estimate_camera_model(rgb, depth, None, CameraMatchConfig(color=False, frames=K))
    assert abs(m.depth_noise_per_m2 - 0.003) < 0.0003
    assert m.depth_noise_smooth_frac < 0.15
    assert abs(m.depth_dropout_frac - 0.005) < 0.002
    right, left = m.depth_hole_prob["right"], m.depth_hole_prob["left"]
    # the stereo shadow: 3 px left of the near box, only the 4-neighbour on its right
    assert min(right[:3]) > 0.9 and right[3] < 0.1, right
    assert left[0] > 0.9 and left[1] < 0.1, left
    assert m.depth_hole_prob["up"][0] > 0.9 and m.depth_hole_prob["down"][0] > 0.9
    assert m.depth_flying_frac < 0.01
    json.dumps(m.to_dict())  # the run report stores it


def test_estimates_smooth_depth_noise_and_flying_pixels() -> None:
    rng = np.random.default_rng(4)
    depth, _ = _record_depth(rng, k_per_m2=0.004, shadow_px=2, dropout=0.0, flying=0.2, smooth=True)
    m = estimate_camera_model(np.zeros((K, H, W, 3), np.uint8), depth, None, CameraMatchConfig(color=False, frames=K))
    assert abs(m.depth_noise_per_m2 - 0.004) < 0.0006
    assert 0.25 < m.depth_noise_smooth_frac < 0.8
    assert abs(m.depth_flying_frac - 0.2) < 0.06
    assert min(m.depth_hole_prob["right"][:2]) > 0.9 and m.depth_hole_prob["right"][2] < 0.1


def _flat_robot() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scene (levels 60, 2 m) with a flat robot square (level 128, 1 m) composited in."""
    rgb = np.full((H, W, 3), 60, np.uint8)
    depth = np.full((H, W), 2000, np.uint16)
    mask = np.zeros((H, W), bool)
    mask[30:90, 50:120] = True
    rgb[mask] = 128
    depth[mask] = 1000
    return rgb, depth, mask


def test_rgb_application_statistics_and_untouched_outside() -> None:
    rgb, _, mask = _flat_robot()
    model = CameraModel(rgb_read_sigma=2.0, rgb_shot_var=0.02, seed=5)
    out = apply_to_robot_rgb(rgb, mask, model, np.random.default_rng(0))
    np.testing.assert_array_equal(out[~mask], rgb[~mask])
    diff = out[mask].astype(np.float64) - 128.0
    assert abs(diff.mean()) < 0.1
    assert abs(diff.std() - np.sqrt(4.0 + 0.02 * 128)) < 0.05 * np.sqrt(4.0 + 2.56)
    # blur (noise off): the robot's pixels are the frame blurred across the silhouette, the rest as is
    blurred = CameraModel(rgb_blur_sigma_px=1.2)
    out_b = apply_to_robot_rgb(rgb, mask, blurred, np.random.default_rng(0))
    ref = cv2.GaussianBlur(rgb, (0, 0), 1.2, borderType=cv2.BORDER_REFLECT)
    assert np.abs(out_b[mask].astype(int) - ref[mask].astype(int)).max() <= 1
    np.testing.assert_array_equal(out_b[~mask], rgb[~mask])
    # below the threshold no blur is applied (the estimator's floor on sharp edges)
    np.testing.assert_array_equal(apply_to_robot_rgb(rgb, mask, CameraModel(rgb_blur_sigma_px=0.1),
                                                     np.random.default_rng(0)), rgb)


def test_depth_application_noise_shadow_and_locality() -> None:
    _, depth, mask = _flat_robot()
    model = CameraModel(depth_noise_per_m2=0.003, depth_dropout_frac=0.01,
                        depth_hole_prob={"right": [1.0, 1.0, 1.0], "left": [1.0], "up": [1.0], "down": [1.0]}, seed=6)
    out = apply_to_robot_depth(depth, mask, model, np.random.default_rng(0))
    inner = np.zeros_like(mask)
    inner[32:88, 52:118] = True  # away from the robot's own silhouette
    valid = inner & (out > 0)
    err = out[valid].astype(np.float64) - 1000.0
    assert abs(err.std() - 3.0) < 0.3  # k z^2 at 1 m
    assert abs((inner & (out == 0)).sum() / inner.sum() - 0.01) < 0.004
    # the stereo shadow: 3 columns left of the robot lost, the 4th kept; 1 px right, above, below
    assert (out[31:89, 47:50] == 0).all() and (out[31:89, 46] == 2000).all()
    assert (out[31:89, 120] == 0).all() and (out[31:89, 121] == 2000).all()
    assert (out[29, 51:119] == 0).all() and (out[90, 51:119] == 0).all()
    # nothing else changes
    reach = cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    np.testing.assert_array_equal(out[~reach], depth[~reach])
    # noise off, nothing else to do: the input comes back
    np.testing.assert_array_equal(apply_to_robot_depth(depth, mask, CameraModel(), np.random.default_rng(0)), depth)


def test_deterministic_per_episode_and_frame() -> None:
    rgb, depth, mask = _flat_robot()
    model = CameraModel(rgb_read_sigma=2.0, depth_noise_per_m2=0.003, depth_hole_prob={"right": [0.5]}, seed=11)
    a, b = CameraMatcher(model), CameraMatcher(CameraModel.from_dict(model.to_dict()))
    np.testing.assert_array_equal(a.rgb(rgb, mask, 3), b.rgb(rgb, mask, 3))
    np.testing.assert_array_equal(a.depth(depth, mask, 3), b.depth(depth, mask, 3))
    assert not np.array_equal(a.rgb(rgb, mask, 3), a.rgb(rgb, mask, 4))
    assert not np.array_equal(a.depth(depth, mask, 3), a.depth(depth, mask, 4))
    assert frame_rng(model, 2).random() == frame_rng(model, 2).random()
    # switched off (all or one half): the frames pass through
    off = CameraMatcher(model, CameraMatchConfig(enabled=False))
    assert off.rgb(rgb, mask, 3) is rgb and off.depth(depth, mask, 3) is depth
    no_depth = CameraMatcher(model, CameraMatchConfig(depth=False))
    assert no_depth.depth(depth, mask, 3) is depth
    np.testing.assert_array_equal(no_depth.rgb(rgb, mask, 3), a.rgb(rgb, mask, 3))
    # the episode seed comes from the recording: same frames, same seed
    frames = np.repeat(rgb[None], 4, 0)
    deps = np.repeat(depth[None], 4, 0)
    assert (estimate_camera_model(frames, deps, None).seed == estimate_camera_model(frames, deps, None).seed)


def test_visual_config_option() -> None:
    cfg = VisualConfig.from_dict({"camera_match": {"enabled": False, "frames": 4}})
    assert cfg.camera_match == CameraMatchConfig(enabled=False, frames=4)
    assert VisualConfig.from_dict(cfg.to_dict()) == cfg
    assert VisualConfig().camera_match.enabled
    with pytest.raises(InputError):
        VisualConfig.from_dict({"camera_match": {"bogus": 1}})
