"""Run the official nuscenes-devkit 1.2.0 DetectionEval on a nuScenes-format database.

Usage (devkit venv): python tests/devkit_eval_db.py DATAROOT VERSION SPLIT RESULTS.json OUT
Loads NuScenes(VERSION, DATAROOT) and runs DetectionEval(...).main() unchanged (no plots), which
writes OUT/metrics_summary.json and OUT/metrics_details.json; writes OUT/crash.txt if it raises.
This script must not import msf3d_minimal.
"""

import os
import sys

from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.evaluate import DetectionEval


def main():
    dataroot, version, split, results, out = sys.argv[1:6]
    os.makedirs(out, exist_ok=True)
    try:
        nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
        cfg = config_factory("detection_cvpr_2019")
        ev = DetectionEval(nusc, cfg, results, eval_set=split, output_dir=out, verbose=False)
        ev.main(plot_examples=0, render_curves=False)
    except Exception as e:  # the devkit's own failure, for the test to check
        with open(os.path.join(out, "crash.txt"), "w") as f:
            f.write(f"{type(e).__name__}: {e}")


if __name__ == "__main__":
    main()
