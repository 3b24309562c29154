"""LidarBranch: points -> 4 BEV maps for the tiny preset and both paper settings."""

from __future__ import annotations

import pytest
import torch

from msf3d_minimal.config import preset
from msf3d_minimal.models.lidar_branch import LidarBranch
from msf3d_minimal.utils import seed_everything


def cloud(n, seed):
    g = torch.Generator().manual_seed(seed)
    r = 1 + 50 * torch.rand(n, generator=g) ** 2
    a = 6.2832 * torch.rand(n, generator=g)
    z = -1.5 + 0.5 * torch.randn(n, generator=g)
    return torch.stack([r * a.cos(), r * a.sin(), z, torch.rand(n, generator=g), torch.zeros(n)], 1)


def test_tiny_pillar_branch_shapes_grads_and_bev_orientation():
    seed_everything(0)
    cfg = preset("tiny")
    branch = LidarBranch(cfg)
    pts = [cloud(3000, 0), cloud(2000, 1)]
    outs = branch(pts)
    C = cfg.lidar.neck.out_channels
    assert [tuple(o.shape) for o in outs] == [
        (2, C, 64, 64),
        (2, C, 32, 32),
        (2, C, 16, 16),
        (2, C, 8, 8),
    ]
    sum(o.mean() for o in outs).backward()
    assert branch.pfn.linear.weight.grad.abs().sum() > 0
    # one point at (x_min, y_min) corner and one at (x_max, y_min): the BEV canvas has them in
    # row 0, first and last column
    branch.eval()
    v, c, n = branch.voxelize_batch(
        [torch.tensor([[-51.0, -51.0, 0, 1, 0], [51.0, -51.0, 0, 1, 0]])]
    )
    assert c[:, 2:].tolist() == [[0, 0], [0, 127]] and c[:, 0].tolist() == [0, 0]


def test_train_and_test_max_voxels():
    cfg = preset("tiny", lidar__max_voxels=(50, 80))
    branch = LidarBranch(cfg)
    pts = [cloud(3000, 0), cloud(3000, 1)]
    _, coords, _ = branch.train().voxelize_batch(pts)
    assert len(coords) == 100 and coords[:, 0].tolist() == [0] * 50 + [1] * 50
    _, coords, _ = branch.eval().voxelize_batch(pts)
    assert len(coords) == 160


def test_small_voxel_branch_runs():
    seed_everything(0)
    cfg = preset(
        "paper_voxel_r50",
        lidar__voxel_size=(1.6, 1.6, 0.2),
        lidar__sparse_base_channels=8,
        lidar__sparse_channels=((8, 16), (16, 16), (16, 32), (32,)),
        lidar__sparse_out_channels=32,
        lidar__backbone_layers=(1, 1),
        lidar__backbone_channels=(32, 64),
        lidar__neck__in_channels=(32, 64),
        lidar__neck__out_channels=32,
    )
    branch = LidarBranch(cfg)
    assert branch.sparse_encoder.sparse_shape == (41, 64, 64)
    outs = branch([cloud(2000, 0), cloud(1000, 1)])
    assert [tuple(o.shape) for o in outs] == [
        (2, 32, 8, 8),
        (2, 32, 4, 4),
        (2, 32, 2, 2),
        (2, 32, 1, 1),
    ]


def test_paper_settings_build_with_reference_shapes():
    pillar = LidarBranch(preset("paper_pillar_r101"))
    assert (pillar.nx, pillar.ny, pillar.nz) == (512, 512, 1)
    assert pillar.pfn.linear.in_features == 11 and pillar.pfn.linear.out_features == 64
    assert pillar.pfn.linear.bias is None
    assert [len(b) for b in pillar.backbone.blocks] == [3 * 4, 3 * 6, 3 * 6]  # (1 + layers) x 3
    voxel = LidarBranch(preset("paper_voxel_r101"))
    assert voxel.sparse_encoder.sparse_shape == (41, 1024, 1024)
    assert voxel.sparse_encoder.out_shape == (2, 128, 128)
    assert voxel.backbone.in_channels == 256 and voxel.neck.num_outs == 4
    assert voxel.max_voxels == (90000, 120000) and voxel.max_points == 10


def test_bad_points_raise_naming_the_sample():
    branch = LidarBranch(preset("tiny"))
    with pytest.raises(ValueError, match=r"points\[1\] must be \[P, 5\]"):
        branch([cloud(100, 0), torch.zeros(10, 4)])
    bad = cloud(100, 0)
    bad[5, 2] = float("nan")
    with pytest.raises(ValueError, match=r"points\[0\]: .*NaN or inf.*row 5"):
        branch([bad])
    with pytest.raises(ValueError, match="non-empty list"):
        branch([])
    with pytest.raises(ValueError, match="encoder must be one of"):
        LidarBranch(preset("tiny", lidar__encoder="pointnet"))


def test_empty_cloud_in_a_batch():
    seed_everything(0)
    branch = LidarBranch(preset("tiny"))
    outs = branch([torch.zeros(0, 5), cloud(500, 0)])  # training mode
    assert all(o.shape[0] == 2 and torch.isfinite(o).all() for o in outs)
    branch.eval()
    with torch.no_grad():
        alone = branch([cloud(500, 0)])
        both = branch([torch.zeros(0, 5), cloud(500, 0)])
    for a, b in zip(alone, both):  # samples do not leak into each other at test time
        torch.testing.assert_close(b[1:], a, rtol=1e-5, atol=1e-5)
