"""End to end: sample + calibration session with truth -> ``python -m calibrate`` -> report within targets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from calibrate.cli import main
from schemas.calibration import load_calibration
from tools.sample.calibration_session import write_calibration_session
from tools.sample.generate import generate_sample


@pytest.fixture(scope="module")
def sample_with_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("calib_sample")
    generate_sample(out, seed=0, n_episodes=1, short=True)
    write_calibration_session(out, short=True)
    return out


@pytest.mark.slow
def test_calibrate_sample_end_to_end(sample_with_session: Path, tmp_path: Path) -> None:
    ds = sample_with_session
    data = yaml.safe_load((ds / "dataset.yaml").read_text())
    assert data["calibration_board"]["type"] == "grid" and "calibration_session" in data
    injected = json.loads((ds / "ground_truth" / "calibration_session.json").read_text())
    assert injected["injected"]["board_mount_translation_mm"] == 20.0

    out = tmp_path / "cal" / "calibration.yaml"
    # the paper's 40 play frames: with 24 the joint-zero error sat at the 0.2 deg target (0.201 on one
    # machine, below on another); 40 reach 0.054 for ~20 s more
    assert main([str(ds), "--out", str(out), "--frames", "40"]) == 0
    refined = load_calibration(out)  # the contract's format, validated on the way in
    truth = load_calibration(ds / "ground_truth" / "calibration.yaml")
    for arm, cal in refined.arms.items():
        assert np.array_equal(cal.joint_sign, truth.arms[arm].joint_sign)
    report = json.loads((out.parent / "calibration_report.json").read_text())
    for key in ("translation_err_mm", "rotation_err_deg", "joint_zero_err_deg_max", "mask_diff_pct",
                "depth_diff_mm", "seconds"):
        assert isinstance(report[key], float), key
    ini = report["initial"]
    # the first stage starts where the issue says (board mount and jig errors + ArUco noise) ...
    assert 18.0 < ini["translation_err_mm"] < 22.0 and 1.8 < ini["rotation_err_deg"] < 2.2
    assert 1.9 < ini["joint_zero_err_deg_max"] < 2.1
    # ... and the second reaches the targets
    assert report["translation_err_mm"] < 2.0
    assert report["rotation_err_deg"] < 0.2
    assert report["joint_zero_err_deg_max"] < 0.2
    assert report["mask_diff_pct"] < 0.2 * ini["mask_diff_pct"]
    for name in ("overlay_before.png", "overlay_after.png", "loss_curve.png"):
        assert (out.parent / name).stat().st_size > 1000


def test_missing_play_recording_is_one_line_error(sample_with_session: Path, tmp_path: Path, capsys) -> None:
    ds = tmp_path / "ds"
    ds.mkdir()
    for name in ("dataset.yaml", "calibration.yaml"):
        (ds / name).write_text((sample_with_session / name).read_text())
    assert main([str(ds), "--out", str(tmp_path / "o" / "c.yaml"), "--init", str(ds / "calibration.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "play.mcap" in err[0] and "not found" in err[0]
