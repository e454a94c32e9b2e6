"""A converted dataset in LeRobot's own tools (issue 15).

The camera geometry survives ``lerobot-edit-dataset`` (split -> merge -> delete_episodes, remove_feature),
RISE-2 then trains on the edited dataset, LeRobot's ACT and Diffusion Policy train on the colour + state
view, and ``lerobot-dataset-viz`` saves a rerun recording with the depth. The LeRobot console scripts
run in ONE interpreter (their entry points, called with their argv, as the installed commands do): each
fresh interpreter costs ~10 s of imports on this machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures.fakes import fake_calibration, fake_ingested, fake_intrinsics, fake_pose

from pipeline import lerobot_tools
from schemas.features import INFO_CAMERA_K, INFO_T_CAMERA_BASE, KEY_DEPTH, KEY_RGB, KEY_STATE
from stages.write import airexo_metadata, episode_to_write, write_dataset

H, W = 36, 64
ARMS = ("left", "right")
LENGTHS = (10, 8, 9)


def _info(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


def _camera_entries(root: Path, key: str) -> dict:
    return {k: v for k, v in (_info(root)["features"][key].get("info") or {}).items() if k.startswith("camera.")}


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset written by our writer: 3 short episodes, 64x36 colour + depth, two arms."""
    root = tmp_path_factory.mktemp("eco") / "converted"
    episodes = []
    for k, n in enumerate(LENGTHS):
        ing = fake_ingested(n, arms=ARMS, height=H, width=W, label=f"rec_{k}.mcap#0", task="stack", offset=40 * k)
        episodes.append(episode_to_write(ing, fake_pose(ing)))
    cal = fake_calibration(ARMS)
    meta = airexo_metadata(fake_intrinsics(H, W), cal, list(ARMS), {"inputs": {}, "config": {}})
    write_dataset(root, episodes, repo_id="local/converted", fps=10, arms=list(ARMS), airexo_meta=meta)
    return root


@pytest.fixture(scope="module")
def edited(converted: Path) -> dict[str, Path]:
    """split -> merge -> delete_episodes with lerobot-edit-dataset's own functions."""
    from lerobot.datasets.dataset_tools import delete_episodes, merge_datasets, split_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = converted.parent / "edited"
    parts = split_dataset(LeRobotDataset("local/converted", root=converted), {"train": [0, 2], "val": [1]},
                          output_dir=out / "split")
    merged = merge_datasets([parts["val"], parts["train"]], "local/merged", output_dir=out / "merged")
    delete_episodes(merged, [0], output_dir=out / "deleted", repo_id="local/deleted")  # the val episode
    return {"split_train": out / "split" / "train", "split_val": out / "split" / "val", "merged": out / "merged",
            "deleted": out / "deleted"}


@pytest.fixture(scope="module")
def rgb(converted: Path) -> Path:
    """The colour + state view ``train`` uses (``<dataset>_rgb``)."""
    return lerobot_tools.training_dataset(converted)


RUNNER = r"""
import json, sys, traceback
from importlib.metadata import entry_points
status = {}
for name, script, argv in json.loads(sys.argv[1]):
    sys.argv = [script, *argv]
    try:
        entry_points(group="console_scripts")[script].load()()
        status[name] = "ok"
    except SystemExit as exc:
        status[name] = "ok" if exc.code in (0, None) else f"exit {exc.code}"
    except Exception:
        status[name] = traceback.format_exc()[-4000:]
print("STATUS " + json.dumps(status))
"""

TRAIN_SMALL = ["--num_workers=0", "--save_freq=2", "--log_freq=1"]
ACT_TINY = ["--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
            "--policy.n_encoder_layers=1", "--policy.n_vae_encoder_layers=1", "--policy.chunk_size=4",
            "--policy.n_action_steps=4", "--policy.latent_dim=8"]
DIFFUSION_TINY = ["--policy.n_obs_steps=1", "--policy.horizon=8", "--policy.n_action_steps=4",
                  "--policy.drop_n_last_frames=0", "--policy.down_dims=[16,32]", "--policy.diffusion_step_embed_dim=16",
                  "--policy.spatial_softmax_num_keypoints=8", "--policy.num_train_timesteps=10"]


@pytest.fixture(scope="module")
def lerobot_runs(edited: dict[str, Path], rgb: Path, converted: Path) -> dict:
    """lerobot-train (rise2 on the edited dataset; act, diffusion on the colour view) and lerobot-dataset-viz."""
    from lerobot_policy_rise2.testing import tiny_cli_args

    out = converted.parent / "runs"
    deleted = edited["deleted"]
    rise2 = ["--policy.type=rise2", "--dataset.repo_id=local/deleted", f"--dataset.root={deleted}",
             "--policy.device=cpu", "--env_eval_freq=0", "--policy.push_to_hub=false", "--steps=2", "--batch_size=2",
             f"--output_dir={out / 'rise2'}", "--policy.workspace=custom", "--policy.workspace_min=[-5,-5,0]",
             "--policy.workspace_max=[5,5,5]", *TRAIN_SMALL, *tiny_cli_args()]
    jobs = [
        ["rise2", "lerobot-train", rise2],
        ["act", "lerobot-train", lerobot_tools.train_args("act", rgb, steps=2, batch_size=2, output_dir=out / "act",
                                                          extra=TRAIN_SMALL + ACT_TINY)],
        ["diffusion", "lerobot-train", lerobot_tools.train_args("diffusion", rgb, steps=2, batch_size=2,
                                                                output_dir=out / "diffusion",
                                                                extra=TRAIN_SMALL + DIFFUSION_TINY)],
        ["viz", "lerobot-dataset-viz", lerobot_tools.viz_command(deleted, 1, out / "viz")[1:]],
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1",
           "HF_LEROBOT_HOME": str(out / "hf_home"), "MPLBACKEND": "Agg"}
    res = subprocess.run([sys.executable, "-c", RUNNER, json.dumps([[n, s, [str(a) for a in argv]]
                                                                     for n, s, argv in jobs])],
                         capture_output=True, text=True, timeout=900, env=env)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("STATUS ")]
    assert res.returncode == 0 and lines, (res.stdout[-3000:], res.stderr[-5000:])
    return {"status": json.loads(lines[-1][len("STATUS "):]), "out": out, "deleted": deleted}


# ── item 1: the camera geometry where LeRobot keeps it ───────────────────────────────────────────


def test_camera_geometry_in_the_camera_features_info(converted: Path) -> None:
    from lerobot_policy_rise2.dataset_meta import read_camera_intrinsics

    cal = fake_calibration(ARMS)
    K = fake_intrinsics(H, W).K
    for key in (KEY_RGB, KEY_DEPTH):
        info = _info(converted)["features"][key]["info"]
        np.testing.assert_array_equal(info[INFO_CAMERA_K], K)
        assert info["camera.width"] == W and info["camera.height"] == H
        assert set(info[INFO_T_CAMERA_BASE]) == set(ARMS)
        for arm in ARMS:
            np.testing.assert_allclose(info[INFO_T_CAMERA_BASE][arm], cal.arms[arm].T_camera_base)
        assert "video.codec" in info  # LeRobot's own entries are kept next to ours
    assert _info(converted)["features"][KEY_DEPTH]["info"]["is_depth_map"] is True
    airexo = json.loads((converted / "meta" / "airexo.json").read_text())  # kept for provenance
    np.testing.assert_array_equal(airexo["camera"]["K"], K)
    width, height, K_read = read_camera_intrinsics(converted)
    assert (width, height) == (W, H)
    np.testing.assert_array_equal(K_read, K)


@pytest.mark.slow
def test_camera_geometry_survives_split_merge_delete(converted: Path, edited: dict[str, Path], rgb: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_policy_rise2.dataset_meta import read_camera_intrinsics

    want = {key: _camera_entries(converted, key) for key in (KEY_RGB, KEY_DEPTH)}
    assert want[KEY_RGB] and want[KEY_RGB] == want[KEY_DEPTH]
    for name, root in {**edited, "remove_feature": rgb}.items():
        keys = (KEY_RGB,) if name == "remove_feature" else (KEY_RGB, KEY_DEPTH)
        for key in keys:
            assert _camera_entries(root, key) == want[key], (name, key)
        assert read_camera_intrinsics(root) == read_camera_intrinsics(converted), name
    for name, root in edited.items():  # LeRobot drops our own file: the reason info.json holds the geometry
        assert not (root / "meta" / "airexo.json").exists(), name
    ds = LeRobotDataset("local/deleted", root=edited["deleted"])
    assert ds.num_episodes == 2 and len(ds) == LENGTHS[0] + LENGTHS[2]


def test_read_camera_intrinsics_prefers_info_json(tmp_path: Path) -> None:
    from lerobot_policy_rise2.dataset_meta import read_camera_intrinsics

    meta = tmp_path / "meta"
    meta.mkdir()
    assert read_camera_intrinsics(tmp_path) is None
    K_old = [[10.0, 0, 5], [0, 10.0, 4], [0, 0, 1]]
    (meta / "airexo.json").write_text(json.dumps({"camera": {"width": 10, "height": 8, "K": K_old}}))
    assert read_camera_intrinsics(tmp_path) == (10, 8, K_old)  # older datasets: airexo.json only
    K_rgb, K_depth = [[20.0, 0, 9], [0, 20.0, 7], [0, 0, 1]], [[21.0, 0, 9], [0, 21.0, 7], [0, 0, 1]]
    video = {"dtype": "video", "shape": [16, 20, 3], "names": ["height", "width", "channels"]}
    features = {KEY_RGB: {**video, "info": {"camera.K": K_rgb, "camera.width": 20, "camera.height": 16}},
                KEY_STATE: {"dtype": "float32", "shape": [20], "names": None}}
    (meta / "info.json").write_text(json.dumps({"features": features}))
    assert read_camera_intrinsics(tmp_path) == (20, 16, K_rgb)  # info.json wins over airexo.json
    features[KEY_DEPTH] = {**video, "shape": [16, 20, 1], "info": {"is_depth_map": True, "camera.K": K_depth}}
    (meta / "info.json").write_text(json.dumps({"features": features}))
    assert read_camera_intrinsics(tmp_path) == (20, 16, K_depth)  # the depth camera's first; size from its shape


# ── item 2: built-in policies on the colour + state view ─────────────────────────────────────────


@pytest.mark.slow
def test_rgb_only_copy_keeps_everything_but_depth(converted: Path, rgb: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src, dst = _info(converted)["features"], _info(rgb)["features"]
    assert rgb == converted.with_name("converted_rgb")
    assert set(src) - set(dst) == {KEY_DEPTH} and lerobot_tools.depth_feature_keys(dst) == []
    src_videos = sorted((converted / "videos" / KEY_RGB).rglob("*.mp4"))
    dst_videos = sorted((rgb / "videos" / KEY_RGB).rglob("*.mp4"))
    assert src_videos and [p.read_bytes() for p in src_videos] == [p.read_bytes() for p in dst_videos]
    assert (rgb / "meta" / "airexo.json").read_bytes() == (converted / "meta" / "airexo.json").read_bytes()
    a, b = LeRobotDataset("local/converted", root=converted), LeRobotDataset("local/converted_rgb", root=rgb)
    assert len(a) == len(b) == sum(LENGTHS)
    np.testing.assert_array_equal(a[11][KEY_STATE].numpy(), b[11][KEY_STATE].numpy())
    # a second call reuses the copy; converting the source again refreshes it
    stamp = (rgb / "meta" / "info.json").stat().st_mtime_ns
    assert lerobot_tools.training_dataset(converted) == rgb
    assert (rgb / "meta" / "info.json").stat().st_mtime_ns == stamp
    info_src = converted / "meta" / "info.json"
    os.utime(info_src, (info_src.stat().st_atime + 60, info_src.stat().st_mtime + 60))
    lerobot_tools.training_dataset(converted)
    assert (rgb / "meta" / "info.json").stat().st_mtime_ns != stamp


def test_input_features_arg_is_colour_and_state(converted: Path) -> None:
    arg = lerobot_tools.input_features_arg(converted)
    assert arg.startswith("--policy.input_features=") and " " not in arg  # one shell/make token
    feats = json.loads(arg.split("=", 1)[1])
    assert feats == {KEY_RGB: {"type": "VISUAL", "shape": [3, H, W]},
                     KEY_STATE: {"type": "STATE", "shape": [10 * len(ARMS)]}}


def test_lerobot_tools_cli_errors(converted: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert lerobot_tools.main(["rgb-only", str(tmp_path / "missing"), str(tmp_path / "x")]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err
    (tmp_path / "exists").mkdir()
    assert lerobot_tools.main(["rgb-only", str(converted), str(tmp_path / "exists")]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert lerobot_tools.main(["viz", str(converted), "--episode", "3", "--out", str(tmp_path)]) == 2
    assert "episode 3 out of range" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown policy"):
        lerobot_tools.train_args("pi0", converted)
    args = lerobot_tools.train_args("diffusion", converted, steps=5, extra=["--policy.use_group_norm=false"])
    assert args[-1] == "--policy.use_group_norm=false"  # the user's word comes last, so it wins
    assert "--policy.pretrained_backbone_weights=null" in args and "--steps=5" in args


def test_make_targets_call_the_tools(converted: Path, tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    ds = str(converted)

    def dry(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["make", "-n", "--no-print-directory", "-C", str(root), *args], capture_output=True,
                              text=True, timeout=30)

    out = dry("train-act", "train-diffusion", "viz", "rgb-only", f"DATASET_DIR={ds}", "STEPS=3", "EPISODE=2",
              "ARGS=--batch_size=4")
    assert out.returncode == 0, out.stderr
    assert f"-m pipeline.lerobot_tools train act {ds} --steps 3 -- --batch_size=4" in out.stdout
    assert f"-m pipeline.lerobot_tools train diffusion {ds} --steps 3 -- --batch_size=4" in out.stdout
    assert f"-m pipeline.lerobot_tools viz {ds} --episode 2 --out outputs/viz" in out.stdout
    assert f"-m pipeline.lerobot_tools rgb-only {ds} {ds}_rgb --overwrite" in out.stdout
    # a folder that is no dataset (and not the sample, which would be converted first) stops early
    out = dry("viz", f"DATASET_DIR={tmp_path / 'none'}")
    assert out.returncode != 0 and "no LeRobot dataset" in out.stdout


@pytest.mark.slow
def test_rise2_trains_on_the_edited_dataset(lerobot_runs: dict, converted: Path) -> None:
    """No meta/airexo.json after the edits: the intrinsics come from info.json into the checkpoint."""
    assert lerobot_runs["status"]["rise2"] == "ok", lerobot_runs["status"]["rise2"]
    ckpt = lerobot_runs["out"] / "rise2" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert (ckpt / "model.safetensors").exists()
    np.testing.assert_array_equal(config["camera_K"], fake_intrinsics(H, W).K)
    assert (config["camera_width"], config["camera_height"]) == (W, H)


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["act", "diffusion"])
def test_builtin_policy_trains_on_colour_and_state(lerobot_runs: dict, policy: str) -> None:
    assert lerobot_runs["status"][policy] == "ok", lerobot_runs["status"][policy]
    ckpt = lerobot_runs["out"] / policy / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert (ckpt / "model.safetensors").exists() and config["type"] == policy
    assert KEY_RGB in config["input_features"] and KEY_DEPTH not in config["input_features"]
    assert config["pretrained_backbone_weights"] is None  # nothing was downloaded


@pytest.mark.slow
def test_viz_saves_a_rerun_recording_with_depth(lerobot_runs: dict) -> None:
    import warnings

    assert lerobot_runs["status"]["viz"] == "ok", lerobot_runs["status"]["viz"]
    path = lerobot_tools.rrd_path(lerobot_runs["deleted"], 1, lerobot_runs["out"] / "viz")
    assert path.is_file() and path.stat().st_size > 1000
    from rerun.recording import load_recording

    with warnings.catch_warnings():  # deprecated in rerun 0.32 for an experimental reader; still the stable API
        warnings.simplefilter("ignore", DeprecationWarning)
        columns = load_recording(path).schema().component_columns()
    by_entity = {(c.entity_path, c.component.split(":")[0]) for c in columns}
    assert (f"/{KEY_DEPTH}", "DepthImage") in by_entity
    assert any(entity == f"/{KEY_RGB}" for entity, _ in by_entity)
