"""Multi-view image preprocessing: normalise, resize, crop, pad, and keep lidar2img in step.

Images are RGB ``[..., 3, H, W]`` (uint8 or float in 0..255, any leading axes such as
``(B, 6)``); ``lidar2img`` ``[..., 4, 4]`` maps homogeneous LIDAR_TOP points to
``(u*d, v*d, d, 1)``. Every geometric step returns the image(s) together with the matching
lidar2img, so a 3D point keeps projecting onto the same image content:

- resize to (H', W'): ``u' = u * W'/W, v' = v * H'/H`` (left-multiply ``diag(sx, sy, 1, 1)``);
- crop at (top, left): ``u' = u - left, v' = v - top``;
- pad at the bottom and right (to a multiple of 32): lidar2img unchanged.

Pixel convention: u, v are continuous coordinates in which pixel (row i, column j) covers
``[j, j+1) x [i, i+1)``; it is the convention of ``grid_sample(align_corners=False)`` with
``u / W``, as the head samples features, and under it a resize is exactly a scale. (The
calibration's intrinsics put pixel centres at integers, half a pixel apart from this; DETR3D
and MSF3DDETR ignore the difference too, and so does this project.)

Normalisation: ``(x - mean) / std`` per channel after an optional RGB -> BGR swap. The two
conventions: torchvision weights expect RGB with ImageNet mean/std (in 0..255 units),
caffe (detectron/MSRA) weights expect BGR with mean (103.53, 116.28, 123.675) and std 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

TORCHVISION_MEAN = (123.675, 116.28, 103.53)  # RGB, 0..255 units
TORCHVISION_STD = (58.395, 57.12, 57.375)
CAFFE_MEAN = (103.53, 116.28, 123.675)  # BGR
CAFFE_STD = (1.0, 1.0, 1.0)


def _check_images(images: torch.Tensor, name: str = "images") -> None:
    if not isinstance(images, torch.Tensor) or images.dim() < 3 or images.shape[-3] != 3:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images)
        raise ValueError(f"{name} must be a tensor [..., 3, H, W] (RGB), got {shape}")


def _check_lidar2img(lidar2img: torch.Tensor, images: torch.Tensor) -> None:
    if lidar2img.shape[-2:] != (4, 4) or lidar2img.shape[:-2] != images.shape[:-3]:
        raise ValueError(
            f"lidar2img must be [{', '.join(map(str, images.shape[:-3]))}, 4, 4] to match "
            f"images {tuple(images.shape)}, got {tuple(lidar2img.shape)}"
        )


def normalize_images(images: torch.Tensor, mean, std, to_rgb: bool = True) -> torch.Tensor:
    """RGB images [..., 3, H, W] (0..255) -> float32 ``(x - mean) / std``.

    ``to_rgb=True`` keeps RGB (torchvision weights); ``to_rgb=False`` swaps to BGR first (caffe
    weights). ``mean`` and ``std`` are given in the output's channel order.
    """
    _check_images(images)
    x = images if to_rgb else images.flip(-3)  # (..., 3, H, W) in the weights' order
    dtype = x.dtype if x.is_floating_point() else torch.float32
    mean = torch.as_tensor(mean, dtype=dtype, device=x.device).view(3, 1, 1)
    std = torch.as_tensor(std, dtype=dtype, device=x.device).view(3, 1, 1)
    return torch.sub(x, mean).div_(std)  # (uint8 is read as float32 by the subtraction itself)


def pad_to_multiple(
    images: torch.Tensor, divisor: int = 32, value: float = 0.0
) -> tuple[torch.Tensor, tuple[int, int]]:
    """Pad [..., C, H, W] at the bottom and right to a multiple of ``divisor``.

    Returns ``(padded [..., C, H_pad, W_pad], (H_pad, W_pad))``. Pixels keep their coordinates,
    so lidar2img needs no change. Padding happens after normalisation (value 0 = the mean).
    """
    if divisor < 1:
        raise ValueError(f"pad divisor must be >= 1, got {divisor}")
    h, w = images.shape[-2:]
    hp, wp = -(-h // divisor) * divisor, -(-w // divisor) * divisor
    if (hp, wp) == (h, w):
        return images, (h, w)
    return F.pad(images, (0, wp - w, 0, hp - h), value=value), (hp, wp)


def scale_lidar2img(lidar2img: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """lidar2img [..., 4, 4] for images resized by (sx, sy): rows u and v scaled."""
    s = torch.tensor([sx, sy, 1.0, 1.0], dtype=lidar2img.dtype, device=lidar2img.device)
    return lidar2img * s[:, None]  # == diag(sx, sy, 1, 1) @ lidar2img


def shift_lidar2img(lidar2img: torch.Tensor, du: float, dv: float) -> torch.Tensor:
    """lidar2img [..., 4, 4] for pixel coordinates shifted by (du, dv): u' = u + du.

    On homogeneous (u*d, v*d, d): row_u += du * row_d, row_v += dv * row_d.
    """
    out = lidar2img.clone()
    out[..., 0, :] = lidar2img[..., 0, :] + du * lidar2img[..., 2, :]
    out[..., 1, :] = lidar2img[..., 1, :] + dv * lidar2img[..., 2, :]
    return out


def resize_images(
    images: torch.Tensor,
    scale: float | None = None,
    size: tuple[int, int] | None = None,
    lidar2img: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Resize [..., 3, H, W] by ``scale`` (new size ``round(H*scale), round(W*scale)``) or to
    ``size`` = (H', W'); bilinear with antialiasing (a downscale averages, as PIL does).

    Returns ``(resized, lidar2img')`` with lidar2img' scaled by the actual ratios W'/W and
    H'/H (which differ from ``scale`` by the rounding), or None when no lidar2img is given.
    uint8 in -> uint8 out (rounded).
    """
    _check_images(images)
    if (scale is None) == (size is None):
        raise ValueError("resize_images needs exactly one of scale and size")
    h, w = images.shape[-2:]
    if size is None:
        if scale <= 0:
            raise ValueError(f"resize scale must be > 0, got {scale}")
        size = (max(1, round(h * scale)), max(1, round(w * scale)))
    nh, nw = int(size[0]), int(size[1])
    lead = images.shape[:-3]
    x = images.reshape(-1, 3, h, w).float()  # (N, 3, H, W)
    antialias = nh < h or nw < w
    y = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=antialias)
    if images.dtype == torch.uint8:
        y = y.round().clamp(0, 255).to(torch.uint8)
    else:
        y = y.to(images.dtype)
    y = y.reshape(*lead, 3, nh, nw)
    if lidar2img is None:
        return y, None
    _check_lidar2img(lidar2img, images)
    return y, scale_lidar2img(lidar2img, nw / w, nh / h)


def crop_images(
    images: torch.Tensor,
    top: int,
    left: int,
    height: int,
    width: int,
    lidar2img: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Crop [..., C, H, W] to rows ``top:top+height``, columns ``left:left+width`` (must lie
    inside the image). Returns ``(cropped, lidar2img shifted by (-left, -top) or None)``."""
    h, w = images.shape[-2:]
    if not (0 <= top and 0 <= left and height > 0 and width > 0):
        raise ValueError(
            f"crop (top={top}, left={left}, height={height}, width={width}) needs top, left >= 0 "
            "and height, width > 0"
        )
    if top + height > h or left + width > w:
        raise ValueError(
            f"crop rows {top}:{top + height}, cols {left}:{left + width} exceed image {h} x {w}"
        )
    out = images[..., top : top + height, left : left + width]
    if lidar2img is None:
        return out, None
    _check_lidar2img(lidar2img, images)
    return out, shift_lidar2img(lidar2img, -left, -top)
