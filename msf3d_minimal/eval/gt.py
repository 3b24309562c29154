"""Ground truth for the metric from nuScenes-format tables, and GT.json writing.

`gt_from_tables(dataroot, version, split)` does what the official loader (load_gt,
add_center_dist, and the bike-rack lookup of filter_eval_boxes) reads from the database:
one box per sample_annotation whose category maps to a detection class, its attribute ('' when
it has none), the instance velocity (x, y), num_pts = lidar + radar points, the key-frame
LIDAR_TOP ego translation of every sample and the sample's bicycle-rack boxes. The result is a
GT.json dict (DESIGN.md "Metric"), so the database mode and the GT.json mode share one path.

Samples follow the sample table's order, annotations the sample_annotation table's order (the
order of the devkit's ``sample['anns']``). Official split names are checked against the
version as the devkit does; a custom split is read from ``{dataroot}/{version}/splits.json``
(the devkit's place) or ``{dataroot}/splits.json``. Departure: an official name (e.g. ``val``)
on a version that the devkit refuses for it (e.g. ``v1.0-synthetic``) is read from splits.json
as a custom split instead of failing, so the synthetic datasets evaluate with their own splits.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from msf3d_minimal.constants import CATEGORY_TO_CLASS, LIDAR
from msf3d_minimal.utils import atomic_write_text

BIKE_RACK = "static_object.bicycle_rack"
_VERSION_OF_SPLIT = {"train": "trainval", "val": "trainval", "train_detect": "trainval",
                     "train_track": "trainval", "mini_train": "mini", "mini_val": "mini",
                     "test": "test"}  # fmt: skip


def _official_scenes(split: str) -> list:
    """Scene names of an official split (engineer data's lists of the devkit's splits)."""
    from msf3d_minimal.data.splits import OFFICIAL_SPLITS

    return list(OFFICIAL_SPLITS[split])


def split_scenes(dataroot: str | Path, version: str, split: str) -> tuple[list, bool]:
    """(scene names of the split, custom?) following the devkit's rules (see module doc)."""
    official = split in _VERSION_OF_SPLIT
    if official and version.endswith(_VERSION_OF_SPLIT[split]):
        return _official_scenes(split), False
    for path in (Path(dataroot) / version / "splits.json", Path(dataroot) / "splits.json"):
        if path.is_file():
            data = json.loads(path.read_text())
            if split in data:
                if not isinstance(data[split], list):
                    raise ValueError(f"{path}: split {split!r} must be a list of scene names")
                return list(data[split]), True
            if not official:
                raise ValueError(f"{path}: custom split {split!r} not found (has {sorted(data)})")
    if official:
        raise ValueError(
            f"split {split!r} needs a version ending in {_VERSION_OF_SPLIT[split]!r}, got "
            f"{version!r}, and no splits.json lists it"
        )
    raise ValueError(f"custom split {split!r}: no splits.json under {Path(dataroot) / version}")


def _velocity(tables, ann_token: str) -> list:
    from msf3d_minimal.data import tables as tables_mod

    if hasattr(tables, "instance_velocity"):
        v = tables.instance_velocity(ann_token)
    else:
        v = tables_mod.instance_velocity(tables, ann_token)
    return [float(v[0]), float(v[1])]


def gt_from_tables(dataroot: str | Path, version: str, split: str | None) -> dict:
    """GT.json dict for the samples of ``split``: {"meta", "results", "samples"}.

    ``split=None`` takes every sample of the tables (no devkit equivalent; treated as a custom
    split: sample-table order, extra prediction tokens ignored)."""
    from msf3d_minimal.data.tables import NuScenesTables

    tables = NuScenesTables(str(dataroot), version)
    scene_names = {s["token"]: s["name"] for s in tables.table("scene")}
    if split is None:  # every sample, handled like a custom split
        scenes, custom = list(scene_names.values()), True
    else:
        scenes, custom = split_scenes(dataroot, version, split)
    wanted = set(scenes)
    tokens = [s["token"] for s in tables.table("sample") if scene_names[s["scene_token"]] in wanted]
    if not tokens:
        raise ValueError(f"{dataroot}/{version}: split {split!r} has no samples")
    # the devkit's sample['data'][LIDAR_TOP]: the (last) key-frame LIDAR_TOP sample_data
    channel = {c["token"]: tables.get("sensor", c["sensor_token"])["channel"]
               for c in tables.table("calibrated_sensor")}  # fmt: skip
    lidar_sd = {}
    for sd in tables.table("sample_data"):
        if sd["is_key_frame"] and channel[sd["calibrated_sensor_token"]] == LIDAR:
            lidar_sd[sd["sample_token"]] = sd
    category = {i["token"]: tables.get("category", i["category_token"])["name"]
                for i in tables.table("instance")}  # fmt: skip
    attr_name = {a["token"]: a["name"] for a in tables.table("attribute")}
    anns = {t: [] for t in tokens}
    for a in tables.table("sample_annotation"):
        if a["sample_token"] in anns:
            anns[a["sample_token"]].append(a)
    results, samples = {}, {}
    for t in tokens:
        if t not in lidar_sd:
            raise ValueError(
                f"{dataroot}/{version}: sample {t} has no key-frame {LIDAR} sample_data"
            )
        ego = [
            float(x) for x in tables.get("ego_pose", lidar_sd[t]["ego_pose_token"])["translation"]
        ]
        boxes, racks = [], []
        for a in anns[t]:
            cat = category[a["instance_token"]]
            if cat == BIKE_RACK:
                racks.append({k: a[k] for k in ("translation", "size", "rotation")})
            if cat not in CATEGORY_TO_CLASS:
                continue
            if len(a["attribute_tokens"]) > 1:
                raise ValueError(f"sample_annotation {a['token']}: more than one attribute")
            attr = attr_name[a["attribute_tokens"][0]] if a["attribute_tokens"] else ""
            boxes.append({
                "sample_token": t, "translation": list(a["translation"]), "size": list(a["size"]),
                "rotation": list(a["rotation"]), "velocity": _velocity(tables, a["token"]),
                "ego_translation": [a["translation"][i] - ego[i] for i in range(3)],
                "num_pts": int(a["num_lidar_pts"] + a["num_radar_pts"]),
                "detection_name": CATEGORY_TO_CLASS[cat], "detection_score": -1.0,
                "attribute_name": attr,
            })  # fmt: skip
        results[t] = boxes
        samples[t] = {"ego_translation": ego, "bike_racks": racks}
    meta = {"version": version, "split": split, "custom_split": custom}
    return {"meta": meta, "results": results, "samples": samples}


def write_gt_json(dataroot: str | Path, version: str, split: str | None, out: str | Path) -> dict:
    """Write the GT.json of a split (atomically, NaN velocities as bare NaN); returns it."""
    gt = gt_from_tables(dataroot, version, split)
    atomic_write_text(out, json.dumps(gt))
    return gt


def gt_num_boxes(gt: dict) -> int:
    """Number of GT boxes in a GT.json dict (handy in lessons)."""
    return int(np.sum([len(v) for v in gt["results"].values()]))
