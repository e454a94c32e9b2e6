"""CPU ray-casting renderer for rigid, posed parts (robot links, exoskeleton, scene objects).

Design (why it is fast enough for two model renders per frame at 640x360 on 2 cores):

* Each part lives in its own Open3D ``RaycastingScene`` (Embree BVH) built once, in the part's own
  frame. A frame never rebuilds geometry: the camera rays are moved into the part's frame instead
  (``o_part = R^T (0 - t)``, ``d_part = R^T d_camera`` for ``T_camera_part = [R | t]``).
* Rays are cast only where the part can be: the part's 3-D convex hull is projected each frame and
  filled as a polygon (grown by a pixel so the test is conservative); pixels already covered by a
  nearer surface than the part's nearest point are skipped, and parts are visited near to far.
* Camera ray directions are stored with unit z (``K^-1 [u, v, 1]``, lens distortion undone once at
  construction), so Embree's parametric hit distance *is* the z-depth, in every part's frame alike.
* Shading is done once per visible pixel at the end (not per part hit).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from render.urdf_visuals import DEFAULT_MAX_TRIANGLES, load_visuals
from schemas.calibration import CameraIntrinsics

NEAR_M = 0.01
"""Near clipping distance (z, metres): surfaces closer than this to the camera plane are not drawn
reliably (their hull is clipped here)."""

DEFAULT_LIGHT_POSITION_CAMERA = (0.0, -0.1, 0.0)
"""Point light 10 cm above the lens (camera frame, y down), like a ring/flash light near the camera."""


@dataclass(frozen=True)
class RenderResult:
    """One rendered view. ``depth_m`` is z in the camera frame (0 where nothing was hit)."""

    depth_m: np.ndarray  # (H, W) float32, z (not ray length), 0 = no hit
    part_id: np.ndarray  # (H, W) int32, -1 = no hit
    normal_camera: np.ndarray  # (H, W, 3) float32 unit normals facing the camera, 0 = no hit
    rgb: np.ndarray  # (H, W, 3) uint8 shaded colour, black background

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels where some part was hit."""
        return self.part_id >= 0


@dataclass
class _Part:
    name: str
    vertices: np.ndarray  # (V, 3) float32, part frame (kept to rebuild the scene after unpickling)
    triangles: np.ndarray  # (T, 3) uint32
    scene: o3d.t.geometry.RaycastingScene
    hull_points: np.ndarray  # (P, 3) float64, part frame: convex hull vertices (culling)
    hull_edges: np.ndarray  # (E, 2) int: hull edges (clipping against the near plane)
    hull_planes: np.ndarray  # (F, 4): outward n, d with n.x + d <= 0 inside (camera-inside test)
    face_normals: np.ndarray  # (T, 3) float32 unit, part frame
    corner_normals: np.ndarray | None  # (T, 3, 3) float32 smooth normals per triangle corner
    color: np.ndarray  # (3,) or (T, 3) float32 in [0, 1]


@dataclass(frozen=True)
class _PackedHulls:
    """Every part's convex hull in flat arrays (part k's rows are ``start[k]:start[k + 1]``), so
    that a frame culls all parts with a few whole-array operations."""

    points: np.ndarray  # (P, 3) float64, each in its part's frame
    point_start: np.ndarray  # (n_parts + 1,) int64
    planes: np.ndarray  # (F, 4) outward n, d
    plane_start: np.ndarray  # (n_parts + 1,) int64

    @classmethod
    def of(cls, parts: Sequence[_Part]) -> _PackedHulls:
        def starts(sizes: list[int]) -> np.ndarray:
            return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

        return cls(points=np.concatenate([p.hull_points for p in parts]),
                   point_start=starts([len(p.hull_points) for p in parts]),
                   planes=np.concatenate([p.hull_planes for p in parts]),
                   plane_start=starts([len(p.hull_planes) for p in parts]))


def _as_color(color_rgb: Sequence[float] | np.ndarray, n_triangles: int) -> np.ndarray:
    """(3,) or (T, 3) float32 in [0, 1]; integer arrays are read as 0..255."""
    c = np.asarray(color_rgb)
    scale = 255.0 if np.issubdtype(c.dtype, np.integer) else 1.0
    c = np.clip(c.astype(np.float64) / scale, 0.0, 1.0).astype(np.float32)
    if c.shape not in ((3,), (n_triangles, 3)):
        raise ValueError(f"color_rgb must have shape (3,) or ({n_triangles}, 3), got {c.shape}")
    return c


def _corner_normals(vertices: np.ndarray, triangles: np.ndarray, crease_deg: float) -> np.ndarray | None:
    """Smooth normals per triangle corner: area-weighted average of the faces around the corner's
    vertex whose normal is within ``crease_deg`` of this face's, so edges sharper than that stay sharp.

    Vertices are welded by position first (STL files and OBJ UV seams duplicate them). Returns None
    when a vertex has so many faces that the pair list would be huge (then flat shading is used).
    """
    v = vertices[triangles]
    raw = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # |raw| = 2 * area
    length = np.linalg.norm(raw, axis=1, keepdims=True)
    unit = raw / np.maximum(length, 1e-30)
    extent = float(np.ptp(vertices, axis=0).max()) or 1.0
    _, welded = np.unique(np.round(vertices / (extent * 1e-6)).astype(np.int64), axis=0, return_inverse=True)
    corner_vertex = welded.reshape(-1)[triangles].reshape(-1)
    n_corners = corner_vertex.size
    corner_face = np.repeat(np.arange(len(triangles)), 3)
    order = np.argsort(corner_vertex, kind="stable")
    sorted_vertex = corner_vertex[order]
    starts = np.flatnonzero(np.r_[True, sorted_vertex[1:] != sorted_vertex[:-1]])
    counts = np.diff(np.r_[starts, n_corners])
    group = np.repeat(np.arange(len(starts)), counts)  # group of each sorted corner
    reps = counts[group]
    if int(reps.sum()) > 20_000_000:
        return None
    i_sorted = np.repeat(np.arange(n_corners), reps)
    within = np.arange(i_sorted.size) - np.repeat(np.cumsum(reps) - reps, reps)
    j_sorted = starts[group[i_sorted]] + within
    ci, cj = order[i_sorted], order[j_sorted]
    fi, fj = corner_face[ci], corner_face[cj]
    keep = np.einsum("ij,ij->i", unit[fi], unit[fj]) >= np.cos(np.deg2rad(crease_deg))
    ci, fj = ci[keep], fj[keep]
    acc = np.stack([np.bincount(ci, weights=raw[fj, k], minlength=n_corners) for k in range(3)], axis=1)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    flat = np.repeat(unit, 3, axis=0)
    acc = np.where(norm > 1e-30, acc / np.maximum(norm, 1e-30), flat)
    return acc.reshape(-1, 3, 3).astype(np.float32)


def _hull(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Convex hull points, edges and outward planes; a slightly inflated bounding box for flat or
    degenerate geometry (qhull rejects coplanar input)."""
    import trimesh

    centred = vertices - vertices.mean(axis=0)
    thickness = np.linalg.svd(centred, compute_uv=False)[-1] if len(vertices) >= 4 else 0.0
    try:
        if thickness <= 1e-9 * max(float(np.abs(centred).max()), 1e-12):
            raise ValueError("flat geometry")
        hull = trimesh.convex.convex_hull(vertices)
        if len(hull.faces) >= 4 and hull.volume > 0:
            pts = np.asarray(hull.vertices, dtype=np.float64)
            edges = np.asarray(hull.edges_unique, dtype=np.int64)
            normals = np.asarray(hull.face_normals, dtype=np.float64)
            d = -np.einsum("ij,ij->i", normals, pts[hull.faces[:, 0]])
            return pts, edges, np.column_stack([normals, d])
    except Exception:  # qhull errors on flat input; the box below is always valid
        pass
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    pad = 1e-6 * max(float((hi - lo).max()), 1e-3)
    lo, hi = lo - pad, hi + pad
    box = trimesh.creation.box(bounds=np.stack([lo, hi]))
    pts = np.asarray(box.vertices, dtype=np.float64)
    normals = np.asarray(box.face_normals, dtype=np.float64)
    d = -np.einsum("ij,ij->i", normals, pts[box.faces[:, 0]])
    return pts, np.asarray(box.edges_unique, dtype=np.int64), np.column_stack([normals, d])


def _build_scene(vertices: np.ndarray, triangles: np.ndarray, n_threads: int) -> o3d.t.geometry.RaycastingScene:
    """An Embree scene of one part, its BVH built now (Open3D builds lazily on the first cast, which
    would make the first frame slow and concurrent first renders race)."""
    scene = o3d.t.geometry.RaycastingScene(nthreads=n_threads)
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
    scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)))
    return scene


def _clip_polygon(poly: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (K, 2) to the box [lo, hi]."""
    if np.all(poly >= lo) and np.all(poly <= hi):
        return poly
    for axis in (0, 1):
        for bound, keep_below in ((lo[axis], False), (hi[axis], True)):
            if len(poly) == 0:
                return poly
            inside = poly[:, axis] <= bound if keep_below else poly[:, axis] >= bound
            if inside.all():
                continue
            out = []
            nxt = np.roll(poly, -1, axis=0)
            nxt_inside = np.roll(inside, -1)
            for p, q, pin, qin in zip(poly, nxt, inside, nxt_inside, strict=True):
                if pin:
                    out.append(p)
                if pin != qin:
                    s = (bound - p[axis]) / (q[axis] - p[axis])
                    out.append(p + s * (q - p))
            poly = np.array(out).reshape(-1, 2)
    return poly


class Renderer:
    """Render posed rigid parts with a pinhole (optionally plumb_bob-distorted) camera.

    Build once per model (add parts / a URDF), then call :meth:`render` per frame with each visible
    part's ``T_camera_part``; parts missing from that dict are hidden. Part ids are consecutive from
    ``first_part_id`` (give each renderer its own range when their results are composited).
    """

    def __init__(self, intrinsics: CameraIntrinsics, *,
                 light_position_camera: Sequence[float] = DEFAULT_LIGHT_POSITION_CAMERA,
                 ambient: float = 0.3, diffuse: float = 0.7, specular: float = 0.25, shininess: float = 32.0,
                 smooth_normals: bool = True, crease_deg: float = 35.0, first_part_id: int = 0,
                 n_threads: int = 0) -> None:
        self.intrinsics = intrinsics
        self.width, self.height = int(intrinsics.width), int(intrinsics.height)
        self.light_position_camera = np.asarray(light_position_camera, dtype=np.float32)
        self.ambient, self.diffuse, self.specular, self.shininess = ambient, diffuse, specular, shininess
        self.smooth_normals, self.crease_deg = smooth_normals, crease_deg
        self.first_part_id = int(first_part_id)
        self.n_threads = int(n_threads)  # 0: Open3D's default (all cores)
        self._parts: list[_Part] = []
        self._K = np.asarray(intrinsics.K, dtype=np.float64)
        self._D = np.asarray(intrinsics.D, dtype=np.float64).reshape(-1)
        self._distorted = bool(np.any(self._D != 0))
        self._dirs = self._ray_directions()  # (H*W, 3) float32, z = 1
        self._inv_dir_len = (1.0 / np.linalg.norm(self._dirs, axis=1)).astype(np.float32)
        self._dirs_x = np.ascontiguousarray(self._dirs[:, 0])  # per-component copies for the shading
        self._dirs_y = np.ascontiguousarray(self._dirs[:, 1])
        # Normalised-plane box covering the image (plus a margin): hull polygons are clipped to it so
        # that points near the camera plane (huge x/z) never reach the integer polygon filler.
        nx, ny = self._dirs[:, 0], self._dirs[:, 1]
        pad_x = 4.0 * (nx.max() - nx.min()) / self.width
        pad_y = 4.0 * (ny.max() - ny.min()) / self.height
        self._nbox_lo = np.array([nx.min() - pad_x, ny.min() - pad_y])
        self._nbox_hi = np.array([nx.max() + pad_x, ny.max() + pad_y])
        self._packed: _PackedHulls | None = None  # every part's hull in flat arrays, built on first render

    # ------------------------------------------------------------------ building

    def _ray_directions(self) -> np.ndarray:
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        if self._distorted:
            pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
            und = cv2.undistortPointsIter(pix, self._K, self._D, None, None,
                                          (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
            xy = und.reshape(-1, 2)
        else:
            xy = np.stack([(u.ravel() - self._K[0, 2]) / self._K[0, 0], (v.ravel() - self._K[1, 2]) / self._K[1, 1]],
                          axis=1)
        return np.column_stack([xy, np.ones(len(xy))]).astype(np.float32)

    def __getstate__(self) -> dict:
        # Open3D scenes do not pickle; ship the triangles and rebuild them (for process pools).
        state = self.__dict__.copy()
        state["_parts"] = [{**p.__dict__, "scene": None} for p in self._parts]
        state["_packed"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        parts = [_Part(**{**p, "scene": _build_scene(p["vertices"], p["triangles"], state["n_threads"])})
                 for p in state["_parts"]]
        self.__dict__.update({**state, "_parts": parts})

    @property
    def part_names(self) -> dict[int, str]:
        """Part id -> name."""
        return {self.first_part_id + i: p.name for i, p in enumerate(self._parts)}

    def add_part(self, name: str, vertices: np.ndarray, triangles: np.ndarray,
                 color_rgb: Sequence[float] | np.ndarray = (0.7, 0.7, 0.7)) -> int:
        """Add a rigid part given in its own frame (metres); returns its part id.

        ``color_rgb`` is (3,) or per-triangle (T, 3), floats in [0, 1] (integer arrays: 0..255).
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
            raise ValueError(f"part {name!r}: vertices must be (V>=3, 3), got {vertices.shape}")
        if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0:
            raise ValueError(f"part {name!r}: triangles must be (T>=1, 3), got {triangles.shape}")
        if triangles.min() < 0 or triangles.max() >= len(vertices):
            raise ValueError(f"part {name!r}: triangle index out of range")
        if not np.isfinite(vertices).all():
            raise ValueError(f"part {name!r}: vertices contain NaN or infinite values")
        color = _as_color(color_rgb, len(triangles))
        v32, t32 = vertices.astype(np.float32), triangles.astype(np.uint32)
        scene = _build_scene(v32, t32, self.n_threads)
        v = vertices[triangles]
        fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
        corner = _corner_normals(vertices, triangles, self.crease_deg) if self.smooth_normals else None
        pts, edges, planes = _hull(vertices)
        self._parts.append(_Part(name=name, vertices=v32, triangles=t32, scene=scene, hull_points=pts,
                                 hull_edges=edges, hull_planes=planes, face_normals=fn.astype(np.float32),
                                 corner_normals=corner, color=color))
        self._packed = None
        return self.first_part_id + len(self._parts) - 1

    def add_urdf(self, urdf_path: str | Path, max_triangles: int = DEFAULT_MAX_TRIANGLES,
                 cache_dir: str | Path | None = None,
                 color_rgb: Sequence[float] | None = None) -> dict[str, list[int]]:
        """Add every visual of a URDF (one part each, in its link frame); returns link -> part ids.

        ``color_rgb`` overrides all URDF/mesh colours (e.g. to tint an exoskeleton).
        Pose parts with :func:`part_poses_from_links`.
        """
        link_parts: dict[str, list[int]] = {}
        for i, vis in enumerate(load_visuals(urdf_path, max_triangles=max_triangles, cache_dir=cache_dir)):
            if color_rgb is not None:
                color = color_rgb
            else:
                color = vis.face_colors_rgb if vis.face_colors_rgb is not None else vis.color_rgb
            pid = self.add_part(f"{vis.link}/{vis.name or i}", vis.vertices_link, vis.triangles, color)
            link_parts.setdefault(vis.link, []).append(pid)
        return link_parts

    # ------------------------------------------------------------------ rendering

    def _candidate_pixels(self, part: _Part, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float] | None:
        """Flat pixel indices where the part may appear, and its nearest z; None if it cannot."""
        P = part.hull_points @ R.T + t
        z = P[:, 2]
        if z.max() <= NEAR_M:
            return None
        o_part = -R.T @ t
        if np.all(part.hull_planes[:, :3] @ o_part + part.hull_planes[:, 3] <= 1e-9):
            # The camera is inside the hull: the part can be anywhere in the image.
            return np.arange(self.width * self.height), NEAR_M
        if z.min() <= NEAR_M:
            # Clip the hull with the near plane: keep the points in front plus the edge crossings.
            a, b = part.hull_edges[:, 0], part.hull_edges[:, 1]
            cross = (z[a] - NEAR_M) * (z[b] - NEAR_M) < 0
            s = (NEAR_M - z[a][cross]) / (z[b][cross] - z[a][cross])
            P = np.concatenate([P[z > NEAR_M], P[a][cross] + s[:, None] * (P[b][cross] - P[a][cross])])
        z_near = max(float(P[:, 2].min()), NEAR_M)
        n = (P[:, :2] / P[:, 2:3]).astype(np.float32)
        poly = cv2.convexHull(n).reshape(-1, 2).astype(np.float64)
        # OpenCV clips polygons to the image itself; clip here only where distortion would fold far-out
        # points back into view, or where near-plane points would overflow fillPoly's fixed point.
        if self._distorted or np.abs(poly).max() > 1e4:
            poly = _clip_polygon(poly, self._nbox_lo, self._nbox_hi)
            if len(poly) < 3:
                return None
        if self._distorted:
            # Distortion bends straight edges: densify them before mapping to pixels.
            q = np.roll(poly, -1, axis=0)
            s = np.linspace(0.0, 1.0, 16, endpoint=False)
            poly = (poly[:, None, :] + s[None, :, None] * (q - poly)[:, None, :]).reshape(-1, 2)
            pts3 = np.column_stack([poly, np.ones(len(poly))])
            uv, _ = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), self._K, self._D)
            uv = uv.reshape(-1, 2)
        else:
            uv = poly * np.array([self._K[0, 0], self._K[1, 1]]) + np.array([self._K[0, 2], self._K[1, 2]])
        (umin, vmin), (umax, vmax) = uv.min(axis=0).tolist(), uv.max(axis=0).tolist()
        v0 = max(math.floor(vmin) - 1, 0)
        v1 = min(math.ceil(vmax) + 2, self.height)
        if max(math.floor(umin) - 1, 0) >= min(math.ceil(umax) + 2, self.width) or v0 >= v1:
            return None
        return self._fill_outline(uv, v0, v1), z_near

    def _fill_outline(self, uv: np.ndarray, v0: int, v1: int) -> np.ndarray:
        """Flat pixel indices inside the convex polygon ``uv`` (pixels, float) grown by about a pixel,
        the polygon lying within image rows ``v0:v1``."""
        # Full-width rows so that the mask's flat indices are image indices up to a row offset.
        mask = np.zeros((v1 - v0, self.width), np.uint8)
        shift = 4
        pts = np.round((uv - [0, v0]) * (1 << shift)).astype(np.int32)
        cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=shift)
        # Grow by about a pixel with a thick outline (10x cheaper than cv2.dilate): fillPoly tests
        # pixel centres, and a ray may still graze the part in an edge pixel.
        cv2.polylines(mask, [pts], True, 1, thickness=3, lineType=cv2.LINE_8, shift=shift)
        return np.flatnonzero(mask.view(bool)) + v0 * self.width  # bool: numpy's fast nonzero path

    def _jobs(self, part_poses_camera: Mapping[int, np.ndarray]) -> list[tuple[float, int, np.ndarray, np.ndarray,
                                                                                 np.ndarray]]:
        """``(z_near, part index, R, t, candidate pixels)`` of every part that may be seen, near to far.

        The same culling as :meth:`_candidate_pixels`, but the hulls of all parts are transformed,
        depth-tested and projected in a few whole-array operations (a robot has ~40 parts, and
        doing this part by part cost more than half of a shade-free render in small numpy calls).
        Parts that need care (behind or crossing the near plane, the camera inside the hull, huge
        projections) and distorted cameras take the per-part path.
        """
        ks = []
        for part_id in part_poses_camera:
            k = int(part_id) - self.first_part_id
            if not 0 <= k < len(self._parts):
                raise KeyError(f"unknown part id {part_id} (this renderer has {self.part_names})")
            ks.append(k)
        if not ks:
            return []
        Ts = np.array([np.asarray(T, dtype=np.float64) for T in part_poses_camera.values()])
        Rs, ts = Ts[:, :3, :3], Ts[:, :3, 3]
        jobs = []
        if self._distorted:
            for j, k in enumerate(ks):
                cand = self._candidate_pixels(self._parts[k], Rs[j], ts[j])
                if cand is not None:
                    jobs.append((cand[1], k, Rs[j], ts[j], cand[0]))
            jobs.sort(key=lambda job: job[0])
            return jobs
        if self._packed is None:
            self._packed = _PackedHulls.of(self._parts)
        hulls = self._packed
        ks_arr = np.asarray(ks)
        pt_owner, pt_idx, pt_seg = _ranges(hulls.point_start, ks_arr)
        P = np.einsum("nij,nj->ni", Rs[pt_owner], hulls.points[pt_idx]) + ts[pt_owner]
        z = P[:, 2]
        z_min = np.minimum.reduceat(z, pt_seg)
        # the camera inside a hull: every outward plane has the camera centre (in the part frame) behind it
        o_part = -np.einsum("nji,nj->ni", Rs, ts)
        pl_owner, pl_idx, pl_seg = _ranges(hulls.plane_start, ks_arr)
        planes = hulls.planes[pl_idx]
        inside = np.logical_and.reduceat(
            np.einsum("fi,fi->f", planes[:, :3], o_part[pl_owner]) + planes[:, 3] <= 1e-9, pl_seg)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            n = (P[:, :2] / P[:, 2:3]).astype(np.float32)
        far = np.maximum.reduceat(np.abs(n).max(axis=1), pt_seg) > 1e4
        uv = n.astype(np.float64) * [self._K[0, 0], self._K[1, 1]] + [self._K[0, 2], self._K[1, 2]]
        # hull vertices include each point set's extremes, so the boxes of all points are the polygons' boxes
        u0 = np.maximum(np.floor(np.minimum.reduceat(uv[:, 0], pt_seg)) - 1, 0)
        v0 = np.maximum(np.floor(np.minimum.reduceat(uv[:, 1], pt_seg)) - 1, 0)
        u1 = np.minimum(np.ceil(np.maximum.reduceat(uv[:, 0], pt_seg)) + 2, self.width)
        v1 = np.minimum(np.ceil(np.maximum.reduceat(uv[:, 1], pt_seg)) + 2, self.height)
        special = (z_min <= NEAR_M) | inside | far
        seen = (u0 < u1) & (v0 < v1)
        ends = np.append(pt_seg[1:], len(P))
        for j, k in enumerate(ks):
            R, t = Rs[j], ts[j]
            if special[j]:
                cand = self._candidate_pixels(self._parts[k], R, t)
                if cand is not None:
                    jobs.append((cand[1], k, R, t, cand[0]))
                continue
            if not seen[j]:
                continue
            poly = cv2.convexHull(n[pt_seg[j]:ends[j]]).reshape(-1, 2).astype(np.float64)
            poly_uv = poly * np.array([self._K[0, 0], self._K[1, 1]]) + np.array([self._K[0, 2], self._K[1, 2]])
            jobs.append((float(z_min[j]), k, R, t, self._fill_outline(poly_uv, int(v0[j]), int(v1[j]))))
        jobs.sort(key=lambda job: job[0])  # near to far, so the occlusion skip in render() prunes the most
        return jobs

    def render(self, part_poses_camera: Mapping[int, np.ndarray], *, shade: bool = True) -> RenderResult:
        """Render the parts in ``part_poses_camera`` (part id -> T_camera_part 4x4); others are hidden.

        ``shade=False`` skips normals and colour (depth, ids and mask only; faster).
        Safe to call from several threads at once (geometry is read-only once added).
        """
        H, W = self.height, self.width
        n_pix = H * W
        depth = np.full(n_pix, np.inf, np.float32)
        pid = np.full(n_pix, -1, np.int32)
        written = []
        for z_near, k, R, t, pix in self._jobs(part_poses_camera):
            behind = np.take(depth, pix)
            front = behind > z_near  # not already covered by something nearer than this part can be
            if not front.all():
                pix, behind = pix[front], behind[front]
            if pix.size == 0:
                continue
            rays = np.empty((pix.size, 6), np.float32)
            rays[:, :3] = -(R.T @ t)
            # row-vector form of R^T d; np.take + matmul(out=) is ~5x faster than dirs[pix] @ R here
            np.matmul(np.take(self._dirs, pix, axis=0), R.astype(np.float32), out=rays[:, 3:])
            hit = self._parts[k].scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.n_threads)
            t_hit = hit["t_hit"].numpy()  # parametric along d whose z is 1 in camera frame -> z-depth
            closer = t_hit < behind
            if not closer.any():
                continue
            idx = pix[closer]
            depth[idx] = t_hit[closer]
            pid[idx] = k + self.first_part_id
            if shade:  # np.compress: the fast way to pick rows of 2-D arrays by a mask
                written.append((k, R, idx, hit["primitive_ids"].numpy()[closer],
                                np.compress(closer, hit["primitive_uvs"].numpy(), axis=0),
                                np.compress(closer, rays[:, 3:], axis=0)))
        normal = np.zeros((n_pix, 3), np.float32)
        rgb = np.zeros((n_pix, 3), np.uint8)
        if written:
            self._shade(written, depth, pid, normal, rgb)
        depth[pid < 0] = 0.0
        return RenderResult(depth_m=depth.reshape(H, W), part_id=pid.reshape(H, W),
                            normal_camera=normal.reshape(H, W, 3), rgb=rgb.reshape(H, W, 3))

    def _shade(self, written: list, depth: np.ndarray, pid: np.ndarray, normal: np.ndarray, rgb: np.ndarray) -> None:
        """Normals (camera frame, facing the camera) and Blinn-Phong colour for the visible pixels.

        Normals are interpolated and back-face flipped in each part's own frame (the ray directions
        are already there) and rotated to the camera once; the lighting runs once over all pixels.
        """
        all_idx, all_n, all_c = [], [], []
        for k, R, idx, prim, uv, d_part in written:
            own = pid[idx] == k + self.first_part_id  # not overwritten later by a nearer part
            if not own.all():
                if not own.any():
                    continue
                idx, prim = idx[own], prim[own]
                uv, d_part = np.compress(own, uv, axis=0), np.compress(own, d_part, axis=0)
            part = self._parts[k]
            fn = np.take(part.face_normals, prim, axis=0)
            if part.corner_normals is not None:
                w = np.empty((idx.size, 3), np.float32)  # Embree barycentrics: p = (1-u-v) v0 + u v1 + v v2
                w[:, 1:] = uv
                w[:, 0] = 1.0 - uv[:, 0] - uv[:, 1]
                n = np.einsum("nkj,nk->nj", np.take(part.corner_normals, prim, axis=0), w)
            else:
                n = fn
            # Open meshes and inward-wound files show back faces: flip those to face the camera.
            flip = np.einsum("ij,ij->i", fn, d_part) > 0
            n = n @ R.T.astype(np.float32)
            if flip.any():
                np.negative(n, out=n, where=flip[:, None])
            all_idx.append(idx)
            all_n.append(n)
            all_c.append(np.take(part.color, prim, axis=0) if part.color.ndim == 2
                         else np.broadcast_to(part.color, (idx.size, 3)))
        if not all_idx:
            return
        # Lighting on per-component 1-D arrays (several times faster than (N, 3) rows with broadcasts).
        idx = np.concatenate(all_idx)
        n = np.concatenate(all_n)
        albedo = np.concatenate(all_c)
        nx, ny, nz = _unit(n[:, 0], n[:, 1], n[:, 2])
        dx, dy = self._dirs_x[idx], self._dirs_y[idx]  # dirs have z = 1
        z = depth[idx]
        lp = self.light_position_camera
        lx, ly, lz = _unit(lp[0] - dx * z, lp[1] - dy * z, lp[2] - z)  # hit point -> light
        e = self._inv_dir_len[idx]  # hit point -> eye is -d / |d|
        hx, hy, hz = _unit(lx - dx * e, ly - dy * e, lz - e)  # half vector (light + eye)
        lambert = np.clip(nx * lx + ny * ly + nz * lz, 0.0, 1.0)
        spec = _power(np.clip(nx * hx + ny * hy + nz * hz, 0.0, 1.0), self.shininess)
        spec *= lambert > 0
        spec *= self.specular
        diffuse = self.ambient + self.diffuse * lambert
        out_n = np.empty((idx.size, 3), np.float32)
        out_rgb = np.empty((idx.size, 3), np.uint8)
        for ch, comp in enumerate((nx, ny, nz)):
            out_n[:, ch] = comp
            c = albedo[:, ch] * diffuse
            c += spec
            c *= 255.0
            c += 0.5
            out_rgb[:, ch] = np.clip(c, 0, 255)  # assignment truncates like astype(uint8)
        # whole-row scatter through a one-element (void) view: twice as fast as rows of 3
        _rows(normal)[idx] = _rows(out_n)
        _rows(rgb)[idx] = _rows(out_rgb)


def _rows(a: np.ndarray) -> np.ndarray:
    """A C-contiguous (N, C) array as (N,) opaque items of one row each (for fast row gathers/scatters)."""
    return a.view(np.dtype((np.void, a.shape[1] * a.itemsize))).reshape(-1)


def _ranges(start: np.ndarray, ks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenated index ranges ``start[k]:start[k+1]`` for the ``ks``: (owner j of each index, the
    indices, where each j's run begins). Every range must be non-empty (``reduceat`` needs it)."""
    counts = start[ks + 1] - start[ks]
    seg = np.zeros(len(ks), np.int64)
    np.cumsum(counts[:-1], out=seg[1:])
    owner = np.repeat(np.arange(len(ks)), counts)
    return owner, np.arange(int(counts.sum())) + np.repeat(start[ks] - seg, counts), seg


def _unit(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Components of the vectors (x, y, z) scaled to unit length (zero vectors stay zero)."""
    inv = np.sqrt(x * x + y * y + z * z)
    np.maximum(inv, 1e-12, out=inv)
    np.divide(1.0, inv, out=inv)
    return x * inv, y * inv, z * inv


def _normalized(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` scaled to unit length (zero rows stay zero)."""
    inv = np.sqrt(np.einsum("ij,ij->i", v, v))
    np.maximum(inv, 1e-12, out=inv)
    np.divide(1.0, inv, out=inv)
    return v * inv[:, None]


def _power(x: np.ndarray, exponent: float) -> np.ndarray:
    """``x ** exponent``, by repeated squaring for integer exponents (several times faster)."""
    e = int(exponent)
    if e != exponent or not 0 < e <= 1024:
        return x**exponent
    out, base = None, x
    while e:
        if e & 1:
            out = base if out is None else out * base
        e >>= 1
        if e:
            base = base * base
    return out.copy() if out is x else out


def part_poses_from_links(link_parts: Mapping[str, Sequence[int]], T_camera_base: np.ndarray,
                          link_poses: Mapping[str, np.ndarray], frame: int | None = None,
                          strict: bool = True) -> dict[int, np.ndarray]:
    """Part poses for :meth:`Renderer.render` from FK link poses: ``T_camera_part = T_camera_base @ T_base_link``.

    ``link_poses`` maps link -> T_base_link (4, 4), or (N, 4, 4) with ``frame`` selecting one.
    A link with visuals missing from ``link_poses`` raises KeyError unless ``strict=False`` (then its
    parts are hidden).
    """
    T_camera_base = np.asarray(T_camera_base, dtype=np.float64)
    out: dict[int, np.ndarray] = {}
    for link, ids in link_parts.items():
        if link not in link_poses:
            if strict:
                raise KeyError(f"no pose for link {link!r} (have {sorted(link_poses)})")
            continue
        T_base_link = np.asarray(link_poses[link], dtype=np.float64)
        if T_base_link.ndim == 3:
            if frame is None:
                raise ValueError(f"link {link!r} has {len(T_base_link)} poses; pass frame=")
            T_base_link = T_base_link[frame]
        T_camera_link = T_camera_base @ T_base_link
        for i in ids:
            out[int(i)] = T_camera_link
    return out


def composite(results: Sequence[RenderResult]) -> RenderResult:
    """Combine renders of the same camera by nearest depth (ids are kept as each renderer gave them)."""
    if not results:
        raise ValueError("composite() needs at least one RenderResult")
    shape = results[0].depth_m.shape
    for r in results:
        if r.depth_m.shape != shape:
            raise ValueError(f"cannot composite renders of shapes {shape} and {r.depth_m.shape}")
    if len(results) == 1:
        return results[0]
    z = np.stack([np.where(r.depth_m > 0, r.depth_m, np.inf) for r in results])
    best = np.argmin(z, axis=0)[None]  # (1, H, W): index of the nearest render per pixel

    def take(stack: np.ndarray) -> np.ndarray:
        return np.take_along_axis(stack, best.reshape(best.shape + (1,) * (stack.ndim - 3)), axis=0)[0]

    return RenderResult(
        depth_m=take(np.stack([r.depth_m for r in results])),
        part_id=take(np.stack([r.part_id for r in results])),
        normal_camera=take(np.stack([r.normal_camera for r in results])),
        rgb=take(np.stack([r.rgb for r in results])),
    )
