"""Configuration of the RISE-2 policy (AirExo-2 paper, §3.2 and Appendix B) for LeRobot."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig

#: Point-cloud crop boxes of Appendix B, camera frame, metres: (min xyz, max xyz).
WORKSPACE_PRESETS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "teleop": ((-0.70, -0.30, 0.90), (0.70, 0.55, 1.55)),
    "airexo": ((-0.70, -0.30, 0.75), (0.70, 0.45, 1.40)),
}

#: Action translation normalisation boxes of the authors' code (camera frame, m), per data kind: larger than the
#: crop boxes, so that targets outside the cloud (and augmented targets) stay inside [-1, 1] after normalisation.
ACTION_RANGE_PRESETS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "teleop": ((-0.90, -0.50, 0.60), (0.90, 0.75, 1.75)),
    "airexo": ((-0.90, -0.50, 0.45), (0.90, 0.65, 1.60)),
}

#: Values of `action_range`.
ACTION_RANGE_MODES = ("auto", "teleop", "airexo", "dataset", "workspace")

#: Values of `transformer_type`.
TRANSFORMER_TYPES = ("cross", "self")

#: Default input resolution (width, height) of each dense backbone (Appendix B, "Image").
DENSE_DEFAULT_RESIZE_WH: dict[str, tuple[int, int]] = {"dinov2": (448, 252), "resnet18": (640, 360)}

#: Default weight source of each dense backbone when `dense_weights == "default"`.
DENSE_DEFAULT_WEIGHTS: dict[str, str] = {"dinov2": "facebook/dinov2-base", "resnet18": "IMAGENET1K_V1"}


@PreTrainedConfig.register_subclass("rise2")
@dataclass
class RISE2Config(PreTrainedConfig):
    """RISE-2: sparse 3D encoder + dense 2D encoder + spatial aligner + transformer + diffusion head.

    Defaults reproduce Appendix B of the AirExo-2 paper (DINOv2-base with LoRA, 5 mm voxels, M=3 aligner,
    4-block transformer with d_model 512 / d_ff 2048, CNN diffusion head with 100 train / 20 inference DDIM
    steps, horizon 20) and, where the paper is silent, the authors' public code (cross-attention transformer
    blocks with a final LayerNorm, U-Net down dims (256, 512), LoRA also on the patch embedding, point-cloud
    augmentation, the larger action normalisation boxes). Every size is configurable so that tests can run
    tiny models on a CPU; the plugin's earlier variants stay selectable (`transformer_type="self"`,
    `unet_down_dims=(256, 512, 1024)`, `lora_patch_embed=False`, `point_aug=False`, `action_range="workspace"`).

    Observation / action layout:
        n_obs_steps: Observation frames fed to the policy; RISE-2 uses only the current frame (must be 1).
        horizon: Length of the predicted action chunk (paper: 20).
        n_action_steps: Actions executed from each predicted chunk by `select_action` before predicting again
            (ignored when `temporal_ensemble_coeff` is set).
        temporal_ensemble_coeff: If set, `select_action` predicts a chunk at every step and returns the
            exponentially weighted average (ACT, w_i = exp(-coeff * i), w_0 the oldest prediction) of all
            chunks that cover the current step. None disables ensembling.
        rgb_key: Colour camera feature. None: resolved at construction (first non-depth VISUAL input).
        depth_key: Depth feature (1 channel). None: resolved from `dataset_meta.depth_keys` (or the first
            1-channel VISUAL input).
        depth_unit: Unit of the depth tensors the policy receives: "mm" (LeRobot default
            `--dataset.depth_output_unit=mm`), "m", or "auto" (decided at construction from the dataset depth
            statistics, then stored; falls back to "mm" when no statistics are given).
        camera_width: Width in pixels of the image that `camera_K` refers to. None: read from
            `<dataset root>/meta/airexo.json` at construction.
        camera_height: Height in pixels of the image that `camera_K` refers to (see `camera_width`).
        camera_K: 3x3 pinhole intrinsics (row-major nested list) of the depth/colour camera at
            `camera_width` x `camera_height`. None: read from `meta/airexo.json`. Stored in the checkpoint, so a
            trained policy needs no dataset at inference time.
        action_range: Where the translation normalisation box (mapped to [-1, 1], the range DDIM clips to)
            comes from: "teleop" / "airexo" (the authors' boxes `ACTION_RANGE_PRESETS`, larger than the crop
            boxes), "dataset" (the training actions' min/max from the dataset statistics, widened by
            `action_range_margin_m` and, with point augmentation, by its translation), "workspace" (the crop
            box; the pre-2026 behaviour, which cannot reach targets outside the crop) or "auto" (default: the
            preset of `workspace` for "teleop"/"airexo", "dataset" for a custom workspace). Resolved at
            construction into `action_translation_min/max`, which are stored in the checkpoint.
        action_range_margin_m: Margin added on each side of the dataset range for `action_range="dataset"`.
        action_translation_min: Lower corner (xyz, m, camera frame) used to normalise TCP translations to
            [-1, 1]. None: from `action_range`; set explicitly it overrides `action_range`.
        action_translation_max: Upper corner of the translation normalisation box (see `action_translation_min`).
        gripper_width_range_m: (min, max) gripper width in metres mapped to [-1, 1].
        normalization_mapping: LeRobot processor normalisation per feature type. All IDENTITY: the policy
            normalises images (ImageNet statistics) and actions (workspace box) itself.

    Point cloud (Appendix B, "Point Cloud"):
        workspace: Crop-box preset: "airexo" (in-the-wild data), "teleop" (teleoperated data) or "custom"
            (then `workspace_min` / `workspace_max` must be given).
        workspace_min: Explicit lower corner of the crop box (m, camera frame); overrides the preset.
        workspace_max: Explicit upper corner of the crop box; overrides the preset.
        depth_resize_wh: (width, height) the depth image is resized to (nearest) before back-projection;
            intrinsics are rescaled accordingly (paper: 640 x 360).
        voxel_size_m: Voxel edge for point-cloud quantisation (paper: 5 mm).

    Point-cloud augmentation (training only; authors' code, `train.augmentation.point`):
        point_aug: Randomly move the scene in training: one rigid motion per sample, a rotation by Euler
            angles drawn uniformly in +-`point_aug_rotation_deg` about the centre of the cropped cloud, then a
            translation drawn uniformly in +-`point_aug_translation_m`; the same motion is applied to the
            points, the reference coordinates of the dense features and the action targets (translations and
            rotations). A draw that would move a target outside the normalisation box is drawn again (up to
            `point_aug_max_tries`, then the sample is left unaugmented). Never applied in eval mode.
        point_aug_translation_m: Per-axis translation bound (authors: 0.2 m).
        point_aug_rotation_deg: Per-axis Euler-angle bound (authors: 30 degrees).
        point_aug_max_tries: Draws per sample before giving up (see `point_aug`).

    Sparse encoder (Appendix B table, "Sparse Encoder" column; MinkResNet-style, xyz-only input):
        sparse_backend: Sparse convolution implementation: "torch" (pure PyTorch, default, exact), "spconv"
            (only on CUDA; CPU use falls back to "torch" because of spconv#679 and its CUDA-only backward) or
            "minkowski" (accepted; currently computed with the "torch" kernels, which follow MinkowskiEngine
            semantics).
        sparse_init_dim: Channels of init_conv (k=3, followed by 2x mean pooling).
        sparse_planes: Output channels of conv1..conv4 (one residual basic block each).
        sparse_strides: Stride of conv1..conv4.
        sparse_dilations: Dilation of conv1..conv4 (kernel offsets are dilation x tensor stride, as in
            MinkowskiEngine).
        sparse_out_dim: Channels of final_conv (k=1), i.e. of the geometric seed features.
        sparse_bn_momentum: Momentum of the batch norms in both sparse networks.

    Dense encoder (Appendix B, "Policy"):
        dense_backbone: "dinov2" (transformers `Dinov2Model`) or "resnet18" (torchvision).
        dense_weights: Weight source: "default" (dinov2: "facebook/dinov2-base" from the Hugging Face hub
            cache / hub; resnet18: torchvision "IMAGENET1K_V1"), a local directory (DINOv2,
            `save_pretrained` layout) or file (ResNet-18 state dict), a hub id, or None for random
            initialisation (tests, timing).
        dense_finetune: "lora" (DINOv2 only: frozen backbone + LoRA adapters), "full", "frozen", or "auto"
            (lora for dinov2, full for resnet18).
        lora_rank: LoRA rank.
        lora_alpha: LoRA alpha (scaling alpha / sqrt(rank) with rsLoRA).
        lora_dropout: Dropout on the LoRA branch.
        lora_patch_embed: Also adapt DINOv2's patch-embedding projection (a conv; authors' code: yes).
        dense_out_dim: Channels of the projected 2D feature map (paper: 128).
        image_resize_wh: (width, height) the colour image is resized to. None: 448 x 252 for DINOv2,
            640 x 360 for ResNet-18. For DINOv2 both must be multiples of the patch size.
        dino_hidden_size: Hidden size of a randomly initialised DINOv2 (only when `dense_weights` is None).
        dino_num_layers: Transformer layers of a randomly initialised DINOv2.
        dino_num_heads: Attention heads of a randomly initialised DINOv2.
        dino_patch_size: Patch size of a randomly initialised DINOv2.
        dense_backbone_config_json: Filled in automatically: the backbone architecture (JSON), so that
            `from_pretrained` rebuilds it without downloading weights. Leave None.
        color_jitter_prob: Fraction of training colour images augmented with colour jitter (paper: 0.2).
        color_jitter: (brightness, contrast, saturation, hue) jitter strengths (paper: 0.4, 0.4, 0.2, 0.1).

    Spatial aligner (Appendix B table, "Spatial Aligner" column):
        aligner_num_neighbors: M, the number of nearest dense-feature coordinates interpolated per seed.
        aligner_mlp: Channel sizes of the shared MLP including its input (sparse_out_dim + dense_out_dim);
            paper (256, 256, 256), i.e. two Linear-BN-ReLU layers.
        aligner_planes: Output channels of the aligner's conv1..conv4 (residual basic blocks).
        aligner_strides: Strides of the aligner's conv1..conv4. As in the reference implementation, this
            network sees the seed coordinates (multiples of the encoder stride 4, in voxels) as a stride-1
            grid, so conv1 (stride 4, dilation 4) keeps the seed set and reaches the neighbouring seeds, and
            the tokens end up on 4*2*2*2 = 32-voxel cells (16 cm with 5 mm voxels).
        aligner_dilations: Dilations of the aligner's conv1..conv4.
        max_num_tokens: Upper bound of point tokens per sample after the aligner (extra tokens are dropped).

    Action generator:
        d_model: Token / readout channels (paper: 512); also the aligner's final_conv width.
        n_heads: Attention heads.
        n_layers: Transformer blocks (paper: 4).
        transformer_type: "cross" (authors' code: DETR decoder layers without self-attention; the queries
            start as the point tokens plus a zero readout token and evolve, the keys/values stay the original
            tokens, the positional encoding is added to the keys only, post-norm, a final LayerNorm, Xavier
            initialisation) or "self" (the plugin's earlier variant: self-attention over the evolving tokens,
            positional encoding on queries and keys, no final LayerNorm). In both, point tokens attend to point
            tokens and the readout token to all.
        dim_feedforward: Feed-forward width (paper: 2048).
        dropout: Transformer dropout.
        pos_temperature: Temperature of the sparse sinusoidal positional encoding.
        unet_down_dims: Channels of the 1-D conditional U-Net levels (Diffusion Policy's CNN head; authors'
            code: (256, 512), 19.6 M parameters; Diffusion Policy's default (256, 512, 1024) is selectable).
        unet_kernel_size: Temporal kernel of the U-Net convolutions.
        unet_n_groups: Group-norm groups in the U-Net.
        diffusion_step_embed_dim: Width of the diffusion-step embedding.
        num_train_timesteps: Diffusion steps in training (paper: 100).
        num_inference_steps: DDIM steps at inference (paper: 20).
        beta_schedule: "squaredcos_cap_v2", "linear" or "scaled_linear".
        beta_start: First beta of the linear schedules.
        beta_end: Last beta of the linear schedules.
        prediction_type: "epsilon" (predict the noise) or "sample" (predict the clean actions).
        clip_sample: Clip the predicted clean sample to [-clip_sample_range, clip_sample_range] during DDIM.
        clip_sample_range: See `clip_sample`.
        do_mask_loss_for_padding: Ignore padded actions (past the episode end) in the loss.

    Training presets (Appendix B, "Training"):
        optimizer_lr: Peak learning rate (paper: 3e-4).
        optimizer_betas: AdamW betas.
        optimizer_eps: AdamW epsilon.
        optimizer_weight_decay: AdamW weight decay.
        scheduler_warmup_steps: Linear warm-up steps before cosine decay (paper: 2000).
    """

    # Observation / action layout.
    n_obs_steps: int = 1
    horizon: int = 20
    n_action_steps: int = 20
    temporal_ensemble_coeff: float | None = None
    rgb_key: str | None = None
    depth_key: str | None = None
    depth_unit: str = "auto"
    camera_width: int | None = None
    camera_height: int | None = None
    camera_K: list[list[float]] | None = None
    action_range: str = "auto"
    action_range_margin_m: float = 0.05
    action_translation_min: tuple[float, float, float] | None = None
    action_translation_max: tuple[float, float, float] | None = None
    gripper_width_range_m: tuple[float, float] = (0.0, 0.1)
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # Point cloud.
    workspace: str = "airexo"
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    depth_resize_wh: tuple[int, int] = (640, 360)
    voxel_size_m: float = 0.005

    # Point-cloud augmentation (training only).
    point_aug: bool = True
    point_aug_translation_m: tuple[float, float, float] = (0.2, 0.2, 0.2)
    point_aug_rotation_deg: tuple[float, float, float] = (30.0, 30.0, 30.0)
    point_aug_max_tries: int = 10

    # Sparse encoder.
    sparse_backend: str = "torch"
    sparse_init_dim: int = 32
    sparse_planes: tuple[int, int, int, int] = (32, 64, 128, 128)
    sparse_strides: tuple[int, int, int, int] = (1, 1, 1, 2)
    sparse_dilations: tuple[int, int, int, int] = (1, 2, 4, 8)
    sparse_out_dim: int = 128
    sparse_bn_momentum: float = 0.1

    # Dense encoder.
    dense_backbone: str = "dinov2"
    dense_weights: str | None = "default"
    dense_finetune: str = "auto"
    lora_rank: int = 16
    lora_alpha: float = 16.0
    lora_dropout: float = 0.1
    lora_patch_embed: bool = True
    dense_out_dim: int = 128
    image_resize_wh: tuple[int, int] | None = None
    dino_hidden_size: int = 768
    dino_num_layers: int = 12
    dino_num_heads: int = 12
    dino_patch_size: int = 14
    dense_backbone_config_json: str | None = None
    color_jitter_prob: float = 0.2
    color_jitter: tuple[float, float, float, float] = (0.4, 0.4, 0.2, 0.1)

    # Spatial aligner.
    aligner_num_neighbors: int = 3
    aligner_mlp: tuple[int, ...] = (256, 256, 256)
    aligner_planes: tuple[int, int, int, int] = (256, 256, 512, 512)
    aligner_strides: tuple[int, int, int, int] = (4, 2, 2, 2)
    aligner_dilations: tuple[int, int, int, int] = (4, 1, 1, 1)
    max_num_tokens: int = 150

    # Action generator.
    d_model: int = 512
    n_heads: int = 8
    n_layers: int = 4
    transformer_type: str = "cross"
    dim_feedforward: int = 2048
    dropout: float = 0.1
    pos_temperature: float = 10000.0
    unet_down_dims: tuple[int, ...] = (256, 512)
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    diffusion_step_embed_dim: int = 256
    num_train_timesteps: int = 100
    num_inference_steps: int = 20
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    do_mask_loss_for_padding: bool = False

    # Training presets.
    optimizer_lr: float = 3e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    scheduler_warmup_steps: int = 2000

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(f"RISE-2 uses only the current observation: n_obs_steps must be 1, got {self.n_obs_steps}")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps must be in [1, horizon={self.horizon}], got {self.n_action_steps}")
        if self.depth_unit not in ("auto", "mm", "m"):
            raise ValueError(f"depth_unit must be 'auto', 'mm' or 'm', got {self.depth_unit!r}")
        if self.workspace not in (*WORKSPACE_PRESETS, "custom"):
            raise ValueError(f"workspace must be one of {[*WORKSPACE_PRESETS, 'custom']}, got {self.workspace!r}")
        if self.workspace == "custom" and (self.workspace_min is None or self.workspace_max is None):
            raise ValueError("workspace='custom' needs workspace_min and workspace_max")
        lo, hi = self.workspace_bounds
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"empty workspace box {lo} .. {hi}")
        if self.action_range not in ACTION_RANGE_MODES:
            raise ValueError(f"action_range must be one of {list(ACTION_RANGE_MODES)}, got {self.action_range!r}")
        if self.transformer_type not in TRANSFORMER_TYPES:
            raise ValueError(
                f"transformer_type must be one of {list(TRANSFORMER_TYPES)}, got {self.transformer_type!r}"
            )
        if any(v < 0 for v in (*self.point_aug_translation_m, *self.point_aug_rotation_deg)):
            raise ValueError("point_aug_translation_m / point_aug_rotation_deg must be >= 0")
        if self.sparse_backend not in ("torch", "spconv", "minkowski"):
            raise ValueError(f"sparse_backend must be 'torch', 'spconv' or 'minkowski', got {self.sparse_backend!r}")
        if self.dense_backbone not in DENSE_DEFAULT_RESIZE_WH:
            raise ValueError(
                f"dense_backbone must be one of {list(DENSE_DEFAULT_RESIZE_WH)}, got {self.dense_backbone!r}"
            )
        if self.dense_finetune not in ("auto", "lora", "full", "frozen"):
            raise ValueError(f"dense_finetune must be auto/lora/full/frozen, got {self.dense_finetune!r}")
        if self.dense_finetune == "lora" and self.dense_backbone != "dinov2":
            raise ValueError("dense_finetune='lora' is only supported for the dinov2 backbone")
        if self.aligner_mlp[0] != self.sparse_out_dim + self.dense_out_dim:
            raise ValueError(
                f"aligner_mlp[0] ({self.aligner_mlp[0]}) must equal sparse_out_dim + dense_out_dim "
                f"({self.sparse_out_dim + self.dense_out_dim})"
            )
        if self.aligner_num_neighbors < 1:
            raise ValueError("aligner_num_neighbors must be >= 1")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.d_model % 2:
            raise ValueError("d_model must be even (sinusoidal positional encoding)")
        factor = 2 ** (len(self.unet_down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(f"horizon ({self.horizon}) must be a multiple of {factor} (U-Net downsampling)")
        if any(d % self.unet_n_groups for d in self.unet_down_dims):
            raise ValueError("every unet_down_dims entry must be divisible by unet_n_groups")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type!r}")
        if self.beta_schedule not in ("squaredcos_cap_v2", "linear", "scaled_linear"):
            raise ValueError(f"unsupported beta_schedule {self.beta_schedule!r}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("num_inference_steps must be in [1, num_train_timesteps]")
        if self.camera_K is not None and (len(self.camera_K) != 3 or any(len(r) != 3 for r in self.camera_K)):
            raise ValueError("camera_K must be a 3x3 nested list")
        if self.dense_backbone == "dinov2":
            w, h = self.resolved_image_resize_wh
            if self.dense_weights is None and (w % self.dino_patch_size or h % self.dino_patch_size):
                raise ValueError(f"image_resize_wh {w}x{h} must be multiples of dino_patch_size {self.dino_patch_size}")

    # ------------------------------------------------------------------ derived values
    @property
    def workspace_bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(min xyz, max xyz) of the point-cloud crop box."""
        lo, hi = WORKSPACE_PRESETS.get(self.workspace, (None, None))
        lo = tuple(self.workspace_min) if self.workspace_min is not None else lo
        hi = tuple(self.workspace_max) if self.workspace_max is not None else hi
        return lo, hi  # type: ignore[return-value]

    @property
    def resolved_action_range(self) -> str:
        """`action_range` with "auto" resolved (preset of the workspace, else "dataset")."""
        if self.action_range != "auto":
            return self.action_range
        return self.workspace if self.workspace in ACTION_RANGE_PRESETS else "dataset"

    @property
    def translation_bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(min xyz, max xyz) used to normalise action translations.

        Explicit `action_translation_min/max` win; otherwise the preset box of `action_range`, or for
        "dataset" (not yet resolved from statistics) and "workspace" the crop box, for "dataset" widened by
        the margin and the augmentation translation.
        """
        mode = self.resolved_action_range
        if mode in ACTION_RANGE_PRESETS:
            lo, hi = ACTION_RANGE_PRESETS[mode]
        else:
            lo, hi = self.workspace_bounds
            if mode == "dataset":
                aug = self.point_aug_translation_m if self.point_aug else (0.0, 0.0, 0.0)
                pad = [self.action_range_margin_m + t for t in aug]
                lo = tuple(a - p for a, p in zip(lo, pad, strict=True))
                hi = tuple(b + p for b, p in zip(hi, pad, strict=True))
        lo = tuple(self.action_translation_min) if self.action_translation_min is not None else lo
        hi = tuple(self.action_translation_max) if self.action_translation_max is not None else hi
        return lo, hi

    @property
    def resolved_image_resize_wh(self) -> tuple[int, int]:
        """Colour-image input size of the dense backbone."""
        if self.image_resize_wh is not None:
            return tuple(self.image_resize_wh)  # type: ignore[return-value]
        return DENSE_DEFAULT_RESIZE_WH[self.dense_backbone]

    @property
    def resolved_dense_finetune(self) -> str:
        """Fine-tuning mode of the dense backbone with "auto" resolved."""
        if self.dense_finetune != "auto":
            return self.dense_finetune
        return "lora" if self.dense_backbone == "dinov2" else "full"

    # ------------------------------------------------------------------ LeRobot interface
    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
        )

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig:
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        visual = self.image_features
        if self.rgb_key is not None and self.rgb_key not in visual:
            raise ValueError(f"rgb_key {self.rgb_key!r} is not a VISUAL input feature ({list(visual)})")
        if self.depth_key is not None and self.depth_key not in visual:
            raise ValueError(f"depth_key {self.depth_key!r} is not a VISUAL input feature ({list(visual)})")
        if self.action_feature is None:
            raise ValueError("RISE-2 needs an 'action' output feature")
        dim = self.action_feature.shape[0]
        if dim % 10:
            raise ValueError(f"action dim {dim} is not 10 per arm (xyz, rot6d, gripper)")
