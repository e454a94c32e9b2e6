"""Spatial aligner: inverse-distance interpolation of dense features at sparse seed points, shared MLP,
second sparse network, and conversion to padded point tokens with sparse positional encoding."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .sparse import CoordinateCache, SparseResNet, SparseTensor, TorchBackend, cell_means


def _at_least_float32(x: Tensor) -> Tensor:
    """bf16/fp16 -> float32; float32/float64 unchanged."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def idw_interpolate(seeds: Tensor, refs: Tensor, ref_feats: Tensor, k: int = 3, eps: float = 1e-6) -> Tensor:
    """Weighted spatial interpolation (paper eq. 1) for one sample.

    f*(c) = sum_j f_j / dist(c, n_j) / sum_j 1 / dist(c, n_j) over the `k` nearest references n_j.
    `eps` is added to the distances so that a seed lying exactly on a reference stays finite.

    Args:
        seeds: (n, 3) seed coordinates.
        refs: (m, 3) reference coordinates of the dense features.
        ref_feats: (m, C) dense features.
    Returns:
        (n, C) interpolated features.
    """
    if seeds.shape[0] == 0:
        return ref_feats.new_zeros(0, ref_feats.shape[1])
    k = min(k, refs.shape[0])
    dist = torch.cdist(seeds.unsqueeze(0), refs.unsqueeze(0), compute_mode="donot_use_mm_for_euclid_dist")[0]
    d, idx = torch.topk(dist, k, dim=1, largest=False, sorted=True)
    w = 1.0 / (d + eps)
    w = w / w.sum(dim=1, keepdim=True)
    return (ref_feats[idx] * w.unsqueeze(-1)).sum(dim=1)


class SharedMLP(nn.Module):
    """Point-wise Linear-BN-ReLU layers with channel sizes `channels` (input first)."""

    def __init__(self, channels: tuple[int, ...], bn_momentum: float = 0.1) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for a, b in zip(channels[:-1], channels[1:], strict=True):
            layers += [nn.Linear(a, b, bias=False), nn.BatchNorm1d(b, momentum=bn_momentum), nn.ReLU()]
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        if self.training and x.shape[0] <= 1:  # batch norm needs two rows; use running stats otherwise
            self.net.eval()
            try:
                return self.net(x)
            finally:
                self.net.train()
        return self.net(x)


class SparsePositionalEncoding(nn.Module):
    """Sinusoidal encoding of continuous token positions (in voxel units), d/3 channels per axis."""

    def __init__(self, d_model: int, voxel_size: float, temperature: float = 10000.0) -> None:
        super().__init__()
        steps = (d_model // 3) // 2 * 2
        self.dims = (steps, steps, d_model - 2 * steps)
        self.voxel_size = voxel_size
        self.temperature = temperature

    def forward(self, xyz: Tensor) -> Tensor:
        """(..., 3) metres -> (..., d_model)."""
        out = []
        for axis, n in enumerate(self.dims):
            i = torch.arange(n // 2, device=xyz.device, dtype=xyz.dtype)
            freq = self.temperature ** (-2.0 * i / n)
            arg = (xyz[..., axis : axis + 1] / self.voxel_size) * freq
            out.append(torch.stack([arg.sin(), arg.cos()], dim=-1).flatten(-2))
        return torch.cat(out, dim=-1)


class SpatialAligner(nn.Module):
    """Fuse geometric seed features with dense semantic features by 3D position, then tokenize."""

    def __init__(
        self,
        mlp_channels: tuple[int, ...],
        planes: tuple[int, ...],
        strides: tuple[int, ...],
        dilations: tuple[int, ...],
        out_channels: int,
        num_neighbors: int,
        max_num_tokens: int,
        voxel_size: float,
        pos_temperature: float = 10000.0,
        bn_momentum: float = 0.1,
        backend: TorchBackend | None = None,
    ) -> None:
        super().__init__()
        self.num_neighbors = num_neighbors
        self.max_num_tokens = max_num_tokens
        self.out_channels = out_channels
        self.mlp = SharedMLP(mlp_channels, bn_momentum)
        self.net = SparseResNet(mlp_channels[-1], out_channels, planes, strides, dilations, None, bn_momentum, backend)
        self.pos = SparsePositionalEncoding(out_channels, voxel_size, pos_temperature)

    def interpolate(self, seeds: SparseTensor, seed_xyz: Tensor, ref_xyz: Tensor, ref_feats: Tensor) -> Tensor:
        """Per-seed interpolated dense features (N, C_dense); `ref_xyz` (B, m, 3), `ref_feats` (B, m, C)."""
        b = seeds.coords[:, 0]
        # float32 throughout (also under autocast, where the dense features arrive in bf16/fp16): metric
        # distances and their inverse weights need the precision, and index_put needs one dtype.
        with torch.autocast(device_type=ref_feats.device.type, enabled=False):
            feats, seed_xyz, ref_xyz = (_at_least_float32(x) for x in (ref_feats, seed_xyz, ref_xyz))
            out = feats.new_zeros(seed_xyz.shape[0], feats.shape[-1])
            for i in range(feats.shape[0]):
                rows = torch.nonzero(b == i, as_tuple=True)[0]
                if rows.numel():
                    out[rows] = idw_interpolate(seed_xyz[rows], ref_xyz[i], feats[i], self.num_neighbors).to(
                        out.dtype
                    )
        return out

    def forward(
        self,
        seeds: SparseTensor,
        seed_xyz: Tensor,
        ref_xyz: Tensor,
        ref_feats: Tensor,
        batch_size: int,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Returns tokens (B, T, D), positional encodings (B, T, D) and padding mask (B, T) (True = pad).

        Args:
            seeds: sparse-encoder output (geometric features at the seed points).
            seed_xyz: (N, 3) metric position of every seed (mean of its points).
            ref_xyz: (B, m, 3) reference coordinates of the dense features.
            ref_feats: (B, m, C) dense features.
        """
        sem = self.interpolate(seeds, seed_xyz, ref_xyz, ref_feats)
        fused = self.mlp(torch.cat([seeds.feats, sem], dim=1))
        # As in the reference implementation (a MinkowskiEngine tensor re-created from the seed coordinates),
        # the seed coordinates (multiples of the encoder stride, in voxels) are a stride-1 grid here: conv1's
        # dilation then reaches the neighbouring seeds, and the strides set the token cell size.
        out = self.net(SparseTensor(feats=fused, stride=1, cache=CoordinateCache(seeds.coords, 1)))
        coords = out.coords
        xyz = cell_means(out.cache, seed_xyz, 1, out.stride)
        with torch.autocast(device_type=xyz.device.type, enabled=False):
            pos = self.pos(_at_least_float32(xyz))  # not in half precision: the arguments reach hundreds of rad
        T = self.max_num_tokens
        tokens = out.feats.new_zeros(batch_size, T, self.out_channels)
        pos_emb = pos.new_zeros(batch_size, T, self.out_channels)
        pad = torch.ones(batch_size, T, dtype=torch.bool, device=out.feats.device)
        b = coords[:, 0]
        # Rows are sorted by (b, x, y, z): rank of each row inside its sample.
        counts = torch.bincount(b, minlength=batch_size)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(b.numel(), device=b.device) - starts[b]
        keep = rank < T
        tokens[b[keep], rank[keep]] = out.feats[keep]
        pos_emb[b[keep], rank[keep]] = pos[keep]
        pad[b[keep], rank[keep]] = False
        self.last_num_tokens = counts.detach()
        return tokens, pos_emb, pad
