"""``compare_datasets`` end to end on small synthetic LeRobot datasets (RGB + depth video, named state/action)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from fixtures.compare_synthetic import Domain, write_synthetic_dataset

from tools.compare import compare_datasets
from tools.compare.__main__ import main

pytestmark = pytest.mark.slow  # builds three small video datasets (a few seconds) and compares them

EPISODES, FRAMES = 8, 20
SHIFTED = "left_tcp_z_m"
EXTRA = "observation.extra"


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``ref`` and ``same`` from one distribution (different seeds); ``diff`` shifted in every modality."""
    root = tmp_path_factory.mktemp("compare_ds")
    shifted = Domain(brightness=25.0, tint=(1.1, 1.0, 0.85), blur_px=1.0, state_shift={SHIFTED: 0.2},
                     depth_holes=0.1)
    return {
        "ref": write_synthetic_dataset(root / "ref", seed=11, episodes=EPISODES, frames=FRAMES),
        "same": write_synthetic_dataset(root / "same", seed=21, episodes=EPISODES, frames=FRAMES),
        "diff": write_synthetic_dataset(root / "diff", seed=31, episodes=EPISODES, frames=FRAMES, domain=shifted,
                                        extra_features={EXTRA: {"dtype": "float32", "shape": (2,),
                                                                "names": ["e0", "e1"]}}),
    }


@pytest.fixture(scope="module")
def same_result(datasets: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("compare_same")
    return compare_datasets(datasets["ref"], datasets["same"], out, label_a="ref", label_b="same"), out


@pytest.fixture(scope="module")
def diff_result(datasets: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("compare_diff")
    return compare_datasets(datasets["ref"], datasets["diff"], out, report=False, permutations=5)


def test_same_distribution_is_indistinguishable(same_result: tuple[dict, Path]) -> None:
    res, _ = same_result
    for key in ("image", "depth", "state"):
        acc, (lo, hi) = res[f"c2st_{key}_acc"], res[f"c2st_{key}_ci95"]
        assert lo <= 0.5 <= hi, (key, acc, lo, hi)
        assert abs(acc - 0.5) < 0.15, (key, acc)
    assert res["schema"]["differences"] == []
    assert res["a"]["frames_sampled"] == EPISODES * FRAMES


def test_different_distribution_is_separable(diff_result: dict[str, Any]) -> None:
    assert diff_result["c2st_image_acc"] > 0.9 and diff_result["c2st_image_ci95"][0] > 0.75
    assert diff_result["c2st_depth_acc"] > 0.9
    assert diff_result["c2st_state_acc"] > 0.7 and diff_result["c2st_state_ci95"][0] > 0.5
    assert diff_result["c2st"]["state"]["top_feature_names"][0] == SHIFTED
    images = diff_result["images"][0]
    assert images["stats_b"]["brightness"]["median"] > images["stats_a"]["brightness"]["median"] + 10
    # Blurred frames are less sharp.
    assert (images["stats_b"]["sharpness_laplacian_var"]["median"]
            < images["stats_a"]["sharpness_laplacian_var"]["median"])


def test_schema_diff_and_distance_ranking(diff_result: dict[str, Any]) -> None:
    schema = diff_result["schema"]
    assert schema["only_in_b"] == [EXTRA] and schema["only_in_a"] == []
    assert schema["features"]["observation.state"]["mismatch"] == []
    assert schema["features"]["observation.images.global_depth"]["a"]["is_depth_map"]
    top = diff_result["top_distances"]
    assert {top[0]["dim"], top[1]["dim"]} == {SHIFTED}  # state and action (= next state) both shifted
    assert top[0]["w1"] == pytest.approx(0.2, abs=0.03)
    assert EXTRA not in diff_result["distances"]  # only one side has it: nothing to compare


def test_depth_valid_fraction_and_workspace_box(diff_result: dict[str, Any]) -> None:
    depth = diff_result["depth"][0]
    # 2 % (ref) and 10 % (diff) holes: written as 0, decoded as depth_min (10 mm), counted invalid.
    assert depth["stats_a"]["valid_fraction"]["median"] == pytest.approx(0.98, abs=0.01)
    assert depth["stats_b"]["valid_fraction"]["median"] == pytest.approx(0.90, abs=0.015)
    assert depth["stats_a"]["encodable_range_mm"] == [10.0, 4000.0]
    box = diff_result["workspace_box"]
    assert box["uses_intrinsics"] and box["min_m"][2] < 0.7 < box["max_m"][2]
    # The table (1 m) lies inside the box's depth range, so most valid pixels are in it.
    assert depth["stats_a"]["in_box_fraction"]["median"] > 0.3


def test_kinematics_sections(diff_result: dict[str, Any]) -> None:
    kin = diff_result["kinematics"]
    assert kin["layout"]["a"][0]["how"] == "airexo names"
    arm = kin["arms"][0]
    # Every synthetic episode closes the gripper once and opens it once.
    assert arm["gripper"]["a"]["closes"] == EPISODES and arm["gripper"]["b"]["opens"] == EPISODES
    assert arm["smoothness"]["speed"]["a"]["median"] > 0
    assert kin["action_consistency"]["a"]["looks_like_next_state"]
    assert diff_result["episodes"]["a"]["episodes"] == EPISODES
    assert diff_result["episodes"]["b"]["duration_s"]["median"] == pytest.approx(FRAMES / 10)


def test_json_and_html_report(same_result: tuple[dict, Path]) -> None:
    res, out = same_result

    def no_nan(token: str) -> None:
        raise AssertionError(f"non-standard JSON constant {token}")

    doc = json.loads((out / "compare.json").read_text(), parse_constant=no_nan)
    for key in ("c2st_image_acc", "c2st_state_acc", "c2st_action_acc", "c2st_depth_acc", "distances"):
        assert key in doc
    assert set(doc["distances"]) == {"observation.state", "action"}
    assert SHIFTED in doc["distances"]["observation.state"]
    page = (out / "report.html").read_text()
    for section in ("Domain gap", "Schema", "Episodes", "Per-dimension distances", "Kinematics", "Colour images",
                    "Depth"):
        assert f">{section}" in page
    images = re.findall(r'<img src="([^"]+)"', page)
    assert len(images) >= 10
    assert all((out / src).is_file() and (out / src).stat().st_size > 1000 for src in images)


def test_cli_and_episode_limit(datasets: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "cli"
    rc = main([str(datasets["ref"]), str(datasets["diff"]), "--out", str(out), "--no-report", "--max-frames", "40",
               "--max-episodes", "4", "--permutations", "2"])
    assert rc == 0
    doc = json.loads((out / "compare.json").read_text())
    assert doc["a"]["rows_read"] == 4 * FRAMES and doc["episodes"]["a"]["episodes_read"] == 4
    assert doc["a"]["frames_sampled"] == 40
    assert "observation.extra: only in B" in capsys.readouterr().out
    assert main([str(tmp_path / "missing"), str(datasets["ref"]), "--out", str(out)]) == 2


def test_accepts_open_dataset_objects(datasets: dict[str, Path], tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/ref", root=datasets["ref"], episodes=[0, 2, 4])
    res = compare_datasets(ds, datasets["same"], tmp_path, report=False, max_frames=30, permutations=2)
    assert res["a"]["rows_read"] == 3 * FRAMES and res["episodes"]["a"]["episodes_read"] == 3
    assert res["c2st_image_acc"] is not None and (tmp_path / "compare.json").is_file()
