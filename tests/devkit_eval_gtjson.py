"""Run the official nuscenes-devkit 1.2.0 metric on GT.json cases (run with the devkit venv).

Usage: python tests/devkit_eval_gtjson.py MANIFEST.json [--time-json]
MANIFEST: [{"gt": GT.json, "results": submission.json, "out": dir}, ...]. For each case this
builds the devkit's EvalBoxes from the GT.json, gives the devkit a stand-in database that holds
only what it reads there (each sample's key-frame LIDAR_TOP ego pose and its bicycle-rack
annotations), and then runs DetectionEval's own steps: load_prediction (or
load_prediction_of_sample_tokens for a custom split), add_center_dist, filter_eval_boxes,
DetectionEval.evaluate (accumulate, calc_ap, calc_tp, DetectionMetrics) and the serialization
of DetectionEval.main. Writes metrics_summary.json, metrics_details.json, or crash.txt when the
devkit raises. Prints the total seconds of those steps measured inside this process (devkit_seconds, reading
the files included) and, with --time-json, of a bare json.load of the same files.
This script must not import msf3d_minimal.
"""

import json
import os
import sys
import time

from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import (
    add_center_dist,
    filter_eval_boxes,
    load_prediction,
    load_prediction_of_sample_tokens,
)
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.detection.evaluate import DetectionEval


class StandInDB:
    """The three lookups the devkit's loaders make: sample -> LIDAR_TOP sample_data -> ego_pose,
    and the sample's annotations (only bicycle racks matter to filter_eval_boxes)."""

    def __init__(self, samples: dict):
        self.rec = {"sample": {}, "sample_data": {}, "ego_pose": {}, "sample_annotation": {}}
        for tok, s in samples.items():
            anns = []
            for i, r in enumerate(s["bike_racks"]):
                a = f"{tok}_rack{i}"
                self.rec["sample_annotation"][a] = dict(
                    r, category_name="static_object.bicycle_rack"
                )
                anns.append(a)
            self.rec["sample"][tok] = {
                "token": tok,
                "anns": anns,
                "data": {"LIDAR_TOP": "sd_" + tok},
            }
            self.rec["sample_data"]["sd_" + tok] = {"ego_pose_token": "ep_" + tok}
            self.rec["ego_pose"]["ep_" + tok] = {"translation": s["ego_translation"]}

    def get(self, table, token):
        return self.rec[table][token]


def run_case(gt_path, results_path, out_dir):
    cfg = config_factory("detection_cvpr_2019")
    with open(gt_path) as f:
        gt = json.load(f)
    nusc = StandInDB(gt["samples"])
    start = time.time()
    if gt["meta"].get("custom_split", False):
        pred_boxes, meta = load_prediction_of_sample_tokens(
            results_path, cfg.max_boxes_per_sample, DetectionBox, sample_tokens=list(gt["results"])
        )
    else:
        pred_boxes, meta = load_prediction(results_path, cfg.max_boxes_per_sample, DetectionBox)
    gt_boxes = EvalBoxes.deserialize(gt["results"], DetectionBox)
    assert set(pred_boxes.sample_tokens) == set(gt_boxes.sample_tokens), "sample sets differ"
    pred_boxes = add_center_dist(nusc, pred_boxes)
    gt_boxes = add_center_dist(nusc, gt_boxes)
    pred_boxes = filter_eval_boxes(nusc, pred_boxes, cfg.class_range)
    gt_boxes = filter_eval_boxes(nusc, gt_boxes, cfg.class_range)
    ev = DetectionEval.__new__(DetectionEval)  # DetectionEval without its database loading
    ev.cfg, ev.verbose, ev.meta = cfg, False, meta
    ev.pred_boxes, ev.gt_boxes, ev.sample_tokens = pred_boxes, gt_boxes, gt_boxes.sample_tokens
    metrics, md_list = ev.evaluate()
    summary = metrics.serialize()
    summary["meta"] = meta.copy()
    seconds = time.time() - start
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "metrics_summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(out_dir, "metrics_details.json"), "w") as f:
        json.dump(md_list.serialize(), f, indent=2)
    return seconds


def json_seconds(case) -> float:
    """Seconds of a bare json.load of the case's two files (to report in-memory timings)."""
    start = time.time()
    for key in ("gt", "results"):
        with open(case[key]) as f:
            json.load(f)
    return time.time() - start


def main():
    with open(sys.argv[1]) as f:
        cases = json.load(f)
    total, parse = 0.0, 0.0
    for case in cases:
        if "--time-json" in sys.argv:
            parse += json_seconds(case)
        try:
            total += run_case(case["gt"], case["results"], case["out"])
        except Exception as e:  # the devkit's own failure, recorded for the test to check
            os.makedirs(case["out"], exist_ok=True)
            with open(os.path.join(case["out"], "crash.txt"), "w") as f:
                f.write(f"{type(e).__name__}: {e}")
    print(f"devkit_seconds {total:.6f}")
    print(f"devkit_json_seconds {parse:.6f}")


if __name__ == "__main__":
    main()
