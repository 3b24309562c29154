"""Ground truth from nuScenes-format tables (database mode) on the hand-written fixture dataset:
categories, attributes, velocity, num_pts, ego translation, and the CLI's database mode."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_data_fixture import VERSION, write_tiny_nuscenes

from msf3d_minimal.eval import evaluate, gt_from_tables, write_gt_json
from msf3d_minimal.eval.__main__ import main as eval_main
from msf3d_minimal.eval.cases import perfect_submission


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    write_tiny_nuscenes(root, scenes=2, samples_per_scene=3, write_images=False)
    return root


def test_gt_boxes_from_tables(root):
    gt = gt_from_tables(root, VERSION, "train")
    assert gt["meta"] == {"version": VERSION, "split": "train", "custom_split": True}
    assert len(gt["results"]) == 3  # the train scene's 3 samples, in sample-table order
    ego_pose = {e["token"]: e for e in json.loads((root / VERSION / "ego_pose.json").read_text())}
    sd = json.loads((root / VERSION / "sample_data.json").read_text())
    for i, (tok, boxes) in enumerate(gt["results"].items()):
        names = sorted(b["detection_name"] for b in boxes)
        truck = ["truck"] if i == 0 else []  # the truck is annotated in the first sample only
        assert names == ["barrier", "bicycle", "car", "car", "pedestrian", *truck]  # no animal
        if truck:  # a single annotation: no velocity estimate (NaN, as the devkit)
            assert all(
                math.isnan(v)
                for v in [b for b in boxes if b["detection_name"] == "truck"][0]["velocity"]
            )
        by = {b["detection_name"]: b for b in boxes}
        assert by["barrier"]["attribute_name"] == "" and by["bicycle"]["num_pts"] == 0
        moving = [b for b in boxes if b["attribute_name"] == "vehicle.moving"][0]
        assert math.hypot(*moving["velocity"]) == pytest.approx(math.hypot(6.0, 0.5), rel=1e-6)
        lidar_keys = [d for d in sd if d["sample_token"] == tok and d["is_key_frame"]
                      and "LIDAR_TOP" in d["filename"]]  # fmt: skip
        assert (
            gt["samples"][tok]["ego_translation"]
            == ego_pose[lidar_keys[0]["ego_pose_token"]]["translation"]
        )
        assert gt["samples"][tok]["bike_racks"] == []


def test_database_mode_cli_and_gt_json(root, tmp_path):
    gt = write_gt_json(root, VERSION, "train", tmp_path / "gt.json")
    sub = perfect_submission(gt)
    (tmp_path / "r.json").write_text(json.dumps(sub))
    s = evaluate(tmp_path / "gt.json", tmp_path / "r.json")
    # after the official filter only car, pedestrian and barrier have GT (truck at 70 m is out
    # of range, the bicycle has no points): 3 classes with AP 1 of 10
    assert s["mean_ap"] == pytest.approx(0.3)
    assert s["label_tp_errors"]["car"]["trans_err"] == 0.0
    assert eval_main(["--results", str(tmp_path / "r.json"), "--dataroot", str(root), "--version",
                      VERSION, "--split", "train", "--out", str(tmp_path / "o")]) == 0  # fmt: skip
    s_db = json.loads((tmp_path / "o" / "metrics_summary.json").read_text())
    assert s_db["nd_score"] == pytest.approx(s["nd_score"], abs=1e-12)
    assert eval_main(["--results", str(tmp_path / "r.json"), "--dataroot", str(root), "--version",
                      VERSION, "--split", "nosuch", "--out", str(tmp_path / "o2")]) == 2  # fmt: skip


def test_gt_json_written_with_bare_nan(root, tmp_path):
    write_gt_json(root, VERSION, "train", tmp_path / "gt.json")
    text = (tmp_path / "gt.json").read_text()
    assert "NaN" in text  # the truck's velocity
    v = np.array([b["velocity"] for bs in json.loads(text)["results"].values() for b in bs])
    assert v.shape == (16, 2) and np.isnan(v).sum() == 2


def test_split_none_takes_every_sample(root):
    gt = gt_from_tables(root, VERSION, None)
    assert len(gt["results"]) == 6 and gt["meta"]["custom_split"] is True
