"""RISE-2 speed and memory benchmark: training step time, `select_action` latency, peak memory, parameters.

The policy, its processors, the optimizer / LR scheduler, the data loader and the training step are the ones
`lerobot-train` uses: the run is described by `lerobot-train` command-line arguments (parsed into LeRobot's
`TrainPipelineConfig` with draccus), built with LeRobot's `make_train_eval_datasets`, `make_policy`,
`make_pre_post_processors`, `make_optimizer_and_scheduler` and `EpisodeAwareSampler`, and every optimiser
step is LeRobot's own `lerobot.scripts.lerobot_train.update_policy` (forward, backward, gradient clipping,
optimizer step, LR scheduler step) on batches that went through the pre-processor.

Measured, in this order (so that the process peak after each phase belongs to that phase):

* inference (batch 1, policy in eval mode, `post(policy.select_action(pre(observation)))` as a robot loop
  calls it): the latency of a call that must generate a new chunk (first call after `reset()`: point cloud,
  encoders, aligner, transformer and all DDIM iterations) and of a call served from the queued chunk; the
  number of denoising iterations actually run (forward calls of the diffusion head during one new chunk);
* training: seconds per optimiser step at `--batch-size`, after `--warmup-steps` (default 1) untimed steps,
  mean (and min / max / each) over `--steps`; data loading (+ pre-processor) time is reported separately;
* memory: CPU, the process's peak resident set size (`resource.getrusage(...).ru_maxrss`, a high-water mark
  that includes Python, torch, LeRobot and the dataset); CUDA, `torch.cuda.max_memory_allocated` (tensors
  only), plus the RSS;
* parameters (total, trainable, per sub-network), device name, torch version and threads.

Model sizes (`--preset`): `light` (default) is `compare_baselines.rise2_cpu_args(preset="light")`, the reduced
RISE-2 that `make compare-policies` trains on a CPU (ResNet-18 at 160x96, 96x54 depth, 1 cm voxels); `reduced`
is its twice-as-wide sibling; `paper` is Appendix B (`RISE2Config` defaults: DINOv2-base + LoRA at 448x252,
640x360 depth, 5 mm voxels; random weights, since none can be downloaded here, which does not change the
timings); `tiny` is `testing.TINY` (tests). Except for `tiny`, the point-cloud box is the converted sample's
(`compare_baselines.SAMPLE_WORKSPACE_MIN/MAX`). Any further `--policy.*` / `--dataset.*` argument is passed to
the `lerobot-train` parser after the preset's and wins over it.

    python -m lerobot_policy_rise2.bench [--dataset-root outputs/sample] [--batch-size 8] [--steps 5] \
        [--device auto] [--preset light] [--threads 1] [--json outputs/bench_rise2.json] [--policy.X=Y ...]

A missing dataset is one line on stderr naming the path (convert the sample with `make adapt`), exit code 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import resource
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .compare_baselines import SAMPLE_WORKSPACE_MAX, SAMPLE_WORKSPACE_MIN, rise2_cpu_args
from .dense import MissingBackboneWeightsError
from .testing import tiny_cli_args

logger = logging.getLogger(__name__)

PRESETS = ("light", "reduced", "paper", "tiny")
GIB = 2**30


class DatasetMissingError(FileNotFoundError):
    """The dataset folder to benchmark on is not a LeRobot dataset; the message is one line naming the path."""


def _lst(v: Sequence[float]) -> str:
    return "[" + ",".join(str(x) for x in v) + "]"


def preset_args(preset: str) -> list[str]:
    """`lerobot-train --policy.*` arguments that size the model for `preset` (one of `PRESETS`)."""
    if preset in ("light", "reduced"):
        return rise2_cpu_args(SAMPLE_WORKSPACE_MIN, SAMPLE_WORKSPACE_MAX, warmup=10, preset=preset)
    if preset == "paper":
        return [
            "--policy.dense_weights=null",
            "--policy.workspace=custom",
            f"--policy.workspace_min={_lst(SAMPLE_WORKSPACE_MIN)}",
            f"--policy.workspace_max={_lst(SAMPLE_WORKSPACE_MAX)}",
        ]
    if preset == "tiny":
        return tiny_cli_args()
    raise ValueError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")


def resolve_device(device: str) -> str:
    """"auto" -> "cuda" when available, else "cpu"; anything else unchanged."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def lerobot_train_args(
    dataset_root: str | Path,
    *,
    repo_id: str = "local/sample",
    batch_size: int = 8,
    device: str = "cpu",
    preset: str = "light",
    seed: int = 1000,
    output_dir: str | Path | None = None,
    extra_args: Sequence[str] = (),
) -> list[str]:
    """The `lerobot-train` command line (without the program name) that this benchmark reproduces."""
    args = [
        "--policy.type=rise2",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        "--env_eval_freq=0",
        f"--batch_size={batch_size}",
        "--num_workers=0",
        f"--seed={seed}",
    ]
    if output_dir is not None:
        args.append(f"--output_dir={output_dir}")
    return [*args, *preset_args(preset), *extra_args]


@dataclass
class TrainingSetup:
    """Everything `lerobot-train` builds before its loop, built by LeRobot's own factories."""

    cfg: Any  # lerobot.configs.train.TrainPipelineConfig
    dataset: Any  # LeRobotDataset
    policy: Any  # RISE2Policy (possibly wrapped by accelerate)
    preprocessor: Callable[[dict[str, Any]], dict[str, Any]]
    postprocessor: Callable[[Any], Any]
    optimizer: Any
    lr_scheduler: Any
    accelerator: Any
    dataloader: Any
    device: torch.device

    @property
    def unwrapped(self) -> Any:
        """The `RISE2Policy` itself."""
        return self.accelerator.unwrap_model(self.policy, keep_fp32_wrapper=True)


def check_dataset(root: str | Path) -> Path:
    """`root` if it holds a LeRobot dataset (meta/info.json), else `DatasetMissingError`."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        hint = " (convert the sample first: make adapt)" if root.name == "sample" else ""
        raise DatasetMissingError(f"{root}: no LeRobot dataset here (meta/info.json missing){hint}")
    return root


def build_training(train_args: Sequence[str]) -> TrainingSetup:
    """Parse `train_args` as `lerobot-train` does and build dataset, policy, processors, optimizer, loader."""
    import draccus
    from accelerate import Accelerator
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import EpisodeAwareSampler
    from lerobot.datasets.factory import make_train_eval_datasets
    from lerobot.optim.factory import make_optimizer_and_scheduler
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_train import _dataloader_worker_kwargs
    from lerobot.utils.collate import lerobot_collate_fn
    from lerobot.utils.import_utils import register_third_party_plugins
    from lerobot.utils.random_utils import set_seed

    register_third_party_plugins()
    cfg = draccus.parse(config_class=TrainPipelineConfig, args=list(train_args))
    cfg.validate()
    accelerator = Accelerator(step_scheduler_with_optimizer=False, cpu=cfg.policy.device == "cpu")
    if cfg.seed is not None:
        set_seed(cfg.seed, accelerator=accelerator)
    device = accelerator.device
    dataset, _ = make_train_eval_datasets(cfg)
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta, rename_map=cfg.rename_map)
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg.policy, pretrained_path=None, dataset_stats=dataset.meta.stats
    )
    optimizer, lr_scheduler = make_optimizer_and_scheduler(cfg, policy)
    sampler = EpisodeAwareSampler(
        dataset.meta.episodes["dataset_from_index"],
        dataset.meta.episodes["dataset_to_index"],
        episode_indices_to_use=dataset.episodes,
        drop_n_last_frames=getattr(cfg.policy, "drop_n_last_frames", 0),
        shuffle=True,
        seed=cfg.seed if cfg.seed is not None else 0,
        absolute_to_relative_idx=dataset.absolute_to_relative_idx,
    )
    dataloader = torch.utils.data.DataLoader(
        dataset,
        num_workers=cfg.num_workers,
        batch_size=cfg.batch_size,
        sampler=sampler,
        pin_memory=device.type == "cuda",
        drop_last=False,
        collate_fn=lerobot_collate_fn if dataset.meta.has_language_columns else None,
        **_dataloader_worker_kwargs(cfg),
    )
    policy, optimizer, dataloader, lr_scheduler = accelerator.prepare(policy, optimizer, dataloader, lr_scheduler)
    return TrainingSetup(
        cfg, dataset, policy, preprocessor, postprocessor, optimizer, lr_scheduler, accelerator, dataloader, device
    )


# --------------------------------------------------------------------------------------------- measurements
def peak_rss_gib() -> float:
    """Peak resident set size of this process so far (Linux reports `ru_maxrss` in KiB, macOS in bytes)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / GIB if sys.platform == "darwin" else rss / 2**20


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _cuda_peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / GIB if device.type == "cuda" else None


def _observation(item: dict[str, Any]) -> dict[str, Any]:
    """One dataset item as a robot loop hands it to the pre-processor: batch-1 observations + task."""
    obs: dict[str, Any] = {
        k: v.unsqueeze(0) for k, v in item.items() if isinstance(v, torch.Tensor) and k.startswith("observation.")
    }
    obs["task"] = [item.get("task", "")]
    return obs


def _summary(values: list[float]) -> dict[str, float]:
    return {
        "mean": statistics.fmean(values),
        "median": statistics.median(values),
        "min": min(values),
        "max": max(values),
    }


def bench_inference(setup: TrainingSetup, chunks: int = 5) -> dict[str, Any]:
    """`select_action` latency at batch 1: new-chunk calls (after `reset()`) and calls served from the queue.

    One untimed new chunk first (lazy initialisation, allocator warm-up); during it the diffusion head's
    forward calls are counted. Then `chunks` frames spread over the dataset: for each, `reset()`, one timed
    new-chunk call, then every remaining queued call of that chunk (`n_action_steps - 1`) timed.
    """
    policy = setup.unwrapped
    pre, post, device = setup.preprocessor, setup.postprocessor, setup.device
    n = len(setup.dataset)
    idx = [round(i * (n - 1) / max(chunks, 1)) for i in range(chunks + 1)]
    frames = [_observation(setup.dataset[i]) for i in idx]
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    policy.eval()
    calls = 0

    def _count(*_: Any) -> None:
        nonlocal calls
        calls += 1

    hook = policy.model.head.register_forward_hook(_count)
    try:
        with torch.no_grad():
            policy.reset()
            post(policy.select_action(pre(frames[0])))
    finally:
        hook.remove()
    _sync(device)
    new_ms: list[float] = []
    queued_ms: list[float] = []
    with torch.no_grad():
        for obs in frames[1:]:
            policy.reset()
            t0 = time.perf_counter()
            post(policy.select_action(pre(obs)))
            _sync(device)
            new_ms.append((time.perf_counter() - t0) * 1e3)
            for _ in range(policy.config.n_action_steps - 1):
                t0 = time.perf_counter()
                post(policy.select_action(pre(obs)))
                _sync(device)
                queued_ms.append((time.perf_counter() - t0) * 1e3)
    cfg = policy.config
    out: dict[str, Any] = {
        "batch_size": 1,
        "new_chunk_ms": _summary(new_ms)["mean"],
        "new_chunk_ms_stats": _summary(new_ms),
        "new_chunk_calls": len(new_ms),
        "denoising_iterations": calls,
        "num_inference_steps": cfg.num_inference_steps,
        "num_train_timesteps": cfg.num_train_timesteps,
        "horizon": cfg.horizon,
        "n_action_steps": cfg.n_action_steps,
        "tokens_per_sample": float(policy.model.last_stats.get("num_tokens", float("nan"))),
        "voxels_per_sample": float(policy.model.last_stats.get("num_voxels", float("nan"))),
        "peak_rss_gib": peak_rss_gib(),
    }
    if queued_ms:
        out["queued_ms"] = _summary(queued_ms)["mean"]
        out["queued_ms_stats"] = _summary(queued_ms)
        out["queued_calls"] = len(queued_ms)
        k = cfg.n_action_steps
        out["per_action_ms"] = (out["new_chunk_ms"] + (k - 1) * out["queued_ms"]) / k
    cuda_peak = _cuda_peak_gib(device)
    out["peak_mem_gib"] = cuda_peak if cuda_peak is not None else out["peak_rss_gib"]
    return out


def _batches(setup: TrainingSetup) -> Iterator[dict[str, Any]]:
    """Training batches exactly as `lerobot-train`'s loop prepares them (uint8 cameras -> [0,1], pre-processor)."""
    from lerobot.utils.utils import cycle

    for batch in cycle(setup.dataloader):
        for key in setup.dataset.meta.camera_keys:
            if key in batch and batch[key].dtype == torch.uint8:
                batch[key] = batch[key].to(dtype=torch.float32) / 255.0
        yield setup.preprocessor(batch)


def bench_training(setup: TrainingSetup, steps: int = 5, warmup_steps: int = 1) -> dict[str, Any]:
    """Seconds per optimiser step (LeRobot's `update_policy`), after `warmup_steps` untimed steps."""
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    device = setup.device
    meters = {
        "loss": AverageMeter("loss", ":.3f"),
        "grad_norm": AverageMeter("grdn", ":.3f"),
        "lr": AverageMeter("lr", ":0.1e"),
        "update_s": AverageMeter("updt_s", ":.3f"),
        "dataloading_s": AverageMeter("data_s", ":.3f"),
    }
    if torch.cuda.is_available():  # update_policy records it whenever CUDA exists, as lerobot-train expects
        meters["gpu_mem_gb"] = AverageMeter("mem_gb", ":.2f")
    tracker = MetricsTracker(
        setup.cfg.batch_size,
        setup.dataset.num_frames,
        setup.dataset.num_episodes,
        meters,
        initial_step=0,
        accelerator=setup.accelerator,
    )
    batches = _batches(setup)
    step_s: list[float] = []
    data_s: list[float] = []
    losses: list[float] = []
    cuda_peak = 0.0
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for i in range(warmup_steps + steps):
        t0 = time.perf_counter()
        batch = next(batches)
        _sync(device)
        t1 = time.perf_counter()
        tracker, _ = update_policy(
            tracker,
            setup.policy,
            batch,
            setup.optimizer,
            setup.cfg.optimizer.grad_clip_norm,
            accelerator=setup.accelerator,
            lr_scheduler=setup.lr_scheduler,
        )
        _sync(device)
        t2 = time.perf_counter()
        if device.type == "cuda":  # update_policy resets the peak statistics at every step
            cuda_peak = max(cuda_peak, torch.cuda.max_memory_allocated(device) / GIB)
        losses.append(float(tracker.loss.val))
        if i >= warmup_steps:
            data_s.append(t1 - t0)
            step_s.append(t2 - t1)
    stats = _summary(step_s)
    out: dict[str, Any] = {
        "batch_size": setup.cfg.batch_size,
        "steps": steps,
        "warmup_steps": warmup_steps,
        "step_s": stats["mean"],
        "step_s_stats": stats,
        "step_s_each": step_s,
        "samples_per_s": setup.cfg.batch_size / stats["mean"],
        "data_s": statistics.fmean(data_s),
        "loss_first": losses[0],
        "loss_last": losses[-1],
        "grad_clip_norm": setup.cfg.optimizer.grad_clip_norm,
        "peak_rss_gib": peak_rss_gib(),
    }
    out["peak_mem_gib"] = cuda_peak if device.type == "cuda" else out["peak_rss_gib"]
    return out


def parameter_counts(policy: torch.nn.Module) -> dict[str, Any]:
    """Total and trainable parameters of the policy and of each RISE-2 sub-network."""
    model = policy.model
    per_module = {
        name: {
            "total": sum(p.numel() for p in mod.parameters()),
            "trainable": sum(p.numel() for p in mod.parameters() if p.requires_grad),
        }
        for name, mod in model.named_children()
    }
    return {
        "total": sum(p.numel() for p in policy.parameters()),
        "trainable": sum(p.numel() for p in policy.parameters() if p.requires_grad),
        "per_module": per_module,
    }


def device_name(device: torch.device) -> str:
    """A human-readable name of the device the benchmark ran on."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return cpu


def run_bench(
    dataset_root: str | Path = "outputs/sample",
    *,
    batch_size: int = 8,
    steps: int = 5,
    warmup_steps: int = 1,
    chunks: int = 5,
    device: str = "auto",
    preset: str = "light",
    threads: int = 1,
    repo_id: str = "local/sample",
    seed: int = 1000,
    extra_args: Sequence[str] = (),
    json_path: str | Path | None = None,
) -> dict[str, Any]:
    """Build RISE-2 as `lerobot-train` would, measure inference then training; return (and write) the numbers.

    `threads` > 0 sets `torch.set_num_threads` (1 by default: the shared-CPU setting that `make
    compare-policies` uses); 0 leaves torch's default.
    """
    root = check_dataset(dataset_root)
    if threads > 0:
        torch.set_num_threads(threads)
    dev = resolve_device(device)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rise2-bench-") as tmp:
        # lerobot-train's config validation wants an output folder that does not exist yet; nothing is written.
        args = lerobot_train_args(
            root,
            repo_id=repo_id,
            batch_size=batch_size,
            device=dev,
            preset=preset,
            seed=seed,
            output_dir=Path(tmp) / "train",
            extra_args=extra_args,
        )
        t0 = time.perf_counter()
        setup = build_training(args)
        build_s = time.perf_counter() - t0
        rss_built = peak_rss_gib()
        inference = bench_inference(setup, chunks=chunks)
        training = bench_training(setup, steps=steps, warmup_steps=warmup_steps)
    policy = setup.unwrapped
    pcfg = policy.config
    result: dict[str, Any] = {
        "policy": "rise2",
        "preset": preset,
        "dataset_root": str(root),
        "dataset_frames": int(setup.dataset.num_frames),
        "device": str(setup.device),
        "device_name": device_name(setup.device),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "memory_kind": "cuda_max_memory_allocated" if setup.device.type == "cuda" else "ru_maxrss",
        "train": training,
        "inference": inference,
        "params": parameter_counts(policy),
        "model": {
            "dense_backbone": pcfg.dense_backbone,
            "dense_finetune": pcfg.resolved_dense_finetune,
            "image_resize_wh": list(pcfg.resolved_image_resize_wh),
            "depth_resize_wh": list(pcfg.depth_resize_wh),
            "voxel_size_m": pcfg.voxel_size_m,
            "d_model": pcfg.d_model,
            "unet_down_dims": list(pcfg.unet_down_dims),
        },
        "build_s": build_s,
        "rss_after_build_gib": rss_built,
        "wall_s": time.perf_counter() - t_start,
        "lerobot_train_args": [a for a in args if not a.startswith("--output_dir=")],
    }
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def format_result(r: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    tr, inf, par = r["train"], r["inference"], r["params"]
    mem = "GiB max allocated" if r["memory_kind"] != "ru_maxrss" else "GiB peak RSS"
    lines = [
        f"RISE-2 ({r['preset']} preset) on {r['device']} ({r['device_name']}), {r['torch_threads']} torch thread(s)",
        f"  train      {tr['step_s']:.3f} s/step at batch {tr['batch_size']} (mean of {tr['steps']}, "
        f"min {tr['step_s_stats']['min']:.3f}, max {tr['step_s_stats']['max']:.3f}; data {tr['data_s']:.3f} s/batch), "
        f"{tr['peak_mem_gib']:.2f} {mem}",
        f"  inference  new chunk {inf['new_chunk_ms']:.1f} ms ({inf['denoising_iterations']} denoising iterations), "
        f"queued {inf.get('queued_ms', float('nan')):.3f} ms, {inf['peak_mem_gib']:.2f} {mem}",
        f"  parameters {par['total'] / 1e6:.2f} M ({par['trainable'] / 1e6:.2f} M trainable)",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code (2: no dataset at --dataset-root)."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Unknown --policy.* / --dataset.* arguments go to the lerobot-train parser (after the preset's).",
    )
    p.add_argument("--dataset-root", default="outputs/sample", help="converted LeRobot dataset (make adapt)")
    p.add_argument("--repo-id", default="local/sample")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--steps", type=int, default=5, help="timed optimiser steps (mean reported)")
    p.add_argument("--warmup-steps", type=int, default=1, help="untimed optimiser steps first")
    p.add_argument("--chunks", type=int, default=5, help="timed new-chunk select_action calls")
    p.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:1, ...")
    p.add_argument("--preset", default="light", choices=PRESETS, help="model size (see the module docstring)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--json", default="outputs/bench_rise2.json", help="output JSON ('' to skip)")
    a, extra = p.parse_known_args(argv)
    bad = [x for x in extra if not x.startswith(("--policy.", "--dataset."))]
    if bad:
        p.error(f"unrecognized arguments: {' '.join(bad)}")
    logging.basicConfig(level=logging.WARNING)
    try:
        res = run_bench(
            a.dataset_root,
            batch_size=a.batch_size,
            steps=a.steps,
            warmup_steps=a.warmup_steps,
            chunks=a.chunks,
            device=a.device,
            preset=a.preset,
            threads=a.threads,
            repo_id=a.repo_id,
            seed=a.seed,
            extra_args=extra,
            json_path=a.json or None,
        )
    except (DatasetMissingError, MissingBackboneWeightsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_result(res))
    if a.json:
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
