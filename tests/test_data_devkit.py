"""The official nuscenes-devkit loads our data and agrees with this package.

tests/devkit_data_dump.py runs in the devkit's venv (numpy<2) and dumps its GT boxes in
LIDAR_TOP, instance velocities, box projections into the 6 cameras and multi-sweep clouds; here
they are compared with msf3d_minimal's: centers to 1 mm, projections to 0.5 px, velocities
exactly (NaN where the devkit says NaN), multi-sweep points to 1 mm with equal time lags.
Run on a small fast-ego dataset generated in the test (20 m/s, turning: the per-camera ego
pose matters there) and on data_samples.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import DATA_SAMPLES, devkit_python, need_reference
from test_data_fixture import VERSION, write_tiny_nuscenes

from msf3d_minimal import geometry
from msf3d_minimal.constants import CAMERAS
from msf3d_minimal.data import NuScenesDataset

DUMP = Path(__file__).with_name("devkit_data_dump.py")


def _dump(dataroot, version, out, nsweeps, max_samples=0):
    py = devkit_python()
    need_reference(py is not None, "nuscenes-devkit (tools/setup_devkit.sh)")
    cmd = [str(py), str(DUMP), "--dataroot", str(dataroot), "--version", version, "--out", str(out)]
    cmd += ["--nsweeps", str(nsweeps), "--max-samples", str(max_samples)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if res.returncode:
        sys.stderr.write(res.stderr)
    assert res.returncode == 0, f"the devkit failed on {dataroot}: {res.stderr[-2000:]}"
    return json.loads((Path(out) / "devkit.json").read_text())


def compare(dataroot, version, out, num_sweeps=2, max_samples=0) -> dict:
    """Compare everything; return the worst differences (asserted by the callers)."""
    dk = _dump(dataroot, version, out, num_sweeps + 1, max_samples)
    ds = NuScenesDataset(
        dataroot, version, filter_gt=False, num_sweeps=num_sweeps, load_images=False
    )
    t = ds.tables
    assert dk["num_samples"] == len(t.table("sample"))
    worst = dict(
        center_m=0.0, yaw=0.0, vel=0.0, corner_px=0.0, center_px=0.0, yaw_only_px=0.0, points_m=0.0
    )
    counts = dict(boxes=0, projected=0, nan_vel=0)
    index = {tok: i for i, tok in enumerate(ds.sample_tokens)}
    for sample_tok, rec in dk["samples"].items():
        it = ds[index[sample_tok]]
        assert rec["lidar_sd"] == t.get("sample", sample_tok)["data"]["LIDAR_TOP"]
        # 1. GT boxes in LIDAR_TOP (our dataset keeps the 10 classes; the devkit has all)
        for box, tok in zip(it["gt_boxes"].double().numpy(), it["gt_tokens"]):
            ref = rec["lidar_boxes"][tok]
            worst["center_m"] = max(worst["center_m"], np.abs(box[:3] - ref["center"]).max())
            assert np.allclose(box[3:6], ref["wlh"], atol=1e-6)
            dyaw = (box[6] - ref["yaw"] + np.pi) % (2 * np.pi) - np.pi
            worst["yaw"] = max(worst["yaw"], abs(dyaw))
            counts["boxes"] += 1
        # 2. instance velocities, every annotation
        for ann, ref in rec["velocity"].items():
            ref = np.array([np.nan if v is None else v for v in ref])
            ours = t.instance_velocity(ann)
            assert np.array_equal(np.isnan(ours), np.isnan(ref)), ann
            counts["nan_vel"] += int(np.isnan(ref).any())
            if not np.isnan(ref).any():
                worst["vel"] = max(worst["vel"], np.abs(ours - ref).max())
        # 3. projections into each camera: exact corners (global record with its full rotation,
        # moved into LIDAR_TOP) and our yaw-only box tensor, through our lidar2img
        global2lidar = geometry.invert_transform(it["ego2global"].numpy() @ it["lidar2ego"].numpy())
        boxes = dict(zip(it["gt_tokens"], it["gt_boxes"].double().numpy()))
        for c, cam in enumerate(CAMERAS):
            M = it["lidar2img"][c].double().numpy()
            for tok, ref in rec["cameras"][cam].items():
                if tok not in boxes or min(ref["corners_depth"]) < 0.5:
                    continue
                ann = t.get("sample_annotation", tok)
                corners = geometry.box_corners_quat(
                    [ann["translation"]], [ann["size"]], [ann["rotation"]]
                )[0]
                uv, depth, _ = geometry.project_points(
                    geometry.transform_points(corners, global2lidar), M
                )
                assert np.allclose(depth, ref["corners_depth"], atol=1e-3)
                worst["corner_px"] = max(worst["corner_px"], np.abs(uv - ref["corners_uv"]).max())
                uvc, _, _ = geometry.project_points(boxes[tok][None, :3], M)
                worst["center_px"] = max(
                    worst["center_px"], np.abs(uvc[0] - ref["center_uv"]).max()
                )
                uvy, _, _ = geometry.project_points(geometry.box_corners(boxes[tok][None])[0], M)
                worst["yaw_only_px"] = max(
                    worst["yaw_only_px"], np.abs(uvy - ref["corners_uv"]).max()
                )
                counts["projected"] += 1
        # 4. multi-sweep clouds in the key frame with time lags
        ref_pts = np.load(Path(out) / f"{sample_tok}_points.npy")
        pts = it["points"].double().numpy()
        assert pts.shape == ref_pts.shape
        worst["points_m"] = max(worst["points_m"], np.abs(pts[:, :3] - ref_pts[:, :3]).max())
        assert np.array_equal(pts[:, 3], ref_pts[:, 3])
        assert np.allclose(pts[:, 4], ref_pts[:, 4], atol=1e-6)
    return {**worst, **counts}


def _check(stats):
    assert stats["boxes"] > 0 and stats["projected"] > 0
    assert stats["center_m"] < 1e-3, stats
    assert stats["yaw"] < 1e-4, stats
    assert stats["vel"] < 1e-9, stats
    assert stats["corner_px"] < 0.5, stats
    assert stats["center_px"] < 0.5, stats
    assert stats["points_m"] < 1e-3, stats


def test_devkit_agrees_on_fast_ego_fixture(tmp_path):
    """20 m/s and 0.5 rad/s at full 1600 x 900 intrinsics: per-camera poses must be right."""
    need_reference(devkit_python() is not None, "nuscenes-devkit (tools/setup_devkit.sh)")
    write_tiny_nuscenes(
        tmp_path / "d", scenes=1, samples_per_scene=3, sweeps_per_sample=2, image_size=(1600, 900),
        ego_speed=20.0, yaw_rate=0.5, write_images=False,
    )  # fmt: skip
    stats = compare(tmp_path / "d", VERSION, tmp_path / "dump", num_sweeps=4)
    _check(stats)
    assert stats["nan_vel"] > 0  # the single-annotation truck


def _samples_version():
    found = sorted(p.parent.name for p in DATA_SAMPLES.glob("*/sample.json"))
    return found[0] if found else None


def test_devkit_agrees_on_data_samples(tmp_path):
    version = _samples_version()
    if version is None:
        pytest.skip(f"no nuScenes tables under {DATA_SAMPLES} yet")
    stats = compare(DATA_SAMPLES, version, tmp_path / "dump", num_sweeps=2, max_samples=4)
    _check(stats)
