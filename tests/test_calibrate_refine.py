"""Refinement recovers a known perturbation; metrics, masks and frame selection behave."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.calibrate_synthetic import make_case, perturb, read_with

from calibrate.lm import LMOptions, refine_lm, signed_distance
from calibrate.metrics import calibration_errors, render_differences, summarise_errors
from calibrate.refine import CalibrationScene, Level, RefineOptions, refine
from calibrate.session import read_mask, select_diverse, write_mask
from schemas.errors import InputError


@pytest.fixture(scope="module")
def small_case():
    return make_case(n_frames=6, scale=0.5, seed=0)


def test_lm_recovers_a_known_perturbation(small_case) -> None:
    """The issue's initial errors (20 mm, 2 deg, 2 deg per joint zero) -> the issue's targets, 6 low-res frames."""
    case = small_case
    initial = perturb(case.truth, np.random.default_rng(1), 0.020, np.radians(2.0), np.radians(2.0))
    before = summarise_errors(calibration_errors(initial, case.truth))
    assert before["translation_err_mm"] == pytest.approx(20.0)
    scene = CalibrationScene(case.urdf, case.kin, read_with(case, initial), samples=case.samples)
    result = refine_lm(scene, initial, case.intrinsics, LMOptions(levels=((1.0, 10),), point_strides=(1,),
                                                                  n_threads=1))
    after = summarise_errors(calibration_errors(result.calibration, case.truth))
    assert after["translation_err_mm"] < 2.0, after
    assert after["rotation_err_deg"] < 0.2, after
    assert after["joint_zero_err_deg_max"] < 0.2, after
    # the history is the loss going down, and the render now matches the observation
    assert result.history[-1]["loss"] < 0.1 * result.history[0]["loss"]
    diff = render_differences(scene, initial, result.calibration, case.intrinsics)
    assert diff["mask_diff_pct"] < 0.2
    # signs, gripper and intrinsics are carried over untouched
    for arm, cal in result.calibration.arms.items():
        assert np.array_equal(cal.joint_sign, initial.arms[arm].joint_sign)
        assert cal.gripper == initial.arms[arm].gripper


@pytest.mark.slow
def test_adam_path_reduces_the_error(small_case) -> None:
    """The paper's optimiser (our schedule), a few steps at low resolution: it must head the right way."""
    case = small_case
    initial = perturb(case.truth, np.random.default_rng(2), 0.010, np.radians(1.0), np.radians(1.0))
    scene = CalibrationScene(case.urdf, case.kin, read_with(case, initial), samples=case.samples)
    opts = RefineOptions(levels=(Level(0.5, 15, 1.5e-3, 1.5e-3, 1.5e-3, point_stride=4),), n_threads=1)
    result = refine(scene, initial, case.intrinsics, opts)
    before = render_differences(scene, initial, initial, case.intrinsics)
    after = render_differences(scene, initial, result.calibration, case.intrinsics)
    assert after["mask_diff_pct"] < 0.6 * before["mask_diff_pct"]
    assert after["depth_diff_mm"] < before["depth_diff_mm"]


def test_render_differences_are_zero_at_the_truth(small_case) -> None:
    case = small_case
    scene = CalibrationScene(case.urdf, case.kin, case.frames, samples=case.samples)
    diff = render_differences(scene, case.truth, case.truth, case.intrinsics)
    assert diff["mask_diff_pct"] == 0.0
    assert diff["depth_diff_mm"] < 4.0  # the synthetic sensor noise (3 mm at 1 m, z^2) and mm rounding


def test_signed_distance() -> None:
    mask = np.zeros((9, 9), bool)
    mask[3:6, 2:7] = True
    sdf = signed_distance(mask)
    assert sdf[4, 4] == pytest.approx(-1.5)  # two pixel centres inside the edge, outline midway
    assert sdf[4, 1] == pytest.approx(0.5) and sdf[4, 2] == pytest.approx(-0.5)
    assert sdf[0, 4] == pytest.approx(2.5)


def test_mask_png_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    exo = rng.random((20, 30)) > 0.7
    ignore = (rng.random((20, 30)) > 0.8) & ~exo
    write_mask(tmp_path / "1.png", exo, ignore)
    e, i = read_mask(tmp_path / "1.png", (20, 30))
    assert np.array_equal(e, exo) and np.array_equal(i, ignore)
    with pytest.raises(InputError, match="30x20"):
        read_mask(tmp_path / "1.png", (21, 30))


def test_select_diverse_spreads_out() -> None:
    rng = np.random.default_rng(0)
    q = np.concatenate([rng.normal(0, 0.01, (50, 3)), [[1, 0, 0], [0, 1, 0], [0, 0, 1]]])
    pick = select_diverse(q, 4)
    assert {50, 51, 52} <= set(pick.tolist())
    assert np.array_equal(select_diverse(q, 100), np.arange(53))
