"""Mean voxel feature encoder (mmdetection3d's ``HardSimpleVFE``), the voxel configs' VFE.

Each voxel's feature is the mean of its points' features (x, y, z, intensity, time_lag): the
sparse 3D encoder that follows does the learning. Padded rows of the [V, max_points, C] voxel
tensor are zeros (see `msf3d_minimal.ops.voxelize`), so the sum over all rows is the sum over
the real points.
"""

from __future__ import annotations

import torch
import torch.nn as nn


class MeanVFE(nn.Module):
    """voxels [V, P, C] (zero-padded), num_points int [V] -> [V, num_features] means."""

    def __init__(self, num_features: int = 5):
        super().__init__()
        self.num_features = num_features

    def forward(self, voxels: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
        if voxels.dim() != 3 or voxels.shape[2] < self.num_features:
            raise ValueError(
                f"MeanVFE: voxels must be [V, P, >= {self.num_features}], got {tuple(voxels.shape)}"
            )
        total = voxels[:, :, : self.num_features].sum(1)  # (V, C)
        return total / num_points.clamp(min=1).to(total.dtype)[:, None]  # (V, C)
