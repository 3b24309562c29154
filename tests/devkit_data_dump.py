"""Dump what the official nuscenes-devkit makes of a dataset, for tests/test_data_devkit.py.

Runs in the devkit's own venv (numpy<2), so it must not import msf3d_minimal:

    $DEVKIT_PYTHON tests/devkit_data_dump.py --dataroot D --version V --out DIR [--nsweeps N]

Writes DIR/devkit.json with, per sample: the LIDAR_TOP key-frame token, the devkit's boxes in
the LIDAR_TOP frame (``get_sample_data``: center, wlh, orientation, yaw), every annotation's
``box_velocity``, and per camera the box corners and centers projected with ``view_points``
(boxes in the camera frame through the camera's own ego pose) plus their depths; and
DIR/<sample>_points.npy with ``LidarPointCloud.from_file_multisweep`` (x, y, z, intensity, time).
"""

import argparse
import json
import os

import numpy as np
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, view_points

CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)


def _nan_list(a):
    return [None if np.isnan(x) else float(x) for x in a]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--nsweeps", type=int, default=1, help="devkit count: key frame included")
    ap.add_argument("--max-samples", type=int, default=0, help="0: all samples")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    samples = nusc.sample[: args.max_samples] if args.max_samples else nusc.sample
    out = {"num_samples": len(nusc.sample), "samples": {}}
    for sample in samples:
        lidar_sd = sample["data"]["LIDAR_TOP"]
        _, boxes, _ = nusc.get_sample_data(lidar_sd)
        rec = {
            "lidar_sd": lidar_sd,
            "lidar_boxes": {
                b.token: {
                    "center": b.center.tolist(),
                    "wlh": b.wlh.tolist(),
                    "orientation": list(b.orientation.elements),
                    "yaw": float(quaternion_yaw(b.orientation)),
                }
                for b in boxes
            },
            "velocity": {a: _nan_list(nusc.box_velocity(a)) for a in sample["anns"]},
            "cameras": {},
        }
        for cam in CAMERAS:
            _, cam_boxes, K = nusc.get_sample_data(
                sample["data"][cam], box_vis_level=BoxVisibility.NONE
            )
            rec["cameras"][cam] = {
                b.token: {
                    "corners_uv": view_points(b.corners(), K, normalize=True)[:2].T.tolist(),
                    "corners_depth": b.corners()[2].tolist(),
                    "center_uv": view_points(b.center[:, None], K, normalize=True)[:2, 0].tolist(),
                    "center_depth": float(b.center[2]),
                }
                for b in cam_boxes
            }
        pc, times = LidarPointCloud.from_file_multisweep(
            nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=args.nsweeps
        )
        np.save(
            os.path.join(args.out, f"{sample['token']}_points.npy"),
            np.vstack([pc.points, times]).T.astype(np.float64),
        )
        out["samples"][sample["token"]] = rec
    with open(os.path.join(args.out, "devkit.json"), "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main()
