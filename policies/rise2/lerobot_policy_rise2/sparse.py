"""Sparse 3D convolution in pure PyTorch (MinkowskiEngine semantics) plus optional backends.

A sparse tensor is a set of occupied integer coordinates `(batch, x, y, z)` with one feature row each and a
*tensor stride* `s` (all spatial coordinates are multiples of `s`, as in MinkowskiEngine).

* Coordinates are hashed into one int64 key per row; every coordinate set is kept sorted by key, so
  neighbour lookups are a `torch.searchsorted` per kernel offset.
* A convolution with kernel size `k`, stride `t` and dilation `d` on a tensor of stride `s` produces the
  output coordinates `floor(c / (s t)) * (s t)` (the same set as `t x` pooling) and, for every kernel offset
  `o` in `{-(k//2) .. k//2}^3` (odd `k`; `{0 .. k-1}` for even `k`), adds `W_o^T f(c_out + o d s)` for every
  existing input `c_out + o d s`. This equals `torch.nn.functional.conv3d(stride=t, dilation=d,
  padding=d (k//2))` on the densified grid (spacing `s`), sampled at the output coordinates.
* The work is a gather + matmul + `index_add_` per offset, so autograd gives exact gradients.

Kernel maps and coordinate sets are cached per forward pass in a `CoordinateCache` shared by all tensors
derived from the same input.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

logger = logging.getLogger(__name__)

_BITS = 16
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
#: Coordinates (in voxels) must satisfy |c| < COORD_LIMIT so that kernel offsets never overflow the hash.
COORD_LIMIT = 1 << (_BITS - 2)


def hash_coords(coords: Tensor) -> Tensor:
    """(N, 4) int64 `(b, x, y, z)` -> (N,) int64 keys, ordered lexicographically by (b, x, y, z)."""
    c = coords.long()
    x = (c[:, 1] + _OFFSET) & _MASK
    y = (c[:, 2] + _OFFSET) & _MASK
    z = (c[:, 3] + _OFFSET) & _MASK
    return (c[:, 0] << (3 * _BITS)) | (x << (2 * _BITS)) | (y << _BITS) | z


def unhash_coords(keys: Tensor) -> Tensor:
    """Inverse of `hash_coords`."""
    b = keys >> (3 * _BITS)
    x = ((keys >> (2 * _BITS)) & _MASK) - _OFFSET
    y = ((keys >> _BITS) & _MASK) - _OFFSET
    z = (keys & _MASK) - _OFFSET
    return torch.stack([b, x, y, z], dim=1)


def check_coords(coords: Tensor) -> None:
    """Raise if spatial coordinates are out of the hashable range."""
    if coords.numel() and int(coords[:, 1:].abs().max()) >= COORD_LIMIT:
        raise ValueError(f"sparse coordinates exceed +-{COORD_LIMIT} voxels; use a larger voxel size")
    if coords.numel() and int(coords[:, 0].min()) < 0:
        raise ValueError("negative batch index in sparse coordinates")


def kernel_offsets(kernel_size: int) -> list[tuple[int, int, int]]:
    """Kernel offsets in (x, y, z) order matching the flattened `conv3d` weight `(kx, ky, kz)`."""
    lo = -(kernel_size // 2) if kernel_size % 2 else 0
    r = range(lo, lo + kernel_size)
    return list(itertools.product(r, r, r))


@dataclass
class KernelMap:
    """Input/output row pairs of one convolution, one entry per kernel offset (None: offset unused)."""

    pairs: list[tuple[Tensor, Tensor] | None]
    n_out: int
    identity_offset: int | None = None  # offset whose map is the identity (submanifold centre)


class CoordinateCache:
    """Coordinate sets per tensor stride and kernel maps, shared by the tensors of one forward pass."""

    def __init__(self, coords: Tensor, stride: int = 1) -> None:
        check_coords(coords)
        self.base_stride = stride
        self.coords: dict[int, Tensor] = {stride: coords}
        self.keys: dict[int, Tensor] = {stride: hash_coords(coords)}
        self.down_maps: dict[tuple[int, int], Tensor] = {}
        self.kernel_maps: dict[tuple[int, int, int, int], KernelMap] = {}

    def coords_at(self, stride: int) -> Tensor:
        """Sorted coordinate set at `stride` (a multiple of the base stride)."""
        if stride not in self.coords:
            if stride % self.base_stride:
                raise ValueError(f"stride {stride} is not a multiple of the base stride {self.base_stride}")
            base = self.coords[self.base_stride]
            down = base.clone()
            down[:, 1:] = torch.div(base[:, 1:], stride, rounding_mode="floor") * stride
            keys, inverse = torch.unique(hash_coords(down), sorted=True, return_inverse=True)
            self.keys[stride] = keys
            self.coords[stride] = unhash_coords(keys)
            self.down_maps[(self.base_stride, stride)] = inverse
        return self.coords[stride]

    def down_map(self, stride_in: int, stride_out: int) -> Tensor:
        """For each row at `stride_in`, the row index of its enclosing cell at `stride_out`."""
        if (stride_in, stride_out) not in self.down_maps:
            if stride_out % stride_in:
                raise ValueError(f"stride {stride_out} is not a multiple of {stride_in}")
            self.coords_at(stride_out)
            c_in = self.coords_at(stride_in)
            down = c_in.clone()
            down[:, 1:] = torch.div(c_in[:, 1:], stride_out, rounding_mode="floor") * stride_out
            self.down_maps[(stride_in, stride_out)] = torch.searchsorted(self.keys[stride_out], hash_coords(down))
        return self.down_maps[(stride_in, stride_out)]

    def kernel_map(self, stride_in: int, stride_out: int, kernel_size: int, dilation: int) -> KernelMap:
        """Neighbour pairs for a convolution from `stride_in` to `stride_out`."""
        key = (stride_in, stride_out, kernel_size, dilation)
        if key in self.kernel_maps:
            return self.kernel_maps[key]
        self.coords_at(stride_in)
        out_coords = self.coords_at(stride_out)
        in_keys = self.keys[stride_in]
        n_in = in_keys.numel()
        pairs: list[tuple[Tensor, Tensor] | None] = []
        identity = None
        step = dilation * stride_in
        offsets = kernel_offsets(kernel_size)
        off = torch.tensor(offsets, dtype=torch.long, device=out_coords.device) * step  # (K, 3)
        q = out_coords.unsqueeze(0).repeat(len(offsets), 1, 1)  # (K, N_out, 4)
        q[..., 1:] += off[:, None, :]
        qk = hash_coords(q.reshape(-1, 4)).view(len(offsets), -1)
        if n_in:
            pos = torch.searchsorted(in_keys, qk).clamp_(max=n_in - 1)
            found = in_keys[pos] == qk
        else:
            pos = torch.zeros_like(qk)
            found = torch.zeros_like(qk, dtype=torch.bool)
        any_found = found.any(dim=1).tolist()
        for i, o in enumerate(offsets):
            if stride_in == stride_out and o == (0, 0, 0):
                identity = i
                idx = torch.arange(n_in, device=in_keys.device)
                pairs.append((idx, idx))
            elif not any_found[i]:
                pairs.append(None)
            else:
                out_idx = torch.nonzero(found[i], as_tuple=True)[0]
                pairs.append((pos[i, out_idx], out_idx))
        km = KernelMap(pairs=pairs, n_out=out_coords.shape[0], identity_offset=identity)
        self.kernel_maps[key] = km
        return km


@dataclass
class SparseTensor:
    """Features `feats` (N, C) at sorted coordinates `cache.coords_at(stride)` (N, 4)."""

    feats: Tensor
    stride: int
    cache: CoordinateCache = field(repr=False)

    @property
    def coords(self) -> Tensor:
        return self.cache.coords_at(self.stride)

    def replace(self, feats: Tensor) -> SparseTensor:
        return SparseTensor(feats=feats, stride=self.stride, cache=self.cache)

    @classmethod
    def from_coords(cls, coords: Tensor, feats: Tensor, stride: int = 1) -> SparseTensor:
        """Build from arbitrary-order unique coordinates; rows are re-sorted by key."""
        keys = hash_coords(coords)
        order = torch.argsort(keys)
        coords = coords[order]
        if keys.numel() > 1 and bool((keys[order][1:] == keys[order][:-1]).any()):
            raise ValueError("duplicate sparse coordinates")
        return cls(feats=feats[order], stride=stride, cache=CoordinateCache(coords, stride))


# ----------------------------------------------------------------------------- backends
class TorchBackend:
    """Gather + matmul + index_add per kernel offset."""

    name = "torch"

    def conv(self, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        out = feats @ weight[kmap.identity_offset] if kmap.identity_offset is not None else None
        for i, pair in enumerate(kmap.pairs):
            if pair is None or i == kmap.identity_offset:
                continue
            in_idx, out_idx = pair
            prod = feats.index_select(0, in_idx) @ weight[i]
            if out is None:  # the accumulator takes the products' dtype (bf16/fp16 under autocast)
                out = prod.new_zeros(kmap.n_out, weight.shape[-1])
            out.index_add_(0, out_idx, prod.to(out.dtype))
        if out is None:
            out = (feats[:0] @ weight[0]).new_zeros(kmap.n_out, weight.shape[-1])
        return out


class SpconvBackend(TorchBackend):
    """Fused gather-GEMM-scatter of spconv 2.x fed with our kernel maps (CUDA only, self-checked)."""

    name = "spconv"

    def __init__(self) -> None:
        from spconv.pytorch import ops  # noqa: F401  (import guarded by `select_backend`)

        self._checked = False
        self._ok = False

    def _spconv_conv(self, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        from spconv.pytorch import ops

        kv = len(kmap.pairs)
        width = max([p[0].numel() for p in kmap.pairs if p is not None] + [1])
        indice_pairs = torch.full((2, kv, width), -1, dtype=torch.int32, device=feats.device)
        counts = torch.zeros(kv, dtype=torch.int32)
        for i, pair in enumerate(kmap.pairs):
            if pair is None:
                continue
            n = pair[0].numel()
            indice_pairs[0, i, :n] = pair[0].int()
            indice_pairs[1, i, :n] = pair[1].int()
            counts[i] = n
        # spconv's custom op is not autocast-aware: under AMP (fp16/bf16) give it one dtype for both operands.
        dt = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else feats.dtype
        filters = weight.permute(2, 0, 1).contiguous().to(dt)  # (Cout, KV, Cin)
        return ops.indice_conv(feats.to(dt), filters, indice_pairs, counts.to(feats.device), kmap.n_out)

    def conv(self, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        if not feats.is_cuda:
            return super().conv(feats, weight, kmap)
        if not self._checked:
            self._checked = True
            try:  # in float32 (outside autocast), so that the tolerance means the same under AMP
                with torch.autocast("cuda", enabled=False):
                    ref = super().conv(feats.detach().float(), weight.detach().float(), kmap)
                    got = self._spconv_conv(feats.detach().float(), weight.detach().float(), kmap)
                self._ok = torch.allclose(ref, got, rtol=1e-3, atol=1e-4)
            except Exception as e:  # noqa: BLE001 - any failure means: do not use spconv
                logger.warning("spconv backend failed its self-check (%s); using the torch backend", e)
                self._ok = False
            if not self._ok:
                logger.warning("spconv results differ from the reference; using the torch backend")
        if self._ok:
            return self._spconv_conv(feats, weight, kmap)
        return super().conv(feats, weight, kmap)


def select_backend(name: str, device: torch.device | str | None = None) -> TorchBackend:
    """Return the sparse-convolution backend `name` ("torch", "spconv", "minkowski"), with safe fallbacks."""
    device = torch.device(device) if device is not None else torch.device("cpu")
    if name == "torch":
        return TorchBackend()
    if name == "spconv":
        try:
            import spconv.pytorch  # noqa: F401
        except ImportError as e:
            raise ImportError("sparse_backend='spconv' requested but spconv is not installed") from e
        if device.type != "cuda" or not torch.cuda.is_available():
            # spconv#679: wrong values on CPU with more than one torch thread; its backward also calls
            # torch.cuda.current_stream(), which fails without a GPU.
            logger.warning("spconv is unreliable on CPU (spconv#679, CUDA-only backward); using the torch backend")
            return TorchBackend()
        return SpconvBackend()
    if name == "minkowski":
        try:
            import MinkowskiEngine  # noqa: F401, N813
        except ImportError as e:
            raise ImportError("sparse_backend='minkowski' requested but MinkowskiEngine is not installed") from e
        logger.warning(
            "MinkowskiEngine found; RISE-2 computes its kernels with the torch backend, which follows "
            "MinkowskiEngine's coordinate semantics"
        )
        return TorchBackend()
    raise ValueError(f"unknown sparse backend {name!r}")


# ----------------------------------------------------------------------------- layers
class SparseConv3d(nn.Module):
    """Sparse 3D convolution; weight shape (k^3, C_in, C_out) with offsets ordered as `kernel_offsets`."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = False,
        backend: TorchBackend | None = None,
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.dilation = kernel_size, stride, dilation
        self.weight = nn.Parameter(torch.empty(kernel_size**3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.backend = backend or TorchBackend()
        fan_in = in_channels * kernel_size**3
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / fan_in))

    def dense_weight(self) -> Tensor:
        """The equivalent `conv3d` weight (C_out, C_in, k, k, k)."""
        k = self.kernel_size
        return self.weight.reshape(k, k, k, self.in_channels, self.out_channels).permute(4, 3, 0, 1, 2)

    def forward(self, x: SparseTensor) -> SparseTensor:
        stride_out = x.stride * self.stride
        kmap = x.cache.kernel_map(x.stride, stride_out, self.kernel_size, self.dilation)
        out = self.backend.conv(x.feats, self.weight, kmap)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(feats=out, stride=stride_out, cache=x.cache)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, k={self.kernel_size}, s={self.stride}, "
            f"d={self.dilation}, backend={self.backend.name}"
        )


class SparseAvgPool(nn.Module):
    """Mean over the occupied inputs of each `stride`-cell (MinkowskiAvgPooling, kernel = stride)."""

    def __init__(self, stride: int = 2) -> None:
        super().__init__()
        self.stride = stride

    def forward(self, x: SparseTensor) -> SparseTensor:
        stride_out = x.stride * self.stride
        idx = x.cache.down_map(x.stride, stride_out)
        n_out = x.cache.coords_at(stride_out).shape[0]
        total = x.feats.new_zeros(n_out, x.feats.shape[1]).index_add(0, idx, x.feats)
        count = x.feats.new_zeros(n_out).index_add(0, idx, torch.ones_like(idx, dtype=x.feats.dtype))
        return SparseTensor(feats=total / count.clamp(min=1.0)[:, None], stride=stride_out, cache=x.cache)


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over sparse rows; falls back to running statistics for a single row in training."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        f = x.feats
        if self.training and f.shape[0] <= 1:
            out = F.batch_norm(f, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        else:
            out = super().forward(f)
        return x.replace(out)


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(F.relu(x.feats))


class SparseBasicBlock(nn.Module):
    """ResNet basic block: conv(k3, stride, dilation)-BN-ReLU-conv(k3, dilation)-BN + shortcut, ReLU."""

    def __init__(
        self, in_ch: int, out_ch: int, stride: int, dilation: int, bn_momentum: float, backend: TorchBackend
    ) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(in_ch, out_ch, 3, stride, dilation, backend=backend)
        self.bn1 = SparseBatchNorm(out_ch, momentum=bn_momentum)
        self.conv2 = SparseConv3d(out_ch, out_ch, 3, 1, dilation, backend=backend)
        self.bn2 = SparseBatchNorm(out_ch, momentum=bn_momentum)
        self.downsample: nn.ModuleList | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.ModuleList(
                [SparseConv3d(in_ch, out_ch, 1, stride, backend=backend), SparseBatchNorm(out_ch, momentum=bn_momentum)]
            )

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.bn1(self.conv1(x))
        out = self.bn2(self.conv2(out.replace(F.relu(out.feats))))
        shortcut = x
        if self.downsample is not None:
            shortcut = self.downsample[1](self.downsample[0](x))
        return out.replace(F.relu(out.feats + shortcut.feats))


class SparseResNet(nn.Module):
    """MinkResNet-style network of the paper's table: [init_conv + 2x mean pool], conv1..conv4, final_conv."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        planes: tuple[int, ...],
        strides: tuple[int, ...],
        dilations: tuple[int, ...],
        init_dim: int | None = None,
        bn_momentum: float = 0.1,
        backend: TorchBackend | None = None,
    ) -> None:
        super().__init__()
        backend = backend or TorchBackend()
        self.init: nn.ModuleList | None = None
        ch = in_channels
        if init_dim is not None:
            self.init = nn.ModuleList(
                [
                    SparseConv3d(in_channels, init_dim, 3, 1, 1, backend=backend),
                    SparseBatchNorm(init_dim, momentum=bn_momentum),
                    SparseReLU(),
                    SparseAvgPool(2),
                ]
            )
            ch = init_dim
        blocks = []
        for p, s, d in zip(planes, strides, dilations, strict=True):
            blocks.append(SparseBasicBlock(ch, p, s, d, bn_momentum, backend))
            ch = p
        self.blocks = nn.ModuleList(blocks)
        self.final = SparseConv3d(ch, out_channels, 1, 1, 1, bias=True, backend=backend)

    @property
    def total_stride(self) -> int:
        s = 2 if self.init is not None else 1
        for b in self.blocks:
            s *= b.conv1.stride
        return s

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.init is not None:
            for layer in self.init:
                x = layer(x)
        for block in self.blocks:
            x = block(x)
        return self.final(x)


def cell_means(cache: CoordinateCache, values: Tensor, stride_in: int, stride_out: int) -> Tensor:
    """Average `values` (rows at `stride_in`) over the cells at `stride_out`."""
    idx = cache.down_map(stride_in, stride_out)
    n_out = cache.coords_at(stride_out).shape[0]
    total = values.new_zeros(n_out, values.shape[1]).index_add(0, idx, values)
    count = values.new_zeros(n_out).index_add(0, idx, torch.ones_like(idx, dtype=values.dtype))
    return total / count.clamp(min=1.0)[:, None]
