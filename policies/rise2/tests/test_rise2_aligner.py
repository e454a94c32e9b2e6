"""Spatial aligner: inverse-distance interpolation against a brute-force numpy reference, and shapes."""

from __future__ import annotations

import numpy as np
import torch

from lerobot_policy_rise2.aligner import SparsePositionalEncoding, SpatialAligner, idw_interpolate
from lerobot_policy_rise2.sparse import SparseTensor


def numpy_idw(seeds: np.ndarray, refs: np.ndarray, feats: np.ndarray, k: int, eps: float = 1e-6) -> np.ndarray:
    out = np.zeros((len(seeds), feats.shape[1]))
    for i, s in enumerate(seeds):
        d = np.sqrt(((refs - s) ** 2).sum(axis=1))
        nn_idx = np.argsort(d, kind="stable")[:k]
        w = 1.0 / (d[nn_idx] + eps)
        out[i] = (feats[nn_idx] * w[:, None]).sum(0) / w.sum()
    return out


def test_idw_matches_numpy_bruteforce():
    rng = np.random.default_rng(0)
    seeds = rng.uniform(-0.5, 0.5, (200, 3))
    refs = rng.uniform(-0.5, 0.5, (60, 3))
    feats = rng.normal(size=(60, 7))
    for k in (1, 3, 5):
        got = idw_interpolate(torch.from_numpy(seeds), torch.from_numpy(refs), torch.from_numpy(feats), k=k)
        np.testing.assert_allclose(got.numpy(), numpy_idw(seeds, refs, feats, k), rtol=1e-10, atol=1e-12)


def test_idw_seed_on_reference_and_gradient():
    refs = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    feats = torch.tensor([[1.0], [5.0], [9.0]], dtype=torch.float64, requires_grad=True)
    out = idw_interpolate(refs[:1].clone(), refs, feats, k=3)
    assert abs(out.item() - 1.0) < 1e-4  # a seed on a reference takes (almost) its feature
    out.sum().backward()
    assert feats.grad is not None and abs(feats.grad.sum().item() - 1.0) < 1e-12  # weights sum to one


def test_aligner_interpolates_per_sample_and_tokenizes():
    """Samples never borrow dense features from another sample; outputs are padded token tensors."""
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    B, C_g, C_s, D = 2, 4, 3, 16
    coords, xyz = [], []
    for b in range(B):
        pts = rng.integers(-40, 40, (80, 3)) * 4  # seed coordinates at encoder stride 4 (voxels)
        pts = np.unique(pts, axis=0)
        coords.append(np.concatenate([np.full((len(pts), 1), b), pts], 1))
    coords_t = torch.from_numpy(np.concatenate(coords)).long()
    seeds = SparseTensor.from_coords(coords_t, torch.randn(len(coords_t), C_g), stride=4)
    xyz = seeds.coords[:, 1:].double() * 0.005 + 0.01
    ref_xyz = torch.rand(B, 12, 3, dtype=torch.float64) - 0.5
    ref_feats = torch.randn(B, 12, C_s, dtype=torch.float64)
    aligner = SpatialAligner(
        mlp_channels=(C_g + C_s, 8, 8),
        planes=(8, 8, 16, 16),
        strides=(4, 2, 2, 2),
        dilations=(4, 1, 1, 1),
        out_channels=D,
        num_neighbors=3,
        max_num_tokens=40,
        voxel_size=0.005,
    )
    sem = aligner.interpolate(seeds, xyz, ref_xyz, ref_feats)
    b = seeds.coords[:, 0]
    for i in range(B):
        rows = (b == i).numpy()
        ref = numpy_idw(xyz[rows].numpy(), ref_xyz[i].numpy(), ref_feats[i].numpy(), 3)
        np.testing.assert_allclose(sem[rows].numpy(), ref, rtol=1e-10, atol=1e-12)
    seeds = seeds.replace(seeds.feats)
    tokens, pos, pad = aligner(seeds, xyz.float(), ref_xyz.float(), ref_feats.float(), B)
    assert tokens.shape == (B, 40, D) and pos.shape == (B, 40, D) and pad.shape == (B, 40)
    n_tok = aligner.last_num_tokens
    for i in range(B):
        assert (~pad[i]).sum() == min(int(n_tok[i]), 40)
        assert torch.all(tokens[i][pad[i]] == 0)


def test_positional_encoding_shape_and_distinct():
    pe = SparsePositionalEncoding(32, voxel_size=0.005)
    xyz = torch.tensor([[0.0, 0.0, 1.0], [0.16, 0.0, 1.0]])
    out = pe(xyz)
    assert out.shape == (2, 32)
    assert not torch.allclose(out[0], out[1])
    assert out.abs().max() <= 1.0
