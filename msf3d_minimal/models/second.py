"""SECOND 2D BEV backbone (Yan et al., 2018; mmdetection3d ``SECOND``).

Stage i: a 3x3 conv with stride ``layer_strides[i]`` to ``out_channels[i]``, then
``layer_nums[i]`` 3x3 convs, each followed by BatchNorm (eps 1e-3, momentum 0.01) and ReLU.
Returns the output of every stage (fine to coarse), which the BEV FPN
(`msf3d_minimal.models.fpn.FPN`) turns into 4 levels. Follows the reference; no departure.
"""

from __future__ import annotations

import torch
import torch.nn as nn


def _conv_bn_relu(cin: int, cout: int, stride: int) -> list[nn.Module]:
    return [
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
        nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01),
        nn.ReLU(inplace=True),
    ]


class SECOND(nn.Module):
    """BEV [B, in_channels, H, W] -> tuple of stage outputs [B, out_channels[i], H / s_i, W / s_i]
    with s_i the product of the strides up to stage i."""

    def __init__(self, in_channels: int, out_channels, layer_nums, layer_strides):
        super().__init__()
        if not len(out_channels) == len(layer_nums) == len(layer_strides):
            raise ValueError(
                f"SECOND: out_channels {out_channels}, layer_nums {layer_nums} and layer_strides "
                f"{layer_strides} must have the same length"
            )
        self.in_channels = in_channels
        self.out_channels = tuple(out_channels)
        blocks, c = [], in_channels
        for cout, n, s in zip(out_channels, layer_nums, layer_strides):
            layers = _conv_bn_relu(c, cout, s)
            for _ in range(n):
                layers += _conv_bn_relu(cout, cout, 1)
            blocks.append(nn.Sequential(*layers))
            c = cout
        self.blocks = nn.ModuleList(blocks)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"SECOND: input must be [B, {self.in_channels}, H, W], got {tuple(x.shape)}"
            )
        outs = []
        for block in self.blocks:
            x = block(x)  # (B, C_i, H_i, W_i)
            outs.append(x)
        return tuple(outs)
