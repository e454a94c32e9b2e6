"""Per-dimension distribution distances (Wasserstein-1) between the two sides' low-dimensional features."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import ks_2samp, wasserstein_distance

from tools.compare.loading import LoadedDataset, evenly_spaced

MAX_VALUES = 200_000
"""Values per side per dimension used for a distance (an even subsample beyond this; W1 is a sort)."""


def dimension_distance(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """W1 in the feature's unit, W1 over the pooled std (unit free, comparable across dims), KS, moments."""
    x = x[np.isfinite(x)]
    y = y[np.isfinite(y)]
    if x.size == 0 or y.size == 0:
        return {"w1": float("nan"), "w1_norm": float("nan")}
    x = x[evenly_spaced(x.size, MAX_VALUES)]
    y = y[evenly_spaced(y.size, MAX_VALUES)]
    w1 = float(wasserstein_distance(x, y))
    pooled = float(np.concatenate([x, y]).std())
    # A dimension constant on both sides but at different values is maximally different, not 0/0.
    w1_norm = w1 / pooled if pooled > 1e-12 else (0.0 if w1 < 1e-12 else float("inf"))
    return {
        "w1": w1,
        "w1_norm": w1_norm,
        "ks": float(ks_2samp(x, y).statistic),
        "mean_a": float(x.mean()),
        "mean_b": float(y.mean()),
        "std_a": float(x.std()),
        "std_b": float(y.std()),
    }


def summary_quantiles(x: np.ndarray) -> dict[str, float]:
    """5/25/50/75/95 % quantiles and the mean of the finite values ({} when there are none)."""
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    q = np.quantile(x, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {"p05": float(q[0]), "p25": float(q[1]), "median": float(q[2]), "p75": float(q[3]), "p95": float(q[4]),
            "mean": float(x.mean())}


def quantile_table(x: np.ndarray) -> dict[str, float]:
    """The quantiles shown next to each per-dimension histogram."""
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    q = np.quantile(x, [0.01, 0.25, 0.5, 0.75, 0.99])
    return {"p01": float(q[0]), "p25": float(q[1]), "median": float(q[2]), "p75": float(q[3]), "p99": float(q[4])}


def pair_dims(na: list[str], nb: list[str]) -> list[tuple[int, int, str]] | None:
    """``(index in A, index in B, name)`` of the dimensions to compare, or None if nothing pairs.

    By name when the sides share names (in A's order; a one-arm dataset against a two-arm one
    compares the shared arm), else by position when the widths agree (names joined with ``|``).
    """
    if len(set(na)) == len(na) and len(set(nb)) == len(nb):
        common = [n for n in na if n in set(nb)]
        if common:
            return [(na.index(n), nb.index(n), n) for n in common]
    if len(na) == len(nb):
        return [(i, i, na[i] if na[i] == nb[i] else f"{na[i]} | {nb[i]}") for i in range(len(na))]
    return None


def paired_columns(a: LoadedDataset, b: LoadedDataset, key: str) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """``key``'s columns on both sides, dimensions paired by ``pair_dims``, and their names; None if unpaired."""
    if key not in a.lowdim or key not in b.lowdim:
        return None
    pairs = pair_dims(a.names(key), b.names(key))
    if pairs is None:
        return None
    ia, ib, names = zip(*pairs, strict=True)
    return a.lowdim[key][:, list(ia)], b.lowdim[key][:, list(ib)], list(names)


def feature_distances(a: LoadedDataset, b: LoadedDataset) -> dict[str, Any]:
    """Distances for every low-dim feature both sides have, dimension by dimension.

    Dimensions are paired by ``pair_dims`` (shared names, else position). Returns
    ``{"features": {key: {dim_name: {...}}}, "ranking": [...], "skipped": {...}}`` with the ranking
    sorted by the unit-free ``w1_norm`` (most different first).
    """
    features: dict[str, Any] = {}
    ranking: list[dict[str, Any]] = []
    skipped: dict[str, str] = {}
    for key in a.lowdim:
        if key not in b.lowdim:
            continue
        xa, xb = a.lowdim[key], b.lowdim[key]
        pairs = pair_dims(a.names(key), b.names(key))
        if pairs is None:
            skipped[key] = f"{xa.shape[1]} dims vs {xb.shape[1]}, no names in common"
            continue
        per_dim = {}
        for ia, ib, name in pairs:
            dist = dimension_distance(xa[:, ia], xb[:, ib])
            dist["quantiles_a"] = quantile_table(xa[:, ia])
            dist["quantiles_b"] = quantile_table(xb[:, ib])
            per_dim[name] = dist
            ranking.append({"feature": key, "dim": name, "w1": dist["w1"], "w1_norm": dist["w1_norm"]})
        features[key] = per_dim
    ranking.sort(key=_rank_key)
    return {"features": features, "ranking": ranking, "skipped": skipped}


def _rank_key(row: dict[str, Any]) -> tuple[int, float]:
    """Most different first: infinite (constant, different values), then by ``w1_norm``, NaN (no data) last."""
    v = row["w1_norm"]
    if np.isnan(v):
        return 2, 0.0
    if np.isinf(v):
        return 0, 0.0
    return 1, -v
