"""Kinematic statistics from state/action columns: TCP workspace, smoothness, gripper events, consistency.

Our own state layout is, per arm, ``<arm>_tcp_{x,y,z}_m``, ``<arm>_rot6d_{0..5}``,
``<arm>_gripper_width_m`` (``schemas.features``). Other datasets name things differently, so the
layout is detected from names in tiers and every statistic that needs a piece of it (TCP
position, gripper) is skipped with a note when that piece cannot be found.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tools.compare.distances import summary_quantiles
from tools.compare.loading import LoadedDataset

_OURS_RE = re.compile(r"^(?P<arm>.+?)_tcp_(?P<ax>[xyz])_m$")
_GENERIC_RE = re.compile(r"^(?P<prefix>.*?)[._]?(?P<ax>[xyz])(?:_(?:m|mm|cm))?$", re.IGNORECASE)
_POSITION_WORDS = ("tcp", "ee", "eef", "end_effector", "endeffector", "pos", "position", "cartesian", "xyz")

HYSTERESIS = (0.35, 0.65)
"""A gripper counts as closed below 35 % and open above 65 % of the shared width range (no chatter)."""


@dataclass
class ArmLayout:
    """Where one arm's pieces sit in a state vector (indices) and how they were found."""

    arm: str
    pos: list[int] | None = None  # x, y, z indices
    rot6d: list[int] = field(default_factory=list)
    gripper: int | None = None
    how: str = ""  # "airexo names" / "generic xyz names" / "none"
    unit: str = "m"


def detect_layout(names: list[str]) -> list[ArmLayout]:
    """Arms found in a state's per-dimension names (empty when nothing resembles a position)."""
    arms: dict[str, dict[str, int]] = {}
    for i, name in enumerate(names):
        m = _OURS_RE.match(name)
        if m:
            arms.setdefault(m.group("arm"), {})[m.group("ax")] = i
    layouts = []
    for arm, axes in arms.items():
        if set(axes) == {"x", "y", "z"}:
            rot = [names.index(f"{arm}_rot6d_{k}") for k in range(6) if f"{arm}_rot6d_{k}" in names]
            grip = next((i for i, n in enumerate(names) if n.startswith(f"{arm}_") and "gripper" in n.lower()), None)
            layouts.append(ArmLayout(arm=arm, pos=[axes["x"], axes["y"], axes["z"]], rot6d=rot, gripper=grip,
                                     how="airexo names"))
    if layouts:
        return layouts
    # Generic tier: "<prefix>x/y/z" where the prefix says "position" (or is empty: names "x", "y", "z").
    groups: dict[str, dict[str, int]] = {}
    for i, name in enumerate(names):
        m = _GENERIC_RE.match(name)
        if not m:
            continue
        prefix = m.group("prefix")
        if prefix and not any(w in prefix.lower() for w in _POSITION_WORDS):
            continue
        groups.setdefault(prefix, {}).setdefault(m.group("ax").lower(), i)
    for prefix, axes in groups.items():
        if set(axes) == {"x", "y", "z"}:
            unit = "mm" if names[axes["x"]].lower().endswith("_mm") else ("m" if names[axes["x"]].endswith("_m")
                                                                             else "?")
            layouts.append(ArmLayout(arm=prefix.strip("._") or "arm", pos=[axes["x"], axes["y"], axes["z"]],
                                     how="generic xyz names", unit=unit))
    grips = [i for i, n in enumerate(names) if "gripper" in n.lower()]
    if len(layouts) == 1 and len(grips) == 1:
        layouts[0].gripper = grips[0]
    elif not layouts and len(grips) == 1:
        layouts.append(ArmLayout(arm="arm", gripper=grips[0], how="gripper name only"))
    return layouts


def pair_arms(la: list[ArmLayout], lb: list[ArmLayout]) -> list[tuple[ArmLayout, ArmLayout]]:
    """Arms to compare: same name, or the only arm of each side when the names differ."""
    by_name = {x.arm: x for x in lb}
    pairs = [(x, by_name[x.arm]) for x in la if x.arm in by_name]
    if not pairs and len(la) == 1 and len(lb) == 1:
        pairs = [(la[0], lb[0])]
    return pairs




def derivatives(d: LoadedDataset, cols: np.ndarray) -> dict[str, np.ndarray]:
    """Speed, acceleration and jerk magnitudes of ``cols`` (N, k), per episode, in units/s^n."""
    dt = 1.0 / d.fps
    out: dict[str, list[np.ndarray]] = {"speed": [], "accel": [], "jerk": []}
    for _, rows in d.episode_slices():
        p = cols[rows]
        for order, key in enumerate(("speed", "accel", "jerk"), start=1):
            if p.shape[0] > order:
                out[key].append(np.linalg.norm(np.diff(p, n=order, axis=0), axis=1) / dt**order)
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


def ldlj(d: LoadedDataset, pos: np.ndarray) -> np.ndarray:
    """Log dimensionless jerk per episode (higher = smoother; duration and amplitude independent).

    ``-ln(T^3 / v_peak^2 * integral |jerk|^2 dt)`` (Balasubramanian et al.): a scalar per episode
    that compares jittery encoder-derived trajectories with smooth robot ones fairly.
    """
    dt = 1.0 / d.fps
    values = []
    for _, rows in d.episode_slices():
        p = pos[rows]
        if p.shape[0] < 5:
            continue
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
        j = np.diff(p, n=3, axis=0) / dt**3
        v_peak = float(v.max())
        if v_peak <= 1e-9:
            continue
        duration = (p.shape[0] - 1) * dt
        integral = float((j**2).sum() * dt)
        if integral <= 0:
            continue
        values.append(-np.log(duration**3 / v_peak**2 * integral))
    return np.asarray(values, dtype=float)


def gripper_events(d: LoadedDataset, width: np.ndarray, lo: float, hi: float) -> dict[str, Any]:
    """Open/close events per episode with hysteresis on the width normalised to the shared ``[lo, hi]``."""
    span = max(hi - lo, 1e-9)
    closes, opens = [], []
    for _, rows in d.episode_slices():
        g = (width[rows] - lo) / span
        state: bool | None = None  # True = open
        n_close = n_open = 0
        for value in g:
            if value > HYSTERESIS[1]:
                if state is False:
                    n_open += 1
                state = True
            elif value < HYSTERESIS[0]:
                if state is True:
                    n_close += 1
                state = False
        closes.append(n_close)
        opens.append(n_open)
    minutes = d.n_rows / d.fps / 60.0 if d.fps > 0 else 0.0
    total = int(sum(closes) + sum(opens))
    return {
        "close_per_episode": closes,
        "open_per_episode": opens,
        "closes": int(sum(closes)),
        "opens": int(sum(opens)),
        "events_per_minute": float(total / minutes) if minutes > 0 else None,
        "width": summary_quantiles(width),
    }


def action_consistency(d: LoadedDataset, state_key: str, action_key: str) -> dict[str, Any] | None:
    """How well ``action[t]`` matches ``state[t+1]`` (our writer's convention), against ``state[t]`` as reference.

    Per dimension: mean |action[t] - state[t+1]| and mean |action[t] - state[t]|. A ratio well below 1
    means actions are next-state targets; near or above 1 means they are something else (deltas,
    joint targets, commands with latency).
    """
    if state_key not in d.lowdim or action_key not in d.lowdim:
        return None
    s, a = d.lowdim[state_key], d.lowdim[action_key]
    if s.shape[1] != a.shape[1]:
        return {"comparable": False, "reason": f"{action_key} has {a.shape[1]} dims, {state_key} {s.shape[1]}"}
    nxt, cur = [], []
    for _, rows in d.episode_slices():
        si, ai = s[rows], a[rows]
        if si.shape[0] < 2:
            continue
        nxt.append(np.abs(ai[:-1] - si[1:]))
        cur.append(np.abs(ai[:-1] - si[:-1]))
    if not nxt:
        return {"comparable": False, "reason": "no episode with two frames"}
    e_next = np.concatenate(nxt).mean(axis=0)
    e_cur = np.concatenate(cur).mean(axis=0)
    ratio = e_next / np.maximum(e_cur, 1e-12)
    return {
        "comparable": True,
        "names": d.names(state_key),
        "mae_next": e_next.tolist(),
        "mae_current": e_cur.tolist(),
        "ratio_median": float(np.median(ratio)),
        "looks_like_next_state": bool(np.median(ratio) < 0.5),
    }


def kinematic_stats(a: LoadedDataset, b: LoadedDataset, state_key: str, action_key: str) -> dict[str, Any]:
    """Workspace, smoothness, gripper and consistency statistics for both sides (paired arms only)."""
    out: dict[str, Any] = {"state_key": state_key, "arms": [], "notes": []}
    if state_key not in a.lowdim or state_key not in b.lowdim:
        out["notes"].append(f"{state_key} missing on one side: no kinematic statistics")
        return out
    la, lb = detect_layout(a.names(state_key)), detect_layout(b.names(state_key))
    out["layout"] = {"a": [vars(x) for x in la], "b": [vars(x) for x in lb]}
    pairs = pair_arms(la, lb)
    if not pairs:
        out["notes"].append("no TCP position or gripper found in the state names of both sides "
                            "(expected e.g. left_tcp_x_m): workspace, smoothness and gripper skipped")
    sa, sb = a.lowdim[state_key], b.lowdim[state_key]
    for arm_a, arm_b in pairs:
        entry: dict[str, Any] = {"arm_a": arm_a.arm, "arm_b": arm_b.arm}
        if arm_a.pos is not None and arm_b.pos is not None:
            pa, pb = sa[:, arm_a.pos], sb[:, arm_b.pos]
            entry["workspace"] = {
                "a": {"min": pa.min(0).tolist(), "max": pa.max(0).tolist(), "mean": pa.mean(0).tolist()},
                "b": {"min": pb.min(0).tolist(), "max": pb.max(0).tolist(), "mean": pb.mean(0).tolist()},
                "unit": arm_a.unit,
            }
            da, db = derivatives(a, pa), derivatives(b, pb)
            entry["smoothness"] = {k: {"a": summary_quantiles(da[k]), "b": summary_quantiles(db[k])} for k in da}
            entry["ldlj"] = {"a": summary_quantiles(ldlj(a, pa)), "b": summary_quantiles(ldlj(b, pb))}
            entry["_series"] = {"pos_a": pa, "pos_b": pb, "deriv_a": da, "deriv_b": db}
        if arm_a.gripper is not None and arm_b.gripper is not None:
            ga, gb = sa[:, arm_a.gripper], sb[:, arm_b.gripper]
            both = np.concatenate([ga, gb])
            lo, hi = (float(v) for v in np.quantile(both, [0.02, 0.98]))
            entry["gripper"] = {"range": [lo, hi], "a": gripper_events(a, ga, lo, hi),
                                "b": gripper_events(b, gb, lo, hi)}
            entry.setdefault("_series", {}).update({"grip_a": ga, "grip_b": gb})
        out["arms"].append(entry)
    out["action_consistency"] = {"a": action_consistency(a, state_key, action_key),
                                 "b": action_consistency(b, state_key, action_key)}
    return out
