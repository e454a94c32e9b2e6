"""Add a calibration session with known truth to a sample dataset folder (``python -m tools.sample`` output).

``python -m tools.sample.calibration_session DIR`` (after ``python -m tools.sample --out DIR``) writes::

    DIR/calibration/board.mcap       ~1.3 s of colour frames: an ArUco grid board on the platform,
                                     the exoskeleton parked in its zero-pose jig
    DIR/calibration/zero_pose.mcap   2 s of encoder readings in the jig
    DIR/calibration/play.mcap        ~12 s "play" motion of both arms, RGB-D + encoders, hands on handles
    DIR/calibration/masks/<stamp>.png  exoskeleton masks of every play frame (255 exo, 128 hands, 0 else)
    DIR/ground_truth/calibration_session.json   the errors injected below
and adds ``calibration_board`` / ``calibration_session`` to ``DIR/dataset.yaml``.

Everything is rendered with the TRUE calibration (``DIR/ground_truth/calibration.yaml``), so the
two-stage result can be scored. The first stage is made to start from the issue's errors, the way
they arise on a real rig: the board's mounting pose written in dataset.yaml is off by 20 mm and 2
degrees per arm (board misalignment), and the jig holds every joint 2 degrees off zero (printed-jig
tolerance), each with a random sign/direction. ArUco noise comes on top.

The scene, renderer, noise models, encoders, clocks and MCAP writer are the sample generator's
(``sample.*``, ``recording.writer``); seeds use purposes of their own so the episodes are
unchanged. The masks stand in for the paper's SAM-2 annotations (exact, from the render).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from calibrate.board import board_texture, render_board_view
from calibrate.config import BoardSpec
from calibrate.diffrender import ExoRaycaster
from calibrate.geometry import sample_surfaces
from calibrate.refine import link_poses_torch_fk
from calibrate.session import write_mask
from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from recording.writer import RecordingWriter
from schemas.calibration import Calibration, load_calibration
from schemas.recording import encoder_joint_names
from tools.sample import encoders, human, sensors, timing
from tools.sample.generate import ARM_JOINTS, EXO_URDF, IMAGE_LATENCY_NS, JOINT_LATENCY_NS, SampleGenerator
from tools.sample.io import write_yaml
from tools.sample.motion import SEED_Q_RAD, KeyTrack
from tools.sample.seeds import seeded_rng
from tools.sample.shapes import invert

_RNG_BOARD, _RNG_JIG, _RNG_PLAY, _RNG_PLAY_FRAME, _RNG_BOARD_FRAME = range(100, 105)

BOARD = dict(type="grid", dictionary="DICT_4X4_50", grid=(4, 3), marker_length_m=0.06, separation_m=0.015)
BOARD_CENTRE_WORLD_M = np.array([0.0, 0.02, 0.13])
"""Board on a post of the platform's front bar, between the arms, tilted to face the camera."""
BOARD_FRAMES = 16
ZERO_POSE_S = 2.0
PLAY_S = 12.0
PLAY_KEY_S = 1.2
PLAY_AMPLITUDE_RAD = np.array([0.55, 0.35, 0.6, 0.45, 0.8, 0.5, 1.0])
"""Half-range of the play motion's random keys around the ready pose, per joint."""
INJECTED_TRANSLATION_M = 0.020
INJECTED_ROTATION_RAD = np.radians(2.0)
INJECTED_JIG_RAD = np.radians(2.0)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return cv2.Rodrigues((_unit(axis) * angle).reshape(3, 1))[0]


def board_pose_world(T_world_camera: np.ndarray) -> np.ndarray:
    """T_world_marker: the board faces the camera (its z axis, into the board, points away from it)."""
    z = _unit(BOARD_CENTRE_WORLD_M - T_world_camera[:3, 3])
    x = _unit(np.cross(np.array([0.0, 0.0, -1.0]), z))  # horizontal, to the camera's right
    y = np.cross(z, x)
    spec = BoardSpec(**BOARD)
    w, h = spec.size_m
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = BOARD_CENTRE_WORLD_M - T[:3, :3] @ np.array([w / 2, h / 2, 0.0])  # origin = top-left corner
    return T


def _misalignment(rng: np.random.Generator) -> np.ndarray:
    """A rigid error of exactly 20 mm and 2 degrees, random direction and axis."""
    E = np.eye(4)
    E[:3, :3] = _rotation(rng.normal(size=3), INJECTED_ROTATION_RAD)
    E[:3, 3] = _unit(rng.normal(size=3)) * INJECTED_TRANSLATION_M
    return E


def _play_keys(kin: ArmKinematics, T_world_base: np.ndarray, n_keys: int, rng: np.random.Generator) -> np.ndarray:
    """Random joint keys around the ready pose, inside the limits, every link origin above the table."""
    keys = [SEED_Q_RAD.copy()]
    lo, hi = kin.joint_lower_rad + 0.1, kin.joint_upper_rad - 0.1
    while len(keys) < n_keys:
        q = np.clip(SEED_Q_RAD + rng.uniform(-1.0, 1.0, 7) * PLAY_AMPLITUDE_RAD, lo, hi)
        poses = link_poses_torch_fk(kin, q[None])
        z = np.array([(T_world_base @ T[0])[2, 3] for name, T in poses.items() if name != "base_link"])
        if z.min() > 0.06:
            keys.append(q)
    keys.append(SEED_Q_RAD.copy())
    return np.stack(keys)


def _encoder_row(calibration: Calibration, arms: list[str], q: dict[str, np.ndarray], width: dict[str, float]
                 ) -> tuple[list[str], np.ndarray]:
    names, cols = [], []
    for arm in arms:
        cal = calibration.arms[arm]
        names += encoder_joint_names(arm)
        cols += [encoders.joints_to_encoders(q[arm][None], cal.encoder_zero_rad, cal.joint_sign)[0],
                 encoders.gripper_to_encoder(np.array([width[arm]]), cal.gripper)]
    return names, np.concatenate(cols)


def write_calibration_session(dataset_dir: str | Path, seed: int | None = None, short: bool = False) -> dict:
    """Write the session into ``dataset_dir`` (a sample folder); returns what was injected.

    ``short``: 4 s of play and 6 board frames (for tests).
    """
    play_s = 4.0 if short else PLAY_S
    board_frames = 6 if short else BOARD_FRAMES
    t_start = time.perf_counter()
    root = Path(dataset_dir)
    gt_dir = root / "ground_truth"
    truth = load_calibration(gt_dir / "calibration.yaml")
    if seed is None:
        info = gt_dir / "info.json"
        seed = int(json.loads(info.read_text()).get("seed", 0)) if info.is_file() else 0
    gen = SampleGenerator(seed)
    scene, arms = gen.scene, gen.arms
    for arm in arms:  # the scene must be the sample's, or nothing below lines up
        if not np.allclose(scene.T_camera_base(arm), truth.arms[arm].T_camera_base, atol=1e-9):
            raise ValueError(f"seed {seed} does not rebuild the scene of {root} (arm {arm}); pass --seed")
    intr = scene.intrinsics
    exo_urdf = resolve_urdf(EXO_URDF)
    kin = ArmKinematics(exo_urdf, ARM_JOINTS)
    out = root / "calibration"
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for stale in (out / "masks").glob("*.png"):
        stale.unlink()
    objects_at_rest = {o.name: o.T_world_object for o in scene.objects}
    no_humans = {arm: {} for arm in arms}

    # -- the injected errors -------------------------------------------------------------------
    T_world_marker = board_pose_world(invert(scene.T_camera_world))
    brng = seeded_rng(seed, _RNG_BOARD)
    T_base_marker_true, T_base_marker_nominal, injected = {}, {}, {}
    for arm in arms:
        T_bm = invert(scene.T_world_base[arm]) @ T_world_marker
        E = _misalignment(brng)  # T_camera_base from the nominal mount = T_camera_base_true @ E
        T_base_marker_true[arm] = T_bm
        T_base_marker_nominal[arm] = invert(E) @ T_bm
        injected[arm] = {"T_base_marker_true": T_bm.tolist(), "error_in_base_frame": E.tolist()}
    jrng = seeded_rng(seed, _RNG_JIG)
    jig_q = {arm: jrng.choice([-1.0, 1.0], 7) * INJECTED_JIG_RAD for arm in arms}
    for arm in arms:
        injected[arm]["jig_joints_rad"] = jig_q[arm].tolist()

    # -- board frames: exoskeleton in the jig, nobody around, the board in front ----------------
    spec = BoardSpec(**BOARD)
    texture = board_texture(spec, px_per_m=2000.0)
    jig_poses = {arm: {n: T[0] for n, T in link_poses_torch_fk(kin, jig_q[arm][None], np.zeros(1)).items()}
                 for arm in arms}
    clean = gen.renderer.render_recorded(objects_at_rest, jig_poses, no_humans)
    T_camera_marker = scene.T_camera_world @ T_world_marker
    gray, cover = render_board_view(spec, intr.K, T_camera_marker, (intr.width, intr.height), texture=texture)
    n = T_camera_marker[:3, 2]
    rays = np.stack(np.meshgrid((np.arange(intr.width) - intr.cx) / intr.fx,
                                (np.arange(intr.height) - intr.cy) / intr.fy), axis=-1)
    z_board = float(n @ T_camera_marker[:3, 3]) / (rays[..., 0] * n[0] + rays[..., 1] * n[1] + n[2])
    front = (cover > 0) & ((clean.depth_m <= 0) | (z_board < clean.depth_m))
    alpha = np.where(front, cover, 0.0)[..., None]
    board_rgb = (gray.astype(np.float32)[..., None] * np.array([0.92, 0.92, 0.9]) + 8.0)
    rgb_board = (alpha * board_rgb + (1 - alpha) * clean.rgb.astype(np.float32)).clip(0, 255).astype(np.uint8)
    on_board = front & (cover > 0.5)
    depth_board = np.where(on_board, z_board, clean.depth_m).astype(np.float32)
    normal_board = np.where(on_board[..., None], -n.astype(np.float32), clean.normal_camera)
    t0 = timing.SESSION_START_NS - int(600e9)
    stamps = timing.jittered_stamps_ns(t0, t0 + int((board_frames - 0.5) / timing.CAMERA_RATE_HZ * 1e9),
                                       timing.CAMERA_RATE_HZ, timing.CAMERA_JITTER_S, seeded_rng(seed, _RNG_BOARD, 1))
    with RecordingWriter(out / "board.mcap", encoding="cdr") as w:
        for i, stamp in enumerate(stamps):
            frng = seeded_rng(seed, _RNG_BOARD_FRAME, i)
            rgb = sensors.add_rgb_noise(rgb_board, gen.noise, frng)
            depth = sensors.add_depth_noise(depth_board, normal_board, intr.K, gen.noise, frng)
            log = int(stamp) + IMAGE_LATENCY_NS
            w.write_color_compressed(int(stamp), rgb, fmt="jpeg", jpeg_quality=sensors.JPEG_QUALITY, log_time_ns=log)
            w.write_depth(int(stamp), sensors.depth_to_16uc1(depth), log_time_ns=log + 300_000)
            w.write_camera_info(int(stamp), intr, log_time_ns=log + 400_000)
    cv2.imwrite(str(out / "board_preview.jpg"), cv2.cvtColor(rgb_board, cv2.COLOR_RGB2BGR))

    # -- zero-pose capture: encoders only, 2 s in the jig, a hand's tremor of millidegrees ------
    t0 = timing.SESSION_START_NS - int(500e9)
    zero_ns = timing.jittered_stamps_ns(t0, t0 + int(ZERO_POSE_S * 1e9), timing.ENCODER_RATE_HZ,
                                        timing.ENCODER_JITTER_S, seeded_rng(seed, _RNG_JIG, 1))
    trng = seeded_rng(seed, _RNG_JIG, 2)
    with RecordingWriter(out / "zero_pose.mcap", encoding="cdr") as w:
        for stamp in zero_ns:
            q = {arm: jig_q[arm] + trng.normal(0.0, 2e-5, 7) for arm in arms}
            names, row = _encoder_row(truth, arms, q, {arm: 0.0 for arm in arms})
            w.write_joints(int(stamp), names, row, log_time_ns=int(stamp) + JOINT_LATENCY_NS)

    # -- play recording ------------------------------------------------------------------------
    prng = seeded_rng(seed, _RNG_PLAY)
    n_keys = int(np.ceil(play_s / PLAY_KEY_S)) + 1
    tracks, widths = {}, {}
    for arm in arms:
        keys = _play_keys(kin, scene.T_world_base[arm], n_keys, prng)
        tracks[arm] = KeyTrack(np.linspace(0.0, play_s, len(keys)), keys)
        widths[arm] = KeyTrack(np.linspace(0.0, play_s, len(keys)), prng.uniform(0.0, 0.1, (len(keys), 1)))
    t0 = timing.SESSION_START_NS - int(400e9)
    lead = int(0.15e9)
    cam_ns = timing.jittered_stamps_ns(t0 + lead, t0 + lead + int(play_s * 1e9), timing.CAMERA_RATE_HZ,
                                       timing.CAMERA_JITTER_S, seeded_rng(seed, _RNG_PLAY, 1))
    enc_ns = timing.jittered_stamps_ns(t0, t0 + 2 * lead + int(play_s * 1e9), timing.ENCODER_RATE_HZ,
                                       timing.ENCODER_JITTER_S, seeded_rng(seed, _RNG_PLAY, 2))

    def t_of(ns: np.ndarray) -> np.ndarray:
        return np.clip((np.asarray(ns) - t0 - lead) / 1e9, 0.0, play_s)

    events = [(int(s) + JOINT_LATENCY_NS, "joints", i) for i, s in enumerate(enc_ns)]
    events += [(int(s) + IMAGE_LATENCY_NS, "frame", i) for i, s in enumerate(cam_ns)]
    events.sort()
    samples = sample_surfaces(exo_urdf, 0.01)  # only the link list is needed for the exo-only render
    exo_rc = ExoRaycaster(intr, exo_urdf, arms, samples.link_names)
    enc_t = t_of(enc_ns)
    enc_q = {arm: tracks[arm](enc_t) for arm in arms}
    enc_w = {arm: widths[arm](enc_t)[:, 0] for arm in arms}
    with RecordingWriter(out / "play.mcap", encoding="cdr") as w:
        for log, kind, i in events:
            if kind == "joints":
                names, row = _encoder_row(truth, arms, {a: enc_q[a][i] for a in arms},
                                          {a: float(enc_w[a][i]) for a in arms})
                w.write_joints(int(enc_ns[i]), names, row, log_time_ns=log)
                continue
            t = t_of(cam_ns[i:i + 1])
            lp, hp, slot_T = {}, {}, []
            for arm in arms:
                q, width = tracks[arm](t), widths[arm](t)[:, 0]
                poses = link_poses_torch_fk(kin, q, width)
                lp[arm] = {name: T[0] for name, T in poses.items()}
                hp[arm] = {name: T[0] for name, T in human.human_arm_poses(
                    arm, (scene.T_world_base[arm] @ poses["link7"][0])[None]).items()}
                slot_T.append(np.stack([truth.arms[arm].T_camera_base @ lp[arm][n] for n in samples.link_names]))
            rec = gen.renderer.render_recorded(objects_at_rest, lp, hp)
            exo = exo_rc.render(np.concatenate(slot_T))
            visible = exo.mask & (np.abs(exo.depth_m - rec.depth_m) < 1e-3)
            write_mask(out / "masks" / f"{int(cam_ns[i])}.png", visible, rec.human_mask & ~visible)
            frng = seeded_rng(seed, _RNG_PLAY_FRAME, i)
            rgb = sensors.add_rgb_noise(rec.rgb, gen.noise, frng)
            depth = sensors.add_depth_noise(rec.depth_m, rec.normal_camera, intr.K, gen.noise, frng)
            w.write_color_compressed(int(cam_ns[i]), rgb, fmt="jpeg", jpeg_quality=sensors.JPEG_QUALITY,
                                     log_time_ns=log)
            w.write_depth(int(cam_ns[i]), sensors.depth_to_16uc1(depth), log_time_ns=log + 300_000)
            w.write_camera_info(int(cam_ns[i]), intr, log_time_ns=log + 400_000)

    # -- dataset.yaml and the record of what was injected ---------------------------------------
    ds_path = root / "dataset.yaml"
    ds = yaml.safe_load(ds_path.read_text())
    board_yaml = dict(BOARD, grid=list(BOARD["grid"]),
                      T_base_marker={arm: np.round(T_base_marker_nominal[arm], 12).tolist() for arm in arms})
    ds["calibration_board"] = board_yaml
    ds["calibration_session"] = {"board": "calibration/board.mcap", "zero_pose": "calibration/zero_pose.mcap",
                                 "play": "calibration/play.mcap", "masks": "calibration/masks"}
    header = "\n".join(line[2:] for line in ds_path.read_text().splitlines() if line.startswith("# "))
    write_yaml(ds_path, ds, header=header or None)
    record = {"seed": seed, "board": BOARD | {"grid": list(BOARD["grid"])},
              "injected": {"board_mount_translation_mm": INJECTED_TRANSLATION_M * 1000,
                           "board_mount_rotation_deg": float(np.degrees(INJECTED_ROTATION_RAD)),
                           "jig_joint_offset_deg": float(np.degrees(INJECTED_JIG_RAD))},
              "arms": injected, "board_frames": board_frames, "zero_pose_readings": int(len(zero_ns)),
              "play_frames": int(len(cam_ns)), "masks": "exact visible-exoskeleton masks; hands = 128 (ignore)",
              "seconds": round(time.perf_counter() - t_start, 2)}
    (gt_dir / "calibration_session.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.sample.calibration_session", description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path, help="a folder written by `python -m tools.sample --out`")
    p.add_argument("--seed", type=int, default=None, help="the sample's seed (default: ground_truth/info.json)")
    p.add_argument("--short", action="store_true", help="4 s of play, 6 board frames (for tests)")
    args = p.parse_args(argv)
    rec = write_calibration_session(args.dataset, args.seed, short=args.short)
    print(f"wrote {args.dataset / 'calibration'}: {rec['board_frames']} board frames, {rec['zero_pose_readings']} "
          f"zero-pose readings, {rec['play_frames']} play frames in {rec['seconds']:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
