"""Training on data_samples: per-epoch validation with the nuScenes metric; distillation."""

from __future__ import annotations

import pytest
import torch
from train_helpers import small_config, train_on_samples

from msf3d_minimal.checkpoint import load_checkpoint, save_checkpoint
from msf3d_minimal.models import build_detector

pytestmark = pytest.mark.usefixtures("one_thread")


def test_per_epoch_validation_and_distillation(tmp_path):
    torch.manual_seed(0)
    cfg = small_config(train__epochs=1)
    teacher = tmp_path / "teacher.pt"
    save_checkpoint(teacher, build_detector(cfg), cfg)
    cfg.loss.distill_weight = 0.5
    cfg.loss.distill_score_thr = 0.0  # an untrained teacher's scores are low: keep all
    lines = []
    hist = train_on_samples(
        cfg,
        tmp_path / "run",
        max_samples=1,
        val_split="val",
        teacher=teacher,
        log_every=1,
        log=lines.append,
    )
    step = hist["steps"][-1]
    assert step["distill.loss"] > 0 and step["loss"] > step["loss_cls"]
    (val,) = hist["val"]
    assert val["epoch"] == 1 and 0.0 <= val["nd_score"] <= 1.0
    assert any("val (val): NDS" in s for s in lines)
    assert (tmp_path / "run" / "val_epoch1" / "results.json").is_file()
    # the checkpoint keeps the per-epoch metrics and still loads with weights_only=True
    assert load_checkpoint(tmp_path / "run" / "latest.pt")["history"]["val"] == hist["val"]


def test_teacher_needs_a_distill_weight(tmp_path):
    cfg = small_config(train__epochs=1)
    save_checkpoint(tmp_path / "t.pt", build_detector(cfg), cfg)
    with pytest.raises(ValueError, match="distill_weight"):
        train_on_samples(
            cfg,
            tmp_path / "run",
            max_samples=1,
            teacher=tmp_path / "t.pt",
        )
