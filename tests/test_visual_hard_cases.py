"""The image adaptor on the hard sample (``python -m tools.sample --hard --short``), case by case, against its truth.

Each case of the sample has a test that fails if that case's human pixels survive the mask, or its
object is erased: a hand entering at the border with its exoskeleton out of frame, a torso and head
at the corner, a loose sleeve beyond the exoskeleton, the operator's arms (skin and cloth close to
the table and wall colours), a held object crossing a forearm, an object pushed to the image border.
The masks are the ones the chain hands the inpainter (``VisualEpisode.human_mask``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

# share of a human case's true pixels the mask may leave (the contact band of a surface touching the
# scene and 1-px rims are ambiguous in depth); measured on this sample: at most ~0.003 (sleeve)
HUMAN_LEFT_MAX = 0.005
# share of a case's true object pixels the mask may take: the rim a forearm's dilation and stereo
# shadow take from a partly hidden toy. The held toy shows only as a sliver ~10 px wide beside the
# forearm that hides the rest of it, and that 1-2 px boundary (blurred, flying depth) is ~20 % of
# it (measured 19 %); an erased held object would be ~100 %
OBJECT_MASKED_MAX = {"toy": 0.05, "held": 0.3, "pushed": 0.01}


@pytest.fixture(scope="module")
def hard_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The short hard sample, adapted in process: per episode the masks and the aligned truth."""
    from kinematics.chain import arm_joint_lower_rad
    from pipeline.dag import RunContext
    from pipeline.registry import adapt_ingested
    from schemas.calibration import load_calibration
    from schemas.config import DatasetPaths, load_dataset_config
    from stages.depth_adapt import reference_scene
    from stages.ingest import ingest_episode, read_reference, scan_episodes
    from stages.visual import VisualConfig
    from tools.fidelity.evaluate import align_monotone, ground_truth_files
    from tools.sample.generate import generate_sample

    root = Path(tmp_path_factory.mktemp("hard_sample"))
    generate_sample(root, seed=0, short=True, hard=True)
    paths = DatasetPaths(root)
    config = load_dataset_config(paths.dataset_yaml)
    calibration = load_calibration(paths.calibration_yaml)
    depth, rgb = read_reference(paths.reference_mcap, with_color=True)
    reference = reference_scene(depth, rgb)
    spans = [s for f in paths.recordings() for s in scan_episodes(f)]
    info = __import__("json").loads((paths.ground_truth_dir / "info.json").read_text())
    episodes = []
    for span, gt_file in zip(spans, ground_truth_files(root), strict=True):
        ep = ingest_episode(span, config, calibration,
                            arm_joint_lower_rad(config.robot_urdf, {a: s.joints for a, s in config.arms.items()}))
        gt = np.load(gt_file)
        joints = np.concatenate([np.concatenate([ep.joints_rad[a], ep.gripper_width_m[a][:, None]], axis=1)
                                 for a in config.arm_names], axis=1)
        frames = align_monotone(joints, gt["joints"].astype(np.float64))
        vis = adapt_ingested(RunContext(root, config, calibration), ep, VisualConfig(), reference)
        episodes.append({"mask": vis.human_mask, "uncertain": vis.uncertain_mask,
                         "human_case": gt["human_case"][frames], "object_case": gt["object_case"][frames]})
    return {"episodes": episodes, "human_cases": info["human_cases"], "object_cases": info["object_cases"]}


def _share(run: dict, kind: str, case: str, masked: bool) -> tuple[float, int]:
    """Share of a case's true pixels (``kind``: ``human`` or ``object``) that the mask takes (``masked``)
    or leaves, and the case's pixel count over the episodes."""
    code = run[f"{kind}_cases"][case]
    hits = total = 0
    for ep in run["episodes"]:
        sel = ep[f"{kind}_case"] == code
        total += int(sel.sum())
        hits += int((sel & (ep["mask"] if masked else ~ep["mask"])).sum())
    return hits / max(total, 1), total


@pytest.mark.parametrize("case", ["border_hand", "torso_head", "loose_sleeve", "exo_arm"])
def test_every_human_case_is_removed(hard_run: dict, case: str) -> None:
    left, total = _share(hard_run, "human", case, masked=False)
    assert total > 10_000, f"the sample has too few {case} pixels to test"
    assert left <= HUMAN_LEFT_MAX, f"{case}: {left:.4%} of {total} true human pixels left unmasked"


@pytest.mark.parametrize("case", ["toy", "held", "pushed"])
def test_every_object_case_is_kept(hard_run: dict, case: str) -> None:
    masked, total = _share(hard_run, "object", case, masked=True)
    assert total > 1_000, f"the sample has too few {case} pixels to test"
    assert masked <= OBJECT_MASKED_MAX[case], f"{case}: {masked:.2%} of {total} true object pixels masked"


def test_pushed_object_at_the_border_is_reported_unsure(hard_run: dict) -> None:
    """The pushed box rests against the image border, where an entering hand would look alike: the
    adaptor keeps it and says it is unsure (so a user without ground truth can check it)."""
    code = hard_run["object_cases"]["pushed"]
    flagged = total = 0
    for ep in hard_run["episodes"]:
        sel = ep["object_case"] == code
        at_border = sel[:, -1, :].any(axis=1) | sel[:, :, 0].any(axis=1) | sel[:, :, -1].any(axis=1)
        sel = sel & at_border[:, None, None]
        total += int(sel.sum())
        flagged += int((sel & ep["uncertain"]).sum())
    assert total > 0
    assert flagged / total > 0.5
