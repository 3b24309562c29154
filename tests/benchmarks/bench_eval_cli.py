"""Benchmark: the metric's command line end to end (process start to files written) against the
official nuscenes-devkit's, on the same generated database and submission, in one run.

python tests/benchmarks/bench_eval_cli.py [--quick] [--repeat N]
Full: bench_metric's full case, 500 samples x ~270 predictions, the submission written with
indent 2 as the devkit writes JSON (72 MB); --quick: 40 samples x ~60 predictions.

The case's GT becomes a nuScenes-format database (tables only, `write_tables`): every GT box an
instance whose velocity the devkit's box_velocity reproduces from a second annotation 0.5 s
later in a twin sample outside the evaluated split; bike racks as annotations. Timed commands,
each a fresh process:
- devkit: ``python -m nuscenes.eval.detection.evaluate`` (its own CLI, in the devkit venv of
  tools/setup_devkit.sh; no plots, not verbose) on the database;
- ours: ``python -m msf3d_minimal.eval`` and ``python -m msf3d_minimal evaluate`` on the GT.json
  written from the same database beforehand (untimed, as training writes it once), and
  ``python -m msf3d_minimal.eval`` in database mode.
Wall seconds and CPU seconds (user + sys of the child) are both printed: on a loaded machine the
wall time mostly measures waiting for a core, the CPU time the work (ours reads a submission of
8 MB or more on two cores, so its CPU time is above its wall time). Each side takes the best of
N runs; every output is compared with the devkit's (max abs difference, eval_time aside).
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from _timing import matmul_s  # noqa: E402
from bench_metric import benchmark_case, devkit_python, max_diff  # noqa: E402

from msf3d_minimal.constants import ATTRIBUTES, CATEGORY_TO_CLASS  # noqa: E402

VERSION, SPLIT = "v1.0-bench", "bench"
T0 = 1_600_000_000_000_000  # first sample timestamp (microseconds)


def _rec(tables: dict, table: str, **fields) -> str:
    tables.setdefault(table, []).append(fields)
    return fields["token"]


def write_tables(gt: dict, dataroot: Path) -> None:
    """A tables-only nuScenes database holding ``gt`` (a GT.json dict) as split SPLIT."""
    t: dict = {}
    category = {}
    for cat, cls in CATEGORY_TO_CLASS.items():
        if cls not in category:
            category[cls] = _rec(t, "category", token=f"cat_{cls}", name=cat, description="")
    rack_cat = _rec(t, "category", token="cat_rack", name="static_object.bicycle_rack", description="")  # fmt: skip
    attr = {a: _rec(t, "attribute", token=f"attr_{a}", name=a, description="") for a in ATTRIBUTES}
    _rec(t, "visibility", token="4", level="v80-100", description="")
    _rec(t, "sensor", token="lidar", channel="LIDAR_TOP", modality="lidar")
    _rec(t, "calibrated_sensor", token="cs", sensor_token="lidar", translation=[0.0, 0.0, 0.0],
         rotation=[1.0, 0.0, 0.0, 0.0], camera_intrinsic=[])  # fmt: skip
    _rec(t, "log", token="log", logfile="", vehicle="", date_captured="", location="bench")
    _rec(t, "map", token="map", log_tokens=["log"], category="", filename="")
    tokens = list(gt["results"])
    for scene, suffix in ((SPLIT, ""), ("twins", "~")):  # twins: the velocity's second position
        toks = [tok + suffix for tok in tokens]
        _rec(t, "scene", token=scene, log_token="log", nbr_samples=len(toks), name=scene,
             first_sample_token=toks[0], last_sample_token=toks[-1], description="")  # fmt: skip
        for i, tok in enumerate(toks):
            ts = T0 + i * 1_000_000 + (500_000 if suffix else 0)
            ego = gt["samples"][tokens[i]]["ego_translation"]
            _rec(t, "sample", token=tok, timestamp=ts, scene_token=scene,
                 prev=toks[i - 1] if i else "", next=toks[i + 1] if i + 1 < len(toks) else "")  # fmt: skip
            _rec(t, "ego_pose", token=f"ep_{tok}", timestamp=ts, rotation=[1.0, 0.0, 0.0, 0.0],
                 translation=ego)  # fmt: skip
            _rec(t, "sample_data", token=f"sd_{tok}", sample_token=tok, ego_pose_token=f"ep_{tok}",
                 calibrated_sensor_token="cs", timestamp=ts, fileformat="pcd", is_key_frame=True,
                 height=0, width=0, filename="", prev="", next="")  # fmt: skip
    for tok in tokens:
        for k, b in enumerate(gt["results"][tok]):
            v = b["velocity"]
            twin = not any(map(math.isnan, v))
            a, a2 = f"{tok}_{k}", f"{tok}_{k}~"
            _rec(t, "instance", token=f"i_{a}", category_token=category[b["detection_name"]],
                 nbr_annotations=1 + twin, first_annotation_token=a,
                 last_annotation_token=a2 if twin else a)  # fmt: skip
            common = dict(instance_token=f"i_{a}", visibility_token="4", size=b["size"],
                          rotation=b["rotation"], num_lidar_pts=b["num_pts"], num_radar_pts=0,
                          attribute_tokens=[attr[b["attribute_name"]]] if b["attribute_name"] else [])  # fmt: skip
            _rec(t, "sample_annotation", token=a, sample_token=tok, translation=b["translation"],
                 prev="", next=a2 if twin else "", **common)  # fmt: skip
            if twin:
                p = [b["translation"][0] + 0.5 * v[0], b["translation"][1] + 0.5 * v[1], b["translation"][2]]  # fmt: skip
                _rec(t, "sample_annotation", token=a2, sample_token=tok + "~", translation=p,
                     prev=a, next="", **common)  # fmt: skip
        for k, r in enumerate(gt["samples"][tok]["bike_racks"]):
            a = f"{tok}_rack{k}"
            _rec(t, "instance", token=f"i_{a}", category_token=rack_cat, nbr_annotations=1,
                 first_annotation_token=a, last_annotation_token=a)  # fmt: skip
            _rec(t, "sample_annotation", token=a, sample_token=tok, instance_token=f"i_{a}",
                 visibility_token="4", attribute_tokens=[], num_lidar_pts=0, num_radar_pts=0,
                 prev="", next="", **r)  # fmt: skip
    folder = dataroot / VERSION
    folder.mkdir(parents=True)
    for name, records in t.items():
        (folder / f"{name}.json").write_text(json.dumps(records))
    (folder / "splits.json").write_text(json.dumps({SPLIT: [SPLIT]}))


def run_timed(cmd: list, env: dict) -> tuple[float, float]:
    """(wall s, CPU s = user + sys) of one command, process start to exit."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{proc.stdout}\n{proc.stderr}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    args, repeat, gt, sub, n_pred = benchmark_case(__doc__, quick_size=(40, 50, 10))
    samples = len(sub["results"])
    py = devkit_python()
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_tables(gt, tmp / "db")
        results = tmp / "results.json"
        results.write_text(json.dumps(sub, indent=2))
        from msf3d_minimal.eval.gt import write_gt_json  # (imports torch: database reading)

        write_gt_json(tmp / "db", VERSION, SPLIT, tmp / "gt.json")
        db = ["--dataroot", str(tmp / "db"), "--version", VERSION]
        ours = [sys.executable, "-m", "msf3d_minimal.eval", "--results", str(results)]
        cli = [sys.executable, "-m", "msf3d_minimal", "evaluate", "--results", str(results)]
        runs = {
            "python -m msf3d_minimal.eval --gt": ours + ["--gt", str(tmp / "gt.json")],
            "python -m msf3d_minimal evaluate --gt": cli + ["--gt", str(tmp / "gt.json")],
            "python -m msf3d_minimal.eval --dataroot": ours + db + ["--split", SPLIT],
        }
        if py is not None:
            runs = {"nuscenes-devkit 1.2.0 CLI": [str(py), "-m", "nuscenes.eval.detection.evaluate",
                    str(results), "--eval_set", SPLIT, "--dataroot", str(tmp / "db"), "--version",
                    VERSION, "--plot_examples", "0", "--render_curves", "0", "--verbose", "0"],
                    **runs}  # fmt: skip
        best = {}
        for _ in range(repeat):  # best of N on every side: the machine is shared
            for k, (name, cmd) in enumerate(runs.items()):
                out = tmp / f"out{k}"
                flag = ["--output_dir"] if name.startswith("nuscenes") else ["--out"]
                wall, cpu = run_timed(cmd + flag + [str(out)], env)
                w0, c0 = best.get(name, (math.inf, math.inf))
                best[name] = (min(w0, wall), min(c0, cpu))
        read = lambda k, f: json.loads((tmp / f"out{k}" / f).read_text())  # noqa: E731
        diffs = {}
        if py is not None:
            for k, name in enumerate(runs):
                diffs[name] = max(max_diff(read(k, f), read(0, f)) for f in
                                  ("metrics_summary.json", "metrics_details.json"))  # fmt: skip
        size = results.stat().st_size / 1e6
    ref = best.get("nuscenes-devkit 1.2.0 CLI")
    print(f"{samples} samples, {n_pred} predictions, results JSON {size:.0f} MB; best of {repeat}; "
          f"load: 1024^3 matmul {matmul_s(1) * 1e3:.0f} ms on 1 thread")  # fmt: skip
    if ref is None:
        print("devkit venv missing (bash tools/setup_devkit.sh): reference not timed")
    print("| command | wall s | CPU s | devkit / this (wall) | devkit / this (CPU) | max abs diff vs devkit |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, (wall, cpu) in best.items():
        r = f"{ref[0] / wall:.1f} | {ref[1] / cpu:.1f}" if ref else "- | -"
        d = f"{diffs[name]:.3g}" if name in diffs else "-"
        print(f"| {name} | {wall:.2f} | {cpu:.2f} | {r} | {d} |")


if __name__ == "__main__":
    main()
