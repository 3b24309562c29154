"""Benchmark: msf3d_minimal.eval against the official nuscenes-devkit on the same inputs.

python tests/benchmarks/bench_metric.py [--quick]
Full: 500 samples x ~300 predictions (the task's size); --quick: 60 samples x ~100.
Both run in this same invocation on the same files: ours in-process (reading the JSON files,
validating, filtering, matching, curves, summary), the devkit in its own venv
(tests/devkit_eval_gtjson.py, timed inside that process over the same steps).

Two ratios: from the files (both sides include parsing the JSON: the devkit with Python's json,
ours with a typed msgspec decode, `msf3d_minimal.eval.schema`; the "json.load" column is a
plain json.load of the two files), and in memory (parsed JSON -> metrics, the
metric's own work: ours calls evaluate on the dicts; the devkit's time minus a json.load of the
same files in its process). The whole command line, process start to files written, is timed by
bench_eval_cli.py. Predictions carry no NaN velocity (a
detector's export has none; the GT has NaN velocities). The machine is shared, so both sides
take the best of N runs and the ratio comes from one invocation. The numbers of both are
compared too (max abs difference), so a fast but wrong result cannot pass unnoticed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from msf3d_minimal.eval.cases import random_case  # noqa: E402
from msf3d_minimal.eval.metric import evaluate_with_details  # noqa: E402


def devkit_python() -> Path | None:
    venv = Path(
        os.environ.get("MSF3D_DEVKIT_VENV", Path.home() / ".cache/msf3d_minimal/devkit-venv")
    )
    py = venv / "bin" / "python"
    return py if (venv / ".msf3d-devkit-1.2.0").exists() and py.exists() else None


def max_diff(a, b) -> float:
    if isinstance(a, dict):
        return max([max_diff(a[k], b[k]) for k in a if k != "eval_time"] or [0.0])
    if isinstance(a, list):
        return max([max_diff(x, y) for x, y in zip(a, b)] or [0.0])
    if isinstance(a, (int, float)) and not isinstance(a, bool):
        if math.isnan(a) and math.isnan(b):
            return 0.0
        return abs(a - b)
    return 0.0 if a == b else math.inf


def benchmark_case(doc: str, quick_size: tuple[int, int, int]):
    """Parse --quick / --repeat and build the metric benchmarks' case: 500 samples, up to 30 GT
    and 275 extra false positives each (``quick_size`` = (samples, false positives, GT) in
    quick mode). Returns (args, repeat, gt, submission, number of predictions)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small inputs, well under a minute")
    ap.add_argument("--repeat", type=int, default=None, help="best of N runs (default 2, quick 1)")
    args = ap.parse_args()
    repeat = args.repeat or (1 if args.quick else 2)
    samples, fps, gts = quick_size if args.quick else (500, 275, 30)
    gt, sub = random_case(0, num_samples=samples, max_gt=gts, preds_per_gt=1.0,
                          false_positives=fps, score_decimals=3, exact_false_positives=True,
                          pred_nan_velocity=0.0)  # fmt: skip
    return args, repeat, gt, sub, sum(len(v) for v in sub["results"].values())


def main() -> None:
    args, repeat, gt, sub, n_pred = benchmark_case(__doc__, quick_size=(60, 90, 10))
    samples = len(sub["results"])
    py = devkit_python()
    with tempfile.TemporaryDirectory() as tmp:
        gp, rp = Path(tmp) / "gt.json", Path(tmp) / "results.json"
        gp.write_text(json.dumps(gt))
        rp.write_text(json.dumps(sub))
        ours = ours_mem = ours_json = dk = dk_mem = dk_json = math.inf
        for _ in range(repeat):  # best of N on both sides: the machine is shared
            t0 = time.perf_counter()
            summary, details = evaluate_with_details(gp, rp)  # from the files
            ours = min(ours, time.perf_counter() - t0)
            t0 = time.perf_counter()
            gt_d, sub_d = json.loads(gp.read_text()), json.loads(rp.read_text())
            t1 = time.perf_counter()
            evaluate_with_details(gt_d, sub_d)  # from parsed JSON (as after each training epoch)
            ours_mem, ours_json = min(ours_mem, time.perf_counter() - t1), min(ours_json, t1 - t0)
            if py is not None:
                man = Path(tmp) / "man.json"
                man.write_text(
                    json.dumps([{"gt": str(gp), "results": str(rp), "out": f"{tmp}/dk"}])
                )
                cmd = [str(py), str(ROOT / "tests/devkit_eval_gtjson.py"), str(man), "--time-json"]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                total = float(out.split("devkit_seconds")[1].split()[0])
                parse = float(out.split("devkit_json_seconds")[1].split()[0])
                dk, dk_json, dk_mem = (
                    min(dk, total),
                    min(dk_json, parse),
                    min(dk_mem, total - parse),
                )
        rows = [f"| msf3d_minimal.eval | {samples} | {n_pred} | {ours:.3f} | {ours_mem:.3f} | "
                f"{ours_json:.3f} | 1.0 | 1.0 |"]  # fmt: skip
        if py is None:
            print("devkit venv missing (bash tools/setup_devkit.sh): reference not timed")
        else:
            ref = json.loads(Path(f"{tmp}/dk/metrics_summary.json").read_text())
            refd = json.loads(Path(f"{tmp}/dk/metrics_details.json").read_text())
            diff = max(max_diff(json.loads(json.dumps(summary)), ref),
                       max_diff(json.loads(json.dumps(details)), refd))  # fmt: skip
            rows.append(
                f"| nuscenes-devkit 1.2.0 | {samples} | {n_pred} | {dk:.3f} | {dk_mem:.3f} | "
                f"{dk_json:.3f} | {dk / ours:.1f} | {dk_mem / ours_mem:.1f} |"
            )
            print(f"max abs difference of all summary/details numbers: {diff:.3g}")
    print(f"best of {repeat} run(s) per side")
    print("| implementation | samples | predictions | s from files | s in memory | s json.load "
          "| devkit / ours (files) | devkit / ours (in memory) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
