"""Offline action error of any LeRobot policy checkpoint on held-out episodes, per horizon step.

For every evaluated frame the policy predicts an action chunk (`predict_action_chunk`, post-processed back to
dataset units) and each step k of the chunk is compared with the recorded action at frame t + k of the same
episode (steps past the episode end are skipped). Actions must use the AirExo layout: per arm TCP xyz (m),
rot6d (first two rows of R), gripper width (m). Reported per horizon step, averaged over frames and arms:

* translation_err_mm: Euclidean distance of the TCP positions,
* rotation_err_deg: geodesic angle between the rotations (rot6d -> Gram-Schmidt),
* gripper_err_mm: absolute gripper-width difference.

Writes `eval.json` and `eval.png` into the checkpoint folder (or `--out`).

    python -m lerobot_policy_rise2.evaluate --checkpoint outputs/train/x/checkpoints/last/pretrained_model \
        --dataset-root data/x [--episodes 8 9] [--frame-stride 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

logger = logging.getLogger(__name__)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """(..., 6) first two rows of R -> (..., 3, 3) via Gram-Schmidt, third row = row1 x row2.

    The dataset's rot6d convention (rows, as airexo-adapt's ``kinematics.mapping.rotation_to_6d`` writes
    it; this plugin is a separate distribution and does not import it). Predictions are noisy, so they
    are projected onto SO(3); the norms are clipped so that a zero prediction gives a finite error.
    On rotations this equals the torch :func:`lerobot_policy_rise2.augmentation.rot6d_rows_to_matrix`.
    """
    a, b = r6[..., :3], r6[..., 3:6]
    x = a / np.clip(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12, None)
    b = b - (x * b).sum(-1, keepdims=True) * x
    y = b / np.clip(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12, None)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-2)


def action_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per-arm errors of (..., 10 * n_arms) actions -> arrays of shape (..., n_arms)."""
    if pred.shape[-1] % 10 or pred.shape != gt.shape:
        raise ValueError(f"actions must be 10 per arm and equally shaped, got {pred.shape} vs {gt.shape}")
    p = pred.reshape(*pred.shape[:-1], -1, 10)
    g = gt.reshape(*gt.shape[:-1], -1, 10)
    trans = np.linalg.norm(p[..., :3] - g[..., :3], axis=-1) * 1000.0
    rp, rg = rot6d_to_matrix(p[..., 3:9]), rot6d_to_matrix(g[..., 3:9])
    cos = (np.einsum("...ij,...ij->...", rp, rg) - 1.0) / 2.0
    rot = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    grip = np.abs(p[..., 9] - g[..., 9]) * 1000.0
    return {"translation_err_mm": trans, "rotation_err_deg": rot, "gripper_err_mm": grip}


def _read_train_config(checkpoint: Path) -> dict[str, Any]:
    path = checkpoint / "train_config.json"
    return json.loads(path.read_text()) if path.exists() else {}


def held_out_episodes(total: int, train_cfg: dict[str, Any], fraction: float = 0.1) -> list[int]:
    """Episodes not used for training according to train_config.json, else the last `fraction` (>= 1)."""
    ds_cfg = train_cfg.get("dataset", {}) or {}
    used = ds_cfg.get("episodes")
    if used:
        rest = sorted(set(range(total)) - set(used))
        if rest:
            return rest
    split = float(ds_cfg.get("eval_split") or 0.0)
    if split > 0:
        return list(range(total - math.ceil(total * split), total))
    n = max(1, round(total * fraction))
    logger.warning("train_config.json names no held-out episodes; evaluating the last %d (may have been trained on)", n)
    return list(range(total - n, total))


def load_episode_actions(ds: Any) -> dict[int, np.ndarray]:
    """Recorded actions of every episode of a `LeRobotDataset`, ordered by frame index: {episode: (T, A)}."""
    cols = ds.hf_dataset.select_columns(["action", "episode_index", "frame_index"]).with_format("numpy")[:]
    actions = np.asarray(cols["action"], dtype=np.float64)
    ep_of, fr_of = np.asarray(cols["episode_index"]), np.asarray(cols["frame_index"])
    out: dict[int, np.ndarray] = {}
    for ep in np.unique(ep_of):
        rows = np.nonzero(ep_of == ep)[0]
        out[int(ep)] = actions[rows[np.argsort(fr_of[rows])]]
    return out


def ground_truth_chunk(episode_actions: dict[int, np.ndarray], episode: int, frame: int, horizon: int) -> np.ndarray:
    """Recorded actions at frames `frame .. frame + horizon - 1` of `episode`, cut at the episode end."""
    acts = episode_actions[episode]
    return acts[frame : min(frame + horizon, len(acts))]


def evaluate_checkpoint(
    checkpoint: str | Path,
    dataset_root: str | Path,
    repo_id: str | None = None,
    episodes: list[int] | None = None,
    frame_stride: int = 1,
    max_frames: int | None = None,
    batch_size: int = 8,
    device: str = "cpu",
    seed: int = 0,
    out_dir: str | Path | None = None,
    plot: bool = True,
) -> dict[str, Any]:
    """Evaluate `checkpoint` (a `pretrained_model` folder) on held-out episodes; returns the eval.json dict."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    checkpoint = Path(checkpoint)
    out_dir = Path(out_dir) if out_dir is not None else checkpoint
    train_cfg = _read_train_config(checkpoint)
    ds_cfg = train_cfg.get("dataset", {}) or {}
    repo_id = repo_id or ds_cfg.get("repo_id") or "local/eval"
    depth_unit = ds_cfg.get("depth_output_unit") or "mm"

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.device = device
    cfg.pretrained_path = checkpoint
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    policy.to(device)
    policy.eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(checkpoint), preprocessor_overrides={"device_processor": {"device": device}}
    )

    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    if episodes is None:
        episodes = held_out_episodes(meta.total_episodes, train_cfg)
    delta = resolve_delta_timestamps(cfg, meta)
    ds = LeRobotDataset(
        repo_id, root=dataset_root, episodes=episodes, delta_timestamps=delta, depth_output_unit=depth_unit
    )
    episode_actions = load_episode_actions(ds)

    indices = list(range(0, len(ds), frame_stride))
    if max_frames is not None:
        indices = indices[:max_frames]
    torch.manual_seed(seed)
    sums: dict[str, np.ndarray] | None = None
    counts: np.ndarray | None = None
    for start in range(0, len(indices), batch_size):
        items = [ds[i] for i in indices[start : start + batch_size]]
        batch: dict[str, Any] = {}
        for k, v in items[0].items():
            if isinstance(v, torch.Tensor):
                batch[k] = torch.stack([it[k] for it in items])
            elif k == "task":
                batch[k] = [it[k] for it in items]
        batch = pre(batch)
        obs = {k: v for k, v in batch.items() if not k.startswith("action") and k not in ("next.reward", "next.done")}
        policy.reset()
        with torch.no_grad():
            chunk = policy.predict_action_chunk(obs)
        chunk = post(chunk)
        pred = chunk.detach().cpu().double().numpy()  # (B, H, A)
        H = pred.shape[1]
        if sums is None:
            sums = {k: np.zeros(H) for k in ("translation_err_mm", "rotation_err_deg", "gripper_err_mm")}
            counts = np.zeros(H)
        for b, it in enumerate(items):
            gt = ground_truth_chunk(episode_actions, int(it["episode_index"]), int(it["frame_index"]), H)
            n = len(gt)
            errs = action_errors(pred[b, :n], gt)
            for k, v in errs.items():
                sums[k][:n] += v.mean(axis=-1)
            counts[:n] += 1
    if sums is None or counts is None:
        raise ValueError("no frames to evaluate")
    per_step = {k: (v / np.maximum(counts, 1)).tolist() for k, v in sums.items()}
    result: dict[str, Any] = {
        **per_step,
        "mean_translation_err_mm": float(np.sum(sums["translation_err_mm"]) / counts.sum()),
        "mean_rotation_err_deg": float(np.sum(sums["rotation_err_deg"]) / counts.sum()),
        "mean_gripper_err_mm": float(np.sum(sums["gripper_err_mm"]) / counts.sum()),
        "samples_per_step": counts.astype(int).tolist(),
        "horizon": len(counts),
        "episodes": [int(e) for e in episodes],
        "num_frames": len(indices),
        "policy_type": cfg.type,
        "checkpoint": str(checkpoint),
        "dataset_root": str(dataset_root),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "eval.json").write_text(json.dumps(result, indent=2))
    if plot:
        plot_errors(result, out_dir / "eval.png")
    return result


def plot_errors(result: dict[str, Any], path: str | Path) -> None:
    """Three panels (translation mm, rotation deg, gripper mm) against the horizon step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(result["horizon"])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, key, label in zip(
        axes,
        ("translation_err_mm", "rotation_err_deg", "gripper_err_mm"),
        ("translation error [mm]", "rotation error [deg]", "gripper error [mm]"),
        strict=True,
    ):
        ax.plot(steps, result[key], marker="o", ms=3)
        ax.set_xlabel("horizon step")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{result['policy_type']}: held-out episodes {result['episodes']} ({result['num_frames']} frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="pretrained_model folder of a LeRobot checkpoint")
    p.add_argument("--dataset-root", required=True, help="LeRobot dataset folder")
    p.add_argument("--repo-id", default=None, help="dataset repo id (default: from train_config.json)")
    p.add_argument("--episodes", type=int, nargs="*", default=None, help="episodes to evaluate (default: held out)")
    p.add_argument("--frame-stride", type=int, default=1, help="evaluate every n-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="cap on evaluated frames")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default: the checkpoint folder)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    res = evaluate_checkpoint(
        a.checkpoint,
        a.dataset_root,
        repo_id=a.repo_id,
        episodes=a.episodes,
        frame_stride=a.frame_stride,
        max_frames=a.max_frames,
        batch_size=a.batch_size,
        device=a.device,
        seed=a.seed,
        out_dir=a.out,
    )
    print(
        json.dumps(
            {k: res[k] for k in ("mean_translation_err_mm", "mean_rotation_err_deg", "mean_gripper_err_mm")}, indent=2
        )
    )


if __name__ == "__main__":
    main()
