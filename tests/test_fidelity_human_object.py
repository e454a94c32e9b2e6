"""Human-left / object-kept fidelity metrics with hand-computed answers, per case, and the multi-scene report."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tools.fidelity.__main__ import _json_safe, format_table, with_targets_met
from tools.fidelity.evaluate import case_legends, evaluate_visual, frame_truth
from tools.fidelity.metrics import (
    HUMAN_DISTINCT_DIST,
    OBJECT_KEPT_DIST,
    TARGETS,
    FidelityAccumulator,
    codec_space,
    depth_noise_k,
    meets,
    object_depth_tol_mm,
)

HUMAN_LEGEND = {"exo_arm": 1, "border_hand": 2, "torso_head": 3, "loose_sleeve": 4}
OBJECT_LEGEND = {"toy": 1, "held": 2, "pushed": 3}
TRUTH, HUMAN = 100, 200
"""Grey levels of the true (robot-domain) frame and of the recorded human: 100 apart in luma, grey has no chroma."""


def _frame() -> dict[str, np.ndarray]:
    """One 3x4 frame, pixel by pixel (row, col):

    row 0, human exo_arm (1):  (0,0) left as human, (0,1) inpainted, (0,2) indistinct (recorded ~ truth),
                               (0,3) under the true robot (excluded, though it shows the human)
    row 1, human border_hand (2): (1,0) left (a bit off the recorded colour), (1,1) inpainted,
                               (1,2) exactly halfway (not left: the test is strict), (1,3) nothing,
                               (1,4) a bright magenta nearer the recorded grey than the truth, but neither
                               (wrong content: "other", not left)
    row 2, objects: (2,0) toy kept (5 levels off), (2,1) toy erased (50 off, and the depth of the table
                    40 mm behind), (2,2) held kept, (2,3) held under the true robot (excluded, though erased)
    depth: 1000 mm everywhere in truth and adapted frame but (2,1); too few pixels for a noise estimate, so
    the object depth tolerance is its 2 mm floor
    """
    h, w = 3, 5
    truth = np.full((h, w, 3), TRUTH, np.uint8)
    recorded = truth.copy()
    adapted = truth.copy()
    human_case = np.zeros((h, w), np.uint8)
    object_case = np.zeros((h, w), np.uint8)
    robot = np.zeros((h, w), bool)
    human_case[0, :] = 1
    human_case[0, 4] = 0
    human_case[1, [0, 1, 2, 4]] = 2
    recorded[0, [0, 1, 3]] = HUMAN
    recorded[1, [0, 1, 2, 4]] = HUMAN
    recorded[0, 2] = TRUTH + 5  # 5 from the truth: cannot be told apart
    robot[0, 3] = True
    adapted[0, 0] = HUMAN  # left
    adapted[0, 1] = TRUTH + 2  # inpainted, slightly off
    adapted[0, 2] = TRUTH + 5  # indistinct: whatever it shows, it is neither left nor removed
    adapted[0, 3] = HUMAN  # the true robot is there: not judged here
    adapted[1, 0] = HUMAN - 10  # left, with coding error
    adapted[1, 1] = TRUTH  # inpainted exactly
    adapted[1, 2] = (TRUTH + HUMAN) // 2  # equidistant: not "nearer the human"
    adapted[1, 4] = (255, 150, 255)  # luma 193 (nearer 200 than 100), chroma 56 off the grey line
    object_case[2, :2] = 1
    object_case[2, 2:4] = 2
    robot[2, 3] = True
    adapted[2, 0, 0] = TRUTH + 5
    adapted[2, 1] = TRUTH + 50
    adapted[2, 3] = TRUTH + 80
    true_depth = np.full((h, w), 1000, np.uint16)
    depth = true_depth.copy()
    depth[2, 1] = 1040
    return {"rgb": adapted, "truth": truth, "recorded": recorded, "human_case": human_case,
            "object_case": object_case, "robot": robot, "depth": depth, "true_depth": true_depth}


def _exact(**legends: dict[str, int]) -> FidelityAccumulator:
    """An accumulator without the chroma low-pass: on these few-pixel frames it would blur everything."""
    return FidelityAccumulator(chroma_sigma_px=0.0, **legends)


def _add(acc: FidelityAccumulator, f: dict[str, np.ndarray], new_keys: bool = True) -> None:
    extra = {"recorded_rgb": f["recorded"], "human_case": f["human_case"], "object_case": f["object_case"]}
    acc.add(f["rgb"], f["truth"], f["human_case"] > 0, f["robot"], f["robot"], f["depth"], f["true_depth"],
            **(extra if new_keys else {}))


def test_thresholds_leave_room_for_noise() -> None:
    # the human test is a midpoint test: it needs the two candidates at least twice the noise apart
    assert HUMAN_DISTINCT_DIST >= 2 * OBJECT_KEPT_DIST


def _chroma_420(rgb: np.ndarray) -> np.ndarray:
    """A 4:2:0 round trip (chroma averaged over 2x2 blocks, then repeated), as JPEG and video coding do."""
    import cv2

    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb)
    h, w = rgb.shape[:2]
    for c in (1, 2):
        small = cv2.resize(ycc[..., c], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        ycc[..., c] = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)


def test_object_kept_tolerates_chroma_subsampling_not_erasure() -> None:
    truth = np.zeros((16, 16, 3), np.uint8)
    truth[:] = (150, 110, 70)  # wood
    object_case = np.zeros((16, 16), np.uint8)
    object_case[4:11, 3:10] = 1  # a blue toy, odd-placed so its edges split 2x2 chroma blocks
    truth[object_case > 0] = (40, 60, 200)
    coded = _chroma_420(truth)
    err_rgb = np.linalg.norm(coded.astype(float) - truth, axis=-1)
    assert err_rgb[object_case > 0].max() > 2 * OBJECT_KEPT_DIST  # plain RGB would call the rim erased
    far = np.linalg.norm(codec_space(coded) - codec_space(truth), axis=-1)
    assert far.max() < OBJECT_KEPT_DIST
    no_robot = np.zeros((16, 16), bool)
    true_depth = np.full((16, 16), 1000, np.uint16)
    true_depth[object_case > 0] = 960  # the toy stands 40 mm in front of the table
    kept = FidelityAccumulator()
    kept.add(coded, truth, no_robot, None, no_robot, true_depth, true_depth, object_case=object_case)
    assert kept.summary()["object_kept_frac"] == 1.0 and kept.summary()["object_kept_depth_px"] == 0
    erased = truth.copy()
    erased[object_case > 0] = (150, 110, 70)  # inpainted with the table: its colour and its depth
    gone = FidelityAccumulator()
    gone.add(erased, truth, no_robot, None, no_robot, np.full((16, 16), 1000, np.uint16), true_depth,
             object_case=object_case)
    assert gone.summary()["object_kept_frac"] == 0.0


def _object_depth_frame() -> dict[str, np.ndarray]:
    """A 20x20 frame, wood 1 m away with noise of exactly +-4 mm (k = 4 / 0.6745 mm/m^2: the 3-sigma tolerance
    is 3 * 4 / 0.6745 = 17.79 mm at 1 m, x4 at 2 m), a few flying pixels (+500 mm: outside the noise window,
    not noise) and object pixels in row 0 (surface 1 m away, the table 40 mm behind it), each (colour,
    adapted depth - true depth):

    (0,0) blurred rim (colour halfway to the table), +10 mm: kept by depth
    (0,1) blurred rim, +17 mm: kept by depth (17 <= 17.79)
    (0,2) blurred rim, +18 mm: not kept (18 > 17.79)
    (0,3) erased: the table's colour and depth (40 mm behind the object): not kept
    (0,4) blurred rim, depth hole (0): not kept (a hole says nothing)
    (0,5) colour right, depth hole: kept by colour
    (0,6) blurred rim 2 m away, +50 mm: kept by depth (tolerance 4 * 17.79 = 71.2 mm there)
    (0,7) under the true robot: excluded
    and a human pixel (1,0) whose wrong depth (+300) must not enter the noise estimate.
    """
    h = w = 20
    table, toy = (150, 110, 70), (40, 60, 200)
    truth = np.zeros((h, w, 3), np.uint8)
    truth[:] = table
    true_depth = np.full((h, w), 1000, np.int32)
    noise = np.where(np.indices((h, w)).sum(axis=0) % 2 == 0, 4, -4)
    depth = true_depth + noise
    depth[5, 0:6] += 500  # flying pixels
    object_case = np.zeros((h, w), np.uint8)
    object_case[0, :8] = 1
    truth[0, :8] = toy
    true_depth[0, 6] = 2000
    adapted = truth.copy()
    rim = tuple((np.array(toy) + np.array(table)) // 2)
    adapted[0, [0, 1, 2, 4, 6]] = rim
    adapted[0, 3] = table
    depth[0, :8] = true_depth[0, :8] + np.array([10, 17, 18, 40, 0, 0, 50, 0])
    depth[0, [4, 5]] = 0
    robot = np.zeros((h, w), bool)
    robot[0, 7] = True
    region = np.zeros((h, w), bool)
    region[1, 0] = True
    depth[1, 0] += 300
    return {"rgb": adapted, "truth": truth, "depth": depth.astype(np.uint16),
            "true_depth": true_depth.astype(np.uint16), "object_case": object_case, "robot": robot,
            "region": region}


def test_depth_noise_k_by_hand() -> None:
    z = np.array([1.0, 1.0, 2.0, 2.0, 1.0])
    resid = np.array([4.0, -4.0, 16.0, -16.0, 500.0])  # |r| / z^2 = 4 each; 500 is outside the window
    assert math.isclose(depth_noise_k(resid, z, min_px=4), 4 / 0.6745)
    assert depth_noise_k(resid, z, min_px=5) == 0.0  # too few residuals: no estimate, the exact test


def test_object_kept_by_depth_by_hand() -> None:
    f = _object_depth_frame()
    scene = ~(f["region"] | f["robot"] | (f["object_case"] > 0))
    tol = object_depth_tol_mm(f["depth"], f["true_depth"], scene)
    assert math.isclose(tol[0, 0], 3 * 4 / 0.6745, rel_tol=1e-5)
    assert math.isclose(tol[0, 6], 3 * 4 / 0.6745 * 4, rel_tol=1e-5)
    acc = _exact(object_legend=OBJECT_LEGEND)
    acc.add(f["rgb"], f["truth"], f["region"], f["robot"], f["robot"], f["depth"], f["true_depth"],
            object_case=f["object_case"])
    s = acc.summary()
    assert s["object_px"] == 7
    # (0,5) by colour; (0,0), (0,1), (0,6) by depth; (0,2) 18 mm off, (0,3) erased, (0,4) a hole
    assert s["object_kept_px"] == 4 and s["object_kept_depth_px"] == 3
    toy = s["cases"]["object"]["toy"]
    assert toy["kept_px"] == 4 and toy["kept_depth_px"] == 3 and toy["object_kept_frac"] == 4 / 7
    # without the adapted depth, colour alone: only (0,5)
    colour_only = _exact()
    colour_only.add(f["rgb"], f["truth"], f["region"], f["robot"], f["robot"], None, f["true_depth"],
                    object_case=f["object_case"])
    assert colour_only.summary()["object_kept_px"] == 1 and colour_only.summary()["object_kept_depth_px"] == 0


def test_object_blurred_rim_kept_erased_object_not() -> None:
    """A sharp-truth toy seen through a blurring camera keeps every pixel; erased, it keeps none."""
    import cv2

    rng = np.random.default_rng(0)
    h, w = 40, 40
    truth = np.zeros((h, w, 3), np.uint8)
    truth[:] = (150, 110, 70)
    object_case = np.zeros((h, w), np.uint8)
    object_case[12:28, 10:30] = 1
    truth[object_case > 0] = (40, 60, 200)
    true_depth = np.full((h, w), 1200, np.int32)
    true_depth[object_case > 0] = 1150  # 50 mm in front of the table
    sigma_mm = 3.0 * 1.2**2  # 0.003 z^2 m, as the sample's sensor
    noisy = true_depth + np.round(sigma_mm * rng.standard_normal((h, w))).astype(np.int32)
    blurred = cv2.GaussianBlur(truth, (0, 0), 0.8)
    no = np.zeros((h, w), bool)
    colour = FidelityAccumulator()
    colour.add(blurred, truth, no, None, no, None, true_depth.astype(np.uint16), object_case=object_case)
    assert colour.summary()["object_kept_frac"] < 1.0  # the colour test alone fails the untouched rim
    acc = FidelityAccumulator()
    acc.add(blurred, truth, no, None, no, noisy.astype(np.uint16), true_depth.astype(np.uint16),
            object_case=object_case)
    assert acc.summary()["object_kept_frac"] == 1.0 and acc.summary()["object_kept_depth_px"] > 0
    erased_rgb = np.full_like(truth, (150, 110, 70))
    erased_depth = np.where(object_case > 0, 1200, noisy) + (noisy - true_depth)
    gone = FidelityAccumulator()
    gone.add(erased_rgb, truth, no, None, no, erased_depth.astype(np.uint16), true_depth.astype(np.uint16),
             object_case=object_case)
    assert gone.summary()["object_kept_frac"] == 0.0


def test_human_left_and_object_kept_by_hand() -> None:
    acc = _exact(human_legend=HUMAN_LEGEND, object_legend=OBJECT_LEGEND)
    _add(acc, _frame())
    s = acc.summary()
    # pool: exo_arm (0,0) (0,1) (0,2); border_hand (1,0) (1,1) (1,2) (1,4); (0,2) indistinct, (1,4) other
    assert s["human_px"] == 7 and s["human_indistinct_px"] == 1 and s["human_left_px"] == 2
    assert s["human_other_px"] == 1
    assert s["human_left_frac"] == 2 / 6
    # objects: toy (2,0) kept, (2,1) erased; held (2,2) kept; (2,3) under the robot
    assert s["object_px"] == 3 and s["object_kept_px"] == 2 and s["object_kept_frac"] == 2 / 3
    human, obj = s["cases"]["human"], s["cases"]["object"]
    assert set(human) == set(HUMAN_LEGEND) and set(obj) == set(OBJECT_LEGEND)  # every case named, even empty
    assert human["exo_arm"] | {"psnr_region_db": 0, "psnr_human_db": 0} == {
        "code": 1, "human_left_frac": 1 / 2, "px": 3, "indistinct_px": 1, "left_px": 1, "other_px": 0,
        "hidden_px": 0, "psnr_region_db": 0, "psnr_human_db": 0,
        "human_left_strict_frac": 1 / 2, "left_strict_px": 1}  # a sharp camera: the strict test is the test
    assert s["human_left_strict_frac"] == s["human_left_frac"] and s["sensor_blur_sigma_px"] == 0.0
    assert "psnr_inpaint_db" not in s and "psnr_inpaint_db" not in human["exo_arm"]  # renamed, no alias
    assert human["border_hand"]["human_left_frac"] == 1 / 4 and human["border_hand"]["px"] == 4
    assert human["border_hand"]["other_px"] == 1
    assert human["torso_head"]["px"] == 0 and math.isnan(human["torso_head"]["human_left_frac"])
    assert obj["toy"]["object_kept_frac"] == 1 / 2 and obj["held"]["object_kept_frac"] == 1.0
    assert obj["held"]["px"] == 1 and math.isnan(obj["pushed"]["object_kept_frac"])
    assert s["object_kept_depth_px"] == 0 and obj["toy"]["kept_depth_px"] == 0  # the erased toy: 40 mm off


def test_case_psnr_by_hand() -> None:
    acc = _exact(human_legend=HUMAN_LEGEND, object_legend=OBJECT_LEGEND)
    _add(acc, _frame())
    s = acc.summary()
    human = s["cases"]["human"]

    def db(sse: float, n_pixels: int) -> float:
        return 10 * math.log10(255**2 * 3 * n_pixels / sse)

    # psnr_region_db (the region, human & ~robot): exo_arm without the robot pixel: errors
    # (0,0) 100 per channel, (0,1) 2, (0,2) 5
    sse_inpaint = 3 * (100**2 + 2**2 + 5**2)
    assert math.isclose(human["exo_arm"]["psnr_region_db"], db(sse_inpaint, 3))
    # psnr_human_db: with it ((0,3): 100 per channel), the whole human region
    assert math.isclose(human["exo_arm"]["psnr_human_db"], db(sse_inpaint + 3 * 100**2, 4))
    assert math.isclose(s["cases"]["object"]["toy"]["psnr_object_db"], db(5**2 + 3 * 50**2, 2))
    # the whole-pool PSNR: exo_arm's three pixels + border_hand's (90, 0, 50 per channel; magenta 155, 50, 155)
    sse_border = 3 * (90**2 + 50**2) + 155**2 + 50**2 + 155**2
    assert math.isclose(human["border_hand"]["psnr_region_db"], db(sse_border, 4))
    assert math.isclose(human["border_hand"]["psnr_human_db"], db(sse_border, 4))  # no robot in it
    assert math.isclose(s["psnr_region_db"], db(sse_inpaint + sse_border, 7), rel_tol=1e-6)  # float32
    assert math.isclose(s["psnr_human_db"], db(sse_inpaint + 3 * 100**2 + sse_border, 8), rel_tol=1e-6)


def test_accumulates_over_frames_and_merges() -> None:
    f = _frame()
    one = _exact(human_legend=HUMAN_LEGEND, object_legend=OBJECT_LEGEND)
    for _ in range(3):
        _add(one, f)
    merged = _exact()
    for _ in range(3):
        ep = _exact(human_legend=HUMAN_LEGEND, object_legend=OBJECT_LEGEND)
        _add(ep, f)
        merged.merge(ep)
    a, b = one.summary(), merged.summary()
    assert a["human_px"] == 21 and a["human_left_frac"] == 2 / 6 and a["frames"] == 3
    assert json.dumps(_json_safe(a), sort_keys=True) == json.dumps(_json_safe(b), sort_keys=True)


def test_old_ground_truth_gives_null_metrics() -> None:
    f = _frame()
    old_gt = {"robot_rgb": f["truth"][None], "human_mask": (f["human_case"] > 0)[None],
              "robot_mask": f["robot"][None], "robot_depth_mm": np.full((1, 3, 5), 1000, np.uint16)}
    assert frame_truth(old_gt, 0) == {"recorded_rgb": None, "human_case": None, "object_case": None,
                                      "hidden_object_mask": None}
    acc = _exact()
    _add(acc, f, new_keys=False)
    res = _json_safe(with_targets_met(acc.summary()))
    assert res["human_left_frac"] is None and res["object_kept_frac"] is None
    assert res["human_px"] is None and res["object_px"] is None
    assert res["cases"] == {"human": None, "object": None}
    assert res["met"]["human_left_frac"] is None and res["met"]["object_kept_frac"] is None
    assert res["psnr_db"] is not None and res["psnr_region_db"] is not None  # the rest still evaluates
    assert res["object_kept_depth_px"] is None
    assert "n/a" in format_table(res)


def test_evaluate_visual_reads_the_new_keys() -> None:
    from schemas.episode import VisualEpisode

    f = _frame()
    gt = {"robot_rgb": f["truth"][None], "human_mask": (f["human_case"] > 0)[None], "robot_mask": f["robot"][None],
          "robot_depth_mm": np.full((1, 3, 5), 1000, np.uint16), "recorded_rgb": f["recorded"][None],
          "human_case": f["human_case"][None], "object_case": f["object_case"][None]}
    vis = VisualEpisode(rgb=f["rgb"][None], depth_mm=f["depth"][None], robot_mask=f["robot"][None])
    s = evaluate_visual(vis, gt, acc=_exact()).summary()
    assert s["human_left_frac"] == 2 / 6 and s["object_kept_frac"] == 2 / 3
    assert set(s["cases"]["human"]) == {"case_1", "case_2"}  # no legend: named by code


def test_targets_and_table() -> None:
    assert TARGETS["psnr_region_db"] == (">=", 28.0)
    assert meets("human_left_frac", 0.001) and not meets("human_left_frac", 0.002)
    assert meets("object_kept_frac", 0.99) and not meets("object_kept_frac", 0.98)
    acc = _exact(human_legend=HUMAN_LEGEND, object_legend=OBJECT_LEGEND)
    _add(acc, _frame())
    res = with_targets_met(acc.summary())
    assert res["met"]["human_left_frac"] is False and res["cases"]["object"]["held"]["met"] is True
    table = format_table(res)
    assert "human pixels left" in table and "object kept: toy" in table and "human left: border_hand" in table
    assert "PSNR, human/exo minus robot" in table and "psnr_human_db is the former psnr_region_db" in table


def test_case_legends_from_info_json(tmp_path: Path) -> None:
    gt = tmp_path / "ground_truth"
    gt.mkdir()
    assert case_legends(tmp_path) == ({}, {})
    (gt / "info.json").write_text(json.dumps({"human_cases": HUMAN_LEGEND, "object_cases": OBJECT_LEGEND}))
    assert case_legends(tmp_path) == (HUMAN_LEGEND, OBJECT_LEGEND)
    (gt / "info.json").write_text(json.dumps({"ground_truth": {"human_cases": {"exo_arm": 1}}}))
    assert case_legends(tmp_path) == ({"exo_arm": 1}, {})


def test_suite_layout_and_conversion(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import tools.fidelity.suite as suite

    calls: list[list[str]] = []

    def fake_call(cmd: list[str]) -> int:
        calls.append(cmd)
        out = Path(cmd[cmd.index("adapt") + 2])
        (out / "meta").mkdir(parents=True)
        (out / "meta" / "info.json").write_text("{}")
        return 0

    def fake_eval(dataset_dir: Path, converted: Path, max_episodes: int | None) -> dict:
        acc = _exact(human_legend=HUMAN_LEGEND, object_legend=OBJECT_LEGEND)
        _add(acc, _frame(), new_keys=dataset_dir.name == "a")
        return {**acc.summary(), "episodes": []}

    monkeypatch.setattr(suite.subprocess, "call", fake_call)
    monkeypatch.setattr(suite, "evaluate_dataset", fake_eval)
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "dataset.yaml").write_text("task: t\n")
    (tmp_path / "conv_b" / "meta").mkdir(parents=True)
    (tmp_path / "conv_b" / "meta" / "info.json").write_text("{}")  # already converted
    out = tmp_path / "fidelity.json"
    assert suite.main(["--scene", "default", str(tmp_path / "a"), str(tmp_path / "conv_a"),
                       "--scene", "hard", str(tmp_path / "b"), str(tmp_path / "conv_b"),
                       "--workers", "1", "--out", str(out)]) == 0
    assert len(calls) == 1 and calls[0][-4:] == [str(tmp_path / "conv_a"), "--overwrite", "--workers", "1"]
    res = json.loads(out.read_text())
    assert set(res["scenes"]) == {"default", "hard"}
    assert res["human_left_frac"] == 2 / 6 and res["scenes"]["hard"]["human_left_frac"] is None
    assert res["cases"] == res["scenes"]["default"]["cases"]  # the top level is the first scene's
    assert res["targets"]["psnr_region_db"] == [">=", 28.0]
    assert res["scene_inputs"]["hard"]["converted"] == str(tmp_path / "conv_b")
    # a missing dataset folder is an input error, not a crash
    assert suite.main(["--scene", "x", str(tmp_path / "missing"), str(tmp_path / "conv_x"),
                       "--out", str(out)]) == 2


@pytest.mark.slow
def test_fidelity_cli_new_keys_on_written_dataset(tmp_path: Path) -> None:
    """Through the LeRobot writer and decoder: a half-removed human and a kept object measure as such."""
    from schemas.calibration import Calibration, CameraIntrinsics
    from stages.write import WriteEpisode, airexo_metadata, write_dataset
    from tools.fidelity.__main__ import main

    n, h, w = 3, 64, 96
    truth = np.zeros((n, h, w, 3), np.uint8)
    truth[..., :] = (90, 120, 150)
    recorded = truth.copy()
    human_case = np.zeros((n, h, w), np.uint8)
    human_case[:, 16:48, 16:80] = 1  # exo_arm, a large flat block (codec error is small inside)
    recorded[human_case > 0] = (230, 190, 60)
    object_case = np.zeros((n, h, w), np.uint8)
    object_case[:, 52:62, 4:40] = 3  # pushed
    truth[object_case > 0] = (30, 200, 40)
    recorded[object_case > 0] = (30, 200, 40)
    adapted = truth.copy()
    adapted[:, 16:48, 16:48] = recorded[:, 16:48, 16:48]  # the left half of the human was not removed
    depth = np.full((n, h, w), 1500, np.uint16)
    ds_dir = tmp_path / "dataset"
    (ds_dir / "ground_truth").mkdir(parents=True)
    (ds_dir / "ground_truth" / "info.json").write_text(json.dumps({"human_cases": HUMAN_LEGEND,
                                                                   "object_cases": OBJECT_LEGEND}))
    joints = np.linspace(0, 1, n * 8, dtype=np.float32).reshape(n, 8)
    np.savez(ds_dir / "ground_truth" / "episode_0.npz", joints=joints, robot_rgb=truth, robot_depth_mm=depth,
             robot_mask=np.zeros((n, h, w), bool), human_mask=human_case > 0, recorded_rgb=recorded,
             human_case=human_case, object_case=object_case)
    intr = CameraIntrinsics(width=w, height=h, K=np.array([[70.0, 0, w / 2], [0, 70.0, h / 2], [0, 0, 1]]))
    ep = WriteEpisode(label="a#0", task="t", rgb=adapted, depth_mm=depth, state=np.zeros((n, 10), np.float32),
                      joints=joints)
    out = tmp_path / "converted"
    # no arms in meta/airexo.json: no silhouette to render (robot IoU n/a), the rest is measured
    write_dataset(out, [ep], repo_id="local/t", fps=10, arms=["left"],
                  airexo_meta=airexo_metadata(intr, Calibration(arms={}, camera=intr), [],
                                              {"inputs": {}, "config": {}, "project_version": "test"}))
    report = tmp_path / "fidelity.json"
    assert main([str(ds_dir), str(out), "--out", str(report)]) == 0
    res = json.loads(report.read_text())
    assert res["human_px"] == n * 32 * 64 and res["human_indistinct_px"] == 0
    assert 0.45 < res["human_left_frac"] < 0.55
    assert res["object_kept_frac"] > 0.95 and res["cases"]["object"]["pushed"]["px"] == n * 10 * 36
    assert res["cases"]["human"]["exo_arm"]["met"] is False


def test_human_pixels_hiding_an_object_are_counted_apart() -> None:
    """Where the truth shows an object the recording hid behind the human, a pixel showing the human's colour is
    not judged (the fill is the scene behind, which may look like the human): counted as hidden, out of the
    fraction. Marking the left pixel (0,0) hidden turns exo_arm's 1/2 into 0/1."""
    f = _frame()
    hidden = np.zeros(f["human_case"].shape, bool)
    hidden[0, 0] = True
    acc = _exact(human_legend=HUMAN_LEGEND, object_legend=OBJECT_LEGEND)
    acc.add(f["rgb"], f["truth"], f["human_case"] > 0, f["robot"], f["robot"], f["depth"], f["true_depth"],
            recorded_rgb=f["recorded"], human_case=f["human_case"], object_case=f["object_case"],
            hidden_object_mask=hidden)
    s = acc.summary()
    assert s["human_hidden_px"] == 1 and s["human_left_px"] == 1
    assert s["human_left_frac"] == 1 / 5
    assert s["cases"]["human"]["exo_arm"]["hidden_px"] == 1
    assert s["cases"]["human"]["exo_arm"]["human_left_frac"] == 0.0


def test_object_passed_through_is_kept_only_where_the_recording_shows_it() -> None:
    """A blurred rim with flying depth fails truth colour and depth, yet the adaptor passed it through: kept.
    The same pass-through where a true human covers the object (the input shows the hand) is not."""
    h, w = 1, 4
    truth = np.full((h, w, 3), TRUTH, np.uint8)
    object_case = np.ones((h, w), np.uint8)
    given = truth.copy()
    given[0, :] = TRUTH + 60  # the camera's mixed rim colour (or, at (0,3), the hand over the toy)
    adapted = given.copy()
    adapted[0, 2] = TRUTH - 60  # inpainted with something else: neither truth nor input
    region = np.zeros((h, w), bool)
    region[0, 3] = True  # the true human covers this object pixel in the recording
    true_depth = np.full((h, w), 1000, np.uint16)
    flying = np.full((h, w), 1100, np.uint16)  # 100 mm off: fails the depth test
    no = np.zeros((h, w), bool)
    acc = _exact(object_legend=OBJECT_LEGEND)
    acc.add(adapted, truth, region, None, no, flying, true_depth, object_case=object_case, input_rgb=given)
    s = acc.summary()
    # (0,0), (0,1) passed through; (0,2) changed; (0,3) passed through but it is the human there
    assert s["object_kept_px"] == 2 and s["object_kept_input_px"] == 2 and s["object_kept_depth_px"] == 0
    assert s["object_kept_frac"] == 2 / 4 and s["object_kept_strict_frac"] == 0.0
    toy = s["cases"]["object"]["toy"]
    assert toy["kept_input_px"] == 2 and toy["object_kept_strict_frac"] == 0.0
    without = _exact(object_legend=OBJECT_LEGEND)
    without.add(adapted, truth, region, None, no, flying, true_depth, object_case=object_case)
    assert without.summary()["object_kept_px"] == 0 and without.summary()["object_kept_input_px"] == 0


def test_human_left_is_judged_against_what_the_blurring_camera_saw() -> None:
    # A wood-grain-like truth (2-px dark/light stripes), a skin-coloured arm over all of it in the recording.
    # Filling the arm's pixels with the background *as the camera saw it* (blurred) is a perfect removal, but
    # against the sharp truth the blurred dark stripes lie on the way to the light skin: the strict test
    # counts them as the human left. The sensor-aware test does not, and still catches the arm left as
    # the camera saw it.
    h, w, sigma = 8, 16, 0.8
    truth = np.zeros((h, w, 3), np.uint8)
    truth[:, :] = (40, 30, 20)
    truth[:, (np.arange(w) // 2) % 2 == 1] = (200, 170, 130)
    recorded = np.zeros_like(truth)
    recorded[:] = (110, 90, 65)  # the skin: close to the dark stripes as the camera mixes them with the light
    human_case = np.ones((h, w), np.uint8)
    no_robot = np.zeros((h, w), bool)
    depth = np.full((h, w), 1000, np.uint16)

    def left(adapted: np.ndarray, blur_px: float) -> dict:
        acc = FidelityAccumulator(human_legend=HUMAN_LEGEND, chroma_sigma_px=0.0, sensor_blur_sigma_px=blur_px)
        acc.add(adapted, truth, human_case > 0, None, no_robot, depth, depth, recorded_rgb=recorded,
                human_case=human_case)
        return acc.summary()

    def camera(rgb: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(rgb, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)

    removed = left(camera(truth), sigma)
    assert removed["human_left_strict_frac"] > 0.2  # the strict test's false "left" on the blurred stripes
    assert removed["human_left_frac"] == 0.0
    assert removed["cases"]["human"]["exo_arm"]["left_strict_px"] == removed["human_left_strict_px"]
    kept = left(camera(recorded), sigma)  # the arm passed through: left under both tests
    assert kept["human_left_frac"] == 1.0 and kept["human_left_strict_frac"] == 1.0
    sharp_camera = left(camera(truth), 0.0)  # no sensor blur known: the test is the strict one
    assert sharp_camera["human_left_frac"] == sharp_camera["human_left_strict_frac"] > 0.2
