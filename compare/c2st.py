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
  fewer episodes than folds, contiguous time blocks), and every sample is predicted once by the
  model that did not see its fold (cross-fitting: all samples count towards the test).
* **Balanced classes**: the larger side is subsampled to the smaller one's size, so chance is
  exactly 0.5.
* **Interval**: Wilson score interval on the held-out accuracy, computed with the *effective*
  sample size ``n / deff``. Frames of one episode are not independent trials (a classifier that
  gets one frame of an episode wrong tends to get its neighbours wrong too), so the design effect
  ``deff = 1 + (m - 1) * ICC`` (Kish; ``m`` frames per episode, ``ICC`` the intra-episode
  correlation of correctness, one-way ANOVA estimate) widens the interval to what the number of
  episodes supports. The naive frame-level Wilson interval is reported too (``ci95_frames``).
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


def wilson_interval(successes: float, n: float, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (95 % by default) for a binomial proportion."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def design_effect(correct: np.ndarray, clusters: np.ndarray) -> tuple[float, float]:
    """``(deff, icc)`` of 0/1 outcomes grouped in clusters (one-way ANOVA ICC, clipped to [0, 1])."""
    uniq, inv, sizes = np.unique(clusters, return_inverse=True, return_counts=True)
    n, k = correct.size, uniq.size
    if k < 2 or n <= k:
        return (float(n) if k == 1 else 1.0), (1.0 if k == 1 else 0.0)
    means = np.bincount(inv, weights=correct) / sizes
    grand = correct.mean()
    msb = float((sizes * (means - grand) ** 2).sum() / (k - 1))
    msw = float(((correct - means[inv]) ** 2).sum() / (n - k))
    m0 = (n - (sizes**2).sum() / n) / (k - 1)
    denom = msb + (m0 - 1) * msw
    icc = float(np.clip((msb - msw) / denom, 0.0, 1.0)) if denom > 0 else 0.0
    return 1.0 + (m0 - 1) * icc, icc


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


def _folds(groups: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Fold id per sample: whole groups (episodes) per fold, or contiguous blocks when groups are too few."""
    uniq = np.unique(groups)
    if uniq.size >= k:
        perm = rng.permutation(uniq)
        fold_of = {g: i % k for i, g in enumerate(perm)}
        return np.array([fold_of[g] for g in groups], dtype=int)
    # Samples arrive in row order (episode, then time): contiguous blocks are time chunks.
    order = np.lexsort((np.arange(groups.size), groups))
    fold = np.empty(groups.size, dtype=int)
    for i, block in enumerate(np.array_split(order, k)):
        fold[block] = i
    return fold


def c2st(xa: np.ndarray, xb: np.ndarray, groups_a: np.ndarray | None = None, groups_b: np.ndarray | None = None,
         *, folds: int = 5, l2: float = 0.05, seed: int = 0) -> dict[str, Any]:
    """Cross-fitted C2ST between sample sets ``xa`` (n_a, d) and ``xb`` (n_b, d).

    ``groups_*`` (episode per sample) keep correlated samples on one side of every split. Returns
    ``accuracy``, ``ci95``, ``p_value`` (binomial, H0: accuracy = 0.5), the sizes used, and
    ``top_features`` (indices whose linear weight is largest: a hint at *what* differs).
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
    xa, xb, ga, gb = xa[ia], xb[ib], ga[ia], gb[ib]
    xa, xb = np.nan_to_num(xa), np.nan_to_num(xb)
    # Whole episodes per fold when each side has at least 3 (then k <= episodes), else time blocks.
    n_groups = min(np.unique(ga).size, np.unique(gb).size)
    k = max(2, min(folds, n // 4, n_groups if n_groups >= 3 else folds))
    fa, fb = _folds(ga, k, rng), _folds(gb, k, rng)
    x = np.concatenate([xa, xb])
    y = np.concatenate([np.zeros(len(xa)), np.ones(len(xb))])
    fold = np.concatenate([fa, fb])
    pred = np.full(len(y), -1.0)
    weights = []
    for i in range(k):
        train, test = fold != i, fold == i
        if not test.any() or len(np.unique(y[train])) < 2:
            continue
        mean = x[train].mean(axis=0)
        std = x[train].std(axis=0)
        std = np.where(std > 1e-9, std, 1.0)
        w = fit_logistic(_expand(x[train], mean, std), y[train], l2)
        weights.append(w[:-1])
        score = np.concatenate([_expand(x[test], mean, std), np.ones((int(test.sum()), 1))], axis=1) @ w
        pred[test] = (score > 0).astype(float)
    tested = pred >= 0
    n_test = int(tested.sum())
    correct = int((pred[tested] == y[tested]).sum())
    acc = correct / n_test if n_test else None
    hits = (pred[tested] == y[tested]).astype(float)
    clusters = np.concatenate([np.char.add("a", ga.astype(str)), np.char.add("b", gb.astype(str))])[tested]
    deff, icc = design_effect(hits, clusters)
    n_eff = max(n_test / max(deff, 1.0), 1.0)
    lo, hi = wilson_interval(correct * n_eff / n_test, n_eff) if n_test else (0.0, 1.0)
    lo_f, hi_f = wilson_interval(correct, n_test)
    d = xa.shape[1]
    importance = np.abs(np.mean(weights, axis=0)) if weights else np.zeros(2 * d)
    per_feature = importance[:d] + importance[d:]  # linear + spread weight of each input feature
    return {
        "accuracy": acc,
        "ci95": [lo, hi],
        "ci95_frames": [lo_f, hi_f],
        "n_effective": float(n_eff),
        "icc": icc,
        # One-sided (only "better than chance" means a gap), on the effective number of trials.
        "p_value": float(binomtest(int(round(correct * n_eff / n_test)), int(round(n_eff)), 0.5,
                                   alternative="greater").pvalue) if n_test else None,
        "n_test": n_test,
        "n_per_side": int(n),
        "n_features": int(d),
        "folds": int(k),
        "split": {side: "episodes" if np.unique(g).size >= k else "time blocks" for side, g in (("a", ga), ("b", gb))},
        "top_features": [int(i) for i in np.argsort(-per_feature)[:5]],
    }
