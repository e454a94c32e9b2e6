"""The per-frame chain over one episode: masks (pre-pass + pass A), then inpaint, refine, overlay, depth (pass B).

See :mod:`stages.visual` for the passes; the renders come from any :class:`~stages.visual.frames.RenderSource`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from schemas.episode import VisualEpisode
from stages.camera_match import CameraMatcher, CameraModel, estimate_camera_model
from stages.depth_adapt import (
    ReferenceScene,
    TemporalDepthFilter,
    adapt_depth,
    episode_reference_depth,
    robot_in_front,
)
from stages.inpaint import DepthStability, FirstSeen, learnable, make_inpainter
from stages.masks import HumanMasker, PersonSegmenter, dilate, make_segmenter, static_background_depth
from stages.overlay import composite_visible
from stages.refine import DiffusionResources, make_refiner, refine_frames
from stages.visual.config import VisualConfig
from stages.visual.frames import AdaptedFrame, ExoFrame, RenderSource, RobotFrame, SceneFrame
from stages.visual.profile import Profile


def compute_masks(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    renders: RenderSource,
    fx: float,
    reference: ReferenceScene | None,
    config: VisualConfig,
    human_mask_out: np.ndarray,
    segmenter: PersonSegmenter | None = None,
    profile: Profile | None = None,
    scene: SceneFrame | None = None,
    uncertain_out: np.ndarray | None = None,
) -> FirstSeen:
    """Pre-pass and pass A: fill ``human_mask_out`` (N, H, W) bool; return the first-seen background.

    ``scene`` enables the table-height rule of the masks; ``uncertain_out`` (N, H, W) bool, if
    given, receives the kept foreground the masks are unsure of.
    """
    prof = profile or Profile()
    n, h, w = depth_mm.shape
    picks = np.unique(np.linspace(0, n - 1, min(config.background_samples, n)).round().astype(int))
    cache: dict[int, ExoFrame] = {}
    with prof.stage("render_exo"):
        for i in picks:
            cache[int(i)] = renders.exo(int(i))
    with prof.stage("masks"):
        bg = static_background_depth(
            (depth_mm[i] for i in picks),
            (dilate(cache[int(i)].mask, config.masks.exo_dilate_px) for i in picks),
            reference.depth_mm if reference is not None else None,
            config.background_quantile,
        )
        support = scene.support_plane(bg) if scene is not None and config.masks.scene_rule else None
    masker = HumanMasker(bg, fx, config.masks, segmenter, support=support,
                         K=None if scene is None else scene.K)
    first = FirstSeen(h, w)
    icfg = config.inpaint
    still = DepthStability(h, w, icfg.depth_tol_mm, icfg.depth_tol_frac) if icfg.still_frames > 1 else None
    for i in range(n):
        with prof.stage("render_exo"):
            exo = cache.pop(i) if i in cache else renders.exo(i)
        with prof.stage("masks"):
            m = masker(rgb[i], depth_mm[i], exo.mask, exo.seed_mask, exo.depth_m, exo.grip_mask)
            human_mask_out[i] = m.human
            if uncertain_out is not None and m.uncertain is not None:
                uncertain_out[i] = m.uncertain
        with prof.stage("inpaint"):
            moving = None if still is None else still.update(depth_mm[i])
            first.observe(rgb[i], depth_mm[i], learnable(m.human, icfg.observe_margin_px, moving, icfg.still_frames))
    return first


@dataclass
class _Pending:
    """A frame of pass B waiting for its refine batch."""

    index: int
    human_mask: np.ndarray
    inpainted_rgb: np.ndarray
    robot: RobotFrame
    depth_mm: np.ndarray
    visible: np.ndarray


def iter_adapted(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    human_mask: np.ndarray,
    first_seen: FirstSeen | None,
    renders: RenderSource,
    reference: ReferenceScene | None,
    config: VisualConfig,
    profile: Profile | None = None,
    frame_keep: np.ndarray | None = None,
    camera_model: CameraModel | None = None,
    diffusion: DiffusionResources | None = None,
) -> Iterator[AdaptedFrame]:
    """Pass B, frame by frame: inpaint, refine, z-test composite, adapt depth, camera-match the robot.

    Frames go to the refiner in runs of its ``batch_size`` (1 for the classical refiners);
    ``frame_keep`` (N,) bool marks the frames the dataset will keep (a learned refiner generates
    only those); None = all. ``camera_model``: the recording camera (estimated here from the
    frames when None and ``config.camera_match.enabled``). ``diffusion``: loaded models for
    ``refine: controlnet`` (None = loaded here).
    """
    prof = profile or Profile()
    n, h, w = depth_mm.shape
    inpainter = make_inpainter(
        config.inpainter, h, w, config.inpaint, first_seen,
        reference.rgb if reference is not None else None,
        reference.depth_mm if reference is not None else None,
    )
    with prof.stage("refine"):
        refiner = make_refiner(config.refine, config.controlnet, diffusion)
    batch_size = max(1, int(getattr(refiner, "batch_size", 1)))
    keep = np.ones(n, bool) if frame_keep is None else np.asarray(frame_keep, dtype=bool)
    if keep.shape != (n,):
        raise ValueError(f"frame_keep has shape {keep.shape}, expected ({n},)")
    denoise = (TemporalDepthFilter(h, w, config.depth.denoise_frames, config.depth.denoise_sigma_per_m2)
               if config.depth.denoise else None)
    matcher = None
    if config.camera_match.enabled and n:
        if camera_model is None:
            with prof.stage("camera_estimate"):
                camera_model = estimate_camera_model(rgb, depth_mm, human_mask, config.camera_match)
        # a denoised scene beside a noisy robot would be a new give-away: the robot's depth noise follows
        matcher = CameraMatcher(camera_model, config.camera_match, depth_noise=not config.depth.denoise)
    ep_ref = None
    if config.depth_fill == "reference":
        ep_ref = episode_reference_depth(depth_mm[0], human_mask[0], reference.depth_mm if reference else None)

    def flush(pending: list[_Pending]) -> Iterator[AdaptedFrame]:
        with prof.stage("refine"):
            robot_rgb = refine_frames(
                refiner, np.stack([p.robot.rgb for p in pending]), np.stack([p.robot.depth_m > 0 for p in pending]),
                np.stack([p.inpainted_rgb for p in pending]), keep[[p.index for p in pending]])
        for p, rr in zip(pending, robot_rgb, strict=True):
            with prof.stage("overlay"):
                out_rgb = composite_visible(p.inpainted_rgb, rr, p.visible, config.overlay.feather_px)
            if matcher is not None:
                with prof.stage("camera_match"):
                    out_rgb = matcher.rgb(out_rgb, p.visible, p.index)
            prof.frames += 1
            yield AdaptedFrame(p.index, out_rgb, p.depth_mm, p.human_mask, p.visible, p.inpainted_rgb)

    pending: list[_Pending] = []
    for i in range(n):
        mask = np.asarray(human_mask[i], dtype=bool)
        with prof.stage("inpaint"):
            inp = inpainter(rgb[i], depth_mm[i], mask)
        with prof.stage("render_robot"):
            robot = renders.robot(i)
        with prof.stage("depth"):
            background = inp.depth_mm if ep_ref is None else ep_ref
            recorded = depth_mm[i] if denoise is None else denoise(depth_mm[i])
            out_depth, visible = adapt_depth(recorded, mask, background, robot.depth_m, config.depth)
            if not config.depth.robot_over_invalid:  # colour still shows the robot over depth holes
                scene = np.where(mask, background, recorded)
                visible = robot_in_front(robot.depth_m, scene, config.depth.robot_margin_mm)
        if matcher is not None:
            with prof.stage("camera_match"):
                out_depth = matcher.depth(out_depth, visible, i)
        pending.append(_Pending(i, mask, inp.rgb, robot, out_depth, visible))
        if len(pending) == batch_size:
            yield from flush(pending)
            pending = []
    if pending:
        yield from flush(pending)


def adapt_visual(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    renders: RenderSource,
    fx: float,
    reference: ReferenceScene | None = None,
    config: VisualConfig | None = None,
    out: VisualEpisode | None = None,
    profile: Profile | None = None,
    on_frame: Callable[[AdaptedFrame], None] | None = None,
    frame_keep: np.ndarray | None = None,
    scene: SceneFrame | None = None,
    diffusion: DiffusionResources | None = None,
) -> VisualEpisode:
    """Run the whole chain on one episode's frames and return the :class:`VisualEpisode`.

    rgb (N, H, W, 3) uint8 and depth_mm (N, H, W) uint16 are read-only inputs (may be memmaps);
    ``out`` may carry preallocated output arrays (memmaps) for rgb, depth_mm, human_mask,
    robot_mask and uncertain_mask; ``on_frame`` sees every adapted frame (QA video, streaming
    writer); ``frame_keep``: the frames the dataset keeps (see :func:`iter_adapted`); ``scene``:
    camera matrix and robot bases (the masks' table-height rule; without it only contact counts);
    ``diffusion``: loaded models for ``refine: controlnet`` (:func:`stages.refine.load_diffusion`).
    """
    cfg = config or VisualConfig()
    n, h, w = depth_mm.shape
    if out is None:
        out = VisualEpisode(
            rgb=np.zeros((n, h, w, 3), np.uint8), depth_mm=np.zeros((n, h, w), np.uint16),
            human_mask=np.zeros((n, h, w), bool), robot_mask=np.zeros((n, h, w), bool),
            uncertain_mask=np.zeros((n, h, w), bool),
        )
    if out.human_mask is None or out.robot_mask is None:
        raise ValueError("out must provide human_mask and robot_mask arrays")
    if n == 0:
        return out
    segmenter = make_segmenter(cfg.segmenter)
    try:
        first = compute_masks(rgb, depth_mm, renders, fx, reference, cfg, out.human_mask, segmenter, profile, scene,
                              out.uncertain_mask)
    finally:
        close = getattr(segmenter, "close", None)
        if close is not None:
            close()
    camera_model = None
    if cfg.camera_match.enabled:
        with (profile or Profile()).stage("camera_estimate"):
            camera_model = estimate_camera_model(rgb, depth_mm, out.human_mask, cfg.camera_match)
        out.camera_model = camera_model.to_dict()  # for the run report
    for fr in iter_adapted(rgb, depth_mm, out.human_mask, first, renders, reference, cfg, profile, frame_keep,
                           camera_model, diffusion):
        out.rgb[fr.index] = fr.rgb
        out.depth_mm[fr.index] = fr.depth_mm
        out.robot_mask[fr.index] = fr.robot_mask
        if out.uncertain_mask is not None:
            fr.uncertain_mask = out.uncertain_mask[fr.index]
        if on_frame is not None:
            on_frame(fr)
    return out

