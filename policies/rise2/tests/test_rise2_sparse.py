"""The pure-PyTorch sparse convolution equals conv3d on the densified grid (values and gradients)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from lerobot_policy_rise2.sparse import (
    CoordinateCache,
    SparseAvgPool,
    SparseConv3d,
    SparseResNet,
    SparseTensor,
    cell_means,
    hash_coords,
    select_backend,
    unhash_coords,
)


def random_sparse(n: int, extent: int, stride: int, batch: int, c: int, seed: int) -> SparseTensor:
    """`n` random unique coordinates (multiples of `stride`, in [-extent, extent)) with float64 features."""
    g = torch.Generator().manual_seed(seed)
    b = torch.randint(0, batch, (4 * n,), generator=g)
    xyz = torch.randint(-extent // stride, extent // stride, (4 * n, 3), generator=g) * stride
    coords = torch.unique(torch.cat([b[:, None], xyz], 1), dim=0)
    coords = coords[torch.randperm(coords.shape[0], generator=g)[:n]]
    feats = torch.randn(coords.shape[0], c, generator=g, dtype=torch.float64)
    return SparseTensor.from_coords(coords, feats, stride)


def densify(x: SparseTensor, origin: int, size: int, batch: int) -> torch.Tensor:
    """(B, C, size, size, size) grid with spacing x.stride starting at `origin`."""
    grid = x.feats.new_zeros(batch, x.feats.shape[1], size, size, size)
    idx = (x.coords[:, 1:] - origin) // x.stride
    grid[x.coords[:, 0], :, idx[:, 0], idx[:, 1], idx[:, 2]] = x.feats
    return grid


def sample(grid: torch.Tensor, coords: torch.Tensor, origin: int, spacing: int) -> torch.Tensor:
    idx = (coords[:, 1:] - origin) // spacing
    return grid[coords[:, 0], :, idx[:, 0], idx[:, 1], idx[:, 2]]


def test_hash_roundtrip_and_order():
    c = torch.tensor([[0, -3, 5, 7], [1, 0, 0, 0], [0, -3, 5, 8], [0, 2, -100, 3]])
    assert torch.equal(unhash_coords(hash_coords(c)), c)
    order = torch.argsort(hash_coords(c))
    assert order.tolist() == sorted(range(4), key=lambda i: c[i].tolist())


# (kernel, stride, dilation, input tensor stride): every layer type of the paper's table.
CASES = [
    (3, 1, 1, 1),  # init_conv / conv1 of the sparse encoder
    (3, 1, 2, 2),  # conv2 (dilation 2 at tensor stride 2)
    (3, 1, 4, 2),  # conv3
    (3, 2, 8, 2),  # conv4 (stride 2, dilation 8)
    (1, 1, 1, 4),  # final_conv
    (1, 2, 1, 2),  # strided 1x1 shortcut
    (3, 4, 4, 4),  # aligner conv1 (stride 4, dilation 4 at tensor stride 4)
    (3, 2, 1, 16),  # aligner conv2..4
]


@pytest.mark.parametrize("k,s,d,ts", CASES)
def test_conv_matches_dense_conv3d(k: int, s: int, d: int, ts: int):
    batch, cin, cout = 2, 3, 4
    x = random_sparse(n=400, extent=6 * ts, stride=ts, batch=batch, c=cin, seed=k * 100 + s * 10 + d + ts)
    x.feats.requires_grad_(True)
    conv = SparseConv3d(cin, cout, k, s, d, bias=True).double()
    with torch.no_grad():
        conv.bias.normal_()
    y = conv(x)
    assert y.stride == ts * s
    assert torch.all(y.coords[:, 1:] % (ts * s) == 0)

    step = ts * s
    origin = -((6 * ts + step - 1) // step) * step  # multiple of the output spacing, below every coordinate
    size = (6 * ts - origin) // ts + 1
    xd = densify(x, origin, size, batch).detach().requires_grad_(True)
    w = conv.dense_weight().detach().clone().requires_grad_(True)
    yd = F.conv3d(xd, w, conv.bias.detach(), stride=s, dilation=d, padding=d * (k // 2))
    yd_at = sample(yd, y.coords, origin, step)
    torch.testing.assert_close(y.feats, yd_at, rtol=1e-10, atol=1e-10)

    # Gradients of a random linear function of the outputs.
    g = torch.randn_like(y.feats)
    (y.feats * g).sum().backward()
    (yd_at * g).sum().backward()
    assert x.feats.grad is not None and x.feats.grad.abs().sum() > 0
    torch.testing.assert_close(x.feats.grad, sample(xd.grad, x.coords, origin, ts), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(_weight_grad(conv), w.grad, rtol=1e-9, atol=1e-9)


def _weight_grad(conv: SparseConv3d) -> torch.Tensor:
    k = conv.kernel_size
    return conv.weight.grad.reshape(k, k, k, conv.in_channels, conv.out_channels).permute(4, 3, 0, 1, 2)


def test_output_coordinates_are_the_pooled_cells():
    x = random_sparse(n=200, extent=20, stride=1, batch=2, c=1, seed=3)
    y = SparseConv3d(1, 1, 3, 2, 1)(x.replace(x.feats.float()))
    expected = x.coords.clone()
    expected[:, 1:] = torch.div(expected[:, 1:], 2, rounding_mode="floor") * 2
    expected = torch.unique(expected, dim=0)
    assert torch.equal(y.coords, expected)


def test_avg_pool_matches_dense_mean_over_occupied():
    batch = 2
    x = random_sparse(n=300, extent=16, stride=1, batch=batch, c=3, seed=5)
    y = SparseAvgPool(2)(x)
    origin, size = -16, 34
    xd = densify(x, origin, size, batch)
    occ = densify(x.replace(torch.ones_like(x.feats[:, :1])), origin, size, batch)
    mean = F.avg_pool3d(xd, 2, 2) / F.avg_pool3d(occ, 2, 2).clamp(min=1e-12)
    torch.testing.assert_close(y.feats, sample(mean, y.coords, origin, 2))
    torch.testing.assert_close(cell_means(x.cache, x.feats, 1, 2), y.feats)


def test_resnet_shapes_and_backward():
    x = random_sparse(n=400, extent=40, stride=1, batch=2, c=3, seed=7)
    x = x.replace(x.feats.float())
    net = SparseResNet(3, 16, (8, 16, 16, 16), (1, 1, 1, 2), (1, 2, 4, 8), init_dim=8)
    y = net(x)
    assert net.total_stride == 4 and y.stride == 4
    assert y.feats.shape == (y.coords.shape[0], 16)
    y.feats.sum().backward()
    assert all(p.grad is not None for p in net.parameters())
    # Deterministic kernel maps: a second pass on a fresh cache gives the same result in eval mode.
    net.eval()
    a = net(x).feats
    b = net(SparseTensor(x.feats, 1, CoordinateCache(x.coords.clone(), 1))).feats
    torch.testing.assert_close(a, b)


def test_empty_input():
    x = SparseTensor(torch.zeros(0, 3), 1, CoordinateCache(torch.zeros(0, 4, dtype=torch.long), 1))
    net = SparseResNet(3, 4, (4, 4, 4, 4), (1, 1, 1, 2), (1, 2, 4, 8), init_dim=4).eval()
    assert net(x).feats.shape == (0, 4)


def test_backend_selection():
    assert select_backend("torch").name == "torch"
    with pytest.raises(ValueError):
        select_backend("nope")
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError):
            select_backend("spconv")
    else:  # on CPU spconv is refused (spconv#679) and the torch backend is used
        assert select_backend("spconv", "cpu").name == "torch"
