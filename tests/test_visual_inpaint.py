"""Temporal inpainter on synthetic videos with known answers (stages.inpaint)."""

from __future__ import annotations

import numpy as np

from stages.inpaint import (
    DepthStability,
    FillSource,
    FirstSeen,
    InpaintConfig,
    TemporalInpainter,
    spatial_inpaint,
)

H, W, N = 40, 64, 12


def _background() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)  # texture: any blending would show
    depth = (1000 + rng.integers(0, 50, (H, W))).astype(np.uint16)
    depth[5:8, 5:8] = 0  # a patch without depth readings
    return rgb, depth


def _occluded_video() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A bar at 500 mm sweeping left to right over a static background, present in every frame."""
    bg_rgb, bg_depth = _background()
    rgb = np.repeat(bg_rgb[None], N, axis=0)
    depth = np.repeat(bg_depth[None], N, axis=0)
    mask = np.zeros((N, H, W), bool)
    for t in range(N):
        x0 = 4 * t
        mask[t, :, x0:x0 + 12] = True
        rgb[t, mask[t]] = (255, 200, 150)
        depth[t, mask[t]] = 500
    return rgb, depth, mask


def test_recovers_static_background_exactly_behind_moving_occluder() -> None:
    bg_rgb, bg_depth = _background()
    rgb, depth, mask = _occluded_video()
    cfg = InpaintConfig(observe_margin_px=0)
    first = FirstSeen(H, W)
    for t in range(N):
        first.observe(rgb[t], depth[t], ~mask[t])
    assert first.seen.all()  # every pixel is uncovered at some point
    inp = TemporalInpainter(H, W, cfg, first_seen=first)
    for t in range(N):
        res = inp(rgb[t], depth[t], mask[t])
        np.testing.assert_array_equal(res.rgb, bg_rgb)
        np.testing.assert_array_equal(res.depth_mm, bg_depth)  # 0 (no reading) stays 0
        # frame 0 has never seen its bar region before: it must have looked ahead
        if t == 0:
            assert (res.source[mask[0]] == FillSource.FUTURE).all()
        else:
            assert (res.source[~mask[t]] == FillSource.OBSERVED).all()


def test_without_lookahead_uses_reference_then_spatial() -> None:
    bg_rgb, bg_depth = _background()
    rgb, depth, mask = _occluded_video()
    ref_rgb = bg_rgb.copy()
    cfg = InpaintConfig(observe_margin_px=0)
    inp = TemporalInpainter(H, W, cfg, reference_rgb=ref_rgb, reference_depth_mm=bg_depth)
    res = inp(rgb[0], depth[0], mask[0])
    assert (res.source[mask[0]] == FillSource.REFERENCE).all()
    np.testing.assert_array_equal(res.rgb, bg_rgb)
    # no reference at all: never-seen pixels are inpainted spatially and their depth is not invented
    inp2 = TemporalInpainter(H, W, InpaintConfig(observe_margin_px=0))
    res2 = inp2(rgb[0], depth[0], mask[0])
    assert (res2.source[mask[0]] == FillSource.SPATIAL).all()
    assert (res2.depth_mm[mask[0]] == 0).all()
    assert not (res2.rgb[mask[0]] == (255, 200, 150)).all(axis=-1).any()


def test_candidate_in_front_of_the_occluder_is_rejected() -> None:
    """A box seen at 400 mm earlier cannot be behind a hand at 600 mm now: use the next candidate."""
    rgb0 = np.full((H, W, 3), 50, np.uint8)
    depth0 = np.full((H, W), 400, np.uint16)  # a box close to the camera covers everything
    ref_rgb = np.full((H, W, 3), 120, np.uint8)
    ref_depth = np.full((H, W), 1000, np.uint16)
    inp = TemporalInpainter(H, W, InpaintConfig(observe_margin_px=0), reference_rgb=ref_rgb,
                            reference_depth_mm=ref_depth)
    inp(rgb0, depth0, np.zeros((H, W), bool))
    # the box has gone; a hand at 600 mm covers the left half
    rgb1 = np.full((H, W, 3), 120, np.uint8)
    depth1 = np.full((H, W), 1000, np.uint16)
    hand = np.zeros((H, W), bool)
    hand[:, : W // 2] = True
    rgb1[hand] = 255
    depth1[hand] = 600
    res = inp(rgb1, depth1, hand)
    assert (res.source[hand] == FillSource.REFERENCE).all()
    assert (res.rgb[hand] == 120).all() and (res.depth_mm[hand] == 1000).all()


def test_spatial_inpaint_fills_a_hole_in_a_flat_image() -> None:
    img = np.full((30, 30, 3), 77, np.uint8)
    holes = np.zeros((30, 30), bool)
    holes[10:15, 12:18] = True
    img[holes] = 0
    out = spatial_inpaint(img, holes, "telea", 3)
    assert np.abs(out[holes].astype(int) - 77).max() <= 3  # Telea dithers by a level or two
    out_ns = spatial_inpaint(img, holes, "ns", 3)
    assert np.abs(out_ns[holes].astype(int) - 77).max() <= 3


def test_torchscript_inpainter_backend_runs_a_local_model(tmp_path) -> None:
    """The learned-inpainter slot: a tiny scripted model (paints the hole mid-grey) from a local file."""
    import torch

    from stages.inpaint import make_inpainter

    class Grey(torch.nn.Module):
        def forward(self, frames: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
            return frames * (1 - masks) + 0.5 * masks

    path = tmp_path / "grey.pt"
    torch.jit.script(Grey()).save(str(path))
    rgb, depth, mask = _occluded_video()
    # still_frames=0: learn every uncovered pixel at once (3 frames are too few to wait for stillness)
    inp = make_inpainter(f"torchscript:{path}", H, W, InpaintConfig(observe_margin_px=0, still_frames=0))
    for t in range(3):
        res = inp(rgb[t], depth[t], mask[t])
        assert (res.rgb[mask[t]] == 128).all()
        assert (res.rgb[~mask[t]] == rgb[t][~mask[t]]).all()
    assert (res.depth_mm[mask[2]] > 0).any()  # depth still comes from the temporal model


def test_unknown_or_missing_backends_are_input_errors(tmp_path) -> None:
    import pytest

    from schemas.errors import InputError
    from stages.inpaint import make_inpainter
    from stages.masks import make_segmenter

    with pytest.raises(InputError):
        make_inpainter("bogus", H, W)
    with pytest.raises(InputError):
        make_inpainter(f"torchscript:{tmp_path / 'missing.pt'}", H, W)
    with pytest.raises(InputError):
        make_segmenter("sam2:" + str(tmp_path / "missing.pt"))
    with pytest.raises(InputError):
        make_segmenter("bogus")
    assert make_segmenter("none") is None


def test_a_moving_object_leaves_no_ghost() -> None:
    """A toy carried across the table (in front of it, never masked), then a forearm covers its path: the
    forearm is filled with the table, not with the toy seen there a few frames before."""
    bg_rgb, bg_depth = _background()
    n = 10
    rgb = np.repeat(bg_rgb[None], n, axis=0)
    depth = np.repeat(bg_depth[None], n, axis=0)
    mask = np.zeros((n, H, W), bool)
    for t in range(6):  # the toy moves 6 px a frame along rows 10..20
        x0 = 6 * t
        rgb[t, 10:20, x0:x0 + 6] = (0, 0, 255)
        depth[t, 10:20, x0:x0 + 6] = 900
    for t in range(6, n):  # then the forearm lies over the toy's path
        mask[t, 8:22, :] = True
        rgb[t, mask[t]] = (255, 200, 150)
        depth[t, mask[t]] = 500
    inp = TemporalInpainter(H, W, InpaintConfig(observe_margin_px=0))
    for t in range(n):
        res = inp(rgb[t], depth[t], mask[t])
    path = np.zeros((H, W), bool)
    path[10:20, 0:36] = True
    assert not (res.rgb[path] == (0, 0, 255)).all(axis=-1).any()  # no ghost of the toy
    # with every visible pixel learned (the old behaviour) the toy's last visits paint the path
    ghosting = TemporalInpainter(H, W, InpaintConfig(observe_margin_px=0, still_frames=0))
    for t in range(n):
        res = ghosting(rgb[t], depth[t], mask[t])
    last = np.zeros((H, W), bool)
    last[10:20, 30:36] = True  # where the toy was when the forearm came
    assert (res.rgb[last] == (0, 0, 255)).all(axis=-1).all()


def test_depth_stability_counts_still_frames() -> None:
    s = DepthStability(1, 3, tol_mm=20.0, tol_frac=0.0)
    assert s.update(np.array([[1000, 1000, 0]], np.uint16)).tolist() == [[1, 1, 1]]
    assert s.update(np.array([[1015, 1100, 0]], np.uint16)).tolist() == [[2, 0, 2]]  # noise / moved / no reading
    assert s.update(np.array([[1010, 1100, 900]], np.uint16)).tolist() == [[3, 1, 0]]  # a reading appears
