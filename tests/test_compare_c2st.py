"""The classifier two-sample test on plain arrays: calibration, power, the episode split, the interval."""

from __future__ import annotations

import numpy as np
import pytest

from tools.compare.c2st import c2st, fit_logistic, wilson_interval


def _episodes(rng: np.random.Generator, n_ep: int, per_ep: int, d: int, offset_sd: float = 0.0,
              shift: np.ndarray | None = None, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``n_ep`` episodes of ``per_ep`` samples: a per-episode offset plus per-sample noise."""
    x, g = [], []
    for e in range(n_ep):
        centre = rng.normal(0, offset_sd, d)
        x.append(centre + scale * rng.normal(size=(per_ep, d)))
        g += [e] * per_ep
    out = np.concatenate(x)
    if shift is not None:
        out = out + shift
    return out, np.asarray(g)


def test_wilson_interval_matches_the_formula() -> None:
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    lo, hi = wilson_interval(100, 100)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.9630, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_fit_logistic_separates_a_separable_problem() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 3))
    y = (x[:, 1] > 0).astype(float)
    w = fit_logistic(x, y, l2=1e-3)
    assert np.argmax(np.abs(w[:-1])) == 1 and w[1] > 0
    assert (((x @ w[:-1] + w[-1]) > 0) == (y > 0)).mean() > 0.97


def test_same_distribution_is_indistinguishable() -> None:
    rng = np.random.default_rng(1)
    xa, ga = _episodes(rng, 10, 20, 6)
    xb, gb = _episodes(rng, 10, 20, 6)
    res = c2st(xa, xb, ga, gb, seed=0)
    lo, hi = res["ci95"]
    assert lo <= 0.5 <= hi
    assert abs(res["accuracy"] - 0.5) < 0.1
    assert res["p_value"] > 0.05
    assert res["split"] == {"a": "episodes", "b": "episodes"} and res["n_test"] == 400


def test_mean_shift_is_found_and_named() -> None:
    rng = np.random.default_rng(2)
    shift = np.zeros(6)
    shift[3] = 3.0  # Bayes accuracy 0.93
    xa, ga = _episodes(rng, 8, 20, 6)
    xb, gb = _episodes(rng, 8, 20, 6, shift=shift)
    res = c2st(xa, xb, ga, gb, seed=0, permutations=10)
    assert res["accuracy"] > 0.8 and res["ci95"][0] > 0.6
    assert res["p_value"] <= 1 / 11 + 1e-9  # the best a 10-permutation test can say
    assert res["top_features"][0] == 3


def test_spread_only_change_is_detected() -> None:
    # Same mean, three times the spread: only the squared features can see this.
    rng = np.random.default_rng(3)
    xa, ga = _episodes(rng, 8, 25, 4)
    xb, gb = _episodes(rng, 8, 25, 4, scale=3.0)
    res = c2st(xa, xb, ga, gb, seed=0, permutations=5)
    assert res["accuracy"] > 0.75


def test_episode_split_does_not_reward_memorising_episodes() -> None:
    # Each episode sits at its own spot (large offset, tiny noise); both sides draw the spots from one
    # distribution. A frame-level split would recognise the spots; the episode split must not.
    rng = np.random.default_rng(4)
    xa, ga = _episodes(rng, 10, 20, 3, offset_sd=3.0, scale=0.05)
    xb, gb = _episodes(rng, 10, 20, 3, offset_sd=3.0, scale=0.05)
    res = c2st(xa, xb, ga, gb, seed=0)
    assert res["ci95"][0] <= 0.5 <= res["ci95"][1]
    # The frame-level interval alone would be far too confident about these 400 correlated samples.
    assert res["ci95"][1] - res["ci95"][0] > res["ci95_frames"][1] - res["ci95_frames"][0]


def test_few_episodes_fall_back_to_time_blocks() -> None:
    rng = np.random.default_rng(5)
    xa, xb = rng.normal(size=(60, 3)), rng.normal(size=(60, 3)) + 3.0
    res = c2st(xa, xb, np.zeros(60, int), np.zeros(60, int), seed=0, permutations=3)
    assert res["split"] == {"a": "time blocks", "b": "time blocks"}
    assert res["accuracy"] > 0.9


def test_wide_inputs_name_the_shifted_column() -> None:
    rng = np.random.default_rng(6)
    shift = np.zeros(80)
    shift[17] = 3.0
    xa, ga = _episodes(rng, 6, 20, 80)
    xb, gb = _episodes(rng, 6, 20, 80, shift=shift)
    res = c2st(xa, xb, ga, gb, seed=0, permutations=3)
    assert res["n_features"] == 80
    assert res["accuracy"] > 0.7  # 160 weights from ~190 samples: regularised, so below Bayes (0.93)
    assert res["top_features"][0] == 17


def test_unbalanced_sides_are_balanced_and_too_few_refused() -> None:
    rng = np.random.default_rng(7)
    res = c2st(rng.normal(size=(300, 2)), rng.normal(size=(60, 2)), seed=0, permutations=2)
    assert res["n_per_side"] == 60 and res["n_test"] == 120
    assert c2st(rng.normal(size=(5, 2)), rng.normal(size=(50, 2)))["accuracy"] is None
    with pytest.raises(ValueError):
        c2st(rng.normal(size=(20, 2)), rng.normal(size=(20, 3)))


def test_deterministic_for_a_seed() -> None:
    rng = np.random.default_rng(8)
    xa, ga = _episodes(rng, 6, 10, 3)
    xb, gb = _episodes(rng, 6, 10, 3, shift=np.array([0.5, 0, 0]))
    assert c2st(xa, xb, ga, gb, seed=3, permutations=4) == c2st(xa, xb, ga, gb, seed=3, permutations=4)
