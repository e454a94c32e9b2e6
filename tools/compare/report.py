"""The HTML report: one self-explaining page, figures as PNG files in ``figures/`` next to it.

Plain HTML + inline CSS (no JavaScript, no CDN): it opens offline, in any browser, and headless
Chromium renders it for the screenshot check.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

import numpy as np

from tools.compare import plots
from tools.compare.distances import paired_columns
from tools.compare.loading import LoadedDataset

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1100px;
     color:#222;line-height:1.4;padding:0 16px}
h1{font-size:22px;margin-bottom:4px} h2{font-size:18px;border-bottom:1px solid #ddd;padding-bottom:4px;margin-top:32px}
h3{font-size:15px;margin-bottom:6px}
table{border-collapse:collapse;font-size:13px;margin:8px 0} td,th{border:1px solid #ddd;padding:3px 8px;text-align:left}
th{background:#f4f4f4} td.num{text-align:right;font-variant-numeric:tabular-nums}
.a{color:#1f77b4;font-weight:600} .b{color:#ff7f0e;font-weight:600}
.ok{background:#e6f4ea} .warn{background:#fff4e0} .bad{background:#fde8e8}
.note{color:#666;font-size:13px} img{max-width:100%;border:1px solid #eee;margin:6px 0}
details summary{cursor:pointer;color:#444;font-size:13px} code{background:#f4f4f4;padding:0 3px}
"""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _num(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int | np.integer):
        return f"{int(x)}"
    if isinstance(x, float | np.floating):
        if not math.isfinite(x):
            return "∞" if x > 0 else "–"
        if x != 0 and (abs(x) >= 1e4 or abs(x) < 1e-3):
            return f"{x:.{digits}g}"
        return f"{x:.{digits}f}".rstrip("0").rstrip(".") if "." in f"{x:.{digits}f}" else f"{x:.{digits}f}"
    return _e(x)


def _table(header: list[str], rows: list[list[Any]], classes: list[str] | None = None) -> str:
    out = ["<table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in header) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{classes[i]}"' if classes and classes[i] else ""
        cells = "".join(_cell(c) for c in row)
        out.append(f"<tr{cls}>{cells}</tr>")
    return "\n".join(out) + "</table>"


class _Raw(str):
    """Already-escaped HTML for a table cell."""


def _cell(c: Any) -> str:
    if c is None:
        return '<td class="num">–</td>'
    if isinstance(c, int | float | np.number) and not isinstance(c, bool):
        return f'<td class="num">{_num(c)}</td>'
    return f"<td>{c if isinstance(c, _Raw) else _e(c)}</td>"


def _img(path: Path | None, out_dir: Path, alt: str) -> str:
    if path is None:
        return ""
    return f'<img src="{_e(path.relative_to(out_dir).as_posix())}" alt="{_e(alt)}">'


def verdict(res: dict[str, Any]) -> tuple[str, str]:
    """A sentence and a row class for one C2ST result (CI containing 0.5 = no detectable difference)."""
    acc = res.get("accuracy")
    if acc is None:
        return f"not computed: {res.get('reason', '')}", ""
    lo, hi = res["ci95"]
    if lo <= 0.5 <= hi:
        if acc >= 0.65:  # a wide interval (few episodes), not evidence that the sides agree
            return "inconclusive (high accuracy, but too few episodes for the interval to exclude 0.5)", "warn"
        return "indistinguishable (interval contains 0.5)", "ok"
    if acc < 0.65:
        return "small but detectable gap", "warn"
    if acc < 0.85:
        return "clear gap", "warn"
    return "trivially separable", "bad"


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")[:60]


def write_report(result: dict[str, Any], out_dir: Path, frames_a: Any, frames_b: Any, da: LoadedDataset,
                 db: LoadedDataset) -> Path:
    """Draw every figure into ``out_dir/figures`` and write ``out_dir/report.html``; returns the HTML path."""
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for old in fig_dir.glob("*.png"):  # a previous run's figures for features this run lacks would linger
        old.unlink()
    labels = (result["a"]["label"], result["b"]["label"])
    parts: list[str] = [
        f"<h1>Dataset comparison: <span class='a'>{_e(labels[0])}</span> vs "
        f"<span class='b'>{_e(labels[1])}</span></h1>",
        f"<p class='note'>A = <code>{_e(result['a']['source'])}</code> ({result['a']['rows_read']} rows read, "
        f"{result['a']['frames_sampled']} frames decoded) · B = <code>{_e(result['b']['source'])}</code> "
        f"({result['b']['rows_read']} rows read, {result['b']['frames_sampled']} frames decoded)</p>",
    ]
    parts += _section_summary(result)
    parts += _section_gap(result, out_dir, fig_dir)
    parts += _section_schema(result)
    parts += _section_episodes(result, labels, out_dir, fig_dir)
    parts += _section_distances(result, da, db, labels, out_dir, fig_dir)
    parts += _section_kinematics(result, labels, out_dir, fig_dir)
    parts += _section_images(result, frames_a, frames_b, labels, out_dir, fig_dir)
    parts += _section_depth(result, frames_a, frames_b, labels, out_dir, fig_dir)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>compare: {_e(labels[0])} vs {_e(labels[1])}"
            f"</title><style>{CSS}</style></head><body>\n" + "\n".join(parts) + "\n</body></html>\n")
    path = out_dir / "report.html"
    path.write_text(page, encoding="utf-8")
    return path


def differing(result: dict[str, Any]) -> list[dict[str, Any]]:
    """``top_distances`` rows whose distributions differ at all (W1 > 0), most different first."""
    return [r for r in result["top_distances"] if r["w1"] is not None and r["w1"] > 0]


def _section_summary(result: dict[str, Any]) -> list[str]:
    """Three lines a reader can stop after: the gap per modality, the most different dims, the schema."""
    gaps = []
    for name in ("image", "depth", "state", "action"):
        res = result["c2st"][name]
        if res.get("accuracy") is not None:
            gaps.append(f"{name} {res['accuracy']:.2f} ({verdict(res)[0].split(' (')[0]})")
    top = [f"{r['feature'].split('.')[-1]}/{r['dim']} ({_num(r['w1_norm'], 2)} σ)" for r in differing(result)
           if r["feature"] != "action"][:3]
    if not top and result["top_distances"]:
        top = ["none (W1 = 0 in every dimension compared)"]
    diffs = result["schema"]["differences"]
    items = [f"<li><b>Domain gap</b> (classifier accuracy, 0.5 = indistinguishable): {_e('; '.join(gaps) or '–')}</li>",
             f"<li><b>Most different dimensions</b>: {_e(', '.join(top) or '–')}</li>",
             f"<li><b>Schema</b>: {_e('; '.join(diffs[:4]) + (' …' if len(diffs) > 4 else '')) if diffs else 'same'}"
             "</li>"]
    return ["<ul>" + "".join(items) + "</ul>"]


def _p_text(res: dict[str, Any]) -> str:
    """The permutation p-value, shown as a bound when it is the smallest the test can give."""
    p, perms = res.get("p_value"), res.get("permutations") or 0
    if p is None:
        return "–"
    if perms and p <= 1.0 / (perms + 1) + 1e-12:
        return f"≤ {_num(p, 2)}"
    return _num(p, 3)


def _section_gap(result: dict[str, Any], out_dir: Path, fig_dir: Path) -> list[str]:
    rows, classes = [], []
    for name, what in (("image", "colour frames"), ("depth", "depth frames"), ("state", "observation state"),
                       ("action", "action")):
        res = result["c2st"][name]
        text, cls = verdict(res)
        ci = res.get("ci95")
        units = "/".join(sorted(set(res["split"].values()))) if res.get("split") else ""
        n_txt = f"{res['n_test']} frames, {res['folds']} folds by {units}" if res.get("n_test") else "–"
        rows.append([name, what, res.get("accuracy"), f"[{_num(ci[0])}, {_num(ci[1])}]" if ci else "–", n_txt,
                     _p_text(res), text])
        classes.append(cls)
    out = ["<h2>Domain gap (classifier two-sample test)</h2>",
           "<p class='note'>A logistic-regression classifier on cheap per-frame features (and their squares) is "
           "trained to tell A's samples from B's and scored on episodes it did not see (cross-fitted, classes "
           "balanced). Held-out accuracy 0.5 = the classifier cannot tell them apart; 1.0 = trivially separable. "
           "The 95 % interval and p-value come from rerunning the test with episodes randomly relabelled between "
           "A and B (what the accuracy does when the sides do not differ): with few episodes the interval is "
           "wide, and an accuracy below 0.5 is chance, not a negative gap.</p>",
           _table(["modality", "samples", "accuracy", "95 % CI", "held out", "p (permutation)", "verdict"], rows,
                  classes)]
    if any(result["c2st"][k].get("accuracy") is not None for k in result["c2st"]):
        out.append(_img(plots.c2st_figure(result["c2st"], fig_dir / "c2st.png"), out_dir, "c2st"))
    hints = []
    for name in ("state", "action"):
        top = result["c2st"][name].get("top_feature_names")
        if top:
            hints.append(f"{name}: most weight on {', '.join(_e(t) for t in top[:3])}")
    if hints:
        out.append("<p class='note'>" + "; ".join(hints) + "</p>")
    return out


def _section_schema(result: dict[str, Any]) -> list[str]:
    schema = result["schema"]
    facts = [[k, schema["a"][k], schema["b"][k]] for k in schema["a"]]
    rows, classes = [], []
    for key, e in schema["features"].items():
        fa, fb = e["a"], e["b"]

        def desc(f: dict[str, Any] | None) -> str:
            if f is None:
                return "—"
            units = ", ".join(f"{u}×{n}" if n > 1 else u for u, n in f["units"].items())
            depth = " depth" if f["is_depth_map"] else ""
            codec = f" {f['video']['video.codec']}" if f.get("video", {}).get("video.codec") else ""
            return f"{f['dtype']}{depth} {tuple(f['shape'])}{codec}" + (f" [{units}]" if units else "")

        note = f"only in {e['only_in'].upper()}" if e["only_in"] else (", ".join(e["mismatch"]) + " differ"
                                                                        if e["mismatch"] else "same")
        rows.append([key, desc(fa), desc(fb), note])
        classes.append("bad" if e["only_in"] else ("warn" if e["mismatch"] else ""))
    out = ["<h2>Schema</h2>", _table(["", "A", "B"], facts), _table(["feature", "A", "B", ""], rows, classes)]
    names_diff = [(k, e) for k, e in schema["features"].items() if "names" in e["mismatch"] and e["a"] and e["b"]]
    for key, e in names_diff:
        na, nb = e["a"]["names"] or [], e["b"]["names"] or []
        only_a = [n for n in na if n not in nb]
        only_b = [n for n in nb if n not in na]
        out.append(f"<p class='note'><b>{_e(key)}</b> names: only in A: {_e(', '.join(map(str, only_a)) or '—')}; "
                   f"only in B: {_e(', '.join(map(str, only_b)) or '—')}</p>")
    return out


def _section_episodes(result: dict[str, Any], labels: tuple[str, str], out_dir: Path, fig_dir: Path) -> list[str]:
    ep = result["episodes"]
    rows = []
    for side in ("a", "b"):
        e = ep[side]
        rows.append([_Raw(f"<span class='{side}'>{side.upper()}</span>"), e["episodes"], e["episodes_read"],
                     e["frames"], e["fps"], e["duration_s_total"], e["length_frames"].get("min"),
                     e["length_frames"].get("median"), e["length_frames"].get("max"),
                     e["duration_s"].get("median"), len(e["tasks"])])
    return ["<h2>Episodes</h2>",
            _table(["", "episodes", "read", "frames", "fps", "total (s)", "min len", "median len", "max len",
                    "median (s)", "tasks"], rows),
            _img(plots.episodes_figure(ep, labels, fig_dir / "episodes.png"), out_dir, "episode durations")]


def _section_distances(result: dict[str, Any], da: LoadedDataset, db: LoadedDataset, labels: tuple[str, str],
                       out_dir: Path, fig_dir: Path) -> list[str]:
    out = ["<h2>Per-dimension distances</h2>",
           "<p class='note'>Wasserstein-1 between A's and B's values of each dimension (in the dimension's unit), "
           "and divided by the pooled standard deviation (unit free, used for the ranking).</p>"]
    rows = []
    for r in result["top_distances"]:
        d = result["distances"][r["feature"]][r["dim"]]
        rows.append([r["feature"], r["dim"], d["w1"], d["w1_norm"], d.get("mean_a"), d.get("mean_b"), d.get("std_a"),
                     d.get("std_b")])
    if rows:
        diff = differing(result)
        if diff:
            top = diff[0]
            out.append(f"<p>Most different dimension: <b>{_e(top['feature'])} / {_e(top['dim'])}</b> "
                       f"(W1 = {_num(top['w1'])}, {_num(top['w1_norm'])} σ).</p>")
        else:  # identical values: naming a "most different" dimension would point at noise-free ties
            out.append("<p>No dimension differs: W1 = 0 in every dimension compared.</p>")
        out.append(_table(["feature", "dimension", "W1", "W1 / σ", "mean A", "mean B", "std A", "std B"], rows))
        out.append(_img(plots.distances_figure(result["top_distances"], fig_dir / "distances.png"), out_dir,
                        "distances"))
    else:
        out.append("<p class='note'>No low-dimensional feature on both sides.</p>")
    for key, why in result.get("distances_skipped", {}).items():
        out.append(f"<p class='note'>{_e(key)} not compared: {_e(why)}</p>")
    for key, dims in result["distances"].items():
        cols = paired_columns(da, db, key)
        out.append(f"<h3>{_e(key)}</h3>")
        if cols is not None:
            out.append(_img(plots.dims_figure(cols[0], cols[1], list(dims), labels,
                                              fig_dir / f"dims_{_slug(key)}.png"), out_dir, key))
        qrows = []
        for name, d in dims.items():
            qa, qb = d.get("quantiles_a", {}), d.get("quantiles_b", {})
            qrows.append([name] + [qa.get(k) for k in ("p01", "median", "p99")] + [qb.get(k) for k in
                                                                                  ("p01", "median", "p99")]
                         + [d["w1_norm"]])
        out.append("<details><summary>quantiles per dimension</summary>" +
                   _table(["dimension", "A p01", "A median", "A p99", "B p01", "B median", "B p99", "W1 / σ"], qrows)
                   + "</details>")
    return out


def _section_kinematics(result: dict[str, Any], labels: tuple[str, str], out_dir: Path, fig_dir: Path) -> list[str]:
    kin = result["kinematics"]
    out = ["<h2>Kinematics</h2>"]
    out += [f"<p class='note'>{_e(n)}</p>" for n in kin.get("notes", [])]
    for arm in kin.get("arms", []):
        title = arm["arm_a"] if arm["arm_a"] == arm["arm_b"] else f"{arm['arm_a']} / {arm['arm_b']}"
        out.append(f"<h3>Arm: {_e(title)}</h3>")
        series = arm.get("_series", {})
        if "workspace" in arm:
            ws, unit = arm["workspace"], arm["workspace"]["unit"]
            rows = [[_Raw(f"<span class='{s}'>{s.upper()}</span>"), *[f"{_num(lo)} … {_num(hi)}" for lo, hi in
                     zip(ws[s]["min"], ws[s]["max"], strict=True)]] for s in ("a", "b")]
            out.append(_table(["TCP extent", f"x ({unit})", f"y ({unit})", f"z ({unit})"], rows))
            out.append(_img(plots.workspace_figure(series["pos_a"], series["pos_b"], labels, unit,
                                                   fig_dir / f"workspace_{_slug(title)}.png"), out_dir, "workspace"))
            rows = []
            for key in ("speed", "accel", "jerk"):
                s = arm["smoothness"][key]
                rows.append([key, s["a"].get("median"), s["a"].get("p95"), s["b"].get("median"), s["b"].get("p95")])
            rows.append(["LDLJ (per episode, higher = smoother)", arm["ldlj"]["a"].get("median"), None,
                         arm["ldlj"]["b"].get("median"), None])
            out.append(_table(["TCP", "A median", "A p95", "B median", "B p95"], rows))
            out.append(_img(plots.smoothness_figure(series["deriv_a"], series["deriv_b"], labels, unit,
                                                    fig_dir / f"smooth_{_slug(title)}.png"), out_dir, "smoothness"))
        if "gripper" in arm:
            g = arm["gripper"]
            rows = [[_Raw(f"<span class='{s}'>{s.upper()}</span>"), g[s]["closes"], g[s]["opens"],
                     g[s]["events_per_minute"], g[s]["width"].get("median")] for s in ("a", "b")]
            out.append(_table(["gripper", "close events", "open events", "events / min", "median width"], rows))
            out.append(_img(plots.gripper_figure(series["grip_a"], series["grip_b"], g, labels,
                                                 fig_dir / f"gripper_{_slug(title)}.png"), out_dir, "gripper"))
    cons = kin.get("action_consistency", {})
    if cons:
        out.append("<h3>Action vs next state</h3>")
        rows = []
        for s in ("a", "b"):
            c = cons.get(s)
            if c is None:
                rows.append([s.upper(), "–", "–", "no state/action"])
            elif not c.get("comparable"):
                rows.append([s.upper(), "–", "–", c.get("reason", "")])
            else:
                rows.append([s.upper(), float(np.median(c["mae_next"])), c["ratio_median"],
                             "action ≈ next state" if c["looks_like_next_state"] else "action is not the next state"])
        out.append(_table(["", "median |a[t]−s[t+1]|", "vs |a[t]−s[t]| (ratio)", ""], rows))
        fig = plots.consistency_figure(cons.get("a"), cons.get("b"), labels, fig_dir / "consistency.png")
        out.append(_img(fig, out_dir, "consistency"))
    return out


def _section_images(result: dict[str, Any], frames_a: Any, frames_b: Any, labels: tuple[str, str], out_dir: Path,
                    fig_dir: Path) -> list[str]:
    out = ["<h2>Colour images</h2>"]
    if not result["images"]:
        out.append("<p class='note'>No colour camera on both sides.</p>")
    for cam in result["images"]:
        ka, kb = cam["a"], cam["b"]
        title = ka if ka == kb else f"{ka} / {kb}"
        out.append(f"<h3>{_e(title)}</h3>")
        sa, sb = cam["stats_a"], cam["stats_b"]
        rows = [["resolution (h, w)", str(sa["resolution_hw"]), str(sb["resolution_hw"]), None]]
        # (row label: not ``title``, which names this camera's figure files below)
        for key, name, label in (("brightness", "brightness", "brightness (0-255)"),
                                 ("sharpness_laplacian_var", "sharpness", "sharpness (Laplacian variance)"),
                                 ("saturation", "saturation", "saturation (0-255)")):
            rows.append([label, sa[key].get("median"), sb[key].get("median"),
                         cam["distances"][name]["w1_norm"]])
        rows.append(["mean R, G, B", ", ".join(f"{v:.0f}" for v in sa["channel_mean"]),
                     ", ".join(f"{v:.0f}" for v in sb["channel_mean"]), None])
        out.append(_table(["", "A (median)", "B (median)", "W1 / σ"], rows))
        out.append(_img(plots.images_figure(frames_a.rgb_stats[ka], frames_b.rgb_stats[kb], labels,
                                            fig_dir / f"images_{_slug(title)}.png"), out_dir, "image statistics"))
        out.append(_img(plots.contact_sheet(frames_a.sheet[ka], frames_b.sheet[kb], labels,
                                            fig_dir / f"sheet_{_slug(title)}.png"), out_dir, "contact sheet"))
    return out


def _section_depth(result: dict[str, Any], frames_a: Any, frames_b: Any, labels: tuple[str, str], out_dir: Path,
                   fig_dir: Path) -> list[str]:
    out = ["<h2>Depth</h2>"]
    if not result["depth"]:
        out.append("<p class='note'>No depth camera (info.is_depth_map) on both sides.</p>")
        return out
    box = result["workspace_box"]
    if "min_m" in box:
        out.append(f"<p class='note'>Workspace box (camera frame, m): min {_e([round(v, 3) for v in box['min_m']])}, "
                   f"max {_e([round(v, 3) for v in box['max_m']])}; {_e(box['how'])}.</p>")
    else:
        out.append(f"<p class='note'>{_e(box['how'])}.</p>")
    for cam in result["depth"]:
        ka, kb = cam["a"], cam["b"]
        title = ka if ka == kb else f"{ka} / {kb}"
        out.append(f"<h3>{_e(title)}</h3>")
        sa, sb = cam["stats_a"], cam["stats_b"]
        rows = [["valid-pixel fraction", sa["valid_fraction"].get("median"), sb["valid_fraction"].get("median")],
                ["in-box fraction", (sa["in_box_fraction"] or {}).get("median"),
                 (sb["in_box_fraction"] or {}).get("median")],
                ["median depth (mm)", sa["median_depth_mm"].get("median"), sb["median_depth_mm"].get("median")],
                ["encodable range (mm)", str(sa["encodable_range_mm"]), str(sb["encodable_range_mm"])]]
        out.append(_table(["", "A (median over frames)", "B (median over frames)"], rows))
        out.append(_img(plots.depth_figure(frames_a.depth_stats[ka], frames_b.depth_stats[kb], labels,
                                           fig_dir / f"depth_{_slug(title)}.png"), out_dir, "depth statistics"))
        out.append(_img(plots.contact_sheet(frames_a.sheet[ka], frames_b.sheet[kb], labels,
                                            fig_dir / f"sheet_{_slug(title)}.png"), out_dir, "depth contact sheet"))
    return out
