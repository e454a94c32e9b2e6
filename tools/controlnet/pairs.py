"""Training pairs for the ControlNet refiner: (our render of the robot at the recorded joints, the real frame).

From robot *play* datasets (AirExo-2 Appendix A.3: the robot teleoperated at random in an empty
workspace). A play dataset is a dataset folder of the recording contract whose joint topic carries
the robot's own joint angles (``calibration.yaml``: zeros 0, signs +1); it is ingested with the
pipeline's own ingest stage (:mod:`pipeline.episode`) and rendered with the same
``stages.visual.EpisodeRenders`` the refiner sees at inference, so the ControlNet learns exactly our
render -> the real look.

Pairs are fitted to the model grid (:class:`render.diffusion.FrameFit`, aspect kept) and appended to
raw uint8 files as they are rendered (shapes in ``pairs.json``), memory-mapped while training, so a
long play session does not need its size in RAM.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.errors import InputError

MIN_ROBOT_FRACTION = 0.002
"""Frames where the robot covers less of the image than this teach nothing about its look: skipped."""


@dataclass
class PlayPairs:
    """Fitted pairs: ``condition`` (N, H', W', C) uint8 (render RGB [+ mask 0/255]), ``target`` (N, H', W', 3) uint8."""

    condition: np.ndarray
    target: np.ndarray
    frame_height: int
    frame_width: int
    short_side: int
    sources: list[str]

    def __len__(self) -> int:
        return int(self.condition.shape[0])


def play_roots(play: Sequence[str | Path]) -> list[tuple[Path, list[Path]]]:
    """Resolve ``PLAY=`` arguments to (dataset folder, recordings): a folder, or .mcap files inside one."""
    groups: dict[Path, list[Path]] = {}
    for item in play:
        path = Path(item).expanduser().absolute()
        if path.is_dir():
            from schemas.config import DatasetPaths

            groups.setdefault(path, []).extend(DatasetPaths(path).recordings())
        elif path.suffix == ".mcap" and path.is_file():
            root = path.parent.parent if path.parent.name == "recordings" else path.parent
            if not (root / "dataset.yaml").is_file():
                raise InputError("a play recording must sit in a dataset folder (dataset.yaml, calibration.yaml, "
                                 "recordings/) next to it", file=path)
            groups.setdefault(root, []).append(path)
        else:
            raise InputError("not a play dataset folder or .mcap file", file=path)
    if not groups:
        raise InputError("no play recordings given", key="PLAY")
    return [(root, sorted(set(files))) for root, files in groups.items()]


def iter_play_frames(play: Sequence[str | Path], frame_stride: int = 1) -> Iterator[tuple[str, np.ndarray,
                                                                                      np.ndarray, np.ndarray]]:
    """(label, render RGB (H, W, 3), robot mask (H, W), real RGB (H, W, 3)) for every ``frame_stride``-th frame."""
    from pipeline.episode import episode_context, run_episode_stages, scan_sources
    from pipeline.resources import episode_renders

    for root, files in play_roots(play):
        ctx = episode_context(root)
        config, calibration = ctx.config, ctx.calibration
        for path in files:
            for source in scan_sources(ctx, [path]):
                ep = run_episode_stages(ctx, source, upto="ingest")["ingest"]
                renders = episode_renders(
                    joints_rad=ep.joints_rad, gripper_width_m=ep.gripper_width_m, intrinsics=ep.intrinsics,
                    T_camera_base={a: calibration.arms[a].T_camera_base for a in ep.joints_rad},
                    robot_urdf=config.robot_urdf, exo_urdf=config.robot_urdf,
                    joint_names={a: config.arms[a].joints for a in ep.joints_rad})
                for i in range(0, ep.n_frames, max(1, frame_stride)):
                    robot = renders.robot(i)
                    yield f"{ep.label}@{i}", robot.rgb, robot.depth_m > 0, np.asarray(ep.rgb[i])


def build_pairs(play: Sequence[str | Path], folder: str | Path, size_multiple: int, conditioning_channels: int,
                short_side: int = 0, frame_stride: int = 1, max_pairs: int = 0) -> PlayPairs:
    """Render and fit every usable play frame into ``folder`` (``condition.u8``, ``target.u8``, ``pairs.json``)."""
    import json

    from render.diffusion import FrameFit, condition_pixels

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sources: list[str] = []
    fit: FrameFit | None = None
    with open(folder / "condition.u8", "wb") as f_cond, open(folder / "target.u8", "wb") as f_target:
        for label, render, mask, real in iter_play_frames(play, frame_stride):
            if mask.mean() < MIN_ROBOT_FRACTION:
                continue
            h, w = real.shape[:2]
            if fit is None:
                fit = FrameFit.for_frame(h, w, size_multiple, short_side)
            elif (h, w) != (fit.height, fit.width):
                raise InputError(f"play frames are {w}x{h} but earlier ones are {fit.width}x{fit.height}",
                                 file=label.split("#")[0])
            cond = condition_pixels(render[None], mask[None], conditioning_channels)
            f_cond.write(np.ascontiguousarray(fit.to_model(cond, interpolation="area")[0]).tobytes())
            f_target.write(np.ascontiguousarray(fit.to_model(real[None], interpolation="area", pad="edge")[0])
                           .tobytes())
            sources.append(label)
            if max_pairs and len(sources) >= max_pairs:
                break
    if fit is None:
        raise InputError("no play frame shows the robot (check T_camera_base and the joint topic of the play "
                         "recordings)", file=str(play[0]))
    n, ph, pw = len(sources), fit.padded_height, fit.padded_width
    meta = {"pairs": n, "condition_shape": [n, ph, pw, conditioning_channels], "target_shape": [n, ph, pw, 3],
            "frame": [fit.height, fit.width], "short_side": short_side, "sources": sources}
    (folder / "pairs.json").write_text(json.dumps(meta, indent=1) + "\n")
    return PlayPairs(np.memmap(folder / "condition.u8", np.uint8, "r", shape=tuple(meta["condition_shape"])),
                     np.memmap(folder / "target.u8", np.uint8, "r", shape=tuple(meta["target_shape"])),
                     fit.height, fit.width, short_side, sources)
