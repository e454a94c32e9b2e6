"""Per-process resources the stages are given: built once per process (a dask worker, or this one), reused
across episodes.

Stages are pure functions of their inputs and of the resources they are handed; building those (URDF chains,
renderer geometry and BVHs, Stable Diffusion weights, the empty-workspace reference) takes seconds to minutes,
so this module builds them on first use and keeps them for later episodes of the same process. Renderers and
diffusion models are large: only one dataset's are kept at a time (a new combination replaces the old one);
kinematic chains and the reference are small and are kept by key.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.dag import RunContext

if TYPE_CHECKING:
    from kinematics.chain import ArmKinematics
    from stages.refine import ControlNetConfig, DiffusionResources
    from stages.visual import EpisodeRenders
    from stages.visual.renders import RenderModels

_arm_cache: dict[Any, Any] = {}
_link_cache: dict[Any, Any] = {}
_reference_cache: dict[Any, Any] = {}
_render_cache: dict[tuple, Any] = {}
"""Built renderers (one combination at a time). A renderer draws only the parts it is given poses for, so
sharing it between episodes is safe."""
_diffusion_cache: dict[tuple, Any] = {}
"""Loaded Stable Diffusion + ControlNet (one at a time: loading takes seconds and gigabytes)."""


_urdf_paths: dict[str, Path] = {}


def urdf_path(spec: str) -> Path:
    """``kinematics.descriptions.resolve_urdf`` once per process and spec.

    Resolving also parses the URDF and checks that every mesh exists; the run does that once at load
    (``pipeline.run``), so the resources built for every episode need not parse it again.
    """
    if spec not in _urdf_paths:
        from kinematics.descriptions import resolve_urdf

        _urdf_paths[spec] = resolve_urdf(spec)
    return _urdf_paths[spec]


def arm_kinematics(ctx: RunContext) -> dict[str, ArmKinematics]:
    """One ``ArmKinematics`` per arm of the robot URDF (the chain is expensive to build)."""
    from kinematics.chain import ArmKinematics
    cfg = ctx.config
    key = (cfg.robot_urdf, tuple((a, s.joints, s.tcp_link, s.tcp_offset_m) for a, s in cfg.arms.items()))
    if key not in _arm_cache:
        urdf = urdf_path(cfg.robot_urdf)
        _arm_cache[key] = {arm: ArmKinematics(urdf, list(spec.joints), tcp_link=spec.tcp_link,
                                              tcp_offset_m=spec.tcp_offset_m)
                           for arm, spec in cfg.arms.items()}
    return _arm_cache[key]


def link_kinematics(urdf: str, joint_names: Mapping[str, Sequence[str]]) -> dict[str, ArmKinematics]:
    """One ``ArmKinematics`` per arm of ``urdf`` built with the default TCP, for link poses only.

    (``link_poses`` depends on the URDF, the arm joints and the gripper joint, not on the TCP; the default
    TCP is what the visual chain always built, so a URDF's error messages stay the same.)
    """
    from kinematics.chain import ArmKinematics
    path = urdf_path(urdf)
    key = (str(path), tuple((a, tuple(j)) for a, j in joint_names.items()))
    if key not in _link_cache:
        _link_cache[key] = {arm: ArmKinematics(path, list(joints)) for arm, joints in joint_names.items()}
    return _link_cache[key]


def exo_kinematics(ctx: RunContext) -> dict[str, ArmKinematics] | None:
    """The exoskeleton's per-arm kinematics for its link poses, or None when its URDF is the robot's (the
    robot's link poses serve both)."""
    cfg = ctx.config
    if urdf_path(cfg.exoskeleton_urdf) == urdf_path(cfg.robot_urdf):
        return None
    return link_kinematics(cfg.exoskeleton_urdf, {a: s.joints for a, s in cfg.arms.items()})


def reference_scene(ctx: RunContext) -> Any:
    """The empty-workspace reference (``reference.mcap``) for the depth adaptor, or None."""
    path = ctx.dataset_root / "reference.mcap"
    if not path.is_file():
        return None
    if path not in _reference_cache:
        from stages.depth_adapt import reference_scene as build
        from stages.ingest import read_reference

        depth_mm, rgb = read_reference(path, with_color=True, salvage=ctx.salvage)
        _reference_cache[path] = build(depth_mm, rgb)
    return _reference_cache[path]


def render_models(robot_urdf: str, exo_urdf: str, intrinsics: Any, arms: Sequence[str],
                  n_threads: int = 0) -> RenderModels:
    """The robot and exoskeleton renderers (geometry of every arm, part tables) for one camera, cached."""
    from stages.visual.renders import build_render_models

    robot_path, exo_path = urdf_path(robot_urdf), urdf_path(exo_urdf)
    key = (str(robot_path), str(exo_path), int(intrinsics.width), int(intrinsics.height),
           np.asarray(intrinsics.K, dtype=float).tobytes(), np.asarray(intrinsics.D, dtype=float).tobytes(),
           tuple(arms), n_threads)
    if key not in _render_cache:
        built = build_render_models(robot_path, exo_path, intrinsics, arms, n_threads)
        _render_cache.clear()  # one dataset at a time: don't hold on to the previous one's meshes
        _render_cache[key] = built
    return _render_cache[key]


def controlnet_models(config: ControlNetConfig) -> DiffusionResources:
    """The ControlNet refiner's loaded models for ``config`` (weights checked first), cached."""
    from stages.refine import diffusion_key, load_diffusion

    config.check_weights()
    key = diffusion_key(config)
    if key not in _diffusion_cache:
        _diffusion_cache.clear()
        _diffusion_cache[key] = load_diffusion(config)
    return _diffusion_cache[key]


def episode_renders(
    joints_rad: Mapping[str, np.ndarray],
    gripper_width_m: Mapping[str, np.ndarray],
    intrinsics: Any,
    T_camera_base: Mapping[str, np.ndarray],
    robot_urdf: str,
    exo_urdf: str,
    joint_names: Mapping[str, Sequence[str]],
    seed_links: Sequence[str] = ("link7",),
    grip_links: Sequence[str] = ("left_finger", "right_finger"),
    n_threads: int = 0,
) -> EpisodeRenders:
    """An :class:`~stages.visual.EpisodeRenders` straight from joint angles (tools and tests that have no
    pose stage): cached renderers, link poses by forward kinematics here."""
    from stages.visual import EpisodeRenders

    arms = list(joints_rad)
    names = {a: joint_names[a] for a in arms}
    models = render_models(robot_urdf, exo_urdf, intrinsics, arms, n_threads)
    robot_kin = link_kinematics(robot_urdf, names)
    same = urdf_path(exo_urdf) == urdf_path(robot_urdf)
    exo_kin = robot_kin if same else link_kinematics(exo_urdf, names)
    robot_poses: dict[str, dict[str, np.ndarray]] = {}
    exo_poses: dict[str, dict[str, np.ndarray]] = {}
    for arm in arms:
        q = np.array(joints_rad[arm], dtype=np.float64)  # a writable copy: inputs may be read-only maps
        g = np.array(gripper_width_m[arm], dtype=np.float64)
        robot_poses[arm] = robot_kin[arm].link_poses(q, g)
        exo_poses[arm] = robot_poses[arm] if same else exo_kin[arm].link_poses(q, g)
    return EpisodeRenders(models, robot_poses, exo_poses, T_camera_base, seed_links, grip_links)


def warm_up(dataset_root: str) -> None:
    """Import the stage modules and build the arm kinematics in this process (the benchmark's warm-up)."""
    import stages.encoder_to_pose  # noqa: F401
    import stages.filter  # noqa: F401
    import stages.ingest  # noqa: F401
    from schemas.calibration import load_calibration
    from schemas.config import DatasetPaths, load_dataset_config

    paths = DatasetPaths(Path(dataset_root))
    ctx = RunContext(dataset_root=paths.root, config=load_dataset_config(paths.dataset_yaml),
                     calibration=load_calibration(paths.calibration_yaml))
    arm_kinematics(ctx)
