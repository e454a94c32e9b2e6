"""End to end with the real stages: small MCAPs (CDR and JSON) -> ``python -m pipeline adapt`` -> LeRobotDataset."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from fixtures.mcap_writers import T0_NS, calibration, depth_pattern_mm, rgb_pattern, write_recording

from pipeline.cache import sha256_file
from schemas.calibration import save_calibration
from schemas.features import KEY_ACTION, KEY_DEPTH, KEY_JOINTS, KEY_RGB, KEY_STATE
from stages.write import DEPTH_MAX_MM

REPO_ROOT = Path(__file__).resolve().parents[1]
H, W = 24, 32
MS = 1_000_000


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("e2e") / "ds"
    (root / "recordings").mkdir(parents=True)
    (root / "dataset.yaml").write_text(yaml.safe_dump({
        "task": "stack the cups", "min_episode_s": 1.0,
        "robot": {"urdf": "builtin:rizon4", "arms": {"left": {"joints": [f"joint{i}" for i in range(1, 8)]}}},
        "exoskeleton": {"urdf": "builtin:airexo2"},
    }))
    save_calibration(calibration(("left",), height=H, width=W), root / "calibration.yaml")
    write_recording(root / "recordings" / "rec_000.mcap", n_frames=15, size=(H, W))
    # Two episodes in one JSON-encoded file; the first has its own task text.
    markers = [(T0_NS - MS, "start:pour the water"), (T0_NS + 1300 * MS + MS, "stop"),
               (T0_NS + 1500 * MS - MS, "start"), (T0_NS + 2900 * MS + MS, "stop")]
    write_recording(root / "recordings" / "rec_001.mcap", n_frames=30, size=(H, W), encoding="json",
                    markers=markers)
    return root


def _input_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): sha256_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_adapt_end_to_end(dataset: Path, tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pipeline.resources import arm_kinematics
    from pipeline.run import AdaptOptions, adapt
    from schemas.calibration import load_calibration
    from schemas.config import load_dataset_config
    from stages.encoder_to_pose import encoder_to_pose
    from stages.ingest import ingest_episode, scan_episodes

    before = _input_hashes(dataset)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "pipeline", "adapt", str(dataset), str(out), "--workers", "0",
                           "--repo-id", "me/e2e", "--visual", "passthrough"],
                          capture_output=True, text=True, cwd=REPO_ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert _input_hashes(dataset) == before
    assert "wrote " in proc.stderr and "[ingest" in proc.stderr

    ds = LeRobotDataset("me/e2e", root=out)
    assert ds.num_episodes == 3 and len(ds) == 15 + 14 + 15

    # Expected values from the stages themselves, called directly (checks the plumbing, not the maths).
    config = load_dataset_config(dataset / "dataset.yaml")
    cal = load_calibration(dataset / "calibration.yaml")
    from pipeline.dag import RunContext

    arms = arm_kinematics(RunContext(dataset_root=dataset, config=config, calibration=cal))
    lower = {a: k.joint_lower_rad for a, k in arms.items()}
    spans = [s for f in sorted((dataset / "recordings").glob("*.mcap")) for s in scan_episodes(f)]
    idx = 0
    for e, span in enumerate(spans):
        ing = ingest_episode(span, config, cal, lower)
        pose = encoder_to_pose(ing, config, cal, arms)
        first_k = int(ing.source_frame_index[0])
        for i in range(ing.n_frames):
            item = ds[idx]
            idx += 1
            assert int(item["episode_index"]) == e
            assert item["task"] == ("pour the water" if e == 1 else "stack the cups")
            np.testing.assert_array_equal(item[KEY_STATE].numpy(), pose.state[i])
            np.testing.assert_array_equal(item[KEY_JOINTS].numpy(), pose.joints[i])
            np.testing.assert_array_equal(item[KEY_ACTION].numpy(), pose.state[min(i + 1, ing.n_frames - 1)])
            k = first_k + i  # the frame's index in its recording: depth/colour patterns depend on it
            depth = item[KEY_DEPTH].numpy().reshape(H, W)
            want = depth_pattern_mm(k, H, W).astype(np.float32)
            want[want > DEPTH_MAX_MM] = 0  # the far corner of the pattern passes 4 m: written as invalid
            np.testing.assert_array_equal(depth, want)
            assert depth[0, 0] == 0  # the invalid pixel stays invalid
            rgb = (item[KEY_RGB].numpy().transpose(1, 2, 0) * 255).round()
            assert np.abs(rgb - rgb_pattern(k, H, W)).mean() < 40  # lossy AV1 on a busy 32x24 pattern

    meta = json.loads((out / "meta" / "airexo.json").read_text())
    assert meta["provenance"]["inputs"] == before
    info = json.loads((out / "meta" / "info.json").read_text())
    assert all(f.get("names") for f in info["features"].values())
    report = json.loads((out / "report.json").read_text())
    assert report["frames_out"] == 44 and report["episodes_out"] == 3

    # A rerun finds every stage in the cache and writes the same data.
    again = adapt(dataset, out, AdaptOptions(workers=0, overwrite=True, quiet=True, repo_id="me/e2e"), log=None)
    assert all(t.computed == 0 for name, t in again.stages.items() if name != "write")
    import pandas as pd

    new = pd.read_parquet(out / "data")
    np.testing.assert_array_equal(np.stack(new[KEY_STATE]), np.stack([ds.hf_dataset[i][KEY_STATE].numpy()
                                                                        for i in range(len(ds))]))


@pytest.mark.slow
def test_bench_writes_the_numbers(dataset: Path, tmp_path: Path) -> None:
    from pipeline.bench import bench

    path = tmp_path / "outputs" / "bench.json"
    result = bench(dataset, workers=0, json_path=path)
    data = json.loads(path.read_text())
    assert {"end_to_end_fps", "floor_fps", "peak_rss_mb", "stages"} <= set(data)
    assert data["end_to_end_fps"] > 0 and data["floor_fps"] > 0 and data["peak_rss_mb"] > 100
    assert {"ingest", "encoder_to_pose", "filter", "write"} <= set(data["stages"])
    assert data["details"]["frames_out"] == 44 and data["details"]["floor_frames_out"] == 44
    assert result.end_to_end_fps == pytest.approx(data["end_to_end_fps"], rel=1e-3)
