"""Issue 12 item 3: a process running only the classical chain stays light.

One episode of the short sample through ingest -> encoder_to_pose -> filter -> visual (``adapt``, the
classical adaptor) in a fresh process, as a dask worker runs it: it must import neither torch nor
LeRobot's training stack (the learned backends load them when configured; the LeRobot writer is the
driver's), and its peak RSS stays far under the 800 MB target (torch alone is ~490 MB).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "pytorch_kinematics", "lerobot", "diffusers", "transformers", "accelerate", "torchvision",
         "stages.write", "render.diffusion")
WORKER_PEAK_RSS_MB = 800

WORKER = """
import json, sys
import pipeline.registry, pipeline.resources
from pipeline.executor import peak_rss_mb
import stages.ingest, stages.encoder_to_pose, stages.filter, stages.visual
from pipeline.episode import episode_context, run_episode_stages, scan_sources

ctx = episode_context(sys.argv[1], options={"visual": "adapt"})
out = run_episode_stages(ctx, next(iter(scan_sources(ctx))), upto="visual")
print(json.dumps({"stages": list(out), "frames": int(out["visual"].rgb.shape[0]),
                  "loaded": [m for m in json.loads(sys.argv[2]) if m in sys.modules],
                  "peak_rss_mb": peak_rss_mb()}))  # VmHWM: this program's own, not the parent's at the fork
"""


@pytest.fixture(scope="module")
def short_recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tools.sample.generate import generate_sample

    root = tmp_path_factory.mktemp("memory_sample") / "recorded"
    generate_sample(root, seed=0, short=True)
    return root


@pytest.mark.slow
def test_a_classical_episode_imports_no_torch_and_stays_light(short_recorded: Path) -> None:
    proc = subprocess.run([sys.executable, "-c", WORKER, str(short_recorded), json.dumps(HEAVY)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["stages"] == ["ingest", "encoder_to_pose", "filter", "visual"] and result["frames"] > 0
    assert result["loaded"] == [], result
    assert 50 < result["peak_rss_mb"] < WORKER_PEAK_RSS_MB, result
