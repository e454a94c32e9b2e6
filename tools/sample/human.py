"""The operator's arms in the recorded (human) domain: hands around the exoskeleton handles, forearms, sleeves.

Each arm is three rigid parts whose poses follow the handle of the exoskeleton's link7: the hand
(an ellipsoid wrapped around the handle), the forearm (a skin capsule running from the wrist
towards the operator) and the upper arm (a sleeve capsule from the elbow towards the shoulder,
which stands behind the camera, so it leaves the image at the bottom). The forearm direction is
the shoulder direction projected mostly perpendicular to the handle axis, as when one holds a
vertical bar: the hand's pose is the handle's, the forearm comes in from the camera side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tools.sample import shapes
from tools.sample.shapes import Mesh

# Handle of the builtin:airexo2 exoskeleton, link7 frame (see kinematics/descriptions/build.py exo_look):
# a black cylinder along link7's z axis, 72 mm off the wrist axis.
HANDLE_CENTRE_LINK7_M = np.array([0.072, 0.0, 0.02])
HANDLE_AXIS_LINK7 = np.array([0.0, 0.0, 1.0])

SKIN_RGB = (0.86, 0.66, 0.54)
HAND_RGB = (0.89, 0.69, 0.57)
SLEEVE_RGB = (0.16, 0.22, 0.36)

HAND_RADII_M = (0.055, 0.034, 0.048)  # along the hand (fingers), palm thickness, across the palm
FOREARM_LENGTH_M = 0.25
FOREARM_RADIUS_M = 0.031
WRIST_OFFSET_M = 0.075  # handle centre -> wrist, along the forearm
UPPER_ARM_LENGTH_M = 0.3  # long enough to leave the image; the shoulder itself is never seen
UPPER_ARM_RADIUS_M = 0.043
FOREARM_TILT = 0.35
"""How much of the shoulder direction's component along the handle axis the forearm keeps (wrist flexion)."""

SHOULDER_WORLD_M = {"left": np.array([-0.38, -0.62, 0.3]), "right": np.array([0.38, -0.62, 0.3])}
"""The operator stands at the camera side of the table, shoulders a little below and beside the camera."""


@dataclass(frozen=True)
class HumanPart:
    """A rigid part of the operator's arm, in its own frame."""

    name: str
    mesh: Mesh
    color_rgb: tuple[float, float, float]


def human_arm_parts(arm: str, hand_rgb: tuple[float, float, float] = HAND_RGB,
                    skin_rgb: tuple[float, float, float] = SKIN_RGB,
                    sleeve_rgb: tuple[float, float, float] = SLEEVE_RGB) -> list[HumanPart]:
    """The meshes of one operator arm (hand, forearm, upper arm), named ``<arm>_hand`` etc.

    The colours default to the sample's; ``--hard`` passes colours close to the table's and the wall's.
    """
    return [
        HumanPart(f"{arm}_hand", shapes.ellipsoid(HAND_RADII_M), hand_rgb),
        HumanPart(f"{arm}_forearm", shapes.capsule_z(FOREARM_LENGTH_M, FOREARM_RADIUS_M), skin_rgb),
        HumanPart(f"{arm}_upper_arm", shapes.capsule_z(UPPER_ARM_LENGTH_M, UPPER_ARM_RADIUS_M), sleeve_rgb),
    ]


def human_arm_poses(arm: str, T_world_link7: np.ndarray) -> dict[str, np.ndarray]:
    """World poses (N, 4, 4) of the arm's parts for exoskeleton link7 poses ``T_world_link7`` (N, 4, 4)."""
    n = T_world_link7.shape[0]
    shoulder = SHOULDER_WORLD_M[arm]
    out = {f"{arm}_hand": np.zeros((n, 4, 4)), f"{arm}_forearm": np.zeros((n, 4, 4)),
           f"{arm}_upper_arm": np.zeros((n, 4, 4))}
    for i in range(n):
        T = T_world_link7[i]
        centre = T[:3, :3] @ HANDLE_CENTRE_LINK7_M + T[:3, 3]
        axis = T[:3, :3] @ HANDLE_AXIS_LINK7
        to_shoulder = shoulder - centre
        along = np.dot(to_shoulder, axis) * axis
        d = (to_shoulder - along) + FOREARM_TILT * along
        d /= np.linalg.norm(d)
        # Hand: x along the fingers (away from the operator), z along the handle; palm on the operator side.
        # Fist centred just beyond the handle (fingers wrap its far side), so it shows past the forearm.
        out[f"{arm}_hand"][i] = shapes.frame_from_z(centre - 0.01 * d, axis, -d)
        wrist = centre + WRIST_OFFSET_M * d
        elbow = wrist + FOREARM_LENGTH_M * d
        out[f"{arm}_forearm"][i] = shapes.frame_from_z(wrist, d, axis)
        up = shoulder - elbow
        out[f"{arm}_upper_arm"][i] = shapes.frame_from_z(elbow, up, axis)
    return out
