"""A tiny hand-written nuScenes-format dataset for data tests (and its own sanity tests).

``write_tiny_nuscenes(root, ...)`` writes all 13 tables, .pcd.bin key frames and sweeps, small
JPEGs and a map PNG. The ego drives at ``ego_speed`` m/s with ``yaw_rate`` rad/s; each camera
fires at its own offset from the LiDAR, with its own ego pose, as in nuScenes. Every LiDAR file
holds the same static world points (seen from that sweep's pose) plus a few points within 1 m
of the sensor, so stacking sweeps can be checked exactly. Other test files import it
(``from test_data_fixture import write_tiny_nuscenes``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from msf3d_minimal import geometry
from msf3d_minimal.constants import CAMERAS, LIDAR
from msf3d_minimal.data.calibration import NUSCENES_CALIBRATION, NUSCENES_IMAGE_SIZE

VERSION = "v1.0-fixture"
CAMERA_OFFSETS_US = dict(zip(CAMERAS, [0, 8000, -8000, 25000, 17000, -17000]))
KEY_PERIOD_US, SWEEP_PERIOD_US = 500_000, 50_000
T0_US = 1_533_151_603_547_590
# (category, size w l h, attribute, velocity in ego-start axes m/s, start offset from ego x y z,
# num_lidar_pts)
OBJECTS = [
    ("vehicle.car", (1.9, 4.6, 1.7), "vehicle.moving", (6.0, 0.5), (12.0, 3.0, 0.9), 120),
    ("vehicle.car", (1.9, 4.4, 1.6), "vehicle.parked", (0.0, 0.0), (8.0, -6.0, 0.8), 80),
    (
        "human.pedestrian.adult",
        (0.7, 0.7, 1.8),
        "pedestrian.moving",
        (0.0, 1.2),
        (6.0, 4.0, 0.9),
        30,
    ),
    ("movable_object.barrier", (2.5, 0.5, 1.0), "", (0.0, 0.0), (-7.0, 3.0, 0.5), 12),
    ("vehicle.truck", (2.5, 7.0, 2.9), "vehicle.stopped", (0.0, 0.0), (70.0, 0.0, 1.4), 3),
    ("vehicle.bicycle", (0.6, 1.7, 1.3), "cycle.without_rider", (0.0, 0.0), (3.0, -9.0, 0.6), 0),
    ("animal", (0.4, 0.8, 0.5), "", (0.0, 0.0), (5.0, 8.0, 0.3), 5),
]
CATEGORIES = sorted({o[0] for o in OBJECTS} | {"vehicle.bus.rigid", "movable_object.trafficcone"})
ATTRIBUTES = [
    "vehicle.moving", "vehicle.parked", "vehicle.stopped", "pedestrian.moving",
    "pedestrian.standing", "pedestrian.sitting_lying_down", "cycle.with_rider",
    "cycle.without_rider",
]  # fmt: skip


def ego_pose(t_s: float, speed: float, yaw_rate: float, origin=(600.0, 1600.0), yaw0=0.3):
    """Ego (translation [3], rotation wxyz [4]) at time t_s on a circular arc (or a line)."""
    yaw = yaw0 + yaw_rate * t_s
    if abs(yaw_rate) > 1e-9:
        x = origin[0] + speed / yaw_rate * (np.sin(yaw) - np.sin(yaw0))
        y = origin[1] - speed / yaw_rate * (np.cos(yaw) - np.cos(yaw0))
    else:
        x, y = origin[0] + speed * t_s * np.cos(yaw0), origin[1] + speed * t_s * np.sin(yaw0)
    return [float(x), float(y), 0.0], [float(v) for v in geometry.yaw_to_quat(yaw)]


def write_tiny_nuscenes(
    root,
    scenes: int = 2,
    samples_per_scene: int = 3,
    sweeps_per_sample: int = 2,
    image_size=(64, 36),
    ego_speed: float = 5.0,
    yaw_rate: float = 0.0,
    seed: int = 0,
    version: str = VERSION,
    write_images: bool = True,
) -> dict:
    """Write the dataset under ``root``; return facts tests check against (world points...)."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    tok = lambda: rng.bytes(16).hex()  # noqa: E731
    t = {name: [] for name in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
        "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
    )}  # fmt: skip
    cat_tok = {c: tok() for c in CATEGORIES}
    t["category"] = [{"token": cat_tok[c], "name": c, "description": ""} for c in CATEGORIES]
    attr_tok = {a: tok() for a in ATTRIBUTES}
    t["attribute"] = [{"token": attr_tok[a], "name": a, "description": ""} for a in ATTRIBUTES]
    t["visibility"] = [
        {"token": str(i + 1), "level": lv, "description": ""}
        for i, lv in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"])
    ]
    sensor_tok = {ch: tok() for ch in (*CAMERAS, LIDAR)}
    t["sensor"] = [
        {"token": sensor_tok[ch], "channel": ch, "modality": "lidar" if ch == LIDAR else "camera"}
        for ch in (*CAMERAS, LIDAR)
    ]
    scale = image_size[0] / NUSCENES_IMAGE_SIZE[0], image_size[1] / NUSCENES_IMAGE_SIZE[1]
    log_tok = tok()
    logname = "n015-2018-08-02-17-16-37+0800"
    t["log"] = [
        {
            "token": log_tok,
            "logfile": logname,
            "vehicle": "n015",
            "date_captured": "2018-08-02",
            "location": "singapore-onenorth",
        }
    ]
    map_file = f"maps/{tok()}.png"
    (root / "maps").mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((8, 8), 128, np.uint8)).save(root / map_file)
    t["map"] = [
        {
            "token": tok(),
            "log_tokens": [log_tok],
            "category": "semantic_prior",
            "filename": map_file,
        }
    ]
    world_points = None
    facts = {"version": version, "scene_names": [], "lidar_sd": [], "world_points": None}

    for s in range(scenes):
        scene_tok, scene_t0 = tok(), T0_US + s * 100_000_000
        # one calibrated_sensor per sensor per scene, from the reference rig
        cs_tok = {}
        for ch in (*CAMERAS, LIDAR):
            c = NUSCENES_CALIBRATION[ch]
            K = np.asarray(c["camera_intrinsic"], dtype=np.float64) if ch != LIDAR else None
            if K is not None:
                K = geometry.scale_intrinsic(K, scale)
            cs_tok[ch] = tok()
            t["calibrated_sensor"].append({
                "token": cs_tok[ch], "sensor_token": sensor_tok[ch], "translation": c["translation"],
                "rotation": c["rotation"], "camera_intrinsic": K.tolist() if K is not None else [],
            })  # fmt: skip
        start_xyz, start_q = ego_pose(0.0, ego_speed, yaw_rate)
        start = geometry.transform_matrix(start_xyz, start_q)
        if world_points is None:  # static world points around the first pose (global frame)
            local = np.concatenate(
                [rng.uniform(-30, 30, (400, 2)), rng.uniform(-1.5, 2.0, (400, 1))], 1
            )
            world_points = geometry.transform_points(local, start)
            facts["world_points"] = world_points
        sample_toks = [tok() for _ in range(samples_per_scene)]
        inst_toks = [tok() for _ in OBJECTS]
        ann_toks = [[tok() for _ in range(samples_per_scene)] for _ in OBJECTS]
        prev_sd = {ch: "" for ch in (*CAMERAS, LIDAR)}
        sd_records = {ch: [] for ch in (*CAMERAS, LIDAR)}
        for k, sample_tok in enumerate(sample_toks):
            key_us = scene_t0 + k * KEY_PERIOD_US
            t["sample"].append({
                "token": sample_tok, "timestamp": key_us, "scene_token": scene_tok,
                "prev": sample_toks[k - 1] if k else "", "next": sample_toks[k + 1] if k + 1 < samples_per_scene else "",
            })  # fmt: skip
            # LiDAR: sweeps (oldest first) then the key frame
            lidar_times = (
                [key_us - j * SWEEP_PERIOD_US for j in range(sweeps_per_sample, 0, -1)] if k else []
            )
            for ts in [*lidar_times, key_us]:
                is_key = ts == key_us
                folder = "samples" if is_key else "sweeps"
                fname = f"{folder}/{LIDAR}/{logname}__{LIDAR}__{ts}.pcd.bin"
                sd_tok = tok()
                pose_xyz, pose_q = ego_pose((ts - T0_US) * 1e-6, ego_speed, yaw_rate)
                lidar2global = geometry.transform_matrix(
                    pose_xyz, pose_q
                ) @ geometry.transform_matrix(
                    NUSCENES_CALIBRATION[LIDAR]["translation"],
                    NUSCENES_CALIBRATION[LIDAR]["rotation"],
                )
                pts = geometry.transform_points(
                    world_points, geometry.invert_transform(lidar2global)
                )
                close = np.concatenate([rng.uniform(-0.9, 0.9, (5, 2)), np.zeros((5, 1))], 1)
                xyz = np.concatenate([pts, close]).astype(np.float32)
                cloud = np.concatenate(
                    [xyz, rng.uniform(0, 100, (len(xyz), 1)), rng.integers(0, 32, (len(xyz), 1))], 1
                )
                (root / fname).parent.mkdir(parents=True, exist_ok=True)
                cloud.astype("<f4").tofile(root / fname)
                _add_sd(
                    t,
                    sd_records,
                    prev_sd,
                    LIDAR,
                    sd_tok,
                    sample_tok,
                    cs_tok[LIDAR],
                    fname,
                    ts,
                    is_key,
                    pose_xyz,
                    pose_q,
                    0,
                    0,
                )
                if is_key:
                    facts["lidar_sd"].append(sd_tok)
            for ch in CAMERAS:
                ts = key_us + CAMERA_OFFSETS_US[ch]
                fname = f"samples/{ch}/{logname}__{ch}__{ts}.jpg"
                if write_images:  # (False: tables only, for tests that skip images)
                    (root / fname).parent.mkdir(parents=True, exist_ok=True)
                    img = rng.integers(0, 255, (image_size[1], image_size[0], 3), dtype=np.uint8)
                    Image.fromarray(img).save(root / fname, quality=80)
                pose_xyz, pose_q = ego_pose((ts - T0_US) * 1e-6, ego_speed, yaw_rate)
                _add_sd(
                    t,
                    sd_records,
                    prev_sd,
                    ch,
                    tok(),
                    sample_tok,
                    cs_tok[ch],
                    fname,
                    ts,
                    True,
                    pose_xyz,
                    pose_q,
                    *image_size,
                )
            # annotations: objects move linearly in the first pose's axes
            for o, (cat, size, attr, vel, offset, npts) in enumerate(OBJECTS):
                if cat == "vehicle.truck" and k > 0:  # seen in one sample only -> NaN velocity
                    continue
                dt = k * KEY_PERIOD_US * 1e-6
                local = np.array([offset[0] + vel[0] * dt, offset[1] + vel[1] * dt, offset[2]])
                yaw = np.arctan2(vel[1], vel[0]) if any(vel) else 0.4 * o
                center = geometry.transform_points(local[None], start)[0]
                rot = geometry.rotmat_to_quat(
                    start[:3, :3] @ geometry.quat_to_rotmat(geometry.yaw_to_quat(yaw))
                )
                single = cat == "vehicle.truck"
                t["sample_annotation"].append({
                    "token": ann_toks[o][k], "sample_token": sample_tok, "instance_token": inst_toks[o],
                    "visibility_token": "4", "attribute_tokens": [attr_tok[attr]] if attr else [],
                    "translation": center.tolist(), "size": list(size), "rotation": rot.tolist(),
                    "prev": ann_toks[o][k - 1] if k and not single else "",
                    "next": ann_toks[o][k + 1] if k + 1 < samples_per_scene and not single else "",
                    "num_lidar_pts": npts, "num_radar_pts": 0,
                })  # fmt: skip
        for o, (cat, *_rest) in enumerate(OBJECTS):
            n = 1 if cat == "vehicle.truck" else samples_per_scene
            t["instance"].append({
                "token": inst_toks[o], "category_token": cat_tok[cat], "nbr_annotations": n,
                "first_annotation_token": ann_toks[o][0], "last_annotation_token": ann_toks[o][n - 1],
            })  # fmt: skip
        name = f"scene-{s + 1:04d}"
        facts["scene_names"].append(name)
        t["scene"].append({
            "token": scene_tok, "name": name, "description": "fixture", "log_token": log_tok,
            "nbr_samples": samples_per_scene, "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
        })  # fmt: skip
    out = root / version
    out.mkdir(parents=True, exist_ok=True)
    for name, records in t.items():
        (out / f"{name}.json").write_text(json.dumps(records))
    names = facts["scene_names"]
    (out / "splits.json").write_text(json.dumps({"train": names[:-1], "val": names[-1:]}))
    return facts


def _add_sd(t, records, prev, ch, sd_tok, sample_tok, cs_tok, fname, ts, is_key, xyz, q, w, h):
    """Append a sample_data (and its ego_pose, same token as in nuScenes) linked to prev."""
    t["ego_pose"].append({"token": sd_tok, "translation": xyz, "rotation": q, "timestamp": ts})
    rec = {
        "token": sd_tok, "sample_token": sample_tok, "ego_pose_token": sd_tok,
        "calibrated_sensor_token": cs_tok, "filename": fname,
        "fileformat": "pcd" if ch == LIDAR else "jpg", "width": w, "height": h, "timestamp": ts,
        "is_key_frame": is_key, "prev": prev[ch], "next": "",
    }  # fmt: skip
    if records[ch]:
        records[ch][-1]["next"] = sd_tok
    records[ch].append(rec)
    t["sample_data"].append(rec)
    prev[ch] = sd_tok


# -- sanity tests of the fixture itself ------------------------------------------------------


def test_fixture_writes_all_tables(tmp_path):
    facts = write_tiny_nuscenes(tmp_path, scenes=1, samples_per_scene=2)
    names = sorted(p.stem for p in (tmp_path / VERSION).glob("*.json"))
    assert len([n for n in names if n != "splits"]) == 13
    assert len(facts["lidar_sd"]) == 2
    assert len(list((tmp_path / "sweeps" / LIDAR).glob("*.pcd.bin"))) == 2
