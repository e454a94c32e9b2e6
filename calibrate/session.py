"""Reading a calibration session: board frames, the zero-pose capture, the play recording and its masks.

Masks (the paper's SAM-2 annotations of the exoskeleton, or any segmenter's output) are PNG files
in the session's ``masks`` folder named ``<colour header stamp in ns>.png``, 8-bit grey, the
size of the colour image:

* 255: exoskeleton (the paper's M^a);
* 0: anything else;
* any other value (e.g. 128): *ignore* -- hands, or pixels the annotator is unsure of. They count
  in neither the mask nor the depth term. The paper instead asks the operator to keep the hands
  below the exoskeleton; marking them is cheaper than re-recording.

The depth mask M^d is derived: M^a eroded by a pixel (edge depth mixes the exoskeleton with the
background), where the recording has depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibrate.refine import PlayFrame
from recording.decode import (
    MessageDecoder,
    Where,
    color_to_rgb,
    compressed_to_rgb,
    decode_camera_info,
    decode_compressed,
    decode_image,
    decode_joint_state,
)
from recording.reader import McapRecording
from schemas.calibration import Calibration, CameraIntrinsics
from schemas.config import DatasetConfig
from schemas.errors import InputError
from schemas.recording import (
    TOPIC_CAMERA_INFO,
    TOPIC_COLOR,
    TOPIC_COLOR_COMPRESSED,
    TOPIC_JOINTS,
    encoder_joint_names,
)

MASK_EXO = 255
MASK_BACKGROUND = 0


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise InputError(f"{what} not found", file=path)


def read_color_frames(path: str | Path, max_frames: int | None = None
                      ) -> tuple[list[np.ndarray], CameraIntrinsics | None]:
    """Colour frames (RGB uint8) of a recording, raw topic preferred, and the first CameraInfo (or None)."""
    path = Path(path)
    _require_file(path, "board recording")
    frames: list[np.ndarray] = []
    intr: CameraIntrinsics | None = None
    with McapRecording(path) as rec:
        topic = TOPIC_COLOR if rec.has_messages(TOPIC_COLOR) else TOPIC_COLOR_COMPRESSED
        if not rec.has_messages(topic):
            raise InputError("no colour images (neither raw nor compressed topic)", file=path, topic=TOPIC_COLOR)
        decoder = MessageDecoder(path)
        for raw in rec.messages([topic, TOPIC_CAMERA_INFO]):
            where = Where(path, raw.topic, raw.index)
            msg = decoder.fields(raw)
            if raw.topic == TOPIC_CAMERA_INFO:
                if intr is None:
                    intr = decode_camera_info(msg, where)
                continue
            if max_frames is not None and len(frames) >= max_frames:
                continue
            if topic == TOPIC_COLOR:
                frames.append(color_to_rgb(decode_image(msg, raw.log_time_ns, where), where))
            else:
                frames.append(compressed_to_rgb(decode_compressed(msg, raw.log_time_ns, where), where))
    if not frames:
        raise InputError("no colour frame could be read", file=path, topic=topic)
    return frames, intr


def read_encoders(path: str | Path, arms: list[str]) -> dict[str, np.ndarray]:
    """Raw encoder readings (N, 7) per arm from ``/exo/joint_states`` (names decide the columns)."""
    path = Path(path)
    _require_file(path, "zero-pose recording")
    rows: dict[str, list[np.ndarray]] = {arm: [] for arm in arms}
    with McapRecording(path) as rec:
        if not rec.has_messages(TOPIC_JOINTS):
            raise InputError("no encoder readings", file=path, topic=TOPIC_JOINTS)
        decoder = MessageDecoder(path)
        for raw in rec.messages([TOPIC_JOINTS]):
            where = Where(path, raw.topic, raw.index)
            js = decode_joint_state(decoder.fields(raw), raw.log_time_ns, where)
            index = {name: i for i, name in enumerate(js.names)}
            for arm in arms:
                names = encoder_joint_names(arm)[:7]
                missing = [n for n in names if n not in index]
                if missing:
                    raise where.error(f"joint state lacks {missing[0]!r}", key="name")
                rows[arm].append(np.array([js.positions[index[n]] for n in names], dtype=np.float64))
    return {arm: np.stack(r) for arm, r in rows.items()}


def mask_path(masks_dir: Path, stamp_ns: int) -> Path:
    return masks_dir / f"{int(stamp_ns)}.png"


def read_mask(path: Path, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(exo (H, W) bool, ignore (H, W) bool)`` from a mask PNG (255 exo, 0 other, else ignore)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("not a readable PNG", file=path)
    if img.ndim == 3:
        img = img[..., 0]
    if img.shape != shape:
        raise InputError(f"mask is {img.shape[1]}x{img.shape[0]} but the colour image is {shape[1]}x{shape[0]}",
                         file=path)
    if img.dtype != np.uint8:
        raise InputError(f"expected an 8-bit PNG, got {img.dtype}", file=path)
    return img == MASK_EXO, (img != MASK_EXO) & (img != MASK_BACKGROUND)


def write_mask(path: Path, exo: np.ndarray, ignore: np.ndarray | None = None) -> None:
    """Write a mask PNG in the format :func:`read_mask` reads."""
    img = np.where(exo, MASK_EXO, MASK_BACKGROUND).astype(np.uint8)
    if ignore is not None:
        img[ignore & ~exo] = 128
    cv2.imwrite(str(path), img)


def select_diverse(joints: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` rows of ``joints`` (N, D) spread out in joint space (greedy farthest point).

    Calibration needs poses that disagree: near-duplicates add render time but no information,
    and each joint's zero is only observable from poses where that joint's motion shows.
    """
    N = len(joints)
    if n >= N:
        return np.arange(N)
    chosen = [int(np.argmin(np.linalg.norm(joints - joints.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(joints - joints[chosen[0]], axis=1)
    for _ in range(n - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(joints - joints[k], axis=1))
    return np.sort(np.asarray(chosen))


@dataclass
class PlayData:
    """The play recording's frames that have masks, split into refinement and held-out frames."""

    train: list[PlayFrame]
    heldout: list[PlayFrame]
    intrinsics: CameraIntrinsics
    frames_with_masks: int


def load_play(play_mcap: Path, masks_dir: Path | None, config: DatasetConfig, initial: Calibration,
              joint_lower_rad: dict[str, np.ndarray], n_frames: int = 40, n_heldout: int = 10) -> PlayData:
    """Read the play recording with the initial calibration and pair its frames with their masks.

    Joints come out of ``stages.ingest`` mapped with the *initial* encoder zeros; the refinement
    then only adds ``-sign * delta``. ``n_frames`` of the masked frames are chosen spread out in
    joint space for the refinement, up to ``n_heldout`` others for the held-out numbers.
    ``masks_dir=None``: every frame, with empty masks (for ``calibrate.automask`` to fill).
    """
    from stages.ingest import ingest_episode, scan_episodes

    _require_file(play_mcap, "play recording")
    if masks_dir is not None and not masks_dir.is_dir():
        raise InputError("masks folder not found (one <colour stamp ns>.png per annotated play frame)",
                         file=masks_dir)
    spans = scan_episodes(play_mcap)
    episodes = [ingest_episode(span, config, initial, joint_lower_rad) for span in spans]
    frames: list[PlayFrame] = []
    intr = episodes[0].intrinsics
    for ep in episodes:
        for i in range(ep.n_frames):
            if masks_dir is None:
                exo = ignore = np.zeros(ep.rgb.shape[1:3], dtype=bool)
            else:
                path = mask_path(masks_dir, int(ep.stamps_ns[i]))
                if not path.is_file():
                    continue
                exo, ignore = read_mask(path, ep.rgb.shape[1:3])
            depth = ep.depth_mm[i].astype(np.float32) / 1000.0
            frames.append(PlayFrame(
                stamp_ns=int(ep.stamps_ns[i]), depth_m=depth, mask=exo, ignore=ignore,
                joints_rad={a: np.asarray(ep.joints_rad[a][i], dtype=np.float64) for a in config.arm_names},
                gripper_width_m={a: float(ep.gripper_width_m[a][i]) for a in config.arm_names},
                rgb=np.asarray(ep.rgb[i])))
    if not frames:
        raise InputError(f"no play frame has a mask (expected files like {mask_path(masks_dir, 0).name} named by "
                         "colour header stamp)", file=masks_dir)
    q = np.stack([np.concatenate([f.joints_rad[a] for a in config.arm_names]) for f in frames])
    train_idx = select_diverse(q, n_frames)
    rest = np.setdiff1d(np.arange(len(frames)), train_idx)
    held_idx = rest[np.linspace(0, len(rest) - 1, min(n_heldout, len(rest))).round().astype(int)] if len(rest) else rest
    return PlayData(train=[frames[i] for i in train_idx], heldout=[frames[i] for i in held_idx], intrinsics=intr,
                    frames_with_masks=len(frames))
