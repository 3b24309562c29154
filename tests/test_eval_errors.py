"""Bad inputs to the metric: each gives a clear error naming the file, sample, box or field."""

from __future__ import annotations

import copy
import json
import math

import pytest

from msf3d_minimal.eval import evaluate, load_gt
from msf3d_minimal.eval.__main__ import main as eval_main
from msf3d_minimal.eval.cases import random_case


@pytest.fixture(scope="module")
def case():
    gt, sub = random_case(7, num_samples=4, max_gt=4)
    tok = next(t for t, v in sub["results"].items() if v)
    return gt, sub, tok


def broken(sub, tok, **change):
    sub = copy.deepcopy(sub)
    b = sub["results"][tok][0]
    for k, v in change.items():
        if v is None:
            del b[k]
        else:
            b[k] = v
    return sub


def test_missing_results_key(case):
    gt, sub, _ = case
    with pytest.raises(ValueError, match="missing top-level key 'results'"):
        evaluate(gt, {"meta": sub["meta"]})


def test_missing_meta_key(case):
    gt, sub, _ = case
    with pytest.raises(ValueError, match="missing top-level key 'meta'"):
        evaluate(gt, {"results": sub["results"]})


def test_missing_box_field(case):
    gt, sub, tok = case
    with pytest.raises(ValueError, match="misses 'translation'"):
        evaluate(gt, broken(sub, tok, translation=None))
    with pytest.raises(ValueError, match="misses 'detection_score'"):
        evaluate(gt, broken(sub, tok, detection_score=None))


def test_unknown_class_name(case):
    gt, sub, tok = case
    with pytest.raises(ValueError, match=f"sample {tok} has unknown detection_name 'tram'"):
        evaluate(gt, broken(sub, tok, detection_name="tram"))


def test_unknown_attribute_name(case):
    gt, sub, tok = case
    with pytest.raises(ValueError, match="unknown attribute_name 'vehicle.flying'"):
        evaluate(gt, broken(sub, tok, attribute_name="vehicle.flying"))


def test_nan_where_not_allowed(case):
    gt, sub, tok = case
    with pytest.raises(ValueError, match="non-finite 'translation'"):
        evaluate(gt, broken(sub, tok, translation=[math.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="non-finite 'detection_score'"):
        evaluate(gt, broken(sub, tok, detection_score=math.nan))
    # NaN velocity is allowed (the devkit allows it too)
    evaluate(gt, broken(sub, tok, velocity=[math.nan, math.nan]))


def test_wrong_field_width_and_size(case):
    gt, sub, tok = case
    with pytest.raises(ValueError, match="field 'rotation' must have 4 values"):
        evaluate(gt, broken(sub, tok, rotation=[1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="size <= 0"):
        evaluate(gt, broken(sub, tok, size=[1.0, 0.0, 1.0]))


def test_more_than_500_boxes(case):
    gt, sub, tok = case
    sub = copy.deepcopy(sub)
    sub["results"][tok] = [sub["results"][tok][0]] * 501
    with pytest.raises(ValueError, match=f"sample {tok} has 501 boxes; at most 500"):
        evaluate(gt, sub)


def test_sample_set_differs(case):
    gt, sub, tok = case
    sub = copy.deepcopy(sub)
    del sub["results"][tok]
    with pytest.raises(ValueError, match="sample set differs from the ground truth: 1 missing"):
        evaluate(gt, sub)
    sub = copy.deepcopy(case[1])
    sub["results"]["stranger"] = []
    with pytest.raises(ValueError, match="1 not in the GT"):
        evaluate(gt, sub)


def test_custom_split_missing_sample(case):
    gt, sub, tok = case
    gt = dict(gt, meta={"custom_split": True})
    sub = copy.deepcopy(sub)
    del sub["results"][tok]
    with pytest.raises(ValueError, match="sample\\(s\\) of the split are missing"):
        evaluate(gt, sub)


def test_box_under_wrong_sample(case):
    gt, sub, tok = case
    with pytest.raises(ValueError, match="listed under sample .* but its sample_token"):
        evaluate(gt, broken(sub, tok, sample_token="elsewhere"))


def test_gt_json_problems(case):
    gt, _, tok = case
    with pytest.raises(ValueError, match="missing top-level key 'samples'"):
        load_gt({"meta": {}, "results": gt["results"]})
    bad = copy.deepcopy(gt)
    del bad["samples"][tok]
    with pytest.raises(ValueError, match=f"samples section misses token {tok}"):
        load_gt(bad)
    with pytest.raises(FileNotFoundError, match="nope.json: file not found"):
        load_gt("nope.json")


def test_cli_reports_bad_input(tmp_path, case, capsys):
    gt, sub, tok = case
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "r.json").write_text(json.dumps(broken(sub, tok, detection_name="tram")))
    rc = eval_main(["--results", str(tmp_path / "r.json"), "--gt", str(tmp_path / "gt.json"),
                    "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "r.json" in err and "tram" in err
    assert not (tmp_path / "o" / "metrics_summary.json").exists()
