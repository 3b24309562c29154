"""Frames, quaternions, boxes and camera projection: the geometry every other module uses.

Conventions (docs/design.md, "1. Frames" and "2. Boxes"):
- Quaternions are nuScenes' (w, x, y, z). scipy's ``Rotation`` is (x, y, z, w) unless asked for
  ``scalar_first=True``, which is what this module always passes.
- ``calibrated_sensor`` maps sensor -> ego and ``ego_pose`` maps ego -> global: p' = R p + t.
- Box tensor (9): x, y, z, w, l, h, yaw, vx, vy in the key frame's LIDAR_TOP frame; z is the
  geometric center, l lies along the heading, yaw is counter-clockwise from +x.
- Box corners follow the devkit's ``Box.corners()`` order: corners 0-3 are the front face
  (+l/2 along the heading), 4-7 the back face; 0, 1, 4, 5 are the top.
- ``lidar2img`` maps homogeneous LIDAR_TOP points to (u*d, v*d, d, 1), through each camera's
  *own* ego pose (cameras and LiDAR fire at different times).

Departure from the reference: the devkit converts boxes one at a time with ``pyquaternion``;
here every conversion is vectorised over boxes with scipy / numpy. Functions that sit inside
the model (``box_corners``, ``project_points``, ``quat_to_yaw``, ``yaw_to_quat``) accept numpy
arrays or torch tensors and return the same kind; the I/O-boundary conversions
(``boxes_lidar_to_global``, ``boxes_global_to_lidar``, ``transform_matrix``) work in float64
numpy, since centimetre accuracy at global coordinates of ~1000 m needs float64.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from msf3d_minimal.constants import BOX_CORNER_SIGNS

# ---------------------------------------------------------------------------------------------
# Helpers: numpy / torch dispatch
# ---------------------------------------------------------------------------------------------


def _is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


def _np64(x) -> np.ndarray:
    """float64 numpy copy of an array, list or tensor."""
    if _is_torch(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _like(result: np.ndarray, ref):
    """Return ``result`` as the same kind (numpy / torch, device) as ``ref``."""
    if _is_torch(ref):
        dtype = ref.dtype if ref.is_floating_point() else torch.float32
        return torch.as_tensor(result, dtype=dtype, device=ref.device)
    return result


def _check_last(x, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(
            f"{name} must have {n} values in its last axis, got shape {tuple(x.shape)}"
        )


# ---------------------------------------------------------------------------------------------
# 1. Quaternions, rotation matrices, yaw
# ---------------------------------------------------------------------------------------------


def quat_to_rotmat(q_wxyz):
    """(w, x, y, z) quaternion(s) [..., 4] -> rotation matrices [..., 3, 3] (normalised first).

    A zero quaternion has no rotation and raises ValueError.
    """
    q = _np64(q_wxyz)
    _check_last(q, 4, "quaternion")
    norm = np.linalg.norm(q, axis=-1)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion(s) must be finite and non-zero, got {q[norm < 1e-12][:3]}")
    flat = q.reshape(-1, 4)
    R = Rotation.from_quat(flat, scalar_first=True).as_matrix()
    return _like(R.reshape(*q.shape[:-1], 3, 3), q_wxyz)


def rotmat_to_quat(R):
    """Rotation matrices [..., 3, 3] -> unit (w, x, y, z) quaternions [..., 4] with w >= 0."""
    m = _np64(R)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrix must be [..., 3, 3], got shape {tuple(m.shape)}")
    flat = m.reshape(-1, 3, 3)
    q = Rotation.from_matrix(flat).as_quat(canonical=True, scalar_first=True)
    return _like(q.reshape(*m.shape[:-2], 4), R)


def yaw_to_quat(yaw):
    """Yaw angle(s) [...] (rad, about +z) -> (w, x, y, z) quaternions [..., 4]."""
    if _is_torch(yaw):
        zero = torch.zeros_like(yaw)
        return torch.stack([torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)], dim=-1)
    yaw = np.asarray(yaw, dtype=np.float64)
    zero = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], axis=-1)


def quat_to_yaw(q):
    """(w, x, y, z) quaternion(s) [..., 4] -> yaw [...]: heading of the rotated +x axis.

    Exactly the devkit's ``quaternion_yaw``: rotate (1, 0, 0) by the normalised quaternion and
    take atan2(y, x). The normalisation cancels inside atan2, so an all-zero quaternion gives 0.
    """
    atan2 = torch.atan2 if _is_torch(q) else np.arctan2
    if not _is_torch(q):
        q = np.asarray(q, dtype=np.float64)
    _check_last(q, 4, "quaternion")
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return atan2(2 * (x * y + w * z), w * w + x * x - y * y - z * z)


# ---------------------------------------------------------------------------------------------
# 2. Rigid transforms
# ---------------------------------------------------------------------------------------------


def transform_matrix(translation, rotation_wxyz, inverse: bool = False) -> np.ndarray:
    """4x4 float64 rigid transform p' = R p + t (or its inverse), from nuScenes records.

    translation [..., 3], rotation_wxyz [..., 4] -> [..., 4, 4]. With ``inverse`` it maps the
    other way: p = R^T (p' - t).
    """
    t = _np64(translation)
    _check_last(t, 3, "translation")
    R = _np64(quat_to_rotmat(rotation_wxyz))
    T = np.zeros((*t.shape[:-1], 4, 4))
    T[..., 3, 3] = 1.0
    if inverse:
        Rt = np.swapaxes(R, -1, -2)
        T[..., :3, :3] = Rt
        T[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    else:
        T[..., :3, :3] = R
        T[..., :3, 3] = t
    return T


def invert_transform(T) -> np.ndarray:
    """Inverse of rigid 4x4 transform(s) [..., 4, 4] (R^T, -R^T t), float64."""
    T = _np64(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(points, T):
    """Apply 4x4 transform(s) T [..., 4, 4] to points [..., N, 3] -> [..., N, 3] (same kind)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    if _is_torch(points):
        R, t = (
            torch.as_tensor(R, dtype=points.dtype, device=points.device),
            torch.as_tensor(t, dtype=points.dtype, device=points.device),
        )
        return points @ R.transpose(-1, -2) + t[..., None, :]
    return points @ np.swapaxes(R, -1, -2) + t[..., None, :]


# ---------------------------------------------------------------------------------------------
# 3. Boxes: corners, LIDAR_TOP box tensor <-> nuScenes global boxes
# ---------------------------------------------------------------------------------------------

_CORNER_SIGNS = np.array(BOX_CORNER_SIGNS, dtype=np.float64)  # (8, 3)


def box_corners(boxes):
    """Box tensors [N, >=7] (x, y, z, w, l, h, yaw, ...) -> corners [N, 8, 3] in the same frame.

    Corners 0-3 are the front face (toward the heading), 4-7 the back; order as the devkit.
    Works on numpy arrays and torch tensors (differentiable in torch).
    """
    if boxes.shape[-1] < 7:
        raise ValueError(
            f"boxes need >= 7 values (x, y, z, w, l, h, yaw), got {tuple(boxes.shape)}"
        )
    if _is_torch(boxes):
        signs = torch.as_tensor(_CORNER_SIGNS, dtype=boxes.dtype, device=boxes.device)
        cos, sin = torch.cos(boxes[..., 6]), torch.sin(boxes[..., 6])
    else:
        boxes = np.asarray(boxes)
        signs = _CORNER_SIGNS.astype(boxes.dtype if boxes.dtype.kind == "f" else np.float64)
        cos, sin = np.cos(boxes[..., 6]), np.sin(boxes[..., 6])
    w, l, h = boxes[..., 3:4], boxes[..., 4:5], boxes[..., 5:6]  # (N, 1) each
    local_x = signs[:, 0] * l / 2  # (N, 8) along the heading
    local_y = signs[:, 1] * w / 2  # (N, 8) to the left
    local_z = signs[:, 2] * h / 2  # (N, 8) up
    c, s = cos[..., None], sin[..., None]
    x = boxes[..., 0:1] + c * local_x - s * local_y
    y = boxes[..., 1:2] + s * local_x + c * local_y
    z = boxes[..., 2:3] + local_z
    stack = torch.stack if _is_torch(boxes) else np.stack
    return stack([x, y, z], -1)  # (N, 8, 3)


def box_corners_quat(translation, size, rotation) -> np.ndarray:
    """Corners [N, 8, 3] (float64) of boxes given as nuScenes records: center [N, 3], size
    [N, 3] (w, l, h) and a full (w, x, y, z) rotation [N, 4] (roll and pitch included).

    Same corner order as ``box_corners`` and the devkit's ``Box.corners()``.
    """
    t = _np64(translation).reshape(-1, 3)
    size = _np64(size).reshape(-1, 3)
    R = _np64(quat_to_rotmat(_np64(rotation).reshape(-1, 4)))  # (N, 3, 3)
    local = _CORNER_SIGNS[None] * size[:, None, [1, 0, 2]] / 2  # (N, 8, 3): l, w, h axes
    return np.einsum("nij,nkj->nki", R, local) + t[:, None, :]


def boxes_lidar_to_global(boxes, lidar2ego, ego2global) -> dict:
    """Box tensors [N, 9] (or [N, 7], velocity 0) in LIDAR_TOP -> nuScenes global boxes.

    Returns float64 numpy ``translation`` [N, 3], ``size`` [N, 3] (w, l, h), ``rotation``
    [N, 4] (w, x, y, z) and ``velocity`` [N, 2] (vx, vy). The box rotation is yaw about the
    LIDAR_TOP z axis, carried through the full 3-D chain, so the global quaternion inherits the
    LiDAR's small roll and pitch (as the devkit's Box.rotate gives it).
    """
    b = _np64(boxes)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"boxes must be [N, 7] or [N, 9], got shape {b.shape}")
    T = _np64(ego2global) @ _np64(lidar2ego)  # (4, 4) lidar -> global
    R = T[:3, :3]
    translation = b[:, :3] @ R.T + T[:3, 3]
    rot = R @ _np64(quat_to_rotmat(yaw_to_quat(b[:, 6])))  # (N, 3, 3)
    vel3 = np.zeros((len(b), 3))
    if b.shape[1] >= 9:
        vel3[:, :2] = b[:, 7:9]
    velocity = (vel3 @ R.T)[:, :2]
    return {
        "translation": translation,
        "size": b[:, 3:6].copy(),
        "rotation": rotmat_to_quat(rot) if len(b) else np.zeros((0, 4)),
        "velocity": velocity,
    }


def boxes_global_to_lidar(translation, size, rotation, velocity, lidar2ego, ego2global):
    """nuScenes global boxes -> box tensors [N, 9] (float64) in LIDAR_TOP.

    translation [N, 3], size [N, 3] (w, l, h), rotation [N, 4] (w, x, y, z), velocity [N, 2] or
    [N, 3] (global x-y velocity; NaN stays NaN). Yaw is the devkit's quaternion_yaw of the box
    rotation expressed in LIDAR_TOP; the small roll and pitch of that rotation are dropped.
    """
    t = _np64(translation).reshape(-1, 3)
    n = len(t)
    size = _np64(size).reshape(n, 3)
    rotation = _np64(rotation).reshape(n, 4)
    vel = _np64(velocity)
    if vel.ndim != 2 or len(vel) != n or vel.shape[1] < 2:
        raise ValueError(f"velocity must be [N, 2] or [N, 3] with N = {n}, got {vel.shape}")
    T = invert_transform(_np64(ego2global) @ _np64(lidar2ego))  # (4, 4) global -> lidar
    R = T[:3, :3]
    center = t @ R.T + T[:3, 3]
    yaw = np.zeros(n)
    if n:
        rot_lidar = R @ _np64(quat_to_rotmat(rotation))  # (N, 3, 3)
        yaw = np.arctan2(rot_lidar[:, 1, 0], rot_lidar[:, 0, 0])
    vel3 = np.zeros((n, 3))
    vel3[:, :2] = vel[:, :2]
    vel_lidar = (vel3 @ R.T)[:, :2]
    return np.concatenate([center, size, yaw[:, None], vel_lidar], axis=1)


# ---------------------------------------------------------------------------------------------
# 4. Cameras: lidar2img and projection
# ---------------------------------------------------------------------------------------------


def scale_intrinsic(intrinsic, image_scale=1.0) -> np.ndarray:
    """3x3 intrinsics for an image resized by ``image_scale`` (a float or (sx, sy)).

    Pixel coordinates scale with the image (u' = s u), the convention of resize-based pipelines.
    """
    K = _np64(intrinsic).copy()
    sx, sy = (image_scale, image_scale) if np.isscalar(image_scale) else image_scale
    K[0] *= sx
    K[1] *= sy
    return K


def lidar2img(
    intrinsic,
    cam2ego,
    cam_ego2global,
    lidar2ego,
    lidar_ego2global,
    image_scale=1.0,
) -> np.ndarray:
    """The 4x4 (float64) map from homogeneous LIDAR_TOP points to (u*d, v*d, d, 1).

    K' @ cam<-ego(t_cam) @ ego(t_cam)<-global @ global<-ego(t_lidar) @ ego<-lidar, with K' the
    intrinsics scaled by ``image_scale``. Every argument may carry leading batch axes (e.g. 6
    cameras: intrinsic [6, 3, 3], cam2ego [6, 4, 4], cam_ego2global [6, 4, 4]).
    """
    K = np.zeros((*np.shape(intrinsic)[:-2], 4, 4))
    K[..., :3, :3] = scale_intrinsic(intrinsic, image_scale)
    K[..., 3, 3] = 1.0
    lidar2global = _np64(lidar_ego2global) @ _np64(lidar2ego)
    global2cam = invert_transform(_np64(cam_ego2global) @ _np64(cam2ego))
    return K @ global2cam @ lidar2global


def project_points(points, lidar2img, min_depth: float = 1e-5):
    """Project points [..., N, 3] with lidar2img [..., 4, 4] (broadcast over leading axes).

    Returns ``uv`` [..., N, 2] pixels, ``depth`` [..., N] (metres along the optical axis) and
    ``in_front`` [..., N] (depth > min_depth; uv of other points is meaningless). With points
    [N, 3] and lidar2img [6, 4, 4] the outputs are [6, N, ...]. numpy or torch (same kind out).
    """
    _check_last(points, 3, "points")
    if _is_torch(points):
        M = torch.as_tensor(lidar2img, dtype=points.dtype, device=points.device)
        cam = points @ M[..., :3, :3].transpose(-1, -2) + M[..., None, :3, 3]  # (..., N, 3)
        depth = cam[..., 2]
        uv = cam[..., :2] / depth.clamp(min=min_depth)[..., None]
    else:
        points = np.asarray(points)
        M = np.asarray(lidar2img, dtype=np.result_type(points.dtype, np.float32))
        cam = points @ np.swapaxes(M[..., :3, :3], -1, -2) + M[..., None, :3, 3]  # (..., N, 3)
        depth = cam[..., 2]
        uv = cam[..., :2] / np.maximum(depth, min_depth)[..., None]
    return uv, depth, depth > min_depth


def project_boxes(boxes, lidar2img, min_depth: float = 1e-5):
    """Project box corners: boxes [N, >=7] -> (uv [..., N, 8, 2], depth [..., N, 8], in_front).

    ``in_front`` [..., N] is True when all 8 corners lie in front of the camera.
    """
    corners = box_corners(boxes)  # (N, 8, 3)
    n = corners.shape[0]
    uv, depth, front = project_points(corners.reshape(n * 8, 3), lidar2img, min_depth)
    lead = uv.shape[:-2]
    uv = uv.reshape(*lead, n, 8, 2)
    depth = depth.reshape(*lead, n, 8)
    front = front.reshape(*lead, n, 8)
    return uv, depth, front.all(-1) if _is_torch(front) else np.all(front, axis=-1)
