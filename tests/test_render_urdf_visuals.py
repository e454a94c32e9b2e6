"""URDF visual parsing on the real Rizon 4 / Grav meshes and on hand-written URDFs."""

from __future__ import annotations

import importlib.util
import math
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from kinematics.urdf import rpy_to_matrix
from render import urdf_visuals
from render.urdf_visuals import group_by_link, load_mesh, load_visuals
from schemas.errors import InputError


def obj_vertices(path: Path) -> np.ndarray:
    """The ``v`` lines of an OBJ file, read by hand (independent of trimesh)."""
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.array(rows, dtype=np.float64)


def binary_stl_vertices(path: Path) -> np.ndarray:
    """Triangle corners of a binary STL, read by hand: 80-byte header, count, 50-byte records."""
    data = path.read_bytes()
    (n,) = struct.unpack_from("<I", data, 80)
    rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), count=n,
                        offset=84)
    return rec["v"].reshape(-1, 3).astype(np.float64)


@pytest.fixture()
def cache(tmp_path: Path) -> Path:
    return tmp_path / "mesh_cache"


def test_rizon4_every_link_visual_in_metres(shared_robots: Path, cache: Path) -> None:
    urdf = shared_robots / "rizon4" / "rizon4.urdf"
    visuals = load_visuals(urdf, cache_dir=cache)
    assert [v.link for v in visuals] == ["base_link", *[f"link{i}" for i in range(1, 8)]]
    for i, vis in enumerate(visuals):
        raw = obj_vertices(shared_robots / "rizon4" / "meshes" / "visual" / f"link{i}.obj")
        # Identity origins in this URDF: the link-frame bounds are the file's (metres).
        np.testing.assert_allclose(vis.vertices_link.min(axis=0), raw.min(axis=0), atol=1e-9)
        np.testing.assert_allclose(vis.vertices_link.max(axis=0), raw.max(axis=0), atol=1e-9)
        np.testing.assert_allclose(vis.color_rgb, [0.7, 0.7, 0.7])  # robot-level named material
        assert vis.triangles.dtype == np.int32 and vis.triangles.max() < len(vis.vertices_link)
        assert vis.source.endswith(".obj")
    assert 0.14 < visuals[0].vertices_link[:, 2].max() < 0.16  # base is 15 cm tall, not 150 m


def test_grav_stl_scale_origin_and_late_material(shared_robots: Path, cache: Path) -> None:
    urdf = shared_robots / "grav" / "grav.urdf"
    visuals = load_visuals(urdf, max_triangles=10**6, cache_dir=cache)  # no decimation: exact bounds
    by_link = group_by_link(visuals)
    assert len(visuals) == 9 and all(len(v) == 1 for v in by_link.values())
    base = by_link["base_link"][0]
    raw_mm = binary_stl_vertices(shared_robots / "grav" / "meshes" / "visual" / "base.stl")
    # scale 0.001 then origin rpy (0, 0, pi/2): (x, y, z) -> (-y, x, z).
    expected = raw_mm * 0.001 @ rpy_to_matrix(np.array([0, 0, math.pi / 2])).T
    np.testing.assert_allclose(base.vertices_link.min(axis=0), expected.min(axis=0), atol=1e-7)
    np.testing.assert_allclose(base.vertices_link.max(axis=0), expected.max(axis=0), atol=1e-7)
    assert base.vertices_link[:, 2].max() == pytest.approx(0.1145, abs=1e-3)
    # flexiv_black is defined at the end of the file, after its use.
    np.testing.assert_allclose(base.color_rgb, [0.22, 0.22, 0.22])
    # finger_tip.obj has no URDF material: its own .mtl colours are used, per face.
    tip = by_link["left_finger_tip"][0]
    assert tip.face_colors_rgb is not None and tip.face_colors_rgb.shape == (len(tip.triangles), 3)
    kd = {(0.557, 0.557, 0.557), (0.898, 0.918, 0.929), (0.224, 0.224, 0.224)}  # Kd of mat1..3 in the .mtl
    got = {tuple(np.round(c, 3)) for c in tip.face_colors_rgb}
    assert got <= kd and len(got) >= 2
    raw_tip = obj_vertices(shared_robots / "grav" / "meshes" / "visual" / "finger_tip.obj") * 0.001
    raw_tip = raw_tip @ rpy_to_matrix(np.array([0, 0, math.pi / 2])).T
    np.testing.assert_allclose(tip.vertices_link.max(axis=0), raw_tip.max(axis=0), atol=1e-7)


def test_heavy_mesh_is_decimated_once_into_the_cache(shared_robots: Path, cache: Path, monkeypatch) -> None:
    stl = shared_robots / "grav" / "meshes" / "visual" / "base.stl"
    v, t, _ = load_mesh(stl, max_triangles=2000, cache_dir=cache)
    assert 1500 < len(t) <= 2000
    raw = binary_stl_vertices(stl)
    np.testing.assert_allclose(v.min(axis=0), raw.min(axis=0), atol=1.5)  # mm; extremes survive decimation
    np.testing.assert_allclose(v.max(axis=0), raw.max(axis=0), atol=1.5)
    assert len(list(cache.glob("*.npz"))) == 1

    def no_loading(*args, **kwargs):
        raise AssertionError("mesh file parsed again despite the cache")

    monkeypatch.setattr(urdf_visuals, "_trimesh_load", no_loading)
    v2, t2, _ = load_mesh(stl, max_triangles=2000, cache_dir=cache)
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(t2, t)
    with pytest.raises(AssertionError):  # another target is another cache entry
        load_mesh(stl, max_triangles=3000, cache_dir=cache)


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_several_visuals_per_link_primitives_scale_and_materials(shared_robots: Path, tmp_path: Path,
                                                                 cache: Path) -> None:
    pkg = tmp_path / "my_robot_description"
    (pkg / "meshes").mkdir(parents=True)
    shutil.copy(shared_robots / "rizon4" / "meshes" / "visual" / "link7.obj", pkg / "meshes" / "link7.obj")
    urdf = _write(pkg / "urdf" / "robot.urdf", """<?xml version="1.0"?>
<robot name="t">
  <material name="blue"><color rgba="0 0 1 1"/></material>
  <link name="world"/>
  <link name="body">
    <visual name="block">
      <origin xyz="0.1 0.2 0.3" rpy="0 0 0"/>
      <geometry><box size="0.2 0.4 0.6"/></geometry>
      <material name="blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 1" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.05" length="0.5"/></geometry>
      <material name="inline_red"><color rgba="1 0 0 1"/></material>
    </visual>
    <visual>
      <geometry><mesh filename="package://my_robot_description/meshes/link7.obj" scale="2 2 2"/></geometry>
    </visual>
    <visual>
      <origin xyz="0 -1 0"/>
      <geometry><sphere radius="0.1"/></geometry>
      <material name="inline_red"/>
    </visual>
  </link>
  <link name="mirror">
    <visual>
      <geometry><mesh filename="../meshes/link7.obj" scale="-1 1 1"/></geometry>
    </visual>
  </link>
</robot>
""")
    visuals = load_visuals(urdf, cache_dir=cache)
    by_link = group_by_link(visuals)
    assert list(by_link) == ["body", "mirror"] and len(by_link["body"]) == 4
    box, cyl, mesh, sph = by_link["body"]
    assert box.name == "block" and box.source == "box"
    np.testing.assert_allclose(box.vertices_link.min(axis=0), [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(box.vertices_link.max(axis=0), [0.2, 0.4, 0.6], atol=1e-12)
    np.testing.assert_allclose(box.color_rgb, [0, 0, 1])
    # roll pi/2 turns the cylinder's z axis onto -y: length along y, radius along x and z.
    np.testing.assert_allclose(cyl.vertices_link.min(axis=0), [-0.05, -0.25, 0.95], atol=1e-6)
    np.testing.assert_allclose(cyl.vertices_link.max(axis=0), [0.05, 0.25, 1.05], atol=1e-6)
    np.testing.assert_allclose(cyl.color_rgb, [1, 0, 0])
    np.testing.assert_allclose(sph.color_rgb, [1, 0, 0])  # named inline material reused by name
    np.testing.assert_allclose(np.linalg.norm(sph.vertices_link - [0, -1, 0], axis=1), 0.1, atol=1e-9)
    raw = obj_vertices(shared_robots / "rizon4" / "meshes" / "visual" / "link7.obj")
    np.testing.assert_allclose(mesh.vertices_link.max(axis=0), 2 * raw.max(axis=0), atol=1e-9)
    np.testing.assert_allclose(mesh.color_rgb, urdf_visuals.DEFAULT_COLOR_RGB)
    # A mirroring scale keeps the surface outward-facing: positive signed volume.
    mir = by_link["mirror"][0]
    np.testing.assert_allclose(mir.vertices_link.min(axis=0)[0], -raw.max(axis=0)[0], atol=1e-9)
    for vis, raw_t in ((mir, mesh.triangles), (mesh, mesh.triangles)):
        tri = vis.vertices_link[vis.triangles]
        volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
        assert volume > 0
        assert len(vis.triangles) == len(raw_t)


_DAE = """<?xml version="1.0" encoding="utf-8"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
  <asset><unit name="meter" meter="1"/><up_axis>Z_UP</up_axis></asset>
  <library_geometries><geometry id="g"><mesh>
    <source id="p"><float_array id="pa" count="9">0 0 0 1 0 0 0 1 0</float_array>
      <technique_common><accessor source="#pa" count="3" stride="3">
        <param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>
      </accessor></technique_common></source>
    <vertices id="v"><input semantic="POSITION" source="#p"/></vertices>
    <triangles count="1"><input semantic="VERTEX" source="#v" offset="0"/><p>0 1 2</p></triangles>
  </mesh></geometry></library_geometries>
  <library_visual_scenes><visual_scene id="s"><node id="n">
    <instance_geometry url="#g"/></node></visual_scene></library_visual_scenes>
  <scene><instance_visual_scene url="#s"/></scene>
</COLLADA>
"""


def test_dae_loads_with_pycollada_or_fails_clearly(tmp_path: Path, cache: Path) -> None:
    dae = _write(tmp_path / "tri.dae", _DAE)
    if importlib.util.find_spec("collada") is None:
        with pytest.raises(InputError, match="pycollada") as err:
            load_mesh(dae, cache_dir=cache)
        assert str(dae) in str(err.value)
    else:
        v, t, _ = load_mesh(dae, cache_dir=cache)
        assert len(t) == 1
        np.testing.assert_allclose(v.max(axis=0), [1, 1, 0])


def test_bad_inputs_raise_input_error_naming_the_file(tmp_path: Path, cache: Path) -> None:
    missing_mesh = _write(tmp_path / "a.urdf", '<robot name="a"><link name="l"><visual><geometry>'
                          '<mesh filename="nope.stl"/></geometry></visual></link></robot>')
    with pytest.raises(InputError, match="nope.stl") as err:
        load_visuals(missing_mesh, cache_dir=cache)
    assert str(missing_mesh) in str(err.value)
    with pytest.raises(InputError, match="XML"):
        load_visuals(_write(tmp_path / "b.urdf", "<robot><link"), cache_dir=cache)
    with pytest.raises(InputError, match="radius"):
        load_visuals(_write(tmp_path / "c.urdf", '<robot name="c"><link name="l"><visual><geometry>'
                            '<cylinder length="1"/></geometry></visual></link></robot>'), cache_dir=cache)
    with pytest.raises(InputError, match="not found"):
        load_visuals(tmp_path / "absent.urdf")
    with pytest.raises(InputError, match="unsupported"):
        load_mesh(_write(tmp_path / "m.ply", "ply"), cache_dir=cache)
