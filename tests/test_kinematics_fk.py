"""Forward kinematics against transform products written out independently with numpy."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch

from kinematics.chain import ArmKinematics, TreeKinematics
from kinematics.descriptions import resolve_urdf
from schemas.errors import InputError

ARM_JOINTS = [f"joint{i}" for i in range(1, 8)]
CONFIGS = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [0.3, -0.5, 1.1, 1.7, -2.0, 4.2, 0.7],  # joint 6 above pi, as the contract allows
    [-2.5, 2.0, -2.9, -1.5, 2.9, -1.2, -2.9],
    [1.0, 0.4, -0.3, 2.5, 0.8, 1.5, 2.0],
])


# --- an independent reference: plain numpy over the URDF XML ------------------------------------------------

def trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` about unit ``axis`` (4x4)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    return T


def rpy(r: float, p: float, y: float) -> np.ndarray:
    return rot([0, 0, 1], y) @ rot([0, 1, 0], p) @ rot([1, 0, 0], r)


def reference_pose(urdf: Path, link: str, values: dict[str, float]) -> np.ndarray:
    """T_root_link: product of origin @ motion from the root down to ``link`` (movable joints from ``values``)."""
    by_child = {j.find("child").get("link"): j for j in ET.parse(urdf).getroot().findall("joint")}
    chain = []
    while link in by_child:
        chain.append(by_child[link])
        link = by_child[link].find("parent").get("link")
    T = np.eye(4)
    for j in reversed(chain):
        o = j.find("origin")
        xyz = [float(v) for v in o.get("xyz", "0 0 0").split()] if o is not None else [0, 0, 0]
        angles = [float(v) for v in o.get("rpy", "0 0 0").split()] if o is not None else [0, 0, 0]
        T = T @ trans(*xyz) @ rpy(*angles)
        axis = [float(v) for v in j.find("axis").get("xyz").split()] if j.find("axis") is not None else [1, 0, 0]
        value = values.get(j.get("name"), 0.0)
        if j.get("type") in ("revolute", "continuous"):
            T = T @ rot(axis, value)
        elif j.get("type") == "prismatic":
            T = T @ trans(*(np.asarray(axis) * value))
    return T


# --- tests -------------------------------------------------------------------------------------------------

def urdf_for(which: str, request: pytest.FixtureRequest) -> Path:
    """The real Rizon 4 from ../shared (skips when absent) or a builtin description."""
    if which == "shared":
        return request.getfixturevalue("shared_robots") / "rizon4" / "rizon4.urdf"
    return resolve_urdf(which)


@pytest.mark.parametrize("which", ["shared", "builtin:rizon4"])
def test_zero_pose_by_hand(which: str, request: pytest.FixtureRequest) -> None:
    """Flange at q = 0, derived on paper from the Rizon 4 origins (Rz(pi) flips x and y of each offset)."""
    T_base_flange = np.array([[0, 0, 1, 0.136], [0, 1, 0, -0.11], [-1, 0, 0, 1.255], [0, 0, 0, 1.0]])
    arm = ArmKinematics(urdf_for(which, request), ARM_JOINTS)
    np.testing.assert_allclose(arm.tcp_pose(np.zeros((1, 7)))[0], T_base_flange, atol=1e-12)
    # joint1 = pi/2 turns the whole arm about the base z axis.
    q = np.zeros((1, 7))
    q[0, 0] = np.pi / 2
    np.testing.assert_allclose(arm.tcp_pose(q)[0], rot([0, 0, 1], np.pi / 2) @ T_base_flange, atol=1e-12)


@pytest.mark.parametrize("which", ["shared", "builtin:rizon4", "builtin:airexo2"])
def test_explicit_product_one_config(which: str, request: pytest.FixtureRequest) -> None:
    """The Rizon 4 chain written out term by term (numbers typed from the URDF)."""
    q = CONFIGS[1]
    z, y, pi = [0, 0, 1], [0, 1, 0], np.pi
    T = (trans(0, 0, 0.155) @ rpy(0, 0, -pi) @ rot(z, q[0])
         @ trans(0, 0.03, 0.21) @ rot(y, q[1])
         @ trans(0, 0.035, 0.205) @ rot(z, q[2])
         @ trans(-0.02, -0.03, 0.19) @ rpy(0, 0, -pi) @ rot(y, q[3])
         @ trans(-0.02, 0.025, 0.195) @ rpy(0, 0, -pi) @ rot(z, q[4])
         @ trans(0, 0.03, 0.19) @ rot(y, q[5])
         @ trans(-0.055, 0.07, 0.11) @ rpy(0, -pi / 2, 0) @ rot(z, q[6])
         @ trans(0, 0, 0.081) @ rpy(0, 0, -pi))
    arm = ArmKinematics(urdf_for(which, request), ARM_JOINTS)
    np.testing.assert_allclose(arm.tcp_pose(q[None])[0], T, atol=1e-12)


@pytest.mark.parametrize("which", ["shared", "builtin:rizon4", "builtin:airexo2"])
def test_fk_matches_reference(which: str, request: pytest.FixtureRequest) -> None:
    urdf = urdf_for(which, request)
    offset = np.array([0.01, -0.02, 0.13])
    arm = ArmKinematics(urdf, ARM_JOINTS, tcp_link="flange", tcp_offset_m=offset)
    got = arm.tcp_pose(CONFIGS)
    links = arm.link_poses(CONFIGS, np.full(len(CONFIGS), 0.04))
    assert got.shape == (len(CONFIGS), 4, 4)
    for k, q in enumerate(CONFIGS):
        values = dict(zip(ARM_JOINTS, q, strict=True))
        np.testing.assert_allclose(got[k], reference_pose(urdf, "flange", values) @ trans(*offset), atol=1e-12)
        for link in ("link3", "link6", "flange"):
            np.testing.assert_allclose(links[link][k], reference_pose(urdf, link, values), atol=1e-12)


def test_builtin_gripper_mimic_fingers() -> None:
    arm = ArmKinematics(resolve_urdf("builtin:rizon4"), ARM_JOINTS)
    assert arm.gripper_joint == "gripper_width_joint"
    widths = np.array([0.0, 0.03, 0.1])
    q = np.tile(CONFIGS[3], (3, 1))
    poses = arm.link_poses(q, widths)
    T_flange = poses["flange"]
    for k, w in enumerate(widths):
        # Each finger travels w/2 along +-y of the flange, from the finger base 0.085 m out.
        np.testing.assert_allclose(poses["left_finger"][k], T_flange[k] @ trans(0, w / 2, 0.085), atol=1e-12)
        np.testing.assert_allclose(poses["right_finger"][k], T_flange[k] @ trans(0, -w / 2, 0.085), atol=1e-12)
        gap = np.linalg.norm(poses["left_finger"][k, :3, 3] - poses["right_finger"][k, :3, 3])
        assert gap == pytest.approx(w, abs=1e-12)
    np.testing.assert_allclose(poses["tcp"], T_flange @ trans(0, 0, 0.13), atol=1e-12)
    # No width given = closed.
    closed = arm.link_poses(q[:1])
    np.testing.assert_allclose(closed["left_finger"], closed["right_finger"], atol=1e-12)


def test_grav_mimic_chain(shared_robots: Path) -> None:
    """Grav: outer knuckle = 9.404 w - 0.155; inner knuckle and finger joints mimic it (mimic of a mimic)."""
    urdf = shared_robots / "grav" / "grav.urdf"
    tree = TreeKinematics(urdf, ["finger_width_joint"])
    widths = np.array([0.0, 0.02, 0.05, 0.1])
    poses = tree.link_poses(widths[:, None])
    x = [1, 0, 0]
    for k, w in enumerate(widths):
        theta = 9.404 * w - 0.155
        left_tcp = (trans(0, -0.0325, 0.0825) @ rot(x, theta) @ trans(0, 0, 0.058) @ rot(x, -theta)
                    @ trans(0, 0.010, 0.0235) @ trans(0, 0.0135, 0.036))
        right_tcp = (trans(0, 0.0325, 0.0825) @ rpy(0, 0, np.pi) @ rot(x, theta) @ trans(0, 0, 0.058)
                     @ rot(x, -theta) @ trans(0, 0.010, 0.0235) @ trans(0, 0.0135, 0.036))
        np.testing.assert_allclose(poses["left_finger_tcp"][k], left_tcp, atol=1e-12)
        np.testing.assert_allclose(poses["right_finger_tcp"][k], right_tcp, atol=1e-12)
        np.testing.assert_allclose(poses["left_inner_bar"][k], trans(0, -0.0165, 0.0995) @ rot(x, theta), atol=1e-12)
        # Parallel fingers: the tips keep the base orientation.
        np.testing.assert_allclose(poses["left_finger_tip"][k, :3, :3], np.eye(3), atol=1e-12)


def test_gradients_flow_to_q() -> None:
    arm = ArmKinematics(resolve_urdf("builtin:rizon4"), ARM_JOINTS, tcp_offset_m=(0, 0, 0.13))
    q0 = torch.tensor(CONFIGS[1:3], dtype=torch.float64)
    weights = torch.tensor(np.random.default_rng(0).normal(size=(2, 4, 4)))

    def loss(q: torch.Tensor) -> torch.Tensor:
        return (arm.tcp_pose_torch(q) * weights).sum()

    q = q0.clone().requires_grad_(True)
    loss(q).backward()
    numeric = np.zeros((2, 7))
    eps = 1e-6
    for i in range(2):
        for j in range(7):
            dq = torch.zeros_like(q0)
            dq[i, j] = eps
            numeric[i, j] = (loss(q0 + dq) - loss(q0 - dq)).item() / (2 * eps)
    np.testing.assert_allclose(q.grad.numpy(), numeric, atol=1e-6)
    # Through the full tree too (a finger depends on the arm and the gripper width).
    q = q0.clone().requires_grad_(True)
    width = torch.tensor([0.02, 0.05], dtype=torch.float64, requires_grad=True)
    arm.link_poses_torch(q, width)["left_finger"][:, :3, 3].sum().backward()
    assert torch.all(torch.isfinite(q.grad)) and q.grad.abs().sum() > 0 and width.grad.abs().sum() > 0


def test_limits_and_shapes() -> None:
    arm = ArmKinematics(resolve_urdf("builtin:rizon4"), ARM_JOINTS)
    np.testing.assert_allclose(arm.joint_lower_rad, [-2.7925, -2.2689, -2.9671, -1.8675, -2.9671, -1.3963, -2.9671])
    np.testing.assert_allclose(arm.joint_upper_rad, [2.7925, 2.2689, 2.9671, 2.6878, 2.9671, 4.5379, 2.9671])
    assert arm.tcp_pose(np.zeros((0, 7))).shape == (0, 4, 4)
    assert arm.tcp_pose(np.zeros((2, 3, 7))).shape == (2, 3, 4, 4)
    assert set(arm.link_poses(np.zeros((1, 7)))) == set(arm.link_names)


def test_configuration_errors(tmp_path: Path) -> None:
    urdf = resolve_urdf("builtin:rizon4")
    with pytest.raises(InputError) as err:
        ArmKinematics(urdf, [*ARM_JOINTS[:6], "joint8"])
    assert str(urdf) in str(err.value) and "joint8" in str(err.value)
    with pytest.raises(InputError, match="gripper_width_joint.*revolute"):
        ArmKinematics(urdf, [*ARM_JOINTS[:6], "gripper_width_joint"])
    with pytest.raises(InputError, match="tcp_link 'nowhere'"):
        ArmKinematics(urdf, ARM_JOINTS, tcp_link="nowhere")
    with pytest.raises(InputError, match="joint7.*not between"):
        ArmKinematics(urdf, ARM_JOINTS, tcp_link="link6")
    with pytest.raises(InputError, match="left_finger.*moves with joint 'gripper_width_joint'"):
        ArmKinematics(urdf, ARM_JOINTS, tcp_link="left_finger")
