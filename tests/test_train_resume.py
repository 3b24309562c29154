"""Training on data_samples: an interrupted run resumes bit for bit; init-from; device rules."""

from __future__ import annotations

import contextlib

import pytest
import torch
from train_helpers import DATAROOT, small_config, table_version, train_on_samples

from msf3d_minimal.checkpoint import init_from_checkpoints, load_checkpoint, save_checkpoint
from msf3d_minimal.models import build_detector
from msf3d_minimal.train import setup_process

pytestmark = pytest.mark.usefixtures("one_thread")


def _weights_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_is_bit_identical(tmp_path):
    cfg = small_config(data__num_sweeps=0)
    full = tmp_path / "full"
    train_on_samples(cfg, full, max_samples=2, log_every=1)
    part = tmp_path / "part"
    train_on_samples(cfg, part, max_samples=2, max_steps=3)  # "interrupted"
    assert load_checkpoint(part / "latest.pt")["progress"]["step_in_epoch"] == 1  # mid-epoch
    assert not (part / "final.pt").exists()
    train_on_samples(cfg, part, max_samples=2, resume=part / "latest.pt")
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
        train_on_samples(
            cfg,
            crash,
            max_samples=2,
            ckpt_every=1,
            log_every=1,
            log=crash_at_step_3,
        )
    assert load_checkpoint(crash / "latest.pt")["progress"]["global_step"] == 2
    train_on_samples(cfg, crash, max_samples=2, resume=crash / "latest.pt")
    assert _weights_equal(a, load_checkpoint(crash / "final.pt")["model"])
    with pytest.raises(ValueError, match="weights only"):  # final.pt is slim: not resumable
        train_on_samples(cfg, tmp_path / "x", resume=full / "final.pt")


def _single_sensor_checkpoints(tmp_path, seed: int):
    """(camera model, LiDAR model) saved as tmp_path/cam.pt and tmp_path/lid.pt."""
    torch.manual_seed(seed)
    models = []
    for modality, name in (("camera", "cam.pt"), ("lidar", "lid.pt")):
        models.append(build_detector(small_config(modality=modality)))
        save_checkpoint(tmp_path / name, models[-1], small_config(modality=modality))
    return models


def test_init_from_single_sensor_checkpoints(tmp_path):
    cam, lid = _single_sensor_checkpoints(tmp_path, seed=1)
    fusion = build_detector(small_config())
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
    assert any("copied" in s for s in lines)
    # the 2C -> C output projections: the camera's C -> C fills the image block, BEV block zero
    c = small_config().head.embed_dims
    w = sd["head.layers.0.cross_attn.output_proj.weight"]
    assert torch.equal(w[:, :c], cam.state_dict()["head.layers.0.cross_attn.output_proj.weight"])
    assert not w[:, c:].any()


def test_fusion_from_lidar_first_starts_as_the_lidar_model(tmp_path):
    _, lid = _single_sensor_checkpoints(tmp_path, seed=2)
    fusion = build_detector(small_config())
    report = init_from_checkpoints(fusion, [tmp_path / "lid.pt", tmp_path / "cam.pt"], print)
    assert not report["not_initialised"] and not report["shape_mismatch"]
    from msf3d_minimal.data import NuScenesDataset, collate

    cfg = small_config()
    batch = collate([NuScenesDataset.from_config(cfg, DATAROOT, table_version(), split="val")[0]])
    with torch.no_grad():
        a, b = fusion.eval()(batch), lid.eval()(batch)
    torch.testing.assert_close(a["cls_logits"], b["cls_logits"])
    torch.testing.assert_close(a["box_code"], b["box_code"])


def test_refuses_cuda_without_cuda():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(RuntimeError, match="--device cuda"):
        setup_process("cuda")


def test_lidar_run_skips_the_images_and_trains_as_with_them(tmp_path, monkeypatch):
    from msf3d_minimal import train as train_module
    from msf3d_minimal.data import NuScenesDataset

    flags = []
    init = NuScenesDataset.__init__

    def spy(self, *args, **kwargs):
        flags.append(kwargs.get("load_images", True))
        init(self, *args, **kwargs)

    monkeypatch.setattr(NuScenesDataset, "__init__", spy)
    # batch 2: the second sample's augmentation draws after the first one's photometric jitter
    cfg = small_config(modality="lidar", data__num_sweeps=0, train__batch_size=2)
    train_on_samples(cfg, tmp_path / "blind", max_samples=4)
    assert flags[0] is False  # the training set decodes no JPEG
    flags.clear()
    branches = {**train_module.MODALITY_BRANCHES, "lidar": (True, True)}  # train's copy only
    monkeypatch.setattr(train_module, "MODALITY_BRANCHES", branches)  # -> it loads them
    train_on_samples(cfg, tmp_path / "seeing", max_samples=4)
    assert flags[0] is True
    a = load_checkpoint(tmp_path / "blind" / "final.pt")["model"]
    b = load_checkpoint(tmp_path / "seeing" / "final.pt")["model"]
    assert _weights_equal(a, b)


def test_numpy_on_one_blas_thread_trains_the_same_weights(tmp_path, monkeypatch):
    from threadpoolctl import ThreadpoolController

    import msf3d_minimal.train as train_module

    cfg = small_config(modality="lidar")
    train_on_samples(cfg, tmp_path / "one", max_samples=2, max_steps=2)
    monkeypatch.setattr(train_module, "numpy_blas_on_one_thread", contextlib.nullcontext)
    with ThreadpoolController().select(internal_api="openblas").limit(limits=2):
        train_on_samples(cfg, tmp_path / "two", max_samples=2, max_steps=2)
    one, two = (load_checkpoint(tmp_path / d / "latest.pt")["model"] for d in ("one", "two"))
    assert _weights_equal(one, two)


def test_numpy_blas_on_one_thread_sets_and_restores_the_thread_count():
    from threadpoolctl import ThreadpoolController

    from msf3d_minimal.utils import numpy_blas_on_one_thread

    def openblas_threads():
        return [lib["num_threads"] for lib in ThreadpoolController().select(internal_api="openblas").info()]  # fmt: skip

    with ThreadpoolController().select(internal_api="openblas").limit(limits=2):
        assert set(openblas_threads()) == {2}  # numpy's (and scipy's) OpenBLAS are loaded
        with numpy_blas_on_one_thread():
            assert set(openblas_threads()) == {1}
        assert set(openblas_threads()) == {2}
