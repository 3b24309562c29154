"""End to end: the real LiDAR-only tiny detector (small head) overfits one data sample with the
project's set loss, i.e. gradients reach every part and the box code matches the loss."""

import pytest
import torch
from conftest import DATA_SAMPLES

from msf3d_minimal.config import preset
from msf3d_minimal.models import BoxCoder, build_detector
from msf3d_minimal.utils import seed_everything


@pytest.mark.skipif(not (DATA_SAMPLES / "v1.0-synthetic").is_dir(), reason="no data_samples")
def test_overfits_one_sample():
    from msf3d_minimal.data import NuScenesDataset, collate
    from msf3d_minimal.loss import SetCriterion

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        seed_everything(0)
        cfg = preset("tiny", modality="lidar", head__num_queries=50, head__num_layers=2)
        batch = collate([NuScenesDataset.from_config(cfg, DATA_SAMPLES, "v1.0-synthetic")[0]])
        model = build_detector(cfg).train()
        criterion = SetCriterion.from_config(cfg.loss, box_coder=BoxCoder())
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        targets = [
            {"gt_labels": lab, "gt_boxes": box}
            for lab, box in zip(batch["gt_labels"], batch["gt_boxes"])
        ]
        losses = []
        for _ in range(20):
            loss = criterion(model(batch), targets)["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert losses[-1] < 0.5 * losses[0], losses
        # every parameter of the LiDAR branch and the head got a gradient
        no_grad = [n for n, p in model.named_parameters() if p.grad is None]
        assert no_grad == [], no_grad
    finally:
        torch.set_num_threads(before)
