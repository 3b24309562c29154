"""Training on data_samples: per-epoch validation with the nuScenes metric; distillation."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from conftest import DATA_SAMPLES

from msf3d_minimal.config import preset
from msf3d_minimal.models import build_detector
from msf3d_minimal.train import (
    load_checkpoint,
    save_checkpoint,
    train,
)

DATAROOT = os.environ.get("MSF3D_TEST_DATAROOT", str(DATA_SAMPLES))


def _version(root=DATAROOT) -> str:
    names = sorted(p.name for p in Path(root).glob("v1.0-*") if p.is_dir())
    assert names, f"no v1.0-* table folder in {root}"
    return names[0]


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread: on a loaded 2-core machine two OpenMP threads make the many small
    ops of the tiny model ~5x slower (measured), and results do not depend on it."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _small(**kw):
    """Tiny preset cut down further so that a step takes well under a second on 2 cores."""
    cfg = preset(
        "tiny",
        head__num_queries=30,
        head__num_layers=2,
        data__image_scale=0.18,
        train__warmup_iters=2,
        train__epochs=2,
        train__batch_size=1,
    )
    for k, v in kw.items():
        cfg.set(k.replace("__", "."), v)
    return cfg


def test_per_epoch_validation_and_distillation(tmp_path):
    torch.manual_seed(0)
    cfg = _small(train__epochs=1)
    teacher = tmp_path / "teacher.pt"
    save_checkpoint(teacher, build_detector(cfg), cfg)
    cfg.loss.distill_weight = 0.5
    cfg.loss.distill_score_thr = 0.0  # an untrained teacher's scores are low: keep all
    lines = []
    hist = train(
        cfg,
        DATAROOT,
        _version(),
        tmp_path / "run",
        device="cpu",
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
    cfg = _small(train__epochs=1)
    save_checkpoint(tmp_path / "t.pt", build_detector(cfg), cfg)
    with pytest.raises(ValueError, match="distill_weight"):
        train(
            cfg,
            DATAROOT,
            _version(),
            tmp_path / "run",
            device="cpu",
            max_samples=1,
            teacher=tmp_path / "t.pt",
        )
