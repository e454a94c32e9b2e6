"""Turn every ``<visual>`` of a URDF into a triangle mesh expressed in its link's frame.

The URDF itself is read by :func:`kinematics.urdf.load_urdf_visuals` (the project's one URDF
parser: every visual of each link, with colours, scales and primitive shapes); here those visuals
become meshes. Each returned :class:`Visual` already has the visual's ``<origin>`` and the mesh
``scale`` applied, so the renderer only needs ``T_camera_link`` to place it.

Meshes are loaded with trimesh (OBJ / STL / DAE; DAE needs the optional ``pycollada`` package),
decimated with Open3D's quadric decimation when heavier than ``max_triangles``, and cached on disk
(keyed by the file's SHA-256 and the target) so the second load of a robot is fast.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinematics.urdf import UrdfGeometry, UrdfVisual, load_urdf_visuals
from schemas.digest import sha256_file
from schemas.errors import InputError

log = logging.getLogger(__name__)

DEFAULT_MAX_TRIANGLES = 8000
"""Per-visual triangle budget. Ray casting cost grows only logarithmically with triangles, so this
mostly bounds load/BVH-build time and memory; 8k keeps the Rizon 4 links (5-7k) untouched."""

DEFAULT_COLOR_RGB = np.array([0.7, 0.7, 0.7])
"""Colour of a visual that has neither a URDF material nor colours in its mesh file."""

CACHE_ENV = "AIREXO_MESH_CACHE"
"""Environment variable that overrides the mesh cache folder."""

_CACHE_VERSION = 1  # bump when the cached content or processing changes
_MESH_SUFFIXES = (".obj", ".stl", ".dae")


@dataclass(frozen=True)
class Visual:
    """One ``<visual>`` element as a triangle mesh in its link's frame.

    ``vertices_link`` are metres in the link frame (``<origin>`` and ``scale`` applied);
    ``color_rgb`` is the visual's colour in [0, 1]; ``face_colors_rgb`` (T, 3) in [0, 1] is set only
    when the colour comes from the mesh file and differs between faces.
    """

    link: str
    vertices_link: np.ndarray  # (V, 3) float64, metres, link frame
    triangles: np.ndarray  # (T, 3) int32
    color_rgb: np.ndarray  # (3,) float64 in [0, 1]
    source: str  # mesh path, or "box" / "cylinder" / "sphere"
    name: str | None = None
    face_colors_rgb: np.ndarray | None = None  # (T, 3) float64 in [0, 1]


def default_cache_dir() -> Path:
    """``$AIREXO_MESH_CACHE`` if set, else ``~/.cache/airexo/meshes``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "airexo" / "meshes"


# ----------------------------------------------------------------------------------------------
# Mesh files


def resolve_mesh_path(filename: str, urdf_path: Path, link: str | None = None) -> Path:
    """Find a mesh named in a URDF: relative to the URDF, ``file://``, or ``package://pkg/rel``.

    A mesh that is not found is an InputError naming the URDF, ``link`` (when given) and the path
    looked at: a part must never be left out of the render silently.

    ``package://`` is resolved best-effort without ROS: ``rel`` next to the URDF, then ``pkg/rel`` in
    the URDF's folder or any folder above it, then in ``$ROS_PACKAGE_PATH`` entries.
    """
    base = urdf_path.parent
    candidates: list[Path] = []
    if filename.startswith("file://"):
        candidates.append(Path(filename[len("file://"):]))
    elif filename.startswith("package://"):
        rest = filename[len("package://"):]
        pkg, _, rel = rest.partition("/")
        candidates.append(base / rel)
        for folder in (base, *base.parents):
            candidates.append(folder / pkg / rel)
            if folder.name == pkg:
                candidates.append(folder / rel)
        for root in filter(None, os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep)):
            candidates.extend([Path(root) / pkg / rel, Path(root) / rel])
    else:
        p = Path(filename)
        candidates.append(p if p.is_absolute() else base / p)
    for c in candidates:
        if c.is_file():
            return c
    of_link = f" of link {link!r}" if link else ""
    raise InputError(f"mesh file {filename!r}{of_link} not found (looked at "
                     f"{', '.join(str(c) for c in candidates[:4])})", file=urdf_path)


def _trimesh_load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices (file units), triangles, and per-face colours (None when the file has none)."""
    import trimesh

    suffix = path.suffix.lower()
    if suffix not in _MESH_SUFFIXES:
        raise InputError(f"unsupported mesh format {suffix!r} (expected OBJ, STL or DAE)", file=path)
    if suffix == ".dae" and importlib.util.find_spec("collada") is None:
        raise InputError("DAE (COLLADA) meshes need the 'pycollada' package, which is not installed "
                         "(pip install pycollada), or convert the mesh to OBJ/STL", file=path)
    try:
        loaded = trimesh.load(str(path), process=True)
    except Exception as exc:  # trimesh raises many types for broken files
        raise InputError(f"cannot read mesh: {exc}", file=path) from None
    # A multi-material OBJ or a DAE comes back as a Scene; dump() applies the node transforms.
    geoms = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    geoms = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not geoms:
        raise InputError("mesh file has no triangles", file=path)
    verts, tris, colors, any_color = [], [], [], False
    offset = 0
    for g in geoms:
        verts.append(np.asarray(g.vertices, dtype=np.float64))
        tris.append(np.asarray(g.faces, dtype=np.int64) + offset)
        offset += len(g.vertices)
        c = _trimesh_face_colors(g)
        any_color |= c is not None
        colors.append(c if c is not None else np.tile(DEFAULT_COLOR_RGB, (len(g.faces), 1)))
    face_colors = np.concatenate(colors) if any_color else None
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32), face_colors


def _trimesh_face_colors(g) -> np.ndarray | None:
    """(T, 3) in [0, 1] from a trimesh's material or colour visuals, None if it has no colour."""
    vis = g.visual
    kind = getattr(vis, "kind", None)
    if kind == "texture" and getattr(vis, "material", None) is not None:
        mat = vis.material
        # SimpleMaterial has .diffuse, PBRMaterial .baseColorFactor; main_color covers both.
        rgba = np.asarray(getattr(mat, "main_color", [178, 178, 178, 255]), dtype=np.float64)
        return np.tile(rgba[:3] / 255.0, (len(g.faces), 1))
    if kind in ("face", "vertex"):
        return np.asarray(vis.face_colors, dtype=np.float64)[:, :3] / 255.0
    return None


def decimate(vertices: np.ndarray, triangles: np.ndarray, max_triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (Open3D) down to at most ``max_triangles``; unchanged if already lighter."""
    if len(triangles) <= max_triangles:
        return vertices, triangles
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    # STL files are triangle soups; without shared vertices the quadrics cannot collapse edges.
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    simple = mesh.simplify_quadric_decimation(target_number_of_triangles=int(max_triangles))
    simple.remove_degenerate_triangles()
    simple.remove_unreferenced_vertices()
    return np.asarray(simple.vertices, dtype=np.float64), np.asarray(simple.triangles, dtype=np.int32)


def _transfer_face_colors(src_v: np.ndarray, src_t: np.ndarray, src_c: np.ndarray, dst_v: np.ndarray,
                          dst_t: np.ndarray) -> np.ndarray:
    """Colour each decimated face like the nearest original face (decimation drops face colours)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(src_v.astype(np.float32)), o3d.core.Tensor(src_t.astype(np.uint32)))
    centroids = dst_v[dst_t].mean(axis=1).astype(np.float32)
    prim = scene.compute_closest_points(o3d.core.Tensor(centroids))["primitive_ids"].numpy()
    return src_c[prim.astype(np.int64)]


def load_mesh(path: str | Path, max_triangles: int = DEFAULT_MAX_TRIANGLES,
              cache_dir: str | Path | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Load a mesh file (file units, no scale), decimated to ``max_triangles``, through the disk cache.

    Returns ``(vertices (V,3) float64, triangles (T,3) int32, face_colors_rgb (T,3) | None)``.
    The cache is keyed by the file's SHA-256 and the target, so an edited mesh is never served stale;
    an unwritable cache folder only costs speed.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("mesh file not found", file=path)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = f"v{_CACHE_VERSION}_{sha256_file(path)}_t{int(max_triangles)}.npz"
    cached = cache / key
    if cached.is_file():
        try:
            with np.load(cached) as z:
                colors = z["face_colors"] if "face_colors" in z.files else None
                return z["vertices"].astype(np.float64), z["triangles"].astype(np.int32), colors
        except Exception as exc:  # a truncated or foreign file: rebuild it
            log.warning("ignoring unreadable mesh cache %s: %s", cached, exc)
    v, t, c = _trimesh_load(path)
    v2, t2 = decimate(v, t, max_triangles)
    if c is not None:
        c = c if t2 is t else _transfer_face_colors(v, t, c, v2, t2)
    _write_cache(cached, v2, t2, c)
    return v2, t2, c


def _write_cache(cached: Path, v: np.ndarray, t: np.ndarray, c: np.ndarray | None) -> None:
    arrays = {"vertices": v, "triangles": t}
    if c is not None:
        arrays["face_colors"] = c
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        # Write then rename: several workers may load the same robot at once.
        fd, tmp = tempfile.mkstemp(dir=cached.parent, suffix=".npz.tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, cached)
    except OSError as exc:
        log.warning("mesh cache %s not writable (%s); meshes will be reloaded each time", cached.parent, exc)


# ----------------------------------------------------------------------------------------------
# Primitives


def _primitive_mesh(geom: UrdfGeometry) -> tuple[np.ndarray, np.ndarray, str]:
    """Vertices, triangles and source name of a box / cylinder / sphere (metres, centred on the origin)."""
    import trimesh

    if geom.kind == "box":
        m = trimesh.creation.box(extents=geom.size)
    elif geom.kind == "cylinder":
        # URDF cylinders are centred on the origin with their axis along z, as trimesh's are.
        m = trimesh.creation.cylinder(radius=geom.radius, height=geom.length, sections=32)
    else:
        m = trimesh.creation.icosphere(subdivisions=3, radius=geom.radius)
    return np.asarray(m.vertices), np.asarray(m.faces), geom.kind


# ----------------------------------------------------------------------------------------------
# URDF


def load_visuals(urdf_path: str | Path, max_triangles: int = DEFAULT_MAX_TRIANGLES,
                 cache_dir: str | Path | None = None) -> list[Visual]:
    """Every ``<visual>`` of every link of a URDF, in document order, as meshes in the link frame.

    Colour: the visual's URDF material (inline ``<color>`` or a named robot-level material, which may
    be defined anywhere in the file), else the mesh file's own colours, else light grey.
    ``max_triangles`` is per visual. Raises :class:`InputError` for unreadable files or bad values.
    """
    urdf = load_urdf_visuals(urdf_path)
    return [_mesh_visual(vis, urdf.path, max_triangles=max_triangles, cache_dir=cache_dir) for vis in urdf.visuals]


def _mesh_visual(vis: UrdfVisual, urdf_path: Path, *, max_triangles: int, cache_dir: str | Path | None) -> Visual:
    geom = vis.geometry
    face_colors = None
    scale = np.ones(3)
    if geom.kind == "mesh":
        mesh_path = resolve_mesh_path(geom.filename, urdf_path, link=vis.link)  # type: ignore[arg-type]
        v, t, face_colors = load_mesh(mesh_path, max_triangles, cache_dir)
        scale = geom.scale  # type: ignore[assignment]
        source = str(mesh_path)
    else:
        v, t, source = _primitive_mesh(geom)
    t = np.asarray(t, dtype=np.int32)
    if np.prod(scale) < 0:  # a mirroring scale flips the winding; keep normals pointing outwards
        t = t[:, ::-1].copy()
    T_link_visual = vis.T_link_visual
    v_link = (np.asarray(v, dtype=np.float64) * scale) @ T_link_visual[:3, :3].T + T_link_visual[:3, 3]

    color = vis.color_rgb
    if color is not None:
        face_colors = None  # the URDF's explicit material wins over the mesh file's colours
    elif face_colors is not None:
        color = face_colors.mean(axis=0)
        if np.allclose(face_colors, face_colors[0], atol=1e-6):
            color, face_colors = face_colors[0], None
    else:
        color = DEFAULT_COLOR_RGB.copy()
    return Visual(link=vis.link, vertices_link=v_link, triangles=t, color_rgb=np.asarray(color, dtype=np.float64),
                  source=source, name=vis.name, face_colors_rgb=face_colors)


def group_by_link(visuals: list[Visual]) -> dict[str, list[Visual]]:
    """Visuals per link name, links in first-appearance order."""
    out: dict[str, list[Visual]] = {}
    for v in visuals:
        out.setdefault(v.link, []).append(v)
    return out
