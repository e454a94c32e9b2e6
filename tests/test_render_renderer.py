"""Renderer geometry checked against hand projections, analytic depths and brute-force ray casts."""

from __future__ import annotations

import math

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from render.bench import BENCH_Q_RAD, BENCH_T_CAMERA_BASE, bench_render, urdf_link_poses
from render.renderer import Renderer, RenderResult, composite, part_poses_from_links
from render.urdf_visuals import load_visuals
from schemas.calibration import CameraIntrinsics

W, H = 320, 180
FX, FY, CX, CY = 250.0, 260.0, 157.3, 91.6  # deliberately non-square pixels and off-centre principal point
K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])


def intrinsics(D: np.ndarray | None = None) -> CameraIntrinsics:
    return CameraIntrinsics(width=W, height=H, K=K, D=np.zeros(5) if D is None else D)


def pose(R: np.ndarray | None = None, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def quad(x0: float, x1: float, y0: float, y1: float) -> tuple[np.ndarray, np.ndarray]:
    """Rectangle in the z=0 plane of its own frame."""
    v = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def pixel_rays_camera(D: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) ray directions with z = 1 through pixel centres (OpenCV: integer coordinates)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    if D is not None:
        xy = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, D).reshape(H, W, 2)
        return np.concatenate([xy, np.ones((H, W, 1))], axis=-1)
    return np.stack([(u - CX) / FX, (v - CY) / FY, np.ones((H, W))], axis=-1)


def brute_force(meshes_camera: list[tuple[np.ndarray, np.ndarray]],
                D: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reference: every pixel cast against all meshes (already in camera frame) in one Open3D scene.

    Returns z-depth (0 = miss) and the index of the mesh hit (-1 = miss).
    """
    scene = o3d.t.geometry.RaycastingScene()
    for v, t in meshes_camera:
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))
    d = pixel_rays_camera(D).reshape(-1, 3)
    d_unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.concatenate([np.zeros_like(d_unit), d_unit], axis=1).astype(np.float32)
    out = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = out["t_hit"].numpy()
    hit = np.isfinite(t_hit)
    z = np.where(hit, t_hit * d_unit[:, 2], 0.0)  # ray length -> z
    gid = np.where(hit, out["geometry_ids"].numpy().astype(np.int64), -1)
    return z.reshape(H, W), gid.reshape(H, W)


def transform(v: np.ndarray, T: np.ndarray) -> np.ndarray:
    return v @ T[:3, :3].T + T[:3, 3]


# ------------------------------------------------------------------------------------ projection


def test_quad_corner_vertices_land_on_their_pinhole_pixels() -> None:
    # Corners at sub-pixel positions: the lit pixels are exactly those whose centres lie inside.
    z = 1.3
    u0, u1, v0, v1 = 100.3, 180.6, 40.2, 120.7  # pixel coordinates of the corners, projected by hand
    x0, x1 = (u0 - CX) * z / FX, (u1 - CX) * z / FX
    y0, y1 = (v0 - CY) * z / FY, (v1 - CY) * z / FY
    r = Renderer(intrinsics())
    pid = r.add_part("quad", *quad(x0, x1, y0, y1), (1.0, 0.5, 0.0))
    res = r.render({pid: pose(t=(0.0, 0.0, z))})
    rows, cols = np.nonzero(res.mask)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (101, 180, 41, 120)
    assert res.mask.sum() == (180 - 101 + 1) * (120 - 41 + 1)


def test_vertex_of_moved_part_projects_with_K() -> None:
    # A pyramid whose apex points at the camera: the nearest pixel is the apex's pinhole projection.
    apex_part = np.array([0.0, 0.0, -0.05])
    base = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])
    v = np.vstack([base, apex_part])
    t = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    T = pose(rot("y", 0.2) @ rot("x", -0.15), (0.07, -0.04, 0.9))
    r = Renderer(intrinsics())
    pid = r.add_part("pyramid", v, t, (0.2, 0.8, 0.2))
    res = r.render({pid: T})
    apex = transform(apex_part[None], T)[0]
    u, w = FX * apex[0] / apex[2] + CX, FY * apex[1] / apex[2] + CY
    depth = np.where(res.mask, res.depth_m, np.inf)
    row, col = np.unravel_index(np.argmin(depth), depth.shape)
    assert abs(col - u) <= 1.0 and abs(row - w) <= 1.0
    assert depth[row, col] == pytest.approx(apex[2], abs=2e-3)


def test_distorted_camera_matches_cv2_project_points() -> None:
    D = np.array([-0.3, 0.1, 0.001, -0.002, 0.0])
    centre = np.array([0.45, -0.25, 1.0])  # off-axis, where distortion moves pixels visibly
    r = Renderer(intrinsics(D))
    pid = r.add_part("dot", *quad(-0.006, 0.006, -0.006, 0.006), (1, 1, 1))
    res = r.render({pid: pose(t=tuple(centre))})
    rows, cols = np.nonzero(res.mask)
    expected, _ = cv2.projectPoints(centre[None], np.zeros(3), np.zeros(3), K, D)
    eu, ev = expected.reshape(2)
    pinhole_u = FX * centre[0] / centre[2] + CX
    assert abs(pinhole_u - eu) > 3.0  # the check below would not tell distortion apart otherwise
    assert cols.mean() == pytest.approx(eu, abs=0.5) and rows.mean() == pytest.approx(ev, abs=0.5)


# ------------------------------------------------------------------------------------ depth


def test_fronto_parallel_plane_depth_is_z_not_ray_length() -> None:
    r = Renderer(intrinsics())
    pid = r.add_part("wall", *quad(-5, 5, -5, 5), (0.5, 0.5, 0.5))
    res = r.render({pid: pose(t=(0, 0, 2.0))})
    assert res.mask.all()
    np.testing.assert_allclose(res.depth_m, 2.0, atol=1e-5)  # corners too, where the ray is ~25% longer
    np.testing.assert_allclose(res.normal_camera.reshape(-1, 3), [[0, 0, -1]] * (W * H), atol=1e-5)


def test_tilted_plane_depth_matches_ray_plane_intersection() -> None:
    R = rot("y", 0.5) @ rot("x", -0.3)
    p0 = np.array([0.1, 0.05, 1.5])
    r = Renderer(intrinsics())
    pid = r.add_part("tilted", *quad(-3, 3, -3, 3), (0.5, 0.5, 0.5))
    res = r.render({pid: pose(R, tuple(p0))})
    n = R[:, 2]  # plane normal (the quad's z axis) in camera frame
    d = pixel_rays_camera()
    z_expected = (n @ p0) / (d @ n)  # ray p = z d with d_z = 1 meets n.(p - p0) = 0
    assert res.mask.all()
    np.testing.assert_allclose(res.depth_m, z_expected, rtol=2e-5)
    facing = n if n[2] < 0 else -n
    np.testing.assert_allclose(res.normal_camera[H // 2, W // 2], facing, atol=1e-5)


def _slab_depth(lo: np.ndarray, hi: np.ndarray, T_camera_box: np.ndarray) -> np.ndarray:
    """Analytic z-depth of an oriented box (slab method in the box frame), 0 where missed."""
    T_box_camera = np.linalg.inv(T_camera_box)
    d = pixel_rays_camera().reshape(-1, 3) @ T_box_camera[:3, :3].T
    o = T_box_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    t_near = np.minimum(t1, t2).max(axis=1)
    t_far = np.maximum(t1, t2).min(axis=1)
    hit = (t_near <= t_far) & (t_far > 0)
    return np.where(hit, t_near, 0.0).reshape(H, W)  # parametric t along d (d_z = 1 in camera) = z


def test_box_depth_matches_slab_intersection() -> None:
    size = np.array([0.3, 0.2, 0.25])
    box = trimesh.creation.box(extents=size)
    T = pose(rot("y", 0.7) @ rot("x", 0.4), (-0.1, 0.05, 1.2))
    r = Renderer(intrinsics())
    pid = r.add_part("box", box.vertices, box.faces, (0.9, 0.1, 0.1))
    res = r.render({pid: T})
    ref = _slab_depth(-size / 2, size / 2, T)
    both = res.mask & (ref > 0)
    assert np.count_nonzero(res.mask != (ref > 0)) <= 2  # at most a grazing edge pixel or two
    assert both.sum() > 2000
    np.testing.assert_allclose(res.depth_m[both], ref[both], atol=1e-5)


# ------------------------------------------------------------------------------------ ids, moving


def test_part_ids_occlusion_and_hidden_parts() -> None:
    r = Renderer(intrinsics(), first_part_id=10)
    near = r.add_part("near", *quad(-0.1, 0.1, -0.1, 0.1), (1, 0, 0))
    far = r.add_part("far", *quad(-0.3, 0.3, -0.3, 0.3), (0, 0, 1))
    assert (near, far) == (10, 11) and r.part_names == {10: "near", 11: "far"}
    res = r.render({near: pose(t=(0, 0, 1.0)), far: pose(t=(0, 0, 1.5))})
    c = (int(round(CY)), int(round(CX)))
    assert res.part_id[c] == near and res.depth_m[c] == pytest.approx(1.0, abs=1e-6)
    ring = (int(round(CY)), int(round(CX + FX * 0.25 / 1.5)))  # beyond the near quad, inside the far one
    assert res.part_id[ring] == far and res.depth_m[ring] == pytest.approx(1.5, abs=1e-6)
    assert res.part_id[0, 0] == -1 and res.depth_m[0, 0] == 0 and not res.rgb[0, 0].any()
    assert np.array_equal(res.mask, res.part_id >= 0) and np.array_equal(res.mask, res.depth_m > 0)
    only_far = r.render({far: pose(t=(0, 0, 1.5))})  # "near" not listed: hidden
    assert only_far.part_id[c] == far
    assert not r.render({}).mask.any()
    with pytest.raises(KeyError):
        r.render({3: pose()})


def test_moving_a_part_equals_rebuilding_it_at_the_new_pose(shared_robots) -> None:
    mesh = trimesh.load(shared_robots / "rizon4" / "meshes" / "visual" / "link2.obj", force="mesh")
    T = pose(rot("z", 0.9) @ rot("x", 2.1), (0.05, -0.02, 0.6))
    moved = Renderer(intrinsics())
    a = moved.add_part("link2", mesh.vertices, mesh.faces, (0.7, 0.7, 0.7))
    rebuilt = Renderer(intrinsics())
    b = rebuilt.add_part("link2", transform(mesh.vertices, T), mesh.faces, (0.7, 0.7, 0.7))
    ra, rb = moved.render({a: T}), rebuilt.render({b: np.eye(4)})
    assert ra.mask.sum() > 3000
    assert np.count_nonzero(ra.mask != rb.mask) <= 3  # float32 rounding may flip a grazing edge pixel
    both = ra.mask & rb.mask
    np.testing.assert_allclose(ra.depth_m[both], rb.depth_m[both], atol=2e-5)
    dot = np.einsum("ij,ij->i", ra.normal_camera[both], rb.normal_camera[both])
    assert np.quantile(dot, 0.99) > 0.999
    assert np.abs(ra.rgb[both].astype(int) - rb.rgb[both]).max() <= 3


@pytest.mark.parametrize("case", ["general", "crosses_near_plane", "camera_inside_hull", "distorted_cut_by_border"])
def test_culling_loses_no_pixel_against_brute_force(shared_robots, case: str) -> None:
    mesh = trimesh.load(shared_robots / "rizon4" / "meshes" / "visual" / "link6.obj", force="mesh")
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    D = None
    if case == "distorted_cut_by_border":
        D = np.array([-0.25, 0.08, 0.001, 0.001, 0.0])
        T = pose(rot("y", 0.6) @ rot("x", -0.5), (0.3, -0.12, 0.4))  # runs off the right edge of the image
    elif case == "general":
        T = pose(rot("y", -1.1) @ rot("z", 0.4), (0.1, 0.05, 0.45))
    elif case == "crosses_near_plane":
        # A 2 m bar starting 45 cm behind the camera plane and running off to the vanishing point.
        bar = trimesh.creation.box(extents=(0.05, 0.05, 2.0))
        v, t, T = np.asarray(bar.vertices), np.asarray(bar.faces), pose(rot("y", 0.3) @ rot("x", 0.2), (0.3, 0.1, 0.5))
    else:
        # A "room" (open box, inside faces) around the camera: every direction may see it.
        room = trimesh.creation.box(extents=(4, 3, 5))
        v, t, T = np.asarray(room.vertices), np.asarray(room.faces), pose(rot("y", 0.3), (0.2, -0.1, 0.5))
    r = Renderer(intrinsics(D))
    pid = r.add_part("p", v, t, (0.5, 0.5, 0.5))
    res = r.render({pid: T})
    z_ref, _ = brute_force([(transform(v, T), t)], D)
    assert (z_ref > 0).sum() > 1000 and ((z_ref == 0).any() or case == "camera_inside_hull")
    assert np.count_nonzero(res.mask != (z_ref > 0)) <= 3
    both = res.mask & (z_ref > 0)
    np.testing.assert_allclose(res.depth_m[both], z_ref[both], rtol=1e-4, atol=1e-5)


def test_real_robot_render_matches_brute_force_and_is_fast_enough(shared_robots, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("AIREXO_MESH_CACHE", str(tmp_path))  # bench_render uses the default cache
    urdf = shared_robots / "rizon4" / "rizon4.urdf"
    r = Renderer(intrinsics(), first_part_id=5)
    link_parts = r.add_urdf(urdf, cache_dir=tmp_path)
    assert sorted(link_parts) == ["base_link", *[f"link{i}" for i in range(1, 8)]]
    T_camera_base = BENCH_T_CAMERA_BASE
    link_poses = urdf_link_poses(urdf, BENCH_Q_RAD)
    poses = part_poses_from_links(link_parts, T_camera_base, link_poses)
    res = r.render(poses)
    meshes = [(transform(vis.vertices_link, T_camera_base @ link_poses[vis.link]), vis.triangles)
              for vis in load_visuals(urdf, cache_dir=tmp_path)]
    z_ref, gid = brute_force(meshes)
    assert res.mask.sum() > 0.05 * W * H
    assert np.count_nonzero(res.mask != (z_ref > 0)) <= 10
    both = res.mask & (z_ref > 0)
    np.testing.assert_allclose(res.depth_m[both], z_ref[both], atol=2e-5)
    # Ids: the brute force's geometry index is the visual's order, the renderer's ids start at 5.
    same = res.part_id[both] == gid[both] + 5
    assert same.mean() > 0.999  # ties at link junctions may go either way
    assert (res.rgb[res.mask] > 0).any(axis=1).all() and not res.rgb[~res.mask].any()
    assert 0 < bench_render(urdf, n_frames=3, width=W, height=H) < 1000


# ------------------------------------------------------------------------------------ shading


def test_shading_of_a_plane_facing_a_light_at_the_camera() -> None:
    color = np.array([0.6, 0.3, 0.1])
    r = Renderer(intrinsics(), light_position_camera=(0, 0, 0), ambient=0.2, diffuse=0.6, specular=0.15,
                 shininess=8)
    pid = r.add_part("wall", *quad(-2, 2, -2, 2), color)
    res = r.render({pid: pose(t=(0, 0, 1.0))})
    # The pixel on the optical axis: n, to-light and to-eye all equal (0, 0, -1) -> full diffuse+specular.
    u, v = int(round(CX)), int(round(CY))
    x = (u - CX) / FX
    y = (v - CY) / FY
    cos = 1.0 / math.sqrt(x * x + y * y + 1.0)
    expected = color * (0.2 + 0.6 * cos) + 0.15 * cos**8
    np.testing.assert_allclose(res.rgb[v, u], np.round(expected * 255), atol=1)
    assert res.rgb[0, 0].sum() < res.rgb[v, u].sum()  # corners get light at a slant
    no_shade = r.render({pid: pose(t=(0, 0, 1.0))}, shade=False)
    assert np.array_equal(no_shade.depth_m, res.depth_m) and not no_shade.rgb.any()


def test_per_triangle_colors_and_uint8_colors() -> None:
    v, t = quad(-1, 1, -1, 1)
    r = Renderer(intrinsics(), ambient=1.0, diffuse=0.0, specular=0.0)
    a = r.add_part("two-tone", v, t, np.array([[1.0, 0, 0], [0, 0, 1.0]]))
    b = r.add_part("bytes", v, t, np.array([0, 255, 0], dtype=np.uint8))
    res = r.render({a: pose(t=(0, 0, 1))})
    assert {tuple(c) for c in res.rgb.reshape(-1, 3)} == {(255, 0, 0), (0, 0, 255)}
    res = r.render({b: pose(t=(0, 0, 1))})
    assert (res.rgb.reshape(-1, 3) == [0, 255, 0]).all()
    with pytest.raises(ValueError):
        r.add_part("bad", v, t, np.ones((5, 3)))


# ------------------------------------------------------------------------------------ helpers


def test_renderer_pickles_for_process_pools() -> None:
    import pickle

    r = Renderer(intrinsics(), first_part_id=3)
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    pid = r.add_part("box", box.vertices, box.faces, (0.2, 0.4, 0.6))
    T = pose(rot("x", 0.3), (0.0, 0.0, 1.0))
    a = r.render({pid: T})
    b = pickle.loads(pickle.dumps(r)).render({pid: T})
    assert np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.part_id, b.part_id)
    assert np.array_equal(a.rgb, b.rgb)


def test_part_poses_from_links_composes_base_and_link_poses() -> None:
    T_camera_base = pose(rot("x", 0.3), (0.1, 0.2, 0.3))
    T_base_a = pose(rot("z", 0.5), (1, 0, 0))
    stacked = np.stack([np.eye(4), T_base_a])
    out = part_poses_from_links({"a": [3, 4], "b": [7]}, T_camera_base, {"a": T_base_a, "b": np.eye(4)})
    assert sorted(out) == [3, 4, 7]
    np.testing.assert_allclose(out[3], T_camera_base @ T_base_a)
    np.testing.assert_allclose(out[7], T_camera_base)
    out = part_poses_from_links({"a": [0]}, T_camera_base, {"a": stacked}, frame=1)
    np.testing.assert_allclose(out[0], T_camera_base @ T_base_a)
    with pytest.raises(KeyError):
        part_poses_from_links({"a": [0], "c": [1]}, T_camera_base, {"a": T_base_a})
    assert list(part_poses_from_links({"a": [0], "c": [1]}, T_camera_base, {"a": T_base_a}, strict=False)) == [0]
    with pytest.raises(ValueError):
        part_poses_from_links({"a": [0]}, T_camera_base, {"a": stacked})


def test_composite_takes_the_nearest_surface_per_pixel() -> None:
    scene = Renderer(intrinsics(), first_part_id=0)
    robot = Renderer(intrinsics(), first_part_id=100)
    wall = scene.add_part("wall", *quad(-5, 5, -5, 5), (0.5, 0.5, 0.5))
    arm = robot.add_part("arm", *quad(-0.1, 0.1, -0.1, 0.1), (1, 0, 0))
    behind = robot.add_part("behind", *quad(-5, 5, 0.3, 5), (0, 1, 0))  # farther than the wall: hidden
    rs = scene.render({wall: pose(t=(0, 0, 2.0))})
    rr = robot.render({arm: pose(t=(0, 0, 1.0)), behind: pose(t=(0, 0, 3.0))})
    out = composite([rs, rr])
    assert isinstance(out, RenderResult)
    c = (int(round(CY)), int(round(CX)))
    assert out.part_id[c] == arm and out.depth_m[c] == pytest.approx(1.0)
    assert np.array_equal(out.rgb[c], rr.rgb[c]) and np.array_equal(out.normal_camera[c], rr.normal_camera[c])
    assert out.mask.all() and not np.isin(out.part_id, [behind]).any()
    assert np.count_nonzero(out.part_id == wall) == np.count_nonzero(rs.mask) - np.count_nonzero(rr.part_id == arm)
    with pytest.raises(ValueError):
        composite([])
