"""Issue 6's ordering on the real sample: the adapted sample is nearer the teleop-like one than the raw sample is.

One short recorded sample (seed 0, the generator's smallest useful size: ``--short``, 2 episodes of
~3 s, 72 frames) and the teleop-like sample of the same seed (same scene, calibration and motions,
rendered in the robot domain, written as a LeRobot dataset). The recorded sample is converted twice
with ``--workers 0``: ``--visual passthrough`` (raw: operator and exoskeleton still in the frames)
and ``--visual adapt`` (human removed, robot rendered); the second run reuses the first one's
ingest cache. Each conversion is compared with the teleop sample by ``compare_datasets``.

What is asserted, and what deliberately is not:

* **Images**: ``c2st_image_acc`` adapted < raw (the headline ordering), raw clearly separable, and
  the per-frame brightness / saturation distributions nearer for the adapted sample.
* **Depth**: the classifier test saturates on *both* sides (held-out accuracy 1.0 before the
  permutation-bias shift), so its ordering carries no signal and is not asserted. The reason is
  a real gap in the depth adaptor, not noise: adapted depth is *cleaner* than the sensor's (the
  robot's rendered depth has none of the sensor's holes, the operator's region is filled from the
  hole-free median reference), so its valid-pixel fraction (~0.99) is further from teleop's (~0.97)
  than the raw sample's (~0.965) is. What *is* clearly ordered -- the depth values themselves,
  histogrammed over the whole frame and inside the workspace box -- is asserted instead.
* **State/action** do not depend on the visual stage: identical for both, and not distinguishable
  from teleop's (the same motions; the classifier is at or below chance).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tools.compare import compare_datasets

pytestmark = pytest.mark.slow  # ~1.5-2.5 min on a loaded 2-core machine: two samples, two conversions

SEED = 0  # the seed of the conftest's short_sample


@pytest.fixture(scope="module")
def results(short_sample: dict[str, Path]) -> dict[str, dict[str, Any]]:
    """``compare_datasets(<conversion>, teleop)`` for the raw and the adapted conversion of one short sample."""
    return {name: compare_datasets(short_sample[name], short_sample["teleop"],
                                   short_sample["root"] / f"compare_{name}", report=False, seed=SEED)
            for name in ("raw", "adapted")}


def _hist_l1(stats_a: dict[str, Any], stats_b: dict[str, Any], key: str) -> float:
    return float(np.abs(np.asarray(stats_a[key]) - np.asarray(stats_b[key])).sum())


def test_adapted_image_gap_is_smaller_than_raw(results: dict[str, dict[str, Any]]) -> None:
    raw, adapted = results["raw"], results["adapted"]
    summary = {k: (r["c2st_image_acc"], r["c2st_image_ci95"]) for k, r in results.items()}
    assert raw["c2st_image_acc"] > 0.9 and raw["c2st_image_ci95"][0] > 0.5, summary  # operator in view: obvious
    assert adapted["c2st_image_acc"] < raw["c2st_image_acc"], summary
    for stat in ("brightness", "saturation"):
        d_raw = raw["images"][0]["distances"][stat]["w1"]
        d_adapted = adapted["images"][0]["distances"][stat]["w1"]
        assert d_adapted < d_raw, (stat, d_adapted, d_raw)


def test_adapted_depth_values_are_nearer_than_raw(results: dict[str, dict[str, Any]]) -> None:
    raw, adapted = results["raw"]["depth"][0], results["adapted"]["depth"][0]
    for key in ("hist_all", "hist_box"):  # whole frame; inside the workspace box (same box for both)
        d_raw = _hist_l1(raw["stats_a"], raw["stats_b"], key)
        d_adapted = _hist_l1(adapted["stats_a"], adapted["stats_b"], key)
        assert d_adapted < d_raw, (key, d_adapted, d_raw)
    median = {k: r["depth"][0]["stats_a"]["median_depth_mm"]["median"] for k, r in results.items()}
    teleop_median = raw["stats_b"]["median_depth_mm"]["median"]
    assert abs(median["adapted"] - teleop_median) < abs(median["raw"] - teleop_median), (median, teleop_median)


def test_state_is_not_what_differs(results: dict[str, dict[str, Any]]) -> None:
    raw, adapted = results["raw"], results["adapted"]
    for key in ("state", "action"):
        assert raw[f"c2st_{key}_acc"] == pytest.approx(adapted[f"c2st_{key}_acc"]), key  # visual stage only
        assert raw["c2st"][key]["p_value"] > 0.05, (key, raw[f"c2st_{key}_acc"], raw[f"c2st_{key}_ci95"])
