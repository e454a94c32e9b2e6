"""The ControlNet refiner on tiny random models (diffusers' real code paths, no weights, CPU).

Tiny SD-shaped models are built from configs (``render.diffusion.tiny_models``), saved in
diffusers' layout and loaded back the way real SD 1.5 weights would be.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.qa import temporal_flicker
from render import diffusion as dm
from schemas.errors import InputError
from stages.overlay import composite_visible
from stages.refine import ControlNetConfig, ControlNetRefiner, Harmoniser, make_refiner, refine_frames

H, W = 64, 112


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny base model folder and a tiny ControlNet folder (4 conditioning channels).

    A fresh ControlNet's output convolutions are zero (it starts as a no-op on the UNet); here they
    are randomised, as after training, so that the condition image actually steers the result.
    """
    root = tmp_path_factory.mktemp("tiny_sd")
    models = dm.tiny_models(seed=0)
    torch.manual_seed(0)
    with torch.no_grad():
        for name, p in models.controlnet.named_parameters():
            if name.startswith(("controlnet_down_blocks", "controlnet_mid_block")) or "conv_out" in name:
                p.normal_(0.0, 0.3)
    base = models.save_base(root / "base")
    models.controlnet.save_pretrained(root / "controlnet")
    return {"base": base, "controlnet": root / "controlnet"}


def _config(w: dict[str, Path], **kw: object) -> ControlNetConfig:
    opts = {"base_model": str(w["base"]), "controlnet": str(w["controlnet"]), "steps": 3, "batch_size": 2,
            "guidance_scale": 3.0}
    opts.update(kw)
    return ControlNetConfig(**opts)  # type: ignore[arg-type]


def _robot_frames(n: int, shift_px: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A grey bar (the 'robot render') moving right by ``shift_px`` per frame, on black."""
    rgb = np.zeros((n, H, W, 3), np.uint8)
    mask = np.zeros((n, H, W), bool)
    for i in range(n):
        x0 = 20 + shift_px * i
        mask[i, 16:48, x0:x0 + 30] = True
        rgb[i][mask[i]] = (150, 150, 160)
    return rgb, mask


# ── geometry ────────────────────────────────────────────────────────

def test_frame_fit_keeps_aspect_and_pads_to_the_unet_multiple() -> None:
    fit = dm.FrameFit.for_frame(360, 640, multiple=64, short_side=512)
    assert (fit.scaled_height, fit.scaled_width) == (512, 910)  # 640 * 512/360 = 910.2: aspect kept, no squash
    assert (fit.padded_height, fit.padded_width) == (512, 960)
    assert fit.padded_height % 64 == 0 and fit.padded_width % 64 == 0
    native = dm.FrameFit.for_frame(60, 110, multiple=16)
    assert (native.padded_height, native.padded_width) == (64, 112)
    img = np.random.default_rng(0).integers(0, 256, (2, 60, 110, 3), dtype=np.uint8)
    padded = native.to_model(img)
    assert padded.shape == (2, 64, 112, 3)
    assert not padded[:, 60:].any() and not padded[:, :, 110:].any()  # zero padding bottom/right
    np.testing.assert_array_equal(native.from_model(padded), img)  # exact round trip without scaling
    edge = native.to_model(img, pad="edge")
    np.testing.assert_array_equal(edge[:, 63], img[:, 59, np.r_[0:110, [109] * 2]])


def test_condition_images_channels() -> None:
    rgb, mask = _robot_frames(1)
    c4 = dm.condition_images(rgb, mask, 4)
    assert c4.shape == (1, H, W, 4) and c4.dtype == np.float32
    np.testing.assert_array_equal(c4[..., 3], mask.astype(np.float32))
    assert c4[0, 20, 30, 0] == pytest.approx(150 / 255)
    assert dm.condition_images(rgb, mask, 3).shape == (1, H, W, 3)
    with pytest.raises(ValueError, match="5 channels"):
        dm.condition_images(rgb, mask, 5)


# ── inference ───────────────────────────────────────────────────────

def test_refiner_generates_only_inside_the_robot_mask_and_only_selected_frames(tiny_weights: dict[str, Path]) -> None:
    rgb, mask = _robot_frames(4)
    scene = np.full((4, H, W, 3), 90, np.uint8)
    refiner = ControlNetRefiner(_config(tiny_weights))
    selected = np.array([True, False, True, True])
    out = refine_frames(refiner, rgb, mask, scene, selected)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert refiner.frames_generated == 3
    for j in range(4):
        np.testing.assert_array_equal(out[j][~mask[j]], rgb[j][~mask[j]])  # outside the robot: the render (black)
    changed = np.abs(out.astype(int) - rgb.astype(int)).sum(-1) > 0
    assert changed[0][mask[0]].mean() > 0.5  # the generated robot replaced the plain render
    # the unselected frame is the classical harmoniser's (fed the same frames in order)
    harm = Harmoniser()
    expect = [harm(rgb[j], mask[j], scene[j]) for j in range(4)]
    np.testing.assert_array_equal(out[1], expect[1])
    # composited with the z-test mask: the scene outside it is untouched
    visible = mask[0].copy()
    visible[:, :35] = False  # something in front of the robot's left part
    comp = composite_visible(scene[0], out[0], visible, feather_px=0)
    np.testing.assert_array_equal(comp[~visible], scene[0][~visible])
    np.testing.assert_array_equal(comp[visible], out[0][visible])


def test_refiner_is_deterministic_and_batching_does_not_change_frames(tiny_weights: dict[str, Path]) -> None:
    rgb, mask = _robot_frames(4)
    scene = np.full((4, H, W, 3), 90, np.uint8)
    keep = np.ones(4, bool)
    a = refine_frames(ControlNetRefiner(_config(tiny_weights, blend=0.0)), rgb, mask, scene, keep)
    b = refine_frames(ControlNetRefiner(_config(tiny_weights, blend=0.0)), rgb, mask, scene, keep)
    np.testing.assert_array_equal(a, b)
    # same frames one at a time: same noise, so the same result (up to float batching noise)
    single = ControlNetRefiner(_config(tiny_weights, blend=0.0, batch_size=1))
    c = np.stack([refine_frames(single, rgb[j:j + 1], mask[j:j + 1], scene[j:j + 1], keep[:1])[0] for j in range(4)])
    assert np.abs(a.astype(int) - c.astype(int)).max() <= 2


def test_blended_latents_carry_across_batches(tiny_weights: dict[str, Path]) -> None:
    """With blending, frame 2 (first of the second batch) leans on frame 1 (last of the first): running
    4 frames as 2 + 2 must equal running them as one batch of 4."""
    rgb, mask = _robot_frames(4, shift_px=2)
    scene = np.full((4, H, W, 3), 90, np.uint8)
    keep = np.ones(4, bool)
    two = refine_frames(ControlNetRefiner(_config(tiny_weights, batch_size=2)), rgb[:2], mask[:2], scene[:2], keep[:2])
    r = ControlNetRefiner(_config(tiny_weights, batch_size=2))
    split = np.concatenate([refine_frames(r, rgb[:2], mask[:2], scene[:2], keep[:2]),
                            refine_frames(r, rgb[2:], mask[2:], scene[2:], keep[2:])])
    whole = refine_frames(ControlNetRefiner(_config(tiny_weights, batch_size=4)), rgb, mask, scene, keep)
    np.testing.assert_array_equal(split[:2], two)
    assert np.abs(split.astype(int) - whole.astype(int)).max() <= 2


def test_shared_noise_and_latent_blending_reduce_flicker(tiny_weights: dict[str, Path]) -> None:
    """Independent noise per frame (the official code) flickers; a shared noise removes what the condition
    does not ask for, and blending each step's latent with the previous frame's pulls frames together
    (measured here on independent noise, where there is flicker left to remove: tiny random models
    barely pass a moving condition through to the image, so shared-noise flicker is ~0 already)."""
    rgb, mask = _robot_frames(6, shift_px=4)
    scene = np.full((6, H, W, 3), 90, np.uint8)
    keep = np.ones(6, bool)

    def flicker(**kw: object) -> float:
        out = refine_frames(ControlNetRefiner(_config(tiny_weights, batch_size=3, **kw)), rgb, mask, scene, keep)
        return temporal_flicker(out, mask)

    independent = flicker(shared_noise=False, blend=0.0)
    independent_blended = flicker(shared_noise=False, blend=0.5, blend_until=1.0)
    shared = flicker(shared_noise=True, blend=0.0)
    shared_blended = flicker(shared_noise=True, blend=0.3, blend_until=0.7)  # the defaults
    assert temporal_flicker(rgb, mask) == 0.0  # the bar is uniform: any change inside it is the refiner's
    assert independent > 20.0, independent  # measured 45 grey levels
    assert independent_blended < 0.5 * independent, (independent, independent_blended)  # measured 12
    assert shared < 0.1 * independent and shared_blended < 0.1 * independent, (independent, shared, shared_blended)


def test_temporal_flicker_metric_by_hand() -> None:
    frames = np.zeros((3, 2, 2, 3), np.uint8)
    frames[1] = 10
    frames[2] = 10
    frames[2, 0, 0] = 40
    masks = np.ones((3, 2, 2), bool)
    masks[2, 1, 1] = False  # pair (1, 2) compares 3 pixels
    # pair (0,1): 4 px, change 10; pair (1,2): px (0,0) changes 30, two others 0 -> mean over 7 px
    assert temporal_flicker(frames, masks) == pytest.approx((4 * 10 + 30) / 7)
    assert temporal_flicker(frames[:1], masks[:1]) == 0.0


def test_frames_without_robot_skip_diffusion(tiny_weights: dict[str, Path]) -> None:
    rgb = np.zeros((2, H, W, 3), np.uint8)
    mask = np.zeros((2, H, W), bool)
    r = ControlNetRefiner(_config(tiny_weights))
    out = refine_frames(r, rgb, mask, rgb, np.ones(2, bool))
    assert r.frames_generated == 0
    np.testing.assert_array_equal(out, rgb)


def test_odd_sized_frames_are_padded_not_squashed(tiny_weights: dict[str, Path]) -> None:
    rgb = np.zeros((1, 50, 90, 3), np.uint8)
    mask = np.zeros((1, 50, 90), bool)
    mask[0, 10:40, 20:70] = True
    rgb[0][mask[0]] = 128
    r = ControlNetRefiner(_config(tiny_weights, batch_size=1))
    out = refine_frames(r, rgb, mask, rgb, np.ones(1, bool))
    assert out.shape == (1, 50, 90, 3)
    assert (r._fit.padded_height, r._fit.padded_width) == (64, 96)
    np.testing.assert_array_equal(out[0][~mask[0]], 0)


def test_missing_weights_name_the_path(tmp_path: Path, tiny_weights: dict[str, Path]) -> None:
    from pipeline.run import visual_config
    from schemas.config import DatasetConfig

    with pytest.raises(InputError, match=str(tmp_path / "nope")):
        dm.load_base(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    with pytest.raises(InputError, match="base model part 'unet'"):
        dm.load_base(tmp_path / "half")
    with pytest.raises(InputError, match="config.json missing"):
        dm.load_controlnet(tmp_path / "half")
    with pytest.raises(InputError, match="needs controlnet.base_model"):
        make_refiner("controlnet", ControlNetConfig())
    cfg = DatasetConfig(task="t", robot_urdf="builtin:rizon4", arms={}, exoskeleton_urdf="builtin:airexo2",
                        extra={"visual": {"refine": "controlnet",
                                          "controlnet": {"base_model": "weights/sd15", "controlnet": "weights/cn"}}})
    with pytest.raises(InputError) as err:
        visual_config(cfg, [], root=tmp_path)
    assert str(tmp_path / "weights" / "sd15") in str(err.value)  # relative to dataset.yaml's folder
    merged = visual_config(cfg, [f"controlnet.base_model={tiny_weights['base']}",
                                 f"controlnet.controlnet={tiny_weights['controlnet']}"], root=tmp_path)
    assert merged["controlnet"]["base_model"] == str(tiny_weights["base"])


def test_saved_tiny_base_loads_with_diffusers_own_pipeline(tiny_weights: dict[str, Path]) -> None:
    """The base folder is a standard diffusers checkpoint, not a format of our own."""
    from diffusers import ControlNetModel, StableDiffusionControlNetPipeline

    cn = ControlNetModel.from_pretrained(tiny_weights["controlnet"])
    pipe = StableDiffusionControlNetPipeline.from_pretrained(tiny_weights["base"], controlnet=cn,
                                                             safety_checker=None, requires_safety_checker=False)
    assert pipe.unet.config.cross_attention_dim == pipe.text_encoder.config.hidden_size
    assert pipe.vae_scale_factor == dm.load_base(tiny_weights["base"]).vae_scale_factor == 8


# ── training ────────────────────────────────────────────────────────

def test_one_training_step_lowers_the_loss_on_a_fixed_batch() -> None:
    models = dm.tiny_models(seed=1)
    g = torch.Generator().manual_seed(0)
    target = torch.rand(2, 3, H, W, generator=g)
    cond = torch.rand(2, 4, H, W, generator=g)
    noise = torch.randn(2, 4, H // 8, W // 8, generator=g)
    t = torch.tensor([100, 600])
    text = dm.encode_prompt(models, [dm.PAPER_PROMPT], "cpu").expand(2, -1, -1)
    dm.freeze_base(models)
    models.controlnet.train()
    torch.manual_seed(0)  # the VAE's posterior sample
    before = dm.training_loss(models, target, cond, text, noise, t)
    opt = torch.optim.AdamW(models.controlnet.parameters(), lr=1e-3)
    before.backward()
    opt.step()
    # frozen parts: only the ControlNet receives gradients
    assert all(p.grad is None for p in models.unet.parameters())
    with torch.no_grad():
        torch.manual_seed(0)
        after = dm.training_loss(models, target, cond, text, noise, t)
    assert float(after) < float(before.detach()), (float(before.detach()), float(after))


def test_train_on_play_data_writes_loadable_checkpoints_and_resumes(tmp_path: Path) -> None:
    from tools.controlnet.train import TrainOptions, train_controlnet
    from tools.sample.play import generate_play

    play = tmp_path / "play"
    generate_play(play, seed=0, short=True)
    out = tmp_path / "cn"
    opts = TrainOptions(steps=2, batch_size=2, lr=1e-4, short_side=64, checkpoint_every=1, frame_stride=8)
    models = dm.tiny_models(seed=2, conditioning_channels=None)
    res = train_controlnet([play], models, out, opts, log=False)
    assert res.steps == 2 and len(res.losses) == 2 and res.pairs >= 3
    assert all(np.isfinite(res.losses))
    meta = json.loads((out / "controlnet" / "airexo_refine.json").read_text())
    assert meta["short_side"] == 64 and meta["conditioning_channels"] == 4 and meta["trained_steps"] == 2
    assert (out / "checkpoint-000001" / "controlnet" / "config.json").is_file()
    pairs = json.loads((out / "pairs" / "pairs.json").read_text())
    assert pairs["condition_shape"][1:] == [64, 128, 4]  # 640x360 -> 114x64, padded to 128 wide: aspect kept
    # the saved ControlNet is the trained one: same residuals as the in-memory model
    loaded = dm.load_controlnet(out / "controlnet")
    x = torch.randn(1, 4, 8, 16)
    c = torch.rand(1, 4, 64, 128)
    e = torch.randn(1, 77, 32)
    with torch.no_grad():
        ref = models.controlnet.eval()(x, 10, encoder_hidden_states=e, controlnet_cond=c, return_dict=False)
        got = loaded(x, 10, encoder_hidden_states=e, controlnet_cond=c, return_dict=False)
    torch.testing.assert_close(got[1], ref[1])
    # resume: continues from the last checkpoint (step 1) to step 3
    models2 = dm.tiny_models(seed=2, conditioning_channels=None)
    res2 = train_controlnet([play], models2, out, TrainOptions(**{**opts.__dict__, "steps": 3}), resume=True,
                            log=False)
    assert res2.steps == 3 and len(res2.losses) == 2  # steps 2 and 3
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 2, 3]


def test_train_cli_reports_missing_base(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tools.controlnet.__main__ import main

    rc = main(["train", str(tmp_path), "--base", str(tmp_path / "no_sd"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert str(tmp_path / "no_sd") in capsys.readouterr().err


def test_visual_chain_refines_only_kept_frames(tiny_weights: dict[str, Path]) -> None:
    """Through stages.visual: kept frames get the generated robot, dropped ones the classical harmoniser,
    and outside the visible robot every pixel equals the classical chain's (same inpainting, same z-test)."""
    from test_visual_chain import FX, N, Renders, SyntheticEpisode

    from stages.visual import VisualConfig, adapt_visual

    ep = SyntheticEpisode()
    keep = np.zeros(N, bool)
    keep[::3] = True
    cn = {k: str(v) for k, v in (("base_model", tiny_weights["base"]), ("controlnet", tiny_weights["controlnet"]))}
    cfg = VisualConfig.from_dict({"refine": "controlnet", "controlnet": {**cn, "steps": 2, "batch_size": 4}})
    out = adapt_visual(ep.rgb, ep.depth, Renders(ep), FX, None, cfg, frame_keep=keep)
    classical = adapt_visual(ep.rgb, ep.depth, Renders(ep), FX, None, VisualConfig.from_dict({"refine": "harmonise"}))
    np.testing.assert_array_equal(out.robot_mask, classical.robot_mask)
    np.testing.assert_array_equal(out.depth_mm, classical.depth_mm)
    for t in range(N):
        vis = out.robot_mask[t]
        assert vis.any()
        np.testing.assert_array_equal(out.rgb[t][~vis], classical.rgb[t][~vis])
        differs = np.abs(out.rgb[t].astype(int) - classical.rgb[t].astype(int)).sum(-1) > 0
        if keep[t]:
            assert differs[vis].mean() > 0.5, t
        else:
            assert not differs.any(), t


def test_rejected_episodes_are_not_adapted() -> None:
    """The visual stage reads the filter verdict: a rejected episode costs no rendering at all."""
    from types import SimpleNamespace

    from pipeline.registry import adapt_visual_stage, default_pipeline
    from schemas.episode import FilterVerdict

    spec = default_pipeline("adapt")
    assert spec.stage("visual").inputs == ("ingest", "filter")
    ingested = SimpleNamespace(rgb=np.zeros((5, 8, 12, 3), np.uint8))
    verdict = FilterVerdict(keep=False, reasons=["too short"], frame_keep=np.ones(5, bool))
    out = adapt_visual_stage(None, None, ingested, verdict)  # type: ignore[arg-type]
    assert out.rgb.shape == (0, 8, 12, 3) and out.robot_mask.shape == (0, 8, 12)


@pytest.mark.slow
def test_pipeline_adapt_with_controlnet_on_the_short_sample(
    short_sample: dict[str, Path], tiny_weights: dict[str, Path], tmp_path: Path
) -> None:
    """``pipeline adapt`` with ``refine=controlnet``: the generated robot replaces the classical one inside the
    true robot silhouette, the rest of the frame is the classical conversion's (up to video coding), a
    rerun is cached, and replaced weights invalidate the visual stage."""
    from pipeline.cli import main as pipeline_main
    from tools.fidelity.evaluate import open_converted

    out = tmp_path / "cn"
    args = ["adapt", str(short_sample["recorded"]), str(out), "--workers", "0", "--no-qa", "--quiet", "--overwrite",
            "--visual-set", "refine=controlnet", "--visual-set", f"controlnet.base_model={tiny_weights['base']}",
            "--visual-set", f"controlnet.controlnet={tiny_weights['controlnet']}",
            "--visual-set", "controlnet.steps=2", "--visual-set", "controlnet.short_side=96",
            "--visual-set", "controlnet.batch_size=8"]
    assert pipeline_main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["stages"]["visual"]["computed"] == 2
    # the run report carries the written robot's flicker per episode. Measured: classical ~16 grey levels
    # (the shaded robot moves), tiny random ControlNet ~0.25 (its shared-noise pattern sticks to the image)
    classical = json.loads((short_sample["adapted"] / "report.json").read_text())
    for ep_cn, ep_classic in zip(report["episodes"], classical["episodes"], strict=True):
        assert ep_classic["robot_flicker"] > 1.0
        assert 0.0 <= ep_cn["robot_flicker"] < ep_classic["robot_flicker"]
    _, cn_eps, _ = open_converted(out)
    _, classic_eps, _ = open_converted(short_sample["adapted"])
    gt_dir = short_sample["recorded"] / "ground_truth"
    for k, (a, b) in enumerate(zip(cn_eps, classic_eps, strict=True)):
        robot = np.load(gt_dir / f"episode_{k}.npz")["robot_mask"]
        inside, outside = [], []
        for (i, fa, _), (_, fb, _) in zip(a.frames(), b.frames(), strict=True):
            core = robot[i]
            ring = ~core
            diff = np.abs(fa.astype(int) - fb.astype(int)).mean(-1)
            inside.append(diff[core].mean())
            outside.append(diff[ring].mean())
        assert np.mean(inside) > 20.0, (k, np.mean(inside))  # random tiny models: far from the plain render
        assert np.mean(outside) < 3.0, (k, np.mean(outside))  # the rest is the classical conversion's
    # a rerun finds the visual stage cached; new weights (mtime) recompute it
    assert pipeline_main(args) == 0
    assert json.loads((out / "report.json").read_text())["stages"]["visual"]["cached"] == 2
    weights = tiny_weights["controlnet"] / "diffusion_pytorch_model.safetensors"
    os.utime(weights, ns=(weights.stat().st_atime_ns, weights.stat().st_mtime_ns + 1_000_000_000))
    assert pipeline_main(args) == 0
    assert json.loads((out / "report.json").read_text())["stages"]["visual"]["computed"] == 2
