"""The numpy forward kinematics (the product's pose path) against pytorch-kinematics and against poses
worked out by hand; and that it runs without importing torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kinematics.chain import ArmKinematics, TreeKinematics, build_chain
from kinematics.descriptions import resolve_urdf

ROOT = Path(__file__).resolve().parents[1]
ARM_JOINTS = [f"joint{i}" for i in range(1, 8)]

# Every joint type, a branch, a mimic of a mimic (with multiplier and offset), a tilted axis, a joint that
# is neither an input nor a mimic (held at 0), and rpy origins.
MIXED_URDF = """<robot name="mixed">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="e"/>
  <link name="f"/><link name="g"/>
  <joint name="rev" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.2 1.1"/><axis xyz="0 0 1"/><limit lower="-3" upper="3"/></joint>
  <joint name="slide" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0 0.05 0.2" rpy="0 1.2 0"/><axis xyz="1 1 0"/><limit lower="-1" upper="1"/></joint>
  <joint name="spin" type="continuous"><parent link="b"/><child link="c"/>
    <origin xyz="0.02 0 0" rpy="-0.7 0 0.4"/><axis xyz="0.2 -0.5 0.84"/></joint>
  <joint name="weld" type="fixed"><parent link="c"/><child link="d"/><origin xyz="0 0 0.07" rpy="0 0 3.14159"/></joint>
  <joint name="follow" type="revolute"><parent link="a"/><child link="e"/>
    <origin xyz="-0.03 0.01 0.02"/><axis xyz="0 1 0"/><limit lower="-3" upper="3"/>
    <mimic joint="rev" multiplier="-2.5" offset="0.3"/></joint>
  <joint name="follow2" type="prismatic"><parent link="e"/><child link="f"/>
    <origin xyz="0 0 0.04"/><axis xyz="0 0 1"/><limit lower="-1" upper="1"/>
    <mimic joint="follow" multiplier="0.1" offset="-0.02"/></joint>
  <joint name="idle" type="revolute"><parent link="base"/><child link="g"/>
    <origin xyz="0 0 0.5"/><axis xyz="1 0 0"/><limit lower="-3" upper="3"/></joint>
</robot>
"""


def torch_link_poses(tree: TreeKinematics, values: np.ndarray) -> dict[str, np.ndarray]:
    with torch.no_grad():
        return {k: v.numpy() for k, v in tree.link_poses_torch(torch.from_numpy(values)).items()}


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("urdf") / "mixed.urdf"
    path.write_text(MIXED_URDF)
    return path


def assert_agree(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)  # same links, same order
    for name in a:
        np.testing.assert_allclose(a[name], b[name], rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("which", ["builtin:rizon4", "builtin:airexo2", "shared"])
def test_arm_agrees_with_pytorch_kinematics(which: str, request: pytest.FixtureRequest) -> None:
    urdf = (request.getfixturevalue("shared_robots") / "rizon4" / "rizon4.urdf" if which == "shared"
            else resolve_urdf(which))
    arm = ArmKinematics(urdf, ARM_JOINTS, tcp_offset_m=(0.01, -0.02, 0.13))
    rng = np.random.default_rng(1)
    q = rng.uniform(-3.2, 4.6, (64, 7))
    width = rng.uniform(0.0, 0.1, 64)
    with torch.no_grad():
        tcp_torch = arm.tcp_pose_torch(torch.from_numpy(q)).numpy()
        links_torch = {k: v.numpy() for k, v in arm.link_poses_torch(torch.from_numpy(q),
                                                                     torch.from_numpy(width)).items()}
    np.testing.assert_allclose(arm.tcp_pose(q), tcp_torch, rtol=0, atol=1e-12)
    assert_agree(arm.link_poses(q, width), links_torch)
    assert arm.link_names == tuple(build_chain(arm.model).idx_to_frame.values())


def test_mixed_tree_agrees_with_pytorch_kinematics(mixed: Path) -> None:
    tree = TreeKinematics(mixed, ["rev", "slide", "spin"])
    values = np.random.default_rng(2).uniform(-3.0, 3.0, (40, 3))
    assert_agree(tree.link_poses(values), torch_link_poses(tree, values))
    # "idle" is no input and no mimic: held at 0, so g never moves.
    T_base_g = np.eye(4)
    T_base_g[2, 3] = 0.5
    np.testing.assert_array_equal(tree.link_poses(values)["g"], np.broadcast_to(T_base_g, (40, 4, 4)))


def test_grav_mimic_chain_agrees_with_pytorch_kinematics(shared_robots: Path) -> None:
    tree = TreeKinematics(shared_robots / "grav" / "grav.urdf", ["finger_width_joint"])
    values = np.linspace(0.0, 0.1, 11)[:, None]
    assert_agree(tree.link_poses(values), torch_link_poses(tree, values))


def test_two_joint_arm_by_hand(tmp_path: Path) -> None:
    """A revolute joint about z 0.5 m above the base, then a prismatic one along the child's x, 0.2 m out
    along x; the tip 0.1 m further along y. Poses written out on paper."""
    urdf = tmp_path / "two.urdf"
    urdf.write_text("""<robot name="two">
  <link name="base"/><link name="upper"/><link name="slider"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.5"/><axis xyz="0 0 1"/><limit lower="-3" upper="3"/></joint>
  <joint name="j2" type="prismatic"><parent link="upper"/><child link="slider"/>
    <origin xyz="0.2 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="1"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="slider"/><child link="tip"/><origin xyz="0 0.1 0"/></joint>
</robot>
""")
    tree = TreeKinematics(urdf, ["j1", "j2"])
    poses = tree.link_poses(np.array([[np.pi / 2, 0.3], [0.0, 0.0]]))
    # j1 = 90 deg: the child's x is the base's y, its y the base's -x.
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    expected = {"upper": (R, [0.0, 0.0, 0.5]),
                "slider": (R, [0.0, 0.2 + 0.3, 0.5]),  # 0.2 + 0.3 m along the child's x = base y
                "tip": (R, [-0.1, 0.5, 0.5])}  # then 0.1 m along the child's y = base -x
    for link, (rot, xyz) in expected.items():
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rot, xyz
        np.testing.assert_allclose(poses[link][0], T, atol=1e-15, err_msg=link)
    np.testing.assert_allclose(poses["tip"][1, :3, 3], [0.2, 0.1, 0.5], atol=1e-15)
    np.testing.assert_array_equal(poses["base"], np.broadcast_to(np.eye(4), (2, 4, 4)))
    arm = ArmKinematics(urdf, ["j1"], tcp_link="upper", tcp_offset_m=(0.0, 0.0, 0.25))
    np.testing.assert_allclose(arm.tcp_pose(np.array([np.pi / 2]))[:3, 3], [0.0, 0.0, 0.75], atol=1e-15)
    assert arm.gripper_joint == "j2"  # the only other movable joint


def test_the_pose_path_imports_no_torch() -> None:
    """The product's pose path (a classical worker) must not pay for torch (~490 MB of RSS)."""
    code = ("import sys\n"
            "import numpy as np\n"
            "from kinematics.chain import ArmKinematics\n"
            "from kinematics.descriptions import resolve_urdf\n"
            f"arm = ArmKinematics(resolve_urdf('builtin:rizon4'), {ARM_JOINTS!r})\n"
            "arm.tcp_pose(np.zeros((3, 7)))\n"
            "arm.link_poses(np.zeros((3, 7)), np.zeros(3))\n"
            "print(sorted(m for m in ('torch', 'pytorch_kinematics') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_link_poses_by_frame_are_the_batch_poses_bit_for_bit() -> None:
    # the renderers' per-frame FK must pose the robot exactly as the episode's batched FK did
    from kinematics.chain import LinkPosesByFrame

    arm = ArmKinematics(resolve_urdf("builtin:rizon4"), ARM_JOINTS)
    rng = np.random.default_rng(7)
    q = rng.uniform(-3.0, 3.0, (40, 7))
    width = rng.uniform(0.0, 0.1, 40)
    batch = arm.link_poses(q, width)
    by_frame = LinkPosesByFrame(arm, q, width)
    assert len(by_frame) == 40
    for i in (0, 17, 39, 17):
        frame = by_frame.at(i)
        assert list(frame) == list(batch)
        for link, T in frame.items():
            assert T.shape == (4, 4) and np.array_equal(T, batch[link][i]), (i, link)
    with pytest.raises(ValueError, match="do not match"):
        LinkPosesByFrame(arm, q, width[:3])
