"""Pictures of a sample: a bird's-eye view of points and boxes, and the 6 cameras with boxes.

- ``plot_bev``: LiDAR points (coloured by height or time lag) with GT boxes (solid) and
  predicted boxes (dashed), each with a heading tick, in class colours, LIDAR_TOP frame.
- ``plot_cameras``: the 6 images in the layout of the paper's qualitative figure (front row
  FRONT_LEFT, FRONT, FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT) with the 3D boxes
  projected through ``lidar2img``, optionally with LiDAR points coloured by depth.

Inputs are the dataset's item fields (torch or numpy): boxes [N, 9] (or [N, 7]) in LIDAR_TOP,
labels [N] into constants.CLASSES, images uint8 [6, 3, H, W], lidar2img [6, 4, 4].
Figures are small (a few inches, low dpi) so that notebooks stay light.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import torch

from msf3d_minimal import geometry
from msf3d_minimal.constants import CAMERAS, CLASSES, PC_RANGE

# One colour per class (tab10, in class order), as an RGB tuple.
CLASS_COLORS = {name: plt.get_cmap("tab10")(i)[:3] for i, name in enumerate(CLASSES)}
# Grid position of each camera: the paper's qualitative-figure layout.
CAMERA_GRID = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
# Box edges as corner pairs (devkit corner order: 0-3 front face, 4-7 back face).
BOX_EDGES = (
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 0),
    (4, 5),
    (5, 6),
    (6, 7),
    (7, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
)


def _np(x):
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _select(boxes, labels, scores, score_thresh):
    boxes, labels, scores = _np(boxes), _np(labels), _np(scores)
    if boxes is None:
        return np.zeros((0, 7)), np.zeros(0, dtype=int)
    labels = np.zeros(len(boxes), dtype=int) if labels is None else labels.astype(int)
    if scores is not None:
        keep = scores >= score_thresh
        boxes, labels = boxes[keep], labels[keep]
    return boxes.astype(np.float64), labels


def _in_image(uv, img_shape):
    h, w = img_shape
    return (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)


def _legend(ax, labels, loc="upper left"):
    present = sorted(set(int(i) for i in labels))
    if not present:
        return
    handles = [plt.Line2D([], [], color=CLASS_COLORS[CLASSES[i]], lw=2) for i in present]
    names = [CLASSES[i] for i in present]
    ax.legend(handles, names, loc=loc, fontsize=5, ncol=2, framealpha=0.6, handlelength=1)


def plot_bev(
    points=None,
    gt_boxes=None,
    gt_labels=None,
    pred_boxes=None,
    pred_labels=None,
    pred_scores=None,
    score_thresh: float = 0.3,
    color_by: str = "z",
    extent=PC_RANGE,
    max_points: int = 30000,
    ax=None,
    title: str | None = None,
    legend: bool = True,
):
    """Bird's-eye view in LIDAR_TOP: points [P, >=3], GT boxes (solid), predictions (dashed).

    ``color_by`` is "z" (height), "time_lag" (column 4) or None; ``extent`` is pc_range
    (x0, y0, _, x1, y1, _). Predictions below ``score_thresh`` are not drawn. In nuScenes the
    car drives along LIDAR_TOP's +y (its +x points to the right). Returns the axes.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(4, 4), dpi=72)
    pts = _np(points)
    if pts is not None and len(pts):
        if len(pts) > max_points:  # evenly thinned, deterministic
            pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
        if color_by == "time_lag" and pts.shape[1] > 4:
            c, cmap = pts[:, 4], "viridis"
        elif color_by == "z":
            c, cmap = np.clip(pts[:, 2], -3, 2), "Greys_r"
        else:
            c, cmap = "0.4", None
        ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c=c, cmap=cmap, linewidths=0)
    for boxes, labels, style in (
        (*_select(gt_boxes, gt_labels, None, 0), "-"),
        (*_select(pred_boxes, pred_labels, pred_scores, score_thresh), "--"),
    ):
        if not len(boxes):
            continue
        corners = geometry.box_corners(boxes)  # (N, 8, 3)
        for box, corner, label in zip(boxes, corners, labels):
            color = CLASS_COLORS[CLASSES[label]]
            ring = corner[[0, 1, 5, 4, 0], :2]  # top face, x-y
            ax.plot(ring[:, 0], ring[:, 1], style, color=color, lw=1)
            front = corner[[0, 1], :2].mean(0)  # center of the front face
            ax.plot([box[0], front[0]], [box[1], front[1]], style, color=color, lw=1)
    labels_all = np.concatenate(
        [
            _select(gt_boxes, gt_labels, None, 0)[1],
            _select(pred_boxes, pred_labels, pred_scores, score_thresh)[1],
        ]
    )
    if legend:
        _legend(ax, labels_all)
    ax.plot([0], [0], "o", color="red", ms=3)  # the sensor
    ax.set_xlim(extent[0], extent[3])
    ax.set_ylim(extent[1], extent[4])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, LIDAR_TOP)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    ax.tick_params(labelsize=6)
    if title:
        ax.set_title(title, fontsize=8)
    return ax


def draw_projected_boxes(
    ax, boxes, labels, lidar2img, img_shape, style: str = "-", min_depth: float = 0.1
):
    """Draw boxes [N, >=7] projected with one camera's lidar2img [4, 4] on ``ax``.

    Edges with an end behind ``min_depth`` are skipped (a box partly behind the camera keeps
    its visible edges). Returns the number of boxes with at least one edge drawn in the image.
    """
    boxes, labels = _select(boxes, labels, None, 0)
    if not len(boxes):
        return 0
    uv, depth, _ = geometry.project_boxes(
        boxes, _np(lidar2img).astype(np.float64)
    )  # (N, 8, 2), (N, 8)
    h, w = img_shape
    drawn = 0
    for box_uv, box_d, label in zip(uv, depth, labels):
        front = box_d > min_depth
        inside = front & _in_image(box_uv, (h, w))
        if not inside.any():
            continue
        drawn += 1
        color = CLASS_COLORS[CLASSES[label]]
        for a, b in BOX_EDGES:
            if front[a] and front[b]:
                ax.plot(box_uv[[a, b], 0], box_uv[[a, b], 1], style, color=color, lw=0.8)
    return drawn


def plot_cameras(
    images,
    lidar2img,
    gt_boxes=None,
    gt_labels=None,
    pred_boxes=None,
    pred_labels=None,
    pred_scores=None,
    score_thresh: float = 0.3,
    points=None,
    max_points: int = 20000,
    figsize=(7.5, 3.0),
    dpi: int = 72,
):
    """The 6 cameras in the paper's layout with projected GT (solid) / predicted (dashed) boxes.

    images uint8 [6, 3, H, W] in constants.CAMERAS order, lidar2img [6, 4, 4]; optional
    LiDAR ``points`` [P, >=3] (thinned to ``max_points``) are drawn coloured by depth.
    Returns the figure.
    """
    images, lidar2img = _np(images), _np(lidar2img).astype(np.float64)
    if images.ndim != 4 or images.shape[:2] != (len(CAMERAS), 3):
        raise ValueError(f"images must be [6, 3, H, W], got shape {images.shape}")
    if lidar2img.shape != (len(CAMERAS), 4, 4):
        raise ValueError(f"lidar2img must be [6, 4, 4], got shape {lidar2img.shape}")
    h, w = images.shape[2:]
    pred = _select(pred_boxes, pred_labels, pred_scores, score_thresh)
    pts = None if points is None else _np(points)[:, :3].astype(np.float64)
    if pts is not None and len(pts) > max_points:  # evenly thinned, deterministic
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
    fig, axes = plt.subplots(2, 3, figsize=figsize, dpi=dpi)
    for r, row in enumerate(CAMERA_GRID):
        for c, cam in enumerate(row):
            ax, i = axes[r, c], CAMERAS.index(cam)
            ax.imshow(images[i].transpose(1, 2, 0))
            if pts is not None:
                uv, depth, _ = geometry.project_points(pts, lidar2img[i])
                ok = (depth > 1) & _in_image(uv, (h, w))
                c_depth = np.minimum(depth[ok], 50)
                ax.scatter(uv[ok, 0], uv[ok, 1], s=0.3, c=c_depth, cmap="jet_r", linewidths=0)
            draw_projected_boxes(ax, gt_boxes, gt_labels, lidar2img[i], (h, w), "-")
            draw_projected_boxes(ax, *pred, lidar2img[i], (h, w), "--")
            ax.set_xlim(0, w)
            ax.set_ylim(h, 0)
            ax.set_title(cam, fontsize=7)
            ax.axis("off")
    fig.tight_layout(pad=0.3)
    return fig
