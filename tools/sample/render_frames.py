"""Render the sample's frames in both domains with ``render.Renderer`` (Open3D ray casting on the CPU).

Recorded (human) domain: workspace + toys + exoskeleton arms + operator's arms.
Robot domain (ground truth, teleop): workspace + toys + robot arms.
Reference: workspace + toys at rest.
``hard=True`` adds the hard cases' human-domain parts (``tools.sample.hard``) and their colours.

The static workspace (table, floor, wall, mounts, basket) never moves, so it is rendered once and
textured once; each frame renders only the moving parts and composites them over it by depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from render.renderer import Renderer, RenderResult, part_poses_from_links
from render.urdf_visuals import load_visuals
from tools.sample import hard as hard_cases
from tools.sample import human
from tools.sample.scene import Scene

DYNAMIC_FIRST_ID = 1000
"""Part ids of the moving parts start here (the static renderer's start at 0)."""


@dataclass
class DomainFrame:
    """One clean (noise-free) render: shaded colour, z-depth, normals, and masks of interest."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, 0 = nothing
    normal_camera: np.ndarray  # (H, W, 3) float32
    human_mask: np.ndarray  # (H, W) bool: operator + exoskeleton pixels (recorded domain), else all False
    robot_mask: np.ndarray  # (H, W) bool: robot pixels (robot domain), else all False
    part_id: np.ndarray | None = None  # (H, W) int32: the visible part (SampleRenderer ids), -1 = none
    human_case: np.ndarray | None = None  # (H, W) uint8: hard.HUMAN_CASES code (recorded domain), else 0


def add_urdf_merged(renderer: Renderer, urdf_path: str, prefix: str) -> dict[str, list[int]]:
    """Add a URDF with one part per link (its visuals merged, colours per triangle); returns link -> [part id].

    ``Renderer.add_urdf`` makes one part per visual (a link has one per material); every part
    costs a hull projection and a ray-cast call per frame, so merging halves the per-frame cost.
    """
    by_link: dict[str, list] = {}
    for vis in load_visuals(urdf_path):
        by_link.setdefault(vis.link, []).append(vis)
    out: dict[str, list[int]] = {}
    for link, visuals in by_link.items():
        verts, tris, colors, base = [], [], [], 0
        for vis in visuals:
            verts.append(vis.vertices_link)
            tris.append(vis.triangles + base)
            base += len(vis.vertices_link)
            fc = vis.face_colors_rgb if vis.face_colors_rgb is not None else np.broadcast_to(
                vis.color_rgb, (len(vis.triangles), 3))
            colors.append(fc)
        out[link] = [renderer.add_part(f"{prefix}/{link}", np.concatenate(verts), np.concatenate(tris),
                                       np.concatenate(colors).astype(np.float64))]
    return out


def _texture(name: str, xyz_world: np.ndarray) -> np.ndarray:
    """Brightness factor (N,) of a procedural pattern at world points (N, 3): wood grain, floor tiles, wall."""
    x, y, z = xyz_world[:, 0], xyz_world[:, 1], xyz_world[:, 2]
    if name == "wood":
        # Planks 14 cm wide along y, grain rings along x that wander a little.
        plank = np.floor((x + 0.7) / 0.14)
        grain = np.sin(2 * np.pi * (y * 9.0 + 0.6 * np.sin(x * 13.0 + plank * 1.7) + plank * 0.37))
        seam = np.abs(((x + 0.7) / 0.14) % 1.0 - 0.5) > 0.485
        return 1.0 + 0.06 * grain + 0.04 * np.sin(plank * 2.3) - 0.25 * seam
    if name == "floor":
        tile = (np.floor(x / 0.5) + np.floor(y / 0.5)) % 2
        return 0.92 + 0.08 * tile
    if name == "wall":
        return 1.0 - 0.04 * np.clip(1.0 - z, 0.0, 1.0)
    return np.ones_like(x)


class SampleRenderer:
    """All renderers of one session: the static workspace (rendered once) and every moving part."""

    def __init__(self, scene: Scene, robot_urdf: str, exo_urdf: str, hard: bool = False) -> None:
        self.scene = scene
        self.hard = hard
        K = scene.intrinsics.K
        static = Renderer(scene.intrinsics, first_part_id=0)
        static_ids: dict[int, np.ndarray] = {}
        texture_of: dict[int, str] = {}
        for obj in [*scene.static, scene.basket]:
            pid = static.add_part(obj.name, *obj.mesh, obj.color_rgb)
            static_ids[pid] = scene.T_camera_world @ obj.T_world_object
            if obj.texture:
                texture_of[pid] = obj.texture
        bg = static.render(static_ids)
        # Texture the workspace once: modulate its shaded colour by a pattern fixed in the world.
        h, w = bg.depth_m.shape
        rgb = bg.rgb.astype(np.float32)
        vs, us = np.mgrid[0:h, 0:w]
        T_world_camera = np.linalg.inv(scene.T_camera_world)
        for pid, name in texture_of.items():
            sel = bg.part_id == pid
            z = bg.depth_m[sel]
            p_cam = np.stack([(us[sel] - K[0, 2]) / K[0, 0] * z, (vs[sel] - K[1, 2]) / K[1, 1] * z, z], axis=1)
            p_world = p_cam @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
            rgb[sel] *= _texture(name, p_world)[:, None]
        self.background = RenderResult(depth_m=bg.depth_m, part_id=bg.part_id, normal_camera=bg.normal_camera,
                                       rgb=np.clip(rgb, 0, 255).astype(np.uint8))

        dyn = Renderer(scene.intrinsics, first_part_id=DYNAMIC_FIRST_ID)
        self.dynamic = dyn
        self.object_ids = {o.name: dyn.add_part(o.name, *o.mesh, o.color_rgb) for o in scene.objects}
        self.exo_links: dict[str, dict[str, list[int]]] = {}
        self.robot_links: dict[str, dict[str, list[int]]] = {}
        self.human_ids: dict[str, dict[str, int]] = {}
        colours = ((hard_cases.HARD_HAND_RGB, hard_cases.HARD_SKIN_RGB, hard_cases.HARD_SLEEVE_RGB) if hard
                   else (human.HAND_RGB, human.SKIN_RGB, human.SLEEVE_RGB))
        for arm in scene.arms:
            self.exo_links[arm] = add_urdf_merged(dyn, exo_urdf, f"{arm}_exo")
            self.robot_links[arm] = add_urdf_merged(dyn, robot_urdf, f"{arm}_robot")
            self.human_ids[arm] = {p.name: dyn.add_part(p.name, *p.mesh, p.color_rgb)
                                   for p in human.human_arm_parts(arm, *colours)}
        # The hard parts come after every default part, so the default parts keep their ids.
        self.hard_ids: dict[str, int] = {}
        hard_case_of: dict[int, int] = {}
        if hard:
            for p in hard_cases.hard_parts(scene.arms):
                self.hard_ids[p.name] = dyn.add_part(p.name, *p.mesh, p.face_rgb)
                hard_case_of[self.hard_ids[p.name]] = hard_cases.HUMAN_CASES[p.case]
        exo_ids = {i for arm in scene.arms for ids in self.exo_links[arm].values() for i in ids}
        operator_ids = {i for arm in scene.arms for i in self.human_ids[arm].values()}
        self._robot_set = np.array(sorted({i for arm in scene.arms for ids in self.robot_links[arm].values()
                                           for i in ids}))
        # Lookup tables indexed by part id + 1 (so -1, nothing, is row 0): one gather per frame.
        n_lut = DYNAMIC_FIRST_ID + len(dyn.part_names) + 1
        self._human_case_lut = np.zeros(n_lut, np.uint8)
        self._human_case_lut[np.array(sorted(exo_ids | operator_ids)) + 1] = hard_cases.HUMAN_CASES["exo_arm"]
        # The operator's arms' skin and cloth (hands, forearms, upper arms, loose sleeves; not the exoskeleton).
        self._arm_lut = np.zeros(n_lut, bool)
        self._arm_lut[np.array(sorted(operator_ids)) + 1] = True
        for pid, code in hard_case_of.items():
            self._human_case_lut[pid + 1] = code
            self._arm_lut[pid + 1] = code == hard_cases.HUMAN_CASES["loose_sleeve"]
        self._object_lut = np.full(n_lut, -1, np.int16)  # index into scene.objects
        for k, obj in enumerate(scene.objects):
            self._object_lut[self.object_ids[obj.name] + 1] = k

    def object_index(self, part_id: np.ndarray) -> np.ndarray:
        """(H, W) int16: index into ``scene.objects`` of the object seen at each pixel, -1 = none."""
        return self._object_lut[part_id + 1]

    def arm_mask(self, part_id: np.ndarray) -> np.ndarray:
        """(H, W) bool: the exoskeleton operator's arms (hands, forearms, upper arms, loose sleeves)."""
        return self._arm_lut[part_id + 1]

    def _objects(self, T_world_objects: dict[str, np.ndarray]) -> dict[int, np.ndarray]:
        return {self.object_ids[name]: self.scene.T_camera_world @ T for name, T in T_world_objects.items()}

    def _finish(self, poses: dict[int, np.ndarray], human_domain: bool, robot_domain: bool) -> DomainFrame:
        bg, dyn = self.background, self.dynamic.render(poses)
        # Two-layer z-composite by masked assignment (render.composite's general N-way gather is
        # several times slower, and this runs twice per frame).
        front = (dyn.depth_m > 0) & ((dyn.depth_m < bg.depth_m) | (bg.depth_m <= 0))
        rgb, depth, normal, part_id = bg.rgb.copy(), bg.depth_m.copy(), bg.normal_camera.copy(), bg.part_id.copy()
        rgb[front], depth[front], normal[front], part_id[front] = (dyn.rgb[front], dyn.depth_m[front],
                                                                   dyn.normal_camera[front], dyn.part_id[front])
        human_case = self._human_case_lut[part_id + 1] if human_domain else np.zeros(part_id.shape, np.uint8)
        robot_mask = np.isin(part_id, self._robot_set) if robot_domain else np.zeros(part_id.shape, bool)
        return DomainFrame(rgb=rgb, depth_m=depth, normal_camera=normal, human_mask=human_case > 0,
                           robot_mask=robot_mask, part_id=part_id, human_case=human_case)

    def render_recorded(self, T_world_objects: dict[str, np.ndarray], link_poses: dict[str, dict[str, np.ndarray]],
                        human_poses_world: dict[str, dict[str, np.ndarray]],
                        hard_poses_world: dict[str, np.ndarray] | None = None) -> DomainFrame:
        """Human domain: exoskeleton at ``link_poses[arm]`` (T_base_link), operator parts at world poses.

        ``hard_poses_world``: world poses of the hard parts to show (``hard=True`` renderers; name -> 4x4).
        """
        poses = self._objects(T_world_objects)
        for arm in self.scene.arms:
            poses.update(part_poses_from_links(self.exo_links[arm], self.scene.T_camera_base(arm), link_poses[arm]))
            for name, T in human_poses_world[arm].items():
                poses[self.human_ids[arm][name]] = self.scene.T_camera_world @ T
        for name, T in (hard_poses_world or {}).items():
            poses[self.hard_ids[name]] = self.scene.T_camera_world @ T
        return self._finish(poses, human_domain=True, robot_domain=False)

    def render_robot(self, T_world_objects: dict[str, np.ndarray],
                     link_poses: dict[str, dict[str, np.ndarray]]) -> DomainFrame:
        """Robot domain: the robot arms at ``link_poses[arm]`` (T_base_link per link)."""
        poses = self._objects(T_world_objects)
        for arm in self.scene.arms:
            poses.update(part_poses_from_links(self.robot_links[arm], self.scene.T_camera_base(arm),
                                               link_poses[arm]))
        return self._finish(poses, human_domain=False, robot_domain=True)

    def render_reference(self, T_world_objects: dict[str, np.ndarray]) -> DomainFrame:
        """The empty workspace: toys at rest, nobody and nothing else."""
        return self._finish(self._objects(T_world_objects), human_domain=False, robot_domain=False)
