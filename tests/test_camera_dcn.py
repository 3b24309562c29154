"""DCNv2: equals nn.Conv2d at zero offsets, equals a per-tap bilinear reference with offsets,
and passes gradients to input, offsets, mask and weight."""

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from msf3d_minimal.models.dcn import ModulatedDeformConv2d, deform_conv2d


def _bilinear(img, y, x):
    """img [C, H, W] at fractional (y, x); corners outside the image read 0 (mmcv's rule)."""
    c, h, w = img.shape
    y0, x0 = math.floor(y), math.floor(x)
    out = torch.zeros(c, dtype=img.dtype)
    for yy, xx in ((y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)):
        if 0 <= yy < h and 0 <= xx < w:
            out += (1 - abs(y - yy)) * (1 - abs(x - xx)) * img[:, yy, xx]
    return out


def _reference(x, offset, mask, weight, bias, stride, padding, dilation):
    """Direct DCNv2: loop over outputs and taps, bilinear read, modulate, weight."""
    n, c, h, w = x.shape
    cout, _, kh, kw = weight.shape
    k = kh * kw
    ho, wo = offset.shape[-2:]
    g = offset.shape[1] // (2 * k)
    cg = c // g
    out = torch.zeros(n, cout, ho, wo, dtype=x.dtype)
    for b in range(n):
        for oy in range(ho):
            for ox in range(wo):
                col = torch.zeros(c, kh, kw, dtype=x.dtype)
                for gi in range(g):
                    for i in range(kh):
                        for j in range(kw):
                            t = gi * k + i * kw + j
                            y = (
                                oy * stride
                                - padding
                                + i * dilation
                                + float(offset[b, 2 * t, oy, ox])
                            )
                            xx = (
                                ox * stride
                                - padding
                                + j * dilation
                                + float(offset[b, 2 * t + 1, oy, ox])
                            )
                            v = _bilinear(x[b, gi * cg : (gi + 1) * cg], y, xx)
                            col[gi * cg : (gi + 1) * cg, i, j] = v * mask[b, t, oy, ox]
                out[b, :, oy, ox] = (weight * col).sum(dim=(1, 2, 3))
    if bias is not None:
        out += bias.view(1, -1, 1, 1)
    return out


def _out_size(s, k, stride, padding, dilation):
    return (s + 2 * padding - dilation * (k - 1) - 1) // stride + 1


@settings(max_examples=12, deadline=None)
@given(
    stride=st.sampled_from([1, 2]),
    dilation=st.sampled_from([1, 2]),
    k=st.sampled_from([1, 3]),
    h=st.integers(5, 12),
    w=st.integers(5, 12),
    seed=st.integers(0, 1000),
)
def test_zero_offsets_unit_mask_equals_conv2d(stride, dilation, k, h, w, seed):
    torch.manual_seed(seed)
    padding = dilation * (k // 2)
    x = torch.randn(2, 5, h, w)
    conv = nn.Conv2d(5, 7, k, stride, padding, dilation, bias=True)
    ho, wo = (_out_size(s, k, stride, padding, dilation) for s in (h, w))
    offset = torch.zeros(2, 2 * k * k, ho, wo)
    mask = torch.ones(2, k * k, ho, wo)
    got = deform_conv2d(x, offset, mask, conv.weight, conv.bias, stride, padding, dilation)
    torch.testing.assert_close(got, conv(x), atol=1e-5, rtol=1e-5)


def test_module_starts_as_half_the_plain_conv():
    """Zero-initialised conv_offset: offsets 0, mask sigmoid(0) = 0.5."""
    torch.manual_seed(0)
    dcn = ModulatedDeformConv2d(4, 6, 3, stride=2, padding=1)
    conv = nn.Conv2d(4, 6, 3, 2, 1, bias=False)
    conv.weight.data.copy_(dcn.weight.data)
    x = torch.randn(1, 4, 9, 11)
    offset, mask = dcn.offsets_and_mask(x)
    assert offset.abs().max() == 0 and torch.all(mask == 0.5)
    torch.testing.assert_close(dcn(x), 0.5 * conv(x), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "stride,padding,dilation,groups", [(1, 1, 1, 1), (2, 1, 1, 1), (1, 2, 2, 1), (1, 1, 1, 2)]
)
def test_with_offsets_equals_per_tap_bilinear_reference(stride, padding, dilation, groups):
    torch.manual_seed(stride * 10 + dilation + groups)
    x = torch.randn(1, 4, 6, 7, dtype=torch.float64)
    weight = torch.randn(3, 4, 3, 3, dtype=torch.float64)
    bias = torch.randn(3, dtype=torch.float64)
    ho, wo = (_out_size(s, 3, stride, padding, dilation) for s in (6, 7))
    # offsets up to +-2.5 pixels: taps land between pixels and partly outside the image
    offset = (torch.rand(1, 2 * groups * 9, ho, wo, dtype=torch.float64) - 0.5) * 5
    mask = torch.rand(1, groups * 9, ho, wo, dtype=torch.float64)
    got = deform_conv2d(x, offset, mask, weight, bias, stride, padding, dilation)
    want = _reference(x, offset, mask, weight, bias, stride, padding, dilation)
    torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-10)


def test_integer_offset_is_a_shift():
    """Every tap moved by (dy, dx) = (1, -2): the conv of the input shifted the other way."""
    torch.manual_seed(0)
    x = torch.randn(1, 3, 10, 10)
    weight = torch.randn(2, 3, 3, 3)
    offset = torch.zeros(1, 18, 10, 10)
    offset[:, 0::2] = 1.0
    offset[:, 1::2] = -2.0
    got = deform_conv2d(x, offset, torch.ones(1, 9, 10, 10), weight, None, 1, 1, 1)
    shifted = torch.zeros_like(x)
    shifted[:, :, :-1, 2:] = x[:, :, 1:, :-2]  # shifted(y, x) = x(y + 1, x - 2)
    want = F.conv2d(shifted, weight, padding=1)
    # compare where no tap of either conv leaves the image (zero padding differs at borders)
    torch.testing.assert_close(got[..., 1:8, 3:9], want[..., 1:8, 3:9], atol=1e-5, rtol=1e-5)


def test_gradcheck_input_offset_mask_weight():
    torch.manual_seed(0)
    x = torch.randn(1, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    # keep offsets away from integers (bilinear is not differentiable on the pixel grid)
    offset = (0.1 + 0.8 * torch.rand(1, 18, 4, 5, dtype=torch.float64)) * torch.tensor(
        [1.0, -1.0], dtype=torch.float64
    ).repeat(9)[None, :, None, None]
    offset.requires_grad_()
    mask = torch.rand(1, 9, 4, 5, dtype=torch.float64, requires_grad=True)

    def f(x, offset, mask, weight):
        return deform_conv2d(x, offset, mask, weight, None, 1, 1, 1)

    assert torch.autograd.gradcheck(f, (x, offset, mask, weight), eps=1e-6, atol=1e-6)


def test_gradients_reach_offset_and_mask_predictor():
    torch.manual_seed(0)
    dcn = ModulatedDeformConv2d(3, 4, 3, padding=1)
    x = torch.randn(2, 3, 8, 8)
    # a non-constant target so that the offset gradient is non-zero
    (dcn(x) * torch.randn(2, 4, 8, 8)).sum().backward()
    w = dcn.conv_offset.weight.grad  # (27, 3, 3, 3): first 18 outputs offsets, last 9 mask
    assert w[:18].abs().sum() > 0, "no gradient for the offsets"
    assert w[18:].abs().sum() > 0, "no gradient for the mask"
    assert dcn.weight.grad.abs().sum() > 0


def test_weight_layout_loads_from_conv2d():
    conv = nn.Conv2d(4, 8, 3, padding=1, bias=False)
    dcn = ModulatedDeformConv2d(4, 8, 3, padding=1)
    missing, unexpected = dcn.load_state_dict(conv.state_dict(), strict=False)
    assert set(missing) == {"conv_offset.weight", "conv_offset.bias"} and not unexpected


def test_bad_shapes_raise():
    x = torch.randn(1, 4, 6, 6)
    w = torch.randn(2, 4, 3, 3)
    with pytest.raises(ValueError, match="offset must be"):
        deform_conv2d(x, torch.zeros(1, 17, 6, 6), torch.ones(1, 9, 6, 6), w, None, 1, 1)
    with pytest.raises(ValueError, match="mask must be"):
        deform_conv2d(x, torch.zeros(1, 18, 6, 6), torch.ones(1, 9, 5, 6), w, None, 1, 1)
    with pytest.raises(ValueError, match="input channels"):
        deform_conv2d(x[:, :3], torch.zeros(1, 18, 6, 6), torch.ones(1, 9, 6, 6), w, None, 1, 1)
    with pytest.raises(ValueError, match="deform_groups"):
        ModulatedDeformConv2d(5, 4, deform_groups=2)
