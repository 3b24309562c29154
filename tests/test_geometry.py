"""Property and known-case tests of msf3d_minimal.geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from msf3d_minimal import geometry as g
from msf3d_minimal.data.calibration import NUSCENES_CALIBRATION

CALIB = NUSCENES_CALIBRATION
LIDAR_T = CALIB["LIDAR_TOP"]["translation"]
LIDAR_Q = CALIB["LIDAR_TOP"]["rotation"]

finite = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 0.1)
angles = st.floats(-np.pi, np.pi, allow_nan=False)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _random_pose(rng, tilt=0.0):
    """A global pose: ~1 km translation, random yaw, optional small roll/pitch."""
    yaw = rng.uniform(-np.pi, np.pi)
    rot = g.rotmat_to_quat(
        g.Rotation.from_euler("zyx", [yaw, rng.normal() * tilt, rng.normal() * tilt]).as_matrix()
    )
    return g.transform_matrix(rng.uniform(-1000, 1000, 3) * [1, 1, 0.01], rot)


@settings(max_examples=50, deadline=None)
@given(quats)
def test_quat_rotmat_round_trip(q):
    q = np.array(q) / np.linalg.norm(q)
    R = g.quat_to_rotmat(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    q2 = g.rotmat_to_quat(R)
    assert q2[0] >= 0
    # q and -q are the same rotation; the canonical one has w >= 0
    assert np.allclose(q2, q, atol=1e-9) or np.allclose(q2, -q, atol=1e-9)
    assert np.allclose(g.quat_to_rotmat(q2), R, atol=1e-12)


def test_quat_convention_is_wxyz():
    # 90 degrees about +z: (w, x, y, z) = (cos 45, 0, 0, sin 45) maps +x to +y.
    R = g.quat_to_rotmat([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="non-zero"):
        g.quat_to_rotmat([0, 0, 0, 0])
    with pytest.raises(ValueError, match="4 values"):
        g.quat_to_rotmat([1, 0, 0])


@settings(max_examples=50, deadline=None)
@given(angles)
def test_yaw_round_trip_and_devkit_definition(yaw):
    q = g.yaw_to_quat(yaw)
    assert np.isclose(_wrap(g.quat_to_yaw(q) - yaw), 0, atol=1e-12)
    # Devkit definition: heading of the rotated +x axis; invariant to quaternion scale.
    v = g.quat_to_rotmat(q) @ [1, 0, 0]
    assert np.isclose(g.quat_to_yaw(3.0 * q), np.arctan2(v[1], v[0]))
    t = torch.tensor([yaw], dtype=torch.float64)
    assert torch.allclose(g.quat_to_yaw(g.yaw_to_quat(t)), torch.atan2(t.sin(), t.cos()))


def test_zero_quaternion_yaw_is_zero():
    assert g.quat_to_yaw(np.zeros(4)) == 0.0


def test_lidar_top_mount_known_case():
    # LIDAR_TOP is yawed about -90 degrees: its +x axis points to the ego's right (-y).
    T = g.transform_matrix(LIDAR_T, LIDAR_Q)
    x_axis = T[:3, :3] @ [1, 0, 0]
    assert x_axis[1] < -0.99
    assert np.allclose(T[:3, 3], LIDAR_T)
    # tilted by ~1.4 degrees: its z axis is not exactly ego z
    tilt = np.degrees(np.arccos(T[2, 2]))
    assert 0.5 < tilt < 2.5
    Tinv = g.transform_matrix(LIDAR_T, LIDAR_Q, inverse=True)
    assert np.allclose(Tinv @ T, np.eye(4), atol=1e-12)
    assert np.allclose(g.invert_transform(T), Tinv, atol=1e-12)


def test_box_corners_known_case_numpy_and_torch():
    box = np.array([[10.0, 5.0, 1.0, 2.0, 4.0, 1.5, np.pi / 2]])  # heading +y
    c = g.box_corners(box)
    assert c.shape == (1, 8, 3)
    # front face (corners 0-3) is at y = 5 + l/2 = 7; its width spans x = 9..11
    assert np.allclose(c[0, :4, 1], 7.0)
    assert np.allclose(sorted(c[0, :4, 0]), [9, 9, 11, 11])
    assert np.allclose(c[0, [0, 1, 4, 5], 2], 1.75)  # top
    ct = g.box_corners(torch.tensor(box, dtype=torch.float32, requires_grad=True))
    assert isinstance(ct, torch.Tensor) and ct.shape == (1, 8, 3)
    assert np.allclose(ct.detach().numpy(), c, atol=1e-5)
    ct.sum().backward()  # differentiable
    with pytest.raises(ValueError, match=">= 7"):
        g.box_corners(np.zeros((2, 6)))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_boxes_lidar_global_round_trip(seed):
    rng = np.random.default_rng(seed)
    lidar2ego = g.transform_matrix(LIDAR_T, LIDAR_Q)
    ego2global = _random_pose(rng, tilt=0.01)
    n = 7
    boxes = np.concatenate(
        [
            rng.uniform(-60, 60, (n, 3)),
            rng.uniform(0.3, 12, (n, 3)),
            rng.uniform(-np.pi, np.pi, (n, 1)),
            rng.normal(0, 5, (n, 2)),
        ],
        axis=1,
    )
    glob = g.boxes_lidar_to_global(boxes, lidar2ego, ego2global)
    assert glob["rotation"].shape == (n, 4) and glob["velocity"].shape == (n, 2)
    # distances and speeds are preserved by a rigid transform (velocity: only the x-y part,
    # the LiDAR tilt moves a tiny bit of it into z)
    d_lidar = np.linalg.norm(boxes[1:, :3] - boxes[:1, :3], axis=1)
    d_glob = np.linalg.norm(glob["translation"][1:] - glob["translation"][:1], axis=1)
    assert np.allclose(d_lidar, d_glob, atol=1e-9)
    back = g.boxes_global_to_lidar(
        glob["translation"], glob["size"], glob["rotation"], glob["velocity"], lidar2ego, ego2global
    )
    assert np.allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    assert np.allclose(_wrap(back[:, 6] - boxes[:, 6]), 0, atol=1e-9)
    # the velocity loses its tiny z component in global (x-y only), so round trip to ~1e-3
    assert np.allclose(back[:, 7:], boxes[:, 7:], atol=0.05 * np.abs(boxes[:, 7:]).max())


def test_boxes_global_to_lidar_yaw_only_global_boxes():
    """A yaw-only global box -> LIDAR_TOP -> global keeps translation and (nearly) yaw."""
    rng = np.random.default_rng(0)
    lidar2ego = g.transform_matrix(LIDAR_T, LIDAR_Q)
    ego2global = _random_pose(rng)
    n = 20
    t = rng.uniform(-50, 50, (n, 3)) + ego2global[:3, 3]
    yaw = rng.uniform(-np.pi, np.pi, n)
    rot = g.yaw_to_quat(yaw)
    size = rng.uniform(0.5, 5, (n, 3))
    vel = rng.normal(0, 3, (n, 2))
    lid = g.boxes_global_to_lidar(t, size, rot, vel, lidar2ego, ego2global)
    glob = g.boxes_lidar_to_global(lid, lidar2ego, ego2global)
    assert np.allclose(glob["translation"], t, atol=1e-9)
    assert np.allclose(glob["size"], size)
    # LIDAR_TOP's 1.4 degree tilt: dropped roll/pitch change the yaw by well under 0.01 rad
    assert np.abs(_wrap(g.quat_to_yaw(glob["rotation"]) - yaw)).max() < 0.01
    assert np.allclose(glob["velocity"], vel, atol=0.01 * np.abs(vel).max())
    # NaN velocity stays NaN (the dataset replaces it, not geometry)
    nan_lid = g.boxes_global_to_lidar(
        t[:1], size[:1], rot[:1], [[np.nan, np.nan]], lidar2ego, ego2global
    )
    assert np.isnan(nan_lid[0, 7:]).all()
    empty = g.boxes_global_to_lidar(
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros((0, 4)),
        np.zeros((0, 2)),
        lidar2ego,
        ego2global,
    )
    assert empty.shape == (0, 9)


def _camera(name):
    c = CALIB[name]
    return np.array(c["camera_intrinsic"]), g.transform_matrix(c["translation"], c["rotation"])


@pytest.mark.parametrize("scale", [1.0, 0.5, 0.18])
def test_lidar2img_matches_step_by_step_chain(scale):
    """lidar2img == the devkit's translate/rotate chain, with different ego poses per sensor."""
    rng = np.random.default_rng(1)
    K, cam2ego = _camera("CAM_FRONT")
    lidar2ego = g.transform_matrix(LIDAR_T, LIDAR_Q)
    ego_lidar, ego_cam = _random_pose(rng), _random_pose(rng)
    ego_cam[:3, 3] = ego_lidar[:3, 3] + [0.5, 0.2, 0]
    M = g.lidar2img(K, cam2ego, ego_cam, lidar2ego, ego_lidar, image_scale=scale)
    pts = rng.uniform(-30, 30, (50, 3))
    uv, depth, front = g.project_points(pts, M)
    # step by step: lidar -> ego(t_lidar) -> global -> ego(t_cam) -> camera -> pixels
    p = pts @ lidar2ego[:3, :3].T + lidar2ego[:3, 3]
    p = p @ ego_lidar[:3, :3].T + ego_lidar[:3, 3]
    p = (p - ego_cam[:3, 3]) @ ego_cam[:3, :3]
    p = (p - cam2ego[:3, 3]) @ cam2ego[:3, :3]
    assert np.allclose(depth, p[:, 2])
    uv_ref = (p @ K.T)[:, :2] / p[:, 2:3] * scale
    assert np.allclose(uv[front], uv_ref[front], atol=1e-6)
    assert front.sum() > 0 and (~front).sum() > 0


def test_principal_point_and_camera_axes():
    """A point on the optical axis lands on (cx, cy) scaled; each camera looks its own way."""
    eye = np.eye(4)
    for name, azimuth in [
        ("CAM_FRONT", 0),
        ("CAM_FRONT_LEFT", 55),
        ("CAM_BACK", 180),
        ("CAM_BACK_RIGHT", -111),
    ]:
        K, cam2ego = _camera(name)
        axis = cam2ego[:3, :3] @ [0, 0, 1]
        assert abs(_wrap(np.arctan2(axis[1], axis[0]) - np.radians(azimuth))) < np.radians(3)
        point_ego = cam2ego[:3, 3] + 20 * axis
        M = g.lidar2img(K, cam2ego, eye, eye, eye, image_scale=0.5)
        uv, depth, front = g.project_points(point_ego[None], M)
        assert front[0] and np.isclose(depth[0], 20)
        assert np.allclose(uv[0], K[:2, 2] * 0.5, atol=1e-6)


def test_project_points_broadcast_and_torch():
    rng = np.random.default_rng(2)
    lidar2ego = g.transform_matrix(LIDAR_T, LIDAR_Q)
    Ks, c2e = zip(*[_camera(c) for c in ["CAM_FRONT", "CAM_BACK", "CAM_FRONT_LEFT"]])
    M = g.lidar2img(np.stack(Ks), np.stack(c2e), np.eye(4), lidar2ego, np.eye(4))
    assert M.shape == (3, 4, 4)
    pts = rng.uniform(-20, 20, (40, 3))
    uv, depth, front = g.project_points(pts, M)
    assert uv.shape == (3, 40, 2) and depth.shape == (3, 40) and front.shape == (3, 40)
    for i in range(3):
        uv_i, d_i, _ = g.project_points(pts, M[i])
        assert np.allclose(uv_i, uv[i]) and np.allclose(d_i, depth[i])
    uvt, dt, ft = g.project_points(torch.tensor(pts), torch.tensor(M))
    assert isinstance(uvt, torch.Tensor) and torch.equal(ft, torch.tensor(front))
    assert np.allclose(uvt.numpy()[front], uv[front])
    boxes = np.array([[0.0, 10.0, 0.0, 2.0, 4.0, 1.5, 0.3]])
    buv, bd, bfront = g.project_boxes(boxes, M)
    assert buv.shape == (3, 1, 8, 2) and bd.shape == (3, 1, 8) and bfront.shape == (3, 1)


def test_box_corners_quat_matches_yaw_boxes_and_keeps_tilt():
    rng = np.random.default_rng(3)
    boxes = np.concatenate(
        [rng.uniform(-9, 9, (5, 3)), rng.uniform(0.5, 5, (5, 3)), rng.uniform(-3, 3, (5, 1))], 1
    )
    quat = g.yaw_to_quat(boxes[:, 6])
    assert np.allclose(
        g.box_corners_quat(boxes[:, :3], boxes[:, 3:6], quat), g.box_corners(boxes), atol=1e-12
    )
    # a pitched box: corners differ from the yaw-only box but keep the center and the size
    pitched = g.rotmat_to_quat(g.quat_to_rotmat(quat) @ g.Rotation.from_euler("y", 0.1).as_matrix())
    c = g.box_corners_quat(boxes[:, :3], boxes[:, 3:6], pitched)
    assert np.allclose(c.mean(1), boxes[:, :3]) and not np.allclose(
        c, g.box_corners(boxes), atol=1e-3
    )
    assert np.allclose(np.linalg.norm(c[:, 0] - c[:, 4], axis=1), boxes[:, 4])  # length edge
