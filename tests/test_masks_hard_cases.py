"""Fast synthetic versions of the hard sample's mask failures (``tools/sample/hard.py``), one per fix.

The frames are drawn by hand (a flat table 1.5 m away, a forearm floating in front, a toy held under
the gripper fingers), so each test runs in milliseconds and fails when its case regresses.
"""

from __future__ import annotations

import numpy as np

from stages.masks import HumanMasker, MaskConfig

H, W = 80, 100
FX = 300.0
TABLE_MM = 1500
ARM_MM = 1000  # the forearm: 0.25 m in front of the held toy, as in the hard sample
TOY_MM = 1250
TABLE_RGB = (150, 115, 75)
ARM_RGB = (160, 120, 85)
TOY_RGB = (40, 60, 200)

FINGERS = (slice(20, 25), slice(40, 51))  # the rendered gripper fingers
TOY = (slice(25, 32), slice(42, 50))  # 56 px hanging under them, at the fingers' depth: the grip zone holds it


def _frame(arm: tuple[slice, slice] | None, toy: bool) -> tuple[np.ndarray, np.ndarray]:
    """(rgb, depth_mm) of the table, the toy (if shown) and the forearm (if any, drawn last: nearest)."""
    rgb = np.empty((H, W, 3), np.uint8)
    rgb[:] = TABLE_RGB
    depth = np.full((H, W), TABLE_MM, np.uint16)
    if toy:
        rgb[TOY] = TOY_RGB
        depth[TOY] = TOY_MM
    if arm is not None:
        rgb[arm] = ARM_RGB
        depth[arm] = ARM_MM
    return rgb, depth


def _exo() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(exo silhouette, its depth m, the finger pixels): only the fingers are in the picture."""
    fingers = np.zeros((H, W), bool)
    fingers[FINGERS] = True
    return fingers, np.where(fingers, TOY_MM / 1000.0, 0.0).astype(np.float32), fingers


def _run(frames: list[tuple[np.ndarray, np.ndarray]], **cfg: float) -> np.ndarray:
    """The human mask of the last of ``frames`` (the masker sees them all, in order)."""
    bg = np.full((H, W), TABLE_MM, np.uint16)
    masker = HumanMasker(bg, FX, MaskConfig(**cfg))
    exo, exo_depth, grip = _exo()
    seeds = np.zeros((H, W), bool)
    human = np.zeros((H, W), bool)
    for rgb, depth in frames:
        human = masker(rgb, depth, exo, seeds, exo_depth, grip).human
    return human


def _held_toy_revealed() -> list[tuple[np.ndarray, np.ndarray]]:
    """Three frames of a forearm hiding the held toy, then the forearm moves on and the toy shows."""
    covering = (slice(24, 40), slice(36, 70))
    passed = (slice(24, 40), slice(56, W))
    return [_frame(covering, toy=False)] * 3 + [_frame(passed, toy=True)]


def test_toy_revealed_behind_a_passing_forearm_is_not_its_trail() -> None:
    """The hard sample's ``held`` case: the pixels a forearm just left keep being human for a few frames
    (temporal persistence), but what shows there now is a toy 0.25 m behind it, not the forearm."""
    frames = _held_toy_revealed()
    toy = np.zeros((H, W), bool)
    toy[TOY] = True
    human = _run(frames)
    assert not human[toy].any(), f"{int(human[toy].sum())} of {int(toy.sum())} toy pixels masked"
    # the forearm itself is still masked where it is now
    assert human[frames[-1][1] == ARM_MM].all()


def test_persistence_without_the_depth_check_erases_the_toy() -> None:
    """The same frames with the persistence tolerance opened up (the former rule) lose the toy: the
    previous test fails for the reason it is meant to catch."""
    toy = np.zeros((H, W), bool)
    toy[TOY] = True
    human = _run(_held_toy_revealed(), persist_tol_mm=1e4)
    assert human[toy].mean() > 0.5


def test_a_broken_forearm_still_persists_on_its_own_surface() -> None:
    """Persistence still bridges a frame where the forearm's surface falls apart into speckle-sized
    fragments (depth holes across it): the fragments are at the forearm's depth, so they stay human."""
    arm = (slice(40, 60), slice(10, 40))  # floating in front of the table, away from the toy and the border
    rgb, depth = _frame(arm, toy=True)
    broken = depth.copy()
    broken[40:60:4, 10:40] = 0  # rows of holes: fragments of 3 x 30 px ...
    broken[40:60, 10:40:4] = 0  # ... cut into 3 x 3 px pieces (smaller than min_component_px)
    human = _run([(rgb, depth)] * 2 + [(rgb, broken)])
    fragments = np.zeros((H, W), bool)
    fragments[arm] = broken[arm] > 0
    assert human[fragments].all()
