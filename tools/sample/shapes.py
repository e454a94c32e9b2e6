"""Primitive meshes (vertices (V, 3) float64, triangles (T, 3) int32) and rigid-transform helpers."""

from __future__ import annotations

import numpy as np
import trimesh

Mesh = tuple[np.ndarray, np.ndarray]


def _mesh(m: trimesh.Trimesh) -> Mesh:
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int32)


def box(size_m: tuple[float, float, float], bottom_origin: bool = True) -> Mesh:
    """Axis-aligned box; its frame sits at the bottom-face centre (objects rest on z = 0) unless told otherwise."""
    T = translation((0.0, 0.0, size_m[2] / 2)) if bottom_origin else np.eye(4)
    return _mesh(trimesh.creation.box(extents=size_m, transform=T))


def cylinder(radius_m: float, height_m: float, sections: int = 40, bottom_origin: bool = True) -> Mesh:
    """Cylinder along z; frame at the bottom-face centre unless told otherwise."""
    T = translation((0.0, 0.0, height_m / 2)) if bottom_origin else np.eye(4)
    return _mesh(trimesh.creation.cylinder(radius=radius_m, height=height_m, sections=sections, transform=T))


def capsule_z(length_m: float, radius_m: float, count: int = 20) -> Mesh:
    """Capsule whose axis runs from the origin to (0, 0, length_m) (sphere centres at both ends)."""
    m = trimesh.creation.capsule(height=length_m, radius=radius_m, count=[count, count],
                                 transform=translation((0.0, 0.0, length_m / 2)))
    return _mesh(m)


def ellipsoid(radii_m: tuple[float, float, float], subdivisions: int = 3) -> Mesh:
    """Ellipsoid centred at the origin with semi-axes along x, y, z."""
    v, f = _mesh(trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0))
    return v * np.asarray(radii_m)[None, :], f


def open_box(size_m: tuple[float, float, float], wall_m: float) -> Mesh:
    """A basket: floor and four walls, open at the top; frame at the bottom-face centre."""
    sx, sy, sz = size_m
    parts = [
        box((sx, sy, wall_m)),
        _moved(box((wall_m, sy, sz)), (-(sx - wall_m) / 2, 0.0, 0.0)),
        _moved(box((wall_m, sy, sz)), ((sx - wall_m) / 2, 0.0, 0.0)),
        _moved(box((sx - 2 * wall_m, wall_m, sz)), (0.0, -(sy - wall_m) / 2, 0.0)),
        _moved(box((sx - 2 * wall_m, wall_m, sz)), (0.0, (sy - wall_m) / 2, 0.0)),
    ]
    return merge(parts)


def _moved(mesh: Mesh, offset: tuple[float, float, float]) -> Mesh:
    return mesh[0] + np.asarray(offset)[None, :], mesh[1]


def merge(meshes: list[Mesh]) -> Mesh:
    """One mesh from several (triangle indices offset)."""
    verts, tris, base = [], [], 0
    for v, f in meshes:
        verts.append(v)
        tris.append(f + base)
        base += v.shape[0]
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def translation(xyz: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """4x4 pure translation."""
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def rot_z(angle_rad: float) -> np.ndarray:
    """4x4 rotation about z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def pose(xyz: tuple[float, float, float] | np.ndarray, yaw_rad: float = 0.0) -> np.ndarray:
    """4x4 pose: rotation about z by ``yaw_rad``, then translation to ``xyz``."""
    T = rot_z(yaw_rad)
    T[:3, 3] = xyz
    return T


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_camera of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def frame_from_z(origin: np.ndarray, z_axis: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """4x4 frame at ``origin`` whose z axis is ``z_axis`` and x axis is ``x_hint`` made orthogonal to it."""
    z = z_axis / np.linalg.norm(z_axis)
    x = x_hint - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:  # hint parallel to z: any perpendicular will do
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, origin
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a batch (..., 4, 4))."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, t)
    out[..., 3, 3] = 1.0
    return out


def frustum_z(length_m: float, radius_start_m: float, radius_end_m: float, sections: int = 32) -> Mesh:
    """Closed truncated cone along z from the origin (radius ``radius_start_m``) to z = ``length_m``."""
    angles = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    verts = np.concatenate([
        np.column_stack([radius_start_m * ring, np.zeros(sections)]),
        np.column_stack([radius_end_m * ring, np.full(sections, length_m)]),
        [[0.0, 0.0, 0.0], [0.0, 0.0, length_m]],
    ])
    i = np.arange(sections)
    j = (i + 1) % sections
    c0, c1 = 2 * sections, 2 * sections + 1
    side = np.concatenate([np.column_stack([i, j, sections + j]), np.column_stack([i, sections + j, sections + i])])
    caps = np.concatenate([np.column_stack([np.full(sections, c0), j, i]),
                           np.column_stack([np.full(sections, c1), sections + i, sections + j])])
    return verts, np.concatenate([side, caps]).astype(np.int32)


def transformed(mesh: Mesh, T: np.ndarray) -> Mesh:
    """The mesh with its vertices mapped by the 4x4 ``T`` (new frame <- mesh frame)."""
    v, f = mesh
    return v @ T[:3, :3].T + T[:3, 3], f
