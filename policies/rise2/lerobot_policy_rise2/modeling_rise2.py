"""RISE-2 policy (AirExo-2 paper §3.2, Appendix B) as a LeRobot `PreTrainedPolicy`.

Pipeline per observation (one RGB-D frame):
  depth -> metric point cloud (camera frame) -> workspace crop -> 5 mm voxels -> sparse encoder (xyz only)
  -> geometric seed features; RGB -> dense encoder (DINOv2 + LoRA or ResNet-18) -> 2D feature map whose
  reference 3D coordinates are the adaptively average-pooled point map; spatial aligner (M nearest
  references, inverse-distance weighting, concat, shared MLP, second sparse network) -> point tokens with
  sparse positional encoding; decoder-only (cross-attention) transformer with a readout token -> condition of
  a 1-D conv DDIM diffusion head that denoises an action chunk (absolute camera-frame TCP xyz normalised by the
  action box, rot6d, gripper width, per arm). In training the scene and the targets are moved by one random
  rigid motion per sample (point-cloud augmentation, `augmentation.py`).
"""

from __future__ import annotations

import contextvars
import logging
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from .aligner import SpatialAligner
from .augmentation import cloud_centres, draw_motions, transform_actions, transform_points
from .configuration_rise2 import RISE2Config
from .dataset_meta import read_camera_intrinsics
from .dense import DenseEncoder
from .diffusion import ConditionalUnet1D, DDIMSchedule, masked_mse
from .pointcloud import crop_mask, depth_to_points, pooled_point_map, resize_depth, scale_intrinsics, voxelize
from .sparse import CoordinateCache, SparseResNet, SparseTensor, cell_means, select_backend

logger = logging.getLogger(__name__)

#: Set while `RISE2Policy.from_pretrained` builds the model: pretrained backbone weights are then not loaded
#: (the checkpoint holds all weights), so checkpoints work offline and without the original weight files.
_LOADING_CHECKPOINT: contextvars.ContextVar[bool] = contextvars.ContextVar("rise2_loading_checkpoint", default=False)

#: Mean depth above which "auto" decides the dataset delivers millimetres.
_AUTO_MM_THRESHOLD = 20.0


def _action_xyz_range(stats: dict[str, Any] | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(min xyz, max xyz) over all arms of the `action` statistics, or (None, None)."""
    st = (stats or {}).get(ACTION) or {}
    if "min" not in st or "max" not in st:
        return None, None

    def arr(v: Any) -> np.ndarray:
        v = v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)
        return v.astype(np.float64).reshape(-1, 10)[:, :3]

    return arr(st["min"]).min(0), arr(st["max"]).max(0)


def _stat_mean(stats: dict[str, Any] | None, key: str) -> float | None:
    if not stats or key not in stats or "mean" not in stats[key]:
        return None
    v = stats[key]["mean"]
    v = v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)
    return float(np.mean(v))


class ReadoutTransformer(nn.Module):
    """Decoder-only (DETR-style post-norm) transformer over point tokens plus one readout token.

    Point tokens attend to point tokens only; the readout token attends to all tokens. Returns the final
    readout feature (B, d_model).

    `kind="cross"` (the authors' layers): every block is cross-attention whose queries are the evolving
    tokens (initially the point tokens and a zero readout token, no positional encoding) and whose keys and
    values are the original tokens, the positional encoding added to the keys; a final LayerNorm; Xavier
    initialisation. `kind="self"`: self-attention over the evolving tokens with the positional encoding on
    queries and keys and no final LayerNorm (the plugin's earlier variant).
    """

    def __init__(
        self, d_model: int, n_heads: int, n_layers: int, dim_ff: int, dropout: float, kind: str = "cross"
    ) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.kind = kind
        self.layers = nn.ModuleList([_Block(d_model, n_heads, dim_ff, dropout) for _ in range(n_layers)])
        if kind == "cross":
            self.norm = nn.LayerNorm(d_model)
            for p in self.layers.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)
            # an nn.Embedding(1, d) in the authors' code: N(0, 1), the scale of the sinusoidal encodings
            self.readout_pos = nn.Parameter(torch.randn(d_model))
        else:
            self.norm = None
            self.readout_pos = nn.Parameter(torch.randn(d_model) * 0.02)

    def forward(self, tokens: Tensor, pos: Tensor, pad: Tensor) -> Tensor:
        B, T, D = tokens.shape
        x = torch.cat([tokens, tokens.new_zeros(B, 1, D)], dim=1)
        p = torch.cat([pos.to(x.dtype), self.readout_pos.to(x.dtype).view(1, 1, D).expand(B, 1, D)], dim=1)
        L = T + 1
        key_pad = torch.cat([pad, torch.zeros(B, 1, dtype=torch.bool, device=pad.device)], dim=1)
        blocked = key_pad[:, None, :].expand(B, L, L).clone()
        blocked[:, :T, T] = True  # point tokens do not see the readout token
        eye = torch.eye(L, dtype=torch.bool, device=pad.device)
        blocked &= ~eye  # every query can see itself (keeps fully padded rows finite)
        # A boolean mask (True = blocked) has no dtype to disagree with autocast's bf16/fp16 activations.
        mask = blocked.repeat_interleave(self.n_heads, dim=0)
        if self.kind == "cross":
            memory, keys = x, x + p  # fixed for all blocks
            for layer in self.layers:
                x = layer.attend(x, keys, memory, mask)
            return self.norm(x[:, -1])
        for layer in self.layers:
            x = layer(x, p, mask)
        return x[:, -1]


class _Block(nn.Module):
    def __init__(self, d_model: int, n_heads: int, dim_ff: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d_model, dim_ff), nn.ReLU(), nn.Dropout(dropout), nn.Linear(dim_ff, d_model))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.drop1 = nn.Dropout(dropout)
        self.drop2 = nn.Dropout(dropout)

    def forward(self, x: Tensor, pos: Tensor, mask: Tensor) -> Tensor:
        """Self-attention block: position on queries and keys, values the evolving tokens."""
        q = x + pos
        return self.attend(q, q, x, mask, residual=x)

    def attend(self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor, residual: Tensor | None = None) -> Tensor:
        """Post-norm attention (queries `q`, keys `k`, values `v`) + feed-forward; residual defaults to `q`."""
        x = q if residual is None else residual
        x = self.norm1(x + self.drop1(self.attn(q, k, v, attn_mask=mask, need_weights=False)[0]))
        return self.norm2(x + self.drop2(self.ff(x)))


class RISE2Model(nn.Module):
    """The network: observation (RGB, depth) -> readout feature -> DDIM action chunk."""

    def __init__(self, config: RISE2Config, load_weights: bool = True) -> None:
        super().__init__()
        self.config = config
        backend = select_backend(config.sparse_backend, config.device)
        self.sparse_encoder = SparseResNet(
            in_channels=3,
            out_channels=config.sparse_out_dim,
            planes=config.sparse_planes,
            strides=config.sparse_strides,
            dilations=config.sparse_dilations,
            init_dim=config.sparse_init_dim,
            bn_momentum=config.sparse_bn_momentum,
            backend=backend,
        )
        self.dense_encoder = DenseEncoder(config, load_weights)
        self.aligner = SpatialAligner(
            mlp_channels=config.aligner_mlp,
            planes=config.aligner_planes,
            strides=config.aligner_strides,
            dilations=config.aligner_dilations,
            out_channels=config.d_model,
            num_neighbors=config.aligner_num_neighbors,
            max_num_tokens=config.max_num_tokens,
            voxel_size=config.voxel_size_m,
            pos_temperature=config.pos_temperature,
            bn_momentum=config.sparse_bn_momentum,
            backend=backend,
        )
        self.transformer = ReadoutTransformer(
            config.d_model,
            config.n_heads,
            config.n_layers,
            config.dim_feedforward,
            config.dropout,
            config.transformer_type,
        )
        self.action_dim = config.action_feature.shape[0]
        self.head = ConditionalUnet1D(
            self.action_dim,
            config.d_model,
            config.unet_down_dims,
            config.unet_kernel_size,
            config.unet_n_groups,
            config.diffusion_step_embed_dim,
        )
        self.schedule = DDIMSchedule(
            config.num_train_timesteps,
            config.beta_schedule,
            config.beta_start,
            config.beta_end,
            config.prediction_type,
            config.clip_sample,
            config.clip_sample_range,
        )
        lo, hi = config.workspace_bounds
        tlo, thi = config.translation_bounds
        self.register_buffer("K", torch.tensor(config.camera_K, dtype=torch.float32), persistent=False)
        self.register_buffer("ws_lo", torch.tensor(lo, dtype=torch.float32), persistent=False)
        self.register_buffer("ws_hi", torch.tensor(hi, dtype=torch.float32), persistent=False)
        self.register_buffer("tr_lo", torch.tensor(tlo, dtype=torch.float32), persistent=False)
        self.register_buffer("tr_hi", torch.tensor(thi, dtype=torch.float32), persistent=False)
        self.depth_scale = 1e-3 if config.depth_unit == "mm" else 1.0
        self.last_stats: dict[str, float] = {}
        #: The last training batch's augmentation (R (B, 3, 3), t (B, 3), centre (B, 3)); None without one.
        self.last_motion: tuple[Tensor, Tensor, Tensor] | None = None

    # ------------------------------------------------------------------ action normalisation
    def normalize_actions(self, a: Tensor) -> Tensor:
        """(..., 10 n_arms) raw -> [-1, 1] (translation by the box, rot6d unchanged, gripper by its range)."""
        x = a.reshape(*a.shape[:-1], -1, 10).clone()
        x[..., :3] = 2 * (x[..., :3] - self.tr_lo) / (self.tr_hi - self.tr_lo) - 1
        g0, g1 = self.config.gripper_width_range_m
        x[..., 9] = 2 * (x[..., 9] - g0) / (g1 - g0) - 1
        return x.reshape(a.shape)

    def unnormalize_actions(self, x: Tensor) -> Tensor:
        a = x.reshape(*x.shape[:-1], -1, 10).clone()
        a[..., :3] = (a[..., :3] + 1) / 2 * (self.tr_hi - self.tr_lo) + self.tr_lo
        g0, g1 = self.config.gripper_width_range_m
        a[..., 9] = (a[..., 9] + 1) / 2 * (g1 - g0) + g0
        return a.reshape(x.shape)

    # ------------------------------------------------------------------ perception
    def point_map(self, depth: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 1, H, W) depth in the configured unit -> resized (B, h, w, 3) point map and validity mask."""
        cfg = self.config
        depth_m = depth.to(torch.float32) * self.depth_scale
        depth_m = resize_depth(depth_m, cfg.depth_resize_wh)[:, 0]
        K = scale_intrinsics(self.K, (cfg.camera_width, cfg.camera_height), cfg.depth_resize_wh)
        pts = depth_to_points(depth_m, K)
        valid = torch.isfinite(depth_m) & (depth_m > 0)
        return pts, valid

    def observe(
        self, depth: Tensor, actions: Tensor | None = None, augment: bool = False
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Depth -> point map (B, h, w, 3), validity, crop mask, and the actions, augmented if `augment`.

        With `augment`, one random rigid motion per sample (about the centre of its cropped cloud) moves the
        whole point map (voxels and dense reference coordinates follow) and the action targets. The crop is
        taken before the motion (as in the authors' code), so the cloud keeps its points.
        """
        # Geometry in float32 even under autocast (metric coordinates and rotations need the precision).
        with torch.autocast(device_type=depth.device.type, enabled=False):
            return self._observe(depth, actions, augment)

    def _observe(
        self, depth: Tensor, actions: Tensor | None, augment: bool
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        cfg = self.config
        pts, valid = self.point_map(depth)
        lo, hi = cfg.workspace_bounds
        mask = crop_mask(pts, lo, hi, valid)
        self.last_motion = None
        if augment and actions is not None:
            centre = cloud_centres(pts, mask)
            R, t = draw_motions(
                actions,
                centre,
                self.tr_lo,
                self.tr_hi,
                cfg.point_aug_translation_m,
                cfg.point_aug_rotation_deg,
                cfg.point_aug_max_tries,
            )
            pts = transform_points(pts, R, t, centre)
            actions = transform_actions(actions.float(), R, t, centre).to(actions.dtype)
            self.last_motion = (R, t, centre)
        return pts, valid, mask, actions

    def encode(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """Observation -> readout feature (B, d_model)."""
        pts, valid, mask, _ = self.observe(depth)
        return self.encode_points(rgb, pts, valid, mask)

    def encode_points(self, rgb: Tensor, pts: Tensor, valid: Tensor, mask: Tensor) -> Tensor:
        """Colour image + point map (see `observe`) -> readout feature (B, d_model)."""
        cfg = self.config
        B = rgb.shape[0]
        # Geometry stays float32 under autocast: voxel keys, means and metric distances need the precision.
        with torch.autocast(device_type=pts.device.type, enabled=False):
            coords, voxel_xyz, _ = voxelize(pts.float(), mask, cfg.voxel_size_m)
            feats = 2 * (voxel_xyz - self.ws_lo) / (self.ws_hi - self.ws_lo) - 1
        cloud = SparseTensor(feats=feats, stride=1, cache=CoordinateCache(coords, 1))
        seeds = self.sparse_encoder(cloud)
        seed_xyz = cell_means(cloud.cache, voxel_xyz, 1, seeds.stride)
        dense = self.dense_encoder(rgb)  # (B, C, h, w)
        h, w = dense.shape[-2:]
        with torch.autocast(device_type=pts.device.type, enabled=False):
            ref_xyz = pooled_point_map(pts.float(), valid, (h, w))
        ref_feats = dense.flatten(2).transpose(1, 2)
        tokens, pos, pad = self.aligner(seeds, seed_xyz, ref_xyz, ref_feats, B)
        self.last_stats = {
            "num_voxels": coords.shape[0] / B,
            "num_seeds": seeds.feats.shape[0] / B,
            "num_tokens": float(self.aligner.last_num_tokens.float().mean()),
        }
        return self.transformer(tokens, pos, pad)

    # ------------------------------------------------------------------ diffusion
    def compute_loss(
        self, rgb: Tensor, depth: Tensor, actions: Tensor, valid: Tensor | None = None, augment: bool = False
    ) -> Tensor:
        """Per-sample denoising loss (B,); `augment`: point-cloud augmentation (training only)."""
        pts, pvalid, mask, actions = self.observe(depth, actions, augment=augment)
        cond = self.encode_points(rgb, pts, pvalid, mask)
        x0 = self.normalize_actions(actions.float())
        noise = torch.randn_like(x0)
        t = torch.randint(0, self.schedule.num_train_timesteps, (x0.shape[0],), device=x0.device)
        pred = self.head(self.schedule.add_noise(x0, noise, t), t, cond)
        target = noise if self.config.prediction_type == "epsilon" else x0
        return masked_mse(pred.float(), target, valid)  # the loss in float32 (AMP: bf16/fp16 activations)

    @torch.no_grad()
    def generate(self, rgb: Tensor, depth: Tensor, noise: Tensor | None = None) -> Tensor:
        """Sample an action chunk (B, horizon, action_dim) in raw units."""
        cond = self.encode(rgb, depth)
        B = cond.shape[0]
        x = noise if noise is not None else torch.randn(B, self.config.horizon, self.action_dim, device=cond.device)
        # The DDIM iterate stays float32 (under autocast only the head's layers run in bf16/fp16).
        x = x.to(device=cond.device, dtype=torch.float32)
        n = self.config.num_inference_steps
        for t in self.schedule.timesteps(n):
            tt = torch.full((B,), t, device=cond.device, dtype=torch.long)
            x = self.schedule.step(self.head(x, tt, cond).float(), t, x, n)
        return self.unnormalize_actions(x)


class TemporalEnsembler:
    """ACT-style temporal ensembling: average, over all chunks covering the current step, with weights
    w_i = exp(-coeff * i), i = 0 for the oldest chunk."""

    def __init__(self, coeff: float, horizon: int) -> None:
        self.coeff = coeff
        self.horizon = horizon
        self.reset()

    def reset(self) -> None:
        self.chunks: list[tuple[Tensor, int]] = []  # (chunk (B, H, A), age)

    def update(self, chunk: Tensor) -> Tensor:
        self.chunks = [(c, age + 1) for c, age in self.chunks if age + 1 < self.horizon]
        self.chunks.append((chunk, 0))
        acts = torch.stack([c[:, age] for c, age in self.chunks], dim=0)  # (n, B, A), oldest first
        w = torch.exp(-self.coeff * torch.arange(len(self.chunks), dtype=acts.dtype, device=acts.device))
        return (acts * (w / w.sum()).view(-1, 1, 1)).sum(dim=0)


class RISE2Policy(PreTrainedPolicy):
    """RISE-2 for LeRobot. Construct through `lerobot.policies.factory.make_policy` or directly."""

    config_class = RISE2Config
    name = "rise2"

    def __init__(
        self,
        config: RISE2Config,
        dataset_stats: dict[str, dict[str, Any]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        self.config = config
        self._resolve_dataset_dependent(config, dataset_stats, dataset_meta)
        config.validate_features()
        self.model = RISE2Model(config, load_weights=not _LOADING_CHECKPOINT.get())
        self._jitter = None
        self.reset()

    # ------------------------------------------------------------------ construction helpers
    @staticmethod
    def _resolve_dataset_dependent(config: RISE2Config, stats: dict | None, meta: Any | None) -> None:
        visual = config.image_features
        depth_keys = [k for k in (getattr(meta, "depth_keys", None) or []) if k in visual]
        if config.depth_key is None:
            cands = depth_keys or [k for k, ft in visual.items() if ft.shape[0] == 1]
            if not cands:
                raise ValueError(f"no depth input among the VISUAL features {list(visual)}")
            config.depth_key = cands[0]
        if config.rgb_key is None:
            cands = [
                k for k, ft in visual.items() if k != config.depth_key and k not in depth_keys and ft.shape[0] == 3
            ]
            if not cands:
                raise ValueError(f"no 3-channel colour input among the VISUAL features {list(visual)}")
            config.rgb_key = cands[0]
        if config.depth_unit == "auto":
            mean = _stat_mean(stats, config.depth_key)
            if mean is None:
                logger.warning("depth_unit='auto' without dataset statistics: assuming millimetres")
                config.depth_unit = "mm"
            else:
                config.depth_unit = "mm" if mean > _AUTO_MM_THRESHOLD else "m"
        if config.camera_K is None:
            root = getattr(meta, "root", None)
            geometry = read_camera_intrinsics(root) if root is not None else None
            if geometry is None:
                raise ValueError(
                    "camera intrinsics unknown: give a dataset with meta/airexo.json or set "
                    "--policy.camera_K / camera_width / camera_height"
                )
            config.camera_width, config.camera_height, config.camera_K = geometry
        if config.camera_width is None or config.camera_height is None:
            _, h, w = visual[config.depth_key].shape
            config.camera_width, config.camera_height = int(w), int(h)
        RISE2Policy._resolve_action_range(config, stats)

    @staticmethod
    def _resolve_action_range(config: RISE2Config, stats: dict | None) -> None:
        """Fix the translation normalisation box in the config (stored in the checkpoint).

        "dataset" takes the min/max of the training actions' translations (all arms) from the statistics,
        widened by the margin and, with point augmentation, by its translation bound. Warns when training
        targets fall outside the box (DDIM clips to it, so they could not be predicted).
        """
        if config.action_translation_min is not None and config.action_translation_max is not None:
            lo, hi = config.translation_bounds
        else:
            lo, hi = config.translation_bounds
            amin, amax = _action_xyz_range(stats)
            if config.resolved_action_range == "dataset":
                if amin is None:
                    logger.warning(
                        "action_range='dataset' without action statistics: using the crop box widened by %.2f m",
                        config.action_range_margin_m,
                    )
                else:
                    aug = config.point_aug_translation_m if config.point_aug else (0.0, 0.0, 0.0)
                    pad = [config.action_range_margin_m + a for a in aug]
                    lo = tuple(float(v - p) for v, p in zip(amin, pad, strict=True))
                    hi = tuple(float(v + p) for v, p in zip(amax, pad, strict=True))
            config.action_translation_min = tuple(float(v) for v in lo)
            config.action_translation_max = tuple(float(v) for v in hi)
        amin, amax = _action_xyz_range(stats)
        if amin is not None and (np.any(amin < np.asarray(lo)) or np.any(amax > np.asarray(hi))):
            logger.warning(
                "training actions span %s .. %s m, outside the normalisation box %s .. %s: those targets cannot "
                "be predicted (use --policy.action_range=dataset or set action_translation_min/max)",
                np.round(amin, 3).tolist(),
                np.round(amax, 3).tolist(),
                list(lo),
                list(hi),
            )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs: Any) -> RISE2Policy:  # type: ignore[override]
        token = _LOADING_CHECKPOINT.set(True)
        try:
            return super().from_pretrained(pretrained_name_or_path, **kwargs)
        finally:
            _LOADING_CHECKPOINT.reset(token)

    # ------------------------------------------------------------------ LeRobot API
    def get_optim_params(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._ensembler = (
            TemporalEnsembler(self.config.temporal_ensemble_coeff, self.config.horizon)
            if self.config.temporal_ensemble_coeff is not None
            else None
        )

    def _inputs(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        rgb = batch[self.config.rgb_key]
        depth = batch[self.config.depth_key]
        if rgb.dim() == 5:  # (B, n_obs=1, C, H, W)
            rgb = rgb[:, -1]
        if depth.dim() == 5:
            depth = depth[:, -1]
        if rgb.dtype == torch.uint8:
            rgb = rgb.float() / 255.0
        return rgb.float(), depth

    def _augment(self, rgb: Tensor) -> Tensor:
        p = self.config.color_jitter_prob
        if p <= 0:
            return rgb
        if self._jitter is None:
            from torchvision.transforms import v2

            b, c, s, h = self.config.color_jitter
            self._jitter = v2.ColorJitter(brightness=b, contrast=c, saturation=s, hue=h)
        pick = torch.rand(rgb.shape[0]) < p
        if not bool(pick.any()):
            return rgb
        rgb = rgb.clone()
        for i in torch.nonzero(pick, as_tuple=True)[0].tolist():
            rgb[i] = self._jitter(rgb[i]).clamp(0, 1)
        return rgb

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        rgb, depth = self._inputs(batch)
        if self.training:
            rgb = self._augment(rgb)
        valid = None
        if self.config.do_mask_loss_for_padding and "action_is_pad" in batch:
            valid = ~batch["action_is_pad"]
        augment = self.training and self.config.point_aug
        per_sample = self.model.compute_loss(rgb, depth, batch[ACTION], valid, augment=augment)
        loss = per_sample.mean() if reduction == "mean" else per_sample
        info = {"loss": float(per_sample.mean().detach()), **self.model.last_stats}
        return loss, info

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """(B, horizon, action_dim) absolute actions (camera-frame xyz m, rot6d, gripper m)."""
        rgb, depth = self._inputs(batch)
        return self.model.generate(rgb, depth, noise=noise)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, action_dim) per call: pops the chunk queue or returns the temporal ensemble."""
        if self._ensembler is not None:
            return self._ensembler.update(self.predict_action_chunk(batch, noise=noise))
        if not self._queue:
            chunk = self.predict_action_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()
