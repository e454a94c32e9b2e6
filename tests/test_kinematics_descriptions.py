"""Builtin descriptions: what they contain, that they match the generator, and URDF path resolution."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import trimesh

from kinematics.descriptions import BUILTIN_URDFS, resolve_mesh_path, resolve_urdf
from kinematics.descriptions.build import build_all
from schemas.errors import InputError

ARM_JOINTS = [f"joint{i}" for i in range(1, 8)]


def _joints(path: Path) -> dict[str, ET.Element]:
    return {j.get("name"): j for j in ET.parse(path).getroot().findall("joint")}


def _kinematic_facts(joint: ET.Element) -> tuple:
    """Everything kinematic about a joint element, as plain numbers and strings."""
    origin = joint.find("origin")
    axis = joint.find("axis")
    limit = joint.find("limit")
    mimic = joint.find("mimic")
    return (
        joint.get("type"), joint.find("parent").get("link"), joint.find("child").get("link"),
        tuple(float(v) for v in (origin.get("xyz") or "0 0 0").split()) if origin is not None else (0, 0, 0),
        tuple(float(v) for v in (origin.get("rpy") or "0 0 0").split()) if origin is not None else (0, 0, 0),
        tuple(float(v) for v in axis.get("xyz").split()) if axis is not None else None,
        (float(limit.get("lower")), float(limit.get("upper"))) if limit is not None else None,
        (mimic.get("joint"), float(mimic.get("multiplier")), float(mimic.get("offset"))) if mimic is not None else None,
    )


@pytest.mark.parametrize("name", ["rizon4", "airexo2"])
def test_builtin_structure(name: str) -> None:
    path = resolve_urdf(f"builtin:{name}")
    assert path == BUILTIN_URDFS[name] and path.is_file()
    root = ET.parse(path).getroot()
    links = {link.get("name") for link in root.findall("link")}
    joints = _joints(path)
    children = {j.find("child").get("link") for j in joints.values()}
    assert links - children == {"base_link"}  # the root
    assert {"flange", "left_finger", "right_finger", "tcp"} <= links
    for name_j in ARM_JOINTS:
        assert joints[name_j].get("type") == "revolute"
    grip = _kinematic_facts(joints["gripper_width_joint"])
    assert grip[0] == "prismatic" and grip[6] == (0.0, 0.1)
    left, right = _kinematic_facts(joints["left_finger_joint"]), _kinematic_facts(joints["right_finger_joint"])
    assert left[7] == right[7] == ("gripper_width_joint", 0.5, 0.0)
    np.testing.assert_array_equal(np.asarray(left[5]), -np.asarray(right[5]))  # opposite directions
    # Every visual has a material with a colour, and a small mesh that exists.
    colours = {m.get("name") for m in root.findall("material") if m.find("color") is not None}
    for link in root.findall("link"):
        faces = 0
        for visual in link.findall("visual"):
            assert visual.find("material").get("name") in colours
            mesh = trimesh.load(resolve_mesh_path(path, visual.find("geometry/mesh").get("filename")), force="mesh")
            assert np.abs(mesh.vertices).max() < 0.3  # metres, in the link frame
            faces += len(mesh.faces)
        assert faces <= 2000


def test_robot_and_exoskeleton_share_kinematics() -> None:
    robot, exo = _joints(BUILTIN_URDFS["rizon4"]), _joints(BUILTIN_URDFS["airexo2"])
    assert robot.keys() == exo.keys()
    for name in robot:
        assert _kinematic_facts(robot[name]) == _kinematic_facts(exo[name]), name
    # ...but not their looks.
    assert ET.tostring(ET.parse(BUILTIN_URDFS["rizon4"]).getroot().find("material")) != ET.tostring(
        ET.parse(BUILTIN_URDFS["airexo2"]).getroot().find("material"))


def test_builtin_arm_matches_real_rizon4(shared_robots: Path) -> None:
    assert resolve_urdf(str(shared_robots / "rizon4" / "rizon4.urdf")) == shared_robots / "rizon4" / "rizon4.urdf"
    real = _joints(shared_robots / "rizon4" / "rizon4.urdf")
    for name in [*ARM_JOINTS, "link7_to_flange"]:
        ours = _kinematic_facts(_joints(BUILTIN_URDFS["rizon4"])[name])
        theirs = _kinematic_facts(real[name])
        assert ours[0] == theirs[0] and ours[2] == theirs[2]
        for a, b in zip(ours[3:7], theirs[3:7], strict=True):
            if a is None or b is None:
                assert a == b
            else:
                np.testing.assert_allclose(a, b, atol=1e-12)


def test_packaged_files_match_generator(tmp_path: Path) -> None:
    written = build_all(tmp_path)
    for new in written:
        packaged = BUILTIN_URDFS["rizon4"].parents[1] / new.relative_to(tmp_path)
        assert packaged.is_file(), f"{packaged} not generated into the package; run kinematics.descriptions.build"
        if new.suffix == ".urdf":
            assert new.read_text() == packaged.read_text()
        else:  # OBJ: allow last-digit float formatting differences between platforms
            a, b = new.read_text().splitlines(), packaged.read_text().splitlines()
            assert len(a) == len(b)
            va = np.array([[float(x) for x in line.split()[1:]] for line in a if line.startswith("v ")])
            vb = np.array([[float(x) for x in line.split()[1:]] for line in b if line.startswith("v ")])
            np.testing.assert_allclose(va, vb, atol=2e-6)
            assert [line for line in a if line.startswith("f ")] == [line for line in b if line.startswith("f ")]


def test_resolve_urdf_paths(tmp_path: Path) -> None:
    plain = BUILTIN_URDFS["airexo2"]
    assert resolve_urdf(str(plain)) == plain  # any existing URDF path is itself
    with pytest.raises(InputError, match="builtin:nope"):
        resolve_urdf("builtin:nope")
    missing = tmp_path / "missing.urdf"
    with pytest.raises(InputError, match=str(missing)):
        resolve_urdf(str(missing))
    urdf = tmp_path / "robot.urdf"
    urdf.write_text('<robot name="r"><link name="a"><visual><geometry><mesh filename="meshes/gone.stl"/>'
                    "</geometry></visual></link></robot>")
    with pytest.raises(InputError) as err:
        resolve_urdf(str(urdf))
    assert str(urdf) in str(err.value) and "meshes/gone.stl" in str(err.value)


def test_mesh_path_forms(tmp_path: Path) -> None:
    pkg = tmp_path / "my_description"
    (pkg / "meshes").mkdir(parents=True)
    (pkg / "urdf").mkdir()
    (pkg / "meshes" / "m.stl").write_text("solid x\nendsolid x\n")
    urdf = pkg / "urdf" / "r.urdf"
    assert resolve_mesh_path(urdf, "package://my_description/meshes/m.stl") == pkg / "meshes" / "m.stl"
    assert resolve_mesh_path(urdf, "../meshes/m.stl") == pkg / "urdf" / ".." / "meshes" / "m.stl"
    assert resolve_mesh_path(urdf, f"file://{pkg}/meshes/m.stl") == pkg / "meshes" / "m.stl"
