"""Image preprocessing: normalisation conventions, padding, and lidar2img kept in step with
resize / crop / pad (a projected 3D point lands on the same image content)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from msf3d_minimal.models.image_preprocess import (
    CAFFE_MEAN,
    CAFFE_STD,
    TORCHVISION_MEAN,
    TORCHVISION_STD,
    crop_images,
    normalize_images,
    pad_to_multiple,
    resize_images,
)

H, W = 180, 320


def pinhole_lidar2img(f=200.0, cx=160.0, cy=90.0):
    """A camera at the LiDAR origin looking along +x (cam z = x, cam x = -y, cam y = -z)."""
    K = torch.tensor(
        [[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64
    )
    cam_from_lidar = torch.tensor(
        [[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.float64
    )
    return K @ cam_from_lidar


def project(point, lidar2img):
    """point (3,) -> (u, v) for every camera of lidar2img [..., 4, 4]."""
    p = torch.tensor([*point, 1.0], dtype=torch.float64)
    q = lidar2img @ p  # (..., 4) = (u d, v d, d, 1)
    return q[..., :2] / q[..., 2:3]


def blob_image(uv, h=H, w=W, sigma=5.0):
    """uint8 [3, h, w] with a Gaussian blob centred at continuous (u, v) (pixel j covers
    [j, j+1), so its centre is j + 0.5); channels differ so colour order is visible."""
    ys = torch.arange(h, dtype=torch.float64)[:, None] + 0.5
    xs = torch.arange(w, dtype=torch.float64)[None, :] + 0.5
    g = torch.exp(-((xs - uv[0]) ** 2 + (ys - uv[1]) ** 2) / (2 * sigma**2))
    img = torch.stack([250 * g, 180 * g, 90 * g])
    return img.round().to(torch.uint8)


def centroid(img):
    """Intensity-weighted centre (u, v) of channel 0 of [3, h, w], continuous coordinates."""
    m = img[0].double()
    h, w = m.shape
    ys = torch.arange(h, dtype=torch.float64)[:, None] + 0.5
    xs = torch.arange(w, dtype=torch.float64)[None, :] + 0.5
    return torch.stack([(m * xs).sum() / m.sum(), (m * ys).sum() / m.sum()])


POINTS = [(20.0, 3.0, 1.0), (15.0, -6.0, -0.5)]  # metres in LIDAR_TOP; both in view


def _scene():
    l2i = pinhole_lidar2img().expand(len(POINTS), 4, 4).clone()  # (2, 4, 4): 2 "views"
    uv = [project(p, l2i[i]) for i, p in enumerate(POINTS)]
    images = torch.stack([blob_image(u) for u in uv])  # (2, 3, H, W) uint8
    for img, u in zip(images, uv):  # the generator is right: the blob is where the point is
        assert torch.allclose(centroid(img), u, atol=0.05)
    return images, l2i


@settings(max_examples=10, deadline=None)
@given(scale=st.floats(0.2, 1.6))
def test_resize_keeps_points_on_their_content(scale):
    images, l2i = _scene()
    small, l2i_small = resize_images(images, scale=scale, lidar2img=l2i)
    assert small.dtype == torch.uint8
    assert small.shape[-2:] == (round(H * scale), round(W * scale))
    for i, p in enumerate(POINTS):
        uv = project(p, l2i_small[i])
        # blob sigma 5 px shrinks to 5*scale px; rounding to uint8 costs a little precision
        assert torch.allclose(centroid(small[i]), uv, atol=0.1 + 0.05 / scale), (scale, i)


def test_resize_to_size_uses_actual_ratios():
    images, l2i = _scene()
    out, l2i2 = resize_images(images, size=(100, 150), lidar2img=l2i)
    assert out.shape == (2, 3, 100, 150)
    torch.testing.assert_close(l2i2[0, 0], l2i[0, 0] * 150 / W)
    torch.testing.assert_close(l2i2[0, 1], l2i[0, 1] * 100 / H)
    torch.testing.assert_close(l2i2[0, 2:], l2i[0, 2:])


def test_crop_then_pad_keeps_points_on_their_content():
    images, l2i = _scene()
    crop, l2i_c = crop_images(images, top=20, left=40, height=150, width=250, lidar2img=l2i)
    assert crop.shape == (2, 3, 150, 250)
    padded, pad_hw = pad_to_multiple(crop, 32)
    assert pad_hw == (160, 256) and padded.shape == (2, 3, 160, 256)
    torch.testing.assert_close(padded[..., :150, :250], crop)
    assert padded[..., 150:, :].abs().sum() == 0 and padded[..., :, 250:].abs().sum() == 0
    for i, p in enumerate(POINTS):
        uv = project(p, l2i_c[i])
        torch.testing.assert_close(
            uv, project(p, l2i[i]) - torch.tensor([40.0, 20.0], dtype=torch.float64)
        )
        assert torch.allclose(centroid(padded[i]), uv, atol=0.05)


def test_resize_crop_pad_chain_on_multi_view_batch():
    images, l2i = _scene()
    images, l2i = images[None], l2i[None]  # (1, 2, 3, H, W): leading (B, V)
    x, m = resize_images(images, scale=0.5, lidar2img=l2i)
    x, m = crop_images(x, 5, 7, 80, 150, lidar2img=m)
    x, pad_hw = pad_to_multiple(x)
    assert x.shape == (1, 2, 3, 96, 160) and pad_hw == (96, 160)
    for i, p in enumerate(POINTS):
        assert torch.allclose(centroid(x[0, i]), project(p, m[0, i]), atol=0.15)


def test_normalize_torchvision_rgb_and_caffe_bgr():
    img = torch.zeros(1, 6, 3, 2, 2, dtype=torch.uint8)
    img[:, :, 0], img[:, :, 1], img[:, :, 2] = 200, 100, 50  # R, G, B
    tv = normalize_images(img, TORCHVISION_MEAN, TORCHVISION_STD, to_rgb=True)
    assert tv.dtype == torch.float32 and tv.shape == img.shape
    for c, (val, m, s) in enumerate(zip((200, 100, 50), TORCHVISION_MEAN, TORCHVISION_STD)):
        assert math.isclose(tv[0, 0, c, 0, 0].item(), (val - m) / s, rel_tol=1e-6)
    caffe = normalize_images(img, CAFFE_MEAN, CAFFE_STD, to_rgb=False)
    # channel 0 is now blue
    for c, (val, m) in enumerate(zip((50, 100, 200), CAFFE_MEAN)):
        assert math.isclose(caffe[0, 0, c, 0, 0].item(), val - m, rel_tol=1e-6)
    torch.testing.assert_close(normalize_images(img.float(), CAFFE_MEAN, CAFFE_STD, False), caffe)


def test_pad_is_noop_on_multiples_and_errors():
    x = torch.randn(2, 3, 64, 96)
    y, hw = pad_to_multiple(x, 32)
    assert y is x and hw == (64, 96)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, H, W\]"):
        normalize_images(torch.zeros(2, 4, 8, 8), TORCHVISION_MEAN, TORCHVISION_STD)
    with pytest.raises(ValueError, match="exceed image"):
        crop_images(x, 10, 0, 60, 96)
    with pytest.raises(ValueError, match="lidar2img must be"):
        resize_images(x, scale=0.5, lidar2img=torch.eye(4).expand(3, 4, 4))
    with pytest.raises(ValueError, match="exactly one"):
        resize_images(x)
