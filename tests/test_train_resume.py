"""Training on data_samples: an interrupted run resumes bit for bit; init-from; device rules."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from conftest import DATA_SAMPLES

from msf3d_minimal.config import preset
from msf3d_minimal.models import build_detector
from msf3d_minimal.train import (
    init_from_checkpoints,
    load_checkpoint,
    save_checkpoint,
    setup_process,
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


def _weights_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_is_bit_identical(tmp_path):
    cfg = _small(data__num_sweeps=0)
    v = _version()
    full = tmp_path / "full"
    train(cfg, DATAROOT, v, full, device="cpu", max_samples=2, log_every=1)
    part = tmp_path / "part"
    train(cfg, DATAROOT, v, part, device="cpu", max_samples=2, max_steps=3)  # "interrupted"
    assert load_checkpoint(part / "latest.pt")["progress"]["step_in_epoch"] == 1  # mid-epoch
    assert not (part / "final.pt").exists()
    train(cfg, DATAROOT, v, part, device="cpu", max_samples=2, resume=part / "latest.pt")
    a = load_checkpoint(full / "final.pt")["model"]
    b = load_checkpoint(part / "final.pt")["model"]
    assert _weights_equal(a, b)
    init = build_detector(cfg).state_dict()
    assert not _weights_equal(a, init)  # it did train
    # the optimiser and schedule continued too
    ca, cb = load_checkpoint(full / "latest.pt"), load_checkpoint(part / "latest.pt")
    assert ca["scheduler"]["last_epoch"] == cb["scheduler"]["last_epoch"] == 4
    assert ca["progress"] == cb["progress"]
    # a crash (no graceful save) during step 3: resume from the last --ckpt-every checkpoint
    crash = tmp_path / "crash"

    def crash_at_step_3(line):
        if line.startswith("epoch 2/2 it 1/2"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(
            cfg,
            DATAROOT,
            v,
            crash,
            device="cpu",
            max_samples=2,
            ckpt_every=1,
            log_every=1,
            log=crash_at_step_3,
        )
    assert load_checkpoint(crash / "latest.pt")["progress"]["global_step"] == 2
    train(cfg, DATAROOT, v, crash, device="cpu", max_samples=2, resume=crash / "latest.pt")
    assert _weights_equal(a, load_checkpoint(crash / "final.pt")["model"])
    with pytest.raises(ValueError, match="weights only"):  # final.pt is slim: not resumable
        train(cfg, DATAROOT, v, tmp_path / "x", device="cpu", resume=full / "final.pt")


def test_init_from_single_sensor_checkpoints(tmp_path):
    torch.manual_seed(1)
    cam = build_detector(_small(modality="camera"))
    lid = build_detector(_small(modality="lidar"))
    save_checkpoint(tmp_path / "cam.pt", cam, _small(modality="camera"))
    save_checkpoint(tmp_path / "lid.pt", lid, _small(modality="lidar"))
    fusion = build_detector(_small())
    lines = []
    report = init_from_checkpoints(fusion, [tmp_path / "cam.pt", tmp_path / "lid.pt"], lines.append)
    sd = fusion.state_dict()
    for k, t in cam.state_dict().items():
        if k.startswith("camera_branch."):
            assert torch.equal(sd[k], t), k
    for k, t in lid.state_dict().items():
        if k.startswith("lidar_branch."):
            assert torch.equal(sd[k], t), k
    assert report["copied"][str(tmp_path / "lid.pt")] > 0
    assert any("keep their fresh init" in s or "not copied" in s for s in lines)


def test_refuses_cuda_without_cuda():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(RuntimeError, match="--device cuda"):
        setup_process("cuda")
