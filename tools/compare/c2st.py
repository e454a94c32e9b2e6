"""Classifier two-sample test (C2ST): can a small classifier tell A's samples from B's on held-out data?

Held-out accuracy near 0.5 means the two sets are indistinguishable *to this classifier*; near 1
means a trivial cue separates them (Lopez-Paz & Oquab, "Revisiting classifier two-sample tests").

Choices, and why:

* **Classifier**: L2-regularised logistic regression on standardised features *and their squares*
  (so a change in spread, not only in mean, is detectable), fitted by Newton's method. Convex, so
  deterministic and free of training-schedule knobs; cheap on two CPU cores; no scikit-learn needed.
* **Held-out split by episode**: frames of one episode are near-duplicates, so a random frame split
  would let the classifier recognise an *episode* it saw in training and score above 0.5 even for
  two samples of the same distribution. Folds are therefore whole episodes (or, when a side has
  fewer than three episodes, contiguous time blocks), and every sample is predicted once by the
  model that did not see its fold (cross-fitting: all samples count towards the test).
* **Balanced classes**: the larger side is subsampled to the smaller one's size, so chance is 0.5.
* **Interval and p-value from a permutation null**: the accuracy's uncertainty is dominated by
  *which episodes* each dataset happens to hold and by training on them, not by the number of
  frames, so a binomial interval over frames is far too narrow (with 10 episodes a side it covered
  0.5 in only 75 % of same-distribution pairs). Instead the episodes (the same units the folds
  use) are randomly relabelled between A and B ``permutations`` times and the whole cross-fitting
  is rerun: the spread ``sd_null`` of those accuracies is the estimator's spread when the sides do
  not differ. ``ci95 = accuracy +- 1.96 sd_null``, widened to at least the frame-level Wilson
  interval (which dominates near 0 and 1), and ``p_value`` is the permutation p-value (its
  resolution is ``1 / (permutations + 1)``).
* **Bias correction**: holding an episode out moves its own class's training mean away from it,
  so cross-validated accuracy sits *below* 0.5 when the sides agree but their episodes differ
  from one another (0.35-0.45 with 6-10 trajectory-like episodes a side). The permutation null
  measures this; ``accuracy`` is the held-out accuracy shifted by ``0.5 - null_mean`` (clipped to
  [0, 1]) so that 0.5 keeps meaning "indistinguishable"; ``accuracy_raw`` is the uncorrected one.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
from scipy.stats import binomtest

MIN_PER_SIDE = 8
"""Fewer samples per side than this and no test is run (the interval would be meaningless)."""
Z95 = 1.959963984540054


def wilson_interval(successes: float, n: float, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (95 % by default) for a binomial proportion."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _expand(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    z = (x - mean) / std
    z = np.clip(z, -8, 8)  # a few wild frames must not dominate the squares
    return np.concatenate([z, z * z - 1.0], axis=1)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads (restored afterwards).

    Our matrices and frames are small: on a loaded two-core machine extra threads only contend
    (measured: multi-threaded BLAS made a 480x220 logistic fit 10x slower, LeRobot's per-frame
    depth dequantisation 5x slower).
    """
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float, max_iter: int = 50) -> np.ndarray:
    """Weights ``w`` (last entry = bias) minimising mean log-loss + ``l2 * |w[:-1]|^2``.

    Damped Newton (the problem is small and strictly convex: a handful of iterations reach the
    optimum, deterministically). Runs in torch with one thread, see ``torch_threads``.
    """
    import torch

    with torch_threads(1):
        xb = torch.from_numpy(np.concatenate([x, np.ones((x.shape[0], 1))], axis=1))
        yt = torch.from_numpy(np.asarray(y, dtype=np.float64))
        n, d = xb.shape
        reg = torch.full((d,), 2.0 * l2, dtype=torch.float64)
        reg[-1] = 0.0  # the bias is not shrunk

        def loss(w: torch.Tensor) -> torch.Tensor:
            margin = (2.0 * yt - 1.0) * (xb @ w)
            return torch.nn.functional.softplus(-margin).mean() + l2 * (w[:-1] @ w[:-1])

        w = torch.zeros(d, dtype=torch.float64)
        f = loss(w)
        for _ in range(max_iter):
            p = torch.sigmoid(xb @ w)
            grad = xb.T @ (p - yt) / n + reg * w
            hess = (xb.T * (p * (1.0 - p))) @ xb / n + torch.diag(reg) + 1e-10 * torch.eye(d, dtype=torch.float64)
            step = torch.linalg.solve(hess, grad)
            decrease = float(grad @ step)
            t = 1.0
            while True:  # backtracking: full Newton steps can overshoot when classes separate
                w_new = w - t * step
                f_new = loss(w_new)
                if float(f_new) <= float(f) - 1e-4 * t * decrease or t < 1e-6:
                    break
                t *= 0.5
            converged = float(f) - float(f_new) < 1e-10
            w, f = w_new, f_new
            if converged:
                break
        return w.numpy()


def _units(groups: np.ndarray, n_blocks: int) -> tuple[np.ndarray, str]:
    """Exchangeable units of one side: its episodes, or contiguous time blocks when it has fewer than 3."""
    uniq = np.unique(groups)
    if uniq.size >= 3:
        return np.searchsorted(uniq, groups), "episodes"
    # Samples arrive in row order (episode, then time): contiguous blocks are chunks of time.
    order = np.lexsort((np.arange(groups.size), groups))
    unit = np.empty(groups.size, dtype=int)
    for i, block in enumerate(np.array_split(order, n_blocks)):
        unit[block] = i
    return unit, "time blocks"


def _folds(unit: np.ndarray, y: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Fold per sample: each side's units dealt round-robin (after a shuffle) over ``k`` folds."""
    fold = np.empty(unit.size, dtype=int)
    for side in (0, 1):
        mask = y == side
        uniq = rng.permutation(np.unique(unit[mask]))
        fold_of = {u: i % k for i, u in enumerate(uniq)}
        fold[mask] = [fold_of[u] for u in unit[mask]]
    return fold


def _cross_fit(x: np.ndarray, y: np.ndarray, fold: np.ndarray, k: int, l2: float) -> tuple[np.ndarray, np.ndarray]:
    """Held-out prediction (0/1, -1 = not predicted) of every sample, and the mean |weight| per column."""
    pred = np.full(y.size, -1.0)
    weights = []
    for i in range(k):
        train, test = fold != i, fold == i
        if not test.any() or np.unique(y[train]).size < 2:
            continue
        mean = x[train].mean(axis=0)
        std = x[train].std(axis=0)
        std = np.where(std > 1e-9, std, 1.0)
        w = fit_logistic(_expand(x[train], mean, std), y[train], l2)
        weights.append(np.abs(w[:-1]))
        # einsum, not @: NumPy's threaded BLAS contends on a loaded machine (see torch_threads).
        score = np.einsum("ij,j->i", _expand(x[test], mean, std), w[:-1]) + w[-1]
        pred[test] = (score > 0).astype(float)
    return pred, (np.mean(weights, axis=0) if weights else np.zeros(2 * x.shape[1]))


def c2st(xa: np.ndarray, xb: np.ndarray, groups_a: np.ndarray | None = None, groups_b: np.ndarray | None = None,
         *, folds: int = 5, l2: float = 0.05, permutations: int = 20, seed: int = 0) -> dict[str, Any]:
    """Cross-fitted C2ST between sample sets ``xa`` (n_a, d) and ``xb`` (n_b, d).

    ``groups_*`` (episode per sample) keep correlated samples on one side of every split and are
    the units relabelled by the permutation null. Returns ``accuracy`` (bias-corrected), ``ci95``,
    ``p_value``, ``accuracy_raw``, ``sd_null``, ``null_mean``, the naive ``ci95_frames``, the sizes
    used and ``top_features`` (input columns with
    the largest weights: a hint at *what* differs).
    """
    xa, xb = np.asarray(xa, dtype=np.float64), np.asarray(xb, dtype=np.float64)
    if xa.ndim != 2 or xb.ndim != 2 or xa.shape[1] != xb.shape[1]:
        raise ValueError(f"feature shapes differ: {xa.shape} vs {xb.shape}")
    rng = np.random.default_rng(seed)
    ga = np.zeros(len(xa), dtype=int) if groups_a is None else np.asarray(groups_a)
    gb = np.zeros(len(xb), dtype=int) if groups_b is None else np.asarray(groups_b)
    n = min(len(xa), len(xb))
    if n < MIN_PER_SIDE:
        return {"accuracy": None, "reason": f"only {n} samples on the smaller side (need {MIN_PER_SIDE})"}
    # Balance by keeping an evenly spread subset of the larger side (keeps every episode represented).
    ia = np.unique(np.linspace(0, len(xa) - 1, n).round().astype(int))
    ib = np.unique(np.linspace(0, len(xb) - 1, n).round().astype(int))
    xa, xb, ga, gb = np.nan_to_num(xa[ia]), np.nan_to_num(xb[ib]), ga[ia], gb[ib]
    d = xa.shape[1]
    x = np.concatenate([xa, xb])
    k = max(2, min(folds, n // 4))
    ua, split_a = _units(ga, n_blocks=max(2 * k, 10))
    ub, split_b = _units(gb, n_blocks=max(2 * k, 10))
    k = max(2, min(k, np.unique(ua).size, np.unique(ub).size))
    y = np.concatenate([np.zeros(len(xa)), np.ones(len(xb))])
    unit = np.concatenate([ua, ub + ua.max() + 1])  # unit ids unique across both sides

    pred, importance = _cross_fit(x, y, _folds(unit, y, k, rng), k, l2)
    tested = pred >= 0
    n_test = int(tested.sum())
    if n_test == 0:
        return {"accuracy": None, "reason": "no fold could be trained"}
    correct = int((pred[tested] == y[tested]).sum())
    acc = correct / n_test

    # Permutation null: relabel whole units, keeping each side's number of units.
    units = np.unique(unit)
    n_units_a = np.unique(ua).size
    null = []
    for _ in range(permutations):
        side_a = set(rng.permutation(units)[:n_units_a].tolist())
        yp = np.array([0.0 if u in side_a else 1.0 for u in unit])
        pp, _ = _cross_fit(x, yp, _folds(unit, yp, k, rng), k, l2)
        ok = pp >= 0
        if ok.any():
            null.append(float((pp[ok] == yp[ok]).mean()))
    null_arr = np.asarray(null)
    lo_f, hi_f = wilson_interval(correct, n_test)
    if null_arr.size >= 2:
        sd_null = float(null_arr.std(ddof=1))
        null_mean = float(null_arr.mean())
        # Leave-episodes-out CV is biased below 0.5 when episodes differ from one another (holding
        # an episode out moves its own class's training mean away from it); the permutation null
        # measures that bias, so shift it out: the corrected accuracy is ~0.5 when the sides agree.
        est = float(np.clip(acc + (0.5 - null_mean), 0.0, 1.0))
        lo_w, hi_w = wilson_interval(est * n_test, n_test)
        lo, hi = min(lo_w, est - Z95 * sd_null), max(hi_w, est + Z95 * sd_null)
        p_value = float((1 + (null_arr >= acc).sum()) / (null_arr.size + 1))
    else:  # no permutations asked for: the raw accuracy and the (optimistic) frame-level interval
        sd_null, null_mean, est, (lo, hi) = None, None, acc, (lo_f, hi_f)
        p_value = float(binomtest(correct, n_test, 0.5, alternative="greater").pvalue)
    per_feature = importance[:d] + importance[d:]  # linear + spread weight of each input column
    return {
        "accuracy": est,
        "ci95": [max(0.0, lo), min(1.0, hi)],
        "accuracy_raw": acc,
        "ci95_frames": [lo_f, hi_f],
        "p_value": p_value,
        "sd_null": sd_null,
        "null_mean": null_mean,
        "permutations": int(null_arr.size),
        "n_test": n_test,
        "n_per_side": int(n),
        "n_features": int(d),
        "folds": int(k),
        "split": {"a": split_a, "b": split_b},
        "top_features": [int(i) for i in np.argsort(-per_feature)[:5]],
    }
