"""The real stages, registered for the DAG: scan -> ingest -> encoder_to_pose -> filter -> visual (-> write).

The visual adaptors read the filter's verdict: a rejected episode is not adapted at all, and a learned
refiner generates only the frames the dataset keeps (keyframe sampling). Filtering is cheap (poses
only); the price is that changing a filter option re-runs the visual stage.

Each entry adapts a ``stages.*`` function to the DAG's calling convention and says which part of
the configuration its output depends on, so that changing, say, ``min_episode_s`` re-runs only the
filter, while a new calibration re-runs everything from ingest. Stage modules are imported inside
the adapters: this module loads without them (tests use fakes), and workers import what they run.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.dag import EpisodeSource, PipelineSpec, RunContext, ScanSpec, StageSpec
from pipeline.resources import (
    arm_kinematics,
    controlnet_models,
    exo_kinematics,
    reference_scene,
    render_models,
    urdf_path,
)
from schemas.digest import sha256_file

VISUAL_MODES = ("passthrough", "adapt")

_INGEST_CODE = ("stages.ingest", "recording.reader", "recording.decode", "schemas.recording",
                "kinematics.mapping", "kinematics.chain", "kinematics.urdf")
_POSE_CODE = ("stages.encoder_to_pose", "kinematics.chain", "kinematics.mapping", "kinematics.urdf")
# the visual adapter asks encoder_to_pose for the link poses it renders from (in process, not cached)
_VISUAL_CODE = ("stages.visual", "stages.masks", "stages.inpaint", "stages.overlay", "stages.refine",
                "stages.depth_adapt", "stages.camera_match", "stages.encoder_to_pose", "render.renderer",
                "render.urdf_visuals", "render.diffusion", "kinematics.chain", "kinematics.urdf")


# per-process resources (arm kinematics, renderers, the reference, diffusion models): pipeline.resources

# ── fingerprints ────────────────────────────────────────────────────

@functools.lru_cache(maxsize=16)
def urdf_fingerprint(spec: str) -> dict[str, str]:
    """The URDF spec and the sha256 of the file it resolves to (a changed model changes the keys)."""
    try:
        return {"spec": spec, "sha256": sha256_file(urdf_path(spec))}
    except Exception:  # noqa: BLE001 - unresolvable here: the stage itself will report it properly
        return {"spec": spec}


def _arms_spec(ctx: RunContext) -> dict[str, Any]:
    return {a: {"joints": list(s.joints), "tcp_link": s.tcp_link, "tcp_offset_m": list(s.tcp_offset_m)}
            for a, s in ctx.config.arms.items()}


def ingest_fingerprint(ctx: RunContext) -> dict[str, Any]:
    cal = ctx.calibration
    return {
        "task": ctx.config.task, "fps": ctx.config.fps, "max_joint_gap_ms": ctx.config.max_joint_gap_ms,
        "arms": _arms_spec(ctx), "robot_urdf": urdf_fingerprint(ctx.config.robot_urdf), "salvage": ctx.salvage,
        "camera": cal.camera.to_dict() if cal.camera is not None else None,
        "encoders": {a: {k: v for k, v in c.to_dict().items() if k != "T_camera_base"} for a, c in cal.arms.items()},
    }


def pose_fingerprint(ctx: RunContext) -> dict[str, Any]:
    return {"arms": _arms_spec(ctx), "robot_urdf": urdf_fingerprint(ctx.config.robot_urdf),
            "T_camera_base": {a: c.T_camera_base.tolist() for a, c in ctx.calibration.arms.items()}}


def passthrough_fingerprint(ctx: RunContext) -> dict[str, Any]:
    return {"mode": "passthrough"}


def weights_fingerprint(folder: str) -> list[list[Any]] | None:
    """(relative path, size, mtime_ns) of every file under a weights folder: a retrained or replaced model
    changes the key, without hashing gigabytes."""
    root = Path(folder)
    if not folder or not root.is_dir():
        return None
    return [[str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns]
            for p in sorted(root.rglob("*")) if p.is_file()]


def visual_fingerprint(ctx: RunContext) -> dict[str, Any]:
    ref = ctx.dataset_root / "reference.mcap"
    vcfg = ctx.options.get("visual_config") or {}
    out = {"mode": ctx.options.get("visual", "passthrough"), "pose": pose_fingerprint(ctx),
           "exo_urdf": urdf_fingerprint(ctx.config.exoskeleton_urdf),
           "reference": ctx.options.get("reference_sha256") if ref.is_file() else None,
           "visual_config": vcfg}
    if vcfg.get("refine") == "controlnet":
        cn = vcfg.get("controlnet") or {}
        from stages.refine import ControlNetConfig

        out["weights"] = {k: weights_fingerprint(cn.get(k, "")) for k in ControlNetConfig.WEIGHT_KEYS}
    else:  # the learned refiner's options do not change what the classical refiners produce
        out["visual_config"] = {k: v for k, v in vcfg.items() if k != "controlnet"}
    return out


def filter_fingerprint(ctx: RunContext) -> dict[str, Any]:
    cfg = ctx.config
    return {"arms": cfg.arm_names, "min_episode_s": cfg.min_episode_s, "max_dropped_frac": cfg.max_dropped_frac,
            "sampling": cfg.sampling, "keyframes": cfg.keyframes}


# ── adapters (module level: dask pickles them by reference) ─────────

def scan_file(ctx: RunContext, path: Path) -> list[Any]:
    from stages.ingest import scan_episodes

    return scan_episodes(path, salvage=ctx.salvage)


def scan_fingerprint(ctx: RunContext) -> dict[str, Any]:
    return {"salvage": ctx.salvage}


FRAMES_DIR_OPTION = "frames_dir"
"""``RunContext.options`` key: the stage cache's frame folder (``StageCache.frames_dir``; set by ``pipeline.run``).
Without it (``pipeline.episode``, library callers) stages keep their frames in RAM."""


def frame_allocator(ctx: RunContext) -> Any:
    """The run's :class:`~pipeline.cache.FrameFiles` (frames written to files its cache adopts), or None (RAM).

    Why RAM without a cache, not a temporary folder: the caller gets plain arrays and no files to clean
    up; the callers without one (tools, tests) convert episodes of seconds.
    """
    folder = ctx.options.get(FRAMES_DIR_OPTION)
    if not folder:
        return None
    from pipeline.cache import FrameFiles

    return FrameFiles(folder)


def ingest_stage(ctx: RunContext, source: EpisodeSource) -> Any:
    from stages.ingest import ingest_episode

    lower = {arm: kin.joint_lower_rad for arm, kin in arm_kinematics(ctx).items()}
    return ingest_episode(source.span, ctx.config, ctx.calibration, lower, salvage=ctx.salvage,
                          allocate=frame_allocator(ctx))


def pose_stage(ctx: RunContext, source: EpisodeSource, ingested: Any) -> Any:
    from stages.encoder_to_pose import encoder_to_pose

    return encoder_to_pose(ingested, ctx.config, ctx.calibration, arm_kinematics(ctx))


def passthrough_stage(ctx: RunContext, source: EpisodeSource, ingested: Any) -> Any:
    from stages.passthrough import passthrough

    return passthrough(ingested)


def visual_outputs(allocate: Any, n: int, h: int, w: int) -> Any:
    """A ``VisualEpisode`` of zero-filled output arrays from ``allocate`` (a frame allocator), the ones
    ``stages.visual.adapt_visual`` would otherwise make with ``np.zeros`` in RAM: the chain writes its
    frames straight into them (memory maps of files the cache adopts)."""
    from schemas.episode import VisualEpisode

    return VisualEpisode(rgb=allocate((n, h, w, 3), np.uint8), depth_mm=allocate((n, h, w), np.uint16),
                         human_mask=allocate((n, h, w), bool), robot_mask=allocate((n, h, w), bool),
                         uncertain_mask=allocate((n, h, w), bool))


def adapt_ingested(ctx: RunContext, ingested: Any, visual: Any = None, reference: Any = None,
                   frame_keep: np.ndarray | None = None, profile: Any = None, on_frame: Any = None,
                   allocate: Any = None) -> Any:
    """The visual chain (``stages.visual.visual_episode``) on one ingested episode, with this process's
    resources: cached renderers, the link poses of the episode's joints, loaded diffusion models.

    ``visual``: a ``VisualConfig`` (None = defaults); ``reference``: the empty-workspace reference
    (:func:`pipeline.resources.reference_scene`); ``frame_keep`` / ``profile`` / ``on_frame``: as
    ``visual_episode``'s; ``allocate``: a frame allocator for the output arrays (None: RAM).
    """
    from stages.encoder_to_pose import encoder_to_pose
    from stages.visual import VisualConfig, visual_episode

    vcfg = visual if visual is not None else VisualConfig()
    cfg = ctx.config
    arms = list(ingested.joints_rad)
    models = render_models(cfg.robot_urdf, cfg.exoskeleton_urdf, ingested.intrinsics, arms)
    # The renderers' link poses, from the joints the pose stage read. Computed here rather than read from
    # the pose stage's output: the visual stage's DAG inputs stay (ingest, filter), so the pose entries and
    # the filter are shared by --visual passthrough and adapt, and a new exoskeleton URDF re-runs visual only.
    # (the pose stage's own chains serve for the robot's links: link poses do not depend on the TCP)
    robot_kin = arm_kinematics(ctx)
    # per frame, when the renderer asks: (N, 4, 4) per link would grow with the episode (memory flat in length)
    pose = encoder_to_pose(ingested, cfg, ctx.calibration, robot_kin, link_arms=robot_kin,
                           exo_arms=exo_kinematics(ctx), links_by_frame=True)
    # loaded only where the chain would reach the refiner (an empty episode never does)
    diffusion = controlnet_models(vcfg.controlnet) if vcfg.refine == "controlnet" and ingested.n_frames else None
    out = None if allocate is None else visual_outputs(allocate, *ingested.rgb.shape[:3])
    return visual_episode(ingested, pose, ctx.calibration, models, reference=reference, visual=vcfg, out=out,
                          profile=profile, on_frame=on_frame, frame_keep=frame_keep, diffusion=diffusion)


def adapt_visual_stage(ctx: RunContext, source: EpisodeSource, ingested: Any, verdict: Any) -> Any:
    from schemas.episode import VisualEpisode
    from stages.visual import VisualConfig

    if not verdict.keep:  # not written: nothing to adapt
        h, w = ingested.rgb.shape[1:3]
        return VisualEpisode(rgb=np.zeros((0, h, w, 3), np.uint8), depth_mm=np.zeros((0, h, w), np.uint16),
                             human_mask=np.zeros((0, h, w), bool), robot_mask=np.zeros((0, h, w), bool))
    reference = reference_scene(ctx)
    return adapt_ingested(ctx, ingested, VisualConfig.from_dict(ctx.options.get("visual_config")), reference,
                          frame_keep=verdict.frame_keep, allocate=frame_allocator(ctx))


def filter_stage(ctx: RunContext, source: EpisodeSource, ingested: Any, pose: Any) -> Any:
    from stages.filter import filter_episode

    return filter_episode(ingested, pose, ctx.config)


def summarize_ingest(ep: Any) -> dict[str, Any]:
    return {"frames": int(ep.n_frames), "frames_in": int(ep.frames_in),
            "drops": {k: int(v) for k, v in ep.drops.items()}}


def summarize_filter(verdict: Any) -> dict[str, Any]:
    return {"frames": int(len(verdict.frame_keep)), "keep": bool(verdict.keep), "reasons": list(verdict.reasons),
            "frames_kept": int(verdict.frame_keep.sum())}


def default_pipeline(visual: str = "passthrough") -> PipelineSpec:
    """The production DAG. ``visual``: ``passthrough`` (recorded frames) or ``adapt`` (``stages.visual``)."""
    if visual not in VISUAL_MODES:
        raise ValueError(f"visual must be one of {VISUAL_MODES}, got {visual!r}")
    if visual == "passthrough":
        visual_stage = StageSpec("visual", ("ingest",), passthrough_stage, passthrough_fingerprint,
                                 code_modules=("stages.passthrough",))
    else:
        visual_stage = StageSpec("visual", ("ingest", "filter"), adapt_visual_stage, visual_fingerprint,
                                 code_modules=_VISUAL_CODE)
    return PipelineSpec(
        scan=ScanSpec(scan_file, scan_fingerprint, code_modules=_INGEST_CODE[:3]),
        stages=(
            StageSpec("ingest", (), ingest_stage, ingest_fingerprint, code_modules=_INGEST_CODE,
                      summarize=summarize_ingest),
            StageSpec("encoder_to_pose", ("ingest",), pose_stage, pose_fingerprint, code_modules=_POSE_CODE),
            StageSpec("filter", ("ingest", "encoder_to_pose"), filter_stage, filter_fingerprint,
                      code_modules=("stages.filter",), summarize=summarize_filter),
            visual_stage,
        ),
        write_inputs={"ingested": "ingest", "pose": "encoder_to_pose", "visual": "visual", "verdict": "filter"},
    )


def floor_pipeline() -> PipelineSpec:
    """Decode + write only (the benchmark's floor): ingest, then the writer with zero state."""
    full = default_pipeline()
    return PipelineSpec(scan=full.scan, stages=(full.stage("ingest"),), write_inputs={"ingested": "ingest"})
