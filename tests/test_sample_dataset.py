"""The generated sample: contract validity, MCAP topics and encodings, ground truth, determinism.

One short sample (3 episodes, so both the two-episode CDR file and the JSON file exist) is
generated per module; determinism generates a one-episode sample twice.
"""

from __future__ import annotations

import base64
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from kinematics.chain import ArmKinematics
from kinematics.descriptions import resolve_urdf
from kinematics.mapping import encoders_to_gripper_width, encoders_to_joints
from schemas.calibration import load_calibration
from schemas.config import DatasetPaths, load_dataset_config
from schemas.recording import (
    TOPIC_CAMERA_INFO,
    TOPIC_COLOR,
    TOPIC_COLOR_COMPRESSED,
    TOPIC_DEPTH,
    TOPIC_EPISODE,
    TOPIC_JOINTS,
    encoder_joint_names,
)
from tools.sample.generate import generate_sample

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sample_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sample")
    generate_sample(out, seed=0, n_episodes=3, short=True)
    return out


def _messages(path: Path) -> dict[str, list[tuple[int, object, str]]]:
    """topic -> [(log_time_ns, decoded message, message encoding)] in log-time order."""
    out: dict[str, list] = {}
    factory = DecoderFactory()
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                msg = json.loads(message.data)
            else:
                msg = factory.decoder_for(channel.message_encoding, schema)(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, msg, channel.message_encoding))
    return out


def _get(msg: object, key: str) -> object:
    return msg[key] if isinstance(msg, dict) else getattr(msg, key)


def _stamp_ns(msg: object) -> int:
    stamp = _get(_get(msg, "header"), "stamp")
    return int(_get(stamp, "sec")) * 1_000_000_000 + int(_get(stamp, "nanosec"))


def _bytes(msg: object) -> bytes:
    data = _get(msg, "data")
    return base64.b64decode(data) if isinstance(data, str) else bytes(data)


def test_contract_files_load(sample_dir: Path) -> None:
    paths = DatasetPaths(sample_dir)
    config = load_dataset_config(paths.dataset_yaml)
    cal = load_calibration(paths.calibration_yaml)
    true_cal = load_calibration(paths.ground_truth_dir / "calibration.yaml")
    assert config.robot_urdf == "builtin:rizon4" and config.exoskeleton_urdf == "builtin:airexo2"
    assert config.arm_names == ["left", "right"] and config.task
    for arm, spec in config.arms.items():
        assert spec.tcp_link == "flange" and spec.tcp_offset_m[2] > 0.1  # between the fingertips
        np.testing.assert_allclose(cal.arms[arm].T_camera_base, true_cal.arms[arm].T_camera_base)
    assert cal.camera is not None and (cal.camera.width, cal.camera.height) == (640, 360)
    assert abs(cal.camera.fx - 460) < 5 and abs(cal.camera.cx - 320) < 10 and abs(cal.camera.cy - 180) < 10
    # The two arms' bases are different places, both in front of the camera.
    bases = [cal.arms[a].T_camera_base[:3, 3] for a in ("left", "right")]
    assert np.linalg.norm(bases[0] - bases[1]) > 0.5 and all(b[2] > 0.5 for b in bases)
    assert [p.name for p in paths.recordings()] == ["session_000.mcap", "session_001.mcap"]
    assert paths.reference_mcap is not None


def test_topics_and_encodings(sample_dir: Path) -> None:
    rec = sample_dir / "recordings"
    cdr = _messages(rec / "session_000.mcap")
    js = _messages(rec / "session_001.mcap")
    ref = _messages(sample_dir / "reference.mcap")
    assert {m[2] for msgs in cdr.values() for m in msgs} == {"cdr"}
    assert {m[2] for msgs in js.values() for m in msgs} == {"json"}
    assert set(cdr) == {TOPIC_COLOR_COMPRESSED, TOPIC_DEPTH, TOPIC_CAMERA_INFO, TOPIC_JOINTS, TOPIC_EPISODE}
    assert set(js) == {TOPIC_COLOR, TOPIC_DEPTH, TOPIC_CAMERA_INFO, TOPIC_JOINTS}
    assert set(ref) == {TOPIC_COLOR, TOPIC_DEPTH, TOPIC_CAMERA_INFO}
    assert {_get(m, "format") for _, m, _ in cdr[TOPIC_COLOR_COMPRESSED]} == {"jpeg"}
    assert {_get(m, "encoding") for _, m, _ in cdr[TOPIC_DEPTH]} == {"16UC1"}
    assert {_get(m, "encoding") for _, m, _ in js[TOPIC_COLOR]} == {"rgb8"}
    assert {_get(m, "encoding") for _, m, _ in js[TOPIC_DEPTH]} == {"32FC1"}
    assert {_get(m, "encoding") for _, m, _ in ref[TOPIC_COLOR]} == {"bgr8"}
    for msgs in (cdr, js):
        colour = msgs.get(TOPIC_COLOR) or msgs[TOPIC_COLOR_COMPRESSED]
        stamps = [_stamp_ns(m) for _, m, _ in colour]
        assert stamps == [_stamp_ns(m) for _, m, _ in msgs[TOPIC_DEPTH]]  # registered streams share stamps
        rate = 1e9 / np.median(np.diff(stamps))
        assert 10 <= rate <= 15
        enc_rate = 1e9 / np.median(np.diff([_stamp_ns(m) for _, m, _ in msgs[TOPIC_JOINTS]]))
        assert 90 <= enc_rate <= 110
        names = set(_get(msgs[TOPIC_JOINTS][0][1], "name"))
        assert names == set(encoder_joint_names("left") + encoder_joint_names("right"))
        info = msgs[TOPIC_CAMERA_INFO][0][1]
        assert len(_get(info, "k")) == 9 and _get(info, "width") == 640
    # 32FC1 holes are NaN; 16UC1 holes are 0.
    z32 = np.frombuffer(_bytes(js[TOPIC_DEPTH][5][1]), np.float32)
    assert np.isnan(z32).mean() > 0.005 and np.nanmax(z32) < 10.0
    z16 = np.frombuffer(_bytes(cdr[TOPIC_DEPTH][5][1]), np.uint16)
    assert (z16 == 0).mean() > 0.005 and z16.max() > 1000


def test_episode_markers(sample_dir: Path) -> None:
    cdr = _messages(sample_dir / "recordings" / "session_000.mcap")
    texts = [str(_get(m, "data")) for _, m, _ in cdr[TOPIC_EPISODE]]
    assert texts[0].startswith("start:") and texts[1] == "stop"
    assert texts[2].startswith("start:") and texts[3] == "stop" and len(texts) == 4
    marks = [t for t, _, _ in cdr[TOPIC_EPISODE]]
    colour = [_stamp_ns(m) for _, m, _ in cdr[TOPIC_COLOR_COMPRESSED]]
    outside = [s for s in colour if not (marks[0] <= s <= marks[1] or marks[2] <= s <= marks[3])]
    assert len(outside) >= 6  # frames before, between and after the episodes (dropped by the pipeline)


def test_ground_truth_matches_recordings(sample_dir: Path) -> None:
    cal = load_calibration(sample_dir / "calibration.yaml")
    config = load_dataset_config(sample_dir / "dataset.yaml")
    urdf = resolve_urdf(config.robot_urdf)
    kin = {arm: ArmKinematics(urdf, s.joints, tcp_link=s.tcp_link, tcp_offset_m=s.tcp_offset_m)
           for arm, s in config.arms.items()}
    info = json.loads((sample_dir / "ground_truth" / "info.json").read_text())
    assert [e["source"] for e in info["episodes"]] == ["session_000.mcap#0", "session_000.mcap#1",
                                                      "session_001.mcap#0"]
    wrapped = False
    for k, ep in enumerate(info["episodes"]):
        gt = np.load(sample_dir / "ground_truth" / f"episode_{k}.npz")
        n = gt["stamps_ns"].shape[0]
        assert 30 <= n <= 45  # ~3 s at 12 Hz
        assert gt["state"].shape == (n, 20) and gt["joints"].shape == (n, 16)
        assert gt["robot_rgb"].shape == (n, 360, 640, 3) and gt["robot_rgb"].dtype == np.uint8
        assert gt["robot_depth_mm"].dtype == np.uint16 and gt["robot_mask"].dtype == bool
        assert gt["human_mask"].shape == (n, 360, 640) and gt["human_mask"].dtype == bool
        assert gt["robot_mask"].mean() > 0.03 and gt["human_mask"].mean() > 0.03
        msgs = _messages(sample_dir / "recordings" / ep["source"].split("#")[0])
        colour = msgs.get(TOPIC_COLOR) or msgs[TOPIC_COLOR_COMPRESSED]
        assert set(gt["stamps_ns"].tolist()) <= {_stamp_ns(m) for _, m, _ in colour}
        # Joints decoded from the encoders, interpolated at the colour stamps, match the true joints.
        joint_msgs = [m for _, m, _ in msgs[TOPIC_JOINTS]]
        t = np.array([_stamp_ns(m) for m in joint_msgs], dtype=np.float64)
        for a, arm in enumerate(("left", "right")):
            names = encoder_joint_names(arm)
            pos = np.array([[dict(zip(_get(m, "name"), _get(m, "position"), strict=True))[nm] for nm in names]
                            for m in joint_msgs])
            wrapped |= bool((np.abs(np.diff(pos[:, :7], axis=0)) > np.pi).any())
            c = cal.arms[arm]
            q = encoders_to_joints(pos[:, :7], c.encoder_zero_rad, c.joint_sign, kin[arm].joint_lower_rad)
            w = encoders_to_gripper_width(pos[:, 7], c.gripper)
            ts = gt["stamps_ns"].astype(np.float64)
            q_at = np.stack([np.interp(ts, t, q[:, j]) for j in range(7)], axis=1)
            np.testing.assert_allclose(q_at, gt["joints"][:, 8 * a:8 * a + 7], atol=1.5e-3)
            np.testing.assert_allclose(np.interp(ts, t, w), gt["joints"][:, 8 * a + 7], atol=2e-4)
            T = c.T_camera_base @ kin[arm].tcp_pose(q_at)
            np.testing.assert_allclose(T[:, :3, 3], gt["state"][:, 10 * a:10 * a + 3], atol=3e-3)
            np.testing.assert_allclose(T[:, :2, :3].reshape(n, 6), gt["state"][:, 10 * a + 3:10 * a + 9], atol=5e-3)
    assert wrapped, "no encoder reading wrapped around 0 / 2pi"


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    generate_sample(tmp_path / "a", seed=5, n_episodes=1, short=True)
    generate_sample(tmp_path / "b", seed=5, n_episodes=1, short=True)
    a, b = _digests(tmp_path / "a"), _digests(tmp_path / "b")
    assert a == b and len(a) >= 7
