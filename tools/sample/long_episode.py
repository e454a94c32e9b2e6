"""One long episode, to measure that a conversion's memory does not grow with an episode's length.

``python -m tools.sample --long-minutes M --out DIR [--long-scale 0.5] [--seed 0]`` writes a contract
dataset folder (``dataset.yaml``, ``calibration.yaml``, ``reference.mcap``, ``recordings/session_000.mcap``)
whose one recording is one episode of ``M`` minutes (no ``/episode`` markers: the whole file).
``pipeline.bench --long-episode`` converts a 30-s and a long one made this way and compares the workers'
peak RSS.

What keeps it feasible on a small machine (rendering 7200 frames of the sample's scene would take hours):

* **a rendered loop, replayed**: one short pick-and-lift episode of the sample (``--short``'s motion, ~3 s)
  is rendered once, frame by frame at the camera's 12 Hz, and then played forward and backward
  (a palindrome, so poses, encoders and frames stay continuous) for the whole length, with fresh
  jittered camera stamps and 100 Hz encoder readings of the same palindrome motion. The frames repeat;
  the stamps, joints and byte counts of a real episode of that length do not;
* **a smaller image**: ``image_scale`` (default 0.5, 320x180) times the sample's 640x360, for the short
  and the long episode alike (what is compared is their ratio; the frame bytes scale both);
* raw ``bgr8`` colour and ``16UC1`` depth in CDR (decoding costs no JPEG work), lz4 chunks;
* no ground truth (nothing measured on it is a fidelity).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from tools.sample import human, sensors, timing
from tools.sample.generate import (
    ENCODER_LEAD_S,
    IMAGE_LATENCY_NS,
    JOINT_LATENCY_NS,
    FrameWriter,
    RecordingVariant,
    SampleGenerator,
    SampleSummary,
    dataset_yaml,
    object_poses,
    pipeline_calibration,
    plan_files,
)
from tools.sample.io import write_yaml
from tools.sample.render_frames import SampleRenderer
from tools.sample.seeds import seeded_rng

LONG_IMAGE_SCALE = 0.5
"""Default image size of the long episode relative to the sample's 640x360."""
LONG_VARIANT = RecordingVariant("cdr", "bgr8", "16UC1")
_RNG_LONG = 9001


def palindrome(x_s: np.ndarray, loop_s: float) -> np.ndarray:
    """Times ``x_s`` (s from the episode's start) folded into ``[0, loop_s]``: forward, then backward, again."""
    phase = np.mod(x_s, 2 * loop_s)
    return np.where(phase <= loop_s, phase, 2 * loop_s - phase)


def generate_long_episode(out_dir: str | Path, minutes: float, seed: int = 0,
                          image_scale: float = LONG_IMAGE_SCALE) -> SampleSummary:
    """Write the one-episode dataset folder of ``minutes`` minutes at ``image_scale`` to ``out_dir``."""
    t_start = time.perf_counter()
    if minutes <= 0:
        raise ValueError("minutes must be positive")
    out = Path(out_dir)
    gen = SampleGenerator(seed)
    scene = dataclasses.replace(gen.scene, intrinsics=gen.scene.intrinsics.scaled(image_scale))
    gen.scene = scene
    gen.renderer = SampleRenderer(scene, gen.robot_urdf, gen.exo_urdf)
    fp = plan_files(scene, gen.fks, seed, 1, short=True)[0]
    gen.calibrate([fp])
    slot = fp.slots[0]
    loop_s = slot.plan.duration_s

    # The loop: one rendered frame per camera period of the short episode.
    loop_t = slot.start_s + np.arange(int(np.floor(loop_s * timing.CAMERA_RATE_HZ)) + 1) / timing.CAMERA_RATE_HZ
    links, _ = gen.link_poses(fp, loop_t)
    K = scene.intrinsics.K
    loop: list[tuple[np.ndarray, np.ndarray]] = []
    for j, t in enumerate(loop_t):
        lp = {arm: {name: T[j] for name, T in links[arm].items()} for arm in gen.arms}
        hp = {arm: {name: T[0] for name, T in human.human_arm_poses(
            arm, (scene.T_world_base[arm] @ links[arm]["link7"][j])[None]).items()} for arm in gen.arms}
        rec = gen.renderer.render_recorded(object_poses(scene, slot, gen.fks, float(t)), lp, hp)
        rgb, depth_m = sensors.degrade(rec.rgb, rec.depth_m, rec.normal_camera, K, gen.noise,
                                       seeded_rng(seed, _RNG_LONG, j), gen.sensor)
        loop.append((rgb, depth_m))

    (out / "recordings").mkdir(parents=True, exist_ok=True)
    for stale in (out / "recordings").glob("*.mcap"):
        stale.unlink()
    write_yaml(out / "dataset.yaml", dataset_yaml(gen.arms),
               header=f"AirExo-2 long episode (python -m tools.sample --long-minutes {minutes:g}, seed {seed}, "
                      f"scale {image_scale:g}): a replayed loop, no ground truth.")
    write_yaml(out / "calibration.yaml", pipeline_calibration(gen.calibration).to_dict(),
               header="Calibration the pipeline uses (the sample's true one, at this image scale).")
    gen.write_reference(out / "reference.mcap")

    # Stamps of the whole episode, and the loop's time each one shows.
    rng = seeded_rng(seed, _RNG_LONG)
    t0 = fp.t0_ns
    cam0 = t0 + int(ENCODER_LEAD_S * 1e9)
    cam_ns = timing.jittered_stamps_ns(cam0, cam0 + int(minutes * 60e9), timing.CAMERA_RATE_HZ,
                                       timing.CAMERA_JITTER_S, rng)
    enc_ns = timing.jittered_stamps_ns(t0, int(cam_ns[-1]) + int(ENCODER_LEAD_S * 1e9), timing.ENCODER_RATE_HZ,
                                       timing.ENCODER_JITTER_S, rng)
    frame_of = np.clip(np.rint(palindrome((cam_ns - cam0) / 1e9, loop_s) * timing.CAMERA_RATE_HZ), 0,
                       len(loop) - 1).astype(int)
    names, positions = gen.encoder_positions(fp, slot.start_s + palindrome((enc_ns - cam0) / 1e9, loop_s))

    path = out / "recordings" / "session_000.mcap"
    enc_log = (enc_ns + JOINT_LATENCY_NS).tolist()
    # lz4 chunks: the point is the pipeline's memory, not its zstd decompression
    writer = FrameWriter(path, LONG_VARIANT, scene, compression="lz4")
    depth_msgs = [writer.depth_message(depth_m) for _, depth_m in loop]  # encoded once per loop frame
    try:
        j = 0
        for i, stamp in enumerate(cam_ns.tolist()):
            log = stamp + IMAGE_LATENCY_NS
            while j < len(enc_log) and enc_log[j] <= log:  # messages in log-time order
                writer.w.write_joints(int(enc_ns[j]), names, positions[j], log_time_ns=enc_log[j])
                j += 1
            writer.encoded_frame(stamp, loop[frame_of[i]][0], depth_msgs[frame_of[i]])
        for k in range(j, len(enc_log)):
            writer.w.write_joints(int(enc_ns[k]), names, positions[k], log_time_ns=enc_log[k])
    finally:
        writer.close()
    summary = SampleSummary(out_dir=out, recordings=[path])
    summary.episodes = [{"index": 0, "source": f"{path.name}#0", "frames": int(len(cam_ns)),
                         "duration_s": round((int(cam_ns[-1]) - int(cam_ns[0])) / 1e9, 3), "task": slot.task,
                         "image_size": [scene.intrinsics.width, scene.intrinsics.height], "loop_frames": len(loop)}]
    summary.seconds = time.perf_counter() - t_start
    return summary
