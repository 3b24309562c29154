"""The metric's inputs and outputs: no torch on import, the JSON reader (orjson, NaN fallback)."""

from __future__ import annotations

import copy
import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from msf3d_minimal.eval import evaluate, load_gt, load_submission
from msf3d_minimal.eval.cases import random_case


def _run(code: str) -> str:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          timeout=120, check=True)  # fmt: skip
    return proc.stdout.strip()


def test_eval_imports_without_torch():
    # the metric needs numpy only; importing torch would cost ~1 s of every CLI run
    code = ("import sys, msf3d_minimal.eval, msf3d_minimal.eval.__main__, msf3d_minimal.eval.cases,"
            " msf3d_minimal.__main__;"
            "print('torch' in sys.modules)")  # fmt: skip
    assert _run(code) == "False"


def test_package_root_names_load_lazily():
    code = ("import sys, msf3d_minimal as m; before = 'msf3d_minimal.utils' in sys.modules;"
            "print(before, m.CLASSES[0], callable(m.seed_everything), 'seed_everything' in dir(m))")  # fmt: skip
    assert _run(code) == "False car True True"


def test_read_json_nan_falls_back_to_python_json(tmp_path, monkeypatch):
    from msf3d_minimal import utils  # the one JSON reader; eval.io.read_json is the same
    from msf3d_minimal.eval import io

    assert io.read_json is utils.read_json
    gt, sub = random_case(3, num_samples=6, pred_nan_velocity=0.0)
    text = json.dumps(gt)
    assert "NaN" in text  # GT velocities
    (tmp_path / "gt.json").write_text(text)
    (tmp_path / "odd.json").write_text('{"v": [1.5, NaN, -Infinity, Infinity]}')
    v = io.read_json(tmp_path / "odd.json")["v"]
    assert v[0] == 1.5 and math.isnan(v[1]) and v[2] == -math.inf and v[3] == math.inf
    a, b = load_gt(tmp_path / "gt.json"), load_gt(gt)
    assert np.array_equal(a.boxes.velocity, b.boxes.velocity, equal_nan=True)
    assert np.isnan(a.boxes.velocity).any()
    # a file without NaN never reaches Python's json (orjson reads it)
    (tmp_path / "sub.json").write_text(json.dumps(sub))
    monkeypatch.setattr(utils, "json", None)
    assert io.read_json(tmp_path / "sub.json") == sub
    with pytest.raises(AttributeError):  # the NaN file does
        io.read_json(tmp_path / "gt.json")


@pytest.mark.parametrize("text", ['{"a": [1, }', '{"a": NaN, }', '{"a": nan}', "\xff", ""])
def test_read_json_invalid_names_file(tmp_path, text):
    from msf3d_minimal.eval.io import read_json

    (tmp_path / "bad.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        read_json(tmp_path / "bad.json")


def _case():
    gt, sub = random_case(11, num_samples=5, max_gt=6)
    tok = next(t for t, v in sub["results"].items() if len(v) >= 3)
    return gt, copy.deepcopy(sub), tok


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("translation", "abc", "box 2 of sample {tok} field 'translation' must have 3 values"),
        (
            "translation",
            [1.0, "x", 2.0],
            "box 2 of sample {tok} field 'translation' is not numeric",
        ),
        ("velocity", [1.0, "fast"], "box 2 of sample {tok} field 'velocity' is not numeric"),
        ("detection_score", "high", "box 2 of sample {tok} field 'detection_score' is not numeric"),
        ("detection_score", [0.5], "box 2 of sample {tok} field 'detection_score' must be one"),
        ("size", [1.0, -1.0, 1.0], "box 2 of sample {tok} has size <= 0"),
        (
            "rotation",
            [1.0, 0.0, math.inf, 0.0],
            "box 2 of sample {tok} has a non-finite 'rotation'",
        ),
        ("attribute_name", None, "box 2 of sample {tok} has unknown attribute_name None"),
    ],
)
def test_bad_box_is_named_by_its_place_in_the_sample(field, value, message):
    gt, sub, tok = _case()
    sub["results"][tok][2][field] = value
    with pytest.raises(ValueError, match=re.escape(message.format(tok=tok))):
        evaluate(gt, sub)


def test_box_not_an_object_and_bad_rack():
    gt, sub, tok = _case()
    sub["results"][tok][1] = [1, 2, 3]
    with pytest.raises(ValueError, match=f"box 1 of sample {tok} is not an object"):
        evaluate(gt, sub)
    gt = copy.deepcopy(gt)
    gt["samples"][tok]["bike_racks"] = [
        {"translation": [0.0, 0.0, 0.0], "size": [1.0, 1.0, 1.0], "rotation": [1.0, 0.0, 0.0, 0.0]},
        {"translation": [0.0, 0.0], "size": [1.0, 1.0, 1.0], "rotation": [1.0, 0.0, 0.0, 0.0]},
    ]
    with pytest.raises(ValueError, match="bike_racks: rack 1 field 'translation' must have 3"):
        load_gt(gt)


def test_prediction_num_pts_is_read_where_given():
    gt, sub, tok = _case()
    sub["results"][tok][0]["num_pts"] = 0  # the official filter then drops this prediction
    sub["results"][tok][2]["num_pts"] = 7
    g = load_gt(gt)
    boxes, _ = load_submission(sub, g)
    row = sum(
        len(sub["results"][t]) for t in list(sub["results"])[: list(sub["results"]).index(tok)]
    )
    assert boxes.num_pts[row] == 0 and boxes.num_pts[row + 2] == 7
    assert (np.delete(boxes.num_pts, [row, row + 2]) == -1).all()
    sub["results"][tok][2]["num_pts"] = "many"
    with pytest.raises(ValueError, match=f"box 2 of sample {tok} field 'num_pts' is not numeric"):
        load_submission(sub, g)


@pytest.mark.parametrize(
    "obj",
    [
        {"a": [1.5, 2.0, 1e-05], "b": np.float64(0.25), "c": np.arange(3), "d": (1, np.int64(2))},
        {"label_tp_errors": {"barrier": {"attr_err": math.nan}}, "x": [math.inf, -math.inf]},
        {"meta": {"use_map": None}, "s": "null"},
        {1: "int key"},
    ],
)
def test_dumps_writes_what_python_json_writes(obj):
    from msf3d_minimal.eval.io import dumps

    text = dumps(obj)
    ref = json.dumps(obj, indent=2, default=lambda x: x.tolist())
    assert text.startswith("{\n  ")  # indent 2, as the devkit's files
    assert json.dumps(json.loads(text)) == json.dumps(json.loads(ref))  # NaN stays a bare NaN
