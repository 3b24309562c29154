"""Profile: where one training step of the tiny preset spends its time, per modality.

    python tests/benchmarks/bench_train_profile.py [--quick] [--modality fusion] [--steps 8] [--threads 2]

The step of `msf3d_minimal.train` taken apart (same data, augmentation, model, loss, AdamW):
data loading (dataset item + collate), augmentation, the forward of each top-level branch
(camera backbone + FPN, LiDAR branch, decoder head), the set loss with its matching, backward,
clipping and the optimiser. Phase times are medians over the steps after the first (the first
pays for allocation and caches). A torch.profiler table below lists the operators with the most
self time, forward and backward together, to say what to speed up next. Only ratios within one
run mean anything on a loaded machine: the matmul time printed first shows how loaded it was.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).parent))
from _timing import matmul_s  # noqa: E402

from msf3d_minimal.config import preset  # noqa: E402
from msf3d_minimal.data import NuScenesDataset, collate  # noqa: E402
from msf3d_minimal.data.augment import augment_batch  # noqa: E402
from msf3d_minimal.loss import SetCriterion  # noqa: E402
from msf3d_minimal.models import build_detector  # noqa: E402
from msf3d_minimal.train import build_optimizer, build_scheduler  # noqa: E402
from msf3d_minimal.utils import numpy_blas_on_one_thread  # noqa: E402

BRANCHES = ("camera_branch", "lidar_branch", "head")


def _timed_forward(model, times: dict):
    """Forward hooks that add each branch's forward seconds to ``times[name]``."""
    handles = []
    for name in BRANCHES:
        module = getattr(model, name, None)
        if module is None:
            continue

        def pre(_m, _a, name=name):
            times[name] = -time.perf_counter()

        def post(_m, _a, _o, name=name):
            times[name] += time.perf_counter()

        handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    return handles


def profile_modality(modality: str, dataroot: str, steps: int) -> tuple[dict, str]:
    """Median seconds per phase over ``steps`` steps, and the profiler's top-operator table."""
    cfg = preset("tiny", modality=modality)
    torch.manual_seed(0)
    dataset = NuScenesDataset.from_config(cfg, dataroot, "v1.0-synthetic", split="train")
    model = build_detector(cfg)
    model.train()
    criterion = SetCriterion.from_config(cfg.loss, num_classes=cfg.head.num_classes)
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg, total_iters=1000)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    rows: list[dict] = []
    prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
    for step in range(steps):
        t: dict[str, float] = {}
        handles = _timed_forward(model, t)
        if step == steps - 1:
            prof.__enter__()
        tic = time.perf_counter()
        batch = collate([dataset[step % len(dataset)]])
        t["data"] = time.perf_counter() - tic
        tic = time.perf_counter()
        batch = augment_batch(
            batch, cfg.augment, np.random.default_rng([0, 0, step]), cfg.data.pc_range
        )
        t["augment"] = time.perf_counter() - tic
        tic = time.perf_counter()
        outputs = model(batch)
        t["forward"] = time.perf_counter() - tic
        tic = time.perf_counter()
        loss = criterion(outputs, batch)["loss"]
        t["loss + matching"] = time.perf_counter() - tic
        tic = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t["backward"] = time.perf_counter() - tic
        tic = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
        optimizer.step()
        scheduler.step()
        t["clip + AdamW"] = time.perf_counter() - tic
        if step == steps - 1:
            prof.__exit__(None, None, None)
        for h in handles:
            h.remove()
        rows.append(t)
    kept = rows[1:] or rows
    median = {k: statistics.median(r[k] for r in kept) for k in kept[0]}
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12)
    return median, table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="LiDAR only, 2 steps, no operator table")
    ap.add_argument("--modality", choices=("fusion", "camera", "lidar", "all"), default="all")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dataroot", default=str(ROOT / "data_samples"))
    args = ap.parse_args()
    mods = (
        ["lidar"]
        if args.quick
        else (["fusion", "camera", "lidar"] if args.modality == "all" else [args.modality])
    )
    steps = 2 if args.quick else args.steps
    torch.set_num_threads(args.threads)
    print(
        f"threads {args.threads}, {steps} steps per modality, 1024^3 matmul {matmul_s(args.threads):.3f} s"
    )
    order = ["data", "augment", *BRANCHES, "forward", "loss + matching", "backward", "clip + AdamW"]
    with numpy_blas_on_one_thread():  # as `train` runs its steps
        results = {m: profile_modality(m, args.dataroot, steps) for m in mods}
    print("\n| phase (median s/step) | " + " | ".join(mods) + " |")
    print("|---|" + "---|" * len(mods))
    for phase in order:
        cells = []
        for m in mods:
            v = results[m][0].get(phase)
            total = sum(
                results[m][0][k]
                for k in (
                    "data",
                    "augment",
                    "forward",
                    "loss + matching",
                    "backward",
                    "clip + AdamW",
                )
            )
            cells.append("-" if v is None else f"{v:.3f} ({100 * v / total:.0f} %)")
        label = f"  forward: {phase}" if phase in BRANCHES else phase
        print(f"| {label} | " + " | ".join(cells) + " |")
    if not args.quick:
        for m in mods:
            print(f"\n{m}: operators by self CPU time (last step, forward + backward)\n")
            print(results[m][1])


if __name__ == "__main__":
    main()
