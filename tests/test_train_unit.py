"""Training pieces that need no data: schedule, lr groups, checkpoints, RNG state, CLI overrides."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import torch

from msf3d_minimal.checkpoint import (
    init_from_checkpoints,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from msf3d_minimal.config import preset
from msf3d_minimal.train import (
    ResumableSampler,
    WarmupCosine,
    apply_overrides,
    build_optimizer,
    build_scheduler,
    param_groups,
)


def _lrs(cfg, total):
    model = torch.nn.Linear(2, 2)
    opt = build_optimizer(model, cfg)
    sched = build_scheduler(opt, cfg, total)
    lrs = []
    for _ in range(total + 1):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return np.array(lrs)


def test_schedule_shape():
    cfg = preset(
        "tiny",
        train__lr=1e-3,
        train__warmup_iters=10,
        train__warmup_ratio=1 / 3,
        train__min_lr_ratio=1e-3,
    )
    lrs = _lrs(cfg, 100)
    assert lrs[0] == pytest.approx(1e-3 / 3)  # warmup starts at lr * warmup_ratio
    assert np.all(np.diff(lrs[:10]) > 0)  # rises during warmup
    assert np.all(np.diff(lrs[10:]) < 0)  # then only falls (cosine)
    assert lrs[100] == pytest.approx(1e-6)  # ends at lr * min_lr_ratio
    # after warmup it is exactly the cosine
    it = 40
    expect = 1e-3 * (1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * it / 100)))
    assert lrs[it] == pytest.approx(expect)
    # mmcv linear warmup: regular lr x (1 - (1 - it / w) (1 - ratio))
    f = WarmupCosine(100, 10, 1 / 3, 1e-3)
    cos5 = 1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * 5 / 100))
    assert f(5) == pytest.approx(cos5 * (1 - 0.5 * (2 / 3)))


def test_schedule_rejects_empty_run():
    with pytest.raises(ValueError, match="total_iters"):
        WarmupCosine(0, 10, 0.3, 1e-3)


class _Toy(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.a = torch.nn.Linear(3, 4)
        self.b = torch.nn.Sequential(torch.nn.Linear(4, 2), torch.nn.BatchNorm1d(2))
        self.frozen = torch.nn.Linear(2, 2).requires_grad_(False)

    def forward(self, x):
        return self.b(self.a(x))


def test_param_groups_without_sensor_branches_put_everything_in_other():
    cfg = preset("tiny")
    groups = param_groups(_Toy(), cfg)
    assert [g["name"] for g in groups] == ["other"]
    assert len(groups[0]["params"]) == 4 + 2  # frozen layer left out
    assert groups[0]["weight_decay"] == cfg.train.weight_decay


def test_checkpoint_round_trip_weights_only(tmp_path):
    torch.manual_seed(0)
    cfg = preset("tiny", head__num_queries=17)
    model = _Toy()
    opt = build_optimizer(model, cfg)
    sched = build_scheduler(opt, cfg, 50)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    sched.step()
    path = tmp_path / "c.pt"
    save_checkpoint(
        path,
        model,
        cfg,
        opt,
        sched,
        {"epoch": 1, "step_in_epoch": 0, "global_step": 1, "world_size": 1},
        [rng_state()],
    )
    ckpt = load_checkpoint(path)  # weights_only=True inside
    assert ckpt["config"]["head"]["num_queries"] == 17
    assert ckpt["config"]["data"]["pc_range"] == cfg.data.pc_range  # tuples survive
    model2 = _Toy()
    model2.load_state_dict(ckpt["model"])
    for k, v in model.state_dict().items():
        assert torch.equal(v, model2.state_dict()[k]), k
    opt2 = build_optimizer(model2, cfg)
    sched2 = build_scheduler(opt2, cfg, 50)  # build both first, then load (as train() does)
    opt2.load_state_dict(ckpt["optimizer"])
    sched2.load_state_dict(ckpt["scheduler"])
    assert sched2.last_epoch == 1 and opt2.param_groups[0]["lr"] == opt.param_groups[0]["lr"]
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left no temporary file


def test_rng_state_round_trip():
    state = rng_state()
    a = (random.random(), np.random.rand(), torch.rand(3))
    set_rng_state(state)
    b = (random.random(), np.random.rand(), torch.rand(3))
    assert a[0] == b[0] and a[1] == b[1] and torch.equal(a[2], b[2])


def test_load_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ValueError, match="lacks the 'model'"):
        load_checkpoint(other)


def test_init_from_copies_matching_tensors_and_reports_the_rest(tmp_path):
    torch.manual_seed(0)
    cfg = preset("tiny")
    src = _Toy()
    src.b[0] = torch.nn.Linear(4, 3)  # different shape: must not be copied
    save_checkpoint(tmp_path / "src.pt", src, cfg)
    dst = _Toy()
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    lines = []
    report = init_from_checkpoints(dst, [tmp_path / "src.pt"], log=lines.append)
    sd = dst.state_dict()
    assert torch.equal(sd["a.weight"], src.a.weight)
    assert torch.equal(sd["b.0.weight"], before["b.0.weight"])
    assert {n for _, n, _, _ in report["shape_mismatch"]} == {"b.0.weight", "b.0.bias"}
    assert "b.0.weight" in report["not_initialised"]
    assert any("not copied b.0.weight" in s for s in lines)


def test_resumable_sampler_skips_done_batches():
    data = list(range(10))
    s = ResumableSampler(data, num_replicas=1, rank=0, seed=3)
    s.set_epoch(2)
    full = list(s)
    s.set_epoch(2, skip=4)
    assert list(s) == full[4:] and len(s) == 6
    s.set_epoch(3)
    assert list(s) != full and sorted(s) == data  # a new order every epoch
    # two processes split the data between them
    r0, r1 = (ResumableSampler(data, 2, r, seed=3) for r in (0, 1))
    r0.set_epoch(0)
    r1.set_epoch(0)
    assert sorted(list(r0) + list(r1)) == data


def test_overrides():
    cfg = apply_overrides(
        preset("tiny"), ["head.num_queries=50", "train.lr=1e-3", "modality=lidar"]
    )
    assert cfg.head.num_queries == 50 and cfg.train.lr == 1e-3 and cfg.modality == "lidar"
    with pytest.raises(ValueError, match="section.field=value"):
        apply_overrides(cfg, ["head.num_queries"])
    with pytest.raises(KeyError, match="nosuch"):
        apply_overrides(cfg, ["head.nosuch=1"])
