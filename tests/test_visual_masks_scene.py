"""The scene rule of stages.masks on ray-cast scenes: people are found without the exoskeleton.

A camera 1 m above a table looks down at 45 degrees; boxes stand in for people and objects. Depth
is ray-cast here (slab test against world-axis boxes), independently of the masks code.
"""

from __future__ import annotations

import numpy as np

from stages.masks import (
    HumanMasker,
    MaskConfig,
    SupportPlane,
    close_gaps,
    depth_edges,
    fit_support_plane,
    free_exo_ring,
    in_front_of_render,
)

H, W = 120, 160
K = np.array([[120.0, 0.0, 80.0], [0.0, 120.0, 60.0], [0.0, 0.0, 1.0]])
CAMERA_HEIGHT_M = 1.0
PITCH = np.deg2rad(45.0)
# camera axes in the world (x right, y forward, z up): x_cam = x, y_cam = image down, z_cam = view direction
R_WORLD_CAMERA = np.array([
    [1.0, 0.0, 0.0],
    [0.0, -np.sin(PITCH), np.cos(PITCH)],
    [0.0, -np.cos(PITCH), -np.sin(PITCH)],
])
UP_CAMERA = R_WORLD_CAMERA.T @ np.array([0.0, 0.0, 1.0])
CAMERA_WORLD = np.array([0.0, 0.0, CAMERA_HEIGHT_M])


def _rays_world() -> np.ndarray:
    """(H, W, 3) world directions of the pixels' rays, scaled so that a step of 1 is 1 m of camera z."""
    us, vs = np.meshgrid(np.arange(W), np.arange(H))
    r = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones((H, W))], axis=-1)
    return r @ R_WORLD_CAMERA.T


def _cast(boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """Depth (mm, uint16) of the table plane z = 0 and ``boxes`` (world min/max corners), and the id of the hit
    (0 = table, k = box k)."""
    d = _rays_world()
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(d[..., 2] < 0, -CAMERA_HEIGHT_M / d[..., 2], np.inf)
        hit = np.zeros((H, W), np.int32)
        for k, (lo, hi) in enumerate(boxes, start=1):
            t0 = (np.asarray(lo) - CAMERA_WORLD) / d
            t1 = (np.asarray(hi) - CAMERA_WORLD) / d
            t_near = np.nanmax(np.minimum(t0, t1), axis=-1)
            t_far = np.nanmin(np.maximum(t0, t1), axis=-1)
            ok = (t_near <= t_far) & (t_near > 0) & (t_near < t_best)
            t_best = np.where(ok, t_near, t_best)
            hit[ok] = k
    depth = np.where(np.isfinite(t_best), np.round(t_best * 1000.0), 0).astype(np.uint16)
    return depth, hit


# y (forward) of the table's image centre row: the ray through the principal point hits z = 0 at y = 1 m
OBJECT = ((-0.16, 0.94, 0.0), (0.0, 1.06, 0.08))  # a box resting on the table
HAND = ((0.15, 0.80, 0.14), (0.80, 0.88, 0.20))  # a forearm floating 14 cm above the table, out of the right edge
TORSO = ((-0.80, 0.55, 0.0), (-0.42, 0.75, 0.70))  # leaning on the table at the left edge, 70 cm tall
BORDER_OBJECT = ((-1.30, 1.20, 0.0), (-0.90, 1.30, 0.06))  # pushed to the left border, resting


def _masker(bg: np.ndarray, **cfg: object) -> HumanMasker:
    base_origin = CAMERA_WORLD * 0  # a robot base on the table, in front of the camera
    base_camera = R_WORLD_CAMERA.T @ (np.array([0.0, 1.0, 0.0]) + base_origin - CAMERA_WORLD)
    plane = fit_support_plane(bg, K, UP_CAMERA, base_camera[None])
    config = MaskConfig(exo_dilate_px=0, human_dilate_px=0, **cfg)
    return HumanMasker(bg, float(K[0, 0]), config, support=plane, K=K)


def _run(masker: HumanMasker, depth: np.ndarray):
    none = np.zeros((H, W), bool)
    return masker(np.zeros((H, W, 3), np.uint8), depth, none, none, np.zeros((H, W), np.float32))


def test_support_plane_is_the_table_not_the_wall() -> None:
    table, _ = _cast([])
    # a back wall 2.2 m ahead takes the upper part of the image
    wall, hit = _cast([((-5.0, 2.2, 0.0), (5.0, 2.3, 3.0))])
    assert (hit == 1).mean() > 0.1
    base_camera = R_WORLD_CAMERA.T @ (np.array([0.0, 1.0, 0.0]) - CAMERA_WORLD)
    plane = fit_support_plane(wall, K, UP_CAMERA, base_camera[None])
    assert plane.inlier_frac > 0.3
    assert np.degrees(np.arccos(plane.normal_camera @ UP_CAMERA)) < 1.0
    assert abs(plane.offset_m - CAMERA_HEIGHT_M) < 0.01  # the camera is 1 m above it
    # the height coefficients give back the world height of a box top pixel
    depth, hit = _cast([OBJECT])
    a = plane.height_coefficients(K, (H, W))
    top = hit == 1
    heights = depth[top] * 1e-3 * a[top] + plane.offset_m
    assert heights.max() < 0.08 + 0.01 and heights.max() > 0.06


def test_support_plane_falls_back_to_the_bases_without_background() -> None:
    base_camera = R_WORLD_CAMERA.T @ (np.array([0.0, 1.0, 0.0]) - CAMERA_WORLD)
    plane = fit_support_plane(np.zeros((H, W), np.uint16), K, UP_CAMERA, base_camera[None])
    assert plane.inlier_frac == 0.0
    assert abs(float(base_camera @ plane.normal_camera) + plane.offset_m) < 1e-9


def test_hand_without_exoskeleton_is_human_resting_object_is_kept() -> None:
    bg, _ = _cast([])
    depth, hit = _cast([OBJECT, HAND])
    hand, obj = hit == 2, hit == 1
    assert hand[:, -1].any() and hand.sum() > 300  # enters at the right border
    m = _run(_masker(bg), depth)
    assert m.human[hand].all()
    assert not m.human[obj].any()
    # the exoskeleton-seeded rule alone never sees it: the gap this rule closes
    old = _run(_masker(bg, scene_rule=False), depth)
    assert not old.human[hand].any()


def test_tall_surface_resting_on_the_table_is_human() -> None:
    bg, _ = _cast([])
    depth, hit = _cast([OBJECT, TORSO])
    torso = hit == 2
    assert torso.sum() > 300
    m = _run(_masker(bg), depth)
    # all of it but the contact band, where it is within 2 cm of the table behind (no depth cue there)
    behind_mm = bg.astype(np.int32) - depth
    assert (m.human | (behind_mm < 20))[torso].all()
    assert m.human[torso].mean() > 0.99
    assert not m.human[hit == 1].any()
    # with a height limit above it, the same surface would be an object (and reported as unsure)
    m = _run(_masker(bg, object_max_height_m=1.0, uncertain_height_frac=0.5), depth)
    assert not m.human[torso].any()
    assert m.uncertain[torso].mean() > 0.9


def test_object_at_the_border_is_kept_and_reported_unsure() -> None:
    bg, _ = _cast([])
    depth, hit = _cast([BORDER_OBJECT, OBJECT])
    border_obj = hit == 1
    assert border_obj[:, 0].any()
    m = _run(_masker(bg), depth)
    assert not m.human[border_obj].any()
    # touches the border, where a hand would look the same: reported (not its base, within the table's noise)
    assert m.uncertain[border_obj].mean() > 0.7
    assert not m.uncertain[hit != 1].any()
    assert not m.uncertain[hit == 2].any()  # the object in the middle is sure


def test_recently_human_surface_kept_is_reported() -> None:
    """A surface kept as an object where a person was a frame earlier is the likeliest miss."""
    bg, _ = _cast([])
    masker = _masker(bg)
    depth_hand, hit_hand = _cast([HAND])
    assert _run(masker, depth_hand).human[hit_hand == 1].all()
    # next frame: something resting on the table, half of it where the forearm was in the picture
    depth_obj, hit_obj = _cast([((0.15, 0.84, 0.0), (0.80, 0.92, 0.12))])
    m = _run(masker, depth_obj)
    overlap = (hit_obj == 1) & (hit_hand == 1)
    assert overlap.sum() > 0.4 * (hit_obj == 1).sum() and not m.human[overlap].any()
    assert m.uncertain[overlap].any()
    # the same surface with no person there a moment before is sure
    fresh = _run(_masker(bg), depth_obj)
    assert not fresh.human[hit_obj == 1].any() and not fresh.uncertain.any()


def test_depth_edges_mark_both_sides_of_a_jump_only() -> None:
    d = np.full((5, 6), 1000, np.uint16)
    d[:, 3:] = 700  # a 300 mm step between columns 2 and 3
    d[0, 0] = 0  # invalid pixels are no edge
    e = depth_edges(d, 10.0, 0.02)
    assert e[:, 2].all() and e[:, 3].all()
    assert not e[:, [0, 1, 4, 5]].any()
    smooth = np.tile(np.arange(1000, 1060, 10, dtype=np.uint16), (5, 1))  # 10 mm a pixel: one surface
    assert not depth_edges(smooth, 10.0, 0.02).any()


def test_support_plane_dict_is_plain() -> None:
    plane = SupportPlane(np.array([0.0, -0.7071, -0.7071]), 1.0, 0.5)
    assert plane.to_dict() == {"normal_camera": [0.0, -0.7071, -0.7071], "offset_m": 1.0, "inlier_frac": 0.5}


def test_depth_edges_equal_a_plain_numpy_reference() -> None:
    rng = np.random.default_rng(0)
    depth = (1500 + rng.normal(0, 25, (40, 50))).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.1] = 0
    depth[10:20, 10:30] -= 300
    d = depth.astype(np.int64)
    tol = np.round(10.0 + 0.02 * d)
    ref = np.zeros(d.shape, bool)
    for a, b, ta, tb, ea, eb in ((d[:, 1:], d[:, :-1], tol[:, 1:], tol[:, :-1], ref[:, 1:], ref[:, :-1]),
                                 (d[1:], d[:-1], tol[1:], tol[:-1], ref[1:], ref[:-1])):
        jump = (np.abs(a - b) > np.minimum(ta, tb)) & (np.minimum(a, b) > 0)
        ea |= jump
        eb |= jump
    assert ref.sum() > 100
    assert (depth_edges(depth, 10.0, 0.02) == ref).all()


def _plate_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A flat scene at 1 m with a toy at 950 mm that is part of the episode's background (it lay still),
    and a frame where a floating hand (700 mm) ends right beside the toy, its skin colour one row wider
    than its depth (depth edges lag colour edges). Returns (background, still rgb, hand depth, hand rgb,
    toy mask)."""
    h, w = 60, 80
    bg = np.full((h, w), 1000, np.uint16)
    toy = np.zeros((h, w), bool)
    toy[20:40, 30:46] = True
    bg[toy] = 950
    still_rgb = np.full((h, w, 3), 100, np.uint8)
    still_rgb[toy] = (40, 60, 200)
    depth = bg.copy()
    depth[25:36, 46:] = 700  # the hand, out of the right border, touching the toy's right side
    rgb = still_rgb.copy()
    rgb[24:36, 46:] = (200, 160, 140)  # row 24: skin colour at the background's depth
    return bg, still_rgb, depth, rgb, toy


def _plate_run(plate_tol: int) -> np.ndarray:
    bg, still_rgb, depth, rgb, _ = _plate_scene()
    h, w = bg.shape
    masker = HumanMasker(bg, 100.0, MaskConfig(exo_dilate_px=0, human_dilate_px=2, plate_tol=plate_tol))
    none = np.zeros((h, w), bool)
    for _ in range(4):  # the scene lies still: the plate learns it
        masker(still_rgb, bg, none, none, np.zeros((h, w), np.float32))
    return masker(rgb, depth, none, none, np.zeros((h, w), np.float32)).human


def test_dilation_spares_what_looks_as_the_still_scene_did() -> None:
    _, _, _, _, toy = _plate_scene()
    human = _plate_run(plate_tol=24)
    assert human[25:36, 46:].all()  # the hand
    assert human[24, 48:].all()  # its colour halo above the depth edge is still the person
    assert not (human & toy).any()  # the toy beside it keeps every pixel
    assert not human[23, 50:].any()  # the table the dilation reaches above the halo looks as before
    # without the plate the dilation takes the toy's two columns beside the hand (the test can fail)
    plain = _plate_run(plate_tol=0)
    assert plain[25:36, 44:46].all() and plain[23, 50:].all()


def test_exo_ring_pixels_continuing_an_object_are_freed() -> None:
    """A toy touching a finger at the finger's depth: the ring over the toy (its colour, its depth, or a hole)
    is the toy's; ring pixels of the finger's colour, or of another surface, stay exoskeleton."""
    h, w = 9, 30
    depth = np.full((h, w), 1500, np.uint16)
    rgb = np.full((h, w, 3), 100, np.uint8)
    silhouette = np.zeros((h, w), bool)
    silhouette[:, 12:20] = True  # the rendered finger
    depth[:, 12:20] = 800
    rgb[:, 12:20] = (30, 30, 30)
    depth[:, 0:12] = 805  # the toy, touching the finger, at its depth
    rgb[:, 0:12] = (40, 60, 200)
    depth[4, 11] = 0  # a stereo shadow on the toy beside the finger
    rgb[2, 11] = (30, 30, 30)  # the finger's true outline one pixel wider than the render
    objects = np.zeros((h, w), bool)
    objects[:, 0:9] = True  # the kept surface stops at the ring
    ring = np.zeros((h, w), bool)
    ring[:, 9:12] = True
    ring[:, 20:23] = True  # beyond the finger: the table, 700 mm behind
    freed = free_exo_ring(ring, objects, silhouette, depth, rgb, 3, 10.0, 0.02)
    expect = np.zeros((h, w), bool)
    expect[:, 9:12] = True
    expect[2, 11] = False  # finger-coloured: stays exoskeleton
    assert np.array_equal(freed, expect)
    assert not free_exo_ring(ring, np.zeros((h, w), bool), silhouette, depth, rgb, 3, 10.0, 0.02).any()


def test_held_toy_in_front_of_the_rendered_finger_is_freed() -> None:
    """Inside the rendered silhouette, a toy 30 mm nearer than the finger (less than the foreground tolerance)
    continuing the kept toy and looking like it is the toy's; the finger's own pixels stay exoskeleton."""
    h, w = 9, 30
    depth = np.full((h, w), 1500, np.uint16)
    rgb = np.full((h, w, 3), 100, np.uint8)
    silhouette = np.zeros((h, w), bool)
    silhouette[:, 8:20] = True  # the render covers the toy's right part (calibration error)
    render_m = np.where(silhouette, 1.330, 0.0).astype(np.float32)
    depth[:, 12:20] = 1332  # the finger itself
    rgb[:, 12:20] = (30, 30, 30)
    depth[:, 0:12] = 1300  # the toy, 30 mm in front of the finger's render
    rgb[:, 0:12] = (200, 180, 40)
    front = in_front_of_render(silhouette, render_m, depth, 10.0)  # 10 * 1.33^2 = 17.7 mm
    assert front[:, 8:12].all() and not front[:, 12:].any() and not front[:, :8].any()
    objects = np.zeros((h, w), bool)
    objects[:, 0:8] = True
    freed = free_exo_ring(front, objects, silhouette & ~front, depth, rgb, 7, 10.0, 0.02)
    assert np.array_equal(freed, front)


def test_close_gaps_fills_seams_not_wide_openings() -> None:
    mask = np.zeros((12, 12), bool)
    mask[2:10, 2:5] = True
    mask[2:10, 6:9] = True  # a one-pixel seam at column 5 between two parts
    mask[4, 3] = False  # a pinhole
    added = close_gaps(mask)
    assert added[2:10, 5].all() and added[4, 3]
    wide = np.zeros((12, 12), bool)
    wide[2:10, 1:4] = True
    wide[2:10, 7:10] = True  # three pixels apart: an opening, not a seam
    assert not close_gaps(wide)[3:9, 4:7].any()
    two = np.zeros((12, 12), bool)
    two[2:10, 1:4] = True
    two[2:10, 6:9] = True  # two pixels apart: the widest seam it fills
    assert close_gaps(two)[3:9, 4:6].all()


def test_closer_in_colour_equals_a_per_pixel_reference() -> None:
    """Each pixel's window means by brute force (pixels kept away from the image border, whose handling
    the box filter defines); far-apart groups are handled in their own boxes and must agree too."""
    from stages.masks import _closer_in_colour

    rng = np.random.default_rng(3)
    h, w, win = 80, 160, 7
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    a = rng.random((h, w)) < 0.4
    b = ~a & (rng.random((h, w)) < 0.6)
    pixels = np.zeros((h, w), bool)
    pixels[10:14, 10:15] = True
    pixels[60:63, 140:146] = True  # far from the first group: a second box
    pixels[12, 80] = True
    got = _closer_in_colour(rgb, pixels, a, b, win)
    r = win // 2
    img = rgb.astype(np.float64)
    expect = np.zeros((h, w), bool)
    for y, x in zip(*np.nonzero(pixels), strict=True):
        patch = img[y - r:y + r + 1, x - r:x + r + 1]
        ma = patch[a[y - r:y + r + 1, x - r:x + r + 1]].mean(axis=0)
        mb = patch[b[y - r:y + r + 1, x - r:x + r + 1]].mean(axis=0)
        expect[y, x] = np.sum((img[y, x] - ma) ** 2) < np.sum((img[y, x] - mb) ** 2)
    assert np.array_equal(got, expect)
    assert 0 < expect.sum() < pixels.sum()  # both outcomes occur: the test can fail either way


def test_close_gaps_fills_small_enclosed_holes_only() -> None:
    mask = np.zeros((40, 60), bool)
    mask[5:35, 5:55] = True
    mask[10:16, 10:16] = False  # 36 px of missing depth inside a sleeve: filled
    mask[10:22, 30:42] = False  # 144 px: an opening the person encloses (a held toy's window): left
    added = close_gaps(mask, max_hole_px=64)
    assert added[10:16, 10:16].all()
    assert not added[11:21, 31:41].any()
    assert not close_gaps(mask)[11:15, 11:15].any()  # without the option only seams close


def _close_gaps_by_statistics(mask: np.ndarray, max_hole_px: int) -> np.ndarray:
    """close_gaps as first written: every component of the closed mask's complement labelled with its
    statistics, the small ones not touching the (padded) box border filled."""
    import cv2

    from stages.masks import bbox

    out = np.zeros(mask.shape, bool)
    box = bbox(mask, 2)
    if box is None:
        return out
    m = np.ascontiguousarray(mask[box]).astype(np.uint8)
    closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                              borderValue=0)
    if max_hole_px <= 0:
        out[box] = closed > m
        return out
    _, labels, stats, _ = cv2.connectedComponentsWithStats(1 - closed, connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] <= max_hole_px
    small &= (stats[:, cv2.CC_STAT_LEFT] > 0) & (stats[:, cv2.CC_STAT_TOP] > 0)
    small &= stats[:, cv2.CC_STAT_LEFT] + stats[:, cv2.CC_STAT_WIDTH] < m.shape[1]
    small &= stats[:, cv2.CC_STAT_TOP] + stats[:, cv2.CC_STAT_HEIGHT] < m.shape[0]
    small[0] = False
    out[box] = (closed | small[labels].astype(np.uint8)) > m
    return out


def test_close_gaps_equals_labelling_every_component() -> None:
    """The flood fill from the border and the holes' own labelling give what labelling every component
    of the complement does: random masks, some touching the image border (the box is cut there)."""
    rng = np.random.default_rng(5)
    for k in range(40):
        h, w = 50, 70
        mask = rng.random((h, w)) < 0.25 + 0.6 * (k % 4) / 3
        mask[: rng.integers(0, 10)] = False
        if k % 3 == 0:
            mask[:, : rng.integers(1, 12)] = True  # touches the image border
        for hole_px in (0, 4, 64):
            assert np.array_equal(close_gaps(mask, hole_px), _close_gaps_by_statistics(mask, hole_px))
    assert not close_gaps(np.zeros((8, 8), bool), 64).any()


def test_enclosed_marks_what_the_border_cannot_reach() -> None:
    from stages.masks import enclosed

    outside = np.ones((9, 9), np.uint8)
    outside[2:7, 2:7] = 0  # a ring ...
    outside[4, 4] = 1  # ... around one pixel
    outside[0, 3] = 0  # a mark on the border: the pixels beside it are still reached
    got = enclosed(outside)
    expect = np.zeros((9, 9), bool)
    expect[4, 4] = True
    assert np.array_equal(got, expect)
    diagonal = np.ones((5, 5), np.uint8)
    diagonal[1, 2] = diagonal[2, 1] = diagonal[2, 3] = diagonal[3, 2] = 0
    assert enclosed(diagonal)[2, 2]  # 4-connectivity: corners do not leak


def test_surface_neighbours_equal_same_surface_neighbours() -> None:
    """The neighbours found once answer as same_surface_neighbours does, region after region."""
    from stages.masks import SurfaceNeighbours, same_surface_neighbours

    rng = np.random.default_rng(6)
    depth = rng.integers(900, 1100, (40, 60)).astype(np.uint16)
    depth[rng.random((40, 60)) < 0.1] = 0
    depth[:, 30:] += 200  # a depth edge
    pixels = rng.random((40, 60)) < 0.3
    pixels[0, :] = pixels[:, -1] = True  # the image border: neighbours outside are none
    nb = SurfaceNeighbours(pixels, depth, 10.0, 0.02)
    for _ in range(5):
        region = rng.random((40, 60)) < 0.4
        got = np.zeros((40, 60), bool)
        got.ravel()[nb.idx[nb.touching(region)]] = True
        assert np.array_equal(got, same_surface_neighbours(region, pixels, depth, 10.0, 0.02))
    assert got.any()
