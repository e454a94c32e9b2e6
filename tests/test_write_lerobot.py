"""The LeRobot writer: round trip through LeRobotDataset, frame by frame, and the dropped-frame guards."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures.fakes import fake_calibration, fake_ingested, fake_pose

from schemas.episode import FilterVerdict, VisualEpisode
from schemas.features import KEY_ACTION, KEY_DEPTH, KEY_JOINTS, KEY_RGB, KEY_STATE
from stages.write import (
    DEPTH_MAX_MM,
    LeRobotWriter,
    airexo_metadata,
    episode_to_write,
    next_state_actions,
    write_dataset,
)

H, W = 24, 32


def _episodes(arms: tuple[str, ...] = ("left",), lengths: tuple[int, ...] = (12, 9)) -> list:
    out = []
    for k, n in enumerate(lengths):
        ing = fake_ingested(n, arms=arms, height=H, width=W, label=f"rec_{k}.mcap#0", task=f"task {k}",
                            offset=40 * k)
        out.append(episode_to_write(ing, fake_pose(ing)))
    return out


def _meta(arms: tuple[str, ...] = ("left",)) -> dict:
    cal = fake_calibration(arms)
    return airexo_metadata(cal.camera, cal, list(arms), {"inputs": {"a.mcap": "00"}, "config": {},
                                                         "project_version": "test"})


def _load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/test", root=root)


def test_next_state_actions_repeats_last() -> None:
    state = np.arange(12, dtype=np.float32).reshape(4, 3)
    action = next_state_actions(state)
    np.testing.assert_array_equal(action[:3], state[1:])
    np.testing.assert_array_equal(action[3], state[3])


def test_episode_to_write_applies_frame_keep() -> None:
    ing = fake_ingested(6)
    pose = fake_pose(ing)
    keep = np.array([1, 0, 1, 1, 0, 1], dtype=bool)
    visual = VisualEpisode(rgb=ing.rgb[::-1].copy(), depth_mm=ing.depth_mm[::-1].copy())
    ep = episode_to_write(ing, pose, visual, FilterVerdict(keep=True, reasons=[], frame_keep=keep))
    assert ep.n_frames == 4
    np.testing.assert_array_equal(ep.state, pose.state[keep])
    np.testing.assert_array_equal(ep.depth_mm, visual.depth_mm[keep])  # the visual stage's frames win
    floor = episode_to_write(ing)  # decode + write floor: zeros for the state, recorded frames
    assert floor.n_frames == 6 and not floor.state.any()
    np.testing.assert_array_equal(floor.rgb, ing.rgb)


@pytest.mark.parametrize(("arms", "lengths"), [(("left",), (12, 9)), (("left", "right"), (8, 2, 11))])
def test_round_trip_every_frame(tmp_path: Path, arms: tuple[str, ...], lengths: tuple[int, ...]) -> None:
    """Every frame at its own index; a two-frame episode in the middle (HEVC B-frames broke that)."""
    episodes = _episodes(arms, lengths)
    # Readings beyond the exact range must come back invalid, not as a false 4 m surface.
    episodes[1].depth_mm = episodes[1].depth_mm.copy()
    episodes[1].depth_mm[:, 5, 5] = 6000
    root = tmp_path / "ds"
    summary = write_dataset(root, episodes, repo_id="local/test", fps=10, arms=list(arms), airexo_meta=_meta(arms))
    assert summary.frames == sum(lengths) and summary.episodes[1].depth_px_beyond_range == lengths[1]

    ds = _load(root)
    assert ds.num_episodes == len(lengths) and len(ds) == sum(lengths) and ds.fps == 10
    idx = 0
    for k, ep in enumerate(episodes):
        expected_action = next_state_actions(ep.state)
        for i in range(ep.n_frames):
            item = ds[idx]
            idx += 1
            assert int(item["episode_index"]) == k and int(item["frame_index"]) == i
            assert item["task"] == f"task {k}"
            np.testing.assert_array_equal(item[KEY_STATE].numpy(), ep.state[i])
            np.testing.assert_array_equal(item[KEY_JOINTS].numpy(), ep.joints[i])
            np.testing.assert_array_equal(item[KEY_ACTION].numpy(), expected_action[i])
            depth = item[KEY_DEPTH].numpy().reshape(H, W)  # float32 mm
            want = ep.depth_mm[i].astype(np.float32)
            want[want > DEPTH_MAX_MM] = 0
            # Bit-exact at this frame's own timestamp: depth encodes the frame index, so a dropped or
            # shifted frame cannot pass. Zeros stay exactly zero (invalid).
            np.testing.assert_array_equal(depth, want, err_msg=f"episode {k} frame {i}")
            rgb = (item[KEY_RGB].numpy().transpose(1, 2, 0) * 255.0).round()
            assert np.abs(rgb - ep.rgb[i]).mean() < 6.0

    info = json.loads((root / "meta" / "info.json").read_text())
    for key, feat in info["features"].items():
        assert feat.get("names"), f"{key} has no names"
    assert info["features"][KEY_STATE]["names"][0] == f"{arms[0]}_tcp_x_m"
    assert info["features"][KEY_DEPTH]["info"]["is_depth_map"] is True
    meta = json.loads((root / "meta" / "airexo.json").read_text())
    assert set(meta["arms"]) == set(arms)
    assert np.asarray(meta["camera"]["K"]).shape == (3, 3)
    assert meta["provenance"]["inputs"] == {"a.mcap": "00"}
    for key in (KEY_RGB, KEY_DEPTH):  # the geometry also where LeRobot's dataset tools keep it
        feat_info = info["features"][key]["info"]
        assert feat_info["camera.K"] == meta["camera"]["K"] and feat_info["camera.width"] == meta["camera"]["width"]
        assert feat_info["camera.T_camera_base"] == {arm: a["T_camera_base"] for arm, a in meta["arms"].items()}


def test_slow_encoder_drops_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The PITFALL: LeRobot drops a frame when its queue stays full for 0.1 s; our writer must lose none.

    The depth codec is slowed to 0.15 s a frame. Plain LeRobot with a small queue loses frames in
    this setting (checked first, so the test stays adversarial); the writer, pacing on a small
    window, writes every frame at its own timestamp.
    """
    import lerobot.datasets.video_utils as vu
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import stages.write as write

    real = vu.quantize_depth

    def slow_quantize(*args, **kwargs):
        time.sleep(0.15)
        return real(*args, **kwargs)

    monkeypatch.setattr(vu, "quantize_depth", slow_quantize)
    (ep,) = _episodes(lengths=(12,))

    plain = LeRobotDataset.create("local/plain", 10, features=LeRobotWriter.features_for(["left"], H, W),
                                  root=tmp_path / "plain", streaming_encoding=True, encoder_queue_maxsize=2,
                                  depth_encoder=write.depth_encoder_config())
    action = next_state_actions(ep.state)
    for i in range(ep.n_frames):
        plain.add_frame({KEY_RGB: ep.rgb[i], KEY_DEPTH: ep.depth_mm[i][..., None], KEY_STATE: ep.state[i],
                         KEY_JOINTS: ep.joints[i], KEY_ACTION: action[i], "task": ep.task})
    plain_dropped = sum(plain.writer._streaming_encoder._dropped_frames.values())
    plain.save_episode()
    plain.finalize()
    assert plain_dropped > 0

    monkeypatch.setattr(write, "PACE_FRAMES", 2)
    root = tmp_path / "ds"
    write_dataset(root, [ep], repo_id="local/test", fps=10, arms=["left"], airexo_meta=_meta())
    ds = _load(root)
    assert len(ds) == 12
    for i in range(12):
        np.testing.assert_array_equal(ds[i][KEY_DEPTH].numpy().reshape(H, W), ep.depth_mm[i].astype(np.float32))


def test_reported_drop_fails_the_episode(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    real = StreamingVideoEncoder.feed_frame
    calls = {"n": 0}

    def dropping_feed(self, video_key, image):
        calls["n"] += 1
        if calls["n"] == 7:  # what LeRobot does on a full queue: count it and move on
            self._dropped_frames[video_key] = self._dropped_frames.get(video_key, 0) + 1
            return
        real(self, video_key, image)

    monkeypatch.setattr(StreamingVideoEncoder, "feed_frame", dropping_feed)
    (ep,) = _episodes(lengths=(10,))
    with pytest.raises(RuntimeError, match="dropped frames"):
        write_dataset(tmp_path / "ds", [ep], repo_id="local/test", fps=10, arms=["left"], airexo_meta=_meta())


def test_silent_drop_caught_by_length_check(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    real = StreamingVideoEncoder.feed_frame
    calls = {"n": 0}

    def silent_drop(self, video_key, image):
        calls["n"] += 1
        if calls["n"] != 5:
            real(self, video_key, image)

    monkeypatch.setattr(StreamingVideoEncoder, "feed_frame", silent_drop)
    (ep,) = _episodes(lengths=(10,))
    with pytest.raises(RuntimeError, match="video holds"):
        write_dataset(tmp_path / "ds", [ep], repo_id="local/test", fps=10, arms=["left"], airexo_meta=_meta())


def test_one_frame_episode_is_refused(tmp_path: Path) -> None:
    (ep,) = _episodes(lengths=(1,))
    with pytest.raises(ValueError, match="at least 2"):
        write_dataset(tmp_path / "ds", [ep], repo_id="local/test", fps=10, arms=["left"], airexo_meta=_meta())


def test_shape_mismatch_is_refused(tmp_path: Path) -> None:
    a, b = _episodes(lengths=(5, 5))
    b.rgb = b.rgb[:, :, :-2]
    b.depth_mm = b.depth_mm[:, :, :-2]
    with LeRobotWriter(tmp_path / "ds", repo_id="local/test", fps=10, arms=["left"], height=H, width=W) as writer:
        writer.add_episode(a)
        with pytest.raises(ValueError, match="rgb has shape"):
            writer.add_episode(b)
        writer.abort()
