"""Training: AdamW with lr groups, warmup + cosine schedule, set loss, DDP, resumable checkpoints.

`python -m msf3d_minimal train --dataroot D --version V --out runs/x [--preset tiny]
[--set head.num_queries=100 ...] [--resume runs/x/latest.pt] [--init-from a.pt b.pt]` trains
one process, or several under ``torchrun --nproc-per-node N -m msf3d_minimal train ...``
(gloo on CPU, nccl on CUDA; batch ``cfg.train.batch_size`` per process, as in the paper's
"batch 1 per GPU on 2 GPUs").

The recipe is the released MSF3DDETR configuration's (mmdetection3d), step by step (the
numbers the tiny checkpoints were trained with: data_samples/checkpoints/README.md):

1. AdamW (lr ``cfg.train.lr``, weight decay ``cfg.train.weight_decay`` on every parameter, as the
   reference's mmdet optimizer config does), with lr multipliers for the image backbone
   (``cfg.camera.lr_mult``) and the LiDAR encoder (``cfg.lidar.lr_mult``).
2. Linear warmup from ``lr * warmup_ratio`` over ``warmup_iters`` (at most
   ``warmup_max_fraction`` of the run, so a short run is not all warmup), then cosine
   annealing to ``lr * min_lr_ratio`` at the last iteration.
3. Loss = `msf3d_minimal.loss.SetCriterion` over every decoder layer (+ set-to-set distillation
   from a teacher checkpoint when ``cfg.loss.distill_weight > 0``).
4. Gradient clipping at L2 norm ``cfg.train.grad_clip``.
5. Checkpoints written atomically (``latest.pt`` every ``--ckpt-every`` steps and at the end of
   every epoch) with the config, the model, the optimiser, the scheduler, the position in the
   data order and every process's RNG state, so ``--resume`` continues bit for bit (the file
   layout and its load / init-from helpers live in `msf3d_minimal.checkpoint`).

Departures from the reference and why:
- mmcv's CosineAnnealing hook anneals once per epoch; here the cosine is per iteration (smooth
  for the short runs a laptop allows). The warmup factor multiplies the cosine lr as mmcv's
  ``warmup="linear"`` does, so at iteration 0 the lr is exactly ``lr * warmup_ratio``.
- "LiDAR encoder" for ``cfg.lidar.lr_mult`` means the LiDAR branch without its FPN neck (voxel
  or pillar encoder, middle encoder, SECOND backbone): the parts a pretrained LiDAR model
  provides, mirroring the image side where the backbone (not the FPN) gets ``cfg.camera.lr_mult``.
- Augmentation (`msf3d_minimal.data.augment`: global rotation / scale / flips with lidar2img
  kept exact, point shuffle, photometric distortion) is applied to the collated batch in this
  loop rather than in the dataset, seeded by the global step, so that resume is exact with any
  number of loader workers; no GridMask. ``train.modality_dropout`` (not in the paper) blanks all
  cameras or all points of a fraction of the batches after it, and the lost sensor's branch
  keeps its BatchNorm statistics in that step (`msf3d_minimal.robustness`).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

# (these names stay importable from msf3d_minimal.train, where they lived before)
from msf3d_minimal.checkpoint import (
    init_from_checkpoints,
    load_checkpoint,
    model_from_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
    unwrap,
)
from msf3d_minimal.cli import add_dataset_options, add_runtime_options, apply_overrides
from msf3d_minimal.config import PRESETS, Config, preset
from msf3d_minimal.constants import MODALITY_BRANCHES
from msf3d_minimal.data.augment import augment_batch
from msf3d_minimal.distributed import (  # (also importable from here, where they lived before)
    Context,
    ResumableSampler,
    gather,
    mean_over_processes,
    setup_process,
    to_device,
)
from msf3d_minimal.errors import InputValueError, add_debug_option, command_main
from msf3d_minimal.robustness import (
    check_modality_dropout,
    frozen_batchnorm,
    modality_dropout_for_step,
)
from msf3d_minimal.utils import (
    atomic_write_text,
    check_writable_dir,
    numpy_blas_on_one_thread,
    progress,
    seed_everything,
)

# ---------------------------------------------------------------------------------------
# 1. Optimiser with lr groups
# ---------------------------------------------------------------------------------------


def _lr_mult_prefixes(model: torch.nn.Module, cfg: Config) -> list[tuple[str, str, float]]:
    """(group name, parameter-name prefix, lr multiplier) of the detector's image backbone
    (``camera_branch.backbone``) and LiDAR encoder (every child of ``lidar_branch`` but its
    ``neck``); a model without these branches has none."""
    found = []
    if getattr(model, "camera_branch", None) is not None:
        found.append(("camera_backbone", "camera_branch.backbone.", float(cfg.camera.lr_mult)))
    lidar = getattr(model, "lidar_branch", None)
    if lidar is not None:
        found += [
            ("lidar_encoder", f"lidar_branch.{name}.", float(cfg.lidar.lr_mult))
            for name, _ in lidar.named_children()
            if name != "neck"
        ]
    return found


def param_groups(model: torch.nn.Module, cfg: Config) -> list[dict]:
    """AdamW parameter groups: ``camera_backbone`` (lr x cfg.camera.lr_mult), ``lidar_encoder``
    (lr x cfg.lidar.lr_mult) and ``other`` (lr), each dict with keys ``name``, ``params``,
    ``lr``, ``lr_mult``, ``weight_decay``. Frozen parameters (requires_grad False) are left out;
    empty groups are dropped."""
    prefixes = _lr_mult_prefixes(model, cfg)
    groups: dict[str, dict] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        group, mult = "other", 1.0
        for gname, prefix, gmult in prefixes:
            if name.startswith(prefix):
                group, mult = gname, gmult
                break
        g = groups.setdefault(
            group,
            {
                "name": group,
                "params": [],
                "lr": cfg.train.lr * mult,
                "lr_mult": mult,
                "weight_decay": cfg.train.weight_decay,
            },
        )
        g["params"].append(p)
    return list(groups.values())


def build_optimizer(model: torch.nn.Module, cfg: Config) -> torch.optim.AdamW:
    return torch.optim.AdamW(param_groups(model, cfg), lr=cfg.train.lr)


# ---------------------------------------------------------------------------------------
# 2. Schedule: linear warmup, then cosine annealing
# ---------------------------------------------------------------------------------------


class WarmupCosine:
    """lr factor at iteration ``it`` (0-based), multiplied onto each group's base lr.

    cosine(it) = m + (1 - m) * (1 + cos(pi * it / total)) / 2, m = min_lr_ratio, so 1 at it = 0
    and m at it = total; during warmup it is scaled by 1 - (1 - it / warmup) * (1 - warmup_ratio),
    i.e. it starts at warmup_ratio (mmcv's linear warmup). A plain object (not a lambda) so that
    its numbers travel in the scheduler's state dict."""

    def __init__(
        self, total_iters: int, warmup_iters: int, warmup_ratio: float, min_lr_ratio: float
    ):
        if total_iters < 1:
            raise ValueError(f"total_iters must be >= 1, got {total_iters}")
        self.total_iters = int(total_iters)
        self.warmup_iters = int(warmup_iters)
        self.warmup_ratio = float(warmup_ratio)
        self.min_lr_ratio = float(min_lr_ratio)

    def __call__(self, it: int) -> float:
        t = min(it, self.total_iters) / self.total_iters
        m = self.min_lr_ratio
        factor = m + (1.0 - m) * 0.5 * (1.0 + math.cos(math.pi * t))
        if it < self.warmup_iters:
            factor *= 1.0 - (1.0 - it / self.warmup_iters) * (1.0 - self.warmup_ratio)
        return factor


def build_scheduler(optimizer, cfg: Config, total_iters: int) -> torch.optim.lr_scheduler.LambdaLR:
    t = cfg.train
    warmup = min(t.warmup_iters, int(t.warmup_max_fraction * total_iters))
    fn = WarmupCosine(total_iters, warmup, t.warmup_ratio, t.min_lr_ratio)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, fn)


# ---------------------------------------------------------------------------------------
# 3-4. One step: forward, set loss (+ distillation), backward, clip, AdamW, schedule
# ---------------------------------------------------------------------------------------


def train_step(
    model, criterion, batch, optimizer, scheduler, grad_clip: float, teacher=None, distiller=None,
    frozen_norm=None,
) -> dict:  # fmt: skip
    """One optimisation step; returns the loss terms (floats), ``grad_norm`` and ``lr``.

    ``criterion``: `SetCriterion` (GT loss); with a ``teacher`` model, ``distiller`` (a
    `DistillationLoss`) gives GT + weighted distillation terms in one dict instead.
    ``frozen_norm``: a submodule whose BatchNorms run in eval mode in this step (the branch of
    a sensor the batch lost to modality dropout)."""
    model.train()
    frozen_batchnorm(frozen_norm)
    outputs = model(batch)  # cls_logits, box_code: (L, B, Q, 10)
    if teacher is not None:
        with torch.no_grad():
            teacher_outputs = teacher(batch)
        losses = distiller(outputs, teacher_outputs, batch)
    else:
        losses = criterion(outputs, batch)  # the collated batch holds gt_boxes / gt_labels lists
    loss = losses["loss"]
    if not torch.isfinite(loss):
        tokens = batch.get("sample_token")
        raise FloatingPointError(f"non-finite loss {loss.item()} on samples {tokens}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for g in optimizer.param_groups for p in g["params"]]
    if grad_clip and grad_clip > 0:
        grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    else:
        grad_norm = torch.linalg.vector_norm(
            torch.stack([p.grad.norm() for p in params if p.grad is not None])
        )
    lr = optimizer.param_groups[0]["lr"] / optimizer.param_groups[0].get("lr_mult", 1.0)
    optimizer.step()
    scheduler.step()
    out = {k: float(v.detach()) for k, v in losses.items()}
    out.update(loss=float(loss.detach()), grad_norm=float(grad_norm), lr=lr)
    return out


def _fmt(step_log: dict) -> str:
    keep = ["loss", "loss_cls", "loss_bbox", "grad_norm"]
    parts = [f"{k} {step_log[k]:.4g}" for k in keep if k in step_log]
    if "distill.loss" in step_log:
        parts.append(f"distill {step_log['distill.loss']:.4g}")
    return "  ".join(parts + [f"lr {step_log['lr']:.3g}"])


# ---------------------------------------------------------------------------------------
# 5. The loop
# ---------------------------------------------------------------------------------------


@dataclass
class TrainingRun:
    """Everything one training process holds: what `build_run` makes, `restore_run` fills in
    from a ``latest.pt``, and `run_epoch` advances. ``position()`` is where the run stands."""

    cfg: Config
    ctx: Context  # rank, world size, device
    out_dir: Path
    dataset: torch.utils.data.Dataset
    sampler: ResumableSampler
    loader: DataLoader
    model: torch.nn.Module  # DDP-wrapped with several processes
    criterion: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    teacher: torch.nn.Module | None = None
    distiller: torch.nn.Module | None = None
    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    history: dict = field(default_factory=lambda: {"steps": [], "val": []})
    step_rng: object = None  # RNG state after the last completed step (single process)

    def __post_init__(self):
        # fixed here: a resumed epoch's sampler skips the steps done, and the loader shrinks
        self.iters_per_epoch = len(self.loader)

    def position(self) -> dict:
        return dict(
            epoch=self.epoch,
            step_in_epoch=self.step_in_epoch,
            global_step=self.global_step,
            world_size=self.ctx.world_size,
            iters_per_epoch=self.iters_per_epoch,
        )

    def checkpoint(self, name: str = "latest.pt") -> None:
        """Write the resumable checkpoint (collective: every process calls it)."""
        rng = gather(rng_state(), self.ctx)
        if self.ctx.main:
            save_checkpoint(
                self.out_dir / name, self.model, self.cfg, self.optimizer, self.scheduler,
                self.position(), rng, self.history,
            )  # fmt: skip


def train(
    cfg: Config,
    dataroot,
    version: str,
    out_dir,
    *,
    device: str = "auto",
    resume=None,
    init_from=(),
    teacher=None,
    split: str = "train",
    val_split: str | None = None,
    max_steps: int | None = None,
    max_samples: int | None = None,
    ckpt_every: int = 0,
    log_every: int = 10,
    log=print,
    quiet: bool = True,
) -> dict:
    """Train ``cfg`` on ``split`` of the dataset at ``dataroot``; returns ``history`` (per-step
    logs of rank 0, and per-epoch ``val`` metrics when ``val_split`` is given).

    ``resume``: a ``latest.pt`` to continue (its config replaces ``cfg``). ``max_steps``: stop
    after that many steps in total (a checkpoint is written), as if interrupted. ``teacher``:
    a checkpoint whose predictions distil into the student (``cfg.loss.distill_weight``).
    ``quiet=False`` shows a progress bar per epoch (loss and lr) when stderr is a terminal.

    Before the first step `preflight` resolves ``split`` and ``val_split``, checks that
    ``out_dir`` is writable, that the ``init_from`` / ``teacher`` checkpoints load and that every
    sensor file of the splits exists (InputError subclasses naming the culprit). An exception
    during the loop first writes ``latest.pt`` (single process), so that ``resume`` continues
    from the last completed step; Ctrl-C and kills keep the last periodic checkpoint."""
    ctx = setup_process(device)
    say = log if ctx.main else (lambda *a, **k: None)
    ckpt = load_checkpoint(resume) if resume else None
    if ckpt is not None:
        if "progress" not in ckpt or "optimizer" not in ckpt:
            raise InputValueError(
                f"{resume} holds weights only (no optimiser state or progress): "
                "resume from a latest.pt, or start from it with --init-from"
            )
        cfg = Config.from_dict(ckpt["config"])
    data = dict(dataroot=dataroot, version=version, split=split, val_split=val_split)
    with numpy_blas_on_one_thread():  # (the same numbers, faster: see its docstring)
        run = build_run(
            cfg, ctx, out_dir, data, max_samples, init_from if ckpt is None else (), teacher, say
        )
        if ckpt is not None:
            restore_run(run, ckpt, resume, say)
        n_params = sum(p.numel() for p in run.model.parameters())
        say(
            f"train {cfg.name}/{cfg.modality}: {len(run.dataset)} samples, {ctx.world_size} "
            f"process(es) on {ctx.device}, {run.iters_per_epoch} it/epoch x {cfg.train.epochs} "
            f"epochs, {n_params / 1e6:.2f} M parameters"
        )
        if run_epochs(run, data, max_steps, ckpt_every, log_every, quiet, say):
            finish(run, say)
    return run.history


def run_epochs(run: TrainingRun, data: dict, max_steps, ckpt_every, log_every, quiet, say) -> bool:
    """The loop over epochs, each followed by validation (rank 0, when ``data["val_split"]``
    is set) and a checkpoint. Returns False when ``max_steps`` stopped it before the end. An
    exception first writes ``latest.pt`` (single process) if any step completed."""
    start_step = run.global_step
    try:
        while run.epoch < run.cfg.train.epochs:
            if not run_epoch(run, max_steps, ckpt_every, log_every, quiet, say):
                say(
                    f"stopped after {run.global_step} steps (--max-steps); resume with "
                    f"--resume {run.out_dir / 'latest.pt'}"
                )
                return False
            run.epoch, run.step_in_epoch = run.epoch + 1, 0
            if data["val_split"] is not None and run.ctx.main:
                validate(run, data["dataroot"], data["version"], data["val_split"], say)
            run.checkpoint()
    except Exception:
        # a failed step, a corrupt file, a full disk at the val: keep the completed steps
        if run.ctx.world_size == 1 and run.global_step > start_step and run.step_rng is not None:
            _save_after_failure(run, say)
        raise
    return True


def build_run(cfg, ctx, out_dir, data: dict, max_samples, init_from, teacher, say) -> TrainingRun:
    """The dataset (first ``max_samples`` of ``data["split"]``), its resumable sampler and
    loader, the model (copied from ``init_from``; DDP-wrapped with several processes), the set
    criterion, an optional distillation teacher, AdamW and the schedule. ``data``: dataroot,
    version, split, val_split. Runs `preflight` before building anything costly."""
    from msf3d_minimal.data import NuScenesDataset, collate
    from msf3d_minimal.loss import DistillationLoss, SetCriterion
    from msf3d_minimal.models import build_detector

    check_modality_dropout(cfg)
    seed_everything(cfg.train.seed + ctx.rank)
    dataroot, version, split = data["dataroot"], data["version"], data["split"]
    # a LiDAR-only model (without a teacher, which may see cameras) skips decoding the JPEGs
    load_images = MODALITY_BRANCHES[cfg.modality][0] or teacher is not None
    dataset = NuScenesDataset.from_config(cfg, dataroot, version, split, load_images=load_images)
    if len(dataset) == 0:
        raise InputValueError(f"split {split!r} of {dataroot} ({version}) has no samples")
    used = range(len(dataset) if max_samples is None else min(max_samples, len(dataset)))
    preflight(
        cfg, dataset, dataroot, version, out_dir, data["val_split"], init_from, teacher, used, ctx
    )
    if max_samples is not None:  # the first N samples of the split (quick runs, tests)
        dataset = torch.utils.data.Subset(dataset, used)
    sampler = ResumableSampler(dataset, ctx.world_size, ctx.rank, seed=cfg.train.seed)
    # Own generator: starting a DataLoader iterator draws a seed, and from the global RNG that
    # draw would shift dropout's random numbers after a resume.
    loader = DataLoader(
        dataset,
        batch_size=cfg.train.batch_size,
        sampler=sampler,
        collate_fn=collate,
        num_workers=cfg.train.num_workers,
        generator=torch.Generator().manual_seed(cfg.train.seed + ctx.rank),
    )
    try:
        model = build_detector(cfg).to(ctx.device)
    except (ValueError, TypeError, KeyError) as e:  # a --set combination no model can have
        raise InputValueError(f"config {cfg.name}/{cfg.modality} builds no model: {e}") from e
    if init_from:
        init_from_checkpoints(model, init_from, log=say)
    criterion = SetCriterion.from_config(cfg.loss, num_classes=cfg.head.num_classes)
    teacher_model = distiller = None
    if teacher is not None:
        if cfg.loss.distill_weight <= 0:
            raise InputValueError("--teacher needs --set loss.distill_weight=W with W > 0")
        teacher_model, _ = model_from_checkpoint(teacher, map_location=ctx.device)
        teacher_model.requires_grad_(False)
        distiller = DistillationLoss.from_config(cfg.loss, criterion)
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg, len(loader) * cfg.train.epochs)
    if ctx.world_size > 1:
        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
    return TrainingRun(
        cfg, ctx, Path(out_dir), dataset, sampler, loader, model, criterion, optimizer,
        scheduler, teacher_model, distiller,
    )  # fmt: skip


def restore_run(run: TrainingRun, ckpt: dict, resume, say) -> None:
    """Load weights, optimiser, schedule, position, history and RNG state from a ``latest.pt``
    (refused when it was written by another number of processes or for other data)."""
    unwrap(run.model).load_state_dict(ckpt["model"])
    run.optimizer.load_state_dict(ckpt["optimizer"])
    run.scheduler.load_state_dict(ckpt["scheduler"])
    p = ckpt["progress"]
    if p["world_size"] != run.ctx.world_size:
        raise InputValueError(
            f"{resume} was written by {p['world_size']} processes; resume it "
            f"with as many (now {run.ctx.world_size}) to keep the data order"
        )
    if p.get("iters_per_epoch", run.iters_per_epoch) != run.iters_per_epoch:
        raise InputValueError(
            f"{resume} had {p['iters_per_epoch']} iterations per epoch, this "
            f"dataset gives {run.iters_per_epoch}: resume on the same data"
        )
    run.epoch, run.step_in_epoch, run.global_step = (
        p["epoch"], p["step_in_epoch"], p["global_step"],
    )  # fmt: skip
    run.history = ckpt.get("history", run.history)
    set_rng_state(ckpt["rng"][run.ctx.rank])
    say(f"resumed {resume}: epoch {run.epoch} step {run.step_in_epoch}/{run.iters_per_epoch}")


def run_epoch(run: TrainingRun, max_steps, ckpt_every: int, log_every: int, quiet, say) -> bool:
    """The rest of epoch ``run.epoch`` from ``run.step_in_epoch``: augment, step, log the mean
    of every ``log_every`` steps into ``run.history``, checkpoint every ``ckpt_every`` steps.
    Returns False when ``max_steps`` stopped it (after writing ``latest.pt``)."""
    cfg, ctx = run.cfg, run.ctx
    run.sampler.set_epoch(run.epoch, skip=run.step_in_epoch * cfg.train.batch_size)
    bar = progress(
        total=run.iters_per_epoch,
        initial=run.step_in_epoch,
        desc=f"epoch {run.epoch + 1}/{cfg.train.epochs}",
        quiet=quiet or not ctx.main,
    )
    t_last, window = time.perf_counter(), []  # s/it counts training steps only
    with bar:
        for batch in run.loader:
            if cfg.augment.enabled:  # seeded by the step: a resumed run augments identically
                rng = np.random.default_rng([cfg.train.seed, ctx.rank, run.global_step])
                batch = augment_batch(batch, cfg.augment, rng, cfg.data.pc_range)
            lost = None  # the sensor modality dropout took from this batch
            if cfg.train.modality_dropout > 0:  # seeded by the step too (own stream)
                batch, lost = modality_dropout_for_step(batch, cfg, ctx.rank, run.global_step)
            batch = to_device(batch, ctx.device)
            step = train_step(
                run.model, run.criterion, batch, run.optimizer, run.scheduler,
                cfg.train.grad_clip, run.teacher, run.distiller,
                getattr(unwrap(run.model), f"{lost}_branch") if lost else None,
            )  # fmt: skip
            run.step_in_epoch += 1
            run.global_step += 1
            if ctx.world_size == 1:  # cheap (a few KB); what a save after a failure needs
                run.step_rng = rng_state()
            window.append(step)
            bar.update()
            bar.set_postfix(loss=f"{step['loss']:.3g}", lr=f"{step['lr']:.2g}", refresh=False)
            last = run.step_in_epoch == run.iters_per_epoch
            if run.global_step % log_every == 0 or last or run.global_step == 1:
                t_last = _log_window(run, window, t_last, say)
                window = []
            if ckpt_every and run.global_step % ckpt_every == 0:
                run.checkpoint()
            if max_steps is not None and run.global_step >= max_steps:
                run.checkpoint()
                return False
    return True


def _log_window(run: TrainingRun, window: list[dict], t_last: float, say) -> float:
    """Append the mean of the steps since the last line (lr: the latest; over all processes)
    to the history and print it; returns the time it was taken."""
    mean = {k: sum(w[k] for w in window) / len(window) for k in window[-1]}
    mean = mean_over_processes(dict(mean, lr=window[-1]["lr"]), run.ctx)
    now = time.perf_counter()
    sec_per_it = (now - t_last) / len(window)
    mean.update(step=run.global_step, epoch=run.epoch, sec_per_it=sec_per_it)
    run.history["steps"].append(mean)
    say(
        f"epoch {run.epoch + 1}/{run.cfg.train.epochs} it {run.step_in_epoch}/"
        f"{run.iters_per_epoch}  {_fmt(mean)}  {sec_per_it:.2f} s/it"
    )
    return now


def validate(run: TrainingRun, dataroot, version: str, val_split: str, say) -> None:
    """Score the model on ``val_split`` after epoch ``run.epoch`` into ``run.history["val"]``."""
    metrics = evaluate_split(
        unwrap(run.model), run.cfg, dataroot, version, val_split,
        run.out_dir / f"val_epoch{run.epoch}",
    )  # fmt: skip
    tp = {k: float(v) for k, v in metrics["tp_errors"].items()}
    run.history["val"].append(
        {"epoch": run.epoch, "nd_score": float(metrics["nd_score"]),
         "mean_ap": float(metrics["mean_ap"]), **tp}
    )  # fmt: skip
    say(
        f"epoch {run.epoch} val ({val_split}): NDS {metrics['nd_score']:.4f} "
        f"mAP {metrics['mean_ap']:.4f}"
    )


def finish(run: TrainingRun, say) -> None:
    """After the last epoch: check that DDP replicas agree, write ``final.pt`` (config +
    weights) and ``history.json``."""
    if run.ctx.world_size > 1:  # DDP keeps the replicas' parameters equal; check it, it is cheap
        # (BatchNorm running stats are not compared: DDP broadcasts rank 0's buffers at each
        # forward, so after the last step each process holds its own; rank 0's are saved.)
        params = unwrap(run.model).parameters()
        checksum = float(sum(p.detach().double().sum() for p in params))
        run.history["replica_checksums"] = gather(checksum, run.ctx)
    if run.ctx.main:
        save_checkpoint(run.out_dir / "final.pt", run.model, run.cfg)  # slim: config + weights
        atomic_write_text(run.out_dir / "history.json", json.dumps(run.history, indent=1))
        say(
            f"done: {run.out_dir / 'final.pt'} (weights + config), "
            f"{run.out_dir / 'latest.pt'} (resumable)"
        )


def _save_after_failure(run: TrainingRun, say) -> None:
    """Write ``latest.pt`` (atomically) at the last completed step after the loop failed, so
    that ``--resume`` continues from there; a failure of this save is reported, not raised
    (the loop's own exception is the one to see)."""
    path = run.out_dir / "latest.pt"
    try:
        save_checkpoint(
            path, run.model, run.cfg, run.optimizer, run.scheduler, run.position(),
            [run.step_rng], run.history,
        )  # fmt: skip
    except Exception as err:
        say(f"training failed, and writing {path} failed too: {err}")
        return
    say(
        f"training failed after step {run.global_step}; wrote {path}: fix the cause "
        f"and continue with --resume {path}"
    )


def preflight(cfg, dataset, dataroot, version, out_dir, val_split, init_from, teacher, used, ctx):
    """Checks before the first training step, each a one-line InputError naming the culprit:
    the validation split resolves (the training split already did), ``out_dir`` is writable
    (a small file is written there), the checkpoints to read load, and every sensor file of
    the samples ``used`` and of the validation split exists."""
    from msf3d_minimal.data import NuScenesDataset

    val = None
    if val_split is not None:
        val = NuScenesDataset.from_config(
            cfg, dataroot, version, split=val_split, tables=dataset.tables
        )
    if ctx.main:
        check_writable_dir(out_dir)
    for path in [*init_from, *([teacher] if teacher is not None else [])]:
        load_checkpoint(path)
    dataset.check_sensor_files(used)
    if val is not None:
        val.check_sensor_files()


def evaluate_split(model, cfg: Config, dataroot, version: str, split: str, out_dir) -> dict:
    """Predict every sample of ``split`` and score it with the nuScenes metric; returns the
    metrics summary dict (also written under ``out_dir``)."""
    from msf3d_minimal.predict import evaluate_model

    return evaluate_model(model, cfg, dataroot, version, split, out_dir, log=lambda *a: None)


# ---------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="msf3d train",
        description="Train an MSF3DDETR model (single process, or several under torchrun).",
    )
    add_dataset_options(p, split="train", split_role="training split")
    p.add_argument("--val-split", default=None, help="evaluate on this split after every epoch")
    p.add_argument("--out", required=True, help="run folder: latest.pt, final.pt, history.json")
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="config preset")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. --set head.num_queries=100 (repeatable)",
    )
    p.add_argument("--resume", default=None, help="continue from a latest.pt (uses its config)")
    p.add_argument(
        "--init-from",
        nargs="+",
        default=[],
        metavar="CKPT",
        help="copy matching tensors from these checkpoints (e.g. camera + lidar)",
    )
    p.add_argument("--teacher", default=None, help="teacher checkpoint for distillation")
    p.add_argument("--max-steps", type=int, default=None, help="stop after N steps in total")
    p.add_argument("--max-samples", type=int, default=None, help="use the first N samples only")
    p.add_argument("--ckpt-every", type=int, default=0, help="also checkpoint every N steps")
    p.add_argument("--log-every", type=int, default=10, help="print every N steps")
    add_runtime_options(p, devices=("auto", "cpu", "cuda"), default_device="auto")
    add_debug_option(p)
    return p


def _main(args) -> int:
    if args.resume and (args.overrides or args.preset != "tiny" or args.init_from):
        raise InputValueError(
            "--resume takes the config from the checkpoint: drop --preset/--set/--init-from"
        )
    cfg = apply_overrides(preset(args.preset), args.overrides)
    try:
        train(
            cfg,
            args.dataroot,
            args.version,
            args.out,
            device=args.device,
            resume=args.resume,
            init_from=args.init_from,
            teacher=args.teacher,
            split=args.split,
            val_split=args.val_split,
            max_steps=args.max_steps,
            max_samples=args.max_samples,
            ckpt_every=args.ckpt_every,
            log_every=args.log_every,
            quiet=args.quiet,
        )
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


main = command_main("msf3d train", build_parser, _main)
