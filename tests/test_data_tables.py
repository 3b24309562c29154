"""Tables, token index, clear errors on bad databases, instance velocity, splits."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_data_fixture import VERSION, write_tiny_nuscenes

from msf3d_minimal.constants import CLASSES
from msf3d_minimal.data import TABLES, NuScenesTables
from msf3d_minimal.data.splits import OFFICIAL_SPLITS, split_sample_tokens


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tables")
    write_tiny_nuscenes(root, scenes=2, samples_per_scene=3)
    return root


def _edit(root, table, fn):
    path = root / VERSION / f"{table}.json"
    records = json.loads(path.read_text())
    fn(records)
    path.write_text(json.dumps(records))


def _copy(root, tmp_path):
    import shutil

    shutil.copytree(root / VERSION, tmp_path / VERSION)
    return tmp_path


def test_all_tables_indexed_and_decorated(root):
    t = NuScenesTables(root, VERSION)
    assert len(TABLES) == 13
    for name in TABLES:
        for rec in t.table(name):
            assert t.get(name, rec["token"]) is rec
    sample = t.table("sample")[0]
    assert set(sample["data"]) == {
        "LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT",
        "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
    }  # fmt: skip
    assert len(sample["anns"]) == 7
    ann = t.get("sample_annotation", sample["anns"][0])
    assert ann["category_name"] == "vehicle.car"
    assert t.class_name(ann["token"]) == "car"
    assert t.attribute_name(ann["token"]) == "vehicle.moving"
    names = {t.class_name(a) for a in sample["anns"]}
    assert None in names and names - {None} <= set(CLASSES)  # 'animal' is ignored
    sd = t.get("sample_data", sample["data"]["CAM_FRONT"])
    assert sd["channel"] == "CAM_FRONT" and sd["sensor_modality"] == "camera"
    scene = t.table("scene")[0]
    assert t.scene_samples(scene["token"])[0] == scene["first_sample_token"]
    assert len(t.scene_samples(scene["token"])) == 3


def test_get_unknown_token_or_table(root):
    t = NuScenesTables(root, VERSION)
    with pytest.raises(KeyError, match="'nope' not found in nuScenes table 'sample'"):
        t.get("sample", "nope")
    with pytest.raises(KeyError, match="unknown nuScenes table 'samples'"):
        t.table("samples")


def test_missing_table_or_version(root, tmp_path):
    _copy(root, tmp_path)
    (tmp_path / VERSION / "visibility.json").unlink()
    with pytest.raises(FileNotFoundError, match="table 'visibility' is missing: .*visibility.json"):
        NuScenesTables(tmp_path, VERSION)
    with pytest.raises(FileNotFoundError, match="version folder not found: .*v1.0-nope"):
        NuScenesTables(tmp_path, "v1.0-nope")


def test_malformed_table(root, tmp_path):
    _copy(root, tmp_path)
    (tmp_path / VERSION / "log.json").write_text("{not json")
    with pytest.raises(ValueError, match="'log' is not valid JSON"):
        NuScenesTables(tmp_path, VERSION)
    (tmp_path / VERSION / "log.json").write_text('[{"name": 1}]')
    with pytest.raises(ValueError, match="record 0 of nuScenes table 'log' has no 'token'"):
        NuScenesTables(tmp_path, VERSION)


@pytest.mark.parametrize(
    "table, field",
    [
        ("sample_annotation", "instance_token"),
        ("sample_data", "calibrated_sensor_token"),
        ("sample", "next"),
        ("instance", "category_token"),
    ],
)
def test_dangling_token(root, tmp_path, table, field):
    _copy(root, tmp_path)

    def corrupt(records):
        records[-1][field] = "deadbeef"

    _edit(tmp_path, table, corrupt)
    with pytest.raises(KeyError, match=rf"dangling token: {table}\[.*\]\.{field} = 'deadbeef'"):
        NuScenesTables(tmp_path, VERSION)


def test_dangling_attribute_and_unmapped_log(root, tmp_path):
    _copy(root, tmp_path)
    _edit(tmp_path, "sample_annotation", lambda r: r[0].update(attribute_tokens=["zzz"]))
    with pytest.raises(KeyError, match="attribute_tokens contains 'zzz'"):
        NuScenesTables(tmp_path, VERSION)
    _copy(root, tmp_path / "b")
    _edit(tmp_path / "b", "map", lambda r: r[0].update(log_tokens=[]))
    with pytest.raises(KeyError, match="is not listed in any map's log_tokens"):
        NuScenesTables(tmp_path / "b", VERSION)


def test_missing_field_is_named(root, tmp_path):
    _copy(root, tmp_path)
    _edit(tmp_path, "sample_data", lambda r: r[3].pop("ego_pose_token"))
    with pytest.raises(KeyError, match="of table 'sample_data' lacks field 'ego_pose_token'"):
        NuScenesTables(tmp_path, VERSION)


def _devkit_box_velocity(t, ann_token, max_time_diff=1.5):
    """Independent transcription of the devkit rule, for the time-gap cases."""
    cur = t.get("sample_annotation", ann_token)
    if not cur["prev"] and not cur["next"]:
        return np.full(3, np.nan)
    first = t.get("sample_annotation", cur["prev"]) if cur["prev"] else cur
    last = t.get("sample_annotation", cur["next"]) if cur["next"] else cur
    dt = (
        1e-6 * t.get("sample", last["sample_token"])["timestamp"]
        - 1e-6 * t.get("sample", first["sample_token"])["timestamp"]
    )
    limit = max_time_diff * (2 if cur["prev"] and cur["next"] else 1)
    return (
        np.full(3, np.nan)
        if dt > limit
        else (np.subtract(last["translation"], first["translation"]) / dt)
    )


def test_instance_velocity(root):
    t = NuScenesTables(root, VERSION)
    scene = t.table("scene")[0]
    samples = t.scene_samples(scene["token"])
    mid = t.get("sample", samples[1])
    cars = [a for a in mid["anns"] if t.class_name(a) == "car"]
    moving, parked = cars  # the first car of OBJECTS moves at (6, 0.5) m/s, the second is parked
    assert np.allclose(t.instance_velocity(parked), 0.0)
    v = t.instance_velocity(moving)
    assert np.isclose(np.linalg.norm(v[:2]), np.hypot(6.0, 0.5))
    assert np.isclose(v[2], 0.0)
    # centered difference: (next - prev) / 1.0 s
    ann = t.get("sample_annotation", moving)
    p, n = t.get("sample_annotation", ann["prev"]), t.get("sample_annotation", ann["next"])
    assert np.allclose(v, (np.array(n["translation"]) - p["translation"]) / 1.0)
    # a single annotation (the truck) -> NaN
    first = t.get("sample", samples[0])
    truck = [
        a
        for a in first["anns"]
        if t.get("sample_annotation", a)["category_name"] == "vehicle.truck"
    ]
    assert np.isnan(t.instance_velocity(truck[0])).all()
    assert np.allclose(t.instance_velocity(moving), _devkit_box_velocity(t, moving))


def test_instance_velocity_time_gap_rule(root, tmp_path):
    """NaN past 1.5 s for one-sided differences, 3.0 s for centered ones (devkit rule)."""
    _copy(root, tmp_path)
    t0 = json.loads((tmp_path / VERSION / "sample.json").read_text())
    scene0 = [s for s in t0 if s["scene_token"] == t0[0]["scene_token"]]
    # spread samples: 0 -> 1 by 1.6 s, 1 -> 2 by 1.3 s (centered 2.9 s: valid; one-sided 0->1: NaN)
    gaps = {scene0[1]["token"]: 1_600_000, scene0[2]["token"]: 2_900_000}

    def spread(records):
        for r in records:
            if r["token"] in gaps:
                r["timestamp"] = scene0[0]["timestamp"] + gaps[r["token"]]

    _edit(tmp_path, "sample", spread)
    t = NuScenesTables(tmp_path, VERSION)
    car = lambda s: next(a for a in t.get("sample", s["token"])["anns"] if t.class_name(a) == "car")  # noqa: E731
    v_first = t.instance_velocity(car(scene0[0]))  # one-sided over 1.6 s -> NaN
    v_mid = t.instance_velocity(car(scene0[1]))  # centered over 2.9 s -> valid
    v_last = t.instance_velocity(car(scene0[2]))  # one-sided over 1.3 s -> valid
    assert np.isnan(v_first).all()
    assert np.isfinite(v_mid).all() and np.isfinite(v_last).all()
    for s in scene0:
        a = car(s)
        assert np.array_equal(
            np.isnan(t.instance_velocity(a)), np.isnan(_devkit_box_velocity(t, a))
        )
    assert np.isnan(t.instance_velocity(car(scene0[1]), max_time_diff=1.4)).all()


def test_attribute_rule(root, tmp_path):
    _copy(root, tmp_path)
    attrs = [a["token"] for a in json.loads((tmp_path / VERSION / "attribute.json").read_text())]
    _edit(tmp_path, "sample_annotation", lambda r: r[0].update(attribute_tokens=attrs[:2]))
    t = NuScenesTables(tmp_path, VERSION)
    first = t.table("sample_annotation")[0]["token"]
    with pytest.raises(ValueError, match="has 2 attributes"):
        t.attribute_name(first)
    barrier = next(
        a["token"] for a in t.table("sample_annotation") if t.class_name(a["token"]) == "barrier"
    )
    assert t.attribute_name(barrier) == ""


def test_splits(root, tmp_path):
    t = NuScenesTables(root, VERSION)
    train, val = split_sample_tokens(t, "train"), split_sample_tokens(t, "val")
    assert len(train) == 3 and len(val) == 3 and not set(train) & set(val)
    assert split_sample_tokens(t, None) == [s["token"] for s in t.table("sample")]
    assert len(OFFICIAL_SPLITS["train"]) == 700 and len(OFFICIAL_SPLITS["val"]) == 150
    assert len(OFFICIAL_SPLITS["test"]) == 150
    assert OFFICIAL_SPLITS["mini_val"] == ["scene-0103", "scene-0916"]
    assert (
        len(
            set(OFFICIAL_SPLITS["train"])
            | set(OFFICIAL_SPLITS["val"])
            | set(OFFICIAL_SPLITS["test"])
        )
        == 1000
    )
    with pytest.raises(KeyError, match="unknown split 'nope'.*known splits: .*mini_val"):
        split_sample_tokens(t, "nope")
    # official split without the dataset's scenes -> names the missing scenes
    with pytest.raises(KeyError, match="split 'mini_val' lists 2 scene\\(s\\) not in .*scene-0103"):
        split_sample_tokens(t, "mini_val")
    # a splits.json at the dataroot (not in the version folder) is found too
    _copy(root, tmp_path)
    (tmp_path / VERSION / "splits.json").unlink()
    (tmp_path / "splits.json").write_text(json.dumps({"mine": ["scene-0002"]}))
    t2 = NuScenesTables(tmp_path, VERSION)
    assert len(split_sample_tokens(t2, "mine")) == 3
    (tmp_path / "splits.json").write_text(json.dumps({"mine": "scene-0002"}))
    with pytest.raises(ValueError, match="split 'mine' in .*splits.json must be a list"):
        split_sample_tokens(t2, "mine")
