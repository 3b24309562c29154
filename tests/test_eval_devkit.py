"""msf3d_minimal.eval against the official nuscenes-devkit 1.2.0, number for number.

Many random GT.json cases (ties in scores, empty samples, classes without GT, NaN velocities,
barriers flipped by pi, boxes exactly at the class-range boundary, num_pts == 0, bike racks
(axis-aligned with cycles on their faces, and turned), roll/pitch, non-unit and all-zero
quaternions, official and custom split ordering, no prediction / no GT at all) are evaluated by our CLI
writer and by tests/devkit_eval_gtjson.py in the devkit's venv; every key of
metrics_summary.json and metrics_details.json except eval_time must agree within 1e-9, in the
same key order, with NaN in the same places. The database mode is compared on synthetic
nuScenes-format datasets in tests/test_eval_devkit_db.py. Needs the devkit venv
(tools/setup_devkit.sh): skipped locally without it, a failure under CI=true.
"""

from __future__ import annotations

import json
import math
import subprocess

import pytest
from conftest import ROOT, devkit_python, need_reference

from msf3d_minimal.eval import evaluate_with_details
from msf3d_minimal.eval.cases import random_case, tilt_case
from msf3d_minimal.eval.io import dumps
from msf3d_minimal.eval.metric import NO_BOX_NOTE

TOL = 1e-9


def compare(ours, ref, path="", acc=None) -> list:
    """Walk both JSON values; raise on structure/key-order/NaN differences; collect |diff|."""
    acc = [] if acc is None else acc
    if isinstance(ref, dict):
        assert isinstance(ours, dict) and list(ours) == list(ref), f"{path}: keys differ"
        for k in ref:
            if k != "eval_time":
                compare(ours[k], ref[k], f"{path}/{k}", acc)
    elif isinstance(ref, list):
        assert isinstance(ours, list) and len(ours) == len(ref), f"{path}: lengths differ"
        for i, (a, b) in enumerate(zip(ours, ref)):
            compare(a, b, f"{path}[{i}]", acc)
    elif isinstance(ref, float) and math.isnan(ref):
        assert isinstance(ours, float) and math.isnan(ours), f"{path}: devkit NaN, ours {ours}"
    elif isinstance(ref, (int, float)) and not isinstance(ref, bool):
        assert not (isinstance(ours, float) and math.isnan(ours)), f"{path}: ours NaN"
        acc.append((abs(ours - ref), path))
    else:
        assert ours == ref, f"{path}: {ours!r} != {ref!r}"
    return acc


def case_specs():
    """(name, kwargs of random_case) covering the corners listed in the module docstring."""
    specs = []
    for seed in range(40):
        specs.append((f"random{seed}", dict(seed=seed, custom_split=seed % 3 == 2)))
    specs += [
        ("ties_all_equal", dict(seed=100, score_decimals=0)),  # scores 0.0 / 1.0 only
        ("few_classes", dict(seed=101, classes=("car", "barrier"))),
        ("cones_only", dict(seed=102, classes=("traffic_cone",))),
        ("cycles_racks", dict(seed=103, classes=("bicycle", "motorcycle"), num_samples=20)),
        ("dense", dict(seed=104, num_samples=30, max_gt=30, preds_per_gt=3.0)),
        ("custom_unrounded", dict(seed=105, custom_split=True, score_decimals=None)),
        ("many_samples", dict(seed=106, num_samples=80, max_gt=6)),
    ]
    return specs


def write_case(tmp, name, gt, sub):
    d = tmp / name
    d.mkdir()
    (d / "gt.json").write_text(json.dumps(gt))
    (d / "results.json").write_text(json.dumps(sub))
    return {"gt": str(d / "gt.json"), "results": str(d / "results.json"), "out": str(d / "dk")}


@pytest.fixture(scope="module")
def devkit_runs(tmp_path_factory):
    py = devkit_python()
    need_reference(py is not None, "nuscenes-devkit venv (tools/setup_devkit.sh)")
    tmp = tmp_path_factory.mktemp("devkit_cases")
    cases = []
    for name, kw in case_specs():
        gt, sub = random_case(**kw)
        cases.append((name, gt, sub))
    for seed in range(300, 308):  # roll/pitch, non-unit and zero quaternions, turned racks
        gt, sub = tilt_case(
            *random_case(seed, classes=("bicycle", "barrier", "car", "truck")), seed
        )
        cases.append((f"tilted{seed}", gt, sub))
    # no box at all: no prediction in any sample / no GT box (the devkit crashes on both)
    gt, sub = random_case(seed=200)
    cases.append(
        ("no_predictions", gt, {"meta": sub["meta"], "results": {t: [] for t in gt["results"]}})
    )
    gt, sub = random_case(seed=201)
    cases.append(("no_gt", dict(gt, results={t: [] for t in gt["results"]}), sub))
    manifest = [write_case(tmp, name, gt, sub) for name, gt, sub in cases]
    (tmp / "manifest.json").write_text(json.dumps(manifest))
    subprocess.run([str(py), str(ROOT / "tests/devkit_eval_gtjson.py"), str(tmp / "manifest.json")],
                   check=True, capture_output=True, text=True, timeout=600)  # fmt: skip
    return [(name, gt, sub, tmp / name / "dk") for name, gt, sub in cases]


def test_devkit_equal_on_random_cases(devkit_runs):
    worst, compared = 0.0, 0
    for name, gt, sub, dk in devkit_runs:
        if name in ("no_predictions", "no_gt"):
            continue
        summary, details = evaluate_with_details(gt, sub)
        # through the JSON text we write (bare NaN), as the CLI writes it
        ours_s, ours_d = json.loads(dumps(summary)), json.loads(dumps(details))
        ref_s = json.loads((dk / "metrics_summary.json").read_text())
        ref_d = json.loads((dk / "metrics_details.json").read_text())
        diffs = compare(ours_s, ref_s, f"{name} summary") + compare(
            ours_d, ref_d, f"{name} details"
        )
        m = max(diffs)
        assert m[0] <= TOL, f"{m[1]}: differs by {m[0]}"
        worst, compared = max(worst, m[0]), compared + 1
    assert compared >= 54
    print(f"{compared} cases, max abs difference {worst:.3g}")


def test_devkit_crash_cases_give_all_zero_with_note(devkit_runs):
    for name, gt, sub, dk in devkit_runs:
        if name not in ("no_predictions", "no_gt"):
            continue
        assert (dk / "crash.txt").exists(), f"{name}: the devkit was expected to crash"
        s = evaluate_with_details(gt, sub)[0]
        assert s["note"] == NO_BOX_NOTE
        assert s["mean_ap"] == 0.0 and s["nd_score"] == 0.0
        assert all(v == 0.0 for v in s["tp_scores"].values())
        assert s["label_tp_errors"]["car"]["trans_err"] == 1.0
        assert math.isnan(s["label_tp_errors"]["barrier"]["vel_err"])
