"""Fidelity metrics with known answers (fidelity.metrics, fidelity.evaluate.align_monotone)."""

from __future__ import annotations

import math

import numpy as np

from tools.fidelity.evaluate import align_monotone, visible_robot
from tools.fidelity.metrics import PSNR_CAP_DB, DepthErrorHistogram, FidelityAccumulator, iou, meets, psnr, ssim


def test_psnr_known_value() -> None:
    a = np.zeros((10, 10, 3), np.uint8)
    b = np.full((10, 10, 3), 16, np.uint8)  # MSE 256 -> 10 log10(65025 / 256) = 24.048 dB
    assert math.isclose(psnr(a, b), 10 * math.log10(255**2 / 256), rel_tol=1e-6)
    assert psnr(a, a) == PSNR_CAP_DB
    m = np.zeros((10, 10), bool)
    m[:5] = True
    b2 = a.copy()
    b2[5:] = 200  # differs only outside the mask
    assert psnr(a, b2, m) == PSNR_CAP_DB
    assert math.isnan(psnr(a, b, np.zeros((10, 10), bool)))


def test_ssim_identity_and_degradation() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    assert math.isclose(ssim(a, a), 1.0, abs_tol=1e-5)
    # flat images: variances vanish and SSIM is the luminance term (2 mx my + C1) / (mx^2 + my^2 + C1)
    c1 = (0.01 * 255) ** 2
    x, y = np.full((16, 16), 100, np.uint8), np.full((16, 16), 110, np.uint8)
    assert math.isclose(ssim(x, y), (2 * 100 * 110 + c1) / (100**2 + 110**2 + c1), rel_tol=1e-4)


def test_iou_and_depth_histogram() -> None:
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True
    b[1:3] = True
    assert iou(a, b) == 4 / 12
    assert iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0
    h = DepthErrorHistogram()
    pred = np.array([100, 105, 0, 110, 120], np.uint16)
    true = np.array([100, 100, 100, 100, 0], np.uint16)  # errors 0, 5, (invalid), 10, (invalid)
    h.add(pred, true)
    assert h.n == 3 and h.percentile(50) == 5 and h.percentile(95) == 10


def test_accumulator_summary_and_targets() -> None:
    acc = FidelityAccumulator()
    img = np.full((8, 8, 3), 50, np.uint8)
    region = np.zeros((8, 8), bool)
    region[2:4, 2:4] = True
    robot = np.zeros((8, 8), bool)
    robot[5:, 5:] = True
    d = np.full((8, 8), 1000, np.uint16)
    acc.add(img, img, region, robot, robot, d, d)
    s = acc.summary()
    assert s["psnr_db"] == PSNR_CAP_DB and s["robot_iou"] == 1.0 and s["depth_median_mm"] == 0
    assert meets("psnr_db", 31.0) and not meets("psnr_db", 29.0) and meets("depth_median_mm", 4.0)
    assert meets("ssim", 0.5) is None


def test_align_monotone_recovers_subsequence() -> None:
    rng = np.random.default_rng(0)
    ref = np.cumsum(rng.normal(size=(40, 3)), axis=0)
    keep = np.sort(rng.choice(40, 25, replace=False))
    q = ref[keep] + rng.normal(scale=0.01, size=(25, 3))
    np.testing.assert_array_equal(align_monotone(q, ref), keep)
    np.testing.assert_array_equal(align_monotone(ref, ref), np.arange(40))


def test_visible_robot_from_depth() -> None:
    robot = np.array([[0.0, 0.8, 0.8]], np.float32)
    adapted = np.array([[900, 800, 500]], np.uint16)  # the third pixel: something in front
    assert visible_robot(robot, adapted).tolist() == [[False, True, False]]
