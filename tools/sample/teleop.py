"""``--mode teleop``: the sample's tasks as if teleoperated on the real robot, written as a LeRobot dataset.

Same seed, same session: the scene, calibration and episode motions are those of the recorded
sample (episode k here is episode k there), but the camera sees the robot itself (no operator,
no exoskeleton), so this is the robot-domain dataset an adapted sample should resemble. Frames
are rendered on the uniform ``fps`` grid (LeRobot's timeline), with the same colour and depth
sensor model as the recordings; state and joints come from the true joints, as a robot's own
encoders would give them. Written with ``stages.write.LeRobotWriter`` (video RGB, native depth).
``hard=True``: the hard sample's robot domain (the pushed box on its path, held toys, the hard
sensor model with blur and flying pixels; no people, since the robot replaces them all).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from schemas.config import robot_type_of
from stages.write import LeRobotWriter, WriteEpisode, airexo_metadata
from tools.sample import sensors, timing
from tools.sample.generate import ROBOT_URDF, SampleGenerator, SampleSummary, _rng, object_poses, plan_files

TELEOP_REPO_ID = "local/airexo2_sample_teleop"
_RNG_TELEOP = 100


def generate_teleop(out: Path, seed: int = 0, n_episodes: int = 3, short: bool = False,
                    hard: bool = False) -> SampleSummary:
    """Write the teleop LeRobot dataset to ``out`` (which must not exist yet; LeRobot creates it)."""
    t_start = time.perf_counter()
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; the teleop dataset is written to a new folder")
    gen = SampleGenerator(seed, hard=hard)
    files = plan_files(gen.scene, gen.fks, seed, n_episodes, short, hard=hard)
    calibration = gen.calibrate(files)
    fps = int(round(timing.CAMERA_RATE_HZ))
    intr = gen.scene.intrinsics
    slots = [(fp, slot) for fp in files for slot in fp.slots]
    max_frames = max(int(slot.plan.duration_s * fps) + 1 for _, slot in slots)
    summary = SampleSummary(out_dir=out, recordings=[])
    with LeRobotWriter(out, repo_id=TELEOP_REPO_ID, fps=fps, arms=gen.arms, height=intr.height, width=intr.width,
                       max_episode_frames=max_frames, robot_type=robot_type_of(ROBOT_URDF)) as writer:
        for fp, slot in slots:
            t = slot.start_s + np.arange(int(slot.plan.duration_s * fps) + 1) / fps
            links, truth = gen.link_poses(fp, t)
            n = len(t)
            rgb = np.empty((n, intr.height, intr.width, 3), np.uint8)
            depth = np.empty((n, intr.height, intr.width), np.uint16)
            state = np.empty((n, 10 * len(gen.arms)), np.float32)
            joints = np.empty((n, 8 * len(gen.arms)), np.float32)
            for i in range(n):
                lp = {arm: {name: T[i] for name, T in links[arm].items()} for arm in gen.arms}
                frame = gen.renderer.render_robot(object_poses(gen.scene, slot, gen.fks, float(t[i])), lp)
                nrng = _rng(seed, _RNG_TELEOP, slot.index, i)
                rgb[i], depth_m = sensors.degrade(frame.rgb, frame.depth_m, frame.normal_camera, intr.K, gen.noise,
                                                  nrng, gen.sensor)
                depth[i] = sensors.depth_to_16uc1(depth_m)
                state[i], joints[i] = gen.state_rows(truth, i)
            label = f"teleop#{slot.index}"
            writer.add_episode(WriteEpisode(label=label, task=slot.task, rgb=rgb, depth_mm=depth, state=state,
                                            joints=joints))
            summary.episodes.append({"index": slot.index, "file": None, "source": label, "task": slot.task,
                                     "frames": n, "duration_s": round((n - 1) / fps, 3)})
        config = {"generator": "python -m tools.sample --mode teleop", "seed": seed, "episodes": n_episodes,
                  "short": short}
        if hard:  # only then: the default dataset's metadata stays byte for byte what it was
            config |= {"hard": True, "sensor_model": gen.sensor.describe()}
        provenance = {"inputs": {}, "config": config, "project_version": _project_version()}
        writer.finalize(airexo_metadata(intr, calibration, gen.arms, provenance))
    summary.seconds = time.perf_counter() - t_start
    return summary


def _project_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("airexo-adapt")
    except PackageNotFoundError:
        return "unknown"
