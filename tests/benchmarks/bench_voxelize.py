"""Benchmark: `msf3d_minimal.ops.voxelize` vs spconv's `PointToVoxel` on a 10-sweep cloud.

Prints a markdown table of median times and the ratio ours / spconv measured in the same run
(goal: <= 1x), for the paper's pillar (0.2 m) and voxel (0.1 m) settings. One thread for both
(spconv's CPU voxelizer is single-threaded). Timings on a shared machine are noisy; the ratio
is the number to read.

    python tests/benchmarks/bench_voxelize.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

from msf3d_minimal.ops import voxelize

sys.path.insert(0, str(Path(__file__).parent))
from _timing import median_ms  # noqa: E402

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
SETTINGS = {  # name: voxel size, max points, max voxels (test-time cap)
    "pillar 0.2 m": ((0.2, 0.2, 8.0), 20, 40000),
    "voxel 0.1 m": ((0.1, 0.1, 0.2), 10, 120000),
}


def ten_sweep_cloud(n: int = 300_000, sweeps: int = 10, seed: int = 0) -> torch.Tensor:
    """LiDAR-like [n, 5] cloud: range rings denser near the sensor, upright clusters, points
    out of range; each sweep shifted by the ego motion (0.5 m) with its time lag."""
    g = torch.Generator().manual_seed(seed)
    per, parts = n // sweeps, []
    for s in range(sweeps):
        r = 1.0 + 70.0 * torch.rand(per, generator=g) ** 2
        a = 2 * math.pi * torch.rand(per, generator=g)
        z = -1.8 + 0.3 * torch.randn(per, generator=g)
        obj = torch.rand(per, generator=g) < 0.3
        k = torch.randint(0, 40, (per,), generator=g)
        r = torch.where(obj, 5.0 + 1.2 * k + 0.5 * torch.rand(per, generator=g), r)
        a = torch.where(obj, 0.157 * k + 0.05 * torch.rand(per, generator=g), a)
        z = torch.where(obj, -1.5 + 2.0 * torch.rand(per, generator=g), z)
        xyz = torch.stack([r * torch.cos(a) + 0.5 * s, r * torch.sin(a), z], 1)
        parts.append(
            torch.cat([xyz, torch.rand(per, 1, generator=g), torch.full((per, 1), 0.05 * s)], 1)
        )
    return torch.cat(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (CI smoke run)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    reps = 3 if args.quick else 15
    pts = ten_sweep_cloud()
    try:
        from spconv.pytorch.utils import PointToVoxel
    except ImportError:
        PointToVoxel = None

    print(f"10-sweep cloud: {len(pts)} points, 1 thread, median of {reps} runs\n")
    print("| setting | voxels | ours (ms) | spconv (ms) | ours / spconv | goal |")
    print("|---|---|---|---|---|---|")
    for name, (vs, mp, mv) in SETTINGS.items():
        n_vox = len(voxelize(pts, vs, PC_RANGE, mp, mv)[1])
        ours = median_ms(lambda vs=vs, mp=mp, mv=mv: voxelize(pts, vs, PC_RANGE, mp, mv), reps)
        if PointToVoxel is None:
            print(f"| {name} | {n_vox} | {ours:.1f} | n/a (spconv missing) | n/a | <= 1x |")
            continue
        gen = PointToVoxel(
            vsize_xyz=list(vs),
            coors_range_xyz=list(PC_RANGE),
            num_point_features=5,
            max_num_voxels=mv,
            max_num_points_per_voxel=mp,
        )
        ref = median_ms(lambda gen=gen: gen(pts), reps)
        print(f"| {name} | {n_vox} | {ours:.1f} | {ref:.1f} | {ours / ref:.2f}x | <= 1x |")


if __name__ == "__main__":
    main()
