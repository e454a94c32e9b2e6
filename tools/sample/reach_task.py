"""A reach-and-lift task whose target pose depends on a randomised 3-D object position.

``python -m tools.sample --reach --out DIR [--episodes 36] [--seed 0]`` writes a recorded (exoskeleton) session in
the sample's contract layout (``dataset.yaml``, ``calibration.yaml``, ``reference.mcap``,
``recordings/session_<k>.mcap``, ``ground_truth/``), converted like the sample with ``python -m pipeline
adapt``. It exists to show that a policy learns (``make rise2-learning``): in every episode each arm reaches
for, grasps and lifts its one toy (left: the red block, right: the yellow block), and each toy stands on a
pedestal whose position on the table (x, y within +-8 cm) and height (1-7 cm) are drawn per episode, so the
grasp pose depends on the toy's 3-D position. Everything else is the default sample's machinery
(:class:`tools.sample.generate.SampleGenerator`: kinematics, renderer, sensor model, encoders, MCAP variants),
at half resolution (320x180) and with the ~3 s episodes of ``--short`` so that 30+ episodes are written
and converted in minutes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from tools.sample import shapes, timing
from tools.sample.generate import (
    ENCODER_LEAD_S,
    RECORDING_VARIANTS,
    SHORT_EPISODE_S,
    EpisodeSlot,
    FilePlan,
    SampleGenerator,
    SampleSummary,
    dataset_yaml,
    pipeline_calibration,
    prepare_output,
)
from tools.sample.io import write_yaml
from tools.sample.motion import plan_episode
from tools.sample.render_frames import SampleRenderer
from tools.sample.scene import Scene, SceneObject
from tools.sample.seeds import seeded_rng

REACH_TASK_TEXT = "pick up the red block and the yellow block"
DEFAULT_REACH_EPISODES = 36
IMAGE_SCALE = 0.5
"""Image size relative to the sample's 640x360 (rendering and conversion cost scale with the pixels)."""

TOYS = {"left": "red_block", "right": "yellow_block"}
"""The one toy each arm picks (the sample's other toys are left out of this scene)."""
XY_RANGE_M = 0.08
"""Half-width of the square around the toy's sample position from which its position is drawn."""
PEDESTAL_TOP_M = (0.01, 0.07)
"""Range of the pedestal's top height above the table (the toy's resting height)."""
PEDESTAL_SIZE_M = (0.09, 0.09, 0.08)
"""Pedestal box; it is sunk into the table so its top is at the drawn height (the table hides the rest)."""
PEDESTAL_RGB = (0.35, 0.36, 0.40)
MAX_DRAWS = 50
"""Draws per episode before giving up on a reachable layout."""


def reach_base_scene(scene: Scene, scale: float = IMAGE_SCALE) -> Scene:
    """The sample's scene at ``scale`` resolution with only the two target toys and their pedestals."""
    toys = [o for o in scene.objects if o.name in TOYS.values()]
    pedestals = [SceneObject(f"{o.side}_pedestal", shapes.box(PEDESTAL_SIZE_M), PEDESTAL_RGB,
                             shapes.pose((*o.T_world_object[:2, 3], -PEDESTAL_SIZE_M[2])))
                 for o in toys]
    return dataclasses.replace(scene, intrinsics=scene.intrinsics.scaled(scale),
                               objects=[*toys, *pedestals])


def episode_scene(base: Scene, nominal_xy: dict[str, np.ndarray], rng: np.random.Generator) -> tuple[Scene, dict]:
    """``base`` with each toy and its pedestal moved to a random 3-D position; returns the scene and the layout."""
    objects, layout = [], {}
    by_name = {o.name: o for o in base.objects}
    for arm, name in TOYS.items():
        toy = by_name[name]
        xy = nominal_xy[arm] + rng.uniform(-XY_RANGE_M, XY_RANGE_M, 2)
        top = float(rng.uniform(*PEDESTAL_TOP_M))
        extent_z = float(np.ptp(toy.mesh[0][:, 2]))
        # The toy rests on the pedestal: its frame (bottom-face centre) at the pedestal top; height_m is its
        # top above the table, which is what the grasp planner reads.
        objects.append(dataclasses.replace(toy, T_world_object=shapes.pose((*xy, top), rng.uniform(-0.6, 0.6)),
                                           height_m=top + extent_z))
        ped = by_name[f"{arm}_pedestal"]
        objects.append(dataclasses.replace(ped, T_world_object=shapes.pose((*xy, top - PEDESTAL_SIZE_M[2]))))
        # where the planner puts the TCP to grasp it (sample.motion.plan_arm), in the camera frame
        grasp = np.array([*xy, max(top + extent_z - 0.022, 0.018), 1.0])
        layout[arm] = {"toy": name, "xyz_world_m": [round(float(v), 5) for v in (*xy, top)],
                       "grasp_xyz_camera_m": [round(float(v), 5) for v in (base.T_camera_world @ grasp)[:3]]}
    return dataclasses.replace(base, objects=objects), layout


def generate_reach_task(out_dir: str | Path, seed: int = 0, n_episodes: int = DEFAULT_REACH_EPISODES,
                        image_scale: float = IMAGE_SCALE) -> SampleSummary:
    """Write the reach task's session (one episode per recording) to ``out_dir``; returns what was written."""
    t_start = time.perf_counter()
    if n_episodes < 1:
        raise ValueError("need at least one episode")
    out = Path(out_dir)
    gen = SampleGenerator(seed)
    base = reach_base_scene(gen.scene, image_scale)
    nominal = {o.side: o.T_world_object[:2, 3].copy() for o in base.objects if o.name in TOYS.values()}
    gen.scene = base
    gen.renderer = SampleRenderer(base, gen.robot_urdf, gen.exo_urdf)

    files: list[FilePlan] = []
    scenes: list[Scene] = []
    layouts: list[dict] = []
    t_ns = timing.SESSION_START_NS
    for k in range(n_episodes):
        rng = seeded_rng(seed, 7001, k)
        for _ in range(MAX_DRAWS):
            scene_k, layout = episode_scene(base, nominal, rng)
            try:
                plan = plan_episode(scene_k, gen.fks, float(rng.uniform(*SHORT_EPISODE_S)), True, rng)
                break
            except RuntimeError:  # a draw the arm cannot reach: draw again
                continue
        else:
            raise RuntimeError(f"episode {k}: no reachable toy layout in {MAX_DRAWS} draws")
        slot = EpisodeSlot(index=k, plan=plan, start_s=ENCODER_LEAD_S, task=REACH_TASK_TEXT)
        files.append(FilePlan(index=k, name=f"session_{k:03d}.mcap", variant=RECORDING_VARIANTS[k % len(
            RECORDING_VARIANTS)], slots=[slot], markers=False, t0_ns=t_ns, camera_start_s=ENCODER_LEAD_S,
            camera_end_s=slot.end_s))
        t_ns += int((slot.end_s + 2 * ENCODER_LEAD_S + rng.uniform(15.0, 40.0)) * 1e9)
        scenes.append(scene_k)
        layouts.append(layout)
    gen.calibrate(files)

    gt_dir = prepare_output(out)
    write_yaml(out / "dataset.yaml", dataset_yaml(gen.arms, task=REACH_TASK_TEXT),
               header=f"AirExo-2 reach task (python -m tools.sample --reach, seed {seed}): "
                      "synthetic, with ground truth.")
    write_yaml(out / "calibration.yaml", pipeline_calibration(gen.calibration).to_dict(),
               header="Calibration the pipeline uses (identical to ground_truth/calibration.yaml).")
    write_yaml(gt_dir / "calibration.yaml", gen.calibration.to_dict(),
               header="True calibration of the reach-task session.")
    gen.scene = dataclasses.replace(base, objects=[])  # reference: the empty workspace (the toys move per episode)
    gen.write_reference(out / "reference.mcap")

    summary = SampleSummary(out_dir=out, recordings=[])
    futures: list[Future] = []
    with ThreadPoolExecutor(max_workers=1) as saver:
        for fp, scene_k in zip(files, scenes, strict=True):
            gen.scene = scene_k  # this episode's toy layout (same camera, arms and meshes as the renderer's)
            path = out / "recordings" / fp.name
            futures += gen.write_recording(path, fp, gt_dir, saver)
            summary.recordings.append(path)
    summary.episodes = sorted((f.result() for f in futures), key=lambda e: e["index"])
    for ep, layout in zip(summary.episodes, layouts, strict=True):
        ep["layout"] = layout
    info = {"seed": seed, "task": "reach", "image_scale": image_scale, "episodes": summary.episodes,
            "layout": "per episode and arm: the toy's resting position (world frame, m; z = pedestal top)"}
    (gt_dir / "info.json").write_text(json.dumps(info, indent=1, default=str))
    summary.seconds = time.perf_counter() - t_start
    return summary
