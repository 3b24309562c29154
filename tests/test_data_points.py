"""LiDAR file reading (bad files give clear errors) and multi-sweep stacking."""

from __future__ import annotations

import numpy as np
import pytest
from test_data_fixture import SWEEP_PERIOD_US, VERSION, write_tiny_nuscenes

from msf3d_minimal import geometry
from msf3d_minimal.data import NuScenesTables
from msf3d_minimal.data.points import (
    check_points,
    load_multisweep,
    load_points_file,
    remove_close,
    sweep_tokens,
)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("points")
    facts = write_tiny_nuscenes(
        root, scenes=1, samples_per_scene=3, sweeps_per_sample=2, ego_speed=15.0, yaw_rate=0.4
    )
    return root, facts, NuScenesTables(root, VERSION)


def test_load_points_file_roundtrip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(10, 5)).astype(np.float32)
    pts.tofile(tmp_path / "a.pcd.bin")
    out = load_points_file(tmp_path / "a.pcd.bin")
    assert out.dtype == np.float32 and out.shape == (10, 5)
    assert np.array_equal(out, pts)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="LiDAR file is missing: .*nope.pcd.bin"):
        load_points_file(tmp_path / "nope.pcd.bin")


def test_wrong_point_width(tmp_path):
    np.zeros((10, 4), np.float32).tofile(tmp_path / "kitti.bin")  # 40 values: not 5 per point
    np.zeros(41, np.float32).tofile(tmp_path / "odd.bin")
    with pytest.raises(
        ValueError, match=r"odd.bin holds 41 float32 values, not a multiple of the point width 5"
    ):
        load_points_file(tmp_path / "odd.bin")
    # 40 values do split into 8 points of 5; asking for width 3 names the file and width
    with pytest.raises(
        ValueError, match=r"kitti.bin holds 40 float32 values, not a multiple of the point width 3"
    ):
        load_points_file(tmp_path / "kitti.bin", width=3)
    with pytest.raises(ValueError, match=r"must have shape \[N, 5\], got \(8, 4\)"):
        check_points(np.zeros((8, 4), np.float32), "my array")


def test_nan_points(tmp_path):
    pts = np.ones((6, 5), np.float32)
    pts[4, 2] = np.nan
    pts.tofile(tmp_path / "nan.pcd.bin")
    with pytest.raises(
        ValueError, match=r"nan.pcd.bin contain NaN or inf in 1 of 6 points \(first at row 4\)"
    ):
        load_points_file(tmp_path / "nan.pcd.bin")
    pts[4, 2] = np.inf
    pts.tofile(tmp_path / "inf.pcd.bin")
    with pytest.raises(ValueError, match="inf.pcd.bin contain NaN or inf"):
        load_points_file(tmp_path / "inf.pcd.bin")


def test_remove_close_is_the_devkit_square():
    pts = np.array(
        [
            [0.5, 0.5, 9, 0, 0],
            [0.5, 1.5, 0, 0, 0],
            [-0.99, 0.2, 0, 0, 0],
            [0.9, 0.9, 0, 0, 0],
            [1.0, 0, 0, 0, 0],
        ],
        np.float32,
    )
    kept = remove_close(pts)
    assert np.array_equal(kept[:, :2], pts[[1, 4], :2])


def test_sweep_chain(data):
    _, facts, t = data
    key = facts["lidar_sd"][2]
    chain = sweep_tokens(t, key, 10)
    # key frame 2, its 2 sweeps, key frame 1, its 2 sweeps, key frame 0: 7 files in all
    assert len(chain) == 7 and chain[0] == key
    times = [t.get("sample_data", s)["timestamp"] for s in chain]
    assert all(a > b for a, b in zip(times, times[1:]))
    assert sweep_tokens(t, key, 2) == chain[:3]
    assert sweep_tokens(t, facts["lidar_sd"][0], 5) == [facts["lidar_sd"][0]]  # scene start


def test_multisweep_aligns_static_world(data):
    """Every sweep of a static world lands on the same points in the key frame."""
    _, facts, t = data
    key = facts["lidar_sd"][2]
    pts = load_multisweep(t, key, num_sweeps=4)
    n_world = len(facts["world_points"])
    assert pts.dtype == np.float32 and pts.shape == (5 * n_world, 5)  # close points dropped
    key2global = t.ego2global(key) @ t.sensor2ego(key)
    expected = geometry.transform_points(
        facts["world_points"], geometry.invert_transform(key2global)
    )
    blocks = pts.reshape(5, n_world, 5)
    for j in range(5):
        # fast ego (15 m/s, turning): the sweeps are metres apart, yet all agree to < 1 mm
        assert np.abs(blocks[j, :, :3] - expected).max() < 1e-3
    lags = blocks[:, 0, 4]
    assert np.allclose(lags, [0, 0.05, 0.1, 0.5, 0.55], atol=1e-6)
    assert np.isclose(lags[1], SWEEP_PERIOD_US * 1e-6)
    # without compensation the second sweep would be off by about speed * 50 ms
    raw = load_points_file(t.sample_data_path(sweep_tokens(t, key, 1)[1]))
    raw = remove_close(raw)
    assert np.abs(raw[:, :3] - expected).max() > 0.5


def test_multisweep_key_frame_only(data):
    _, facts, t = data
    key = facts["lidar_sd"][1]
    pts = load_multisweep(t, key, 0)
    raw = remove_close(load_points_file(t.sample_data_path(key)))
    assert np.array_equal(pts[:, :4], raw[:, :4]) and np.all(pts[:, 4] == 0)
