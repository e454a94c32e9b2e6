"""The report's figures (matplotlib, object API only: no pyplot global state, no display needed).

Every figure overlays the two sides in the same two colours, A blue and B orange, with shared bins,
so a glance tells where they differ.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

COLOR_A = "#1f77b4"
COLOR_B = "#ff7f0e"
MAX_SCATTER = 4000
"""Points per side in workspace scatter plots (evenly subsampled: the shape matters, not the count)."""


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    return path


def _bins(x: np.ndarray, y: np.ndarray, n: int = 40, log: bool = False) -> np.ndarray:
    both = np.concatenate([x[np.isfinite(x)], y[np.isfinite(y)]])
    if log:
        both = both[both > 0]
    if both.size == 0:
        return np.linspace(0, 1, n + 1)
    lo, hi = np.quantile(both, [0.001, 0.999]) if both.size > 100 else (both.min(), both.max())
    if log:
        lo, hi = max(lo, 1e-9), max(hi, lo * 10)
        return np.geomspace(lo, hi, n + 1)
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    return np.linspace(lo, hi, n + 1)


def side_caption(side: str, label: str) -> str:
    """``A: label``, unless the label already names its side (``A: x``, ``x (A)``): never ``A: A: x``."""
    if label.startswith(f"{side}:") or label.endswith(f"({side})"):
        return label
    return f"{side}: {label}"


def _overlay_hist(ax: Any, x: np.ndarray, y: np.ndarray, labels: tuple[str, str], log: bool = False,
                  n: int = 40) -> None:
    bins = _bins(x, y, n=n, log=log)
    for data, color, label in ((x, COLOR_A, labels[0]), (y, COLOR_B, labels[1])):
        data = data[np.isfinite(data)]
        if data.size:
            # Bar height = fraction of samples (not density): on log bins a density would shrink wide bins.
            clipped = np.clip(data, bins[0], bins[-1])
            weights = np.full(data.size, 1.0 / data.size)
            ax.hist(clipped, bins=bins, weights=weights, histtype="stepfilled", alpha=0.35, color=color, label=label)
            ax.hist(clipped, bins=bins, weights=weights, histtype="step", color=color)
    if log:
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels overlap on short decades
    ax.tick_params(labelsize=7)


def c2st_figure(c2st: dict[str, dict[str, Any]], path: Path) -> Path:
    """Held-out accuracy per modality with its 95 % interval; 0.5 = indistinguishable."""
    names = [k for k in ("image", "depth", "state", "action") if c2st.get(k, {}).get("accuracy") is not None]
    fig = Figure(figsize=(6.5, 0.6 + 0.55 * max(len(names), 1)))
    ax = fig.add_subplot()
    for i, name in enumerate(names):
        res = c2st[name]
        acc, (lo, hi) = res["accuracy"], res["ci95"]
        if lo <= 0.5 <= hi:  # orange when only the interval's width keeps a high accuracy from a verdict
            color = "#2ca02c" if acc < 0.65 else "#ff9f1c"
        else:
            color = "#d62728" if acc > 0.8 else "#ff9f1c"
        ax.barh(i, acc - 0.5, left=0.5, color=color, alpha=0.8, height=0.6)
        ax.errorbar(acc, i, xerr=[[max(acc - lo, 0.0)], [max(hi - acc, 0.0)]], color="k", capsize=4, lw=1)
        ax.text(1.01, i, f"{acc:.2f} [{lo:.2f}, {hi:.2f}]", va="center", fontsize=8)
    ax.axvline(0.5, color="k", ls="--", lw=1)
    ax.set_yticks(range(len(names)), names)
    lowest = min((c2st[n]["ci95"][0] for n in names), default=0.5)
    ax.set_xlim(min(0.3, lowest - 0.05), 1.0)
    ax.set_xlabel("held-out accuracy telling A from B (0.5 = indistinguishable)")
    return _save(fig, path)


def episodes_figure(ep: dict[str, Any], labels: tuple[str, str], path: Path) -> Path:
    fig = Figure(figsize=(6.5, 2.6))
    ax = fig.add_subplot()
    la = np.asarray(ep["a"]["lengths"], float) / max(ep["a"]["fps"], 1e-9)
    lb = np.asarray(ep["b"]["lengths"], float) / max(ep["b"]["fps"], 1e-9)
    _overlay_hist(ax, la, lb, labels, n=min(30, max(5, (la.size + lb.size) // 2)))
    ax.set_xlabel("episode duration (s)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def dims_figure(xa: np.ndarray, xb: np.ndarray, names: list[str], labels: tuple[str, str], path: Path,
                max_dims: int = 40) -> Path:
    """A small histogram per dimension (A over B), titled with the dimension's name."""
    d = min(xa.shape[1], max_dims)
    cols = min(5, d)
    rows = math.ceil(d / cols)
    fig = Figure(figsize=(2.4 * cols, 1.7 * rows))
    for i in range(d):
        ax = fig.add_subplot(rows, cols, i + 1)
        _overlay_hist(ax, xa[:, i], xb[:, i], labels, n=30)
        ax.set_title(names[i], fontsize=8)
        ax.set_yticks([])
    fig.axes[0].legend(fontsize=6)
    fig.tight_layout()
    return _save(fig, path)


def workspace_figure(pa: np.ndarray, pb: np.ndarray, labels: tuple[str, str], unit: str, path: Path) -> Path:
    """TCP positions projected on the XY, XZ and YZ planes (camera frame for our datasets)."""
    fig = Figure(figsize=(10, 3.3))
    sa = pa[np.unique(np.linspace(0, len(pa) - 1, min(len(pa), MAX_SCATTER)).astype(int))]
    sb = pb[np.unique(np.linspace(0, len(pb) - 1, min(len(pb), MAX_SCATTER)).astype(int))]
    for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        ax = fig.add_subplot(1, 3, k + 1)
        ax.scatter(sa[:, i], sa[:, j], s=2, alpha=0.35, color=COLOR_A, label=labels[0], rasterized=True)
        ax.scatter(sb[:, i], sb[:, j], s=2, alpha=0.35, color=COLOR_B, label=labels[1], rasterized=True)
        ax.set_xlabel(f"{'xyz'[i]} ({unit})", fontsize=8)
        ax.set_ylabel(f"{'xyz'[j]} ({unit})", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
    fig.axes[0].legend(fontsize=7, markerscale=4)
    fig.tight_layout()
    return _save(fig, path)


def smoothness_figure(da: dict[str, np.ndarray], db: dict[str, np.ndarray], labels: tuple[str, str], unit: str,
                      path: Path) -> Path:
    fig = Figure(figsize=(10, 2.8))
    for k, (key, power) in enumerate((("speed", 1), ("accel", 2), ("jerk", 3))):
        ax = fig.add_subplot(1, 3, k + 1)
        _overlay_hist(ax, da[key], db[key], labels, log=True)
        ax.set_xlabel(f"{key} ({unit}/s{'' if power == 1 else f'^{power}'})", fontsize=8)
        ax.set_yticks([])
    fig.axes[0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def gripper_figure(ga: np.ndarray, gb: np.ndarray, events: dict[str, Any], labels: tuple[str, str],
                   path: Path) -> Path:
    fig = Figure(figsize=(10, 2.8))
    ax = fig.add_subplot(1, 2, 1)
    _overlay_hist(ax, ga, gb, labels)
    lo, hi = events["range"]
    for frac in (0.35, 0.65):
        ax.axvline(lo + frac * (hi - lo), color="k", ls=":", lw=1)
    ax.set_xlabel("gripper width (dotted: close/open thresholds)", fontsize=8)
    ax.legend(fontsize=7)
    ax = fig.add_subplot(1, 2, 2)
    ea = np.asarray(events["a"]["close_per_episode"], int) + np.asarray(events["a"]["open_per_episode"], int)
    eb = np.asarray(events["b"]["close_per_episode"], int) + np.asarray(events["b"]["open_per_episode"], int)
    top = int(max(ea.max(initial=0), eb.max(initial=0)))
    for k, (e, color, label) in enumerate(((ea, COLOR_A, labels[0]), (eb, COLOR_B, labels[1]))):
        if e.size:
            ax.bar(np.arange(top + 1) + (k - 0.5) * 0.4, np.bincount(e, minlength=top + 1) / e.size, 0.4,
                   color=color, label=label)
    ax.set_xticks(range(top + 1))
    ax.set_xlabel("gripper events (open + close) per episode", fontsize=8)
    ax.set_ylabel("fraction of episodes", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def consistency_figure(ca: dict[str, Any] | None, cb: dict[str, Any] | None, labels: tuple[str, str],
                       path: Path) -> Path | None:
    sides = [(c, col, lab) for c, col, lab in ((ca, COLOR_A, labels[0]), (cb, COLOR_B, labels[1]))
             if c and c.get("comparable")]
    if not sides:
        return None
    # Union of both sides' dimension names (the sides may have different arms), in first-seen order.
    names = list(dict.fromkeys(n for c, _, _ in sides for n in c["names"]))
    fig = Figure(figsize=(10, 2.8))
    ax = fig.add_subplot()
    width = 0.8 / len(sides)
    for k, (c, color, label) in enumerate(sides):
        x = np.array([names.index(n) for n in c["names"]]) + k * width
        ax.bar(x, np.maximum(c["mae_next"], 1e-9), width, color=color, label=f"{label}: |a[t]-s[t+1]|")
        ax.scatter(x, np.maximum(c["mae_current"], 1e-9), color="k", marker="_", s=60,
                   label="|a[t]-s[t]| (reference)" if k == 0 else None)
    x = np.arange(len(names))
    ax.set_yscale("log")
    ax.set_xticks(x + 0.4 - width / 2, names, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("mean abs error", fontsize=8)
    ax.legend(fontsize=7)
    return _save(fig, path)


def images_figure(sa: Any, sb: Any, labels: tuple[str, str], path: Path) -> Path:
    """Brightness, per-channel colour histograms (A solid, B dashed) and sharpness."""
    fig = Figure(figsize=(10, 2.8))
    ax = fig.add_subplot(1, 3, 1)
    _overlay_hist(ax, np.asarray(sa.brightness), np.asarray(sb.brightness), labels, n=30)
    ax.set_xlabel("mean brightness (0-255)", fontsize=8)
    ax.legend(fontsize=7)
    ax = fig.add_subplot(1, 3, 2)
    centres = np.arange(sa.color_hist.shape[1]) * 8 + 4
    for hist, ls, label in ((sa.color_hist, "-", labels[0]), (sb.color_hist, "--", labels[1])):
        h = hist / np.maximum(hist.sum(axis=1, keepdims=True), 1)
        for c, color in enumerate(("#d62728", "#2ca02c", "#1f77b4")):
            ax.plot(centres, h[c], ls=ls, color=color, lw=1.2, label=f"{label}" if c == 0 else None)
    ax.set_xlabel("pixel value per channel (R, G, B)", fontsize=8)
    ax.legend(fontsize=7)
    ax.tick_params(labelsize=7)
    ax = fig.add_subplot(1, 3, 3)
    _overlay_hist(ax, np.asarray(sa.sharpness), np.asarray(sb.sharpness), labels, log=True, n=30)
    ax.set_xlabel("sharpness: variance of Laplacian", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def depth_figure(sa: Any, sb: Any, labels: tuple[str, str], path: Path) -> Path:
    fig = Figure(figsize=(10, 2.8))
    ax = fig.add_subplot(1, 3, 1)
    _overlay_hist(ax, np.asarray(sa.valid_fraction), np.asarray(sb.valid_fraction), labels, n=25)
    ax.set_xlabel("valid-pixel fraction per frame", fontsize=8)
    ax.legend(fontsize=7)
    panels = (("hist_all", sa.hist_range_mm, "all valid pixels"), ("hist_box", sa.box_range_mm, "inside workspace box"))
    for k, (attr, hist_range, title) in enumerate(panels):
        edges = np.linspace(*hist_range, len(getattr(sa, attr)) + 1)
        centres = 0.5 * (edges[1:] + edges[:-1])
        ax = fig.add_subplot(1, 3, 2 + k)
        for acc, color, label in ((sa, COLOR_A, labels[0]), (sb, COLOR_B, labels[1])):
            h = getattr(acc, attr)
            if h.sum() > 0:
                ax.fill_between(centres, h / h.sum(), step="mid", alpha=0.35, color=color, label=label)
        ax.set_xlabel(f"depth (mm), {title}", fontsize=8)
        ax.set_yticks([])
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return _save(fig, path)


def distances_figure(ranking: list[dict[str, Any]], path: Path, top: int = 15) -> Path | None:
    rows = [r for r in ranking if r["w1_norm"] is not None and np.isfinite(r["w1_norm"])][:top]
    if not rows:
        return None
    fig = Figure(figsize=(6.5, 0.5 + 0.28 * len(rows)))
    ax = fig.add_subplot()
    y = np.arange(len(rows))[::-1]
    ax.barh(y, [r["w1_norm"] for r in rows], color="#9467bd")
    ax.set_yticks(y, [f"{r['feature'].split('.')[-1]}: {r['dim']}" for r in rows], fontsize=7)
    ax.set_xlabel("Wasserstein-1 / pooled std (unit free)", fontsize=8)
    return _save(fig, path)


def contact_sheet(thumbs_a: list[np.ndarray], thumbs_b: list[np.ndarray], labels: tuple[str, str],
                  path: Path) -> Path | None:
    """Rows of sampled frames: A's frames on the left, B's on the right, a white gutter between."""
    if not thumbs_a and not thumbs_b:
        return None

    def strip(thumbs: list[np.ndarray]) -> np.ndarray:
        if not thumbs:
            return np.zeros((40, 40, 3), np.uint8)
        h = thumbs[0].shape[0]
        w = max(t.shape[1] for t in thumbs)
        cells = [np.pad(t, ((0, h - t.shape[0]), (0, w - t.shape[1]), (0, 0))) for t in thumbs]
        cols = 3 if len(cells) > 3 else len(cells)
        rows = math.ceil(len(cells) / cols)
        cells += [np.full_like(cells[0], 255)] * (rows * cols - len(cells))
        grid = [np.concatenate(cells[r * cols:(r + 1) * cols], axis=1) for r in range(rows)]
        return np.concatenate(grid, axis=0)

    sa, sb = strip(thumbs_a), strip(thumbs_b)
    h = max(sa.shape[0], sb.shape[0])
    sa = np.pad(sa, ((0, h - sa.shape[0]), (0, 0), (0, 0)), constant_values=255)
    sb = np.pad(sb, ((0, h - sb.shape[0]), (0, 0), (0, 0)), constant_values=255)
    gutter = np.full((h, 12, 3), 255, np.uint8)
    body = np.concatenate([sa, gutter, sb], axis=1)
    header = np.full((22, body.shape[1], 3), 255, np.uint8)
    cv2.putText(header, side_caption("A", labels[0])[:60], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (31, 119, 180), 1,
                cv2.LINE_AA)
    cv2.putText(header, side_caption("B", labels[1])[:60], (sa.shape[1] + 16, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (255, 127, 14), 1, cv2.LINE_AA)
    sheet = np.concatenate([header, body], axis=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sheet[..., ::-1])
    return path
