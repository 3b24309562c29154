"""Benchmark: `SubMConv3d` and `SparseConv3d` forward + backward vs spconv (CPU) and vs a
dense `F.conv3d`.

1. ~30k active voxels of a 10-sweep cloud on the voxel configs' 41 x 1024 x 1024 grid,
   16 -> 16 channels, 3x3x3: ours vs spconv's SubMConv3d, both forward + backward (goal:
   ours <= 1x spconv); the rulebook build is also timed alone.
2. The same sites through the encoder's first downsampling (3x3x3, stride 2, padding 1,
   16 -> 32 channels): ours vs spconv's SparseConv3d, forward + backward (goal <= 1x).
3. The same cloud on a small 41 x 128 x 128 grid: ours vs a dense conv3d over the whole grid
   (the full 41 x 1024 x 1024 grid is never densified: 16 channels would take 2.7 GB).

One thread for all (spconv CPU may sum wrongly with several threads); spconv's CPU backward
needs ``spconv.pytorch.ops.get_current_stream`` replaced by ``lambda: 0``. Timings on a shared
machine are noisy; ratios are measured in the same run.

    python tests/benchmarks/bench_sparse_conv.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from msf3d_minimal.ops import voxelize
from msf3d_minimal.ops.sparse import SparseConv3d, SparseTensor, SubMConv3d, build_rulebook

sys.path.insert(0, str(Path(__file__).parent))
from _timing import median_ms  # noqa: E402
from bench_voxelize import PC_RANGE, ten_sweep_cloud  # noqa: E402


def sites(voxel_size, max_voxels):
    _, c, _ = voxelize(ten_sweep_cloud(), voxel_size, PC_RANGE, 10, max_voxels)
    return torch.cat([torch.zeros(len(c), 1, dtype=torch.int32), c], 1)  # (V, 4) b, z, y, x


def spconv_ms(make_conv, coords, shape, cin: int, reps: int) -> float:
    """Median ms of spconv's conv ``make_conv(spconv.pytorch)`` forward + backward on the sites
    ``coords`` (NaN when spconv is missing)."""
    try:
        import spconv.pytorch as spconv
        import spconv.pytorch.ops as spconv_ops
    except ImportError:
        return float("nan")
    spconv_ops.get_current_stream = lambda: 0  # CPU backward
    conv = make_conv(spconv)

    def run():
        feats = torch.randn(len(coords), cin, requires_grad=True)
        y = conv(spconv.SparseConvTensor(feats, coords, list(shape), 1))
        y.features.square().sum().backward()

    return median_ms(run, reps)


def ratio(ours: float, ref: float) -> str:
    return "n/a (spconv missing)" if ref != ref else f"{ours / ref:.2f}x"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (CI smoke run)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    reps = 2 if args.quick else 10
    C = 16
    conv = SubMConv3d(C, C, 3, bias=False)

    def ours_fn(coords, shape, rulebook=None):
        feats = torch.randn(len(coords), C, requires_grad=True)
        x = SparseTensor(feats, coords, shape, 1)
        if rulebook is not None:  # cached rulebook: the compute alone
            conv.indice_key, x.rulebooks["bench"] = "bench", rulebook
        conv(x).features.square().sum().backward()
        conv.indice_key = None

    rows = []
    big, big_shape = sites((0.1, 0.1, 0.2), 30000), (41, 1024, 1024)
    t_ours = median_ms(lambda: ours_fn(big, big_shape), reps)
    x = SparseTensor(torch.zeros(len(big), C), big, big_shape, 1)
    t_rb = median_ms(lambda: build_rulebook(x, 3, 1, 1, subm=True), reps)
    rb = build_rulebook(x, 3, 1, 1, subm=True)
    t_cached = median_ms(lambda: ours_fn(big, big_shape, rb), reps)
    t_ref = spconv_ms(lambda sp: sp.SubMConv3d(C, C, 3, bias=False, indice_key="b"), big, big_shape, C, reps)  # fmt: skip
    name = f"41x1024x1024, {len(big)} active"
    rows.append((name, "ours fwd+bwd (with rulebook)", t_ours, "spconv fwd+bwd", t_ref, ratio(t_ours, t_ref), "<= 1x"))  # fmt: skip
    rows.append((name, "ours rulebook only", t_rb, "", float("nan"), "", ""))
    rows.append((name, "ours fwd+bwd (cached rulebook)", t_cached, "", float("nan"), "", ""))

    # the encoder's first downsampling: 3x3x3, stride 2, padding 1, 16 -> 32 channels
    down = SparseConv3d(C, 2 * C, 3, 2, 1, bias=False)

    def ours_down():
        x = SparseTensor(torch.randn(len(big), C, requires_grad=True), big, big_shape, 1)
        down(x).features.square().sum().backward()

    t_down = median_ms(ours_down, reps)
    t_down_rb = median_ms(lambda: build_rulebook(x, 3, 2, 1, subm=False), reps)
    t_ref_down = spconv_ms(lambda sp: sp.SparseConv3d(C, 2 * C, 3, 2, 1, bias=False), big, big_shape, C, reps)  # fmt: skip
    name_down = f"{name}, stride 2, 16 -> 32"
    rows.append((name_down, "ours fwd+bwd (with rulebook)", t_down, "spconv fwd+bwd", t_ref_down, ratio(t_down, t_ref_down), "<= 1x"))  # fmt: skip
    rows.append((name_down, "ours rulebook only", t_down_rb, "", float("nan"), "", ""))

    small, small_shape = sites((0.8, 0.8, 0.2), 10**6), (41, 128, 128)
    t_small = median_ms(lambda: ours_fn(small, small_shape), reps)
    dense_conv = torch.nn.Conv3d(C, C, 3, padding=1, bias=False)

    def dense_fn():
        x = torch.randn(1, C, *small_shape, requires_grad=True)
        F.conv3d(x, dense_conv.weight, padding=1).square().sum().backward()

    t_dense = median_ms(dense_fn, reps)
    name = f"41x128x128, {len(small)} active ({100 * len(small) / (41 * 128 * 128):.1f}%)"
    rows.append(
        (
            name,
            "ours fwd+bwd",
            t_small,
            "dense conv3d fwd+bwd",
            t_dense,
            f"{t_small / t_dense:.2f}x",
            "",
        )
    )

    print(
        f"Sparse 3x3x3 convs (SubM {C} -> {C}, strided {C} -> {2 * C}), 1 thread, median of {reps} runs\n"
    )
    print("| grid | ours | ours (ms) | reference | ref (ms) | ours / ref | goal |")
    print("|---|---|---|---|---|---|---|")
    for grid, a, ta, b, tb, r, goal in rows:
        tb_s = "" if tb != tb else f"{tb:.1f}"
        print(f"| {grid} | {a} | {ta:.1f} | {b} | {tb_s} | {r} | {goal} |")


if __name__ == "__main__":
    main()
