"""The sample's workspace: global camera, table, objects, basket and where the two arms stand.

World frame ``world``: z up, the table top at z = 0, x to the right and y away from the camera
as the camera sees it. The camera sits in front of the table, about a metre from its centre,
looking down at it; the two arm bases stand on the table's left and right edges and reach
inwards, like a dual-arm robot seen by a global camera, and the operator's forearms come in
from the camera side to hold the exoskeleton's handles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.calibration import CameraIntrinsics
from tools.sample import shapes
from tools.sample.shapes import Mesh

IMAGE_WIDTH = 640
IMAGE_HEIGHT = 360
FOCAL_PX = 460.0

TABLE_SIZE_M = (1.5, 1.0, 0.03)
TABLE_CENTRE_Y_M = 0.2
FLOOR_Z_M = -0.74
BACK_WALL_Y_M = 1.6

TASK_TEXT = "collect the toys into the basket"


@dataclass(frozen=True)
class SceneObject:
    """A rigid thing in the workspace. Its frame sits at the bottom-face centre; ``T_world_object`` is its rest pose."""

    name: str
    mesh: Mesh
    color_rgb: tuple[float, float, float]
    T_world_object: np.ndarray
    side: str | None = None  # the arm that may pick it ("left"/"right"); None = not graspable
    grasp_width_m: float = 0.0  # gripper opening that holds it (across its narrow side)
    height_m: float = 0.0
    texture: str | None = None  # procedural pattern applied after rendering ("wood", "floor", "wall")


@dataclass(frozen=True)
class Scene:
    """Everything fixed for a session: camera, static geometry, objects, arm bases, basket slots."""

    intrinsics: CameraIntrinsics
    T_camera_world: np.ndarray
    T_world_base: dict[str, np.ndarray]
    static: list[SceneObject]
    objects: list[SceneObject]
    basket: SceneObject
    place_xy_world: dict[str, np.ndarray]  # where each arm drops its object, inside the basket
    basket_floor_z_m: float = 0.0

    @property
    def arms(self) -> list[str]:
        return list(self.T_world_base)

    def T_camera_base(self, arm: str) -> np.ndarray:
        """Maps points in ``arm``'s base frame (URDF root link) into the camera frame."""
        return self.T_camera_world @ self.T_world_base[arm]

    def objects_for(self, arm: str) -> list[SceneObject]:
        return [o for o in self.objects if o.side == arm]


def _intrinsics(rng: np.random.Generator) -> CameraIntrinsics:
    # A RealSense D4xx colour stream at 640x360: ~460 px focal, principal point within a few px of centre.
    fx = FOCAL_PX + rng.uniform(-2.0, 2.0)
    fy = fx + rng.uniform(-0.8, 0.8)
    cx = IMAGE_WIDTH / 2 + rng.uniform(-4.0, 4.0)
    cy = IMAGE_HEIGHT / 2 + rng.uniform(-3.0, 3.0)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(width=IMAGE_WIDTH, height=IMAGE_HEIGHT, K=K)


def build_scene(rng: np.random.Generator) -> Scene:
    """The session's workspace; small random variations in camera pose, intrinsics and object layout."""
    intrinsics = _intrinsics(rng)
    eye = np.array([0.0, -0.92, 0.95]) + rng.uniform(-0.02, 0.02, size=3)
    target = np.array([0.0, 0.28, 0.32]) + rng.uniform(-0.02, 0.02, size=3)
    T_world_camera = shapes.look_at(eye, target)
    T_camera_world = shapes.invert(T_world_camera)

    # Arm bases on the left and right table edges; each base's x axis points into the workspace
    # (slightly away from the camera) so the arms reach inwards and forwards.
    T_world_base = {
        "left": shapes.pose((-0.58, 0.38, 0.0), yaw_rad=np.deg2rad(-15.0) + rng.uniform(-0.03, 0.03)),
        "right": shapes.pose((0.58, 0.38, 0.0), yaw_rad=np.deg2rad(195.0) + rng.uniform(-0.03, 0.03)),
    }

    tx, ty, tz = TABLE_SIZE_M
    static = [
        SceneObject("table", shapes.box((tx, ty, tz)), (0.60, 0.45, 0.30),
                    shapes.pose((0.0, TABLE_CENTRE_Y_M, -tz)), texture="wood"),
        SceneObject("floor", shapes.box((6.0, 6.0, 0.01)), (0.42, 0.43, 0.45),
                    shapes.pose((0.0, 1.0, FLOOR_Z_M - 0.01)), texture="floor"),
        SceneObject("back_wall", shapes.box((6.0, 0.05, 3.0)), (0.80, 0.78, 0.72),
                    shapes.pose((0.0, BACK_WALL_Y_M, FLOOR_Z_M)), texture="wall"),
        # Pedestal plates under the arm bases, like the mounting plates of a real dual-arm setup.
        *[SceneObject(f"{arm}_mount", shapes.cylinder(0.085, 0.012), (0.18, 0.18, 0.2),
                      T @ shapes.translation((0.0, 0.0, -0.012))) for arm, T in T_world_base.items()],
    ]

    basket_size = (0.26, 0.19, 0.085)
    basket_xy = np.array([0.0, 0.45]) + rng.uniform(-0.02, 0.02, size=2)
    basket = SceneObject("basket", shapes.open_box(basket_size, 0.008), (0.70, 0.52, 0.28),
                         shapes.pose((*basket_xy, 0.0), rng.uniform(-0.08, 0.08)), height_m=basket_size[2])
    place_xy = {"left": basket_xy + np.array([-0.06, 0.0]), "right": basket_xy + np.array([0.06, 0.0])}

    # Toys: each side's arm picks from the toys on its side of the table. Distinct colours help masks.
    toy_specs = [
        ("red_block", "left", shapes.box((0.05, 0.05, 0.05)), (0.85, 0.12, 0.10), (-0.20, 0.12)),
        ("blue_can", "left", shapes.cylinder(0.028, 0.09), (0.12, 0.30, 0.82), (-0.10, 0.26)),
        ("purple_block", "left", shapes.box((0.06, 0.04, 0.065)), (0.50, 0.20, 0.65), (-0.26, 0.0)),
        ("yellow_block", "right", shapes.box((0.065, 0.045, 0.055)), (0.95, 0.80, 0.10), (0.20, 0.12)),
        ("green_can", "right", shapes.cylinder(0.032, 0.07), (0.15, 0.62, 0.22), (0.10, 0.26)),
        ("orange_cup", "right", shapes.cylinder(0.03, 0.075), (0.95, 0.48, 0.10), (0.26, 0.0)),
    ]
    objects = []
    for name, side, mesh, color, xy in toy_specs:
        extent = np.ptp(mesh[0], axis=0)
        xy_j = np.asarray(xy) + rng.uniform(-0.02, 0.02, size=2)
        objects.append(SceneObject(name, mesh, color, shapes.pose((*xy_j, 0.0), rng.uniform(-0.6, 0.6)),
                                   side=side, grasp_width_m=float(min(extent[0], extent[1])),
                                   height_m=float(extent[2])))
    return Scene(intrinsics=intrinsics, T_camera_world=T_camera_world, T_world_base=T_world_base,
                 static=static, objects=objects, basket=basket, place_xy_world=place_xy,
                 basket_floor_z_m=0.008)
