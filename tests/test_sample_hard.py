"""The hard sample (``python -m tools.sample --hard``): every case present, per-pixel truth consistent, determinism.

One ``--hard --short`` sample (2 episodes) is generated per module. The default sample's recordings
must not change with the hard cases: a one-episode default sample is hashed against the digests
taken before they were added (regenerate the constants only for a deliberate change of the default).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tools.sample import hard
from tools.sample.generate import generate_sample

pytestmark = pytest.mark.slow

DEFAULT_1EP_DIGESTS = {
    "recordings/session_000.mcap": "fb5e2efcacdbd2199a4347402a681225a15586a7ec4b402edec12c16a4927343",
    "reference.mcap": "ec0783f4a98128d3546c54aaa1bd4ea11f45c0db5ad82a3dc251c309f644a528",
}
"""sha256 of ``generate_sample(out, seed=0, n_episodes=1, short=True)`` before the hard sample existed."""
DEFAULT_1EP_NPZ_DIGESTS = {
    "robot_rgb": "871986c5a2cc01fa", "robot_depth_mm": "122aea2e5e1dfa9e", "robot_mask": "91356b7ac8ec974c",
    "human_mask": "0c11332803a4b8fc", "state": "ec9d19961d0eea1a", "stamps_ns": "9cb125ff4c6d6571",
}
"""sha256 prefixes of that sample's ground-truth arrays (the keys it had then)."""


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


@pytest.fixture(scope="module")
def hard_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("hard")
    generate_sample(out, seed=0, short=True, hard=True)
    return out


@pytest.fixture(scope="module")
def truth(hard_dir: Path) -> list[dict[str, np.ndarray]]:
    episodes = []
    for path in sorted((hard_dir / "ground_truth").glob("episode_*.npz")):
        with np.load(path) as z:
            episodes.append({k: z[k] for k in z.files})
    return episodes


def _touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def test_info_legends_and_counts(hard_dir: Path, truth: list[dict[str, np.ndarray]]) -> None:
    info = json.loads((hard_dir / "ground_truth" / "info.json").read_text())
    assert info["hard"] is True
    assert info["human_cases"] == hard.HUMAN_CASES and info["object_cases"] == hard.OBJECT_CASES
    assert info["sensor_model"]["rgb_blur_sigma_px"] > 0 and info["sensor_model"]["depth_flying_pixel_frac"] > 0
    for ep, gt in zip(info["episodes"], truth, strict=True):
        for name, code in hard.HUMAN_CASES.items():
            assert ep["human_case_pixels"][name]["pixels"] == int((gt["human_case"] == code).sum())
        assert ep["held_near_arm_frames"] > 0  # the held toy meets a forearm in the picture ...
        assert ep["held_near_depth_gap_m"] > 0.05  # ... but not in 3-D


def test_every_case_has_pixels(truth: list[dict[str, np.ndarray]]) -> None:
    for gt in truth:  # every case in every short episode
        hc, oc = gt["human_case"], gt["object_case"]
        assert set(np.unique(hc)) == {0, *hard.HUMAN_CASES.values()}
        assert set(np.unique(oc)) == {0, *hard.OBJECT_CASES.values()}
        assert hc.dtype == np.uint8 and oc.dtype == np.uint8 and hc.shape == gt["human_mask"].shape


def test_masks_consistent(truth: list[dict[str, np.ndarray]]) -> None:
    for gt in truth:
        assert np.array_equal(gt["human_mask"], gt["human_case"] > 0)
        assert np.array_equal(gt["object_mask"], gt["object_case"] > 0)
        assert not (gt["object_mask"] & gt["human_mask"]).any()
        assert not (gt["object_mask"] & gt["robot_mask"]).any()  # visible in the robot frame too
        assert gt["recorded_rgb"].shape == gt["robot_rgb"].shape and gt["recorded_rgb"].dtype == np.uint8


def test_border_hand_enters_from_border_unattached(truth: list[dict[str, np.ndarray]]) -> None:
    for gt in truth:
        free_frames = 0
        for hc in gt["human_case"]:
            hand = hc == hard.HUMAN_CASES["border_hand"]
            if not hand.any():
                continue
            assert _touches_border(hand)  # it always comes in from the edge
            _, labels = cv2.connectedComponents((hc > 0).view(np.uint8), connectivity=8)
            touching = np.unique(labels[hand])
            exo = (hc == hard.HUMAN_CASES["exo_arm"]) | (hc == hard.HUMAN_CASES["loose_sleeve"])
            free_frames += not np.isin(labels[exo], touching).any()
        assert free_frames >= 3


def test_geometry_hovers_and_rests() -> None:
    # the second person's arm stays above the table top; the pushed box's bottom face lies on it
    from tools.sample.generate import _RNG_HARD, _RNG_SCENE
    from tools.sample.scene import build_scene
    from tools.sample.seeds import seeded_rng as _rng
    from tools.sample.shapes import transformed

    scene = hard.with_pushed_object(build_scene(_rng(0, _RNG_SCENE)), _rng(0, _RNG_HARD))
    (verts, _), _ = hard.border_hand_mesh()
    box = next(o for o in scene.objects if o.name == hard.PUSHED_NAME)
    for k in range(3):
        ep = hard.plan_hard_episode(scene, 3.0, _rng(0, _RNG_HARD, k))
        shown = 0
        for tau in np.linspace(0.0, 3.0, 61):
            T = hard.border_hand_pose(ep, float(tau))
            if T is not None:
                shown += 1
                assert transformed((verts, None), T)[0][:, 2].min() > 0.08
            box_z = transformed(box.mesh, hard.pushed_pose(ep, float(tau)))[0][:, 2]
            assert abs(box_z.min()) < 1e-9
        assert 0.3 < shown / 61 < 0.95


def test_pushed_touches_border_and_moves(truth: list[dict[str, np.ndarray]]) -> None:
    for gt in truth:
        pushed = gt["object_case"] == hard.OBJECT_CASES["pushed"]
        assert any(_touches_border(m) for m in pushed)
        assert sum(_touches_border(m) for m in pushed) < len(pushed)  # it also slides in from the border
        rows = [np.nonzero(m)[0].mean() for m in pushed if m.any()]
        assert max(rows) - min(rows) > 20  # it slid across the table


def test_torso_and_sleeve_places(truth: list[dict[str, np.ndarray]]) -> None:
    for gt in truth:
        h, w = gt["human_case"].shape[1:]
        torso = gt["human_case"] == hard.HUMAN_CASES["torso_head"]
        assert torso.all(axis=0)[h - 1, 0]  # the bottom-left corner, always
        assert not torso[:, :, w // 2:].any()  # ... and only the left side
        assert len({_sha(m) for m in torso}) > 1  # it moves (breathing)
        sleeve = gt["human_case"] == hard.HUMAN_CASES["loose_sleeve"]
        assert sleeve.any(axis=(1, 2)).all()


def test_hard_is_deterministic(tmp_path: Path) -> None:
    for name in ("a", "b"):
        generate_sample(tmp_path / name, seed=3, n_episodes=1, short=True, hard=True)
    with np.load(tmp_path / "a" / "ground_truth" / "episode_0.npz") as za, \
            np.load(tmp_path / "b" / "ground_truth" / "episode_0.npz") as zb:
        assert za.files == zb.files and "human_case" in za.files
        for k in za.files:
            assert _sha(za[k]) == _sha(zb[k]), k
    for name in ("recordings/session_000.mcap", "reference.mcap"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_default_recordings_unchanged(tmp_path: Path) -> None:
    out = tmp_path / "default"
    generate_sample(out, seed=0, n_episodes=1, short=True)
    digests = {name: hashlib.sha256((out / name).read_bytes()).hexdigest() for name in DEFAULT_1EP_DIGESTS}
    assert digests == DEFAULT_1EP_DIGESTS
    with np.load(out / "ground_truth" / "episode_0.npz") as z:
        assert {k: _sha(z[k])[:16] for k in DEFAULT_1EP_NPZ_DIGESTS} == DEFAULT_1EP_NPZ_DIGESTS
        hc = z["human_case"]
        assert np.array_equal(z["human_mask"], hc > 0) and set(np.unique(hc)) == {0, hard.HUMAN_CASES["exo_arm"]}
        assert z["object_case"].max() == hard.OBJECT_CASES["held"] and z["recorded_rgb"].shape[-1] == 3
    info = json.loads((out / "ground_truth" / "info.json").read_text())
    assert info["hard"] is False and info["human_cases"] == hard.HUMAN_CASES


def test_hard_teleop_matches_robot_domain(tmp_path: Path, hard_dir: Path,
                                          truth: list[dict[str, np.ndarray]]) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from schemas.features import KEY_RGB
    from tools.sample.generate import TELEOP_REPO_ID

    out = tmp_path / "teleop"
    generate_sample(out, seed=0, n_episodes=1, short=True, mode="teleop", hard=True)
    meta = json.loads((out / "meta" / "airexo.json").read_text())
    assert meta["provenance"]["config"]["hard"] is True
    ds = LeRobotDataset(TELEOP_REPO_ID, root=out)
    first = (ds[0][KEY_RGB].numpy().transpose(1, 2, 0) * 255).astype(np.float32)
    # frame 0 of both is the episode's start (within a camera-jitter of ms): same scene, pushed box included
    truth_rgb = truth[0]["robot_rgb"][0].astype(np.float32)
    pushed = truth[0]["object_case"][0] == hard.OBJECT_CASES["pushed"]
    assert pushed.sum() > 100
    assert np.abs(first - truth_rgb).mean() < 8.0
    assert np.abs(first[pushed] - truth_rgb[pushed]).mean() < 15.0
