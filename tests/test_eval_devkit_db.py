"""Database mode against the official DetectionEval on synthetic nuScenes-format datasets.

A small synthetic dataset (python -m msf3d_minimal.data.synthetic --tables-only) is given
bicycle racks around some cycles, then evaluated (a) on a custom split from
{dataroot}/{version}/splits.json and (b) as v1.0-mini with scenes renamed to the official
mini_val/mini_train names (official split: the file's order decides ties). For each, our CLI in
database mode, our CLI on the written GT.json, the devkit's DetectionEval on the database and
the devkit's internal functions on the GT.json must all agree within 1e-9 (eval_time aside).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, devkit_python, need_reference
from test_eval_devkit import TOL, compare

from msf3d_minimal.eval.__main__ import main as eval_main
from msf3d_minimal.eval.cases import predictions_from_gt
from msf3d_minimal.eval.gt import gt_from_tables
from msf3d_minimal.eval.io import load_gt
from msf3d_minimal.eval.metric import CYCLES as CYCLE_LABELS
from msf3d_minimal.eval.metric import keep_mask

CYCLES = ("vehicle.bicycle", "vehicle.motorcycle")


def add_bike_racks(table_dir, count=2):
    """Put a 3 m bicycle rack around the first ``count`` cycles (in different samples)."""
    load = lambda n: json.loads((table_dir / f"{n}.json").read_text())  # noqa: E731
    cats, inst, anns = load("category"), load("instance"), load("sample_annotation")
    cat_name = {c["token"]: c["name"] for c in cats}
    rack_cat = next(c["token"] for c in cats if c["name"] == "static_object.bicycle_rack")
    inst_cat = {i["token"]: cat_name[i["category_token"]] for i in inst}
    used = set()
    for a in list(anns):
        if inst_cat[a["instance_token"]] in CYCLES and a["sample_token"] not in used:
            used.add(a["sample_token"])
            tok = f"rack{len(used)}"
            inst.append({"token": "inst_" + tok, "category_token": rack_cat, "nbr_annotations": 1,
                         "first_annotation_token": tok, "last_annotation_token": tok})  # fmt: skip
            anns.append({"token": tok, "sample_token": a["sample_token"],
                         "instance_token": "inst_" + tok, "visibility_token": "4",
                         "attribute_tokens": [], "translation": a["translation"],
                         "size": [3.0, 3.0, 3.0], "rotation": [1.0, 0.0, 0.0, 0.0],
                         "num_lidar_pts": 3, "num_radar_pts": 0, "prev": "", "next": ""})  # fmt: skip
            if len(used) == count:
                break
    (table_dir / "instance.json").write_text(json.dumps(inst))
    (table_dir / "sample_annotation.json").write_text(json.dumps(anns))
    return len(used)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    py = devkit_python()
    need_reference(py is not None, "nuscenes-devkit venv (tools/setup_devkit.sh)")
    tmp = tmp_path_factory.mktemp("db")
    src = tmp / "syn"
    subprocess.run([sys.executable, "-m", "msf3d_minimal.data.synthetic", "--out", str(src),
                    "--scenes", "3", "--samples-per-scene", "2", "--seed", "3", "--tables-only",
                    "--val-scenes", "1"], check=True, capture_output=True, timeout=300)  # fmt: skip
    version = "v1.0-synthetic"
    scenes = [s["name"] for s in json.loads((src / version / "scene.json").read_text())]
    # (a) custom split with a name the devkit does not know
    racks_a = add_bike_racks(src / version, count=4)
    splits = json.loads((src / version / "splits.json").read_text())
    splits["holdout"] = scenes[::-1]  # order in the file does not matter: sample table order
    (src / version / "splits.json").write_text(json.dumps(splits))
    # (b) official mini split: same tables as v1.0-mini, scenes renamed, no splits.json
    mini = tmp / "mini"
    shutil.copytree(src / "maps", mini / "maps")
    shutil.copytree(src / version, mini / "v1.0-mini")
    (mini / "v1.0-mini" / "splits.json").unlink()
    scene_tab = json.loads((mini / "v1.0-mini" / "scene.json").read_text())
    for rec, name in zip(scene_tab, ("scene-0103", "scene-0061", "scene-0916")):
        rec["name"] = name
    (mini / "v1.0-mini" / "scene.json").write_text(json.dumps(scene_tab))
    assert racks_a >= 1
    return py, tmp, [(src, version, "holdout"), (mini, "v1.0-mini", "mini_val")]


@pytest.mark.parametrize("which", [0, 1], ids=["custom_split", "official_mini_val"])
def test_database_mode_equals_devkit(datasets, which):
    py, tmp, variants = datasets
    dataroot, version, split = variants[which]
    gt = gt_from_tables(dataroot, version, split)
    assert gt["meta"]["custom_split"] == (which == 0)
    sub = predictions_from_gt(gt, seed=which)
    if which == 0:  # a custom split ignores tokens outside it
        sub["results"]["not_in_split"] = []
    work = tmp / f"case{which}"
    work.mkdir()
    results = work / "results.json"
    results.write_text(json.dumps(sub))
    gt_path = work / "gt.json"
    args = ["--results", str(results), "--out", str(work / "ours_db")]
    assert eval_main(args + ["--dataroot", str(dataroot), "--version", version, "--split", split,
                             "--write-gt", str(gt_path)]) == 0  # fmt: skip
    assert eval_main(["--results", str(results), "--gt", str(gt_path),
                      "--out", str(work / "ours_gt")]) == 0  # fmt: skip
    subprocess.run([str(py), str(ROOT / "tests/devkit_eval_db.py"), str(dataroot), version, split,
                    str(results), str(work / "dk_db")], check=True, timeout=300)  # fmt: skip
    manifest = work / "manifest.json"
    manifest.write_text(json.dumps([{"gt": str(gt_path), "results": str(results),
                                     "out": str(work / "dk_gt")}]))  # fmt: skip
    subprocess.run([str(py), str(ROOT / "tests/devkit_eval_gtjson.py"), str(manifest)],
                   check=True, timeout=300, capture_output=True)  # fmt: skip
    assert not (work / "dk_db" / "crash.txt").exists(), (work / "dk_db" / "crash.txt").read_text()
    read = lambda d, f: json.loads((work / d / f).read_text())  # noqa: E731
    for f in ("metrics_summary.json", "metrics_details.json"):
        ref = read("dk_db", f)
        for other in ("ours_db", "ours_gt", "dk_gt"):
            diffs = compare(read(other, f), ref, f"{other}/{f}")
            worst = max(diffs)
            assert worst[0] <= TOL, f"{worst[1]} differs by {worst[0]}"
    summary = read("ours_db", "metrics_summary.json")
    assert 0.0 < summary["nd_score"] < 1.0
    racks = sum(len(s["bike_racks"]) for s in gt["samples"].values())
    assert racks >= 1
    g = load_gt(gt)  # the bike-rack filter really drops cycles here
    in_rack = ~keep_mask(g.boxes, g) & (g.boxes.num_pts != 0) & np.isin(g.boxes.label, CYCLE_LABELS)
    assert in_rack.sum() >= 1
