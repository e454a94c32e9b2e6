"""observation.state to 0.1 mm: the pipeline's own accuracy, with the sample's encoders ideal (no 12-bit ticks).

tests/test_sample_end_to_end.py checks the realistic sample within the quantisation bound (~1.2 mm);
here the readings are continuous, so what is left is the pipeline: pairing, interpolation of the
~100 Hz readings at each colour stamp, the mapping, FK and float32 storage.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas.features import KEY_STATE

pytestmark = pytest.mark.slow


def test_state_within_a_tenth_of_a_millimetre_with_ideal_encoders(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    from pipeline.cli import main as pipeline_main
    from tools.sample.generate import generate_sample

    generate_sample(tmp_path / "rec", seed=0, n_episodes=1, short=True, ideal_encoders=True)
    out = tmp_path / "out"
    assert pipeline_main(["adapt", str(tmp_path / "rec"), str(out), "--visual", "passthrough", "--workers", "0",
                          "--no-qa", "--quiet"]) == 0
    table = pq.read_table(sorted((out / "data").rglob("*.parquet")))
    state = np.stack(table[KEY_STATE].to_numpy(zero_copy_only=False)).astype(np.float64)
    gt = np.load(tmp_path / "rec" / "ground_truth" / "episode_0.npz")["state"]
    assert state.shape == gt.shape
    for arm in range(state.shape[1] // 10):
        base = 10 * arm
        err_m = np.linalg.norm(state[:, base:base + 3] - gt[:, base:base + 3], axis=1)
        assert err_m.max() < 1e-4, (arm, err_m.max())  # measured 0.053 mm
        assert np.abs(state[:, base + 3:base + 9] - gt[:, base + 3:base + 9]).max() < 2e-4  # measured 4.5e-5
        assert np.abs(state[:, base + 9] - gt[:, base + 9]).max() < 1e-4  # gripper, m; measured 3e-5
