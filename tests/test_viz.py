"""viz: BEV and 6-camera plots draw what they are given, where it belongs."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from msf3d_minimal import geometry, viz  # noqa: E402
from msf3d_minimal.constants import CAMERAS, CLASSES  # noqa: E402
from msf3d_minimal.data.calibration import NUSCENES_CALIBRATION as CAL  # noqa: E402


def _rig(scale=0.05):
    """lidar2img [6, 4, 4] of the reference rig, ego and global frames equal, small images."""
    lidar2ego = geometry.transform_matrix(
        CAL["LIDAR_TOP"]["translation"], CAL["LIDAR_TOP"]["rotation"]
    )
    mats = [
        geometry.lidar2img(
            CAL[c]["camera_intrinsic"], geometry.transform_matrix(CAL[c]["translation"], CAL[c]["rotation"]),
            np.eye(4), lidar2ego, np.eye(4), image_scale=scale,
        )
        for c in CAMERAS
    ]  # fmt: skip
    return np.stack(mats), lidar2ego


def test_bev_draws_boxes_and_headings():
    boxes = torch.tensor(
        [[10.0, 0, -1, 2, 4.5, 1.6, 0.3, 0, 0], [-5, 8, -1, 0.7, 0.7, 1.8, 1.0, 1, 0]]
    )
    pts = np.random.default_rng(0).uniform(-40, 40, (500, 5)).astype(np.float32)
    ax = viz.plot_bev(pts, boxes, torch.tensor([0, 5]))
    # one top-face ring + one heading tick per box, and the sensor marker
    assert len(ax.lines) == 2 * 2 + 1
    ring = ax.lines[0].get_xydata()
    assert np.allclose(
        ring[:4], geometry.box_corners(boxes.numpy())[0][[0, 1, 5, 4], :2], atol=1e-5
    )
    assert matplotlib.colors.to_rgb(ax.lines[0].get_color()) == pytest.approx(
        viz.CLASS_COLORS["car"]
    )
    plt.close("all")
    # predictions below the threshold are not drawn; drawn ones are dashed
    ax = viz.plot_bev(None, None, None, boxes, [0, 1], pred_scores=[0.9, 0.1], score_thresh=0.5)
    assert len(ax.lines) == 2 + 1 and ax.lines[0].get_linestyle() == "--"
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts == ["car"]
    plt.close("all")


def test_cameras_layout_and_projected_box():
    M, lidar2ego = _rig()
    images = np.zeros((6, 3, 45, 80), np.uint8)
    # a car 12 m straight ahead of the ego, expressed in LIDAR_TOP
    ego_center = np.array([[12.0, 0.0, 0.8]])
    center = geometry.transform_points(ego_center, geometry.invert_transform(lidar2ego))[0]
    box = np.array([[*center, 1.9, 4.5, 1.6, -np.pi / 2, 0, 0]])  # LIDAR_TOP yaw of ego +x
    fig = viz.plot_cameras(images, M, box, [0])
    axes = fig.axes
    assert [a.get_title() for a in axes] == [c for row in viz.CAMERA_GRID for c in row]
    front = axes[1]  # CAM_FRONT in the top middle
    assert len(front.lines) == 12
    assert len(axes[4].lines) == 0  # CAM_BACK sees nothing
    uv = np.concatenate([ln.get_xydata() for ln in front.lines])
    assert (uv[:, 0] > 0).all() and (uv[:, 0] < 80).all()
    plt.close("all")
    with pytest.raises(ValueError, match=r"images must be \[6, 3, H, W\]"):
        viz.plot_cameras(images[:5], M)
    with pytest.raises(ValueError, match=r"lidar2img must be \[6, 4, 4\]"):
        viz.plot_cameras(images, M[:2])


def test_class_colours_cover_all_classes():
    assert set(viz.CLASS_COLORS) == set(CLASSES)
    assert len(set(viz.CLASS_COLORS.values())) == len(CLASSES)
