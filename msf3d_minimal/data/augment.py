"""Training-time augmentation of a collated batch, the way the reference trains (mmdet3d).

Per sample, in this order:

1. a global transform ``A = T @ S @ R @ F`` of the LiDAR frame: ``F`` mirrors y (probability
   ``flip_y``) and/or x (``flip_x``), ``R`` turns by a yaw uniform in ``[-rotation, rotation]``,
   ``S`` scales by a factor uniform in ``scale``, ``T`` shifts by N(0, translation_std^2) per
   axis. Points and boxes move with ``A``: centers ``A c``, sizes ``s * (w, l, h)``, headings
   ``atan2(A_xy (cos, sin))``, velocities ``A_xy v`` (mmdet3d scales velocities too);
2. ``lidar2img := lidar2img @ A^-1``: a moved point projects onto the same pixel as before,
   so the images need no change and camera sampling stays exact;
3. GT whose center leaves ``pc_range`` is dropped (mmdet3d's ObjectRangeFilter);
4. the points are shuffled (which points a full voxel keeps is random, as in the reference);
5. photometric distortion of each camera image (brightness, contrast, saturation, each with
   probability 0.5; mmdet's PhotoMetricDistortionMultiViewImage), drawn also when a sample
   carries no images (a LiDAR-only model does not load them), so that the random numbers, and
   every later sample's augmentation, do not depend on whether images were loaded.

Randomness comes from a ``numpy.random.Generator`` the caller seeds (training seeds it with the
run's seed, the process rank and the global step, so a resumed run augments identically).
Departures from the reference: no hue jitter or channel swap in the photometric step (a CPU
cost for little on synthetic colours); ``lidar2ego`` is left as it was (augmented samples are
for the loss only, never exported to the global frame). The reference's pillar configs do not
flip or rotate at all and its voxel configs flip without updating lidar2img (a bug); here every
geometric step keeps the projections exact, but a flip leaves each image with its own camera,
so a mirrored scene's left objects are seen by the right cameras: the per-camera attention
weights (which are indexed by camera) see mirrored geometry half of the time.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from msf3d_minimal.constants import PC_RANGE


def global_transform(rng: np.random.Generator, cfg) -> np.ndarray:
    """A random 4x4 ``T @ S @ R @ F`` (float64) drawn as the module docstring says."""
    flip = np.eye(4)
    if rng.random() < cfg.flip_y:
        flip[1, 1] = -1.0  # y -> -y (BEV horizontal flip)
    if rng.random() < cfg.flip_x:
        flip[0, 0] = -1.0  # x -> -x (BEV vertical flip)
    theta = rng.uniform(-cfg.rotation, cfg.rotation)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.eye(4)
    rot[:2, :2] = [[c, -s], [s, c]]
    scale = np.diag([*(rng.uniform(*cfg.scale),) * 3, 1.0])
    shift = np.eye(4)
    shift[:3, 3] = rng.normal(0.0, cfg.translation_std, 3) if cfg.translation_std > 0 else 0.0
    return shift @ scale @ rot @ flip


def transform_boxes(boxes: torch.Tensor, A: np.ndarray) -> torch.Tensor:
    """Boxes [M, 9] (x, y, z, w, l, h, yaw, vx, vy) moved by the similarity ``A`` (4x4)."""
    b = boxes.double().numpy()
    lin = A[:3, :3]
    scale = abs(np.linalg.det(lin)) ** (1.0 / 3.0)
    centers = b[:, :3] @ lin.T + A[:3, 3]  # (M, 3)
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6])], axis=1) @ lin[:2, :2].T  # (M, 2)
    velocity = b[:, 7:9] @ lin[:2, :2].T  # (M, 2)
    out = np.concatenate(
        [centers, b[:, 3:6] * scale, np.arctan2(heading[:, 1], heading[:, 0])[:, None], velocity],
        axis=1,
    )
    return torch.from_numpy(out).to(boxes.dtype)


def photometric_jitter(rng: np.random.Generator, views: int) -> list[tuple]:
    """Per view (brightness delta, contrast factor, saturation factor), each None with
    probability 0.5: delta in [-32, 32], factors in [0.5, 1.5], drawn view by view in that order.
    """
    draw = lambda lo, hi: rng.uniform(lo, hi) if rng.random() < 0.5 else None  # noqa: E731
    return [(draw(-32.0, 32.0), draw(0.5, 1.5), draw(0.5, 1.5)) for _ in range(views)]


def photometric(images: torch.Tensor, jitter: list[tuple]) -> torch.Tensor:
    """uint8 [V, 3, H, W] -> uint8, view v changed by ``jitter[v]`` (`photometric_jitter`)."""
    x = images.float()  # (V, 3, H, W)
    for v, (brightness, contrast, saturation) in enumerate(jitter):
        if brightness is not None:
            x[v] += brightness
        if contrast is not None:
            x[v] *= contrast
        if saturation is not None:  # blend with the grey image
            grey = (x[v] * torch.tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(0)
            x[v] = grey + saturation * (x[v] - grey)
    return x.clamp_(0, 255).round_().to(torch.uint8)


def augment_sample(sample: dict, cfg, rng: np.random.Generator, pc_range=PC_RANGE) -> dict:
    """One sample (``points`` [P, 5], ``gt_boxes`` [M, 9], ``gt_labels`` [M], ``gt_tokens``,
    ``lidar2img`` [6, 4, 4] and optionally ``images`` uint8 [6, 3, H, W]) -> a new augmented
    dict with the same keys and shapes (M may shrink: GT leaving ``pc_range`` is dropped)."""
    out = dict(sample)
    A = global_transform(rng, cfg)
    points = sample["points"]
    xyz = points[:, :3].double().numpy() @ A[:3, :3].T + A[:3, 3]
    points = torch.cat([torch.from_numpy(xyz).to(points.dtype), points[:, 3:]], dim=1)
    if cfg.shuffle_points:
        points = points[torch.from_numpy(rng.permutation(len(points)))]
    out["points"] = points
    boxes = transform_boxes(sample["gt_boxes"], A)
    lo, hi = np.asarray(pc_range[:3]), np.asarray(pc_range[3:])
    c = boxes[:, :3].double().numpy()
    keep = np.all((c > lo) & (c < hi), axis=1)
    out["gt_boxes"] = boxes[torch.from_numpy(keep)]
    out["gt_labels"] = sample["gt_labels"][torch.from_numpy(keep)]
    if "gt_tokens" in sample:
        out["gt_tokens"] = [t for t, k in zip(sample["gt_tokens"], keep) if k]
    l2i = sample["lidar2img"]
    out["lidar2img"] = (l2i.double() @ torch.from_numpy(np.linalg.inv(A))).to(l2i.dtype)
    if cfg.photometric:  # drawn even without images, so that the random stream is the same
        jitter = photometric_jitter(rng, l2i.shape[0])
        if "images" in sample and sample["images"].numel():
            out["images"] = photometric(sample["images"], jitter)
    return out


def augment_batch(batch: dict, cfg, rng: np.random.Generator, pc_range=PC_RANGE) -> dict:
    """`augment_sample` on every sample of a `collate` batch; returns a new batch dict (the
    input batch is left as it was)."""
    stacked = ("lidar2img", "images")
    keys = [k for k in ("points", "gt_boxes", "gt_labels", "gt_tokens", *stacked) if k in batch]
    samples = [
        augment_sample({k: batch[k][i] for k in keys}, cfg, rng, pc_range)
        for i in range(len(batch["points"]))
    ]
    out = dict(batch)
    for k in keys:
        values = [sample[k] for sample in samples]
        out[k] = torch.stack(values) if k in stacked else values
    return out
