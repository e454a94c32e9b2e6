"""Renders from the episode's link poses (:mod:`render`): :class:`EpisodeRenders` over built :class:`RenderModels`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.chain import LinkPosesByFrame
from stages.visual.frames import ExoFrame, RobotFrame


@dataclass
class RenderModels:
    """The built renderers for one (robot, exoskeleton, camera, arms) combination and their part tables
    (arm -> link -> part ids). Building takes seconds (meshes, BVHs): callers reuse it across episodes."""

    robot: Any  # render.renderer.Renderer
    exo: Any
    robot_parts: dict[str, dict[str, list[int]]]
    exo_parts: dict[str, dict[str, list[int]]]


def build_render_models(robot_path: str | Path, exo_path: str | Path, intrinsics: Any, arms: Sequence[str],
                        n_threads: int = 0) -> RenderModels:
    """One renderer per model, each arm's copy of the URDF added to it (resolved URDF paths)."""
    from render.renderer import Renderer

    robot, exo = Renderer(intrinsics, n_threads=n_threads), Renderer(intrinsics, n_threads=n_threads)
    robot_parts: dict[str, dict[str, list[int]]] = {}
    exo_parts: dict[str, dict[str, list[int]]] = {}
    for arm in arms:
        robot_parts[arm] = robot.add_urdf(robot_path)
        exo_parts[arm] = exo.add_urdf(exo_path)
    return RenderModels(robot, exo, robot_parts, exo_parts)


class EpisodeRenders:
    """:class:`RenderSource` for an episode: robot and exoskeleton URDFs posed by the recorded joints.

    One renderer per model (``models``: geometry built once and reused across episodes, parts moved per
    frame); the link poses (arm -> link -> (N, 4, 4) ``T_base_link``, or per arm a
    :class:`~kinematics.chain.LinkPosesByFrame` that computes one frame's when asked) are the pose stage's.
    Both models are posed by the same robot joint angles (the exoskeleton is kinematically isomorphic to the
    robot, which is the point of its design), so ``exo_link_poses`` may be ``robot_link_poses``.
    """

    def __init__(
        self,
        models: RenderModels,
        robot_link_poses: Mapping[str, Mapping[str, np.ndarray] | LinkPosesByFrame],
        exo_link_poses: Mapping[str, Mapping[str, np.ndarray] | LinkPosesByFrame],
        T_camera_base: Mapping[str, np.ndarray],
        seed_links: Sequence[str] = ("link7",),
        grip_links: Sequence[str] = ("left_finger", "right_finger"),
    ) -> None:
        m = models
        self._arms = list(robot_link_poses)
        self._robot, self._exo = m.robot, m.exo
        self._robot_parts, self._exo_parts = m.robot_parts, m.exo_parts
        self._T = {a: np.asarray(T_camera_base[a], dtype=np.float64) for a in self._arms}
        self._robot_poses = {a: robot_link_poses[a] for a in self._arms}
        self._exo_poses = {a: exo_link_poses[a] for a in self._arms}
        seed_ids: list[int] = []
        grip_ids: list[int] = []
        for arm in self._arms:
            parts = self._exo_parts[arm]
            links = [ln for ln in seed_links if ln in parts] or [
                ln for ln in parts if not any(k in ln for k in ("finger", "gripper"))
            ]
            for ln in links:
                seed_ids.extend(parts[ln])
            for ln in grip_links:
                grip_ids.extend(parts.get(ln, []))
        self._seed_ids = np.array(sorted(set(seed_ids)), dtype=np.int32)
        self._grip_ids = np.array(sorted(set(grip_ids)), dtype=np.int32)
        # part id -> bool lookup tables (index = id + 1, so that -1 "no hit" maps to False): one
        # gather per frame instead of np.isin's sort-based test.
        n_ids = m.exo.first_part_id + len(m.exo.part_names) + 1
        self._seed_lut = np.zeros(n_ids, bool)
        self._seed_lut[self._seed_ids + 1] = True
        self._grip_lut = np.zeros(n_ids, bool)
        self._grip_lut[self._grip_ids + 1] = True

    def _poses(self, parts: dict[str, dict[str, list[int]]],
               poses: Mapping[str, Mapping[str, np.ndarray] | LinkPosesByFrame], i: int
               ) -> dict[int, np.ndarray]:
        from render.renderer import part_poses_from_links

        out: dict[int, np.ndarray] = {}
        for arm in self._arms:
            links = poses[arm]
            if isinstance(links, LinkPosesByFrame):  # computed for this frame only
                out.update(part_poses_from_links(parts[arm], self._T[arm], links.at(i), strict=False))
            else:
                out.update(part_poses_from_links(parts[arm], self._T[arm], links, frame=i, strict=False))
        return out

    def exo(self, i: int) -> ExoFrame:
        r = self._exo.render(self._poses(self._exo_parts, self._exo_poses, i), shade=False)
        mask = r.mask
        seed = self._lookup(self._seed_lut, r.part_id, mask) if self._seed_ids.size else mask.copy()
        grip = self._lookup(self._grip_lut, r.part_id, mask) if self._grip_ids.size else None
        return ExoFrame(mask=mask, seed_mask=seed, depth_m=r.depth_m, grip_mask=grip)

    @staticmethod
    def _lookup(lut: np.ndarray, part_id: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``lut[part_id + 1]`` as an (H, W) bool image, looked up on the silhouette's bounding box only
        (every other pixel is "no part", False): the exoskeleton covers a small part of the frame."""
        from stages.masks import bbox

        out = np.zeros(mask.shape, dtype=bool)
        box = bbox(mask)
        if box is not None:
            out[box] = lut[part_id[box] + 1]
        return out

    def robot(self, i: int) -> RobotFrame:
        r = self._robot.render(self._poses(self._robot_parts, self._robot_poses, i), shade=True)
        return RobotFrame(rgb=r.rgb, depth_m=r.depth_m)

