"""Submission export: frame conversion, attributes from speed, fields, limits, atomic write."""

import json
import math

import numpy as np
import pytest
import torch

from msf3d_minimal.eval.export import (
    attribute_from_speed,
    build_submission,
    sample_to_boxes,
    submission_meta,
    write_submission,
)
from msf3d_minimal.geometry import boxes_global_to_lidar, transform_matrix, yaw_to_quat

LIDAR2EGO = transform_matrix([0.94371, 0.0, 1.84023], [0.70780, -0.00649, 0.01065, -0.70631])
EGO2GLOBAL = transform_matrix([411.3, 1180.9, 0.0], list(yaw_to_quat(np.array([0.7]))[0]))


def _boxes(n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    b = torch.rand(n, 9, generator=g)
    b[:, :2] = b[:, :2] * 80 - 40
    b[:, 3:6] = b[:, 3:6] * 4 + 0.5
    b[:, 6] = b[:, 6] * 6 - 3
    b[:, 7:9] = b[:, 7:9] * 10 - 5
    return b


def test_box_fields_and_round_trip_to_lidar():
    b = _boxes()
    out = sample_to_boxes(
        "tok", b, torch.linspace(0.9, 0.1, 5), torch.arange(5), LIDAR2EGO, EGO2GLOBAL
    )
    keys = {"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
            "detection_score", "attribute_name"}  # fmt: skip
    assert all(set(o) == keys for o in out)
    assert [o["detection_name"] for o in out] == ["car", "truck", "bus", "trailer",
                                                  "construction_vehicle"]  # fmt: skip
    back = boxes_global_to_lidar(
        [o["translation"] for o in out], [o["size"] for o in out], [o["rotation"] for o in out],
        [o["velocity"] for o in out], LIDAR2EGO, EGO2GLOBAL,
    )  # fmt: skip
    np.testing.assert_allclose(back[:, :6], b[:, :6].double().numpy(), atol=1e-4)
    dyaw = (back[:, 6] - b[:, 6].double().numpy() + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(dyaw, 0, atol=1e-4)
    # velocity keeps x-y only after the 3-D rotation (as the devkit), and LIDAR_TOP is tilted
    # by a fraction of a degree, so the round trip is close but not exact
    np.testing.assert_allclose(back[:, 7:9], b[:, 7:9].double().numpy(), atol=1e-2)
    sp = [math.hypot(*o["velocity"]) for o in out]
    np.testing.assert_allclose(sp, b[:, 7:9].norm(dim=1).numpy(), rtol=1e-3)


@pytest.mark.parametrize(
    "name, moving, still",
    [
        ("car", "vehicle.moving", "vehicle.parked"),
        ("truck", "vehicle.moving", "vehicle.parked"),
        ("bus", "vehicle.moving", "vehicle.stopped"),
        ("trailer", "vehicle.moving", "vehicle.parked"),
        ("construction_vehicle", "vehicle.moving", "vehicle.parked"),
        ("pedestrian", "pedestrian.moving", "pedestrian.standing"),
        ("motorcycle", "cycle.with_rider", "cycle.without_rider"),
        ("bicycle", "cycle.with_rider", "cycle.without_rider"),
        ("traffic_cone", "", ""),
        ("barrier", "", ""),
    ],
)
def test_attribute_from_speed(name, moving, still):
    assert attribute_from_speed(name, 0.3, 0.0) == moving
    assert attribute_from_speed(name, 0.1, 0.1) == still  # 0.141 m/s
    assert attribute_from_speed(name, 0.2, 0.0) == still  # threshold is strict


def test_meta_and_build_submission(tmp_path):
    assert submission_meta("camera") == {"use_camera": True, "use_lidar": False,
                                         "use_radar": False, "use_map": False,
                                         "use_external": False}  # fmt: skip
    assert submission_meta("fusion")["use_lidar"] and submission_meta("fusion")["use_camera"]
    entry = dict(sample_token="a", boxes=_boxes(3), scores=torch.rand(3), labels=torch.tensor([0, 5, 9]),
                 lidar2ego=LIDAR2EGO, ego2global=EGO2GLOBAL)  # fmt: skip
    empty = dict(entry, sample_token="b", boxes=torch.zeros(0, 9), scores=torch.zeros(0),
                 labels=torch.zeros(0, dtype=torch.long))  # fmt: skip
    sub = build_submission([entry, empty], "lidar")
    assert list(sub["results"]) == ["a", "b"] and sub["results"]["b"] == []
    path = write_submission(tmp_path / "out" / "results.json", sub)
    assert json.loads(path.read_text()) == json.loads(json.dumps(sub))
    assert [p.name for p in path.parent.iterdir()] == ["results.json"]  # no temp file left
    with pytest.raises(ValueError, match="twice"):
        build_submission([entry, entry], "lidar")


def test_errors():
    b = _boxes(501)
    with pytest.raises(ValueError, match="500"):
        sample_to_boxes(
            "t", b, torch.rand(501), torch.zeros(501, dtype=torch.long), LIDAR2EGO, EGO2GLOBAL
        )
    with pytest.raises(ValueError, match="labels"):
        sample_to_boxes("t", _boxes(1), torch.rand(1), torch.tensor([10]), LIDAR2EGO, EGO2GLOBAL)
    with pytest.raises(ValueError, match="boxes"):
        sample_to_boxes(
            "t", torch.zeros(2, 7), torch.rand(2), torch.zeros(2), LIDAR2EGO, EGO2GLOBAL
        )
    with pytest.raises(ValueError, match="unknown detection class"):
        attribute_from_speed("animal", 0, 0)
    with pytest.raises(KeyError, match="lidar2ego"):
        build_submission([{"sample_token": "x", "boxes": [], "scores": [], "labels": []}], "fusion")


def test_accepted_by_the_submission_loader(tmp_path):
    """The written file loads with the project's metric loader (eval.io)."""
    io = pytest.importorskip("msf3d_minimal.eval.io")
    entry = dict(sample_token="a", boxes=_boxes(4), scores=torch.rand(4), labels=torch.arange(4) * 2,
                 lidar2ego=LIDAR2EGO, ego2global=EGO2GLOBAL)  # fmt: skip
    sub = build_submission([entry], "fusion")
    gt_box = {**sub["results"]["a"][0], "num_pts": 5}
    gt_box.pop("detection_score")
    gt = {"meta": {}, "results": {"a": [gt_box]},
          "samples": {"a": {"ego_translation": [411.3, 1180.9, 0.0], "bike_racks": []}}}  # fmt: skip
    boxes, meta = io.load_submission(sub, io.load_gt(gt))
    assert meta == sub["meta"]
