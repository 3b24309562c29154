"""Benchmark of the Hungarian matching: paper-sized problem, and its share of a training step.

1. One sample, 6 decoder layers, 900 queries x 100 GT (the paper's voxel setting with a busy
   scene): time of the batched cost (all 6 layers in one torch call), of the 6 scipy
   assignments, of `SetCriterion.match` (both), against the reference "6 separate per-layer
   matcher calls" measured in the same run; plus the full criterion forward + backward.
2. Share of the matching in one training step of the tiny model
   (`build_detector(preset("tiny"))`, 300 queries, batch 1: sample 0 of data_samples/, or
   random tensors of the same shapes with 40 GT when it is missing): forward, loss, backward,
   AdamW step. While the camera or LiDAR branch of the package is missing, the real
   `MSF3DDETR` (its real head and decoder) runs with small stand-in branches producing
   features of the tiny shapes (a strided conv over the images, a conv over a BEV occupancy
   grid); the table says which was used. The stand-in backbones are cheaper than the real
   ones, so the share measured with them is an upper bound.

One torch thread by default (``--threads``): on a shared 2-core machine, two OpenMP threads
per process oversubscribe the cores and small ops get 10-100x slower, which would distort the
ratios. Part 1 uses random tensors of the right shapes (timings hardly depend on content; the scipy
solver a little). Timings on a shared CPU are noisy: compare the ratios of one run.

    python tests/benchmarks/bench_matcher.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from msf3d_minimal.config import preset
from msf3d_minimal.loss import HungarianMatcher, SetCriterion
from msf3d_minimal.utils import seed_everything


def timeit(fn, repeat: int, warmup: bool = True) -> float:
    """Median wall time of ``fn()`` in milliseconds (after one warm-up call)."""
    if warmup:
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return sorted(times)[len(times) // 2]


def random_set(num_layers, b, q, m, c=10):
    outputs = {
        "cls_logits": torch.randn(num_layers, b, q, c).requires_grad_(),
        "box_code": (torch.randn(num_layers, b, q, 10) * 10).requires_grad_(),
    }
    targets = [
        {"gt_labels": torch.randint(0, c, (m,)), "gt_code": torch.randn(m, 10) * 10}
        for _ in range(b)
    ]
    return outputs, targets


# -- part 1: the matching itself ---------------------------------------------------------------


def bench_matching(repeat: int) -> list[tuple[str, float]]:
    num_layers, q, m = 6, 900, 100
    crit = SetCriterion()
    matcher: HungarianMatcher = crit.matcher
    outputs, targets = random_set(num_layers, 1, q, m)
    cls_logits, box_code = outputs["cls_logits"].detach(), outputs["box_code"].detach()
    labels, codes = crit.gt_codes(targets, 1, torch.device("cpu"))

    def per_layer_calls():
        for layer in range(num_layers):
            matcher(cls_logits[layer, :1], box_code[layer, :1], labels[:1], codes[:1])

    pad_labels = labels[0][None].repeat(num_layers, 1)  # (6, M), as the matcher pads them
    pad_codes = codes[0][None].repeat(num_layers, 1, 1)  # (6, M, 10)

    def batched_cost():
        matcher.cost(cls_logits[:, 0], box_code[:, 0], pad_labels, pad_codes)

    def per_layer_costs():
        for layer in range(num_layers):
            matcher.cost(cls_logits[layer, :1], box_code[layer, :1], pad_labels[:1], pad_codes[:1])

    costs = [
        c.double().numpy()
        for c in matcher.cost(cls_logits[:, 0], box_code[:, 0], pad_labels, pad_codes)
    ]

    def assignments_only():
        for c in costs:
            matcher._assign(c, torch.device("cpu"), 0)

    def criterion_fwd_bwd():
        crit(outputs, targets)["loss"].backward()

    ref = timeit(per_layer_calls, repeat)
    return [
        ("6 per-layer matcher calls (reference)", ref),
        ("6 per-layer cost matrices", timeit(per_layer_costs, repeat)),
        ("batched cost, 6 layers in one call", timeit(batched_cost, repeat)),
        ("6 scipy assignments", timeit(assignments_only, repeat)),
        (
            "SetCriterion.match (batched cost + 6 assignments)",
            timeit(lambda: crit.match(cls_logits, box_code, labels * 1, codes * 1), repeat),
        ),
        ("SetCriterion forward + backward", timeit(criterion_fwd_bwd, repeat)),
    ]


# -- part 2: share of a tiny training step -----------------------------------------------------


class StandInCamera(nn.Module):
    """Images [B, 6, 3, H, W] -> 4 levels [B, 6, C, H/4 .. H/32, ...] (strides 4, 8, 16, 32)."""

    def __init__(self, c: int):
        super().__init__()
        self.stem = nn.Conv2d(3, c, kernel_size=4, stride=4)

    def forward(self, images):
        b, n, _, h, w = images.shape
        hp, wp = -(-h // 32) * 32, -(-w // 32) * 32
        x = nn.functional.pad(images.float() / 255.0, (0, wp - w, 0, hp - h))
        x = self.stem(x.flatten(0, 1))  # (B*6, C, H/4, W/4)
        feats = [x]
        for _ in range(3):
            feats.append(nn.functional.avg_pool2d(feats[-1], 2))
        return [f.unflatten(0, (b, n)) for f in feats], (hp, wp)


class StandInLidar(nn.Module):
    """Points -> BEV occupancy 128 x 128 -> conv -> 4 levels (128, 64, 32, 16)."""

    def __init__(self, c: int, pc_range, grid: int = 128):
        super().__init__()
        self.grid, self.pc_range = grid, pc_range
        self.conv = nn.Conv2d(1, c, kernel_size=3, padding=1)

    def forward(self, points):
        x0, y0, _, x1, y1, _ = self.pc_range
        maps = []
        for p in points:
            ix = ((p[:, 0] - x0) / (x1 - x0) * self.grid).long().clamp(0, self.grid - 1)
            iy = ((p[:, 1] - y0) / (y1 - y0) * self.grid).long().clamp(0, self.grid - 1)
            occ = torch.zeros(self.grid * self.grid)
            occ.index_put_((iy * self.grid + ix,), torch.ones(len(p)), accumulate=True)
            maps.append(occ.view(1, self.grid, self.grid))
        feats = [self.conv(torch.stack(maps))]  # (B, C, 128, 128)
        for _ in range(3):
            feats.append(nn.functional.max_pool2d(feats[-1], 2))
        return feats


def build_tiny_model():
    """(model, description): the real tiny detector, or MSF3DDETR with stand-in branches."""
    from msf3d_minimal.models import build_detector

    cfg = preset("tiny")
    try:
        return build_detector(cfg), "build_detector(preset('tiny'))"
    except (ImportError, NotImplementedError) as err:
        from msf3d_minimal.models.detector import MSF3DDETR

        c = cfg.head.embed_dims
        model = MSF3DDETR(
            cfg,
            camera_branch=StandInCamera(c),
            lidar_branch=StandInLidar(c, cfg.data.pc_range),
        )
        return model, f"MSF3DDETR tiny head + STAND-IN branches ({type(err).__name__}: {err})"


def tiny_batch(num_gt: int = 40):
    """(batch, description): sample 0 of data_samples/ at the tiny image scale, or a random
    batch of the same shapes (1 sample, 20k points, ``num_gt`` boxes) when it is missing."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "data_samples"
    versions = sorted(p.name for p in root.glob("v1.0*") if (p / "sample.json").exists())
    if versions:
        from msf3d_minimal.data import NuScenesDataset, collate

        ds = NuScenesDataset.from_config(preset("tiny"), str(root), versions[0])
        batch = collate([ds[0]])
        return batch, f"data_samples/{versions[0]} sample 0 ({len(batch['gt_labels'][0])} GT)"
    g = torch.Generator().manual_seed(0)
    lidar2img = torch.eye(4).repeat(1, 6, 1, 1)  # (1, 6, 4, 4)
    lidar2img[..., 0, 2] = 144.0  # a pinhole-like map: u*d = x + 144 z, v*d = y + 81 z
    lidar2img[..., 1, 2] = 81.0
    points = torch.randn(20000, 5, generator=g) * torch.tensor([20.0, 20.0, 1.0, 1.0, 0.0])
    boxes = torch.cat(
        [
            torch.rand(num_gt, 2, generator=g) * 80 - 40,
            torch.randn(num_gt, 1, generator=g),
            torch.rand(num_gt, 3, generator=g) * 3 + 0.5,
            torch.randn(num_gt, 3, generator=g),
        ],
        dim=1,
    )  # (M, 9)
    batch = {
        "images": torch.randint(0, 256, (1, 6, 3, 162, 288), dtype=torch.uint8, generator=g),
        "lidar2img": lidar2img,
        "points": [points],
        "gt_boxes": [boxes],
        "gt_labels": [torch.randint(0, 10, (num_gt,), generator=g)],
    }
    return batch, f"random tensors ({num_gt} GT; data_samples/ missing)"


def bench_train_step(repeat: int, warmup: bool):
    model, what = build_tiny_model()
    model.train()
    crit = SetCriterion.from_config(model.cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4)
    batch, data = tiny_batch()
    match_ms = []

    timed_match = crit.match

    def match_and_time(*args):  # wraps SetCriterion.match to time it inside the step
        t0 = time.perf_counter()
        out = timed_match(*args)
        match_ms.append((time.perf_counter() - t0) * 1e3)
        return out

    crit.match = match_and_time

    def step():
        opt.zero_grad(set_to_none=True)
        out = model(batch)
        loss = crit(out, batch)["loss"]
        loss.backward()
        opt.step()

    step_ms = timeit(step, repeat, warmup)
    match = sorted(match_ms)[len(match_ms) // 2]
    return what, data, step_ms, match


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="few repeats, one cold training step (CI smoke run)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    seed_everything(0)
    torch.set_num_threads(args.threads)
    repeat = 3 if args.quick else 15

    rows = bench_matching(repeat)
    ref = rows[0][1]
    print(
        f"## Matching, 1 sample x 6 layers, 900 queries x 100 GT "
        f"(CPU, {args.threads} thread(s), median of {repeat})"
    )
    print()
    print("| step | ms | ratio to per-layer calls |")
    print("|---|---:|---:|")
    for name, ms in rows:
        print(f"| {name} | {ms:.2f} | {ms / ref:.2f} |")

    what, data, step_ms, match_ms = bench_train_step(1 if args.quick else 5, warmup=not args.quick)
    print()
    print("## Share of matching in one tiny training step (batch 1, 300 queries)")
    print()
    print(f"model: {what}; batch: {data}")
    print()
    print("| part | ms | share of step |")
    print("|---|---:|---:|")
    print(f"| training step (forward + loss + backward + AdamW) | {step_ms:.1f} | 1.000 |")
    print(f"| matching inside it (6 layers) | {match_ms:.2f} | {match_ms / step_ms:.4f} |")


if __name__ == "__main__":
    main()
