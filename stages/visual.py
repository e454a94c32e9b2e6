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
(see :class:`RenderSource`); :class:`EpisodeRenders` provides them from the episode's joints, the
calibration and the URDFs with :mod:`render` and :mod:`kinematics`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from schemas.episode import IngestedEpisode, VisualEpisode
from schemas.errors import InputError
from stages.camera_match import CameraMatchConfig, CameraMatcher, CameraModel, estimate_camera_model
from stages.depth_adapt import (
    DepthConfig,
    ReferenceScene,
    TemporalDepthFilter,
    adapt_depth,
    episode_reference_depth,
    robot_in_front,
)
from stages.inpaint import DepthStability, FirstSeen, InpaintConfig, learnable, make_inpainter
from stages.masks import (
    HumanMasker,
    MaskConfig,
    PersonSegmenter,
    SupportPlane,
    dilate,
    fit_support_plane,
    make_segmenter,
    static_background_depth,
)
from stages.overlay import OverlayConfig, composite_visible
from stages.refine import ControlNetConfig, make_refiner, refine_frames

if TYPE_CHECKING:
    from schemas.calibration import Calibration
    from schemas.config import DatasetConfig


@dataclass(frozen=True)
class VisualConfig:
    """Everything the visual chain can be told. Users mostly change ``refine`` and ``segmenter``.

    refine: ``harmonise`` (default, classical), ``mask-only`` (flat silhouette), ``none`` (raw render),
        ``controlnet`` (ControlNet-guided Stable Diffusion from local weights; options in ``controlnet``).
    segmenter: ``none`` (geometry only, default: fast and needs nothing), ``mediapipe``,
        ``mediapipe+hands`` (bundled models), ``sam2:<checkpoint>`` (local SAM-2).
    inpainter: ``temporal`` (default) or ``torchscript:<path>`` (a local learned video inpainter).
    depth_fill: where the depth behind the human comes from: ``temporal`` (the inpainter's per-pixel
        nearest visible frame) or ``reference`` (the paper's rule: first frame + empty workspace).
    background_samples: frames used for the static background depth (bounded memory);
        background_quantile: which order statistic of them is "behind the human" (see
        :func:`stages.masks.static_background_depth`).
    camera_match: the pasted robot gets the recording camera's noise, blur, depth noise and silhouette
        holes, estimated from the episode (:mod:`stages.camera_match`; ``camera_match.enabled=false``
        turns it off, ``camera_match.color`` / ``camera_match.depth`` each half).
    seed_links: exoskeleton links the hands hold (the handle is on ``link7`` of the builtin AirExo-2);
        hands/arms are grown from there. grip_links: its gripper fingers (a held object near them
        is protected from the mask); links missing from the URDF are ignored.
    """

    masks: MaskConfig = field(default_factory=MaskConfig)
    inpaint: InpaintConfig = field(default_factory=InpaintConfig)
    overlay: OverlayConfig = field(default_factory=OverlayConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    controlnet: ControlNetConfig = field(default_factory=ControlNetConfig)
    camera_match: CameraMatchConfig = field(default_factory=CameraMatchConfig)
    refine: str = "harmonise"
    segmenter: str = "none"
    inpainter: str = "temporal"
    depth_fill: Literal["temporal", "reference"] = "temporal"
    background_samples: int = 24
    background_quantile: float = 0.9
    seed_links: tuple[str, ...] = ("link7",)
    grip_links: tuple[str, ...] = ("left_finger", "right_finger")

    _NESTED = {"masks": MaskConfig, "inpaint": InpaintConfig, "overlay": OverlayConfig, "depth": DepthConfig,
               "controlnet": ControlNetConfig, "camera_match": CameraMatchConfig}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> VisualConfig:
        """Build from plain data (a YAML/CLI mapping), e.g. ``{"refine": "none", "masks": {"exo_dilate_px": 4}}``.

        Unknown keys are an InputError naming the key.
        """
        if not data:
            return cls()
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in known:
                raise InputError(f"unknown visual option {key!r}; expected one of {sorted(known)}", key=key)
            sub = cls._NESTED.get(key)
            if sub is not None and isinstance(value, Mapping):
                sub_known = {f.name for f in dataclasses.fields(sub)}
                bad = sorted(set(value) - sub_known)
                if bad:
                    raise InputError(f"unknown option {bad[0]!r}; expected one of {sorted(sub_known)}",
                                     key=f"{key}.{bad[0]}")
                value = sub(**value)
            elif key in ("seed_links", "grip_links"):
                value = tuple(value)
            kwargs[key] = value
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for fingerprints and run reports); ``from_dict(to_dict())`` round-trips."""
        return dataclasses.asdict(self)


@dataclass
class ExoFrame:
    """The rendered exoskeleton of one frame: silhouette, handle pixels, depth (m, 0 = none)."""

    mask: np.ndarray  # (H, W) bool
    seed_mask: np.ndarray  # (H, W) bool: pixels of the seed (handle) links
    depth_m: np.ndarray  # (H, W) float32
    grip_mask: np.ndarray | None = None  # (H, W) bool: gripper finger pixels (protects a held object)


@dataclass
class RobotFrame:
    """The rendered robot of one frame: shaded colour and depth (m, 0 = none)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32


class RenderSource(Protocol):
    """Per-frame renders the chain consumes (frame index in the episode's order)."""

    def exo(self, i: int) -> ExoFrame: ...

    def robot(self, i: int) -> RobotFrame: ...


class Profile:
    """Seconds per named stage, summed over frames: wall clock and process CPU time (all threads).

    CPU time is what "frames/s per core" needs, and it is also far less disturbed than wall time
    by other jobs sharing the machine.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}
        self.frames = 0

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            self.cpu_seconds[name] = self.cpu_seconds.get(name, 0.0) + time.process_time() - c0

    def merge(self, other: Profile) -> None:
        """Add another profile's seconds and frames into this one."""
        for mine, theirs in ((self.seconds, other.seconds), (self.cpu_seconds, other.cpu_seconds)):
            for k, v in theirs.items():
                mine[k] = mine.get(k, 0.0) + v
        self.frames += other.frames

    def ms_per_frame(self, cpu: bool = False) -> dict[str, float]:
        """Stage -> milliseconds per frame (total included); ``cpu=True``: CPU ms (core-ms) per frame."""
        n = max(self.frames, 1)
        src = self.cpu_seconds if cpu else self.seconds
        out = {k: 1000.0 * v / n for k, v in src.items()}
        out["total"] = sum(out.values())
        return out


@dataclass(frozen=True)
class SceneFrame:
    """Where the scene is, for the mask rules: pinhole ``K`` and each arm's ``T_camera_base`` (the
    bases stand on the table and their z axes point up)."""

    K: np.ndarray  # (3, 3)
    T_camera_base: Mapping[str, np.ndarray]  # arm -> (4, 4)

    def support_plane(self, background_mm: np.ndarray) -> SupportPlane:
        """The table plane fitted to the background depth (:func:`stages.masks.fit_support_plane`)."""
        T = [np.asarray(t, dtype=np.float64) for t in self.T_camera_base.values()]
        up = np.mean([t[:3, 2] for t in T], axis=0)
        return fit_support_plane(background_mm, self.K, up, np.stack([t[:3, 3] for t in T]))


@dataclass
class AdaptedFrame:
    """One output frame of :func:`iter_adapted` (also what the QA video shows)."""

    index: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16
    human_mask: np.ndarray  # (H, W) bool
    robot_mask: np.ndarray  # (H, W) bool
    inpainted_rgb: np.ndarray  # (H, W, 3) uint8 before the robot overlay
    uncertain_mask: np.ndarray | None = None  # (H, W) bool: kept foreground the masks are unsure of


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
) -> Iterator[AdaptedFrame]:
    """Pass B, frame by frame: inpaint, refine, z-test composite, adapt depth, camera-match the robot.

    Frames go to the refiner in runs of its ``batch_size`` (1 for the classical refiners);
    ``frame_keep`` (N,) bool marks the frames the dataset will keep (a learned refiner generates
    only those); None = all. ``camera_model``: the recording camera (estimated here from the
    frames when None and ``config.camera_match.enabled``).
    """
    prof = profile or Profile()
    n, h, w = depth_mm.shape
    inpainter = make_inpainter(
        config.inpainter, h, w, config.inpaint, first_seen,
        reference.rgb if reference is not None else None,
        reference.depth_mm if reference is not None else None,
    )
    with prof.stage("refine"):
        refiner = make_refiner(config.refine, config.controlnet)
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
) -> VisualEpisode:
    """Run the whole chain on one episode's frames and return the :class:`VisualEpisode`.

    rgb (N, H, W, 3) uint8 and depth_mm (N, H, W) uint16 are read-only inputs (may be memmaps);
    ``out`` may carry preallocated output arrays (memmaps) for rgb, depth_mm, human_mask,
    robot_mask and uncertain_mask; ``on_frame`` sees every adapted frame (QA video, streaming
    writer); ``frame_keep``: the frames the dataset keeps (see :func:`iter_adapted`); ``scene``:
    camera matrix and robot bases (the masks' table-height rule; without it only contact counts).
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
                           camera_model):
        out.rgb[fr.index] = fr.rgb
        out.depth_mm[fr.index] = fr.depth_mm
        out.robot_mask[fr.index] = fr.robot_mask
        if out.uncertain_mask is not None:
            fr.uncertain_mask = out.uncertain_mask[fr.index]
        if on_frame is not None:
            on_frame(fr)
    return out


# ----------------------------------------------------------------------------------------------
# Renders from the episode's joints (render/ + kinematics/)


@dataclass
class _Models:
    """Renderers and kinematics for one (robot, exoskeleton, camera, arms) combination."""

    robot: Any  # render.renderer.Renderer
    exo: Any
    robot_parts: dict[str, dict[str, list[int]]]
    exo_parts: dict[str, dict[str, list[int]]]
    robot_kin: dict[str, Any]  # arm -> kinematics.chain.ArmKinematics
    exo_kin: dict[str, Any]


_MODELS: dict[tuple, _Models] = {}
"""Built models, reused by later episodes in this process (building takes seconds: meshes, BVHs, chains).
A renderer draws only the parts it is given poses for, so sharing it between episodes is safe."""


def _models(robot_urdf: str, exo_urdf: str, intrinsics: Any, joint_names: Mapping[str, Sequence[str]],
            n_threads: int) -> _Models:
    from kinematics.chain import ArmKinematics
    from kinematics.descriptions import resolve_urdf
    from render.renderer import Renderer

    robot_path, exo_path = resolve_urdf(robot_urdf), resolve_urdf(exo_urdf)
    arms = tuple((a, tuple(j)) for a, j in joint_names.items())
    key = (str(robot_path), str(exo_path), int(intrinsics.width), int(intrinsics.height),
           np.asarray(intrinsics.K, dtype=float).tobytes(), np.asarray(intrinsics.D, dtype=float).tobytes(), arms,
           n_threads)
    if key not in _MODELS:
        robot, exo = Renderer(intrinsics, n_threads=n_threads), Renderer(intrinsics, n_threads=n_threads)
        robot_parts, exo_parts, robot_kin, exo_kin = {}, {}, {}, {}
        for arm, joints in arms:
            robot_parts[arm] = robot.add_urdf(robot_path)
            exo_parts[arm] = exo.add_urdf(exo_path)
            robot_kin[arm] = ArmKinematics(robot_path, list(joints))
            exo_kin[arm] = robot_kin[arm] if exo_path == robot_path else ArmKinematics(exo_path, list(joints))
        _MODELS.clear()  # one dataset at a time: don't hold on to the previous one's meshes
        _MODELS[key] = _Models(robot, exo, robot_parts, exo_parts, robot_kin, exo_kin)
    return _MODELS[key]


class EpisodeRenders:
    """:class:`RenderSource` for an episode: robot and exoskeleton URDFs posed by the recorded joints.

    One renderer per model (geometry built once and reused across episodes, parts moved per frame);
    link poses come from FK for all frames at once. Both models are posed by the same robot joint
    angles (the exoskeleton is kinematically isomorphic to the robot, which is the point of its design).
    """

    def __init__(
        self,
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
    ) -> None:
        self._arms = list(joints_rad)
        m = _models(robot_urdf, exo_urdf, intrinsics, {a: joint_names[a] for a in self._arms}, n_threads)
        self._robot, self._exo = m.robot, m.exo
        self._robot_parts, self._exo_parts = m.robot_parts, m.exo_parts
        self._T = {a: np.asarray(T_camera_base[a], dtype=np.float64) for a in self._arms}
        self._robot_poses: dict[str, dict[str, np.ndarray]] = {}
        self._exo_poses: dict[str, dict[str, np.ndarray]] = {}
        seed_ids: list[int] = []
        grip_ids: list[int] = []
        for arm in self._arms:
            q = np.array(joints_rad[arm], dtype=np.float64)  # a writable copy: inputs may be read-only maps
            g = np.array(gripper_width_m[arm], dtype=np.float64)
            self._robot_poses[arm] = m.robot_kin[arm].link_poses(q, g)
            self._exo_poses[arm] = (self._robot_poses[arm] if m.exo_kin[arm] is m.robot_kin[arm]
                                    else m.exo_kin[arm].link_poses(q, g))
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

    def _poses(self, parts: dict[str, dict[str, list[int]]], poses: dict[str, dict[str, np.ndarray]], i: int
               ) -> dict[int, np.ndarray]:
        from render.renderer import part_poses_from_links

        out: dict[int, np.ndarray] = {}
        for arm in self._arms:
            out.update(part_poses_from_links(parts[arm], self._T[arm], poses[arm], frame=i, strict=False))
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


def visual_episode(
    ep: IngestedEpisode,
    config: DatasetConfig,
    calibration: Calibration,
    reference: ReferenceScene | None = None,
    visual: VisualConfig | None = None,
    out: VisualEpisode | None = None,
    profile: Profile | None = None,
    on_frame: Callable[[AdaptedFrame], None] | None = None,
    frame_keep: np.ndarray | None = None,
) -> VisualEpisode:
    """The pipeline's entry point: adapt one ingested episode (image + depth adaptors).

    Needs the episode's frames and joints, the dataset config (URDFs, arm joint names), the
    calibration (``T_camera_base`` per arm) and optionally the empty-workspace reference
    (:func:`stages.depth_adapt.reference_scene` of ``reference.mcap``'s frames); ``frame_keep``: the
    filter's kept frames (a learned refiner generates only those).
    """
    vcfg = visual or VisualConfig()
    prof = profile if profile is not None else Profile()
    with prof.stage("render_setup"):
        renders = EpisodeRenders(
            joints_rad=ep.joints_rad,
            gripper_width_m=ep.gripper_width_m,
            intrinsics=ep.intrinsics,
            T_camera_base={a: calibration.arms[a].T_camera_base for a in ep.joints_rad},
            robot_urdf=config.robot_urdf,
            exo_urdf=config.exoskeleton_urdf,
            joint_names={a: config.arms[a].joints for a in ep.joints_rad},
            seed_links=vcfg.seed_links,
            grip_links=vcfg.grip_links,
        )
    scene = SceneFrame(K=np.asarray(ep.intrinsics.K, dtype=np.float64),
                       T_camera_base={a: calibration.arms[a].T_camera_base for a in ep.joints_rad})
    return adapt_visual(ep.rgb, ep.depth_mm, renders, ep.intrinsics.fx, reference, vcfg, out, prof, on_frame,
                        frame_keep, scene)
