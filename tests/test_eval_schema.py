"""The typed fast path of the metric's file reader (`msf3d_minimal.eval.schema`): it reads a
file into exactly what the generic reader makes of it, and any file it does not describe goes to
the generic reader, whose errors name the bad box."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from msf3d_minimal.eval import io, load_gt, load_submission, schema
from msf3d_minimal.eval.cases import random_case

FIELDS = ("sample", "translation", "size", "rotation", "velocity", "label", "score", "attr",
          "num_pts")  # fmt: skip


def same_boxes(a, b) -> bool:
    return a.tokens == b.tokens and all(
        np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
        and getattr(a, f).dtype == getattr(b, f).dtype
        for f in FIELDS
    )


@pytest.fixture
def no_generic(monkeypatch):
    """Make the generic (orjson / json) reader fail: only the typed path can read a file."""

    def fail(*args, **kwargs):
        raise AssertionError("the generic reader was used")

    monkeypatch.setattr(io, "read_json", fail)


@pytest.mark.parametrize("custom", [False, True])
def test_typed_read_equals_generic_read(tmp_path, no_generic, custom):
    gt, sub = random_case(7, num_samples=9, custom_split=custom)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if len(v) >= 3)
    sub["results"][tok][0]["num_pts"] = 0  # some predictions carry num_pts
    sub["results"][tok][1]["extra_field"] = "ignored"
    sub["results"][tok][2]["translation"] = [1, 2, 3]  # JSON ints where floats belong
    (tmp_path / "gt.json").write_text(json.dumps(gt))  # bare NaN velocities, as written
    (tmp_path / "sub.json").write_text(json.dumps(sub, indent=2))
    assert "NaN" in (tmp_path / "gt.json").read_text()
    g_file, g_dict = load_gt(tmp_path / "gt.json"), load_gt(gt)
    assert same_boxes(g_file.boxes, g_dict.boxes) and same_boxes(g_file.racks, g_dict.racks)
    assert np.array_equal(g_file.ego, g_dict.ego) and g_file.meta == g_dict.meta
    (p_file, m_file), (p_dict, m_dict) = load_submission(tmp_path / "sub.json", g_dict), \
        load_submission(sub, g_dict)  # fmt: skip
    assert same_boxes(p_file, p_dict) and m_file == m_dict
    assert p_file.num_pts.max() == 0 and (p_file.num_pts >= -1).all()


def first_row(sub: dict, tok: str) -> int:
    """Row of box 0 of sample ``tok`` in a submission read in file order."""
    tokens = list(sub["results"])
    return sum(len(sub["results"][t]) for t in tokens[: tokens.index(tok)])


def test_null_velocity_is_nan_on_both_paths(tmp_path, no_generic):
    gt, sub = random_case(3, num_samples=4, pred_nan_velocity=0.0)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if v)
    sub["results"][tok][0]["velocity"] = [None, 1.0]
    (tmp_path / "sub.json").write_text(json.dumps(sub))
    g = load_gt(gt)
    boxes, _ = load_submission(tmp_path / "sub.json", g)
    assert same_boxes(boxes, load_submission(sub, g)[0])
    row = first_row(sub, tok)
    assert math.isnan(boxes.velocity[row, 0]) and boxes.velocity[row, 1] == 1.0
    assert np.isnan(boxes.velocity).sum() == 1


@pytest.mark.parametrize(
    "change",
    [
        {"num_pts": 5.0},  # a float num_pts: not the typed path's int
        {"translation": [1.0, 2.0, None]},  # null outside a velocity
        {"detection_name": "spaceship"},
        {"size": [1.0, 1.0]},
        {"detection_score": True},
    ],
)
def test_files_the_types_reject_are_read_generically(tmp_path, change):
    gt, sub = random_case(5, num_samples=4)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if v)
    sub["results"][tok][0].update(change)
    path = tmp_path / "sub.json"
    path.write_text(json.dumps(sub))
    assert schema.decode(path, schema.Submission) is None
    g = load_gt(gt)
    try:
        expected = load_submission(sub, g)
    except ValueError as err:  # the same error from the file, naming the same box
        with pytest.raises(ValueError) as from_file:
            load_submission(path, g)
        assert str(from_file.value).replace(str(path), "submission") == str(err)
        return
    assert same_boxes(load_submission(path, g)[0], expected[0])


def test_bare_nan_inside_a_string_is_not_taken_for_a_number(tmp_path):
    gt, _ = random_case(2, num_samples=3)
    gt = {**gt, "meta": {**gt["meta"], "note": "NaN inside a string"}}
    (tmp_path / "gt.json").write_text(json.dumps(gt))  # bare NaN velocities too
    assert schema.decode(tmp_path / "gt.json", schema.GTFile) is None  # -> the generic reader
    g = load_gt(tmp_path / "gt.json")
    assert g.meta["note"] == "NaN inside a string" and same_boxes(g.boxes, load_gt(gt).boxes)


def test_out_of_range_num_pts_is_named(tmp_path):
    gt, sub = random_case(5, num_samples=3)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if v)
    sub["results"][tok][0]["num_pts"] = 10**30
    (tmp_path / "sub.json").write_text(json.dumps(sub))
    with pytest.raises(ValueError, match=f"box 0 of sample {tok} field 'num_pts' is out of range"):
        load_submission(tmp_path / "sub.json", load_gt(gt))


def test_unreadable_files_decode_to_none(tmp_path):
    (tmp_path / "empty.json").write_bytes(b"")
    (tmp_path / "list.json").write_text("[1, 2]")
    for name in ("empty.json", "list.json", "missing.json"):
        assert schema.decode(tmp_path / name, schema.Submission) is None
