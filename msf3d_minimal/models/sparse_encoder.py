"""SECOND sparse middle encoder (Yan et al., 2018; mmdetection3d ``SparseEncoder``).

Voxel features -> `SparseTensor` on the padded grid (D, H, W) = (nz + 1, ny, nx) -> stages of
submanifold residual blocks, each stage but the last ending in a stride-2 sparse conv ->
a (3, 1, 1) stride (2, 1, 1) sparse conv -> dense [B, C, D', H', W'] -> BEV [B, C * D', H', W'].

With the voxel configs (41 x 1024 x 1024, channels (16, 16, 32), (32, 32, 64), (64, 64, 128),
(128, 128)), z goes 41 -> 21 -> 11 -> 5 -> 2 and the BEV map is 256 x 128 x 128, as in the
reference (``block_type="basicblock"``: in every stage the entries but the last are residual
SubM blocks of that width, the last entry is the strided conv to the next width; in the last
stage every entry is a residual block). The z size is the number of voxel layers + 1 (40 + 1),
as mmdetection3d pads it, so that the heights reach exactly 2.

Departures: the SubM blocks of a stage share one rulebook (``indice_key="subm{stage}"``) -- the
sites are the same, so the result equals spconv's per-layer rulebooks; BatchNorm uses
mmdetection3d's eps 1e-3, momentum 0.01.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from msf3d_minimal.ops.sparse import (
    SparseBatchNorm1d,
    SparseConv3d,
    SparseReLU,
    SparseTensor,
    SubMConv3d,
)


def _bn(c: int) -> SparseBatchNorm1d:
    return SparseBatchNorm1d(c, eps=1e-3, momentum=0.01)


def conv_bn_relu(conv: nn.Module) -> nn.Sequential:
    """Sparse conv -> BN -> ReLU on the active features."""
    return nn.Sequential(conv, _bn(conv.out_channels), SparseReLU())


class SparseBasicBlock(nn.Module):
    """Residual block of two 3x3x3 SubM convs: relu(x + bn(conv(relu(bn(conv(x))))))."""

    def __init__(self, channels: int, indice_key: str):
        super().__init__()
        self.conv1 = SubMConv3d(channels, channels, 3, bias=False, key=indice_key)
        self.bn1 = _bn(channels)
        self.conv2 = SubMConv3d(channels, channels, 3, bias=False, key=indice_key)
        self.bn2 = _bn(channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = torch.relu(self.bn1(self.conv1(x)).features)  # (V, C)
        out = self.bn2(self.conv2(x.replace_features(out))).features  # (V, C)
        return x.replace_features(torch.relu(out + x.features))


class SparseEncoder(nn.Module):
    """SECOND sparse middle encoder.

    Args:
        in_channels: voxel feature channels (5 from the mean VFE).
        sparse_shape: (D, H, W) grid, D = voxel layers + 1.
        base_channels: channels of the first SubM conv.
        encoder_channels: per stage, the channel list (see the module docstring).
        down_paddings: padding of the stride-2 conv ending each stage but the last.
        out_channels: channels of the final (3, 1, 1) stride (2, 1, 1) conv.

    Input: voxel features [V, in_channels], coords int [V, 4] (b, z, y, x), batch size B.
    Output: BEV map [B, out_channels * D_out, H_out, W_out] (row 0 at y_min); ``out_shape`` is
    (D_out, H_out, W_out) and ``bev_channels`` = out_channels * D_out.
    """

    def __init__(
        self,
        in_channels: int,
        sparse_shape,
        base_channels: int = 16,
        encoder_channels=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128)),
        down_paddings=(1, 1, (0, 1, 1)),
        out_channels: int = 128,
    ):
        super().__init__()
        if len(down_paddings) != len(encoder_channels) - 1:
            raise ValueError(
                f"SparseEncoder: need one down padding per stage but the last: "
                f"{len(encoder_channels)} stages, down_paddings={down_paddings}"
            )
        self.sparse_shape = tuple(int(s) for s in sparse_shape)
        self.conv_input = conv_bn_relu(
            SubMConv3d(in_channels, base_channels, 3, bias=False, key="subm1")
        )
        stages, c = [], base_channels
        shape = list(self.sparse_shape)
        for i, chans in enumerate(encoder_channels):
            blocks, last_stage = [], i == len(encoder_channels) - 1
            for j, cout in enumerate(chans):
                if j == len(chans) - 1 and not last_stage:
                    pad = down_paddings[i]
                    blocks.append(
                        conv_bn_relu(
                            SparseConv3d(c, cout, 3, 2, pad, bias=False, key=f"down{i + 1}")
                        )
                    )
                    pads = pad if isinstance(pad, (tuple, list)) else (pad,) * 3
                    shape = [(n + 2 * p - 3) // 2 + 1 for n, p in zip(shape, pads)]
                else:
                    if cout != c:
                        raise ValueError(
                            f"SparseEncoder: residual block in stage {i + 1} needs "
                            f"{c} -> {c} channels, got {cout} (encoder_channels={encoder_channels})"
                        )
                    blocks.append(SparseBasicBlock(cout, indice_key=f"subm{i + 1}"))
                c = cout
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.conv_out = conv_bn_relu(
            SparseConv3d(c, out_channels, (3, 1, 1), (2, 1, 1), 0, bias=False, key="down_out")
        )
        self.out_shape = ((shape[0] - 3) // 2 + 1, shape[1], shape[2])
        if self.out_shape[0] < 1:
            raise ValueError(f"SparseEncoder: z size {self.sparse_shape[0]} is too small")
        self.bev_channels = out_channels * self.out_shape[0]

    def forward(self, features, coords, batch_size: int) -> torch.Tensor:
        x = SparseTensor(features, coords, self.sparse_shape, batch_size)
        x = self.conv_input(x)  # (V, base) at the input sites
        for stage in self.stages:
            x = stage(x)  # sites shrink by 2 in each axis after stages 1..3
        x = self.conv_out(x)  # heights 5 -> 2
        dense = x.dense()  # (B, C, D', H', W'), D' = 2 at the paper setting
        B, C, D, H, W = dense.shape
        return dense.reshape(B, C * D, H, W)  # (B, C * D', H', W') BEV, row 0 at y_min
