"""bench.py: the benchmark runs on a tiny model and reports positive finite numbers under the documented keys.

No timing thresholds: speed and memory targets live in `make bench`, not in unit tests.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from lerobot_policy_rise2.bench import lerobot_train_args, main, run_bench

TRAIN_KEYS = ("step_s", "samples_per_s", "data_s", "peak_mem_gib", "peak_rss_gib", "loss_first", "loss_last")
INFERENCE_KEYS = ("new_chunk_ms", "queued_ms", "per_action_ms", "peak_mem_gib", "peak_rss_gib", "tokens_per_sample")


def _positive_finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_bench_tiny_reports_positive_finite_numbers(synth_root: Path, tmp_path: Path):
    out = tmp_path / "bench_rise2.json"
    res = run_bench(
        synth_root,
        repo_id="local/rise2_synth",
        preset="tiny",
        batch_size=2,
        steps=1,
        chunks=1,
        device="cpu",
        json_path=out,
    )
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert res["device"] == "cpu" and res["device_name"] and res["torch_threads"] == 1
    assert res["memory_kind"] == "ru_maxrss"
    train, inf = res["train"], res["inference"]
    for key in TRAIN_KEYS:
        assert _positive_finite(train[key]), (key, train[key])
    for key in INFERENCE_KEYS:
        assert _positive_finite(inf[key]), (key, inf[key])
    assert train["batch_size"] == 2 and train["steps"] == 1 and len(train["step_s_each"]) == 1
    assert all(_positive_finite(v) for v in train["step_s_stats"].values())
    # The denoising loop really ran the configured number of DDIM iterations (TINY: 5).
    assert inf["denoising_iterations"] == inf["num_inference_steps"] == 5
    assert inf["queued_calls"] == inf["n_action_steps"] - 1
    params = res["params"]
    assert params["total"] >= params["trainable"] > 0
    assert sum(m["total"] for m in params["per_module"].values()) == params["total"]
    assert {"sparse_encoder", "dense_encoder", "aligner", "transformer", "head"} <= set(params["per_module"])
    assert "--policy.type=rise2" in res["lerobot_train_args"]


def test_bench_args_follow_lerobot_train_and_extras_win():
    args = lerobot_train_args("outputs/sample", preset="light", extra_args=["--policy.voxel_size_m=0.02"])
    assert args[0] == "--policy.type=rise2" and "--dataset.root=outputs/sample" in args
    voxel = [a for a in args if a.startswith("--policy.voxel_size_m=")]
    assert voxel[-1] == "--policy.voxel_size_m=0.02" and len(voxel) == 2  # draccus: the last one wins


def test_bench_missing_dataset_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    missing = tmp_path / "sample"
    assert main(["--dataset-root", str(missing), "--json", ""]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(missing) in err and "make adapt" in err
