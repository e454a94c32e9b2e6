"""The whole visual chain on a synthetic episode with a known robot-domain answer (stages.visual)."""

from __future__ import annotations

import numpy as np

from stages.depth_adapt import ReferenceScene
from stages.overlay import OverlayConfig
from stages.visual import ExoFrame, Profile, RobotFrame, VisualConfig, adapt_visual
from tools.fidelity.metrics import FidelityAccumulator

N, H, W = 10, 48, 96
FX = 100.0


class SyntheticEpisode:
    """Static textured table (1 m), a cup at 700 mm; an 'arm' sweeping left to right at ~600 mm.

    Recorded domain: exoskeleton bar + handle + hand/forearm down to the image border.
    Robot domain: the robot occupies the exoskeleton bar's place; the cup hides part of it.
    """

    def __init__(self) -> None:
        rng = np.random.default_rng(1)
        self.bg_rgb = rng.integers(30, 220, (H, W, 3), dtype=np.uint8)
        self.bg_depth = np.full((H, W), 1000, np.uint16)
        self.cup = np.zeros((H, W), bool)
        self.cup[4:12, 70:80] = True
        self.bg_rgb[self.cup] = (20, 180, 20)
        self.bg_depth[self.cup] = 500
        self.rgb = np.repeat(self.bg_rgb[None], N, 0)
        self.depth = np.repeat(self.bg_depth[None], N, 0)
        self.true_rgb = self.rgb.copy()
        self.true_depth = self.depth.copy()
        self.true_robot = np.zeros((N, H, W), bool)
        self.true_human = np.zeros((N, H, W), bool)
        self.exo: list[ExoFrame] = []
        self.robot: list[RobotFrame] = []
        for t in range(N):
            x = 6 + 7 * t
            exo = np.zeros((H, W), bool)
            exo[6:10, x:x + 14] = True  # a link at 650 mm
            handle = np.zeros((H, W), bool)
            handle[10:14, x + 4:x + 7] = True
            exo |= handle
            hand = np.zeros((H, W), bool)
            hand[14:20, x + 2:x + 9] = True
            hand[20:H, x + 4:x + 7] = True  # forearm to the bottom border
            exo_depth = np.where(exo, 0.65, 0).astype(np.float32)
            self.rgb[t][exo] = (90, 90, 95)
            self.depth[t][exo] = 650
            self.rgb[t][hand] = (220, 170, 140)
            self.depth[t][hand] = 640
            self.true_human[t] = exo | hand
            # the cup (500 mm) is in front of the exo/robot (650 mm): the recording shows the cup
            self.rgb[t][self.cup] = self.bg_rgb[self.cup]
            self.depth[t][self.cup] = 500
            self.true_human[t] &= ~self.cup
            robot = np.zeros((H, W), bool)
            robot[5:11, x:x + 16] = True
            robot_rgb = np.zeros((H, W, 3), np.uint8)
            robot_rgb[robot] = (200, 200, 210)
            robot_depth = np.where(robot, 0.66, 0).astype(np.float32)
            vis = robot & ~self.cup
            self.true_rgb[t][vis] = (200, 200, 210)
            self.true_depth[t][vis] = 660
            self.true_robot[t] = vis
            self.exo.append(ExoFrame(exo, handle, exo_depth))  # the render knows nothing of the cup
            self.robot.append(RobotFrame(robot_rgb, robot_depth))

    def exo_frame(self, i: int) -> ExoFrame:
        return self.exo[i]

    def robot_frame(self, i: int) -> RobotFrame:
        return self.robot[i]


class Renders:
    def __init__(self, ep: SyntheticEpisode) -> None:
        self.ep = ep
        self.calls = {"exo": 0, "robot": 0}

    def exo(self, i: int) -> ExoFrame:
        self.calls["exo"] += 1
        return self.ep.exo[i]

    def robot(self, i: int) -> RobotFrame:
        self.calls["robot"] += 1
        return self.ep.robot[i]


def test_chain_reproduces_robot_domain_exactly() -> None:
    ep = SyntheticEpisode()
    renders = Renders(ep)
    cfg = VisualConfig(refine="none", background_samples=5)
    prof = Profile()
    out = adapt_visual(ep.rgb, ep.depth, renders, FX, None, cfg, profile=prof)
    # every frame rendered once per model, plus the background samples' exoskeleton
    assert renders.calls == {"exo": N, "robot": N}
    acc = FidelityAccumulator()
    for t in range(N):
        assert out.human_mask[t][ep.true_human[t]].all(), t
        assert not out.human_mask[t][ep.cup].any(), "the cup in front must not be masked"
        acc.add(out.rgb[t], ep.true_rgb[t], ep.true_human[t], out.robot_mask[t], ep.true_robot[t],
                out.depth_mm[t], ep.true_depth[t])
    s = acc.summary()
    # the feathered edge (1 px, inward) is the only difference from the hard-edged truth
    assert s["robot_iou"] == 1.0
    assert s["depth_median_mm"] == 0 and s["depth_p95_mm"] == 0
    assert s["psnr_region_db"] > 30
    cfg_hard = VisualConfig(refine="none", background_samples=5, overlay=OverlayConfig(feather_px=0))
    out2 = adapt_visual(ep.rgb, ep.depth, Renders(ep), FX, None, cfg_hard)
    np.testing.assert_array_equal(out2.rgb, ep.true_rgb)
    np.testing.assert_array_equal(out2.depth_mm, ep.true_depth)
    assert set(prof.ms_per_frame()) >= {"masks", "inpaint", "overlay", "depth", "refine", "total"}


def test_chain_with_reference_depth_fill() -> None:
    ep = SyntheticEpisode()
    ref = ReferenceScene(depth_mm=ep.bg_depth.copy(), rgb=None)
    cfg = VisualConfig(refine="mask-only", depth_fill="reference", background_samples=5,
                       overlay=OverlayConfig(feather_px=0))
    out = adapt_visual(ep.rgb, ep.depth, Renders(ep), FX, ref, cfg)
    for t in range(N):
        assert (out.rgb[t][ep.true_robot[t]] == 0).all()  # mask-only paints the robot flat black
        np.testing.assert_array_equal(out.depth_mm[t], ep.true_depth[t])


def test_visual_config_from_dict_round_trip_and_errors() -> None:
    import pytest

    from schemas.errors import InputError

    cfg = VisualConfig.from_dict({"refine": "none", "masks": {"exo_dilate_px": 4}, "seed_links": ["link6"]})
    assert cfg.refine == "none" and cfg.masks.exo_dilate_px == 4 and cfg.seed_links == ("link6",)
    assert VisualConfig.from_dict(cfg.to_dict()) == cfg
    assert VisualConfig.from_dict(None) == VisualConfig()
    with pytest.raises(InputError):
        VisualConfig.from_dict({"bogus": 1})
    with pytest.raises(InputError):
        VisualConfig.from_dict({"inpaint": {"bogus": 1}})


def test_empty_episode() -> None:
    ep = SyntheticEpisode()
    out = adapt_visual(ep.rgb[:0], ep.depth[:0], Renders(ep), FX)
    assert out.rgb.shape == (0, H, W, 3) and out.depth_mm.shape == (0, H, W)
