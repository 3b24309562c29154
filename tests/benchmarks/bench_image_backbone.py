"""Benchmark: the paper's ResNet-50 + FPN image branch on 6 views, with and without DCNv2.

Measures images per second (inference, eval mode, no grad) and peak memory of
`CameraBranch` with the ``paper_voxel_r50`` camera config (caffe-style ResNet-50, FPN from
stride 8 with an extra conv level, BN + ReLU) on a batch of 1 x 6 x 3 x 256 x 448, once with
DCNv2 in stages 3-4 (the paper) and once with plain convs, and prints the DCN / plain ratios.

Timing: both variants in one subprocess, their passes interleaved (best of ``--repeats``), so
that a change in the machine's load hits both alike. Memory: each variant in a fresh
subprocess; on CPU the peak is the process's max RSS after one forward minus its max RSS
once the model and input were built (what the forward adds); on CUDA it is ``torch.cuda.max_memory_allocated``. Timings on a shared machine are
noisy; the ratios, measured in the same run, are the numbers to read.

    python tests/benchmarks/bench_image_backbone.py [--quick] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _max_rss_bytes() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r if sys.platform == "darwin" else r * 1024  # bytes on macOS, KiB on Linux


def _build(args, dcn: bool):
    import torch

    from msf3d_minimal.config import preset
    from msf3d_minimal.models.camera_branch import CameraBranch

    cfg = preset("paper_voxel_r50")
    if not dcn:
        cfg.camera.dcn_stages = (False, False, False, False)
    return CameraBranch(cfg).to(torch.device(args.device)).eval()


def child(args) -> None:
    """``--child mem``: peak memory of one forward of one variant (``--dcn``);
    ``--child time``: both variants, timed passes interleaved so that a change in the
    machine's load hits both alike."""
    import torch

    from msf3d_minimal.utils import seed_everything

    torch.set_num_threads(args.threads)
    seed_everything(0)
    dev = torch.device(args.device)
    images = torch.randint(0, 256, (1, args.views, 3, args.height, args.width), dtype=torch.uint8)
    images = images.to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    if args.child == "mem":
        model = _build(args, args.dcn)
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        base = _max_rss_bytes()  # model and input built, no activations yet
        with torch.no_grad():
            model(images)
        sync()
        cuda = dev.type == "cuda"
        peak = torch.cuda.max_memory_allocated() if cuda else _max_rss_bytes() - base
        params = sum(p.numel() for p in model.parameters())
        print(json.dumps(dict(peak=peak, params=params)))
        return
    models = {"plain": _build(args, False), "dcn": _build(args, True)}
    times = {k: [] for k in models}
    with torch.no_grad():
        for m in models.values():
            m(images)  # warm-up
        for _ in range(args.repeats):
            for k, m in models.items():
                sync()
                t0 = time.perf_counter()
                m(images)
                sync()
                times[k].append(time.perf_counter() - t0)
    print(json.dumps({k: min(v) for k, v in times.items()}))


def run_child(args, mode: str, dcn: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, "--threads", str(args.threads)]
    cmd += ["--device", args.device, "--views", str(args.views), "--repeats", str(args.repeats)]
    cmd += ["--height", str(args.height), "--width", str(args.width)]
    cmd += ["--dcn"] if dcn else []
    # large blocks straight from mmap, so that freed tensors leave the RSS and the max RSS
    # tracks the live tensors (glibc would otherwise keep and reuse freed heap memory)
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed:\n{proc.stdout}\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small images, one repeat (CI)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (2; quick: 1)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--views", type=int, default=6)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=448)
    p.add_argument("--repeats", type=int, default=3, help="timed passes (the best is kept)")
    p.add_argument("--dcn", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--child", choices=("mem", "time"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return child(args)
    if args.quick:
        args.views, args.height, args.width, args.repeats = 2, 64, 128, 2
    if args.threads is None:
        # quick mode runs inside the test suite, beside other jobs: two threads on two busy
        # cores spin against each other (10x slower and more), one thread does not
        args.threads = 1 if args.quick else 2

    times = run_child(args, "time")
    mem = {"plain": run_child(args, "mem", dcn=False), "dcn": run_child(args, "mem", dcn=True)}
    n = args.views
    print(
        f"ResNet-50 + FPN (paper_voxel_r50 camera config), inference, 1 x {n} x 3 x "
        f"{args.height} x {args.width}, {args.device}, {args.threads} thread(s), best of "
        f"{args.repeats} interleaved passes; peak = memory added by one forward\n"
    )
    print(
        "| variant | params | ms / pass | images / s | peak memory (MiB) | time ratio | memory ratio |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for key, name in (("plain", "plain convs"), ("dcn", "DCNv2 in stages 3-4")):
        t, m = times[key], mem[key]
        print(
            f"| {name} | {m['params']:,} | {1e3 * t:.0f} | {n / t:.2f} | "
            f"{m['peak'] / 2**20:.0f} | {t / times['plain']:.2f} | "
            f"{m['peak'] / max(mem['plain']['peak'], 1):.2f} |"
        )


if __name__ == "__main__":
    main()
