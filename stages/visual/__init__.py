"""The visual adaptors chained: recorded RGB-D of a human in an exoskeleton -> pseudo-robot RGB-D.

Per episode, two streaming passes over the frames (state is a fixed number of (H, W) images, so
memory is flat in episode length; the outputs are written into caller-provided arrays, which may be
memmaps):

* **pre-pass**: the static background depth, the median of ``background_samples`` evenly spaced
  frames with the rendered exoskeleton excluded (the reference depth where no sample is left);
* **pass A** (exoskeleton render + :mod:`stages.masks`): the human/exoskeleton mask of every frame,
  and the first-seen background (:class:`stages.inpaint.FirstSeen`) so the inpainter can also look
  *forward* in time for pixels hidden since the first frame;
* **pass B** (robot render + :mod:`stages.inpaint` + :mod:`stages.refine` + :mod:`stages.overlay`
  + :mod:`stages.depth_adapt`): inpaint, harmonise the robot, z-test composite, adapt depth.

The chain needs from the renderers only an :class:`ExoFrame` and a :class:`RobotFrame` per frame
(see :class:`RenderSource`); :class:`EpisodeRenders` provides them from the pose stage's link poses, the
calibration and the built renderers (:class:`RenderModels`, :mod:`render`).

Files: :mod:`~stages.visual.config` (:class:`VisualConfig`), :mod:`~stages.visual.profile` (:class:`Profile`),
:mod:`~stages.visual.frames` (the frame types), :mod:`~stages.visual.chain` (the passes),
:mod:`~stages.visual.renders` (:class:`EpisodeRenders`); this module: the stage's entry, :func:`visual_episode`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from schemas.episode import IngestedEpisode, PoseEpisode, VisualEpisode
from stages.depth_adapt import ReferenceScene
from stages.refine import DiffusionResources
from stages.visual.chain import adapt_visual, compute_masks, iter_adapted
from stages.visual.config import VisualConfig
from stages.visual.frames import AdaptedFrame, ExoFrame, RenderSource, RobotFrame, SceneFrame
from stages.visual.profile import Profile
from stages.visual.renders import EpisodeRenders, RenderModels, build_render_models

if TYPE_CHECKING:
    from schemas.calibration import Calibration

__all__ = ["AdaptedFrame", "EpisodeRenders", "ExoFrame", "Profile", "RenderModels", "RenderSource", "RobotFrame",
           "SceneFrame", "VisualConfig", "adapt_visual", "build_render_models", "compute_masks", "iter_adapted",
           "visual_episode"]



def visual_episode(
    ep: IngestedEpisode,
    pose: PoseEpisode,
    calibration: Calibration,
    models: RenderModels,
    reference: ReferenceScene | None = None,
    visual: VisualConfig | None = None,
    out: VisualEpisode | None = None,
    profile: Profile | None = None,
    on_frame: Callable[[AdaptedFrame], None] | None = None,
    frame_keep: np.ndarray | None = None,
    diffusion: DiffusionResources | None = None,
) -> VisualEpisode:
    """The pipeline's entry point: adapt one ingested episode (image + depth adaptors).

    Needs the episode's frames, its poses with the link poses (``stages.encoder_to_pose`` with
    ``link_poses=True``), the calibration (``T_camera_base`` per arm), the built renderers (``models``:
    :func:`stages.visual.renders.build_render_models` for the dataset's URDFs and camera) and optionally
    the empty-workspace reference (:func:`stages.depth_adapt.reference_scene` of ``reference.mcap``'s
    frames); ``frame_keep``: the filter's kept frames (a learned refiner generates only those);
    ``diffusion``: the loaded models of ``refine: controlnet`` (:func:`stages.refine.load_diffusion`;
    None = loaded for this episode).
    """
    if pose.robot_link_poses is None:
        raise ValueError("the pose has no link poses (encoder_to_pose(..., link_poses=True) computes them)")
    vcfg = visual or VisualConfig()
    prof = profile if profile is not None else Profile()
    T_camera_base = {a: calibration.arms[a].T_camera_base for a in ep.joints_rad}
    robot_poses = {a: pose.robot_link_poses[a] for a in ep.joints_rad}
    exo_poses = robot_poses if pose.exo_link_poses is None else {a: pose.exo_link_poses[a] for a in ep.joints_rad}
    with prof.stage("render_setup"):
        renders = EpisodeRenders(models, robot_poses, exo_poses, T_camera_base,
                                 seed_links=vcfg.seed_links, grip_links=vcfg.grip_links)
    scene = SceneFrame(K=np.asarray(ep.intrinsics.K, dtype=np.float64), T_camera_base=T_camera_base)
    return adapt_visual(ep.rgb, ep.depth_mm, renders, ep.intrinsics.fx, reference, vcfg, out, prof, on_frame,
                        frame_keep, scene, diffusion)
