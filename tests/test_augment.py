"""Training augmentation: projections stay exact, boxes / velocities move with the points."""

from pathlib import Path

import numpy as np
import pytest
import torch

from msf3d_minimal import geometry
from msf3d_minimal.config import AugmentConfig, preset
from msf3d_minimal.data import NuScenesDataset, collate
from msf3d_minimal.data.augment import augment_batch, augment_sample, transform_boxes

DATA = Path(__file__).resolve().parents[1] / "data_samples"


@pytest.fixture(scope="module")
def item():
    cfg = preset("tiny")
    return NuScenesDataset.from_config(cfg, DATA, "v1.0-synthetic", split="train")[0]


def _strong():
    return AugmentConfig(rotation=0.6, scale=(0.9, 1.1), translation_std=0.5, flip_x=0.5)


@pytest.mark.parametrize("seed", range(6))
def test_projections_of_gt_corners_are_unchanged(item, seed):
    aug = augment_sample(item, _strong(), np.random.default_rng(seed))
    kept = [item["gt_tokens"].index(t) for t in aug["gt_tokens"]]
    assert len(kept) > 0
    before = geometry.box_corners(item["gt_boxes"][kept].double()).reshape(-1, 3)
    after = geometry.box_corners(aug["gt_boxes"].double()).reshape(-1, 3)
    # the corner sets match (a mirrored box lists its corners in another order)
    for cam in range(6):
        uv0, d0, f0 = geometry.project_points(before, item["lidar2img"][cam].double())
        uv1, d1, f1 = geometry.project_points(after, aug["lidar2img"][cam].double())
        front = f0.reshape(-1, 8).all(1) & f1.reshape(-1, 8).all(1)  # boxes before the lens
        p0 = uv0.reshape(-1, 8, 2)[front]
        p1 = uv1.reshape(-1, 8, 2)[front]
        dist = torch.cdist(p0, p1).amin(-1)  # (M, 8): each corner's nearest corner after
        assert dist.max() < 0.05, f"camera {cam}: corners moved {dist.max():.3f} px"
        d0, d1 = d0.reshape(-1, 8)[front], d1.reshape(-1, 8)[front]
        assert torch.allclose(d0.sort(-1).values, d1.sort(-1).values, rtol=1e-4, atol=1e-3)


def test_points_move_with_the_boxes(item):
    rng = np.random.default_rng(3)
    cfg = AugmentConfig(shuffle_points=False, photometric=False, translation_std=0.3)
    aug = augment_sample(item, cfg, rng)
    # each point keeps its pixel in every camera
    p0 = item["points"][:, :3].double()
    p1 = aug["points"][:, :3].double()
    uv0, _, f0 = geometry.project_points(p0, item["lidar2img"][0].double())
    uv1, _, f1 = geometry.project_points(p1, aug["lidar2img"][0].double())
    both = f0 & f1 & (uv0.abs().amax(1) < 1e4)  # in front of the lens (not at its plane)
    assert both.sum() > 1000 and (f0 != f1).sum() < 10
    assert torch.allclose(uv0[both], uv1[both], atol=2e-2)
    assert torch.equal(aug["points"][:, 3:], item["points"][:, 3:])  # intensity, time lag


def test_box_transform_rotates_velocity_and_heading():
    boxes = torch.tensor([[10.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 5.0, 0.0]])
    A = np.eye(4)
    A[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # +90 degrees
    A[:3, :3] *= 1.05
    out = transform_boxes(boxes, A)[0]
    torch.testing.assert_close(out[:3], torch.tensor([0.0, 10.5, 0.0]))
    torch.testing.assert_close(out[3:6], torch.tensor([2.1, 4.2, 1.575]))
    assert out[6] == pytest.approx(np.pi / 2)
    torch.testing.assert_close(out[7:], torch.tensor([0.0, 5.25]), atol=1e-6, rtol=0)
    mirror = np.diag([1.0, -1.0, 1.0, 1.0])  # y -> -y: heading 30 deg -> -30 deg
    b = boxes.clone()
    b[0, 6], b[0, 8] = np.pi / 6, 2.0
    out = transform_boxes(b, mirror)[0]
    assert out[6] == pytest.approx(-np.pi / 6) and out[8] == pytest.approx(-2.0)


def test_photometric_changes_images_only_and_stays_uint8(item):
    aug = augment_sample(item, AugmentConfig(), np.random.default_rng(0))
    assert aug["images"].dtype == torch.uint8 and aug["images"].shape == item["images"].shape
    assert not torch.equal(aug["images"], item["images"])


def test_samples_without_images_augment_as_with_them(item):
    # a LiDAR-only model loads no images: its points, boxes and projections, and every later
    # sample's, must be augmented exactly as if the images were there (the same random draws)
    blind = dict(item, images=torch.zeros(6, 3, 0, 0, dtype=torch.uint8))
    seen = augment_batch(collate([item, item]), AugmentConfig(), np.random.default_rng(3))
    unseen = augment_batch(collate([blind, blind]), AugmentConfig(), np.random.default_rng(3))
    for k in ("points", "gt_boxes", "gt_labels"):
        assert all(torch.equal(x, y) for x, y in zip(seen[k], unseen[k])), k
    assert torch.equal(seen["lidar2img"], unseen["lidar2img"])
    assert unseen["images"].shape == (2, 6, 3, 0, 0)


def test_batch_is_seeded_and_leaves_the_input_alone(item):
    batch = collate([item, item])
    snapshot = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    a = augment_batch(batch, AugmentConfig(), np.random.default_rng([0, 0, 5]))
    b = augment_batch(batch, AugmentConfig(), np.random.default_rng([0, 0, 5]))
    for k in ("points", "gt_boxes"):
        assert all(torch.equal(x, y) for x, y in zip(a[k], b[k]))
    assert torch.equal(a["images"], b["images"]) and torch.equal(a["lidar2img"], b["lidar2img"])
    assert not torch.equal(a["lidar2img"][0], a["lidar2img"][1])  # each sample its own draw
    for k, v in snapshot.items():
        assert torch.equal(batch[k], v), k
    assert torch.equal(batch["points"][0], item["points"])


def test_boxes_leaving_the_range_are_dropped():
    sample = {
        "points": torch.zeros((1, 5)),
        "gt_boxes": torch.tensor(
            [[51.0, 0.0, 0.0, 1, 1, 1, 0, 0, 0], [1.0, 0, 0, 1, 1, 1, 0, 0, 0]]
        ),
        "gt_labels": torch.tensor([0, 1]),
        "gt_tokens": ["far", "near"],
        "lidar2img": torch.eye(4).repeat(6, 1, 1),
    }
    cfg = AugmentConfig(rotation=0.0, scale=(1.05, 1.05), flip_x=0.0, flip_y=0.0)
    out = augment_sample(sample, cfg, np.random.default_rng(0))
    assert out["gt_tokens"] == ["near"] and out["gt_labels"].tolist() == [1]
