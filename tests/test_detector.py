"""MSF3DDETR detector assembly with small stand-in branches (the real branches: see
tests/test_detector_presets.py): modality switch, forward/predict contracts, errors."""

import pytest
import torch
from torch import nn

from msf3d_minimal.config import preset
from msf3d_minimal.models.detector import MSF3DDETR
from msf3d_minimal.utils import seed_everything


class StandInCamera(nn.Module):
    """Same contract as CameraBranch: uint8 [B, 6, 3, H, W] -> 4 x [B, 6, C, h, w], pad_hw."""

    def __init__(self, c):
        super().__init__()
        self.conv = nn.Conv2d(3, c, 3, padding=1)

    def forward(self, images):
        b, n, _, h, w = images.shape
        hp, wp = -(-h // 32) * 32, -(-w // 32) * 32
        x = images.float().flatten(0, 1) / 255.0
        x = nn.functional.pad(x, (0, wp - w, 0, hp - h))
        feats = [self.conv(nn.functional.avg_pool2d(x, s)) for s in (4, 8, 16, 32)]
        return [f.view(b, n, *f.shape[1:]) for f in feats], (hp, wp)


class StandInLidar(nn.Module):
    """Same contract as LidarBranch: list of [P, 5] -> 4 BEV maps [B, C, h, w]."""

    def __init__(self, c, n=16):
        super().__init__()
        self.lin, self.n = nn.Linear(5, c), n

    def forward(self, points):
        maps = []
        for p in points:
            ij = ((p[:, :2] + 51.2) / 102.4 * self.n).long().clamp(0, self.n - 1)
            m = torch.zeros(self.n * self.n, self.lin.out_features)
            m = m.index_add(0, ij[:, 1] * self.n + ij[:, 0], self.lin(p))
            maps.append(m.T.reshape(-1, self.n, self.n))
        bev = torch.stack(maps)
        return [nn.functional.avg_pool2d(bev, 2**i) for i in range(4)]


def _cfg(modality):
    return preset("tiny", modality=modality, head__num_queries=20, head__num_layers=2)


def _model(modality):
    seed_everything(0)
    c = _cfg(modality).head.embed_dims
    return MSF3DDETR(_cfg(modality), StandInCamera(c), StandInLidar(c))


def _batch(b=2):
    g = torch.Generator().manual_seed(0)
    l2i = torch.eye(4).repeat(b, 6, 1, 1)
    l2i[..., 0, 2], l2i[..., 1, 2] = 48.0, 32.0
    return {
        "images": torch.randint(0, 255, (b, 6, 3, 54, 90), dtype=torch.uint8, generator=g),
        "lidar2img": l2i,
        "points": [torch.randn(100, 5, generator=g) * 10 for _ in range(b)],
        "sample_token": [f"tok{i}" for i in range(b)],
    }


@pytest.mark.parametrize("modality", ["fusion", "camera", "lidar"])
def test_modality_switch_builds_only_needed_branches(modality):
    m = _model(modality)
    assert (m.camera_branch is not None) == (modality != "lidar")
    assert (m.lidar_branch is not None) == (modality != "camera")
    out = m(_batch(), return_aux=True)
    assert out["cls_logits"].shape == (2, 2, 20, 10)
    assert out["box_code"].shape == (2, 2, 20, 10)
    assert out["reference_points"].shape == (3, 2, 20, 3)
    assert ("img_mask" in out) == (modality != "lidar")
    assert ("bev_weights" in out) == (modality != "camera")


def test_lidar_model_ignores_missing_images():
    m = _model("lidar")
    batch = _batch()
    del batch["images"], batch["lidar2img"]
    assert m(batch)["cls_logits"].shape == (2, 2, 20, 10)
    with pytest.raises(KeyError, match="images"):
        _model("camera")(batch)


def test_predict_contract_and_layers():
    m = _model("fusion").train()
    batch = _batch()
    res = m.predict(batch, topk=50)
    assert m.training  # mode restored
    assert len(res) == 2 and res[1]["sample_token"] == "tok1"
    for r in res:
        n = r["boxes"].shape[0]
        assert r["boxes"].shape == (n, 9) and r["scores"].shape == (n,) and n <= 50
        assert r["labels"].dtype == torch.int64
        assert torch.all(r["boxes"][:, 3:6] > 0)
    # deterministic in eval, and another layer gives other boxes
    again = m.predict(batch, topk=50)
    torch.testing.assert_close(res[0]["scores"], again[0]["scores"])
    first = m.predict(batch, layer=0, topk=50)
    assert not torch.equal(first[0]["boxes"], res[0]["boxes"])
    with pytest.raises(IndexError):
        m.predict(batch, layer=5)


def test_channel_mismatch_raises():
    cfg = _cfg("fusion")
    cfg.head.embed_dims = 64
    with pytest.raises(ValueError, match="embed_dims"):
        MSF3DDETR(cfg, StandInCamera(64), StandInLidar(64))


def test_bad_image_shape_raises():
    m = _model("camera")
    batch = _batch()
    batch["images"] = batch["images"][:, :5]
    with pytest.raises(ValueError, match=r"images"):
        m(batch)


def _rig(h, w, f=40.0):
    """lidar2img [6, 4, 4] of six pinhole cameras at the origin (image h x w, yaws as nuScenes)."""
    mats = []
    for yaw in torch.tensor([0.0, -60, 60, 180, 120, -120]).deg2rad():
        c, s = torch.cos(yaw), torch.sin(yaw)
        cam_from_lidar = torch.tensor([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]])
        k = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
        m = torch.eye(4)
        m[:3, :3] = k @ cam_from_lidar
        mats.append(m)
    return torch.stack(mats)


def test_projection_uses_the_padded_size_the_camera_branch_reports():
    """Wiring check of detector -> head -> cross-attention: for non-square images whose padded
    size differs from the raw one (54 x 90 -> 64 x 96), the grid of every valid (query,
    camera) pair equals the reference point's pixel / (W_pad, H_pad) mapped to [-1, 1] (a raw
    size or a swapped (H, W) would move it)."""
    from msf3d_minimal.geometry import project_points

    m = _model("camera").eval()
    batch = _batch(1)
    batch["lidar2img"] = _rig(54, 90)[None]
    out = m(batch, return_aux=True)
    lo, hi = torch.tensor([-51.2, -51.2, -5.0]), torch.tensor([51.2, 51.2, 3.0])
    for layer in range(2):
        pts = out["reference_points"][layer, 0] * (hi - lo) + lo  # (Q, 3) metres
        uv, _, in_front = project_points(pts, batch["lidar2img"][0])  # (6, Q, 2), (6, Q)
        expect = (uv / torch.tensor([96.0, 64.0]) * 2 - 1).transpose(0, 1)  # (Q, 6, 2)
        valid = out["img_mask"][layer, 0]  # (Q, 6)
        assert valid.any()
        assert torch.equal(valid & ~in_front.T, torch.zeros_like(valid))
        torch.testing.assert_close(out["img_grid"][layer, 0][valid], expect[valid])
