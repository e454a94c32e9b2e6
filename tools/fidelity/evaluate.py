"""Compare a converted LeRobot dataset (or in-memory VisualEpisodes) with a dataset folder's ``ground_truth/``.

Ground truth (written by ``python -m tools.sample``): ``ground_truth/episode_<k>.npz`` per recorded episode
with ``joints`` (N, 8 * arms), ``robot_rgb`` (N, H, W, 3), ``robot_depth_mm`` (N, H, W),
``robot_mask`` and ``human_mask`` (N, H, W) at every recorded colour frame; newer ground truth adds
``recorded_rgb`` (N, H, W, 3, the clean recorded frame), ``human_case`` and ``object_case`` (N, H, W)
uint8 codes named by ``ground_truth/info.json`` ``human_cases`` / ``object_cases`` (name -> code), which
give ``human_left_frac`` / ``object_kept_frac`` and the per-case table (null without them). The converted
dataset's depth video is decoded with its colour, so ``object_kept_frac`` can judge an object pixel by its
depth too (:mod:`tools.fidelity.metrics`).

Matching: converted episode ``i`` is the ``i``-th ground-truth episode that has frames (filtering
may drop episodes; then they are matched by joints instead). Within an episode, converted frames are
a subsequence of the recorded ones (drops, fps resampling, keyframes), so they are aligned to the
ground-truth frames by a monotone dynamic-programming match on ``observation.joints``.

The dataset does not store the robot silhouette, so it is recovered: the robot is rendered from
``observation.joints`` with the dataset's own calibration (``meta/airexo.json``), and a rendered pixel
counts as visible where the adapted depth is the robot's depth (the depth adaptor writes the robot's
depth where it won the z-test, the depth stream is lossless; the camera-matched robot's depth noise
is allowed for: :func:`visible_robot`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from schemas.episode import VisualEpisode
from schemas.errors import InputError
from tools.fidelity.metrics import DEPTH_NOISE_MIN_PX, DEPTH_NOISE_WINDOW_MM, FidelityAccumulator, depth_noise_k

DECODE_CHUNK = 64
"""Frames decoded at a time (bounded memory on long episodes)."""
ROBOT_DEPTH_TOL_MM = 2
"""Adapted depth within this of the rendered robot depth: the pixel shows the robot (noise-free robot depth)."""
ROBOT_NOISE_WINDOW_MM = DEPTH_NOISE_WINDOW_MM
"""Residuals adapted - rendered within this feed the per-frame robot depth noise estimate."""
ROBOT_NOISE_MIN_PX = DEPTH_NOISE_MIN_PX
"""Fewer such pixels: no estimate (exact test)."""
ROBOT_NOISE_SIGMAS = 4.0
"""Tolerance in estimated noise sigmas: a noisy robot pixel fails it about once in 16,000."""


def ground_truth_files(dataset_dir: Path) -> list[Path]:
    """``ground_truth/episode_<k>.npz`` in episode order; InputError if there are none."""
    gt_dir = Path(dataset_dir) / "ground_truth"
    files = sorted(gt_dir.glob("episode_*.npz"), key=lambda p: int(p.stem.split("_")[-1]))
    if not files:
        raise InputError("no ground_truth/episode_<k>.npz files (only the sample and similar datasets have them)",
                         file=gt_dir)
    return files


def case_legends(dataset_dir: Path) -> tuple[dict[str, int], dict[str, int]]:
    """(human, object) case legends (name -> code) from ``ground_truth/info.json``; empty when absent.

    Read at the top level or under ``"ground_truth"`` (either place is accepted, so the writer may choose).
    """
    path = Path(dataset_dir) / "ground_truth" / "info.json"
    info = json.loads(path.read_text()) if path.is_file() else {}
    nested = info.get("ground_truth") if isinstance(info.get("ground_truth"), dict) else {}

    def legend(key: str) -> dict[str, int]:
        raw = info.get(key, nested.get(key)) or {}
        return {str(k): int(v) for k, v in raw.items()}

    return legend("human_cases"), legend("object_cases")


def sensor_blur_sigma_px(dataset_dir: Path) -> float:
    """The recording camera's optical blur (``sensor_model.rgb_blur_sigma_px`` of ``ground_truth/info.json``;
    0 when absent): the truth it blurred, for the human test (:class:`FidelityAccumulator`)."""
    path = Path(dataset_dir) / "ground_truth" / "info.json"
    info = json.loads(path.read_text()) if path.is_file() else {}
    model = info.get("sensor_model") if isinstance(info.get("sensor_model"), dict) else {}
    return float(model.get("rgb_blur_sigma_px") or 0.0)


def frame_truth(gt: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray | None]:
    """The optional per-frame ground truth :meth:`FidelityAccumulator.add` takes (None for missing keys)."""
    keys = ("recorded_rgb", "human_case", "object_case", "hidden_object_mask")
    return {key: (gt[key][k] if key in gt else None) for key in keys}


def align_monotone(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Strictly increasing indices into ``reference`` (M, D) for each row of ``query`` (N, D), N <= M.

    Minimises the summed Euclidean distance (dynamic programming with a running prefix minimum,
    O(N * M)). Equal lengths give the identity.
    """
    n, m = len(query), len(reference)
    if n > m:
        raise ValueError(f"cannot align {n} frames into {m}")
    if n == m:
        return np.arange(n)
    cost = np.linalg.norm(query[:, None, :] - reference[None, :, :], axis=2)
    best = np.full((n, m), np.inf)
    arg = np.zeros((n, m), dtype=np.int64)
    best[0] = cost[0]
    for i in range(1, n):
        # prefix minimum of the previous row, shifted by one: predecessor j' < j
        prev = best[i - 1]
        pm = np.minimum.accumulate(prev)
        pa = np.maximum.accumulate(np.where(prev <= pm, np.arange(m), 0))  # where the prefix minimum sits
        best[i, 1:] = cost[i, 1:] + pm[:-1]
        arg[i, 1:] = pa[:-1]
    idx = np.zeros(n, dtype=np.int64)
    idx[-1] = int(np.argmin(best[-1]))
    for i in range(n - 1, 0, -1):
        idx[i - 1] = arg[i, idx[i]]
    return idx


def evaluate_visual(visual: VisualEpisode, gt: dict[str, np.ndarray], frames: np.ndarray | None = None,
                    acc: FidelityAccumulator | None = None, input_rgb: np.ndarray | None = None
                    ) -> FidelityAccumulator:
    """Accumulate metrics of an in-memory :class:`VisualEpisode` against one ground-truth episode.

    ``frames``: the ground-truth frame index of each visual frame (default: the same index).
    ``input_rgb`` (N, H, W, 3): the frames the adaptor was given (the ingested episode's ``rgb``), for
    the passed-through object test (:class:`FidelityAccumulator`).
    """
    acc = acc or FidelityAccumulator()
    idx = np.arange(len(visual.rgb)) if frames is None else np.asarray(frames)
    for i, k in enumerate(idx):
        acc.add(visual.rgb[i], gt["robot_rgb"][k], gt["human_mask"][k],
                None if visual.robot_mask is None else visual.robot_mask[i], gt["robot_mask"][k],
                visual.depth_mm[i], gt["robot_depth_mm"][k], **frame_truth(gt, k),
                input_rgb=None if input_rgb is None else input_rgb[i])
    return acc


class RecordedInput:
    """The recorded colour frames of a dataset folder's episodes, as the adaptor receives them (ingest).

    Episode ``n`` is the ``n``-th episode span over the recordings in order (the order the sample writes
    its ground truth in); a ground-truth frame is found by its colour stamp. Ingests one episode at a
    time (the last one is kept).
    """

    def __init__(self, dataset_dir: Path) -> None:
        self._dir = Path(dataset_dir)
        self._spans: list[Any] | None = None  # read on first use: ground truth without stamps never needs it
        self._episode: tuple[int, dict[int, int], np.ndarray] | None = None

    def _open(self) -> list[Any]:
        from kinematics.chain import arm_joint_lower_rad
        from schemas.calibration import load_calibration
        from schemas.config import DatasetPaths, load_dataset_config
        from stages.ingest import scan_episodes

        paths = DatasetPaths(self._dir)
        self._config = load_dataset_config(paths.dataset_yaml)
        self._calibration = load_calibration(paths.calibration_yaml)
        self._lower = arm_joint_lower_rad(self._config.robot_urdf,
                                          {a: s.joints for a, s in self._config.arms.items()})
        return [span for f in paths.recordings() for span in scan_episodes(f)]

    def frame(self, episode: int, stamp_ns: int) -> np.ndarray | None:
        """The input colour frame (H, W, 3) uint8 of ``episode`` stamped ``stamp_ns``; None if not there."""
        from stages.ingest import ingest_episode

        if self._spans is None:
            self._spans = self._open()
        if episode >= len(self._spans):
            return None
        if self._episode is None or self._episode[0] != episode:
            self._episode = None  # free the previous episode's frames first
            ep = ingest_episode(self._spans[episode], self._config, self._calibration, self._lower)
            self._episode = (episode, {int(t): i for i, t in enumerate(ep.stamps_ns)}, ep.rgb)
        i = self._episode[1].get(int(stamp_ns))
        return None if i is None else self._episode[2][i]


@dataclass
class ConvertedEpisode:
    """One episode of a converted dataset: its joints and a way to decode its frames in chunks."""

    index: int
    joints: np.ndarray  # (N, 8 * arms)
    timestamps: np.ndarray  # (N,) seconds within the episode
    _ds: Any

    def frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """Yield (frame index, rgb (H, W, 3) uint8, depth (H, W) uint16 mm) in order."""
        from lerobot.configs.video import DepthEncoderConfig
        from lerobot.datasets.depth_utils import dequantize_depth
        from lerobot.datasets.video_utils import decode_video_frames

        from schemas.features import KEY_DEPTH, KEY_RGB

        meta = self._ds.meta
        ep = meta.episodes[self.index]
        depth_cfg = DepthEncoderConfig.from_video_info(meta.features[KEY_DEPTH].get("info"))
        tol = 0.5 / float(meta.fps)
        for start in range(0, len(self.timestamps), DECODE_CHUNK):
            ts = [float(t) for t in self.timestamps[start:start + DECODE_CHUNK]]
            out = {}
            for key in (KEY_RGB, KEY_DEPTH):
                shift = float(ep[f"videos/{key}/from_timestamp"])
                path = Path(meta.root) / meta.get_video_file_path(self.index, key)
                dec = decode_video_frames(path, [shift + t for t in ts], tol, "pyav", return_uint8=True,
                                          is_depth=key == KEY_DEPTH)
                if key == KEY_DEPTH:
                    dec = dequantize_depth(dec.numpy(), depth_min=depth_cfg.depth_min, depth_max=depth_cfg.depth_max,
                                           shift=depth_cfg.shift, use_log=depth_cfg.use_log, output_unit="mm")
                out[key] = np.asarray(dec)
            rgb = out[KEY_RGB]
            if rgb.shape[1] == 3:  # (T, C, H, W) -> (T, H, W, C)
                rgb = rgb.transpose(0, 2, 3, 1)
            depth = out[KEY_DEPTH].reshape(len(ts), *rgb.shape[1:3])
            for j in range(len(ts)):
                yield start + j, np.ascontiguousarray(rgb[j], dtype=np.uint8), depth[j].astype(np.uint16)


def open_converted(root: Path) -> tuple[Any, list[ConvertedEpisode], dict[str, Any]]:
    """The LeRobot dataset at ``root``, its episodes, and its ``meta/airexo.json``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from schemas.features import KEY_JOINTS

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise InputError("not a LeRobot dataset (no meta/info.json)", file=root)
    ds = LeRobotDataset("local/converted", root=root)
    airexo_path = root / "meta" / "airexo.json"
    airexo = json.loads(airexo_path.read_text()) if airexo_path.is_file() else {}
    table = ds.hf_dataset.with_format("numpy")
    ep_col = np.asarray(table["episode_index"])
    joints = np.asarray(table[KEY_JOINTS])
    ts = np.asarray(table["timestamp"])
    frame_idx = np.asarray(table["frame_index"])
    episodes = []
    for e in np.unique(ep_col):
        sel = np.flatnonzero(ep_col == e)
        sel = sel[np.argsort(frame_idx[sel])]
        episodes.append(ConvertedEpisode(int(e), joints[sel], ts[sel], ds))
    return ds, episodes, airexo


class RobotSilhouette:
    """Renders the robot of a converted dataset from its joints (for the IoU), one renderer for all frames."""

    def __init__(self, dataset_dir: Path, airexo: dict[str, Any]) -> None:
        from kinematics.chain import ArmKinematics
        from kinematics.descriptions import resolve_urdf
        from render.renderer import Renderer
        from schemas.calibration import CameraIntrinsics
        from schemas.config import load_dataset_config

        cfg = load_dataset_config(Path(dataset_dir) / "dataset.yaml")
        cam = airexo["camera"]
        intr = CameraIntrinsics(width=int(cam["width"]), height=int(cam["height"]), K=np.asarray(cam["K"]),
                                D=np.asarray(cam.get("D", np.zeros(5))))
        urdf = resolve_urdf(cfg.robot_urdf)
        self.renderer = Renderer(intr)
        self.arms = cfg.arm_names
        self.parts = {a: self.renderer.add_urdf(urdf) for a in self.arms}
        self.kin = {a: ArmKinematics(urdf, list(cfg.arms[a].joints)) for a in self.arms}
        self.T = {a: np.asarray(airexo["arms"][a]["T_camera_base"], dtype=np.float64) for a in self.arms}

    def depth_m(self, joints_row: np.ndarray) -> np.ndarray:
        """Rendered robot depth (H, W) m for one ``observation.joints`` row (7 joints + gripper per arm)."""
        from render.renderer import part_poses_from_links

        poses: dict[int, np.ndarray] = {}
        for k, arm in enumerate(self.arms):
            q = joints_row[8 * k:8 * k + 7][None].astype(np.float64)
            g = joints_row[8 * k + 7:8 * k + 8].astype(np.float64)
            links = self.kin[arm].link_poses(q, g)
            poses.update(part_poses_from_links(self.parts[arm], self.T[arm], links, frame=0, strict=False))
        return self.renderer.render(poses, shade=False).depth_m


def visible_robot(
    robot_depth_m: np.ndarray, adapted_depth_mm: np.ndarray, tol_mm: int = ROBOT_DEPTH_TOL_MM
) -> np.ndarray:
    """Rendered robot pixels whose adapted depth is the robot's own depth (it won the z-test there).

    The adaptor may give the pasted robot the camera's depth noise (``stages.camera_match``: std k z^2,
    holes, flying pixels), so "the robot's own depth" allows for noise of the size this frame shows:
    k is estimated from the residuals adapted - rendered near zero (a MAD, robust to the occluded
    pixels among them) and the tolerance is ``max(tol_mm, ROBOT_NOISE_SIGMAS * k z^2)``; without
    noise k is 0 and the test is the exact one. A robot pixel with no depth reading (a hole) counts as
    visible when a visible robot pixel touches it: its colour still shows the robot.
    """
    r = np.round(robot_depth_m * 1000.0).astype(np.int32)
    rendered = r > 0
    a = adapted_depth_mm.astype(np.int32)
    resid = a - r
    z_m = r.astype(np.float32) / 1000.0
    z2 = z_m**2
    pool = rendered & (a > 0)
    k = depth_noise_k(resid[pool], z_m[pool], ROBOT_NOISE_WINDOW_MM, ROBOT_NOISE_MIN_PX)
    tol = np.maximum(float(tol_mm), ROBOT_NOISE_SIGMAS * k * z2)
    visible = rendered & (a > 0) & (np.abs(resid) <= tol)
    holes = rendered & (a == 0)
    if holes.any():
        touched = cv2.dilate(visible.view(np.uint8), np.ones((3, 3), np.uint8)) > 0
        visible |= holes & touched
    return visible


def evaluate_dataset(dataset_dir: Path, converted_root: Path, max_episodes: int | None = None
                     ) -> dict[str, Any]:
    """Metrics of ``converted_root`` against ``dataset_dir/ground_truth``: overall and per episode."""
    gt_files = ground_truth_files(dataset_dir)
    _ds, episodes, airexo = open_converted(converted_root)
    silhouette = RobotSilhouette(dataset_dir, airexo) if airexo.get("arms") else None
    human_legend, object_legend = case_legends(dataset_dir)
    blur_px = sensor_blur_sigma_px(dataset_dir)
    total = FidelityAccumulator(human_legend=human_legend, object_legend=object_legend, sensor_blur_sigma_px=blur_px)
    per_episode = []
    gts = [dict(np.load(f)) for f in gt_files] if len(gt_files) != len(episodes) else None
    # a ground-truth-only folder (no recordings to read): objects are judged by truth colour and depth alone
    recorded = RecordedInput(dataset_dir) if (Path(dataset_dir) / "dataset.yaml").is_file() else None
    for n, ep in enumerate(episodes[:max_episodes]):
        if gts is None:
            gt_index = n
            gt = dict(np.load(gt_files[n]))
        else:  # episodes were filtered out: pick the ground truth whose joints match best
            gt_index = min(range(len(gts)), key=lambda j: _joint_distance(ep.joints, gts[j]["joints"]))
            gt = gts[gt_index]
        frames = align_monotone(ep.joints.astype(np.float64), gt["joints"].astype(np.float64))
        acc = FidelityAccumulator(human_legend=human_legend, object_legend=object_legend, sensor_blur_sigma_px=blur_px)
        for i, rgb, depth in ep.frames():
            k = frames[i]
            robot = None
            if silhouette is not None:
                robot = visible_robot(silhouette.depth_m(ep.joints[i]), depth)
            given = None
            if recorded is not None and "stamps_ns" in gt:
                given = recorded.frame(gt_index, int(gt["stamps_ns"][k]))
            acc.add(rgb, gt["robot_rgb"][k], gt["human_mask"][k], robot, gt["robot_mask"][k], depth,
                    gt["robot_depth_mm"][k], **frame_truth(gt, k), input_rgb=given)
        total.merge(acc)  # each frame is measured once, not once per accumulator
        per_episode.append({"episode_index": ep.index, **acc.summary()})
    return {**total.summary(), "episodes": per_episode}


def _joint_distance(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) > len(b):
        return math.inf
    idx = align_monotone(a.astype(np.float64), b.astype(np.float64))
    return float(np.linalg.norm(a - b[idx], axis=1).mean())
