"""PillarFeatureNet, scatter, mean VFE, SECOND sparse encoder and SECOND 2D backbone."""

from __future__ import annotations

import pytest
import torch

from msf3d_minimal.models.pillars import PillarFeatureNet, scatter_to_bev
from msf3d_minimal.models.second import SECOND
from msf3d_minimal.models.sparse_encoder import SparseEncoder
from msf3d_minimal.models.voxel_encoder import MeanVFE
from msf3d_minimal.ops import voxelize

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
PILLAR = (0.8, 0.8, 8.0)


def cloud(n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    xyz = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([20.0, 20.0, 4.0])
    xyz[: n // 2] *= 0.2  # a dense blob: pillars with many points
    return torch.cat([xyz, torch.rand(n, 2, generator=g)], 1)


def pillars(seed=0, max_points=8):
    v, c, n = voxelize(cloud(seed=seed), PILLAR, PC_RANGE, max_points, 2000)
    coords = torch.cat([torch.zeros(len(c), 1, dtype=torch.int32), c], 1)  # (V, 4) b, z, y, x
    return v, coords, n


def test_pillar_decoration_matches_definition():
    v, c, n = pillars()
    pfn = PillarFeatureNet(5, 16, PILLAR, PC_RANGE)
    dec = pfn.decorate(v, n, c)
    assert dec.shape == (len(v), v.shape[1], 11)
    for i in [0, 7, len(v) - 1]:  # a few pillars by hand
        pts = v[i, : n[i]]
        mean = pts[:, :3].mean(0)
        b, z, y, x = c[i].tolist()
        center = torch.tensor([x * 0.8 - 51.2 + 0.4, y * 0.8 - 51.2 + 0.4, z * 8.0 - 5.0 + 4.0])
        ref = torch.cat([pts, pts[:, :3] - mean, pts[:, :3] - center], 1)
        torch.testing.assert_close(dec[i, : n[i]], ref, rtol=0, atol=1e-5)


def test_pillar_net_masks_padding_and_equals_per_point_reference():
    torch.manual_seed(0)
    v, c, n = pillars()
    pfn = PillarFeatureNet(5, 16, PILLAR, PC_RANGE).train()
    out = pfn(v, n, c)
    assert out.shape == (len(v), 16)
    # reference: all real points, Linear, BatchNorm with batch statistics, ReLU, max per pillar
    dec = pfn.decorate(v, n, c)
    real = [dec[i, : n[i]] for i in range(len(v))]
    h = torch.cat(real) @ pfn.linear.weight.t()
    h = (h - h.mean(0)) / torch.sqrt(h.var(0, unbiased=False) + pfn.norm.eps)
    h = torch.relu(h * pfn.norm.weight + pfn.norm.bias)
    ref = torch.stack([part.max(0).values for part in h.split(n.tolist())])
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
    # garbage in the padded rows changes nothing (proper masking, not mmdet3d's zero rows)
    v2 = v.clone()
    pad = torch.arange(v.shape[1]) >= n[:, None]
    v2[pad] = 123.0
    pfn.norm.reset_running_stats()
    torch.testing.assert_close(pfn(v2, n, c), out, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match=r"voxels must be \[V, P, 5\]"):
        pfn(v[..., :4], n, c)


def test_scatter_row0_is_y_min():
    pts = torch.tensor([[-51.0, -51.0, 0.0, 1, 0], [51.0, -51.0, 0, 1, 0], [-51.0, 30.0, 0, 1, 0]])
    v, c, n = voxelize(pts, PILLAR, PC_RANGE, 4, 10)
    coords = torch.cat([torch.tensor([[0], [1], [1]], dtype=torch.int32), c], 1)
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    bev = scatter_to_bev(feats, coords, 2, 128, 128)
    assert bev.shape == (2, 2, 128, 128)
    assert bev[0, :, 0, 0].tolist() == [1.0, 2.0]  # (x_min, y_min) -> row 0, column 0
    assert bev[1, :, 0, 127].tolist() == [3.0, 4.0]  # x_max -> last column
    assert bev[1, :, int((30 + 51.2) // 0.8), 0].tolist() == [5.0, 6.0]
    assert int((bev.abs().sum(1) > 0).sum()) == 3


def test_mean_vfe():
    v, c, n = pillars(max_points=5)
    out = MeanVFE(5)(v, n)
    ref = torch.stack([v[i, : n[i]].mean(0) for i in range(len(v))])
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="MeanVFE"):
        MeanVFE(5)(v[..., :3], n)


def test_sparse_encoder_paper_shapes_without_densifying():
    enc = SparseEncoder(5, (41, 1024, 1024))  # the voxel configs: 40 layers of 0.2 m + 1
    assert enc.out_shape == (2, 128, 128) and enc.bev_channels == 256
    n_subm = sum(type(m).__name__ == "SubMConv3d" for m in enc.modules())
    n_down = sum(type(m).__name__ == "SparseConv3d" for m in enc.modules())
    assert (n_subm, n_down) == (1 + 2 * 8, 4)  # conv_input + 8 residual blocks; 3 + conv_out


def test_sparse_encoder_runs_and_keeps_samples_apart():
    torch.manual_seed(0)
    vs = (1.6, 1.6, 0.2)  # 64 x 64 x 40 grid -> (41, 64, 64)
    chans = ((8, 8, 16), (16, 16), (16, 32), (32,))
    enc = SparseEncoder(5, (41, 64, 64), base_channels=8, encoder_channels=chans, out_channels=32)
    assert enc.out_shape == (2, 8, 8)
    feats, coords = [], []
    for b in range(2):
        v, c, n = voxelize(cloud(1500, seed=b), vs, PC_RANGE, 5, 5000)
        feats.append(MeanVFE(5)(v, n))
        coords.append(torch.cat([torch.full((len(c), 1), b, dtype=torch.int32), c], 1))
    enc.eval()
    both = enc(torch.cat(feats), torch.cat(coords), 2)
    assert both.shape == (2, 64, 8, 8)
    zero_b = torch.zeros(len(coords[1]), 1, dtype=torch.int32)
    alone = enc(feats[1], torch.cat([zero_b, coords[1][:, 1:]], 1), 1)
    torch.testing.assert_close(both[1:], alone, rtol=1e-5, atol=1e-5)
    enc.train()
    out = enc(torch.cat(feats), torch.cat(coords), 2)
    out.square().mean().backward()
    assert enc.conv_input[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="residual block"):
        SparseEncoder(5, (41, 64, 64), encoder_channels=((16, 8, 32), (32,)), down_paddings=(1,))


def test_second_backbone_shapes():
    net = SECOND(16, (16, 32, 64), (1, 2, 2), (2, 2, 2))
    outs = net(torch.randn(2, 16, 32, 32))
    assert [tuple(o.shape) for o in outs] == [(2, 16, 16, 16), (2, 32, 8, 8), (2, 64, 4, 4)]
    outs = SECOND(32, (16, 32), (1, 1), (1, 2))(torch.randn(1, 32, 16, 16))
    assert [tuple(o.shape) for o in outs] == [(1, 16, 16, 16), (1, 32, 8, 8)]
    with pytest.raises(ValueError, match="same length"):
        SECOND(16, (16, 32), (1,), (2, 2))
    with pytest.raises(ValueError, match=r"\[B, 16, H, W\]"):
        net(torch.randn(2, 8, 32, 32))
