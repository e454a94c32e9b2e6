"""Mask logic on synthetic frames with known answers (stages.masks)."""

from __future__ import annotations

import numpy as np

from stages.masks import (
    HumanMasker,
    MaskConfig,
    components_touching,
    dilate,
    foreground_mask,
    median_nonzero,
    static_background_depth,
    visible_exoskeleton,
)

H, W = 60, 80
FX = 100.0


def test_foreground_mask_tolerance_and_invalid() -> None:
    bg = np.full((2, 3), 1000, np.uint16)
    depth = np.array([[1000, 990, 900], [0, 800, 1200]], np.uint16)
    bg[1, 1] = 0  # unknown background: never foreground
    fg = foreground_mask(depth, bg, tol_mm=15, tol_frac=0.0)
    assert fg.tolist() == [[False, False, True], [False, False, False]]


def test_components_touching_keeps_only_seeded_blobs() -> None:
    cand = np.zeros((10, 10), bool)
    cand[1:3, 1:3] = True  # seeded
    cand[6:9, 6:9] = True  # not seeded
    seeds = np.zeros_like(cand)
    seeds[2, 2] = True
    out = components_touching(cand, seeds)
    assert out[1:3, 1:3].all() and not out[6:9, 6:9].any()
    assert out.sum() == 4
    # size filter drops even a seeded blob
    assert not components_touching(cand, seeds, min_px=5).any()


def test_dilate_grows_by_radius() -> None:
    m = np.zeros((11, 11), bool)
    m[5, 5] = True
    d = dilate(m, 2)
    assert d[5, 3] and d[5, 7] and d[3, 5] and not d[5, 2]


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Table at 1 m; exoskeleton bar with a handle; a hand+arm at the handle; a cup in the gripper; a box on the
    table (its front face runs down into the table: depth 900 mm rising 20 mm a row to the table's 1000)."""
    depth = np.full((H, W), 1000, np.uint16)
    exo = np.zeros((H, W), bool)
    exo[10:14, 10:60] = True  # arm links
    handle = np.zeros((H, W), bool)
    handle[14:18, 20:24] = True  # handle below the link
    exo |= handle
    exo[14:20, 55:58] = True  # gripper finger
    exo_depth = np.where(exo, 0.6, 0.0).astype(np.float32)
    depth[exo] = 600
    hand = np.zeros((H, W), bool)
    hand[18:24, 18:26] = True  # hand just below the handle
    hand[24:H, 20:24] = True  # forearm to the image border
    depth[hand] = 620
    cup = np.zeros((H, W), bool)
    cup[20:26, 52:60] = True  # held between the fingers, touching the gripper only
    depth[cup] = 640
    stray = np.zeros((H, W), bool)
    stray[40:52, 60:70] = True  # an object resting on the table far from the exoskeleton
    depth[40:48, 60:70] = 900
    depth[48:52, 60:70] = np.array([920, 940, 960, 980], np.uint16)[:, None]  # its base meets the table
    return depth, exo, handle, exo_depth, hand, cup | stray


def test_masker_finds_hand_not_held_object_or_resting_object() -> None:
    depth, exo, handle, exo_depth, hand, not_human = _scene()
    fingers = np.zeros((H, W), bool)
    fingers[14:20, 55:58] = True
    bg = np.full((H, W), 1000, np.uint16)
    cfg = MaskConfig(exo_dilate_px=1, seed_radius_m=0.02, human_dilate_px=0)
    m = HumanMasker(bg, FX, cfg)(np.zeros((H, W, 3), np.uint8), depth, exo, handle, exo_depth, grip_mask=fingers)
    assert m.human[exo].all()
    assert m.human[hand].all()
    # the cup touches only the (dilated) gripper: a 1-px band next to the finger may be masked, the rest not
    assert not (m.human & not_human & ~dilate(exo, 1)).any()
    assert not m.hands[exo].any()


def test_masker_temporal_persistence_is_bounded() -> None:
    depth, exo, handle, exo_depth, hand, _ = _scene()
    bg = np.full((H, W), 1000, np.uint16)
    # the seeded rule alone (the scene rule would find the floating arm in every frame anyway)
    cfg = MaskConfig(exo_dilate_px=0, seed_radius_m=0.02, human_dilate_px=0, persist_frames=2, scene_rule=False)
    masker = HumanMasker(bg, FX, cfg)
    rgb = np.zeros((H, W, 3), np.uint8)
    assert masker(rgb, depth, exo, handle, exo_depth).human[hand].all()
    # the handle link disappears (e.g. encoder dropout): the arm stays masked for 2 frames, then not
    no_seed = np.zeros_like(handle)
    assert masker(rgb, depth, exo, no_seed, exo_depth).human[hand].all()
    assert masker(rgb, depth, exo, no_seed, exo_depth).human[hand].all()
    assert not masker(rgb, depth, exo, no_seed, exo_depth).human[hand].any()


def test_masker_segmenter_blob_is_gated_by_connectivity() -> None:
    depth, exo, handle, exo_depth, hand, _ = _scene()
    bg = np.full((H, W), 1000, np.uint16)
    sleeve = np.zeros((H, W), bool)
    sleeve[30:H, 24:28] = True  # beside the forearm, same depth as the table (depth cue misses it)
    poster = np.zeros((H, W), bool)
    poster[2:8, 2:8] = True  # a false positive far away

    def segmenter(rgb: np.ndarray, hint: np.ndarray) -> np.ndarray:
        return (sleeve | poster).astype(np.float32)

    cfg = MaskConfig(exo_dilate_px=0, seed_radius_m=0.02, human_dilate_px=0)
    m = HumanMasker(bg, FX, cfg, segmenter=segmenter)(np.zeros((H, W, 3), np.uint8), depth, exo, handle, exo_depth)
    assert m.human[sleeve].all()
    assert not m.human[poster].any()


def test_static_background_depth_median_excludes_exo_and_invalid() -> None:
    a = np.full((2, 2), 1000, np.uint16)
    b = a.copy()
    b[0, 0] = 500  # a passing hand in one sample out of three
    c = a.copy()
    c[0, 1] = 0  # invalid reading
    b[1, 1] = c[1, 1] = 300  # the exoskeleton, rendered there in samples b and c
    ex = np.zeros((2, 2), bool)
    ex[1, 1] = True
    ref = np.full((2, 2), 1234, np.uint16)
    d = np.array([[0, 0], [0, 0]], np.uint16)
    out = static_background_depth([a, b, c, d], [None, ex, ex, None], reference_mm=None, quantile=0.5)
    assert out[0, 0] == 1000 and out[0, 1] == 1000  # the passing hand is outvoted, the invalid ignored
    assert out[1, 1] == 1000  # 300 would win without the exclusion
    assert static_background_depth([a, b, c, d], None, reference_mm=None, quantile=0.5)[1, 1] == 300
    # pixel excluded / invalid everywhere -> reference
    out2 = static_background_depth([d, d], None, reference_mm=ref)
    assert (out2 == 1234).all()
    assert (static_background_depth([d]) == 0).all()


def test_grip_zone_protects_held_object_touching_the_forearm() -> None:
    """A cup held by the fingers (at the fingers' depth) touches the forearm in the image: it stays."""
    depth = np.full((H, W), 1000, np.uint16)
    exo = np.zeros((H, W), bool)
    exo[10:14, 10:40] = True
    handle = np.zeros((H, W), bool)
    handle[14:18, 20:24] = True
    fingers = np.zeros((H, W), bool)
    fingers[14:22, 36:38] = True
    exo |= handle | fingers
    exo_depth = np.where(exo, 0.6, 0.0).astype(np.float32)
    depth[exo] = 600
    forearm = np.zeros((H, W), bool)
    forearm[18:H, 20:34] = True  # from the handle down to the border, at 450 mm (nearer the camera)
    depth[forearm] = 450
    cup = np.zeros((H, W), bool)
    cup[22:30, 34:42] = True  # just under the fingers, touching the forearm's right edge
    depth[cup] = 610
    bg = np.full((H, W), 1000, np.uint16)
    cfg = MaskConfig(exo_dilate_px=1, seed_radius_m=0.02, human_dilate_px=0, grip_radius_m=0.1, grip_tol_mm=30)
    rgb = np.zeros((H, W, 3), np.uint8)
    unprotected = HumanMasker(bg, FX, cfg)(rgb, depth, exo, handle, exo_depth)
    assert unprotected.human[cup].all()  # without the grip zone the cup goes with the arm
    m = HumanMasker(bg, FX, cfg)(rgb, depth, exo, handle, exo_depth, grip_mask=fingers)
    assert m.human[forearm].all()
    assert not m.human[cup].any()
    assert m.human[fingers].all()


def test_visible_exoskeleton_excludes_what_is_in_front() -> None:
    exo = np.zeros((H, W), bool)
    exo[20:30, 10:50] = True
    exo_depth = np.where(exo, 0.8, 0.0).astype(np.float32)
    depth = np.full((H, W), 800, np.uint16)
    depth[22:28, 30:34] = 500  # a cup in front of the exoskeleton
    depth[:, 0:5] = 0
    vis = visible_exoskeleton(exo, exo_depth, depth, 2, 15, 0.01)
    assert not vis[22:28, 30:34].any()
    assert vis[20:30, 10:30].all() and vis[18, 20] and not vis[16, 20]  # grown by 2 px


def test_background_prefers_the_far_surface_and_the_reference() -> None:
    """An arm covering a pixel in most samples is still not taken for background."""
    samples = [np.full((1, 3), 1000, np.uint16) for _ in range(10)]
    for s in samples[:8]:
        s[0, 0] = 600  # arm present in 8 of 10 frames
    for s in samples:
        s[0, 1] = 600  # arm present in every frame: only the reference knows what is behind
    ref = np.array([[0, 1200, 0]], np.uint16)
    bg = static_background_depth(samples, None, ref, quantile=0.9)
    assert bg.tolist() == [[1000, 1200, 1000]]
    assert static_background_depth(samples, None, None, quantile=0.5).tolist() == [[600, 600, 1000]]


def test_median_nonzero_even_odd_and_empty() -> None:
    st = np.array([[[1, 0, 0]], [[3, 5, 0]], [[0, 7, 0]], [[10, 0, 0]]], np.uint16)
    assert median_nonzero(st).tolist() == [[3, 6, 0]]  # (1, 3, 10) -> 3; (5, 7) -> 6; none -> 0


def test_sam2_prompts_spread_over_the_hint() -> None:
    from stages.masks import Sam2Segmenter

    hint = np.zeros((H, W), bool)
    hint[10:20, 10:70] = True  # a long forearm
    pts, box = Sam2Segmenter.prompts(hint, 3)
    assert box.tolist() == [10, 10, 69, 19]
    assert all(hint[int(y), int(x)] for x, y in pts)
    assert np.ptp(pts[:, 0]) > 40  # not three points in one spot


def test_mediapipe_segmenter_bundled_models() -> None:
    import pytest

    from schemas.errors import InputError
    from stages.masks import MediaPipeSegmenter

    try:
        seg = MediaPipeSegmenter(hands=True)
    except InputError as exc:
        pytest.skip(f"mediapipe not usable here: {exc}")
    try:
        rgb = np.zeros((90, 160, 3), np.uint8)
        prob = seg(rgb, np.zeros((90, 160), bool))
        assert prob.shape == (90, 160) and prob.dtype == np.float32
        assert 0.0 <= prob.min() and prob.max() <= 1.0
        assert prob.mean() < 0.5  # a black frame has no person
    finally:
        seg.close()
