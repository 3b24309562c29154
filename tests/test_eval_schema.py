"""The typed fast path of the metric's file reader (`msf3d_minimal.eval.schema`): it reads a
file into exactly what the generic reader makes of it, and any file it does not describe goes to
the generic reader, whose errors name the bad box."""

from __future__ import annotations

import copy
import json
import math
import os
import re

import numpy as np
import pytest

from msf3d_minimal.eval import io, load_gt, load_submission, schema
from msf3d_minimal.eval.cases import random_case
from msf3d_minimal.utils import map_forked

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


@pytest.fixture(params=["one process", "two processes"])
def processes(request, monkeypatch):
    """Read submission files in one process, or (a size limit of 0 bytes) in two; returns the
    mode and the list of what each two-process reading gave (None: it fell back)."""
    reads = []
    if request.param == "two processes":
        monkeypatch.setattr(io, "TWO_CORES_FROM_BYTES", 0)
        real = io._read_on_two_cores
        monkeypatch.setattr(
            io, "_read_on_two_cores", lambda *a: reads.append(real(*a)) or reads[-1]
        )
    return request.param, reads


def read_by_two(processes) -> bool:
    """Whether every file was read by two processes (none fell back) in that mode."""
    mode, reads = processes
    return mode == "one process" or (len(reads) > 0 and all(r is not None for r in reads))


def fell_back(processes) -> bool:
    mode, reads = processes
    return mode == "one process" or (len(reads) > 0 and all(r is None for r in reads))


@pytest.mark.parametrize("custom", [False, True])
def test_typed_read_equals_generic_read(tmp_path, no_generic, custom, processes):
    gt, sub = random_case(7, num_samples=9, custom_split=custom)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if len(v) >= 3)
    sub["results"][tok][0]["num_pts"] = 0  # some predictions carry num_pts
    sub["results"][tok][1]["extra_field"] = "ignored"
    sub["results"][tok][2]["translation"] = [1, 2, 3]  # JSON ints where floats belong
    (tmp_path / "gt.json").write_text(json.dumps(gt))  # bare NaN velocities, as written
    text = json.dumps(sub, indent=2)
    if processes[0] == "two processes":  # (strict JSON: a null velocity is NaN too)
        text = text.replace("NaN", "null")
    (tmp_path / "sub.json").write_text(text)
    assert "NaN" in (tmp_path / "gt.json").read_text()
    g_file, g_dict = load_gt(tmp_path / "gt.json"), load_gt(gt)
    assert same_boxes(g_file.boxes, g_dict.boxes) and same_boxes(g_file.racks, g_dict.racks)
    assert np.array_equal(g_file.ego, g_dict.ego) and g_file.meta == g_dict.meta
    (p_file, m_file), (p_dict, m_dict) = load_submission(tmp_path / "sub.json", g_dict), \
        load_submission(sub, g_dict)  # fmt: skip
    assert same_boxes(p_file, p_dict) and m_file == m_dict
    assert p_file.num_pts.max() == 0 and (p_file.num_pts >= -1).all()
    # (a custom split's file has a sample outside the split: read by one process)
    assert fell_back(processes) if custom else read_by_two(processes)


def first_row(sub: dict, tok: str) -> int:
    """Row of box 0 of sample ``tok`` in a submission read in file order."""
    tokens = list(sub["results"])
    return sum(len(sub["results"][t]) for t in tokens[: tokens.index(tok)])


def test_null_velocity_is_nan_on_both_paths(tmp_path, no_generic, processes):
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
    assert np.isnan(boxes.velocity).sum() == 1 and read_by_two(processes)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"num_pts": 5.0}, "field 'num_pts' must be an integer"),
        ({"translation": [1.0, 2.0, None]}, "has a non-finite 'translation'"),
        ({"translation": [1.0, "2", 3.0]}, "field 'translation' is not numeric"),
        ({"translation": "123"}, "field 'translation' must have 3 values"),
        ({"detection_name": "spaceship"}, "has unknown detection_name 'spaceship'"),
        ({"size": [1.0, 1.0]}, "field 'size' must have 3 values"),
        ({"detection_score": True}, "field 'detection_score' is not numeric"),
        ({"detection_score": "0.25"}, "field 'detection_score' is not numeric"),
    ],
)
def test_files_the_types_reject_get_the_generic_readers_error(tmp_path, change, message, processes):
    gt, sub = random_case(5, num_samples=4, pred_nan_velocity=0.0)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if v)
    sub["results"][tok][0].update(change)
    path = tmp_path / "sub.json"
    path.write_text(json.dumps(sub))
    assert schema.decode(path, schema.Submission) is None
    g = load_gt(gt)
    with pytest.raises(ValueError, match=re.escape(f"box 0 of sample {tok} {message}")) as d:
        load_submission(sub, g)
    with pytest.raises(ValueError) as f:  # the same error from the file
        load_submission(path, g)
    assert str(f.value).replace(str(path), "submission") == str(d.value) and fell_back(processes)


def test_gt_file_with_a_bad_value_gets_the_generic_readers_error(tmp_path):
    gt, _ = random_case(4, num_samples=3)
    gt = copy.deepcopy(gt)
    tok = next(t for t, v in gt["results"].items() if v)
    gt["results"][tok][0]["size"] = [1.0, 0.0, 1.0]  # well typed, a bad value
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    assert schema.decode(tmp_path / "gt.json", schema.GTFile) is not None
    with pytest.raises(ValueError, match=f"box 0 of sample {tok} has size <= 0"):
        load_gt(tmp_path / "gt.json")


def test_deeply_nested_meta_is_a_clear_error(tmp_path):
    gt, sub = random_case(5, num_samples=3)
    text = json.dumps(sub).replace('"meta": {', '"meta": {"deep": ' + "[" * 100_000 + "]" * 100_000 + ", ", 1)  # fmt: skip
    (tmp_path / "sub.json").write_text(text)
    with pytest.raises(ValueError, match="not valid JSON"):
        load_submission(tmp_path / "sub.json", load_gt(gt))


def test_bare_nan_inside_a_string_is_not_taken_for_a_number(tmp_path):
    gt, _ = random_case(2, num_samples=3)
    gt = {**gt, "meta": {**gt["meta"], "note": "NaN inside a string"}}
    (tmp_path / "gt.json").write_text(json.dumps(gt))  # bare NaN velocities too
    assert schema.decode(tmp_path / "gt.json", schema.GTFile) is None  # -> the generic reader
    g = load_gt(tmp_path / "gt.json")
    assert g.meta["note"] == "NaN inside a string" and same_boxes(g.boxes, load_gt(gt).boxes)


def test_out_of_range_num_pts_is_named(tmp_path, processes):
    gt, sub = random_case(5, num_samples=3, pred_nan_velocity=0.0)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if v)
    sub["results"][tok][0]["num_pts"] = 10**30
    (tmp_path / "sub.json").write_text(json.dumps(sub))
    with pytest.raises(ValueError, match=f"box 0 of sample {tok} field 'num_pts' is out of range"):
        load_submission(tmp_path / "sub.json", load_gt(gt))
    assert fell_back(processes)


def two_process_case(tmp_path, monkeypatch, num_samples: int):
    """(GT dict, submission dict, its file) of a case read by two processes whatever its size."""
    gt, sub = random_case(6, num_samples=num_samples, pred_nan_velocity=0.0)  # (strict JSON)
    (tmp_path / "sub.json").write_text(json.dumps(sub))
    monkeypatch.setattr(io, "TWO_CORES_FROM_BYTES", 0)
    return gt, sub, tmp_path / "sub.json"


def test_two_processes_read_one_half_each(tmp_path, monkeypatch, no_generic):
    gt, sub, path = two_process_case(tmp_path, monkeypatch, num_samples=40)
    calls = []

    def spy(fn, halves):
        out = map_forked(fn, halves)
        calls.append((halves, out))
        return out

    monkeypatch.setattr(io, "map_forked", spy)
    g = load_gt(gt)
    boxes, meta = load_submission(path, g)
    [(halves, out)] = calls
    assert halves[0] + halves[1] == list(sub["results"]) and min(map(len, halves)) >= 15
    assert [len(h.tokens) for h in out] == [len(h) for h in halves]
    assert same_boxes(boxes, load_submission(sub, g)[0]) and meta == sub["meta"]


@pytest.mark.parametrize("extra_sample", [False, True])
def test_box_limit_is_checked_on_both_paths(tmp_path, processes, extra_sample):
    gt, sub = random_case(6, num_samples=3, pred_nan_velocity=0.0)
    sub = copy.deepcopy(sub)
    tok = next(t for t, v in sub["results"].items() if v)
    sub["results"][tok] = sub["results"][tok][:1] * 501
    if extra_sample:  # (then the sample set is wrong too: the box limit is said first)
        sub["results"]["not_in_gt"] = []
    (tmp_path / "sub.json").write_text(json.dumps(sub))
    with pytest.raises(ValueError, match=f"sample {tok} has 501 boxes; at most 500"):
        load_submission(tmp_path / "sub.json", load_gt(gt))
    assert fell_back(processes)


def test_a_dead_child_process_means_one_process_reads(tmp_path, monkeypatch, no_generic):
    gt, sub, path = two_process_case(tmp_path, monkeypatch, num_samples=6)
    parent, real = os.getpid(), io._read_in_chunks

    def die_in_child(*args, **kwargs):
        if os.getpid() != parent:
            os._exit(3)
        return real(*args, **kwargs)

    monkeypatch.setattr(io, "_read_in_chunks", die_in_child)
    g = load_gt(gt)
    assert io._read_on_two_cores(path, g) is None
    assert same_boxes(load_submission(path, g)[0], load_submission(sub, g)[0])


def test_two_processes_with_one_sample(tmp_path, monkeypatch, no_generic):
    gt, sub, path = two_process_case(tmp_path, monkeypatch, num_samples=1)
    g = load_gt(gt)
    assert same_boxes(load_submission(path, g)[0], load_submission(sub, g)[0])


def test_submission_with_bare_nan_is_read_when_two_processes_would_be_used(
    tmp_path, monkeypatch, no_generic
):
    gt, sub = random_case(3, num_samples=4, pred_nan_velocity=0.5)
    (tmp_path / "sub.json").write_text(json.dumps(sub))  # bare NaN: not strict JSON
    assert "NaN" in (tmp_path / "sub.json").read_text()
    assert schema.lazy_submission(tmp_path / "sub.json") is None  # -> one process, NaN as null
    monkeypatch.setattr(io, "TWO_CORES_FROM_BYTES", 0)
    g = load_gt(gt)
    assert same_boxes(load_submission(tmp_path / "sub.json", g)[0], load_submission(sub, g)[0])


def test_unreadable_files_decode_to_none(tmp_path):
    (tmp_path / "empty.json").write_bytes(b"")
    (tmp_path / "list.json").write_text("[1, 2]")
    for name in ("empty.json", "list.json", "missing.json"):
        assert schema.decode(tmp_path / name, schema.Submission) is None
        assert schema.lazy_submission(tmp_path / name) is None
    assert schema.decode_predictions({"t": b'[{"sample_token": "t"}]'}, ["t"]) is None
