"""RISE-2 vs LeRobot's built-in Diffusion Policy on the same data and the same step budget (CPU).

Trains both policies with `lerobot-train` (same episodes, steps, batch size, seed, image resolution and
diffusion-head width), evaluates both with `lerobot_policy_rise2.evaluate` on held-out episodes, measures
training step time, `select_action` latency (batch 1) and peak memory (max RSS of each process), adds two
trivial reference predictors (hold the current TCP pose; the mean training action), and prints everything
side by side. Results go to `OUT/results.json` (plus every run's log, checkpoint, eval.json/eval.png and
the exact commands in `OUT/commands.sh`).

    python -m lerobot_policy_rise2.compare_baselines run --dataset-root outputs/sample \
        --out outputs/compare_diffusion [--steps 300] [--preset light] [--batch-size 8] \
        [--train-episodes 0 1] [--eval-episodes 2]
    python -m lerobot_policy_rise2.compare_baselines show --out outputs/compare_diffusion   # re-print
    python -m lerobot_policy_rise2.compare_baselines bench --checkpoint CKPT --dataset-root DS --episodes 2

The CPU configuration is deliberately reduced (see `rise2_cpu_args` / `diffusion_cpu_args`); both dense
backbones are randomly initialised ResNet-18s (no weights can be downloaded here) on a 160 x 96 image. The
Diffusion Policy cannot take the 1-channel depth image (it requires all images to share one shape), so its
inputs are restricted to the colour image and `observation.state`; RISE-2 uses colour + depth and no state.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

#: Point-cloud crop box (camera frame, m) that contains the table, objects and both arms of the converted
#: sample (TCP z spans 1.15-1.61 m there; the paper's "airexo" preset stops at z = 1.40 m).
SAMPLE_WORKSPACE_MIN = (-0.75, -0.45, 1.05)
SAMPLE_WORKSPACE_MAX = (0.75, 0.50, 1.85)

POLICIES = ("rise2", "diffusion")
METRICS = ("translation_err_mm", "rotation_err_deg", "gripper_err_mm")


def _lst(v: Any) -> str:
    return "[" + ",".join(str(x) for x in v) + "]"


#: Size presets shared by both policies. "light" (default): 300 steps x batch 8 fit in ~8-9 min for RISE-2 on
#: one busy CPU thread; "reduced": twice the widths (about 3x slower per step).
PRESETS: dict[str, dict[str, Any]] = {
    "light": {
        "rise2": {
            "depth_resize_wh": (96, 54),
            "sparse_planes": (16, 32, 32, 32),
            "sparse_out_dim": 32,
            "dense_out_dim": 32,
            "aligner_mlp": (64, 64, 64),
            "aligner_planes": (64, 64, 128, 128),
            "d_model": 128,
            "dim_feedforward": 512,
        },
        "unet_down_dims": (128, 256),
    },
    "reduced": {
        "rise2": {
            "depth_resize_wh": (128, 72),
            "sparse_planes": (16, 32, 64, 64),
            "sparse_out_dim": 64,
            "dense_out_dim": 64,
            "aligner_mlp": (128, 128, 128),
            "aligner_planes": (128, 128, 256, 256),
            "d_model": 256,
            "dim_feedforward": 1024,
        },
        "unet_down_dims": (256, 512),
    },
}


def _val(v: Any) -> str:
    return _lst(v) if isinstance(v, (tuple, list)) else str(v)


def rise2_cpu_args(
    workspace_min=SAMPLE_WORKSPACE_MIN, workspace_max=SAMPLE_WORKSPACE_MAX, warmup: int = 10, preset: str = "light"
) -> list[str]:
    """A reduced RISE-2 for one CPU thread (`PRESETS[preset]`).

    Same architecture as the paper (sparse encoder -> aligner -> readout transformer -> CNN DDIM head),
    narrower, ResNet-18 (random init) at 160x96, depth resized to 96x54 / 128x72, 1 cm voxels; the aligner's
    last stride is 1 so tokens keep the paper's 16 cm cells (16 voxels of 1 cm instead of 32 of 5 mm).
    """
    p = PRESETS[preset]
    sized = {**p["rise2"], "unet_down_dims": p["unet_down_dims"]}
    return [
        "--policy.dense_backbone=resnet18",
        "--policy.dense_weights=null",
        "--policy.image_resize_wh=[160,96]",
        "--policy.voxel_size_m=0.01",
        "--policy.workspace=custom",
        f"--policy.workspace_min={_lst(workspace_min)}",
        f"--policy.workspace_max={_lst(workspace_max)}",
        "--policy.sparse_init_dim=16",
        "--policy.aligner_strides=[4,2,2,1]",
        "--policy.n_heads=4",
        *[f"--policy.{k}={_val(v)}" for k, v in sized.items()],
        "--policy.horizon=20",
        "--policy.n_action_steps=20",
        "--policy.num_inference_steps=20",
        f"--policy.scheduler_warmup_steps={warmup}",
    ]


def diffusion_cpu_args(
    rgb_key: str, rgb_shape: list[int], state_dim: int, warmup: int = 10, preset: str = "light"
) -> list[str]:
    """LeRobot's Diffusion Policy matched to the RISE-2 run where the designs allow it.

    One observation frame, horizon 20 (all 20 steps returned), the same U-Net widths as RISE-2's head, DDIM
    with 20 inference steps (100 training steps), ResNet-18 from scratch (GroupNorm, as the original for
    non-pretrained backbones) at 160x96 with a 90 % random crop. Inputs: colour image + observation.state.
    """
    feats = {
        rgb_key: {"type": "VISUAL", "shape": list(rgb_shape)},
        "observation.state": {"type": "STATE", "shape": [state_dim]},
    }
    return [
        "--policy.input_features=" + json.dumps(feats),
        "--policy.n_obs_steps=1",
        "--policy.horizon=20",
        "--policy.n_action_steps=20",
        "--policy.drop_n_last_frames=0",
        "--policy.resize_shape=[96,160]",
        "--policy.crop_ratio=0.9",
        "--policy.pretrained_backbone_weights=null",
        "--policy.use_group_norm=true",
        f"--policy.down_dims={_lst(PRESETS[preset]['unet_down_dims'])}",
        "--policy.noise_scheduler_type=DDIM",
        "--policy.num_inference_steps=20",
        f"--policy.scheduler_warmup_steps={warmup}",
    ]


# ----------------------------------------------------------------------------------------------- processes
def _env() -> dict[str, str]:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env.setdefault(k, "1")
    env.setdefault("TOKENIZERS_PARALLELISM", "false")
    return env


def run_measured(cmd: list[str], log: Path) -> dict[str, Any]:
    """Run `cmd` with its output in `log`; returns rc, wall seconds and the peak RSS (GiB) of that process."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env())
        _, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    res = {"rc": proc.returncode, "wall_s": wall, "peak_rss_gib": ru.ru_maxrss / 2**20}  # ru_maxrss in KiB
    if proc.returncode != 0:
        tail = "".join(log.read_text(errors="replace").splitlines(keepends=True)[-30:])
        raise RuntimeError(f"command failed (rc {proc.returncode}), see {log}:\n{shlex.join(cmd)}\n{tail}")
    return res


_STEP_RE = re.compile(r"step:(\S+) .*?loss:([\d.eE+-]+) .*?updt_s:([\d.]+) data_s:([\d.]+)")


def parse_train_log(text: str, skip: int = 2) -> dict[str, Any]:
    """Per-step loss / update / data-loading times from a `lerobot-train --log_freq=1` log."""
    rows = [(float(m[2]), float(m[3]), float(m[4])) for m in _STEP_RE.finditer(text)]
    out: dict[str, Any] = {"logged_steps": len(rows)}
    m = re.search(r"num_learnable_params=(\d+)", text)
    if m:
        out["learnable_params"] = int(m[1])
    if not rows:
        return out
    arr = np.asarray(rows)
    body = arr[skip:] if len(arr) > skip + 2 else arr
    out.update(
        first_loss=float(arr[:5, 0].mean()),
        final_loss=float(arr[-10:, 0].mean()),
        update_s_median=float(np.median(body[:, 1])),
        data_s_median=float(np.median(body[:, 2])),
        step_s_median=float(np.median(body[:, 1] + body[:, 2])),
        losses=arr[:, 0].round(4).tolist(),
    )
    return out


# ----------------------------------------------------------------------------------------------- bench
def bench_select_action(
    checkpoint: str | Path, dataset_root: str | Path, episodes: list[int], n: int = 10, device: str = "cpu"
) -> dict[str, Any]:
    """`select_action` latency at batch 1, as a robot loop calls it (pre-processor -> policy -> post-processor).

    `chunk_ms`: a call that has to predict a new chunk (queue empty: observation encoding + all DDIM steps);
    `queued_ms`: a call that pops the next queued action; `per_action_ms`: the average over one chunk's worth
    of calls (1 predicting + n_action_steps - 1 popping).
    """
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    checkpoint = Path(checkpoint)
    train_cfg = (
        json.loads((checkpoint / "train_config.json").read_text())
        if (checkpoint / "train_config.json").exists()
        else {}
    )
    ds_cfg = train_cfg.get("dataset", {}) or {}
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.device = device
    cfg.pretrained_path = checkpoint
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(checkpoint), preprocessor_overrides={"device_processor": {"device": device}}
    )
    ds = LeRobotDataset(
        ds_cfg.get("repo_id") or "local/eval",
        root=dataset_root,
        episodes=episodes,
        depth_output_unit=ds_cfg.get("depth_output_unit") or "mm",
    )
    idx = np.linspace(0, len(ds) - 1, n + 1).round().astype(int)
    frames = [ds[int(i)] for i in idx]

    def obs(it: dict[str, Any]) -> dict[str, Any]:
        b = {k: v.unsqueeze(0) for k, v in it.items() if isinstance(v, torch.Tensor) and k.startswith("observation.")}
        b["task"] = [it.get("task", "")]
        return b

    n_steps = int(getattr(cfg, "n_action_steps", 1))
    torch.manual_seed(0)
    chunk_ms, queued_ms = [], []
    with torch.no_grad():
        for j, it in enumerate(frames):
            policy.reset()
            t = time.perf_counter()
            post(policy.select_action(pre(obs(it))))
            dt = (time.perf_counter() - t) * 1e3
            if j > 0:  # the first call warms up allocators / lazy init
                chunk_ms.append(dt)
            for _ in range(min(3, n_steps - 1)):
                t = time.perf_counter()
                post(policy.select_action(pre(obs(it))))
                queued_ms.append((time.perf_counter() - t) * 1e3)
    chunk = float(np.median(chunk_ms))
    queued = float(np.median(queued_ms)) if queued_ms else chunk
    return {
        "policy_type": cfg.type,
        "n_action_steps": n_steps,
        "chunk_ms_median": chunk,
        "chunk_ms_min": float(np.min(chunk_ms)),
        "chunk_ms_max": float(np.max(chunk_ms)),
        "queued_ms_median": queued,
        "per_action_ms": (chunk + (n_steps - 1) * queued) / n_steps,
        "calls": len(chunk_ms),
        "torch_threads": torch.get_num_threads(),
        "params": int(sum(p.numel() for p in policy.parameters())),
    }


# ----------------------------------------------------------------------------------------------- references
def reference_predictors(
    dataset_root: str | Path, train_episodes: list[int], eval_episodes: list[int], horizon: int = 20
) -> dict[str, Any]:
    """Per-horizon-step errors of two trivial predictors, over the same frames/steps that `evaluate` uses.

    hold_current_pose: every step of the chunk = observation.state at t (the TCP does not move);
    train_mean_action: every step = the mean action over the training episodes (rot6d re-orthonormalised
    by the metric).
    """
    import pandas as pd

    from .evaluate import action_errors

    files = sorted((Path(dataset_root) / "data").rglob("*.parquet"))
    df = pd.concat(
        [pd.read_parquet(f, columns=["episode_index", "frame_index", "action", "observation.state"]) for f in files]
    )
    df = df.sort_values(["episode_index", "frame_index"])
    act = {e: np.stack(g["action"].to_numpy()).astype(np.float64) for e, g in df.groupby("episode_index")}
    state = {e: np.stack(g["observation.state"].to_numpy()).astype(np.float64) for e, g in df.groupby("episode_index")}
    mean_action = np.concatenate([act[e] for e in train_episodes]).mean(0)
    out: dict[str, Any] = {}
    for name in ("hold_current_pose", "train_mean_action"):
        sums = {k: np.zeros(horizon) for k in METRICS}
        counts = np.zeros(horizon)
        for e in eval_episodes:
            a, s = act[e], state[e]
            for t in range(len(a)):
                gt = a[t : t + horizon]
                pred = np.repeat((s[t] if name == "hold_current_pose" else mean_action)[None], len(gt), 0)
                for k, v in action_errors(pred, gt).items():
                    sums[k][: len(gt)] += v.mean(-1)
                counts[: len(gt)] += 1
        res = {k: (v / np.maximum(counts, 1)).tolist() for k, v in sums.items()}
        res.update({f"mean_{k}": float(sums[k].sum() / counts.sum()) for k in METRICS})
        out[name] = res
    return out


# ----------------------------------------------------------------------------------------------- report
def format_report(results: dict[str, Any]) -> str:
    pols = [p for p in POLICIES if p in results.get("policies", {})]
    refs = results.get("references", {})
    cols = pols + list(refs)
    w = 19
    lines = []
    s = results.get("setup", {})
    lines.append(
        f"held-out episodes {s.get('eval_episodes')} | trained on {s.get('train_episodes')} | "
        f"{s.get('steps')} steps x batch {s.get('batch_size')} | preset {s.get('preset', 'reduced')} | "
        f"CPU, {s.get('threads')} thread(s)"
    )
    lines.append("")

    def row(label: str, vals: list[str]) -> str:
        return f"{label:<28}" + "".join(f"{v:>{w}}" for v in vals)

    lines.append(row("", cols))
    for k, label in (
        ("translation_err_mm", "mean translation [mm]"),
        ("rotation_err_deg", "mean rotation [deg]"),
        ("gripper_err_mm", "mean gripper [mm]"),
    ):
        vals = [f"{results['policies'][p]['eval'][f'mean_{k}']:.1f}" for p in pols]
        vals += [f"{refs[r][f'mean_{k}']:.1f}" for r in refs]
        lines.append(row(label, vals))
    fit = [p for p in pols if "eval_fit" in results["policies"][p]]
    if fit:
        eps = results["policies"][fit[0]]["eval_fit"].get("episodes")
        lines.append(f"fit check on training episode(s) {eps} (translation mm / rotation deg / gripper mm):")
        vals = []
        for p in pols:
            ev = results["policies"][p].get("eval_fit")
            vals.append(
                "-"
                if ev is None
                else "{:.0f}/{:.1f}/{:.1f}".format(
                    ev["mean_translation_err_mm"], ev["mean_rotation_err_deg"], ev["mean_gripper_err_mm"]
                )
            )
        lines.append(row("  mean over the horizon", vals))
    lines.append("")
    lines.append("per horizon step (translation mm / rotation deg / gripper mm):")
    H = max(len(results["policies"][p]["eval"]["translation_err_mm"]) for p in pols) if pols else 0
    for h in range(H):
        vals = []
        for c in cols:
            ev = results["policies"][c]["eval"] if c in pols else refs[c]
            if h < len(ev["translation_err_mm"]):
                vals.append(
                    f"{ev['translation_err_mm'][h]:.0f}/{ev['rotation_err_deg'][h]:.1f}/{ev['gripper_err_mm'][h]:.1f}"
                )
            else:
                vals.append("-")
        lines.append(row(f"  step {h:2d}", vals))
    lines.append("")

    def fmt(p: str, path: tuple[str, ...], spec: str) -> str:
        v: Any = results["policies"][p]
        for key in path:
            v = v.get(key) if isinstance(v, dict) else None
        return "-" if v is None else format(v, spec)

    lines.append(row("", pols))
    for label, path, spec in (
        ("learnable params [M]", ("train", "learnable_params_m"), ".1f"),
        ("train loss first5 -> last10", ("train", "loss_first_last"), ""),
        ("train update [s/step]", ("train", "update_s_median"), ".2f"),
        ("train data load [s/step]", ("train", "data_s_median"), ".2f"),
        ("train wall total [s]", ("train", "wall_s"), ".0f"),
        ("train peak RSS [GiB]", ("train", "peak_rss_gib"), ".2f"),
        ("select_action new chunk [ms]", ("bench", "chunk_ms_median"), ".0f"),
        ("select_action queued [ms]", ("bench", "queued_ms_median"), ".2f"),
        ("per action, amortised [ms]", ("bench", "per_action_ms"), ".1f"),
        ("inference peak RSS [GiB]", ("bench", "peak_rss_gib"), ".2f"),
        ("eval wall [s]", ("eval", "wall_s"), ".0f"),
    ):
        lines.append(row(label, [fmt(p, path, spec) for p in pols]))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- run
def _dataset_features(root: Path) -> tuple[str, list[int], int]:
    info = json.loads((root / "meta" / "info.json").read_text())
    rgb = [k for k, f in info["features"].items() if f["dtype"] in ("video", "image") and f["shape"][-1] == 3]
    if not rgb:
        raise ValueError(f"no colour camera in {root}")
    h, w, c = info["features"][rgb[0]]["shape"]
    return rgb[0], [c, h, w], int(info["features"]["observation.state"]["shape"][0])


def _check_workspace(root: Path, lo: tuple, hi: tuple) -> list[str]:
    stats = json.loads((root / "meta" / "stats.json").read_text()).get("action", {})
    amin, amax = np.asarray(stats.get("min", [])), np.asarray(stats.get("max", []))
    warnings = []
    for arm in range(len(amin) // 10):
        for ax in range(3):
            a, b = amin[arm * 10 + ax], amax[arm * 10 + ax]
            if a < lo[ax] or b > hi[ax]:
                warnings.append(
                    f"arm {arm} axis {'xyz'[ax]}: actions {a:.2f}..{b:.2f} m outside the box {lo[ax]}..{hi[ax]}"
                )
    return warnings


def cmd_run(a: argparse.Namespace) -> dict[str, Any]:
    py = sys.executable
    train_bin = str(Path(py).with_name("lerobot-train"))
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    src = Path(a.dataset_root).resolve()
    if a.snapshot:  # other people may re-run `make adapt --overwrite` on the source while this runs
        root = out / "dataset"
        if a.skip_train and root.exists():
            pass
        else:
            if root.exists():
                shutil.rmtree(root)
            shutil.copytree(src, root, ignore=shutil.ignore_patterns("qa"))
    else:
        root = src
    for wmsg in _check_workspace(root, tuple(a.workspace_min), tuple(a.workspace_max)):
        print("WARNING (translation normalisation box):", wmsg, file=sys.stderr)
    rgb_key, rgb_shape, state_dim = _dataset_features(root)
    warmup = a.warmup if a.warmup is not None else max(1, a.steps // 10)
    common = [
        f"--dataset.repo_id={a.repo_id}",
        f"--dataset.root={root}",
        f"--dataset.episodes={_lst(a.train_episodes)}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--env_eval_freq=0",
        f"--steps={a.steps}",
        f"--batch_size={a.batch_size}",
        f"--num_workers={a.num_workers}",
        f"--seed={a.seed}",
        "--log_freq=1",
        f"--save_freq={a.steps}",
    ]
    per_policy = {
        "rise2": rise2_cpu_args(tuple(a.workspace_min), tuple(a.workspace_max), warmup, a.preset) + list(a.rise2_arg),
        "diffusion": diffusion_cpu_args(rgb_key, rgb_shape, state_dim, warmup, a.preset) + list(a.diffusion_arg),
    }
    prev = json.loads((out / "results.json").read_text()) if (out / "results.json").exists() else {}
    results: dict[str, Any] = {
        "setup": {
            "dataset_root": str(root),
            "source_dataset": str(src),
            "train_episodes": a.train_episodes,
            "eval_episodes": a.eval_episodes,
            "steps": a.steps,
            "batch_size": a.batch_size,
            "preset": a.preset,
            "seed": a.seed,
            "threads": _env()["OMP_NUM_THREADS"],
            "args": per_policy,
        },
        "policies": {k: v for k, v in prev.get("policies", {}).items() if k in POLICIES},
    }
    commands = [
        "#!/usr/bin/env bash",
        "# generated by lerobot_policy_rise2.compare_baselines",
        "set -euo pipefail",
        "export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1",
    ]
    for pol in a.policies:
        run_dir = out / pol
        ckpt = run_dir / "train" / "checkpoints" / "last" / "pretrained_model"
        train_cmd = [train_bin, f"--policy.type={pol}", *common, f"--output_dir={run_dir / 'train'}", *per_policy[pol]]
        eval_cmd = [
            py,
            "-m",
            "lerobot_policy_rise2.evaluate",
            "--checkpoint",
            str(ckpt),
            "--dataset-root",
            str(root),
            "--episodes",
            *map(str, a.eval_episodes),
            "--out",
            str(run_dir / "eval"),
            "--frame-stride",
            str(a.eval_frame_stride),
        ]
        if a.eval_max_frames:
            eval_cmd += ["--max-frames", str(a.eval_max_frames)]
        bench_cmd = [
            py,
            "-m",
            "lerobot_policy_rise2.compare_baselines",
            "bench",
            "--checkpoint",
            str(ckpt),
            "--dataset-root",
            str(root),
            "--episodes",
            *map(str, a.eval_episodes),
            "--n",
            str(a.bench_frames),
            "--json-out",
            str(run_dir / "bench.json"),
        ]
        commands += [f"# {pol}", shlex.join(train_cmd), shlex.join(eval_cmd), shlex.join(bench_cmd)]
        entry: dict[str, Any] = dict(results["policies"].get(pol, {}))
        if not a.skip_train:
            if (run_dir / "train").exists():
                shutil.rmtree(run_dir / "train")
            print(f"[{pol}] training: {shlex.join(train_cmd)}", flush=True)
            meas = run_measured(train_cmd, run_dir / "train.log")
            parsed = parse_train_log((run_dir / "train.log").read_text())
            entry["train"] = {
                **meas,
                **{k: v for k, v in parsed.items() if k != "losses"},
                "learnable_params_m": parsed.get("learnable_params", 0) / 1e6,
                "loss_first_last": "{:.3f} -> {:.3f}".format(
                    parsed.get("first_loss", float("nan")), parsed.get("final_loss", float("nan"))
                ),
            }
            (run_dir / "losses.json").write_text(json.dumps(parsed.get("losses", [])))
            print(f"[{pol}] trained in {meas['wall_s']:.0f} s, peak RSS {meas['peak_rss_gib']:.2f} GiB", flush=True)
        print(f"[{pol}] evaluating on episodes {a.eval_episodes}", flush=True)
        meas = run_measured(eval_cmd, run_dir / "eval.log")
        entry["eval"] = {**json.loads((run_dir / "eval" / "eval.json").read_text()), **meas}
        if a.fit_episodes:
            # the same metric on a training episode: tells "has not fitted yet" apart from "does not generalise"
            fit_cmd = [*eval_cmd[: eval_cmd.index("--episodes")], "--episodes", *map(str, a.fit_episodes)]
            fit_cmd += ["--out", str(run_dir / "eval_fit"), "--frame-stride", str(a.fit_frame_stride)]
            commands.append(shlex.join(fit_cmd))
            print(f"[{pol}] evaluating on training episodes {a.fit_episodes} (fit check)", flush=True)
            meas = run_measured(fit_cmd, run_dir / "eval_fit.log")
            entry["eval_fit"] = {**json.loads((run_dir / "eval_fit" / "eval.json").read_text()), **meas}
        else:
            entry.pop("eval_fit", None)
        if a.bench_frames > 0:
            print(f"[{pol}] select_action latency", flush=True)
            meas = run_measured(bench_cmd, run_dir / "bench.log")
            entry["bench"] = {**json.loads((run_dir / "bench.json").read_text()), **meas}
        results["policies"][pol] = entry
        (out / "results.json").write_text(json.dumps(results, indent=2))
    results["references"] = reference_predictors(root, a.train_episodes, a.eval_episodes)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "commands.sh").write_text("\n".join(commands) + "\n")
    report = format_report(results)
    (out / "report.txt").write_text(report + "\n")
    print(report)
    return results


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train + evaluate + bench both policies and print them side by side")
    r.add_argument("--dataset-root", default="outputs/sample", help="converted LeRobot dataset")
    r.add_argument("--repo-id", default="local/sample")
    r.add_argument("--out", default="outputs/compare_diffusion")
    r.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    r.add_argument("--steps", type=int, default=300)
    r.add_argument("--preset", default="light", choices=list(PRESETS), help="model sizes (both policies)")
    r.add_argument("--batch-size", type=int, default=8)
    r.add_argument("--seed", type=int, default=1000)
    r.add_argument("--num-workers", type=int, default=0, help="data-loader workers (0: load in the training process)")
    r.add_argument("--warmup", type=int, default=None, help="LR warm-up steps for both (default: steps // 10)")
    r.add_argument("--train-episodes", type=int, nargs="+", default=[0, 1])
    r.add_argument("--eval-episodes", type=int, nargs="+", default=[2])
    r.add_argument("--eval-frame-stride", type=int, default=1, help="evaluate every n-th held-out frame")
    r.add_argument("--fit-episodes", type=int, nargs="*", default=[0], help="training episodes for the fit check")
    r.add_argument("--fit-frame-stride", type=int, default=2, help="frame stride of the fit check")
    r.add_argument("--eval-max-frames", type=int, default=None, help="cap on evaluated frames (quick checks)")
    r.add_argument("--workspace-min", type=float, nargs=3, default=list(SAMPLE_WORKSPACE_MIN))
    r.add_argument("--workspace-max", type=float, nargs=3, default=list(SAMPLE_WORKSPACE_MAX))
    r.add_argument("--bench-frames", type=int, default=10, help="select_action timing frames (0: skip)")
    r.add_argument("--skip-train", action="store_true", help="reuse OUT/<policy>/train checkpoints")
    r.add_argument("--no-snapshot", dest="snapshot", action="store_false", help="train on the source folder itself")
    r.add_argument(
        "--rise2-arg", action="append", default=[], help="extra lerobot-train argument for RISE-2 (repeatable)"
    )
    r.add_argument("--diffusion-arg", action="append", default=[], help="extra lerobot-train argument for diffusion")
    s = sub.add_parser("show", help="re-print OUT/results.json")
    s.add_argument("--out", default="outputs/compare_diffusion")
    b = sub.add_parser("bench", help="select_action latency of one checkpoint (JSON)")
    b.add_argument("--checkpoint", required=True)
    b.add_argument("--dataset-root", required=True)
    b.add_argument("--episodes", type=int, nargs="+", required=True)
    b.add_argument("--n", type=int, default=10)
    b.add_argument("--device", default="cpu")
    b.add_argument("--json-out", default=None)
    a = p.parse_args(argv)
    if a.cmd == "run":
        cmd_run(a)
    elif a.cmd == "show":
        print(format_report(json.loads((Path(a.out) / "results.json").read_text())))
    else:
        res = bench_select_action(a.checkpoint, a.dataset_root, a.episodes, n=a.n, device=a.device)
        txt = json.dumps(res, indent=2)
        if a.json_out:
            Path(a.json_out).write_text(txt)
        print(txt)


if __name__ == "__main__":
    main()
